//! Pure search planner (`docs/models.md`, "The search planner"): choose the next camera pose
//! `s = (c_x, c_y, alpha, beta)` that maximises the probability of detecting the target over a
//! receding horizon of `H` frames, under the same platform, gimbal and energy limits as the
//! gradient controller.
//!
//! For a planned sequence of poses `s_1..s_H` and the filter's particles `p_i` with weights
//! `w_i`, the objective is the probability of at least one detection,
//!
//! `P_det = sum_i w_i (1 - prod_k (1 - P_D(p_i + k mu_w; s_k)))`,
//!
//! where `P_D(p; s) = FoV(p; s) Upsilon(d)` is the filter's own detection model (eq. POD,
//! [`DetectionModel::probability_in_view`]) and `mu_w` the process model's mean step: each
//! planned frame sees only the mass the earlier ones would have missed (their negative
//! information), so two overlapping footprints count a particle once.
//!
//! One step:
//! 1. The particles that any plan could see (within the horizon's reach) are gathered; aims
//!    are drawn from them by weight (systematic, one uniform), plus the MAP and the mean.
//! 2. Frame-1 candidates: UAV positions on rings within this frame's step (and straight
//!    towards each aim) times gimbal aims (each aim and nadir), every pose projected onto the
//!    feasible set; each is scored by its one-frame `P_det`, minus the energy price of its
//!    move, plus a small look-ahead term (the belief mass near where it ends up).
//! 3. The best `beam` of them are extended greedily to `H` frames (each later frame picks the
//!    candidate of largest marginal gain given the frames before) and the sequence with the
//!    best total wins.
//! 4. Its first pose is refined by coordinate ascent on the same objective, the rest of the
//!    plan held fixed, and executed; the next frame re-plans.
//!
//! The planner keeps its scratch buffers between steps: no allocation per candidate.

use std::f64::consts::FRAC_PI_2;

use nalgebra::Vector2;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{Problems, Validate};
use crate::controller::{ControlOutput, ControllerConfig, ControllerError, GimbalLimits};
use crate::models::{aim_at, Camera, CameraView, DetectionModel, Gaussian2, Mount, Pose};

/// When the plan spreads each particle by the process noise of its next prediction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProcessNoise {
    /// Never: particles move by the process mean only.
    #[default]
    Never,
    /// While tracking (after the first detection): each particle becomes the four sigma
    /// points `p +- sqrt(2) L e_j` of one prediction (`L L^T = Sigma_w`), a quarter of its
    /// weight each, so the plan keeps the predicted belief, not only its centre, in view.
    Tracking,
    /// While searching too (four times the evaluation cost).
    Always,
}

/// Parameters of the search planner (`[controller.search]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// Frames planned ahead while searching, `H >= 1`. Default 3.
    pub horizon: u32,
    /// Frames planned ahead once the target has been detected (tracking: keep it in the next
    /// frame's view), `>= 1`. Default 1.
    pub tracking_horizon: u32,
    /// Rings of candidate UAV positions within a frame's step (besides staying and flying at
    /// an aim), `>= 1`; ring `j` has radius `j / rings` of the step. Default 1.
    pub rings: u32,
    /// Candidate positions per ring, `>= 1`. Default 6.
    pub directions: u32,
    /// Gimbal aims drawn from the belief per step (besides the MAP, the mean and nadir).
    /// Default 8.
    pub aims: u32,
    /// Frame-1 candidates extended over the horizon, `>= 1`. Default 2.
    pub beam: u32,
    /// Coordinate-ascent rounds refining the executed pose (0: none). Default 3.
    pub refine_rounds: u32,
    /// First pan/tilt step of the refinement, radians (> 0; halved after a round that finds
    /// nothing). Default 0.1.
    pub refine_gimbal_step_rad: f64,
    /// Energy price `lambda_E` (>= 0): under a budget that cannot fly every remaining frame
    /// at full step, a move of `d` metres costs `lambda_E d / E_t` of detection probability
    /// (`E_t` the residual energy). Default 1.
    pub energy_price: f64,
    /// Weight (>= 0) of the look-ahead term: the belief mass within a few frames of flight of
    /// where the plan ends, which steers the search when nothing is within reach. Default 0.05.
    pub lookahead_weight: f64,
    /// Energy reserve, metres (>= 0): above it moves are free; at or below it the energy
    /// price applies. Default 0 (moves are free while any energy is left: see `docs/models.md`).
    pub energy_reserve_m: f64,
    /// When the plan accounts for the process noise of the next prediction. Default `never`
    /// (measured: no gain for four times the cost; `docs/models.md`).
    pub process_noise: ProcessNoise,
    /// Particles the objective is evaluated on, at most (>= 1): a larger belief is thinned by
    /// a systematic draw by weight first, so a step costs the same at any filter size.
    /// Default 300 (the paper's filter, which it leaves unchanged).
    pub max_particles: u32,
    /// Frames the budget must last when the caller does not know how many remain (the
    /// service). Default 100.
    pub energy_frames: u32,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            horizon: 3,
            tracking_horizon: 1,
            rings: 1,
            directions: 6,
            aims: 6,
            beam: 2,
            refine_rounds: 3,
            refine_gimbal_step_rad: 0.1,
            energy_price: 1.0,
            lookahead_weight: 0.05,
            energy_reserve_m: 0.0,
            process_noise: ProcessNoise::Never,
            energy_frames: 100,
            max_particles: 300,
        }
    }
}

