//! The estimator/controller loop of the service: keeps short histories of the vehicle position
//! and gimbal attitude, projects each camera frame with the attitude at its exposure, runs one
//! filter step and one controller step per frame, and produces the setpoints. Pure: service
//! time comes in as microseconds, randomness from a seeded generator it owns.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::Config;
use crate::estimator::{
    Estimate, EstimateKind, FilterError, ParticleFilter, RfLikelihood, VisualLikelihood,
    VisualMode, VisualObservation,
};
use crate::models::gimbal::gimbal_q_to_pan_tilt;
use crate::models::{Camera, CameraView, DetectionModel, EnergyBudget, Mount, PathLoss, Pose};
use crate::planner::{Belief, Situation, Steering};

/// The service commands roll-free yaw/pitch attitudes (`core::gimbal`, whatever gimbal
/// carries the camera), so its planner scores the footprints of that mount.
const MOUNT: Mount = Mount::YawPitch;

/// Time-stamped samples, oldest first, trimmed to a horizon.
#[derive(Debug, Clone)]
struct History<T> {
    horizon_us: u64,
    samples: VecDeque<(u64, T)>,
}

impl<T: Copy> History<T> {
    fn new(horizon_us: u64) -> Self {
        Self {
            horizon_us,
            samples: VecDeque::new(),
        }
    }

    fn push(&mut self, t_us: u64, value: T) {
        self.samples.push_back((t_us, value));
        while self
            .samples
            .front()
            .is_some_and(|(t, _)| t_us.saturating_sub(*t) > self.horizon_us)
        {
            self.samples.pop_front();
        }
    }

    /// The sample nearest to `t_us`.
    fn nearest(&self, t_us: u64) -> Option<T> {
        self.samples
            .iter()
            .min_by_key(|(t, _)| t.abs_diff(t_us))
            .map(|(_, v)| *v)
    }

    fn latest(&self) -> Option<T> {
        self.samples.back().map(|(_, v)| *v)
    }

    fn clear(&mut self) {
        self.samples.clear();
    }
}

/// Maps a sensor's clock to service time with the smallest observed `arrival - stamp` (the
/// clock offset plus the least transport latency).
#[derive(Debug, Clone, Copy, Default)]
pub struct ClockMap {
    offset_us: Option<i128>,
}

impl ClockMap {
    /// Record a sample stamped `remote_us` that arrived at service time `local_us`.
    pub fn observe(&mut self, remote_us: u64, local_us: u64) {
        let d = local_us as i128 - remote_us as i128;
        self.offset_us = Some(self.offset_us.map_or(d, |o| o.min(d)));
    }

    /// Forget the offset (the sender's clock restarted).
    pub fn reset(&mut self) {
        self.offset_us = None;
    }

    /// Service time of a remote stamp (the stamp itself when nothing was observed).
    pub fn to_local(&self, remote_us: u64) -> u64 {
        (remote_us as i128 + self.offset_us.unwrap_or(0)).max(0) as u64
    }
}

/// One RSSI sample with where the receiver was.
#[derive(Debug, Clone, Copy)]
struct RssiSample {
    rssi_dbm: f64,
    receiver_ned_m: Vector3<f64>,
}

/// What one filter + controller step fuses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameInput {
    /// A camera frame exposed at service time `exposure_us`; `hit` is the detection's
    /// normalised image position `(u, v)` in [0, 1]^2, or `None` for a miss.
    Camera {
        /// Exposure time, service time us.
        exposure_us: u64,
        /// The camera's frame sequence number.
        seq: u32,
        /// The detection, if any.
        hit: Option<(f64, f64)>,
    },
    /// No camera frame (camera failsafe): fuse only the RSSI that arrived, at `at_us`.
    RfOnly {
        /// Service time of the step, us.
        at_us: u64,
    },
}

impl FrameInput {
    /// Service time the step is projected at.
    pub fn time_us(&self) -> u64 {
        match *self {
            FrameInput::Camera { exposure_us, .. } => exposure_us,
            FrameInput::RfOnly { at_us } => at_us,
        }
    }

