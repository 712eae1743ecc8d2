//! Pure gradient controller on the camera pose `s = (c_x, c_y, alpha, beta)` (`docs/models.md`; the
//! paper's eq. control_input, gradient_based_controller, residual_energy).
//!
//! The cost is `J = 1/2 |g(s) - p_hat|^2` with `g` the ground point of the optical axis. Each
//! frame runs `tau_max + 1` inner iterations (`tau in [0, tau_max]`) of
//! `s <- s - diag(G_c, G_psi) grad J`, either with the raw gradient or normalised by
//! `|g - p_hat|` (a fixed step length, as the authors' code does). The per-frame displacement
//! never exceeds the residual energy `E_t` (nor an optional speed limit).
//!
//! Gimbal constraints (pan/tilt box `|alpha|, |beta| <= pi/2 - m_psi theta` and the diagonal
//! ray below the horizon, `atan(sqrt(tan^2 alpha + tan^2 beta)) <= pi/2 - m_d gamma_d`) are
//! handled either by projecting every step onto the feasible set ([`ConstraintMode::Projection`])
//! or exactly as the authors' code does ([`ConstraintMode::Paper`]: gain shrinking and a random
//! single-axis fallback); see `docs/models.md`.

use std::f64::consts::FRAC_PI_2;

use nalgebra::Vector2;
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::{Problems, Validate};
use crate::models::{axis_ground_point_formula, axis_ground_point_jacobian, Camera, Mount, Pose};

/// Which gradient the inner iterations follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Gradient {
    /// `grad J / |g - p_hat|` = `grad |g - p_hat|`: steps of fixed length (authors' code).
    #[default]
    Normalized,
    /// `grad J` itself.
    Raw,
}

/// How pan/tilt constraints are enforced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConstraintMode {
    /// Project every step onto the feasible set (box, then radial retraction of
    /// `(tan alpha, tan beta)` onto the diagonal limit). Always feasible; use this on vehicles.
    #[default]
    Projection,
    /// The authors' rule, kept to reproduce their numbers: shrink both angle gains by 0.2 (at
    /// most 5 times per frame, each counting as an iteration) while the diagonal is violated,
    /// then fall back to moving one random axis; otherwise clamp to the box.
    Paper,
}

/// Which controller steers the camera pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// The paper's gradient controller: the optical axis chases the estimate.
    Gradient,
    /// The search planner ([`crate::planner`]): the pose of largest detection probability
    /// over the whole belief, within the same limits. The default.
    #[default]
    Search,
}

/// Controller parameters (the `[controller]` section of every configuration file; a missing
/// field takes its value from [`ControllerConfig::default`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Which controller runs. Default `search`.
    pub kind: ControllerKind,
    /// The search planner's parameters (used by `kind = "search"`).
    pub search: crate::planner::SearchConfig,
    /// Gradient kind. Default normalized.
    pub gradient: Gradient,
    /// Position gain `G_c` (normalised: metres per iteration; raw: per iteration). >= 0;
    /// 0 is a static platform.
    pub gain_position: f64,
    /// Pan/tilt gain `G_psi` (normalised: rad per metre of `d|g - p_hat|/d psi`). >= 0;
    /// 0 keeps the camera fixed at nadir.
    pub gain_gimbal: f64,
    /// Last inner iteration index `tau_max` (the loop runs `tau_max + 1` times), e.g. 200.
    pub tau_max: u32,
    /// Constraint handling. Default projection.
    pub constraints: ConstraintMode,
    /// Pan/tilt box margin `m_psi`: `|alpha|, |beta| <= pi/2 - m_psi theta` (e.g. 1.5).
    pub pan_tilt_margin: f64,
    /// Diagonal margin `m_d`: the diagonal ray stays within `pi/2 - m_d gamma_d` of nadir
    /// (e.g. 1.2).
    pub diagonal_margin: f64,
    /// Optional planar displacement limit per frame, metres (a speed limit times the frame
    /// period). `None`: only the energy budget limits it.
    pub max_step_m: Option<f64>,
    /// Optional pan/tilt change limit per frame and axis, radians (gimbal rate limit times the
    /// frame period).
    pub max_gimbal_step_rad: Option<f64>,
}