impl Validate for SearchConfig {
    fn validate(&self, p: &mut Problems) {
        p.in_range("horizon", self.horizon, 1..=16);
        p.in_range("tracking_horizon", self.tracking_horizon, 1..=16);
        p.in_range("rings", self.rings, 1..=16);
        p.in_range("directions", self.directions, 1..=64);
        p.in_range("aims", self.aims, 0..=256);
        p.in_range("beam", self.beam, 1..=64);
        p.in_range("refine_rounds", self.refine_rounds, 0..=64);
        p.positive("refine_gimbal_step_rad", self.refine_gimbal_step_rad);
        p.non_negative("energy_price", self.energy_price);
        p.non_negative("lookahead_weight", self.lookahead_weight);
        p.non_negative("energy_reserve_m", self.energy_reserve_m);
        p.at_least("max_particles", self.max_particles, 1);
        p.at_least("energy_frames", self.energy_frames, 1);
    }
}

/// The filter's belief: particle positions (north, east, metres) and normalised weights.
#[derive(Debug, Clone, Copy)]
pub struct Belief<'a> {
    /// North coordinates, metres.
    pub north: &'a [f64],
    /// East coordinates, metres.
    pub east: &'a [f64],
    /// Weights, summing to 1.
    pub weights: &'a [f64],
}

/// What a planning step is given.
#[derive(Debug, Clone, Copy)]
pub struct Situation<'a> {
    /// The pose now (the planned frames start from it).
    pub pose: Pose,
    /// The belief after this frame's update.
    pub belief: Belief<'a>,
    /// Residual energy `E_t`, metres (`inf` without a budget).
    pub residual_energy_m: f64,
    /// Frames the search may still run, if known (the Monte Carlo's `T_W - t - 1`).
    pub frames_left: Option<u32>,
    /// The target has been detected: plan `tracking_horizon` frames to keep it in view.
    pub tracking: bool,
}

/// What a planning step chose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanOutput {
    /// The pose for the next frame (feasible, within the step and energy limits).
    pub pose: Pose,
    /// Planar displacement to it, metres.
    pub displacement_m: f64,
    /// `P_det` of the executed plan over its horizon (first pose as refined).
    pub p_det: f64,
    /// Objective evaluations (candidates and refinement probes).
    pub evaluations: u32,
}

/// A candidate pose for one planned frame.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    pose: Pose,
    /// Planar distance from the previous planned position, metres.
    step_m: f64,
    /// Score used for ranking (marginal gain, minus energy, plus look-ahead).
    score: f64,
}

/// `Upsilon` per gathered particle for one camera position (NaN: not computed yet).
#[derive(Debug, Clone, Default)]
struct UpsilonCache {
    key: Option<Vector2<f64>>,
    values: Vec<f64>,
}

impl UpsilonCache {
    fn prepare(&mut self, c: Vector2<f64>, n: usize) {
        if self.key != Some(c) || self.values.len() != n {
            self.values.clear();
            self.values.resize(n, f64::NAN);
            self.key = Some(c);
        }
    }

    fn invalidate(&mut self) {
        self.key = None;
    }
}

/// Buffers reused from step to step.
#[derive(Debug, Clone, Default)]
struct Scratch {
    // Particles within the horizon's reach: positions, weights.
    n: Vec<f64>,
    e: Vec<f64>,
    w: Vec<f64>,
    /// The same, as tuples, while sorting.
    order: Vec<(f64, f64, f64)>,
    /// The whole belief (valid particles only), thinned to `max_particles` when larger: what
    /// the look-ahead sums over.
    coarse: Vec<(f64, f64, f64)>,
    /// Residual weight `w_i prod_k (1 - P_D)` along the plan being built.
    rw: Vec<f64>,
    /// `P_D` of one pose per particle.
    q: Vec<f64>,
    /// `prod_{k >= 2} (1 - P_D)` of the winning plan.
    rest: Vec<f64>,
    aims: Vec<Vector2<f64>>,
    positions: Vec<Vector2<f64>>,
    first: Vec<Candidate>,
    later: Vec<Candidate>,
    plan: Vec<Candidate>,
    best_plan: Vec<Candidate>,
    cache: UpsilonCache,
}

/// The search planner for one camera at one altitude.
#[derive(Debug, Clone)]
pub struct Planner {
    config: SearchConfig,
    camera: Camera,
    /// How the camera turns to a pose: the footprints the plans are scored with.
    mount: Mount,
    detection: DetectionModel,
    limits: GimbalLimits,
    /// The box and diagonal margins `(m_psi, m_d)` the limits are drawn with.
    margins: (f64, f64),
    altitude_m: f64,
    /// Largest planar step per frame, metres (0: static platform).
    step_cap_m: f64,
    /// The gradient controller's largest step per frame, `G_c (tau_max + 1)`, metres.
    gradient_step_m: f64,
    max_gimbal_step_rad: Option<f64>,
    move_gimbal: bool,
    /// The process model's mean step per frame (particles drift by it in the plan).
    drift_ne_m: Vector2<f64>,
    /// Sigma-point offsets of one step of the process noise, `+- sqrt(2) L e_j`.
    sigma_points_m: [Vector2<f64>; 4],
    /// Farthest ground point, from the point below the camera, that any feasible gimbal pose
    /// can detect (with more than 1e-6 probability where the geometry is unbounded), metres.
    reach_m: f64,
    scratch: Scratch,
}

