//! The service's core: the input gate, the autopilot [`Supervisor`], the [`Tracker`] (filter +
//! controller per camera frame), the setpoint and gimbal streams, the gimbal-manager handshake,
//! failsafes and reports. A pure state machine: the caller supplies the time with every event
//! and tick ([`Core::on_event`], [`Core::on_tick`]) and sends the [`Outbox`] it returns, so every
//! rule can be tested without sockets or a clock.

use std::collections::HashMap;
use std::f64::consts::{PI, TAU};
use std::sync::Arc;

use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::{debug, info, warn};

use super::counters::Counters;
use super::gate::{GateConfig, InputGate, Plausibility, Sources, Verdict};
use super::links::LinkRole;
use super::supervisor::{Action, Phase, Supervisor, SupervisorConfig};
use super::tracker::{ClockMap, FrameInput, Tracker};
use super::{GimbalControl, Status, STATUS_PARTICLES};
use crate::config::{Config, Periods};
use crate::estimator::FilterError;
use crate::mavlink::consts::{command, result, severity};
use crate::mavlink::types::{AutopilotKind, Command, EstimateReport, Event, Source};
use crate::models::geodesy;
use crate::models::gimbal::{axis_yaw_pitch, pan_tilt_axis_ned};

mod gimbal;
mod report;
mod stop;
mod streams;

use gimbal::GimbalHandshake;
use stop::Stopping;
use streams::SpeedParam;

/// Whether a periodic deadline `next` has come at `now`; advances it by `period` (or to one
/// period after `now` when more than a period behind), so ticks' jitter does not slow the rate.
fn due(next: &mut u64, now: u64, period: u64) -> bool {
    if now < *next {
        return false;
    }
    *next = if now - *next >= period {
        now + period
    } else {
        *next + period
    };
    true
}

/// An event from a link task.
#[derive(Debug, Clone)]
pub struct Inbound {
    /// Which link it came in on.
    pub role: LinkRole,
    /// The event.
    pub event: Event,
}

/// A command for one link, addressed to `target` (system 0: broadcast).
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// The link it goes out on.
    pub role: LinkRole,
    /// The addressee, for the command's target fields.
    pub target: Source,
    /// What to send.
    pub command: Command,
}

/// What the core wants sent, in order.
pub type Outbox = Vec<Outgoing>;

const BROADCAST: Source = Source::new(0, 0);

/// The local origin is refined from GLOBAL_POSITION_INT only below this horizontal speed, m/s.
const ORIGIN_MAX_SPEED_MPS: f64 = 1.0;
/// Reported positions more than this above or below the local origin are implausible, metres.
const MAX_HEIGHT_M: f64 = 10_000.0;
/// Position noise and transport jitter allowed on top of the plausible speed, metres.
const JUMP_MARGIN_M: f64 = 5.0;

/// The service's core: a pure state machine. It reads no clock and does no IO: the caller
/// supplies the time with every event and tick, and sends what it leaves in its outbox.
pub struct Core {
    cfg: Config,
    periods: Periods,
    /// Service time of the event or tick being handled, us.
    now_us: u64,
    outbox: Outbox,
    status_dirty: bool,
    gate: InputGate,
    supervisor: Supervisor,
    tracker: Tracker,
    counters: Counters,
    own: Source,
    autopilot: Source,
    camera: Source,
    radio: Source,
    gimbal_src: Source,
    camera_clock: ClockMap,
    gimbal_clock: ClockMap,
    /// One clock map per radio receiver (`receiver_id`).
    radio_clocks: HashMap<u8, ClockMap>,
    last_frame_us: Option<u64>,
    /// Arrival of the last RSSI sample accepted, service time.
    last_rssi_us: Option<u64>,
    /// Sensor failsafe: neither frames nor RSSI for `data_timeout_s`; holding here.
    data_hold_ned_m: Option<Vector3<f64>>,
    next_rf_only_us: u64,
    camera_warned: bool,
    frames: u64,
    rf_only_steps: u64,
    last_frame_seq: Option<u32>,
    rssi_fused: u64,
    last_heartbeat_us: Option<u64>,
    next_setpoint_us: u64,
    next_gimbal_us: u64,
    last_status_us: u64,
    intervals_requested: bool,
    gimbal: GimbalHandshake,
    gimbal_pitch_limits_rad: Option<(f64, f64)>,
    gimbal_yaw_rad: f64,
    /// Last gimbal command: yaw (earth frame), pitch (radians) and when, us; commands ramp
    /// from it at the gimbal rate limit.
    gimbal_cmd: Option<(f64, f64, u64)>,
    hold_ned_m: Option<Vector3<f64>>,
    climb_ne_m: Option<Vector2<f64>>,
    speed_param: Option<SpeedParam>,
    speed_limit_mps: f64,
    frames_before_search: u64,
    /// Frames numbered so far of a tracking camera (its messages carry no frame number).
    tracking_frames: u32,
    /// The local frame's origin: latitude, longitude (degrees), altitude AMSL (metres).
    origin: Option<(f64, f64, f64)>,
    next_marker_us: u64,
    vehicle_speed_mps: f64,
    search_started_us: Option<u64>,
    stopping: Option<Stopping>,
    /// Filter steps (camera and RF-only) run when the service last engaged.
    steps_at_engage: u64,
}

