//! End-to-end episodes: one Monte Carlo world flown by the real radiovis service against the
//! SITL over loopback UDP, both in this process (`docs/sitl.md`).
//!
//! [`setup`] turns a world of an experiment (UAV start, target start and path, prior mean,
//! focal length, calibrated radio model, noise and detection draws) into a [`SitlConfig`] that
//! hides that target and a service [`Config`] that searches for it with the experiment's filter
//! and controller. [`run`] binds the SITL on OS-chosen loopback ports, points the service's
//! links at them, lets the service take off by itself (`auto_start`), and records the belief
//! of every camera frame from the service's [`Status`]. The SITL holds the world until the
//! vehicle is at the search altitude, so frame 0 is the Monte Carlo's frame 0; it stops after
//! `frames` frames, or at the first detection for `stop` episodes. The outcome is an
//! [`EpisodeResult`], the Monte Carlo's own record, so `sitl-batch` writes the same
//! `summary.json`.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::Vector2;
use serde::Serialize;
use tokio::sync::{oneshot, watch};

use crate::episode::EpisodeResult;
use crate::experiment::{EpisodeEnd, EstimateKind, ExperimentConfig, Scenario, Strategy};
use crate::sitl::{Sitl, SitlAutopilot, SitlConfig, SitlReport, TruthRow};
use crate::world::World;
use radiovis::config::{Config, FilterSection, StopAction};
use radiovis::controller::{ConstraintMode, ControllerConfig};
use radiovis::mavlink::link::Endpoint;
use radiovis::mavlink::AutopilotKind;
use radiovis::models::{EnergyBudget, Mount};
use radiovis::planner::SearchConfig;
use radiovis::service::{self, supervisor::Phase, RunOptions, Status};

/// What the service believed after one camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEstimate {
    /// The frame.
    pub frame_seq: u32,
    /// MAP estimate, north/east metres.
    pub map_ne_m: [f64; 2],
    /// Mean estimate, north/east metres.
    pub mean_ne_m: [f64; 2],
    /// Covariance `[nn, ne, ee]`, m^2.
    pub cov_m2: [f64; 3],
    /// A sample of the particles (see [`Status::particles_ne_m`]).
    pub particles_ne_m: Arc<[[f64; 2]]>,
    /// Energy used under control so far, metres.
    pub energy_used_m: f64,
}

impl FrameEstimate {
    fn from_status(s: &Status) -> Option<Self> {
        Some(Self {
            frame_seq: s.last_frame_seq?,
            map_ne_m: s.map_ne_m?,
            mean_ne_m: s.mean_ne_m?,
            cov_m2: s.cov_m2?,
            particles_ne_m: s.particles_ne_m.clone(),
            energy_used_m: s.energy_used_m,
        })
    }

    /// The estimate the controller follows.
    pub fn followed(&self, kind: EstimateKind) -> Vector2<f64> {
        Vector2::from(match kind {
            EstimateKind::Map => self.map_ne_m,
            EstimateKind::Mean => self.mean_ne_m,
        })
    }

    /// Belief spread `sqrt(trace cov)`, metres.
    pub fn spread_m(&self) -> f64 {
        (self.cov_m2[0] + self.cov_m2[2]).max(0.0).sqrt()
    }
}

/// Simulation time allowed for arming and take-off before frame 0, seconds.
const TAKEOFF_ALLOWANCE_S: f64 = 60.0;

/// The wall-clock time an episode of `exp` at `speedup` may take at most: take-off, every
/// frame, and a margin.
pub fn wall_limit(exp: &ExperimentConfig, speedup: f64) -> Duration {
    let sim_s = TAKEOFF_ALLOWANCE_S + f64::from(exp.frames) * exp.e2e.frame_period_s;
    Duration::try_from_secs_f64(sim_s / speedup + 30.0).unwrap_or(Duration::MAX)
}

/// A spawned task that is aborted when dropped, so no error path leaves one running.
struct Task<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for Task<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