impl Planner {
    /// A planner with the limits of `controller` (its per-frame step `G_c (tau_max + 1)`
    /// capped by `max_step_m`, its pan/tilt box and diagonal rule, its gimbal step limit;
    /// `G_psi = 0` keeps the gimbal where it is) for `camera` at `altitude_m`, the particles
    /// moving by the filter's `process` model each frame.
    pub fn new(
        controller: &ControllerConfig,
        camera: &Camera,
        detection: DetectionModel,
        altitude_m: f64,
        process: &Gaussian2,
    ) -> Result<Self, ControllerError> {
        let drift_ne_m = process.mean();
        let spread = |n: Vector2<f64>| process.transform(n) - process.mean();
        let r2 = 2f64.sqrt();
        let sigma_points_m = [
            spread(Vector2::new(r2, 0.0)),
            spread(Vector2::new(-r2, 0.0)),
            spread(Vector2::new(0.0, r2)),
            spread(Vector2::new(0.0, -r2)),
        ];
        controller.check(altitude_m)?;
        let limits = GimbalLimits::new(
            camera,
            controller.pan_tilt_margin,
            controller.diagonal_margin,
        );
        let move_gimbal = controller.gain_gimbal > 0.0;
        let mut planner = Self {
            config: controller.search,
            camera: *camera,
            mount: Mount::PanTilt,
            detection,
            limits,
            margins: (controller.pan_tilt_margin, controller.diagonal_margin),
            altitude_m,
            step_cap_m: 0.0,
            gradient_step_m: (controller.gain_position * (controller.tau_max as f64 + 1.0))
                .max(0.0),
            max_gimbal_step_rad: controller.max_gimbal_step_rad,
            move_gimbal,
            drift_ne_m,
            sigma_points_m,
            reach_m: 0.0,
            scratch: Scratch::default(),
        };
        planner.set_max_step_m(controller.max_step_m);
        planner.reach_m = planner.compute_reach_m();
        Ok(planner)
    }

    /// Plan the footprints of a camera on `mount`, within that mount's limits
    /// ([`GimbalLimits::for_mount`]; default [`Mount::PanTilt`], the paper's camera; the service
    /// flies [`Mount::YawPitch`]).
    pub fn set_mount(&mut self, mount: Mount) {
        self.mount = mount;
        let (box_margin, diagonal_margin) = self.margins;
        self.limits = GimbalLimits::for_mount(mount, &self.camera, box_margin, diagonal_margin);
        self.reach_m = self.compute_reach_m();
    }

    /// The mount whose footprints the plans are scored with.
    pub fn mount(&self) -> Mount {
        self.mount
    }

    /// Replace the per-frame displacement limit (e.g. the vehicle's own speed limit times the
    /// frame period); the step stays at most `G_c (tau_max + 1)`.
    pub fn set_max_step_m(&mut self, max_step_m: Option<f64>) {
        self.step_cap_m = max_step_m
            .map_or(self.gradient_step_m, |s| s.min(self.gradient_step_m))
            .max(0.0);
    }

    /// The planar step limit per frame, metres.
    pub fn step_cap_m(&self) -> f64 {
        self.step_cap_m
    }

    /// The pan/tilt limits in force.
    pub fn limits(&self) -> &GimbalLimits {
        &self.limits
    }

    /// The parameters.
    pub fn config(&self) -> &SearchConfig {
        &self.config
    }

    fn compute_reach_m(&self) -> f64 {
        let h = self.altitude_m;
        // Largest angle from nadir of the optical axis: the box's corner or the diagonal
        // limit, whichever is tighter; every ray of the image is within gamma_d of the axis.
        let axis = if self.move_gimbal {
            let m = self.limits.pan_tilt_max_rad.max(0.0);
            let corner = (2f64.sqrt() * m.tan()).atan();
            corner.min(self.limits.diagonal_max_rad.max(0.0))
        } else {
            0.0
        };
        let ray = axis + self.camera.half_diagonal_rad();
        let geometric = if ray < FRAC_PI_2 - 1e-6 {
            h * ray.tan()
        } else {
            f64::INFINITY
        };
        // Past this 3D distance Upsilon < 1e-6: the particle cannot matter.
        let d = &self.detection;
        let num = 1.0 + (-d.gamma * d.eps).exp();
        let resolution = d.eps + (num * 1e6 - 1.0).ln() / d.gamma;
        let upsilon = (resolution * self.camera.focal_m).powi(2) - h * h;
        geometric.min(upsilon.max(0.0).sqrt())
    }

    /// The energy price per metre, in detection probability.
    fn energy_price(&self, residual_m: f64, frames_left: Option<u32>) -> f64 {
        if !residual_m.is_finite() || residual_m <= 0.0 || self.step_cap_m <= 0.0 {
            return 0.0;
        }
        let frames = frames_left.unwrap_or(self.config.energy_frames) as f64;
        if frames * self.step_cap_m <= residual_m || residual_m > self.config.energy_reserve_m {
            return 0.0;
        }
        self.config.energy_price / residual_m
    }