impl Core {
    /// A core configured by `cfg` (validated), counting drops in `counters`.
    pub fn new(cfg: &Config, counters: Counters) -> Result<Self, FilterError> {
        Self::with_rng(cfg, counters, ChaCha8Rng::seed_from_u64(cfg.service.seed))
    }

    /// [`Core::new`] with the filter's random generator given instead of seeded from
    /// `service.seed` (the Monte Carlo's per-test stream, for flying the core in lockstep with
    /// a Monte Carlo episode).
    pub fn with_rng(
        cfg: &Config,
        counters: Counters,
        rng: ChaCha8Rng,
    ) -> Result<Self, FilterError> {
        let s = &cfg.sensors;
        let src = |component| Source {
            system: s.system_id,
            component,
        };
        let autopilot = Source {
            system: cfg.autopilot.system_id,
            component: cfg.autopilot.component_id,
        };
        let sources = Sources {
            autopilot,
            gimbal: src(s.gimbal_component_id),
            radio: src(s.radio_component_id),
            camera: src(s.camera_component_id),
        };
        let a = &cfg.autopilot;
        let periods = cfg.periods();
        Ok(Self {
            cfg: cfg.clone(),
            periods,
            now_us: 0,
            outbox: Vec::new(),
            status_dirty: true,
            gate: InputGate::new(GateConfig {
                sources,
                sensors_link: cfg.links.sensors.is_some(),
                max_future_us: periods.max_future_us,
                plausibility: Plausibility {
                    fence_north_m: cfg.mission.geofence_north_m,
                    fence_east_m: cfg.mission.geofence_east_m,
                    fence_margin_m: cfg.mission.fence_margin_m,
                    max_speed_mps: cfg.mission.plausible_speed_mps,
                    max_height_m: MAX_HEIGHT_M,
                    jump_margin_m: JUMP_MARGIN_M,
                },
                beacon_id: cfg.radio.beacon_id,
                camera_source: cfg.sensors.camera_source,
            }),
            supervisor: Supervisor::new(SupervisorConfig {
                kind: a.kind,
                auto_start: a.auto_start,
                link_timeout_us: periods.link_timeout_us,
                command_timeout_us: periods.command_timeout_us,
                command_attempts: a.command_attempts,
                altitude_m: cfg.mission.altitude_m,
                altitude_tolerance_m: cfg.mission.altitude_tolerance_m,
                ready_timeout_us: periods.ready_timeout_us,
                on_energy_exhausted: a.on_energy_exhausted,
            }),
            tracker: Tracker::with_rng(cfg, rng)?,
            counters,
            own: Source {
                system: cfg.service.system_id,
                component: cfg.service.component_id,
            },
            autopilot,
            camera: sources.camera,
            radio: sources.radio,
            gimbal_src: sources.gimbal,
            camera_clock: ClockMap::default(),
            gimbal_clock: ClockMap::default(),
            radio_clocks: HashMap::new(),
            last_frame_us: None,
            last_rssi_us: None,
            data_hold_ned_m: None,
            next_rf_only_us: 0,
            camera_warned: false,
            frames: 0,
            rf_only_steps: 0,
            last_frame_seq: None,
            rssi_fused: 0,
            last_heartbeat_us: None,
            next_setpoint_us: 0,
            next_gimbal_us: 0,
            last_status_us: 0,
            intervals_requested: false,
            gimbal: GimbalHandshake {
                state: GimbalControl::Idle,
                last_sent_us: None,
                attempts: 0,
                retake_at_us: None,
            },
            gimbal_pitch_limits_rad: None,
            gimbal_yaw_rad: 0.0,
            gimbal_cmd: None,
            hold_ned_m: None,
            climb_ne_m: None,
            speed_param: None,
            speed_limit_mps: cfg.mission.max_speed_mps,
            frames_before_search: 0,
            tracking_frames: 0,
            origin: None,
            next_marker_us: 0,
            vehicle_speed_mps: 0.0,
            search_started_us: None,
            stopping: None,
            steps_at_engage: 0,
        })
    }

