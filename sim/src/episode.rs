//! One Monte Carlo episode (`docs/experiments.md`): the frame loop that couples the truth, the sensors,
//! the particle filter and the controller for one strategy in one world.

use crate::experiment::{EpisodeEnd, EstimateKind, ExperimentConfig, Scenario, Strategy};
use crate::world::{estimator_rngs, World};
use nalgebra::{Vector2, Vector3};
use radiovis::controller::ControlOutput;
use radiovis::estimator::{
    Estimate, ParticleFilter, RfLikelihood, VisualLikelihood, VisualObservation,
};
use radiovis::models::{CameraView, EnergyBudget, Gaussian2, PathLoss, Pose};
use radiovis::planner::{Belief, Situation, Steering};

/// What one episode produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    /// 0-based frame of the first detection.
    pub t_d: Option<u32>,
    /// The residual energy reached 0.
    pub out_of_energy: bool,
    /// Energy flown, metres.
    pub energy_used_m: f64,
    /// Residual energy at the end (`inf` without a limit), metres.
    pub residual_energy_m: f64,
    /// Frames run.
    pub frames: u32,
    /// Localisation error of the controller's estimate at each frame run, metres.
    pub error_m: Vec<f64>,
    /// The focal length of this world, metres.
    pub focal_m: f64,
    /// Filter re-initialisations (total weight underflow).
    pub reinitialisations: u64,
    /// Frames run after the first detection.
    pub frames_after_detection: u32,
    /// Of those, the frames in which the target was detected again.
    pub detections_after_detection: u32,
}

impl EpisodeResult {
    /// Root-mean-square localisation error over the frames run, metres.
    pub fn rmse_m(&self) -> f64 {
        let n = self.error_m.len().max(1) as f64;
        (self.error_m.iter().map(|e| e * e).sum::<f64>() / n).sqrt()
    }
}

/// Per-frame record for callers that want to watch (plots, debugging).
#[derive(Debug, Clone, Copy)]
pub struct FrameRecord {
    /// Frame index.
    pub t: u32,
    /// True target position.
    pub target_ne_m: Vector2<f64>,
    /// Pose during the frame's exposure.
    pub pose: Pose,
    /// The filter's estimate after the update.
    pub estimate: Estimate,
    /// The target was detected in this frame.
    pub detected: bool,
}

/// Run `strategy` of `scenario` in `world`.
pub fn run_episode(
    cfg: &ExperimentConfig,
    scenario: &Scenario,
    strategy: &Strategy,
    world: &World,
    observe: impl FnMut(&FrameRecord, &ParticleFilter),
) -> EpisodeResult {
    run_episode_replica(cfg, scenario, strategy, world, 0, observe)
}