    /// The camera frame's sequence number.
    pub fn seq(&self) -> Option<u32> {
        match *self {
            FrameInput::Camera { seq, .. } => Some(seq),
            FrameInput::RfOnly { .. } => None,
        }
    }
}

/// The outcome of one filter + controller step.
#[derive(Debug, Clone, Copy)]
pub struct StepOutput {
    /// The belief after the update.
    pub estimate: Estimate,
    /// The estimate the controller followed, north/east metres.
    pub followed_ne_m: Vector2<f64>,
    /// The commanded pose: planar position and pan/tilt.
    pub pose: Pose,
    /// RSSI samples fused in this step.
    pub rssi_fused: usize,
    /// The filter re-initialised from the prior (total weight underflow).
    pub reinitialised: bool,
}

/// The per-frame estimator and controller state of the service.
#[derive(Debug)]
pub struct Tracker {
    camera: Camera,
    detection: DetectionModel,
    path_loss: PathLoss,
    sigma_db: f64,
    visual_mode: VisualMode,
    estimate_choice: EstimateKind,
    altitude_m: f64,
    filter: ParticleFilter,
    steering: Steering,
    /// Frames stepped (the planner's budget pacing counts them).
    frames: u32,
    rng: ChaCha8Rng,
    positions: History<Vector3<f64>>,
    gimbal: History<UnitQuaternion<f64>>,
    vehicle_yaw_rad: f64,
    rssi: Vec<RssiSample>,
    energy: EnergyBudget,
    last_flown_ne_m: Option<Vector2<f64>>,
    commanded: Option<Pose>,
    first_detection_seq: Option<u32>,
    last: Option<StepOutput>,
    frame_period_s: f64,
    max_speed_mps: f64,
}

impl Tracker {
    /// A tracker configured by `cfg`.
    pub fn new(cfg: &Config) -> Result<Self, FilterError> {
        Self::with_rng(cfg, ChaCha8Rng::seed_from_u64(cfg.service.seed))
    }

    /// [`Tracker::new`] with the filter's random generator given (it draws the prior, the
    /// predictions and the resampling).
    pub fn with_rng(cfg: &Config, mut rng: ChaCha8Rng) -> Result<Self, FilterError> {
        let (prior, process) = cfg.filter_models();
        let filter = ParticleFilter::new(cfg.filter.core(), prior, process, &mut rng)?;
        let mut steering = Steering::new(
            &cfg.controller_config(),
            &cfg.camera,
            cfg.detection,
            cfg.mission.altitude_m,
            &process,
        )
        .expect("validated controller configuration");
        steering.set_mount(MOUNT);
        let horizon_us = cfg.periods().history_us;
        Ok(Self {
            camera: cfg.camera,
            detection: cfg.detection,
            path_loss: cfg.path_loss(),
            sigma_db: cfg.radio.sigma_db,
            visual_mode: cfg.visual_mode(),
            estimate_choice: cfg.filter.estimate,
            altitude_m: cfg.mission.altitude_m,
            filter,
            steering,
            frames: 0,
            rng,
            positions: History::new(horizon_us),
            gimbal: History::new(horizon_us),
            vehicle_yaw_rad: 0.0,
            rssi: Vec::new(),
            energy: cfg
                .mission
                .energy_budget_m
                .map_or_else(EnergyBudget::unlimited, EnergyBudget::new),
            last_flown_ne_m: None,
            commanded: None,
            first_detection_seq: None,
            last: None,
            frame_period_s: cfg.sensors.frame_period_s,
            max_speed_mps: cfg.mission.max_speed_mps,
        })
    }