    fn now_us(&self) -> u64 {
        self.now_us
    }

    /// Advance the core's time to `now_us` (never backwards).
    fn set_now(&mut self, now_us: u64) {
        self.now_us = self.now_us.max(now_us);
    }

    /// Take what the core wants sent since the last call.
    pub fn drain(&mut self) -> Outbox {
        std::mem::take(&mut self.outbox)
    }

    /// Whether the status changed since the last call (then publish [`Core::status`]).
    pub fn take_status_changed(&mut self) -> bool {
        std::mem::take(&mut self.status_dirty)
    }

    /// An event from a link at service time `now_us`; returns what to send.
    pub fn on_event(&mut self, now_us: u64, inbound: Inbound) -> Outbox {
        self.set_now(now_us);
        self.on_inbound(inbound);
        self.drain()
    }

    /// The periodic tick (every 20 ms) at service time `now_us`; returns what to send.
    pub fn on_tick(&mut self, now_us: u64) -> Outbox {
        self.set_now(now_us);
        self.tick();
        self.drain()
    }

    /// A camera frame exposed at service time `exposure` (either camera message).
    fn camera_frame(&mut self, now: u64, exposure: u64, frame_seq: u32, hit: Option<(f64, f64)>) {
        if self.supervisor.search_started() {
            self.frame(FrameInput::Camera {
                exposure_us: exposure,
                seq: frame_seq,
                hit,
            });
        } else {
            // Frame 0 of the search is the first one at the search altitude.
            self.frames_before_search += 1;
            debug!(
                frame_seq,
                "camera frame before the search started: not fused"
            );
        }
        self.last_frame_us = Some(now);
        self.sensor_data_back();
        if self.camera_warned {
            self.camera_warned = false;
            self.notice(severity::NOTICE, "radiovis: camera frames back");
        }
    }