impl Default for ControllerConfig {
    /// The search planner with the paper's gains and limits: `G_c = 0.1`, `G_psi = 5e-4`,
    /// `tau_max = 200` (a per-frame step of 20.1 m), margins 1.5 and 1.2, projected
    /// constraints, no step limits.
    fn default() -> Self {
        Self {
            kind: ControllerKind::Search,
            search: crate::planner::SearchConfig::default(),
            gradient: Gradient::Normalized,
            gain_position: 0.1,
            gain_gimbal: 5e-4,
            tau_max: 200,
            constraints: ConstraintMode::Projection,
            pan_tilt_margin: 1.5,
            diagonal_margin: 1.2,
            max_step_m: None,
            max_gimbal_step_rad: None,
        }
    }
}

/// A controller configuration that cannot run: every problem, each with its field path.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("invalid controller configuration: {}", .0.join("; "))]
pub struct ControllerError(pub Vec<String>);

impl Validate for ControllerConfig {
    fn validate(&self, p: &mut Problems) {
        p.non_negative("gain_position", self.gain_position);
        p.non_negative("gain_gimbal", self.gain_gimbal);
        p.in_range("tau_max", self.tau_max, 0..=100_000);
        p.non_negative("pan_tilt_margin", self.pan_tilt_margin);
        p.non_negative("diagonal_margin", self.diagonal_margin);
        p.optional("max_step_m", self.max_step_m, Problems::non_negative);
        p.optional(
            "max_gimbal_step_rad",
            self.max_gimbal_step_rad,
            Problems::non_negative,
        );
        p.section("search", &self.search);
    }
}

impl ControllerConfig {
    /// `Ok` if every field is in range (see [`Validate`]), with the flying altitude.
    pub fn check(&self, altitude_m: f64) -> Result<(), ControllerError> {
        let mut p = Problems::new();
        self.validate(&mut p);
        p.positive("altitude_m", altitude_m);
        p.into_result("controller")
            .map_err(|e| ControllerError(e.problems))
    }
}

/// Pan/tilt limits of one camera, radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GimbalLimits {
    /// `pi/2 - m_psi theta`; may be negative for wide lenses (then the paper's clamp pins the
    /// angle to it, and projection pins it to 0).
    pub pan_tilt_max_rad: f64,
    /// `pi/2 - m_d gamma_d`: largest angle between the diagonal ray and nadir.
    pub diagonal_max_rad: f64,
}

impl GimbalLimits {
    /// The limits for the paper's pan-tilt `camera` with margins `m_psi` (box) and `m_d`
    /// (diagonal).
    pub fn new(camera: &Camera, pan_tilt_margin: f64, diagonal_margin: f64) -> Self {
        Self {
            pan_tilt_max_rad: FRAC_PI_2 - pan_tilt_margin * camera.half_angle_rad(),
            diagonal_max_rad: FRAC_PI_2 - diagonal_margin * camera.half_diagonal_rad(),
        }
    }

    /// The limits for `camera` on `mount`. The pan-tilt camera's are the paper's
    /// ([`GimbalLimits::new`]): its rule bounds `delta + gamma_d`, the image diagonal as the
    /// paper reckons it for an image that rolls about the axis, by `pi/2 - (m_d - 1) gamma_d`.
    /// A yaw/pitch gimbal keeps its image level, and its highest rays are the top corners
    /// ([`Camera::level_top_corner_rad`]); its rule holds those to the same angle, which
    /// allows the axis further from nadir. Its diagonal limit is the largest
    /// `delta = atan(sqrt(tan^2 alpha + tan^2 beta))` that keeps the axis within that angle in
    /// every direction: the axis is furthest from nadir along a diagonal (`alpha = beta`),
    /// where `cos(axis) = 1 / (1 + tan^2 delta / 2)`. The box is the same for both mounts.
    pub fn for_mount(
        mount: Mount,
        camera: &Camera,
        pan_tilt_margin: f64,
        diagonal_margin: f64,
    ) -> Self {
        let pan_tilt = Self::new(camera, pan_tilt_margin, diagonal_margin);
        match mount {
            Mount::PanTilt => pan_tilt,
            Mount::YawPitch => {
                let corner = FRAC_PI_2 - (diagonal_margin - 1.0) * camera.half_diagonal_rad();
                let axis = camera.level_axis_max_rad(corner);
                let delta = (2.0 * (1.0 / axis.cos() - 1.0)).max(0.0).sqrt().atan();
                Self {
                    diagonal_max_rad: delta,
                    ..pan_tilt
                }
            }
        }
    }