    /// The gimbal angles nearest to `want` that are feasible and within one frame's gimbal
    /// step of `prev` (itself feasible).
    fn gimbal_toward(&self, want: (f64, f64), prev: (f64, f64)) -> (f64, f64) {
        if !self.move_gimbal {
            return prev;
        }
        let (a, b) = self.limits.project(want.0, want.1);
        let Some(r) = self.max_gimbal_step_rad else {
            return (a, b);
        };
        let (a, b) = (
            a.clamp(prev.0 - r, prev.0 + r),
            b.clamp(prev.1 - r, prev.1 + r),
        );
        if self.limits.feasible(a, b) {
            return (a, b);
        }
        // The rate box is convex and contains `prev`: bisect the segment towards (a, b).
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..30 {
            let t = 0.5 * (lo + hi);
            if self
                .limits
                .feasible(prev.0 + t * (a - prev.0), prev.1 + t * (b - prev.1))
            {
                lo = t;
            } else {
                hi = t;
            }
        }
        (prev.0 + lo * (a - prev.0), prev.1 + lo * (b - prev.1))
    }

    /// The feasible pose at `c` whose axis points as near `aim` as the limits allow (`None`:
    /// nadir), starting from the gimbal angles `prev`.
    fn pose_at(&self, c: Vector2<f64>, aim: Option<Vector2<f64>>, prev: (f64, f64)) -> Pose {
        let want = aim.map_or((0.0, 0.0), |g| aim_at(&c, &g, self.altitude_m));
        let (pan_rad, tilt_rad) = self.gimbal_toward(want, prev);
        Pose {
            c_ne_m: c,
            pan_rad,
            tilt_rad,
        }
    }

    /// `P_det` of the plan `poses` (frame k = 1, 2, ... of the plan) over `belief`: the
    /// probability that at least one of its frames detects the target, the particles moving
    /// by the process mean each frame. The objective the planner maximises, exposed for tests
    /// and diagnostics.
    pub fn detection_probability(&self, belief: &Belief<'_>, poses: &[Pose]) -> f64 {
        let views: Vec<CameraView> = poses
            .iter()
            .enumerate()
            .map(|(k, s)| self.view(s, k as u32 + 1))
            .collect();
        belief
            .north
            .iter()
            .zip(belief.east)
            .zip(belief.weights)
            .map(|((&n, &e), &w)| {
                let p = Vector2::new(n, e);
                let miss: f64 = views
                    .iter()
                    .map(|v| 1.0 - self.detection.probability_in_view(v, &p))
                    .product();
                w * (1.0 - miss)
            })
            .sum()
    }

    /// The view of `pose` at planned frame `k`, shifted back by `k` drift steps so that
    /// particles can be tested where they are now: `P_D(p + k mu; s) = P_D(p; s - k mu)`.
    #[inline]
    fn view(&self, pose: &Pose, k: u32) -> CameraView {
        let shifted = Pose {
            c_ne_m: pose.c_ne_m - self.drift_ne_m * k as f64,
            ..*pose
        };
        CameraView::from_pose_on(self.mount, self.camera, &shifted, self.altitude_m)
    }

    /// `sum_i rw_i P_D(p_i; s_k)` over the gathered particles; with `out`, also writes every
    /// `P_D`. `Upsilon` depends on the camera position only, so `cache` keeps it per particle
    /// for all the aims tried from one position.
    fn gain(
        &self,
        pose: &Pose,
        k: u32,
        rw: &[f64],
        mut out: Option<&mut [f64]>,
        cache: &mut UpsilonCache,
    ) -> f64 {
        let view = self.view(pose, k);
        let s = &self.scratch;
        cache.prepare(view.position_ned_m().xy(), s.n.len());
        // The field of view on the ground is the footprint quadrilateral whenever every
        // corner ray meets the ground: its bounding box rejects most particles cheaply.
        let bbox = view.footprint().map(|corners| {
            let pad = 1e-6;
            let (mut lo, mut hi) = (corners[0], corners[0]);
            for c in &corners[1..] {
                lo = lo.inf(c);
                hi = hi.sup(c);
            }
            (lo.add_scalar(-pad), hi.add_scalar(pad))
        });
        if let Some(out) = out.as_deref_mut() {
            out.fill(0.0);
        }
        // The gathered particles are sorted by north: only the strip of the box is visited.
        let (begin, end, lo_e, hi_e) = match bbox {
            Some((lo, hi)) => (
                s.n.partition_point(|&n| n < lo.x),
                s.n.partition_point(|&n| n <= hi.x),
                lo.y,
                hi.y,
            ),
            None => (0, s.n.len(), f64::NEG_INFINITY, f64::INFINITY),
        };
        let upsilon_of = self.detection.at_focal(self.camera.focal_m);
        let mut g = 0.0;
        let strip = s.n[begin..end]
            .iter()
            .zip(&s.e[begin..end])
            .zip(&rw[begin..end])
            .zip(&mut cache.values[begin..end]);
        for (j, (((&n, &e), &w), cached)) in strip.enumerate() {
            if e < lo_e || e > hi_e || w == 0.0 {
                continue;
            }
            // eq. POD, as `DetectionModel::probability_in_view`, with Upsilon cached.
            let p = Vector2::new(n, e);
            if !view.sees_ground(&p) {
                continue;
            }
            if cached.is_nan() {
                *cached = upsilon_of.probability(view.distance_to_ground_m(&p));
            }
            g += w * *cached;
            if let Some(out) = out.as_deref_mut() {
                out[begin + j] = *cached;
            }
        }
        g
    }