    fn on_inbound(&mut self, inbound: Inbound) {
        let now = self.now_us();
        let event = inbound.event;
        let verdict = match self.gate.check(inbound.role, &event, now) {
            Ok(v) => v,
            Err(reason) => {
                self.counters.drop(reason);
                debug!(?reason, source = ?event.source(), link = ?inbound.role, "dropped input");
                return;
            }
        };
        if let Verdict::SourceRestarted(src) = verdict {
            warn!(?src, "sensor clock restarted: re-anchoring it");
            if src == self.camera {
                self.camera_clock.reset();
            }
            if src == self.gimbal_src {
                self.gimbal_clock.reset();
                self.tracker.reset_gimbal();
            }
            if src == self.radio {
                self.radio_clocks.clear();
            }
        }
        match verdict {
            Verdict::PositionReset => {
                warn!("the vehicle's position jumped and stayed (EKF reset?): the jump is not counted as flown");
                self.tracker.position_reset();
            }
            Verdict::BeaconLocked(id) => info!(
                beacon_id = id,
                "first RSSI: this beacon is the target's (set radio.beacon_id to choose)"
            ),
            _ => {}
        }
        if verdict == Verdict::AutopilotRebooted {
            warn!(
                "autopilot clock restarted (boot time went back, or jumped ahead and stayed): \
                 resetting vehicle state"
            );
            self.supervisor.autopilot_rebooted();
            self.tracker.reset_vehicle();
            self.intervals_requested = false;
            self.speed_param = None;
            self.origin = None;
            self.gimbal.state = GimbalControl::Idle;
            self.notice(severity::WARNING, "radiovis: autopilot reboot, state reset");
        }
        let from_autopilot = event.source() == self.autopilot;
        match &event {
            Event::LocalPosition {
                position_ned_m,
                velocity_ned_mps,
                ..
            } => {
                self.vehicle_speed_mps = velocity_ned_mps.xy().norm();
                let engaged = self.supervisor.tracking();
                self.tracker.on_position(now, *position_ned_m, engaged);
                if let Some(budget) = self.cfg.mission.energy_budget_m {
                    if self.tracker.energy().used_m() >= budget - 1e-6 {
                        self.supervisor.energy_exhausted();
                    }
                }
            }
            Event::Attitude { rpy_rad, .. } => self.tracker.on_vehicle_yaw(rpy_rad.z),
            Event::GimbalAttitude {
                time_boot_ms,
                q,
                earth_frame,
                ..
            } => {
                let t = *time_boot_ms as u64 * 1000;
                self.gimbal_clock.observe(t, now);
                self.tracker
                    .on_gimbal(self.gimbal_clock.to_local(t), *q, *earth_frame);
            }
            Event::GimbalLimits {
                pitch_min_rad,
                pitch_max_rad,
                ..
            } => self.gimbal_pitch_limits_rad = Some((*pitch_min_rad, *pitch_max_rad)),
            Event::CommandAck {
                command, result, ..
            } if *command == command::DO_GIMBAL_MANAGER_CONFIGURE
                && *result == result::ACCEPTED
                && self.gimbal.state == GimbalControl::Requesting =>
            {
                self.set_gimbal_control(GimbalControl::InControl);
            }
            Event::GimbalManagerStatus { primary, .. } if from_autopilot => {
                self.on_gimbal_manager_status(*primary);
            }
            Event::ParamValue { name, value, .. } if from_autopilot => {
                self.on_param(name, *value);
            }
            Event::GlobalPosition {
                lat_deg,
                lon_deg,
                alt_amsl_m,
                ..
            } if from_autopilot => {
                // The local origin from a global fix and the latest local position (a fix at
                // 0/0 is none). The two streams are not simultaneous: refine it only while the
                // vehicle is nearly still, where their time offset does not matter.
                let still = self.vehicle_speed_mps < ORIGIN_MAX_SPEED_MPS;
                if let (Some(p), true) = (self.tracker.position(), still || self.origin.is_none()) {
                    if *lat_deg != 0.0 || *lon_deg != 0.0 {
                        let (lat, lon) = geodesy::origin_of(*lat_deg, *lon_deg, p.x, p.y);
                        self.origin = Some((lat, lon, alt_amsl_m + p.z));
                    }
                }
            }
            Event::Rssi {
                time_usec,
                rssi_dbm,
                receiver_id,
                ..
            } => {
                // Measured at `time_usec` of the radio's clock: the receiver was where the
                // vehicle was then, not when the sample arrived.
                let clock = self.radio_clocks.entry(*receiver_id).or_default();
                clock.observe(*time_usec, now);
                let measured = clock.to_local(*time_usec);
                self.tracker.on_rssi(measured, *rssi_dbm);
                self.last_rssi_us = Some(now);
                self.sensor_data_back();
            }
            Event::Detection {
                time_usec,
                frame_seq,
                detection,
                ..
            } => {
                self.camera_clock.observe(*time_usec, now);
                let exposure = self.camera_clock.to_local(*time_usec);
                self.camera_frame(now, exposure, *frame_seq, *detection);
            }
            Event::TrackingImage { detection, .. } => {
                // No stamp and no frame number: exposed the configured latency before it
                // arrived, numbered in arrival order.
                let exposure = now.saturating_sub(self.periods.tracking_latency_us);
                let seq = self.tracking_frames;
                self.tracking_frames = self.tracking_frames.wrapping_add(1);
                self.camera_frame(now, exposure, seq, *detection);
            }
            _ => {}
        }
        let actions = self.supervisor.on_event(&event, now, from_autopilot);
        self.apply(actions);
        if let Some(stop) = &mut self.stopping {
            match &event {
                Event::Heartbeat { custom_mode, .. }
                    if from_autopilot && stop.mode == Some(*custom_mode) =>
                {
                    stop.done = true;
                    info!(custom_mode, "the autopilot holds in its hold mode");
                }
                // Accepted: ArduPilot and PX4 acknowledge DO_SET_MODE once the mode is in force.
                Event::CommandAck {
                    command, result, ..
                } if from_autopilot
                    && stop.mode.is_some()
                    && *command == command::DO_SET_MODE
                    && *result == result::ACCEPTED =>
                {
                    stop.done = true;
                    info!("the autopilot accepted its hold mode");
                }
                Event::CommandAck {
                    command, result, ..
                } if from_autopilot
                    && stop.mode.is_some()
                    && *command == command::DO_SET_MODE
                    && *result != result::IN_PROGRESS =>
                {
                    stop.done = true;
                    warn!(
                        result,
                        "the autopilot refused its hold mode: leaving a hold setpoint"
                    );
                }
                _ => {}
            }
        }
        if from_autopilot && !self.intervals_requested && self.supervisor.heard_autopilot() {
            self.request_intervals();
        }
        if self.speed_param.is_none() {
            self.speed_param = self.supervisor.autopilot().map(SpeedParam::for_autopilot);
        }
    }