    /// Angle between nadir and the ray through `tan alpha, tan beta`, the paper code's
    /// `delta = atan(sqrt(tan^2 alpha + tan^2 beta))`.
    pub fn diagonal_angle_rad(pan_rad: f64, tilt_rad: f64) -> f64 {
        pan_rad.tan().hypot(tilt_rad.tan()).atan()
    }

    /// Whether the diagonal rule holds.
    pub fn diagonal_ok(&self, pan_rad: f64, tilt_rad: f64) -> bool {
        Self::diagonal_angle_rad(pan_rad, tilt_rad) <= self.diagonal_max_rad
    }

    /// Whether `(pan, tilt)` satisfies the box and the diagonal (each taken as `[0, 0]` if
    /// empty), to within rounding.
    pub fn feasible(&self, pan_rad: f64, tilt_rad: f64) -> bool {
        const TOL: f64 = 1e-12;
        let m = self.pan_tilt_max_rad.max(0.0) + TOL;
        pan_rad.abs() <= m
            && tilt_rad.abs() <= m
            && Self::diagonal_angle_rad(pan_rad, tilt_rad) <= self.diagonal_max_rad.max(0.0) + TOL
    }

    /// Projection onto the feasible set: clamp to the box, then retract `(tan alpha, tan beta)`
    /// radially onto the diagonal limit.
    pub fn project(&self, pan_rad: f64, tilt_rad: f64) -> (f64, f64) {
        let m = self.pan_tilt_max_rad.max(0.0);
        let (a, b) = (pan_rad.clamp(-m, m), tilt_rad.clamp(-m, m));
        let t = a.tan().hypot(b.tan());
        let t_max = self.diagonal_max_rad.max(0.0).tan();
        if t <= t_max {
            return (a, b);
        }
        let k = t_max / t;
        ((k * a.tan()).atan(), (k * b.tan()).atan())
    }
}

/// The gradient controller for one camera at one altitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Controller {
    config: ControllerConfig,
    camera: Camera,
    limits: GimbalLimits,
    altitude_m: f64,
}

/// What a frame's control did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// The commanded pose for the next frame.
    pub pose: Pose,
    /// Inner iterations used (gain shrinks count as iterations in paper mode).
    pub iterations: u32,
    /// Planar displacement commanded this frame, metres (<= the residual energy).
    pub displacement_m: f64,
}

impl Controller {
    /// A controller for `camera` at `altitude_m`.
    pub fn new(
        config: ControllerConfig,
        camera: &Camera,
        altitude_m: f64,
    ) -> Result<Self, ControllerError> {
        config.check(altitude_m)?;
        Ok(Self {
            config,
            camera: *camera,
            limits: GimbalLimits::new(camera, config.pan_tilt_margin, config.diagonal_margin),
            altitude_m,
        })
    }

    /// Keep the pan/tilt within the limits of a camera on `mount` ([`GimbalLimits::for_mount`];
    /// default [`Mount::PanTilt`], the paper's).
    pub fn set_mount(&mut self, mount: Mount) {
        let c = &self.config;
        self.limits =
            GimbalLimits::for_mount(mount, &self.camera, c.pan_tilt_margin, c.diagonal_margin);
    }

    /// The pan/tilt limits in force.
    pub fn limits(&self) -> &GimbalLimits {
        &self.limits
    }

    /// The configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Replace the per-frame planar displacement limit, metres (`None`: only the energy budget
    /// limits it), e.g. once the vehicle's own speed limit is known.
    pub fn set_max_step_m(&mut self, max_step_m: Option<f64>) {
        self.config.max_step_m = max_step_m;
    }