    /// A vehicle position at service time `t_us`; `engaged` counts the planar distance flown
    /// against the energy budget.
    pub fn on_position(&mut self, t_us: u64, position_ned_m: Vector3<f64>, engaged: bool) {
        let ne = position_ned_m.xy();
        if engaged {
            if let Some(prev) = self.last_flown_ne_m {
                self.energy.spend((ne - prev).norm());
            }
            self.last_flown_ne_m = Some(ne);
        } else {
            self.last_flown_ne_m = None;
        }
        self.positions.push(t_us, position_ned_m);
    }

    /// The vehicle's own horizontal speed limit, m/s (its autopilot's parameter): the per-frame
    /// step becomes `min(configured, vehicle) x frame period`, so the controller commands only
    /// poses the vehicle can reach within a frame. Returns the speed now in force.
    pub fn set_vehicle_speed_mps(&mut self, vehicle_mps: f64) -> f64 {
        let speed = self.max_speed_mps.min(vehicle_mps);
        self.steering
            .set_max_step_m(Some(speed * self.frame_period_s));
        speed
    }

    /// The latest reported gimbal attitude, earth frame.
    pub fn gimbal_attitude(&self) -> Option<UnitQuaternion<f64>> {
        self.gimbal.latest()
    }

    /// The vehicle heading, radians (for gimbal attitudes relative to the vehicle).
    pub fn on_vehicle_yaw(&mut self, yaw_rad: f64) {
        self.vehicle_yaw_rad = yaw_rad;
    }

    /// A gimbal attitude at service time `t_us` (earth frame or relative to the vehicle).
    pub fn on_gimbal(&mut self, t_us: u64, q: UnitQuaternion<f64>, earth_frame: bool) {
        let q_earth = if earth_frame {
            q
        } else {
            crate::models::gimbal::vehicle_relative_to_earth(&q, self.vehicle_yaw_rad)
        };
        self.gimbal.push(t_us, q_earth);
    }

    /// An RSSI sample received at service time `t_us`; fused with the next frame.
    pub fn on_rssi(&mut self, t_us: u64, rssi_dbm: f64) {
        if let Some(p) = self.positions.nearest(t_us) {
            self.rssi.push(RssiSample {
                rssi_dbm,
                receiver_ned_m: p,
            });
        }
    }

    /// RSSI samples waiting to be fused with the next step.
    pub fn rssi_pending(&self) -> usize {
        self.rssi.len()
    }

    /// The vehicle's position was reset (a consistent jump, as after an EKF reset): the next
    /// position starts a new flown segment, and the jump is not counted against the energy.
    pub fn position_reset(&mut self) {
        self.last_flown_ne_m = None;
    }

    /// Forget the vehicle's state (autopilot reboot), including the last commanded pose.
    pub fn reset_vehicle(&mut self) {
        self.positions.clear();
        self.last_flown_ne_m = None;
        self.rssi.clear();
        self.commanded = None;
        self.last = None;
    }

    /// Forget the gimbal attitude history (the gimbal restarted).
    pub fn reset_gimbal(&mut self) {
        self.gimbal.clear();
    }

    /// Whether a vehicle position is known.
    pub fn has_position(&self) -> bool {
        self.positions.latest().is_some()
    }

    /// Latest vehicle position, NED metres.
    pub fn position(&self) -> Option<Vector3<f64>> {
        self.positions.latest()
    }

    /// The energy bookkeeping.
    pub fn energy(&self) -> &EnergyBudget {
        &self.energy
    }

    /// The filter.
    pub fn filter(&self) -> &ParticleFilter {
        &self.filter
    }

    /// frame_seq of the first detection.
    pub fn first_detection_seq(&self) -> Option<u32> {
        self.first_detection_seq
    }

    /// The last step's output.
    pub fn last(&self) -> Option<&StepOutput> {
        self.last.as_ref()
    }