    /// A camera frame or RSSI sample arrived: leave the sensor failsafe's hold.
    fn sensor_data_back(&mut self) {
        if self.data_hold_ned_m.take().is_some() {
            info!("sensor data back: resuming the search");
            self.notice(severity::NOTICE, "radiovis: sensor data back, resuming");
            self.publish();
        }
    }

    /// One filter + controller step; sends the results at once.
    fn frame(&mut self, input: FrameInput) {
        let first_before = self.tracker.first_detection_seq();
        let (exposure_us, frame_seq) = (input.time_us(), input.seq());
        let camera_frame = matches!(input, FrameInput::Camera { .. });
        let Some(out) = self.tracker.step(input) else {
            debug!("frame before any vehicle position: skipped");
            return;
        };
        self.rssi_fused += out.rssi_fused as u64;
        if camera_frame {
            self.frames += 1;
            self.last_frame_seq = frame_seq.or(self.last_frame_seq);
        } else {
            self.rf_only_steps += 1;
        }
        if out.reinitialised {
            warn!("filter re-initialised from the prior (every weight vanished)");
        }
        if first_before.is_none() && self.tracker.first_detection_seq().is_some() {
            let m = out.estimate.map_ne_m;
            info!(frame_seq = ?frame_seq, "first detection");
            self.notice(
                severity::NOTICE,
                &format!("radiovis: target detected at N{:.1} E{:.1}", m.x, m.y),
            );
        }
        let now = self.now_us();
        if self.supervisor.tracking() {
            self.send_setpoint(now);
            self.send_gimbal(now);
        }
        let e = out.estimate;
        let report = EstimateReport {
            time_usec: exposure_us,
            mean_ne_m: [e.mean_ne_m.x as f32, e.mean_ne_m.y as f32],
            map_ne_m: [e.map_ne_m.x as f32, e.map_ne_m.y as f32],
            cov_m2: [
                e.cov_m2[(0, 0)] as f32,
                e.cov_m2[(0, 1)] as f32,
                e.cov_m2[(1, 1)] as f32,
            ],
            n_eff: e.n_eff as f32,
            energy_used_m: self.tracker.energy().used_m() as f32,
            particles: self.tracker.filter().len() as u32,
            first_detection_seq: self.tracker.first_detection_seq().unwrap_or(u32::MAX),
            detected: self.tracker.first_detection_seq().is_some(),
        };
        self.send_status(Command::Estimate(report));
        self.send_marker(now, e.map_ne_m);
        let t = (now / 1000) as u32;
        for (name, value) in [
            ("rv_map_n", e.map_ne_m.x),
            ("rv_map_e", e.map_ne_m.y),
            ("rv_n_eff", e.n_eff),
        ] {
            self.send_gcs(Command::NamedValue {
                time_ms: t,
                name,
                value: value as f32,
            });
        }
        self.publish();
    }