/// [`run_episode`] with the estimator draws of `replica` ([`estimator_rngs`]; 0 is the Monte
/// Carlo's own).
pub fn run_episode_replica(
    cfg: &ExperimentConfig,
    scenario: &Scenario,
    strategy: &Strategy,
    world: &World,
    replica: u64,
    mut observe: impl FnMut(&FrameRecord, &ParticleFilter),
) -> EpisodeResult {
    let h = cfg.world.altitude_m;
    let camera = cfg.camera.with_focal(world.focal_m);
    let truth = cfg.radio.truth();
    let path_loss_hat = PathLoss {
        kappa_dbm: world.kappa_hat_dbm,
        exponent: world.exponent_hat,
        d0_m: truth.path_loss.d0_m,
    };
    let visual_mode = cfg.visual_mode(scenario);
    let (mut filter_rng, mut control_rng) = estimator_rngs(cfg.seed, world.test, replica);
    let prior = Gaussian2::from_rows(world.prior_mean_ne_m, cfg.filter.prior_cov_m2)
        .expect("validated prior");
    let process = Gaussian2::from_rows(
        Vector2::from(cfg.filter.process_mean_m),
        cfg.filter.process_cov_m2,
    )
    .expect("validated process model");
    let mut filter = ParticleFilter::new(cfg.filter.core(), prior, process, &mut filter_rng)
        .expect("validated filter");
    let mut ctl_cfg = cfg.controller;
    if !strategy.move_platform {
        ctl_cfg.gain_position = 0.0;
    }
    if !strategy.move_gimbal {
        ctl_cfg.gain_gimbal = 0.0;
    }
    let mut steering =
        Steering::new(&ctl_cfg, &camera, cfg.detection, h, &process).expect("validated controller");
    steering.set_mount(cfg.camera.mount);
    let mut pose = Pose::nadir(world.uav_start_ne_m);
    let mut energy = scenario
        .energy_m
        .map_or_else(EnergyBudget::unlimited, EnergyBudget::new);
    let mut result = EpisodeResult {
        t_d: None,
        out_of_energy: false,
        energy_used_m: 0.0,
        residual_energy_m: energy.residual_m(),
        frames: 0,
        error_m: Vec::with_capacity(cfg.frames as usize),
        focal_m: world.focal_m,
        reinitialisations: 0,
        frames_after_detection: 0,
        detections_after_detection: 0,
    };
    let mut rssi = Vec::with_capacity(strategy.receivers);

    for t in 0..cfg.frames {
        let ti = t as usize;
        let target = world.target_ne_m[ti];
        let view = CameraView::from_pose_on(cfg.camera.mount, camera, &pose, h);
        let c_ned = view.position_ned_m();

        // Radio: every T_RF frames, from the true 3D distance.
        rssi.clear();
        if t % cfg.radio.period_frames == 0 {
            let d = (Vector3::new(target.x, target.y, 0.0) - c_ned).norm();
            let noise = world.radio_noise_at(ti);
            rssi.extend(
                noise[..strategy.receivers]
                    .iter()
                    .map(|&n| truth.rssi_with_noise(d, n)),
            );
        }

        // Camera: a Bernoulli(Upsilon) detection if the target is in the FoV.
        let detected = view.project_ground(&target).and_then(|px| {
            let in_fov = camera.contains_px(px.x, px.y);
            let p_d = cfg
                .detection
                .probability(view.distance_to_ground_m(&target), camera.focal_m);
            (in_fov && world.detect_u[ti] < p_d).then_some(px)
        });
        let observation = match detected {
            Some(px) => {
                let noisy = px + cfg.camera.pixel_sigma_px * world.pixel_noise[ti];
                VisualObservation::Hit {
                    u_px: noisy.x.clamp(0.0, camera.width_px),
                    v_px: noisy.y.clamp(0.0, camera.height_px),
                }
            }
            None => VisualObservation::Miss,
        };

        // Filter: predict, update with what this frame brought, resample, estimate.
        let rf = (strategy.fuse_rf && !rssi.is_empty())
            .then(|| RfLikelihood::new(c_ned, path_loss_hat, world.sigma_hat_db, &rssi));
        let visual = strategy
            .fuse_visual
            .then(|| VisualLikelihood::new(view, cfg.detection, observation, visual_mode));
        let (estimate, _) = filter.step(&(rf, visual), &mut filter_rng);
        let fed = match scenario.estimate.unwrap_or(cfg.filter.estimate) {
            EstimateKind::Map => estimate.map_ne_m,
            EstimateKind::Mean => estimate.mean_ne_m,
        };
        result.error_m.push((fed - target).norm());
        if result.t_d.is_some() {
            result.frames_after_detection += 1;
            result.detections_after_detection += u32::from(detected.is_some());
        } else if detected.is_some() {
            result.t_d = Some(t);
        }
        observe(
            &FrameRecord {
                t,
                target_ne_m: target,
                pose,
                estimate,
                detected: detected.is_some(),
            },
            &filter,
        );

        // Control, within the residual energy.
        let ControlOutput {
            pose: next,
            displacement_m,
            ..
        } = {
            let (north, east) = filter.particles();
            let situation = Situation {
                pose,
                belief: Belief {
                    north,
                    east,
                    weights: filter.weights(),
                },
                residual_energy_m: energy.residual_m(),
                frames_left: Some(cfg.frames - t - 1),
                tracking: result.t_d.is_some(),
            };
            steering.step(&situation, &fed, &mut control_rng)
        };
        energy.spend(displacement_m);
        pose = next;
        if energy.is_limited() && energy.is_exhausted() {
            result.out_of_energy = true;
        }
        result.frames = t + 1;
        if result.t_d.is_some() && scenario.episode == EpisodeEnd::Stop {
            break;
        }
    }
    result.energy_used_m = energy.used_m();
    result.residual_energy_m = energy.residual_m();
    result.reinitialisations = filter.stats().reinitialisations;
    result
}