    /// The camera view at service time `t_us`: vehicle position and gimbal attitude nearest to
    /// it (the last commanded pan/tilt, or nadir, when no gimbal attitude has been reported).
    fn view_at(&self, t_us: u64) -> Option<CameraView> {
        let c = self.positions.nearest(t_us)?;
        Some(match self.gimbal.nearest(t_us) {
            Some(q) => CameraView::from_gimbal_attitude(self.camera, c, &q),
            None => {
                let pose = self.commanded.unwrap_or(Pose::nadir(c.xy()));
                let pose = Pose {
                    c_ne_m: c.xy(),
                    ..pose
                };
                CameraView::from_pose_on(MOUNT, self.camera, &pose, -c.z)
            }
        })
    }

    /// One step: a camera frame with its detection or miss, or an RF-only step. Returns `None`
    /// if no vehicle position is known yet.
    pub fn step(&mut self, input: FrameInput) -> Option<StepOutput> {
        let exposure_us = input.time_us();
        let frame_seq = input.seq();
        let (camera_frame, detection) = match input {
            FrameInput::Camera { hit, .. } => (true, hit),
            FrameInput::RfOnly { .. } => (false, None),
        };
        let view = self.view_at(exposure_us)?;
        if tracing::enabled!(tracing::Level::TRACE) {
            let c = view.position_ned_m();
            let axis =
                view.ground_of_pixel(0.5 * self.camera.width_px, 0.5 * self.camera.height_px);
            tracing::trace!(
                frame_seq = ?frame_seq,
                exposure_us,
                c_n = c.x,
                c_e = c.y,
                c_d = c.z,
                axis_ground = ?axis.map(|g| [g.x, g.y]),
                detected = detection.is_some(),
                "frame view"
            );
        }
        let rf: Vec<RfLikelihood> = self
            .rssi
            .drain(..)
            .map(|s| {
                RfLikelihood::new(
                    s.receiver_ned_m,
                    self.path_loss,
                    self.sigma_db,
                    &[s.rssi_dbm],
                )
            })
            .collect();
        let rssi_fused = rf.len();
        let observation = match detection {
            Some((u, v)) => VisualObservation::Hit {
                u_px: u * self.camera.width_px,
                v_px: v * self.camera.height_px,
            },
            None => VisualObservation::Miss,
        };
        let visual = camera_frame
            .then(|| VisualLikelihood::new(view, self.detection, observation, self.visual_mode));
        let (estimate, outcome) = self.filter.step(&(&rf[..], visual), &mut self.rng);
        if detection.is_some() && self.first_detection_seq.is_none() {
            self.first_detection_seq = frame_seq.or(Some(0));
        }
        let followed = estimate.point(self.estimate_choice);
        let now_c = self.positions.latest()?;
        let (pan, tilt) = match self.gimbal.latest() {
            Some(q) => gimbal_q_to_pan_tilt(&q),
            None => self
                .commanded
                .map_or((0.0, 0.0), |p| (p.pan_rad, p.tilt_rad)),
        };
        let (pan, tilt) = self.steering.limits().project(pan, tilt);
        let pose = Pose {
            c_ne_m: now_c.xy(),
            pan_rad: pan,
            tilt_rad: tilt,
        };
        self.frames = self.frames.saturating_add(1);
        let (north, east) = self.filter.particles();
        let situation = Situation {
            pose,
            belief: Belief {
                north,
                east,
                weights: self.filter.weights(),
            },
            residual_energy_m: self.energy.residual_m(),
            frames_left: self
                .steering
                .energy_frames()
                .map(|f| f.saturating_sub(self.frames)),
            tracking: self.first_detection_seq.is_some(),
        };
        let out = self.steering.step(&situation, &followed, &mut self.rng);
        self.commanded = Some(out.pose);
        let result = StepOutput {
            estimate,
            followed_ne_m: followed,
            pose: out.pose,
            rssi_fused,
            reinitialised: outcome == crate::estimator::UpdateOutcome::Reinitialised,
        };
        self.last = Some(result);
        Some(result)
    }