    fn tick(&mut self) {
        let now = self.now_us();
        if self.stopping.is_some() {
            return self.on_stop_tick(now);
        }
        let actions = self.supervisor.on_tick(now);
        self.apply(actions);
        // HEARTBEAT at 1 Hz on every link.
        self.heartbeat_if_due(now);
        self.drive_speed_param(now);
        let tracking = self.supervisor.tracking();
        let holding = self.supervisor.holding();
        let climbing = self.supervisor.climbing();
        if !climbing {
            self.climb_ne_m = None;
        } else if self.climb_ne_m.is_none() {
            self.climb_ne_m = self.tracker.position().map(|p| p.xy());
        }
        // An exhausted budget holds where it ran out; PX4's readiness stream holds wherever
        // the vehicle is now (so switching to OFFBOARD later does not fly back).
        if holding && (self.hold_ned_m.is_none() || self.supervisor.phase() != Phase::Exhausted) {
            self.hold_ned_m = self.tracker.position();
        }
        if !holding {
            self.hold_ned_m = None;
        }
        let sp_period = self.periods.setpoint_us;
        if (tracking || holding || climbing) && due(&mut self.next_setpoint_us, now, sp_period) {
            self.send_setpoint(now);
        }
        if tracking {
            self.drive_gimbal_control(now);
            let g_period = self.periods.gimbal_us;
            if due(&mut self.next_gimbal_us, now, g_period) {
                self.send_gimbal(now);
            }
        }
        // Camera failsafe: RF-only filter steps at the frame period.
        let timeout = self.periods.camera_timeout_us;
        let frame_period = self.periods.frame_us;
        if self.supervisor.search_started() && self.search_started_us.is_none() {
            self.search_started_us = Some(now);
        }
        // Silent since the last frame, or since the search started if none came yet (frames
        // from before the search, e.g. on the ground, do not count).
        let silent_since = match (self.last_frame_us, self.search_started_us) {
            (Some(f), Some(s)) => f.max(s),
            (f, s) => f.or(s).unwrap_or(now),
        };
        if self.supervisor.search_started()
            && self.tracker.has_position()
            && now.saturating_sub(silent_since) > timeout
        {
            if !self.camera_warned {
                self.camera_warned = true;
                warn!(
                    "no camera frames for {:.1} s: RF-only filter steps",
                    self.cfg.sensors.camera_timeout_s
                );
                self.notice(severity::WARNING, "radiovis: camera silent, RF-only");
            }
            // Only on new RF data: a step on the same belief would steer by nothing new.
            if self.tracker.rssi_pending() > 0 && due(&mut self.next_rf_only_us, now, frame_period)
            {
                self.frame(FrameInput::RfOnly { at_us: now });
            }
        }
        // Sensor failsafe: neither frames nor RSSI for data_timeout_s -> hold.
        let data_timeout = self.periods.data_timeout_us;
        let last_data = silent_since.max(self.last_rssi_us.unwrap_or(0));
        if self.supervisor.search_started()
            && self.data_hold_ned_m.is_none()
            && now.saturating_sub(last_data) > data_timeout
        {
            if let Some(p) = self.tracker.position() {
                self.data_hold_ned_m = Some(p);
                warn!(
                    timeout_s = self.cfg.sensors.data_timeout_s,
                    "no camera frame and no RSSI: holding position until sensor data returns"
                );
                self.notice(severity::WARNING, "radiovis: no sensor data, holding");
                self.publish();
            }
        }
        let status_period = self.periods.status_us;
        if now.saturating_sub(self.last_status_us) >= status_period {
            self.last_status_us = now;
            let c = self.counters.snapshot();
            let est = self.tracker.last().map(|o| o.estimate.map_ne_m);
            info!(
                phase = self.supervisor.phase().name(),
                frames = self.frames,
                rf_only = self.rf_only_steps,
                map = ?est.map(|m| [m.x, m.y]),
                energy_used_m = self.tracker.energy().used_m(),
                frames_in = c.frames_in,
                frames_out = c.frames_out,
                dropped = %c.drops_line(),
                "status"
            );
            self.publish();
        }
    }