    /// The look-ahead term at position `c`: the belief mass weighted by
    /// `1 / (1 + |c - p|^2 / L^2)`, `L` = one frame's step plus the camera's reach (a heavy
    /// tail, so that mass far beyond the horizon still pulls).
    /// The sum runs over the thinned belief (`Scratch::coarse`): the kernel is wider than a
    /// frame's step, so `max_particles` draws represent it well, and a 10 000-particle belief
    /// costs what a 300-particle one does.
    fn lookahead(&self, c: &Vector2<f64>) -> f64 {
        if self.config.lookahead_weight == 0.0 {
            return 0.0;
        }
        let l = (self.step_cap_m + self.reach_m.min(1e4)).max(1.0);
        let k = 1.0 / (l * l);
        let mut t = 0.0;
        for &(n, e, w) in &self.scratch.coarse {
            let d2 = (n - c.x).powi(2) + (e - c.y).powi(2);
            t += w / (1.0 + k * d2);
        }
        self.config.lookahead_weight * t
    }

    /// Candidate positions from `c` within `radius`: staying, `rings x directions` on rings,
    /// and straight towards each aim (over it when it is within reach).
    fn fill_positions(&mut self, c: Vector2<f64>, radius: f64, k: u32, rings: u32) {
        let s = &mut self.scratch;
        s.positions.clear();
        s.positions.push(c);
        if radius <= 0.0 {
            return;
        }
        let dirs = self.config.directions;
        for j in 1..=rings {
            let r = radius * j as f64 / rings as f64;
            let offset = if j % 2 == 0 { 0.5 } else { 0.0 };
            for i in 0..dirs {
                let a = std::f64::consts::TAU * (i as f64 + offset) / dirs as f64;
                s.positions.push(c + r * Vector2::new(a.cos(), a.sin()));
            }
        }
        let drift = self.drift_ne_m * k as f64;
        for a in &s.aims {
            let d = a + drift - c;
            let n = d.norm();
            if n > 1e-9 {
                s.positions.push(c + d * (radius.min(n) / n));
            }
        }
    }

    /// Candidate poses for planned frame `k` from `from` within `radius`: every position
    /// times every aim (and nadir), projected onto the feasible set.
    fn fill_candidates(&mut self, from: &Pose, radius: f64, k: u32, first: bool) {
        // Later frames of the plan try the outer ring only.
        let rings = if first { self.config.rings } else { 1 };
        self.fill_positions(from.c_ne_m, radius, k, rings);
        let prev = (from.pan_rad, from.tilt_rad);
        let drift = self.drift_ne_m * k as f64;
        // A gimbal pinned to nadir (or not moving) has one aim; later frames of the plan try
        // nadir, the MAP and the mean only.
        let aims = if self.move_gimbal && self.limits.pan_tilt_max_rad > 0.0 {
            if first {
                self.scratch.aims.len()
            } else {
                self.scratch.aims.len().min(2)
            }
        } else {
            0
        };
        let mut out = std::mem::take(if first {
            &mut self.scratch.first
        } else {
            &mut self.scratch.later
        });
        out.clear();
        for pi in 0..self.scratch.positions.len() {
            let c = self.scratch.positions[pi];
            let step_m = (c - from.c_ne_m).norm();
            out.push(Candidate {
                pose: self.pose_at(c, None, prev),
                step_m,
                score: 0.0,
            });
            for ai in 0..aims {
                let aim = self.scratch.aims[ai] + drift;
                out.push(Candidate {
                    pose: self.pose_at(c, Some(aim), prev),
                    step_m,
                    score: 0.0,
                });
            }
        }
        if first {
            // Holding the current pose is always a candidate.
            out.push(Candidate {
                pose: *from,
                step_m: 0.0,
                score: 0.0,
            });
            self.scratch.first = out;
        } else {
            self.scratch.later = out;
        }
    }