    /// The search altitude, metres.
    pub fn altitude_m(&self) -> f64 {
        self.altitude_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::ControllerKind;

    #[test]
    fn both_controllers_steer_within_the_step_and_gimbal_limits() {
        for kind in [ControllerKind::Search, ControllerKind::Gradient] {
            let mut cfg = Config::default();
            cfg.controller.kind = kind;
            let mut tracker = Tracker::new(&cfg).unwrap();
            tracker.on_position(0, Vector3::new(3.0, -4.0, -10.0), true);
            let step = cfg.mission.max_speed_mps * cfg.sensors.frame_period_s;
            for frame in 0..5u32 {
                let out = tracker
                    .step(FrameInput::Camera {
                        exposure_us: 1_000 * u64::from(frame + 1),
                        seq: frame,
                        hit: None,
                    })
                    .unwrap();
                let moved = (out.pose.c_ne_m - Vector2::new(3.0, -4.0)).norm();
                assert!(moved <= step + 1e-9, "{kind:?}: {moved} m > {step} m");
                assert!(
                    tracker
                        .steering
                        .limits()
                        .feasible(out.pose.pan_rad, out.pose.tilt_rad),
                    "{kind:?}: {:?}",
                    out.pose
                );
            }
            assert_eq!(
                matches!(tracker.steering, Steering::Search(_)),
                kind == ControllerKind::Search
            );
            // The planner scores the footprints of the roll-free attitudes the service sends.
            if let Steering::Search(p) = &tracker.steering {
                assert_eq!(p.mount(), Mount::YawPitch);
            }
        }
    }

    #[test]
    fn history_keeps_the_horizon_and_finds_the_nearest_sample() {
        let mut h = History::new(1_000);
        assert_eq!((h.nearest(0), h.latest()), (None, None));
        for (t, v) in [(0, 'a'), (400, 'b'), (1_000, 'c')] {
            h.push(t, v);
        }
        // 1 000 - 0 is not more than the horizon: all three are kept.
        assert_eq!(h.samples.len(), 3);
        assert_eq!(h.nearest(150), Some('a'));
        assert_eq!(h.nearest(250), Some('b'));
        // 700 is 300 from both 400 and 1 000: the older one wins the tie.
        assert_eq!(h.nearest(700), Some('b'));
        assert_eq!(h.nearest(5_000), Some('c'));
        // At 1 401, 0 and 400 are 1 401 and 1 001 old: both beyond 1 000, both trimmed.
        h.push(1_401, 'd');
        let kept: Vec<(u64, char)> = h.samples.iter().copied().collect();
        assert_eq!(kept, vec![(1_000, 'c'), (1_401, 'd')]);
        assert_eq!(h.latest(), Some('d'));
        h.clear();
        assert_eq!(h.latest(), None);
    }

    #[test]
    fn clock_map_uses_the_smallest_arrival_minus_stamp() {
        let mut c = ClockMap::default();
        // Nothing observed: a stamp is taken as service time.
        assert_eq!(c.to_local(1_234), 1_234);
        // Offsets 10 000 - 5 000 = 5 000, then 12 000 - 6 500 = 5 500 (more latency), then
        // 13 000 - 8 800 = 4 200 (least latency so far).
        c.observe(5_000, 10_000);
        assert_eq!(c.to_local(7_000), 12_000);
        c.observe(6_500, 12_000);
        assert_eq!(
            c.to_local(7_000),
            12_000,
            "a slower sample does not move the map"
        );
        c.observe(8_800, 13_000);
        assert_eq!(c.to_local(7_000), 11_200);
        c.reset();
        assert_eq!(c.to_local(7_000), 7_000);
    }

    #[test]
    fn clock_map_of_a_sender_ahead_of_service_time_clamps_at_zero() {
        let mut c = ClockMap::default();
        // The sender booted long before the service: offset 1 000 - 60 000 000 < 0.
        c.observe(60_000_000, 1_000);
        assert_eq!(c.to_local(60_500_000), 501_000);
        assert_eq!(c.to_local(10_000), 0, "a stamp from before service time 0");
    }

    /// A tracker with the settings these tests compute with (not the defaults, which may move).
    fn test_tracker() -> Tracker {
        let mut cfg = Config::default();
        cfg.sensors.history_s = 3.0;
        cfg.sensors.frame_period_s = 0.5;
        cfg.mission.max_speed_mps = 5.0;
        cfg.mission.energy_budget_m = Some(100.0);
        cfg.filter.particles = 200;
        Tracker::new(&cfg).unwrap()
    }

    #[test]
    fn engaged_flight_spends_energy_and_a_disengaged_or_reset_jump_does_not() {
        let mut t = test_tracker();
        t.on_position(0, Vector3::new(0.0, 0.0, -10.0), true);
        t.on_position(100_000, Vector3::new(3.0, 4.0, -12.0), true);
        // Planar distance only: 5 m (the 2 m climb is not counted).
        assert!((t.energy().residual_m() - 95.0).abs() < 1e-12);
        // Not engaged: 10 m flown for free, and the next engaged sample starts a new segment.
        t.on_position(200_000, Vector3::new(13.0, 4.0, -12.0), false);
        t.on_position(300_000, Vector3::new(13.0, 6.0, -12.0), true);
        assert!((t.energy().residual_m() - 95.0).abs() < 1e-12);
        t.on_position(400_000, Vector3::new(13.0, 7.0, -12.0), true);
        assert!((t.energy().residual_m() - 94.0).abs() < 1e-12);
        // An EKF reset's 100 m jump is not flown.
        t.position_reset();
        t.on_position(500_000, Vector3::new(113.0, 7.0, -12.0), true);
        assert!((t.energy().residual_m() - 94.0).abs() < 1e-12);
        assert_eq!(t.position(), Some(Vector3::new(113.0, 7.0, -12.0)));
    }

    #[test]
    fn the_vehicle_speed_limit_caps_only_below_the_configured_speed() {
        let mut t = test_tracker();
        assert_eq!(t.set_vehicle_speed_mps(2.5), 2.5);
        assert_eq!(t.set_vehicle_speed_mps(12.0), 5.0);
    }

    #[test]
    fn rssi_waits_for_a_position_and_is_fused_once_with_the_next_step() {
        let mut t = test_tracker();
        t.on_rssi(0, -60.0);
        assert_eq!(t.rssi_pending(), 0, "no receiver position to fuse it at");
        assert!(t.step(FrameInput::RfOnly { at_us: 10_000 }).is_none());
        t.on_position(20_000, Vector3::new(0.0, 0.0, -10.0), true);
        t.on_rssi(30_000, -60.0);
        t.on_rssi(40_000, -62.0);
        assert_eq!(t.rssi_pending(), 2);
        let out = t.step(FrameInput::RfOnly { at_us: 50_000 }).unwrap();
        assert_eq!(out.rssi_fused, 2);
        assert_eq!(t.rssi_pending(), 0);
        let out = t.step(FrameInput::RfOnly { at_us: 550_000 }).unwrap();
        assert_eq!(out.rssi_fused, 0);
    }

    #[test]
    fn the_first_detection_is_remembered_and_a_vehicle_reset_forgets_the_vehicle() {
        let mut t = test_tracker();
        t.on_position(0, Vector3::new(0.0, 0.0, -10.0), true);
        let frame = |seq: u32, hit| FrameInput::Camera {
            exposure_us: 1_000 * u64::from(seq + 1),
            seq,
            hit,
        };
        t.step(frame(7, None)).unwrap();
        assert_eq!(t.first_detection_seq(), None);
        t.step(frame(8, Some((0.5, 0.5)))).unwrap();
        t.step(frame(9, Some((0.4, 0.5)))).unwrap();
        assert_eq!(t.first_detection_seq(), Some(8));
        assert!(t.last().is_some());
        t.reset_vehicle();
        assert!(!t.has_position());
        assert!(t.last().is_none());
        assert!(
            t.step(frame(10, None)).is_none(),
            "no position after the reset"
        );
        assert_eq!(
            t.first_detection_seq(),
            Some(8),
            "the target's history is kept"
        );
    }
}