    fn apply(&mut self, actions: Vec<Action>) {
        for a in actions {
            match a {
                Action::Send(cmd) => self.command_autopilot(cmd),
                Action::PhaseChanged { from, to } => {
                    info!(from = from.name(), to = to.name(), "phase");
                    let sev = match to {
                        Phase::LinkLost | Phase::Exhausted => severity::WARNING,
                        _ => severity::INFO,
                    };
                    self.notice(sev, &format!("radiovis: {}", to.name()));
                    if to == Phase::Engaged {
                        self.steps_at_engage = self.frames + self.rf_only_steps;
                        // Take gimbal control on every engage (PX4 keeps it after LAND).
                        self.gimbal.state = GimbalControl::Requesting;
                        self.gimbal.retake_at_us = None;
                        self.gimbal.attempts = 0;
                        self.gimbal.last_sent_us = None;
                        self.gimbal_cmd = None;
                        let now = self.now_us();
                        self.send_setpoint(now);
                    }
                    self.publish();
                }
                Action::CommandFailed { command, result } => {
                    warn!(command, ?result, "command failed after every attempt");
                    self.notice(
                        severity::WARNING,
                        &format!("radiovis: command {command} failed"),
                    );
                }
            }
        }
    }

    fn push(&mut self, role: LinkRole, target: Source, command: Command) {
        self.outbox.push(Outgoing {
            role,
            target,
            command,
        });
    }

    fn command_autopilot(&mut self, cmd: Command) {
        self.push(LinkRole::Autopilot, self.autopilot, cmd);
    }

    /// `cmd` for the GCS link, if there is one.
    fn send_gcs(&mut self, cmd: Command) {
        if self.cfg.links.gcs.is_some() {
            self.push(LinkRole::Gcs, BROADCAST, cmd);
        }
    }

    /// A status message (RADIOVIS_ESTIMATE) for the sensors and GCS links. The autopilot link
    /// gets it only when it is the sensors' link too: ArduPilot drops ids it does not know.
    fn send_status(&mut self, cmd: Command) {
        let role = if self.cfg.links.sensors.is_some() {
            LinkRole::Sensors
        } else {
            LinkRole::Autopilot
        };
        self.push(role, BROADCAST, cmd.clone());
        self.send_gcs(cmd);
    }

    /// `cmd` on every link (HEARTBEAT).
    fn send_all(&mut self, cmd: Command) {
        self.push(LinkRole::Autopilot, BROADCAST, cmd.clone());
        if self.cfg.links.sensors.is_some() {
            self.push(LinkRole::Sensors, BROADCAST, cmd.clone());
        }
        self.send_gcs(cmd);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_periodic_deadline_keeps_its_grid_through_jitter_and_resets_after_a_stall() {
        let mut next = 0;
        // (now, due?, next deadline after the call), period 100.
        let script = [
            (0, true, 100),
            (50, false, 100),
            (100, true, 200),
            // A late tick (20 behind): the grid is kept, not shifted to 120 + 100.
            (220, true, 300),
            (299, false, 300),
            (300, true, 400),
            // A stall of more than one period: the next one is a period after now.
            (650, true, 750),
            (749, false, 750),
            (750, true, 850),
        ];
        for (now, want_due, want_next) in script {
            assert_eq!(due(&mut next, now, 100), want_due, "at {now}");
            assert_eq!(next, want_next, "next deadline after {now}");
        }
    }
}