    /// One frame of control (eq. control_input): move `pose` to reduce `|g(s) - target|`,
    /// keeping the planar displacement within `residual_energy_m` (and `max_step_m`).
    /// `rng` is used only by the paper's random-axis fallback.
    pub fn step<R: Rng + ?Sized>(
        &self,
        pose: &Pose,
        target_ne_m: &Vector2<f64>,
        residual_energy_m: f64,
        rng: &mut R,
    ) -> ControlOutput {
        let cfg = &self.config;
        let start = *pose;
        let radius = cfg
            .max_step_m
            .map_or(residual_energy_m, |s| s.min(residual_energy_m))
            .max(0.0);
        let move_platform = cfg.gain_position > 0.0 && radius > 0.0;
        let move_gimbal = cfg.gain_gimbal > 0.0;
        let mut s = *pose;
        // Paper mode: angle gains shrink for the rest of the frame.
        let mut k_angle = cfg.gain_gimbal;
        let mut tau = 0u32;
        while tau <= cfg.tau_max {
            // Within the limits this is the optical axis' ground point; past them (only the
            // paper's fallback gets there) it is the same closed form, as in the authors' code.
            let e = axis_ground_point_formula(&s, self.altitude_m) - target_ne_m;
            let dist = e.norm();
            if !dist.is_finite() || dist <= 1e-12 {
                break;
            }
            let scale = match cfg.gradient {
                Gradient::Normalized => 1.0 / dist,
                Gradient::Raw => 1.0,
            };
            let (dg_da, dg_db) = axis_ground_point_jacobian(&s, self.altitude_m);
            let grad_c = e * scale;
            let grad_a = e.dot(&dg_da) * scale;
            let grad_b = e.dot(&dg_db) * scale;
            if move_platform {
                s.c_ne_m =
                    clamp_to_disk(s.c_ne_m - cfg.gain_position * grad_c, &start.c_ne_m, radius);
            }
            if move_gimbal {
                match cfg.constraints {
                    ConstraintMode::Projection => {
                        let a = s.pan_rad - k_angle * grad_a;
                        let b = s.tilt_rad - k_angle * grad_b;
                        if let Some((a, b)) = self.project_gimbal(a, b, &start) {
                            s.pan_rad = a;
                            s.tilt_rad = b;
                        }
                    }
                    ConstraintMode::Paper => {
                        tau += self.paper_gimbal_step(&mut s, &mut k_angle, grad_a, grad_b, rng);
                    }
                }
            }
            tau += 1;
        }
        let displacement_m = (s.c_ne_m - start.c_ne_m).norm();
        ControlOutput {
            pose: s,
            iterations: tau,
            displacement_m,
        }
    }

    /// Projection step: box and diagonal, then the per-frame gimbal step limit; `None` if the
    /// projected proposal would break the step limit (keep the previous, feasible angles).
    fn project_gimbal(&self, a: f64, b: f64, start: &Pose) -> Option<(f64, f64)> {
        let (mut a, mut b) = self.limits.project(a, b);
        if let Some(r) = self.config.max_gimbal_step_rad {
            a = a.clamp(start.pan_rad - r, start.pan_rad + r);
            b = b.clamp(start.tilt_rad - r, start.tilt_rad + r);
            if !self.limits.feasible(a, b) {
                return None;
            }
        }
        Some((a, b))
    }

    /// The authors' pan/tilt update; returns the extra iterations its gain shrinks used.
    fn paper_gimbal_step<R: Rng + ?Sized>(
        &self,
        s: &mut Pose,
        k_angle: &mut f64,
        grad_a: f64,
        grad_b: f64,
        rng: &mut R,
    ) -> u32 {
        const SHRINK: f64 = 0.2;
        const MAX_SHRINKS: u32 = 5;
        let propose = |k: f64| (s.pan_rad - k * grad_a, s.tilt_rad - k * grad_b);
        let (mut a, mut b) = propose(*k_angle);
        let mut shrinks = 0;
        while !self.limits.diagonal_ok(a, b) && shrinks < MAX_SHRINKS {
            *k_angle *= SHRINK;
            shrinks += 1;
            (a, b) = propose(*k_angle);
        }
        if !self.limits.diagonal_ok(a, b) {
            // Their fallback: one random axis moves, pan with the position gain (their code
            // uses K_c there), tilt with the configured gimbal gain; the other is zeroed.
            if rng.random::<f64>() < 0.5 {
                s.pan_rad -= self.config.gain_position * grad_a;
                s.tilt_rad = 0.0;
            } else {
                s.tilt_rad -= self.config.gain_gimbal * grad_b;
                s.pan_rad = 0.0;
            }
        } else {
            // numpy.clip semantics: an empty interval pins to the upper bound.
            let m = self.limits.pan_tilt_max_rad;
            s.pan_rad = a.max(-m).min(m);
            s.tilt_rad = b.max(-m).min(m);
        }
        shrinks
    }
}

/// The point of the closed disk of `radius` around `centre` nearest to `p`.
fn clamp_to_disk(p: Vector2<f64>, centre: &Vector2<f64>, radius: f64) -> Vector2<f64> {
    let d = p - centre;
    let n = d.norm();
    if n <= radius {
        p
    } else {
        centre + d * (radius / n)
    }
}

#[cfg(test)]
mod tests;