    /// Gather the particles within `radius_m` of `c` and draw the aims.
    fn gather<R: Rng + ?Sized>(
        &mut self,
        belief: &Belief<'_>,
        c: &Vector2<f64>,
        radius_m: f64,
        tracking: bool,
        rng: &mut R,
    ) {
        let spread = match self.config.process_noise {
            ProcessNoise::Never => false,
            ProcessNoise::Tracking => tracking,
            ProcessNoise::Always => true,
        };
        let s = &mut self.scratch;
        s.n.clear();
        s.e.clear();
        s.w.clear();
        s.order.clear();
        s.coarse.clear();
        let r2 = radius_m * radius_m;
        let (mut best_w, mut map) = (f64::NEG_INFINITY, *c);
        let mut mean = Vector2::zeros();
        let mut total = 0.0;
        let valid =
            |n: f64, e: f64, w: f64| n.is_finite() && e.is_finite() && w.is_finite() && w > 0.0;
        let particles = belief.north.iter().zip(belief.east).zip(belief.weights);
        for ((&n, &e), &w) in particles.clone() {
            if !valid(n, e, w) {
                continue;
            }
            if w > best_w {
                best_w = w;
                map = Vector2::new(n, e);
            }
            mean += w * Vector2::new(n, e);
            total += w;
        }
        let sigma_points = &self.sigma_points_m;
        let coarse = &mut s.coarse;
        let mut keep = |n: f64, e: f64, w: f64| {
            coarse.push((n, e, w));
            if (n - c.x).powi(2) + (e - c.y).powi(2) <= r2 {
                if spread {
                    for o in sigma_points {
                        s.order.push((n + o.x, e + o.y, 0.25 * w));
                    }
                } else {
                    s.order.push((n, e, w));
                }
            }
        };
        let m = self.config.max_particles as usize;
        if belief.weights.len() <= m || total <= 0.0 {
            for ((&n, &e), &w) in particles {
                if valid(n, e, w) {
                    keep(n, e, w);
                }
            }
        } else {
            // Systematic thinning to `m` draws of weight total / m each; a particle drawn k
            // times is kept once with k draws' weight.
            let step = total / m as f64;
            let mut u = rng.random::<f64>() * step;
            let mut acc = 0.0;
            for ((&n, &e), &w) in particles {
                if !valid(n, e, w) {
                    continue;
                }
                acc += w;
                let mut k = 0u32;
                while u < acc {
                    k += 1;
                    u += step;
                }
                if k > 0 {
                    keep(n, e, f64::from(k) * step);
                }
            }
        }
        // Sorted by north (ties by east, then weight: a total order, so the result does not
        // depend on the sort's stability).
        s.order.sort_unstable_by(|a, b| {
            a.0.total_cmp(&b.0)
                .then(a.1.total_cmp(&b.1))
                .then(a.2.total_cmp(&b.2))
        });
        // Resampling leaves copies of a particle at one point: merged, they are tested once.
        for &(n, e, w) in &s.order {
            match (s.n.last(), s.e.last(), s.w.last_mut()) {
                (Some(&ln), Some(&le), Some(lw)) if ln == n && le == e => *lw += w,
                _ => {
                    s.n.push(n);
                    s.e.push(e);
                    s.w.push(w);
                }
            }
        }
        s.aims.clear();
        if total > 0.0 {
            s.aims.push(map);
            s.aims.push(mean / total);
        }
        // Systematic draw of `aims` particles among the gathered ones, by weight.
        let near: f64 = s.w.iter().sum();
        let m = self.config.aims as usize;
        if m > 0 && near > 0.0 {
            let step = near / m as f64;
            let mut u = rng.random::<f64>() * step;
            let mut acc = 0.0;
            let mut i = 0;
            for _ in 0..m {
                while i + 1 < s.w.len() && acc + s.w[i] < u {
                    acc += s.w[i];
                    i += 1;
                }
                s.aims.push(Vector2::new(s.n[i], s.e[i]));
                u += step;
            }
        }
        let n = s.n.len();
        s.cache.invalidate();
        s.rw.resize(n, 0.0);
        s.q.resize(n, 0.0);
        s.rest.resize(n, 0.0);
    }

    /// The horizon, the residual energy and frame 1's step radius of `situation`, with the
    /// particles in reach gathered and the aims drawn (the start of [`Planner::plan`] and of
    /// [`Planner::candidates`]).
    fn prepare<R: Rng + ?Sized>(
        &mut self,
        situation: &Situation<'_>,
        rng: &mut R,
    ) -> (u32, f64, f64) {
        let horizon = if situation.tracking {
            self.config.tracking_horizon
        } else {
            self.config.horizon
        };
        let energy = situation.residual_energy_m.max(0.0);
        let radius1 = self.step_cap_m.min(energy);
        let travel = horizon as f64 * radius1;
        let reach = travel + self.reach_m + horizon as f64 * self.drift_ne_m.norm();
        self.gather(
            &situation.belief,
            &situation.pose.c_ne_m,
            reach,
            situation.tracking,
            rng,
        );
        (horizon, energy, radius1)
    }