impl<T> std::future::Future for Task<T> {
    type Output = Result<T, tokio::task::JoinError>;
    fn poll(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Self::Output> {
        std::pin::Pin::new(&mut self.0).poll(cx)
    }
}

/// The two configurations of one end-to-end episode.
#[derive(Debug, Clone)]
pub struct EpisodeSetup {
    /// The SITL (its links are replaced by [`run`]).
    pub sitl: SitlConfig,
    /// The service (its links are replaced by [`run`]).
    pub service: Config,
    /// Which estimate is scored (and followed).
    pub estimate: EstimateKind,
    /// The world's focal length, metres.
    pub focal_m: f64,
    /// Frames `T_W`.
    pub frames: u32,
    /// How the service runs (e.g. a tlog to record). Default: nothing recorded.
    pub run_options: RunOptions,
}

/// The SITL and service configurations that fly `strategy` of `scenario` in `world`, with the
/// SITL at `speedup`. Only strategies the service can fly are accepted: one receiver, RF and
/// camera fused (the service always fuses both), either gain possibly zero.
pub fn setup(
    exp: &ExperimentConfig,
    scenario: &Scenario,
    strategy: &Strategy,
    world: &World,
    speedup: f64,
) -> anyhow::Result<EpisodeSetup> {
    anyhow::ensure!(
        strategy.fuse_rf && strategy.fuse_visual && strategy.receivers == 1,
        "the service fuses one receiver's RSSI and the camera: only RF+V strategies \
         (optionally with :G_c=0 or :G_psi=0) can run end to end"
    );
    anyhow::ensure!(
        exp.max_receivers() == 1,
        "the experiment's worlds draw RSSI noise for {} receivers per frame, the SITL for one: \
         run one row alone (batch::single_row)",
        exp.max_receivers()
    );
    anyhow::ensure!(
        speedup.is_finite() && speedup > 0.0 && speedup <= 1000.0,
        "speed-up {speedup}: must be in (0, 1000]"
    );
    let e2e = &exp.e2e;
    let h = exp.world.altitude_m;

    let mut sitl = SitlConfig {
        autopilot: SitlAutopilot::Simulated(AutopilotKind::ArduPilot),
        speedup,
        seed: exp.seed,
        max_frames: Some(exp.frames),
        stop_on_detection: scenario.episode == EpisodeEnd::Stop,
        physics_rate_hz: e2e.physics_rate_hz,
        ..SitlConfig::default()
    };
    sitl.links.gcs_link = None;
    sitl.vehicle.start_ne_m = world.uav_start_ne_m.into();
    sitl.vehicle.max_speed_mps = e2e.max_speed_mps;
    sitl.vehicle.max_accel_mps2 = e2e.max_accel_mps2;
    sitl.vehicle.position_gain_per_s = e2e.position_gain_per_s;
    sitl.vehicle.climb_rate_mps = e2e.climb_rate_mps;
    sitl.gimbal.max_rate_rps = e2e.gimbal_rate_rps;
    sitl.world.target_start_ne_m = world.target_start_ne_m.into();
    sitl.world.target_drift_m = exp.world.target_drift_m;
    sitl.world.target_step_cov_m2 = exp.world.target_step_cov_m2;
    sitl.world.test = world.test;
    sitl.world.start_altitude_m = Some(h);
    let truth = exp.radio.truth();
    sitl.radio.kappa_dbm = truth.path_loss.kappa_dbm;
    sitl.radio.exponent = truth.path_loss.exponent;
    sitl.radio.d0_m = truth.path_loss.d0_m;
    sitl.radio.sigma_db = truth.sigma_db;
    sitl.receiver.rf_period_frames = exp.radio.period_frames;
    sitl.receiver.receivers = 1;
    sitl.camera = exp.camera.with_focal(world.focal_m);
    sitl.detector.frame_period_s = e2e.frame_period_s;
    sitl.detector.pixel_sigma_px = exp.camera.pixel_sigma_px;
    sitl.detection = exp.detection;

    let mut service = Config::default();
    service.service.seed = service_seed(exp.seed, world.test, 0);
    service.service.status_period_s = 3600.0;
    service.autopilot.kind = Some(AutopilotKind::ArduPilot);
    service.autopilot.auto_start = true;
    // The service is stopped after the SITL has ended the episode: no autopilot is left to
    // switch to its hold mode (the service would wait `stop_timeout_s` for it and warn), so
    // it leaves a hold setpoint.
    service.autopilot.on_stop = StopAction::Setpoint;
    service.sensors.frame_period_s = e2e.frame_period_s;
    // The sensors' clocks are simulation time, `speedup` times faster than the service's: an
    // RSSI interval of simulation time must not look like a jump into the future.
    let rf_interval_s = e2e.frame_period_s * f64::from(exp.radio.period_frames);
    service.sensors.max_future_s = service.sensors.max_future_s.max(5.0 + rf_interval_s);
    // The camera failsafe (RF-only steps that also move the UAV) must not fire before frame 0
    // (take-off, up to TAKEOFF_ALLOWANCE_S of simulation time) nor between frames.
    service.sensors.camera_timeout_s = service
        .sensors
        .camera_timeout_s
        .max((TAKEOFF_ALLOWANCE_S + 2.0 * e2e.frame_period_s) / speedup);
    service.mission.altitude_m = h;
    service.mission.energy_budget_m = scenario.energy_m;
    service.mission.geofence_north_m = [-1e4, 1e4];
    service.mission.geofence_east_m = [-1e4, 1e4];
    service.mission.max_speed_mps = e2e.max_speed_mps;
    // The service ramps its gimbal commands at this rate over its own clock, which runs
    // `speedup` times slower than the SITL's gimbal: at the SITL's rate the ramp would allow
    // 0.3 rad per 3 s frame at speed-up 20 where the Monte Carlo's gimbal turns at once. (The
    // per-frame cap, rate x frame period, stays far above the pan/tilt box either way.)
    service.mission.max_gimbal_rate_rps = e2e.gimbal_rate_rps * speedup;
    service.camera = sitl.camera;
    service.detection = exp.detection;
    service.radio.kappa_dbm = world.kappa_hat_dbm;
    service.radio.exponent = world.exponent_hat;
    service.radio.d0_m = truth.path_loss.d0_m;
    service.radio.sigma_db = world.sigma_hat_db;
    let estimate = scenario.estimate.unwrap_or(exp.filter.estimate);
    service.filter = FilterSection {
        prior_mean_m: world.prior_mean_ne_m.into(),
        visual_likelihood: scenario
            .visual_likelihood
            .unwrap_or(exp.filter.visual_likelihood),
        estimate,
        ..exp.filter.clone()
    };
    let c = &exp.controller;
    service.controller = ControllerConfig {
        // The Monte Carlo's planner knows the frames left of its T_W; the service counts them
        // against `energy_frames`.
        search: SearchConfig {
            energy_frames: exp.frames,
            ..c.search
        },
        gain_position: if strategy.move_platform {
            c.gain_position
        } else {
            0.0
        },
        gain_gimbal: if strategy.move_gimbal {
            c.gain_gimbal
        } else {
            0.0
        },
        // The service projects; its step limits come from the speed and rate limits above.
        constraints: ConstraintMode::Projection,
        max_step_m: None,
        max_gimbal_step_rad: None,
        ..*c
    };
    Ok(EpisodeSetup {
        sitl,
        service,
        estimate,
        focal_m: world.focal_m,
        frames: exp.frames,
        run_options: RunOptions::default(),
    })
}

/// The service's filter seed for world `test` of master seed `seed`, estimator replica
/// `replica` (0 by default; others fly the same world with other filter draws). Distinct from
/// the Monte Carlo's streams.
pub fn service_seed(seed: u64, test: u64, replica: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ test ^ replica.wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// One progress sample of a running episode.
#[derive(Debug, Clone)]
pub struct Progress {
    /// Wall-clock seconds since the start.
    pub wall_s: f64,
    /// The service's phase.
    pub phase: Phase,
    /// The latest camera frame's ground truth (None before the world starts).
    pub truth: Option<TruthRow>,
    /// The service's belief after its latest frame.
    pub estimate: Option<FrameEstimate>,
    /// Distance of the followed estimate from the target at that frame, metres.
    pub error_m: Option<f64>,
    /// Residual energy, metres (`inf` without a budget).
    pub residual_energy_m: f64,
}

/// What an end-to-end episode produced.
#[derive(Debug, Clone)]
pub struct E2eEpisode {
    /// The Monte Carlo's record of the episode.
    pub result: EpisodeResult,
    /// Ground truth per camera frame.
    pub truth: Vec<TruthRow>,
    /// The service's belief per frame (None where it processed no frame of that number).
    pub estimates: Vec<Option<FrameEstimate>>,
    /// The service's final status.
    pub status: Status,
    /// The service's configuration as flown (its links those of the episode).
    pub config: Config,
    /// The SITL's report.
    pub sitl: SitlReport,
    /// Wall-clock seconds.
    pub wall_s: f64,
}

/// Run one episode: the SITL and the service over loopback UDP until the SITL stops (frames
/// run out, or the first detection of a `stop` episode). `progress` is called every
/// `progress_period` of wall-clock time. Fails if the SITL has not finished within `limit`.
pub async fn run(
    setup: EpisodeSetup,
    limit: Duration,
    progress_period: Duration,
    mut progress: impl FnMut(&Progress) + Send,
) -> anyhow::Result<E2eEpisode> {
    let started = Instant::now();
    let EpisodeSetup {
        mut sitl,
        mut service,
        estimate,
        focal_m,
        frames,
        run_options,
    } = setup;
    // Each link on its own OS-chosen loopback port.
    let any_port = Endpoint::UdpIn(SocketAddr::from(([127, 0, 0, 1], 0)));
    sitl.links.autopilot_link = any_port.clone();
    sitl.links.sensors_link = Some(any_port);
    let sim = Sitl::bind(sitl).await?;
    let addrs = sim.local_addrs();
    let (ap, sensors) = (
        addrs.autopilot.context("SITL autopilot socket")?,
        addrs.sensors.context("SITL sensors socket")?,
    );
    service.links.autopilot = Endpoint::UdpOut(ap);
    service.links.sensors = Some(Endpoint::UdpOut(sensors));
    service.links.gcs = None;
    service
        .validate("end-to-end episode")
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let config = service.clone();
    let budget = service.mission.energy_budget_m;
    let prior_mean = Vector2::from(service.filter.prior_mean_m);

    let (status_tx, mut status_rx) = watch::channel(Status::initial());
    let status_view = status_rx.clone();
    let (stop_service, stop_rx) = oneshot::channel::<()>();
    let mut service_task = Task(tokio::spawn(service::run_with_status(
        service,
        run_options,
        async move {
            let _ = stop_rx.await;
        },
        status_tx,
    )));

    // Every frame's belief, as the service publishes it.
    let estimates: Arc<Mutex<Vec<FrameEstimate>>> = Arc::default();
    let recorder = {
        let estimates = estimates.clone();
        Task(tokio::spawn(async move {
            let mut last_seq = None;
            while status_rx.changed().await.is_ok() {
                let e = FrameEstimate::from_status(&status_rx.borrow_and_update());
                if let Some(e) = e.filter(|e| Some(e.frame_seq) != last_seq) {
                    last_seq = Some(e.frame_seq);
                    estimates.lock().expect("recorder lock").push(e);
                }
            }
        }))
    };

    let truth_rx = sim.subscribe_truth();
    let mut sitl_task = Task(tokio::spawn(sim.run(std::future::pending::<()>())));
    let mut ticker = tokio::time::interval(progress_period.max(Duration::from_millis(10)));
    ticker.tick().await;
    let deadline = tokio::time::Instant::now() + limit;
    let report = loop {
        tokio::select! {
            r = &mut sitl_task => break r.context("SITL task")??,
            r = &mut service_task => {
                let status = r.context("service task")??;
                anyhow::bail!("the service stopped before the SITL, in phase {:?}", status.phase);
            }
            _ = ticker.tick() => {
                let truth = *truth_rx.borrow();
                let (phase, latest) = {
                    let s = status_view.borrow();
                    (s.phase, FrameEstimate::from_status(&s))
                };
                let error_m = match (&truth, &latest) {
                    (Some(t), Some(e)) if t.frame_seq == e.frame_seq => {
                        Some((e.followed(estimate) - Vector2::from(t.target_ne_m)).norm())
                    }
                    _ => None,
                };
                let used = latest.as_ref().map_or(0.0, |e| e.energy_used_m);
                progress(&Progress {
                    wall_s: started.elapsed().as_secs_f64(),
                    phase,
                    truth,
                    estimate: latest,
                    error_m,
                    residual_energy_m: budget.map_or(f64::INFINITY, |b| (b - used).max(0.0)),
                });
            }
            _ = tokio::time::sleep_until(deadline) => {
                anyhow::bail!("the episode did not finish within {limit:?}");
            }
        }
    };
    // The last frame is on the wire when the SITL stops: let the service fuse it.
    if let Some(last) = report.frames.last().map(|t| t.frame_seq) {
        let mut view = status_view.clone();
        let fused = view.wait_for(|s| s.last_frame_seq.is_some_and(|q| q >= last));
        if tokio::time::timeout(Duration::from_secs(2), fused)
            .await
            .is_err()
        {
            tracing::warn!(
                frame_seq = last,
                "the service did not report the last frame"
            );
        }
    }
    let _ = stop_service.send(());
    let status = tokio::time::timeout(Duration::from_secs(10), &mut service_task)
        .await
        .context("the service did not stop within 10 s")?
        .context("service task")??;
    tokio::time::timeout(Duration::from_secs(5), recorder)
        .await
        .context("the recorder did not stop")?
        .context("recorder task")?;
    let recorded = std::mem::take(&mut *estimates.lock().expect("recorder lock"));

    if status.rf_only_steps > 0 {
        tracing::warn!(
            steps = status.rf_only_steps,
            "the camera failsafe ran RF-only steps: this episode is not the Monte Carlo's"
        );
    }
    let truth = report.frames.clone();
    let (result, per_frame) = score(
        &truth,
        recorded,
        &Scoring {
            estimate,
            prior_mean,
            budget,
            frames,
            focal_m,
        },
        &status,
        report.first_detection_frame,
    );
    Ok(E2eEpisode {
        result,
        truth,
        estimates: per_frame,
        status,
        config,
        sitl: report,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// What scoring an episode needs besides the records.
struct Scoring {
    estimate: EstimateKind,
    prior_mean: Vector2<f64>,
    budget: Option<f64>,
    frames: u32,
    focal_m: f64,
}

/// The Monte Carlo's record of an episode from the SITL's truth rows (row `k` is frame `k`)
/// and the beliefs recorded (by frame_seq; a frame whose belief was not seen is scored with the
/// latest one before it, and before any with the prior mean).
fn score(
    truth: &[TruthRow],
    recorded: Vec<FrameEstimate>,
    s: &Scoring,
    status: &Status,
    first_detection: Option<u32>,
) -> (EpisodeResult, Vec<Option<FrameEstimate>>) {
    let mut per_frame: Vec<Option<FrameEstimate>> = vec![None; truth.len()];
    for e in recorded {
        if let Some(slot) = per_frame.get_mut(e.frame_seq as usize) {
            *slot = Some(e);
        }
    }
    let mut followed = s.prior_mean;
    let error_m = truth
        .iter()
        .zip(&per_frame)
        .map(|(t, e)| {
            if let Some(e) = e {
                followed = e.followed(s.estimate);
            }
            (followed - Vector2::from(t.target_ne_m)).norm()
        })
        .collect();
    let mut energy = s
        .budget
        .map_or_else(EnergyBudget::unlimited, EnergyBudget::new);
    energy.spend(status.energy_used_m);
    let t_d = first_detection.filter(|&t| t < s.frames);
    let after: Vec<&TruthRow> = truth
        .iter()
        .filter(|r| t_d.is_some_and(|t| r.frame_seq > t))
        .collect();
    let result = EpisodeResult {
        t_d,
        frames_after_detection: after.len() as u32,
        detections_after_detection: after.iter().filter(|r| r.detected).count() as u32,
        out_of_energy: energy.is_limited() && energy.is_exhausted(),
        energy_used_m: status.energy_used_m,
        residual_energy_m: energy.residual_m(),
        frames: truth.len() as u32,
        error_m,
        focal_m: s.focal_m,
        reinitialisations: status.reinitialisations,
    };
    (result, per_frame)
}

/// What the Monte Carlo predicts for one world: the detection frame over `replicas`
/// independent estimator draws ([`crate::world::estimator_rngs`]; replica 0 is the Monte
/// Carlo's own run), the world itself fixed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Prediction {
    /// Estimator replicas flown.
    pub replicas: usize,
    /// Replicas that detected the target within `T_W`.
    pub detected: usize,
    /// `detected / replicas`.
    pub detect_rate: f64,
    /// Median detection frame over all replicas (nearest rank, the lower middle), counting a
    /// miss as later than any frame (None: the median replica missed).
    pub t_d_p50: Option<u32>,
    /// 90th percentile of the detection frame, likewise (None: over 10 % missed).
    pub t_d_p90: Option<u32>,
    /// Detection frame per replica, replica 0 first.
    pub t_d: Vec<Option<u32>>,
}

/// `exp` with the camera on the SITL's gimbal: a roll-free yaw/pitch one
/// ([`Mount::YawPitch`], the attitude the service commands), for the Monte Carlo that predicts
/// or checks an end-to-end run. Its truth, filter and planner then see the footprints the SITL's
/// camera has.
pub fn as_flown(exp: &ExperimentConfig) -> ExperimentConfig {
    let mut flown = exp.clone();
    flown.camera.mount = Mount::YawPitch;
    flown
}

/// Run `strategy` of `scenario` in `world` with `replicas` estimator draws, the camera on the
/// SITL's gimbal ([`as_flown`]).
pub fn predict(
    exp: &ExperimentConfig,
    scenario: &Scenario,
    strategy: &Strategy,
    world: &World,
    replicas: usize,
) -> Prediction {
    use rayon::prelude::*;
    let exp = &as_flown(exp);
    let t_d: Vec<Option<u32>> = (0..replicas as u64)
        .into_par_iter()
        .map(|k| {
            crate::episode::run_episode_replica(exp, scenario, strategy, world, k, |_, _| {}).t_d
        })
        .collect();
    let mut sorted: Vec<u32> = t_d.iter().map(|t| t.unwrap_or(u32::MAX)).collect();
    sorted.sort_unstable();
    let quantile = |q: f64| {
        let i = ((q * replicas as f64).ceil() as usize).clamp(1, replicas.max(1)) - 1;
        sorted.get(i).copied().filter(|&t| t != u32::MAX)
    };
    let detected = t_d.iter().flatten().count();
    Prediction {
        replicas,
        detected,
        detect_rate: detected as f64 / replicas.max(1) as f64,
        t_d_p50: quantile(0.5),
        t_d_p90: quantile(0.9),
        t_d,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn row(k: u32, target: [f64; 2]) -> TruthRow {
        TruthRow {
            sim_time_s: 3.0 * f64::from(k),
            frame_seq: k,
            target_ne_m: target,
            uav_ned_m: [0.0, 0.0, -10.0],
            gimbal_pitch_rad: -std::f64::consts::FRAC_PI_2,
            gimbal_yaw_rad: 0.0,
            pan_rad: 0.0,
            tilt_rad: 0.0,
            detected: false,
            in_fov: false,
            upsilon: 0.0,
            rssi_dbm: None,
            uv: None,
        }
    }

    fn belief(k: u32, map: [f64; 2], mean: [f64; 2]) -> FrameEstimate {
        FrameEstimate {
            frame_seq: k,
            map_ne_m: map,
            mean_ne_m: mean,
            cov_m2: [9.0, 0.0, 16.0],
            particles_ne_m: Arc::from(Vec::new()),
            energy_used_m: 0.0,
        }
    }

    #[test]
    fn frames_are_scored_with_their_own_belief_or_the_latest_before() {
        let truth: Vec<TruthRow> = (0..4).map(|k| row(k, [f64::from(k), 0.0])).collect();
        // Frame 0 unseen (prior mean), 1 seen, 2 unseen (carries 1's), 3 seen; a stray
        // frame_seq beyond the truth is ignored.
        let recorded = vec![
            belief(1, [1.0, 3.0], [0.0, 0.0]),
            belief(3, [3.0, 0.0], [7.0, 0.0]),
            belief(9, [0.0, 0.0], [0.0, 0.0]),
        ];
        let mut status = Status::initial();
        status.energy_used_m = 120.0;
        let s = Scoring {
            estimate: EstimateKind::Map,
            prior_mean: Vector2::new(0.0, 4.0),
            budget: Some(100.0),
            frames: 4,
            focal_m: 0.05,
        };
        let (r, per_frame) = score(&truth, recorded, &s, &status, Some(2));
        assert_eq!(r.error_m, vec![4.0, 3.0, f64::hypot(1.0, 3.0), 0.0]);
        assert_eq!(per_frame.iter().filter(|e| e.is_some()).count(), 2);
        assert_eq!(r.t_d, Some(2));
        assert_eq!(r.frames, 4);
        assert!(r.out_of_energy && r.residual_energy_m == 0.0);
        // Scoring the mean instead, no budget, a detection after T_W does not count.
        let s = Scoring {
            estimate: EstimateKind::Mean,
            budget: None,
            frames: 2,
            ..s
        };
        let recorded = vec![
            belief(0, [0.0; 2], [0.0, 0.0]),
            belief(3, [0.0; 2], [7.0, 0.0]),
        ];
        let (r, per_frame) = score(&truth, recorded, &s, &status, Some(3));
        assert_eq!(r.error_m, vec![0.0, 1.0, 2.0, 4.0]);
        assert_eq!(r.t_d, None);
        assert!(!r.out_of_energy && r.residual_energy_m.is_infinite());
        assert_relative_eq!(per_frame[0].as_ref().unwrap().spread_m(), 5.0);
    }
}