    /// One planning step: the pose for the next frame.
    pub fn plan<R: Rng + ?Sized>(&mut self, situation: &Situation<'_>, rng: &mut R) -> PlanOutput {
        let cfg = self.config;
        let start = situation.pose;
        let (horizon, energy, radius1) = self.prepare(situation, rng);
        let price = self.energy_price(energy, situation.frames_left);
        let mut evaluations = 0u32;

        // Frame 1: score every candidate.
        self.fill_candidates(&start, radius1, 1, true);
        let mut first = std::mem::take(&mut self.scratch.first);
        let mut cache = std::mem::take(&mut self.scratch.cache);
        let mut rw = std::mem::take(&mut self.scratch.rw);
        rw.copy_from_slice(&self.scratch.w);
        for i in 0..first.len() {
            // A pose equal to an earlier one (same position, so the same step) scores the same.
            first[i].score = match same_pose_before(&first[..i], &first[i].pose) {
                Some(j) => first[j].score,
                None => {
                    evaluations += 1;
                    let cand = &first[i];
                    self.gain(&cand.pose, 1, &rw, None, &mut cache) - price * cand.step_m
                }
            };
        }
        if cfg.lookahead_weight > 0.0 {
            // The look-ahead depends on the position only: candidates of a position are
            // contiguous, so evaluate it once per run of equal positions.
            let mut last: Option<(Vector2<f64>, f64)> = None;
            for cand in first.iter_mut() {
                let t = match last {
                    Some((c, t)) if c == cand.pose.c_ne_m => t,
                    _ => {
                        let t = self.lookahead(&cand.pose.c_ne_m);
                        last = Some((cand.pose.c_ne_m, t));
                        t
                    }
                };
                cand.score += t;
            }
        }
        // The best `beam` (ties: earliest, so staying wins a tie).
        first.sort_by(|a, b| b.score.total_cmp(&a.score));
        let beam = if horizon == 1 {
            1
        } else {
            (cfg.beam as usize).min(first.len())
        };

        let mut plan = std::mem::take(&mut self.scratch.plan);
        let mut best_plan = std::mem::take(&mut self.scratch.best_plan);
        let mut q = std::mem::take(&mut self.scratch.q);
        let mut best_total = f64::NEG_INFINITY;
        best_plan.clear();
        for head in &first[..beam] {
            plan.clear();
            plan.push(*head);
            rw.copy_from_slice(&self.scratch.w);
            let mut p = self.gain(&head.pose, 1, &rw, Some(&mut q), &mut cache);
            for (r, qi) in rw.iter_mut().zip(&q) {
                *r *= 1.0 - qi;
            }
            let mut spent = head.step_m;
            let mut cost = price * head.step_m;
            for k in 2..=horizon {
                let from = plan[plan.len() - 1].pose;
                let radius = self.step_cap_m.min(energy - spent).max(0.0);
                self.fill_candidates(&from, radius, k, false);
                let later = std::mem::take(&mut self.scratch.later);
                let mut pick = later[0];
                pick.score = f64::NEG_INFINITY;
                for (i, cand) in later.iter().enumerate() {
                    // A pose equal to an earlier one scores the same and cannot win.
                    if same_pose_before(&later[..i], &cand.pose).is_some() {
                        continue;
                    }
                    let g = self.gain(&cand.pose, k, &rw, None, &mut cache) - price * cand.step_m;
                    evaluations += 1;
                    if g > pick.score {
                        pick = *cand;
                        pick.score = g;
                    }
                }
                self.scratch.later = later;
                p += self.gain(&pick.pose, k, &rw, Some(&mut q), &mut cache);
                for (r, qi) in rw.iter_mut().zip(&q) {
                    *r *= 1.0 - qi;
                }
                spent += pick.step_m;
                cost += price * pick.step_m;
                plan.push(pick);
            }
            let total = if beam > 1 {
                let end = plan[plan.len() - 1].pose.c_ne_m;
                p - cost + self.lookahead(&end)
            } else {
                0.0
            };
            if best_plan.is_empty() || total > best_total {
                best_total = total;
                best_plan.clear();
                best_plan.extend_from_slice(&plan);
            }
        }

        // The later frames' miss products, then refine the first pose against them.
        let mut rest = std::mem::take(&mut self.scratch.rest);
        rest.fill(1.0);
        for (k, cand) in best_plan.iter().enumerate().skip(1) {
            rw.fill(1.0);
            self.gain(&cand.pose, k as u32 + 1, &rw, Some(&mut q), &mut cache);
            for (r, qi) in rest.iter_mut().zip(&q) {
                *r *= 1.0 - qi;
            }
        }
        for (r, (w, rs)) in rw.iter_mut().zip(self.scratch.w.iter().zip(&rest)) {
            *r = w * rs;
        }
        let later_energy: f64 = best_plan.iter().skip(1).map(|c| c.step_m).sum();
        let second = best_plan.get(1).map(|c| c.pose.c_ne_m);
        // Objective of a first pose, the rest fixed: sum w (1 - (1 - q1) R) =
        // sum w (1 - R) + sum w R q1.
        let base: f64 = self
            .scratch
            .w
            .iter()
            .zip(&rest)
            .map(|(w, r)| w * (1.0 - r))
            .sum();
        let lookahead_first = horizon == 1 && cfg.lookahead_weight > 0.0;
        let score_of = |planner: &Self, pose: &Pose, rw: &[f64], cache: &mut UpsilonCache| {
            let d = (pose.c_ne_m - start.c_ne_m).norm();
            let mut s = base + planner.gain(pose, 1, rw, None, cache) - price * d;
            if lookahead_first {
                s += planner.lookahead(&pose.c_ne_m);
            }
            (s, d)
        };
        let mut best = best_plan[0].pose;
        let (mut best_score, _) = score_of(self, &best, &rw, &mut cache);
        evaluations += 1;
        let mut dc = radius1 / 4.0;
        let mut dpsi = self.config.refine_gimbal_step_rad;
        for _ in 0..cfg.refine_rounds {
            let mut improved = false;
            let probes = [
                (Vector2::new(dc, 0.0), 0.0, 0.0),
                (Vector2::new(-dc, 0.0), 0.0, 0.0),
                (Vector2::new(0.0, dc), 0.0, 0.0),
                (Vector2::new(0.0, -dc), 0.0, 0.0),
                (Vector2::zeros(), dpsi, 0.0),
                (Vector2::zeros(), -dpsi, 0.0),
                (Vector2::zeros(), 0.0, dpsi),
                (Vector2::zeros(), 0.0, -dpsi),
            ];
            for (dc_ne, da, db) in probes {
                if dc_ne.norm() > 0.0 && radius1 <= 0.0 {
                    continue;
                }
                if (da != 0.0 || db != 0.0) && !self.move_gimbal {
                    continue;
                }
                let c = clamp_to_disk(best.c_ne_m + dc_ne, &start.c_ne_m, radius1);
                let d1 = (c - start.c_ne_m).norm();
                if let Some(c2) = second {
                    // The rest of the plan must stay reachable within the step and budget.
                    let d2 = (c2 - c).norm();
                    let old_d2 = best_plan[1].step_m;
                    if d2 > self.step_cap_m + 1e-9
                        || d1 + later_energy - old_d2 + d2 > energy + 1e-9
                    {
                        continue;
                    }
                }
                let want = (best.pan_rad + da, best.tilt_rad + db);
                let (pan_rad, tilt_rad) = self.gimbal_toward(want, (start.pan_rad, start.tilt_rad));
                let probe = Pose {
                    c_ne_m: c,
                    pan_rad,
                    tilt_rad,
                };
                let (s, _) = score_of(self, &probe, &rw, &mut cache);
                evaluations += 1;
                if s > best_score + 1e-12 {
                    best_score = s;
                    best = probe;
                    improved = true;
                }
            }
            if !improved {
                dc *= 0.5;
                dpsi *= 0.5;
            }
        }
        let p_det = base + self.gain(&best, 1, &rw, None, &mut cache);

        self.scratch.first = first;
        self.scratch.cache = cache;
        self.scratch.rw = rw;
        self.scratch.q = q;
        self.scratch.rest = rest;
        self.scratch.plan = plan;
        self.scratch.best_plan = best_plan;
        PlanOutput {
            pose: best,
            displacement_m: (best.c_ne_m - start.c_ne_m).norm(),
            p_det,
            evaluations,
        }
    }

    /// The frame-1 candidate poses of `situation` (after the same gathering and aim draw as
    /// [`Planner::plan`] with the same `rng` state), for tests and diagnostics.
    pub fn candidates<R: Rng + ?Sized>(
        &mut self,
        situation: &Situation<'_>,
        rng: &mut R,
    ) -> Vec<Pose> {
        let (_, _, radius1) = self.prepare(situation, rng);
        self.fill_candidates(&situation.pose, radius1, 1, true);
        self.scratch.first.iter().map(|c| c.pose).collect()
    }
}

/// The index of a candidate among `earlier` of the same position with the same pose. The
/// candidates of one position are contiguous, so the search stops at the first other one.
fn same_pose_before(earlier: &[Candidate], pose: &Pose) -> Option<usize> {
    earlier
        .iter()
        .enumerate()
        .rev()
        .take_while(|(_, o)| o.pose.c_ne_m == pose.c_ne_m)
        .find(|(_, o)| o.pose == *pose)
        .map(|(j, _)| j)
}

/// The point of the closed disk of `radius` around `centre` nearest to `p`.
fn clamp_to_disk(p: Vector2<f64>, centre: &Vector2<f64>, radius: f64) -> Vector2<f64> {
    let d = p - centre;
    let n = d.norm();
    if n <= radius {
        p
    } else {
        centre + d * (radius.max(0.0) / n)
    }
}

/// The controller a configuration selects: the paper's gradient controller or the search
/// planner, behind one step.
#[derive(Debug, Clone)]
pub enum Steering {
    /// The gradient controller on the followed estimate.
    Gradient(crate::controller::Controller),
    /// The search planner on the whole belief.
    Search(Box<Planner>),
}

impl Steering {
    /// The steering `controller.kind` selects.
    pub fn new(
        controller: &ControllerConfig,
        camera: &Camera,
        detection: DetectionModel,
        altitude_m: f64,
        process: &Gaussian2,
    ) -> Result<Self, ControllerError> {
        Ok(match controller.kind {
            crate::controller::ControllerKind::Gradient => Self::Gradient(
                crate::controller::Controller::new(*controller, camera, altitude_m)?,
            ),
            crate::controller::ControllerKind::Search => Self::Search(Box::new(Planner::new(
                controller, camera, detection, altitude_m, process,
            )?)),
        })
    }

    /// The pan/tilt limits in force.
    pub fn limits(&self) -> &GimbalLimits {
        match self {
            Self::Gradient(c) => c.limits(),
            Self::Search(p) => p.limits(),
        }
    }

    /// Replace the per-frame planar displacement limit, metres (`None`: only the energy
    /// budget and, for the planner, `G_c (tau_max + 1)` limit it).
    pub fn set_max_step_m(&mut self, max_step_m: Option<f64>) {
        match self {
            Self::Gradient(c) => c.set_max_step_m(max_step_m),
            Self::Search(p) => p.set_max_step_m(max_step_m),
        }
    }

    /// The camera's mount: its gimbal limits ([`GimbalLimits::for_mount`]) and, for the
    /// planner, its footprints ([`Planner::set_mount`]).
    pub fn set_mount(&mut self, mount: Mount) {
        match self {
            Self::Gradient(c) => c.set_mount(mount),
            Self::Search(p) => p.set_mount(mount),
        }
    }

    /// Frames the energy budget must last when the caller does not count them (the planner's
    /// `energy_frames`; `None` for the gradient controller).
    pub fn energy_frames(&self) -> Option<u32> {
        match self {
            Self::Gradient(_) => None,
            Self::Search(p) => Some(p.config().energy_frames),
        }
    }

    /// One frame of control from `situation`: the gradient controller follows `followed_ne_m`
    /// (and ignores the belief), the planner plans on the belief.
    pub fn step<R: Rng + ?Sized>(
        &mut self,
        situation: &Situation<'_>,
        followed_ne_m: &Vector2<f64>,
        rng: &mut R,
    ) -> ControlOutput {
        match self {
            Self::Gradient(c) => c.step(
                &situation.pose,
                followed_ne_m,
                situation.residual_energy_m,
                rng,
            ),
            Self::Search(p) => {
                let out = p.plan(situation, rng);
                ControlOutput {
                    pose: out.pose,
                    iterations: out.evaluations,
                    displacement_m: out.displacement_m,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
