//! The simulated vehicle: a kinematic point mass with speed, climb and acceleration limits,
//! and the mode/arming logic of an ArduPilot Copter or a PX4 multicopter, as far as a
//! companion computer sees it. Pure: simulation time comes in as microseconds.
//!
//! - ArduPilot: STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9. DO_SET_MODE is accepted while
//!   disarmed; arming is denied for `arm_delay_s` after boot ("Need Position Estimate") and in
//!   RTL/LAND; NAV_TAKEOFF only in GUIDED, armed, on the ground; position targets are followed
//!   only in GUIDED, armed and airborne; LAND (and the end of RTL) touches down and disarms.
//! - PX4: main mode in bits 16..24, sub mode in 24..32 (MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4
//!   with TAKEOFF 2 / LOITER 3 / RTL 5 / LAND 6, OFFBOARD 6). OFFBOARD is denied unless
//!   setpoints arrived at `offboard_min_rate_hz` during the last second; in OFFBOARD the
//!   vehicle follows them (lifting off when they are above it); without a setpoint for
//!   `offboard_loss_timeout_s` it switches to AUTO.LOITER; on data-link loss it applies
//!   `link_loss_action`.
//! - Both: armed on the ground for `disarm_delay_s` without lifting off disarms.

use std::collections::VecDeque;

use nalgebra::{Vector2, Vector3};
use radiovis::mavlink::apm::MavResult;

use super::config::{LinkLossAction, SitlConfig};

const G_MPS2: f64 = 9.81;
/// Proportional gain of the position controller, 1/s (beside the braking-distance limit).
const KP_POS: f64 = 2.0;
/// Position error below which a target counts as reached, metres.
const REACHED_M: f64 = 0.1;
/// ArduPilot stops after a velocity target this old, microseconds.
const VELOCITY_TIMEOUT_US: u64 = 3_000_000;
use radiovis::mavlink::consts::severity;

/// Which flight stack's logic to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Firmware {
    /// ArduPilot Copter.
    ArduPilot,
    /// PX4.
    Px4,
}

/// What the vehicle does in its current mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Behaviour {
    /// No pilot input in the simulation: hold position (STABILIZE, MANUAL, ALTCTL).
    Manual,
    /// Hold position (LOITER, POSCTL, AUTO.LOITER).
    Hold,
    /// Follow external setpoints (GUIDED, OFFBOARD).
    Guided,
    /// Climb to the takeoff altitude, then hold (PX4 AUTO.TAKEOFF).
    Takeoff,
    /// Return to launch: climb, fly home, land.
    Rtl,
    /// Descend and land where it is.
    Land,
}

pub use radiovis::mavlink::consts::{ardupilot, px4};

/// The answer to a command: MAV_RESULT and an optional STATUSTEXT for the operator.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// MAV_RESULT for the COMMAND_ACK.
    pub result: MavResult,
}

impl Outcome {
    fn accepted() -> Self {
        Self {
            result: MavResult::MAV_RESULT_ACCEPTED,
        }
    }

    fn with(result: MavResult) -> Self {
        Self { result }
    }
}

/// A position setpoint as the vehicle understands it (from SET_POSITION_TARGET_LOCAL_NED).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Position per axis (None: ignored), NED metres; relative to the vehicle if `offset`.
    pub position_ned_m: [Option<f64>; 3],
    /// Velocity (None: ignored), NED m/s; used when every position axis is ignored.
    pub velocity_ned_mps: Option<Vector3<f64>>,
    /// Yaw (None: ignored), radians.
    pub yaw_rad: Option<f64>,
    /// MAV_FRAME_LOCAL_OFFSET_NED: the position is an offset from the current position.
    pub offset: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum GuidedTarget {
    Position(Vector3<f64>),
    Velocity(Vector3<f64>, u64),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RtlPhase {
    Climb,
    Return,
    Descend,
}

/// Vehicle parameters (from [`SitlConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    /// ArduPilot or PX4.
    pub firmware: Firmware,
    /// Start position on the ground, NED.
    pub start_ne_m: Vector2<f64>,
    /// Horizontal speed limit, m/s.
    pub max_speed_mps: f64,
    /// Acceleration limit, m/s^2.
    pub max_accel_mps2: f64,
    /// Climb rate, m/s.
    pub climb_rate_mps: f64,
    /// Descent rate, m/s.
    pub descent_rate_mps: f64,
    /// Landing descent, m/s.
    pub land_speed_mps: f64,
    /// RTL altitude, metres.
    pub rtl_altitude_m: f64,
    /// Yaw rate, rad/s.
    pub max_yaw_rate_rps: f64,
    /// Arming denied before this sim time, us.
    pub arm_delay_us: u64,
    /// Auto-disarm on the ground after this long, us (0 = never).
    pub disarm_delay_us: u64,
    /// Home altitude AMSL, metres (PX4 NAV_TAKEOFF param7).
    pub home_alt_m: f64,
    /// PX4 offboard loss timeout, us.
    pub offboard_loss_us: u64,
    /// PX4 setpoints needed in the last second to enter OFFBOARD.
    pub offboard_min_count: usize,
    /// PX4 data-link loss timeout, us.
    pub link_loss_us: u64,
    /// PX4 data-link loss action.
    pub link_loss_action: LinkLossAction,
    /// PX4 default takeoff altitude, metres.
    pub takeoff_altitude_m: f64,
    /// Battery: full to empty while armed, s.
    pub armed_endurance_s: f64,
    /// Battery: full to empty while disarmed, s.
    pub idle_endurance_s: f64,
}

impl VehicleParams {
    /// The parameters of `cfg` for `firmware`.
    pub fn from_config(cfg: &SitlConfig, firmware: Firmware) -> Self {
        let v = &cfg.vehicle;
        Self {
            firmware,
            start_ne_m: Vector2::from(v.start_ne_m),
            max_speed_mps: v.max_speed_mps,
            max_accel_mps2: v.max_accel_mps2,
            climb_rate_mps: v.climb_rate_mps,
            descent_rate_mps: v.descent_rate_mps,
            land_speed_mps: v.land_speed_mps,
            rtl_altitude_m: v.rtl_altitude_m,
            max_yaw_rate_rps: v.max_yaw_rate_rps,
            arm_delay_us: (v.arm_delay_s * 1e6) as u64,
            disarm_delay_us: (v.disarm_delay_s * 1e6) as u64,
            home_alt_m: cfg.home.alt_m,
            offboard_loss_us: (cfg.px4.offboard_loss_timeout_s * 1e6) as u64,
            offboard_min_count: cfg.px4.offboard_min_rate_hz.ceil().max(1.0) as usize,
            link_loss_us: (cfg.px4.link_loss_timeout_s * 1e6) as u64,
            link_loss_action: cfg.px4.link_loss_action,
            takeoff_altitude_m: cfg.px4.takeoff_altitude_m,
            armed_endurance_s: cfg.battery.armed_endurance_s,
            idle_endurance_s: cfg.battery.idle_endurance_s,
        }
    }
}

/// The vehicle.
#[derive(Debug, Clone)]
pub struct Vehicle {
    p: VehicleParams,
    position_ned_m: Vector3<f64>,
    velocity_ned_mps: Vector3<f64>,
    accel_ned_mps2: Vector3<f64>,
    yaw_rad: f64,
    yaw_rate_rps: f64,
    yaw_target_rad: Option<f64>,
    armed: bool,
    landed: bool,
    custom_mode: u32,
    behaviour: Behaviour,
    hold_ned_m: Vector3<f64>,
    guided: GuidedTarget,
    takeoff_alt_m: Option<f64>,
    rtl_phase: RtlPhase,
    rtl_alt_m: f64,
    on_ground_since_us: u64,
    setpoints: VecDeque<u64>,
    last_setpoint_us: Option<u64>,
    last_peer_heartbeat_us: Option<u64>,
    link_lost: bool,
    armed_s: f64,
    idle_s: f64,
    texts: Vec<(u8, String)>,
}

/// Unit vector times speed towards `err`: the speed limit, the braking distance under `a_max`
/// and a proportional term near the target.
fn approach_speed(dist: f64, v_max: f64, a_max: f64) -> f64 {
    v_max.min((2.0 * a_max * dist).sqrt()).min(KP_POS * dist)
}

fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

impl Vehicle {
    /// A disarmed vehicle on the ground at its start position, in STABILIZE / MANUAL.
    pub fn new(p: VehicleParams) -> Self {
        let start = Vector3::new(p.start_ne_m.x, p.start_ne_m.y, 0.0);
        let (custom_mode, behaviour) = match p.firmware {
            Firmware::ArduPilot => (ardupilot::STABILIZE, Behaviour::Manual),
            Firmware::Px4 => (px4::mode(px4::MANUAL, 0), Behaviour::Manual),
        };
        Self {
            p,
            position_ned_m: start,
            velocity_ned_mps: Vector3::zeros(),
            accel_ned_mps2: Vector3::zeros(),
            yaw_rad: 0.0,
            yaw_rate_rps: 0.0,
            yaw_target_rad: None,
            armed: false,
            landed: true,
            custom_mode,
            behaviour,
            hold_ned_m: start,
            guided: GuidedTarget::Position(start),
            takeoff_alt_m: None,
            rtl_phase: RtlPhase::Climb,
            rtl_alt_m: 0.0,
            on_ground_since_us: 0,
            setpoints: VecDeque::new(),
            last_setpoint_us: None,
            last_peer_heartbeat_us: None,
            link_lost: false,
            armed_s: 0.0,
            idle_s: 0.0,
            texts: Vec::new(),
        }
    }

    /// The firmware.
    pub fn firmware(&self) -> Firmware {
        self.p.firmware
    }

    /// Position, NED metres.
    pub fn position_ned_m(&self) -> Vector3<f64> {
        self.position_ned_m
    }

    /// Velocity, NED m/s.
    pub fn velocity_ned_mps(&self) -> Vector3<f64> {
        self.velocity_ned_mps
    }

    /// Heading, radians from north.
    pub fn yaw_rad(&self) -> f64 {
        self.yaw_rad
    }

    /// Roll, pitch, yaw (radians): the tilt a multicopter needs for its acceleration.
    pub fn attitude_rpy_rad(&self) -> Vector3<f64> {
        let (s, c) = self.yaw_rad.sin_cos();
        let a = self.accel_ned_mps2;
        let forward = c * a.x + s * a.y;
        let right = -s * a.x + c * a.y;
        Vector3::new(
            (right / G_MPS2).atan(),
            -(forward / G_MPS2).atan(),
            self.yaw_rad,
        )
    }

    /// Yaw rate, rad/s.
    pub fn yaw_rate_rps(&self) -> f64 {
        self.yaw_rate_rps
    }

    /// Armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// On the ground.
    pub fn landed(&self) -> bool {
        self.landed
    }

    /// The custom mode as in HEARTBEAT.
    pub fn custom_mode(&self) -> u32 {
        self.custom_mode
    }

    /// What the current mode does.
    pub fn behaviour(&self) -> Behaviour {
        self.behaviour
    }

    /// Remaining battery charge, percent.
    pub fn battery_pct(&self) -> f64 {
        let used = self.armed_s / self.p.armed_endurance_s + self.idle_s / self.p.idle_endurance_s;
        (100.0 * (1.0 - used)).clamp(0.0, 100.0)
    }

    /// Status texts queued since the last call (severity, text).
    pub fn take_texts(&mut self) -> Vec<(u8, String)> {
        std::mem::take(&mut self.texts)
    }

    fn say(&mut self, severity: u8, text: impl Into<String>) {
        self.texts.push((severity, text.into()));
    }

    fn enter(&mut self, custom_mode: u32, behaviour: Behaviour) {
        self.custom_mode = custom_mode;
        if behaviour == self.behaviour {
            return;
        }
        self.behaviour = behaviour;
        self.hold_ned_m = self.position_ned_m;
        self.takeoff_alt_m = None;
        match behaviour {
            Behaviour::Guided => self.guided = GuidedTarget::Position(self.position_ned_m),
            Behaviour::Rtl => {
                self.rtl_phase = RtlPhase::Climb;
                self.rtl_alt_m = self.p.rtl_altitude_m.max(-self.position_ned_m.z);
            }
            _ => {}
        }
    }

    fn hold_mode(&self) -> u32 {
        match self.p.firmware {
            Firmware::ArduPilot => ardupilot::LOITER,
            Firmware::Px4 => px4::mode(px4::AUTO, px4::SUB_LOITER),
        }
    }

    fn rtl_mode(&self) -> u32 {
        match self.p.firmware {
            Firmware::ArduPilot => ardupilot::RTL,
            Firmware::Px4 => px4::mode(px4::AUTO, px4::SUB_RTL),
        }
    }

    fn land_mode(&self) -> u32 {
        match self.p.firmware {
            Firmware::ArduPilot => ardupilot::LAND,
            Firmware::Px4 => px4::mode(px4::AUTO, px4::SUB_LAND),
        }
    }

    /// Setpoints arrived at the OFFBOARD rate during the last second.
    pub fn setpoint_stream_ok(&self, now_us: u64) -> bool {
        let recent = self
            .setpoints
            .iter()
            .filter(|&&t| now_us.saturating_sub(t) <= 1_000_000)
            .count();
        recent >= self.p.offboard_min_count
            && self
                .last_setpoint_us
                .is_some_and(|t| now_us.saturating_sub(t) <= self.p.offboard_loss_us)
    }

    /// MAV_CMD_DO_SET_MODE / SET_MODE: `main` = param2 (ArduPilot custom mode, PX4 main
    /// mode), `sub` = param3 (PX4 sub mode).
    pub fn set_mode(&mut self, base_mode: u32, main: u32, sub: u32, now_us: u64) -> Outcome {
        const CUSTOM_MODE_ENABLED: u32 = 1;
        if base_mode & CUSTOM_MODE_ENABLED == 0 {
            return Outcome::with(MavResult::MAV_RESULT_UNSUPPORTED);
        }
        let target = match self.p.firmware {
            Firmware::ArduPilot => match main {
                ardupilot::STABILIZE => Some((main, Behaviour::Manual)),
                ardupilot::GUIDED => Some((main, Behaviour::Guided)),
                ardupilot::LOITER => Some((main, Behaviour::Hold)),
                ardupilot::RTL => Some((main, Behaviour::Rtl)),
                ardupilot::LAND => Some((main, Behaviour::Land)),
                _ => None,
            },
            Firmware::Px4 => match (main, sub) {
                (px4::MANUAL, _) | (px4::ALTCTL, _) => {
                    Some((px4::mode(main, 0), Behaviour::Manual))
                }
                (px4::POSCTL, _) => Some((px4::mode(main, 0), Behaviour::Hold)),
                (px4::AUTO, px4::SUB_TAKEOFF) => Some((px4::mode(main, sub), Behaviour::Takeoff)),
                (px4::AUTO, 0) | (px4::AUTO, px4::SUB_LOITER) => {
                    Some((px4::mode(main, px4::SUB_LOITER), Behaviour::Hold))
                }
                (px4::AUTO, px4::SUB_RTL) => Some((px4::mode(main, sub), Behaviour::Rtl)),
                (px4::AUTO, px4::SUB_LAND) => Some((px4::mode(main, sub), Behaviour::Land)),
                (px4::OFFBOARD, _) => Some((px4::mode(main, 0), Behaviour::Guided)),
                _ => None,
            },
        };
        let Some((custom, behaviour)) = target else {
            self.say(
                severity::WARNING,
                format!("Mode change to {main}/{sub} failed: unsupported"),
            );
            return Outcome::with(MavResult::MAV_RESULT_UNSUPPORTED);
        };
        if self.p.firmware == Firmware::Px4
            && behaviour == Behaviour::Guided
            && !self.setpoint_stream_ok(now_us)
        {
            self.say(
                severity::WARNING,
                "Switching to Offboard is currently not available",
            );
            return Outcome::with(MavResult::MAV_RESULT_DENIED);
        }
        self.enter(custom, behaviour);
        if behaviour == Behaviour::Takeoff {
            self.takeoff_alt_m = Some(self.p.takeoff_altitude_m);
        }
        Outcome::accepted()
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM.
    pub fn arm(&mut self, arm: bool, force: bool, now_us: u64) -> Outcome {
        if !arm {
            if !self.armed {
                return Outcome::accepted();
            }
            if !self.landed && !force {
                self.say(severity::WARNING, "Disarm denied: vehicle in the air");
                return Outcome::with(MavResult::MAV_RESULT_DENIED);
            }
            self.disarm("Disarmed by command");
            return Outcome::accepted();
        }
        if self.armed {
            return Outcome::accepted();
        }
        if now_us < self.p.arm_delay_us && !force {
            self.say(
                severity::WARNING,
                match self.p.firmware {
                    Firmware::ArduPilot => "PreArm: Need Position Estimate",
                    Firmware::Px4 => "Arming denied: Need Position Estimate",
                },
            );
            return Outcome::with(MavResult::MAV_RESULT_DENIED);
        }
        if matches!(self.behaviour, Behaviour::Rtl | Behaviour::Land) && !force {
            self.say(severity::WARNING, "Arm: Mode not armable");
            return Outcome::with(MavResult::MAV_RESULT_DENIED);
        }
        self.armed = true;
        self.on_ground_since_us = now_us;
        self.say(severity::INFO, "Arming motors");
        Outcome::accepted()
    }

    fn disarm(&mut self, why: &str) {
        self.armed = false;
        self.takeoff_alt_m = None;
        let text = format!("{why}: disarming");
        self.say(severity::NOTICE, text);
    }

    /// MAV_CMD_NAV_TAKEOFF with param7.
    pub fn takeoff(&mut self, param7: f64, _now_us: u64) -> Outcome {
        match self.p.firmware {
            Firmware::ArduPilot => {
                if self.behaviour != Behaviour::Guided || !self.armed || !self.landed {
                    self.say(
                        severity::WARNING,
                        "Takeoff: needs GUIDED, armed, on the ground",
                    );
                    return Outcome::with(MavResult::MAV_RESULT_FAILED);
                }
                if !(param7.is_finite() && param7 > 0.0) {
                    return Outcome::with(MavResult::MAV_RESULT_DENIED);
                }
                self.takeoff_alt_m = Some(param7);
                self.say(severity::INFO, format!("Takeoff to {param7:.1} m"));
                Outcome::accepted()
            }
            Firmware::Px4 => {
                if !self.armed || !self.landed {
                    self.say(severity::WARNING, "Takeoff denied: disarmed or in the air");
                    return Outcome::with(MavResult::MAV_RESULT_DENIED);
                }
                // param7 is AMSL; a value at or below home altitude is read as relative.
                let alt = if param7.is_finite() {
                    let rel = param7 - self.p.home_alt_m;
                    if rel > 0.5 {
                        rel
                    } else {
                        param7
                    }
                } else {
                    self.p.takeoff_altitude_m
                };
                if !(alt.is_finite() && alt > 0.0) {
                    return Outcome::with(MavResult::MAV_RESULT_DENIED);
                }
                self.enter(px4::mode(px4::AUTO, px4::SUB_TAKEOFF), Behaviour::Takeoff);
                self.takeoff_alt_m = Some(alt);
                Outcome::accepted()
            }
        }
    }

    /// MAV_CMD_NAV_RETURN_TO_LAUNCH.
    pub fn return_to_launch(&mut self) -> Outcome {
        let m = self.rtl_mode();
        self.enter(m, Behaviour::Rtl);
        Outcome::accepted()
    }

    /// MAV_CMD_NAV_LAND.
    pub fn land(&mut self) -> Outcome {
        let m = self.land_mode();
        self.enter(m, Behaviour::Land);
        Outcome::accepted()
    }

    /// A HEARTBEAT from a peer (GCS, companion) arrived: the data link is alive.
    pub fn peer_heartbeat(&mut self, now_us: u64) {
        self.last_peer_heartbeat_us = Some(now_us);
        if self.link_lost {
            self.link_lost = false;
            self.say(severity::INFO, "Data link regained");
        }
    }

    /// SET_POSITION_TARGET_LOCAL_NED (validated). Returns whether it is being followed.
    pub fn setpoint(&mut self, sp: &Setpoint, now_us: u64) -> bool {
        self.setpoints.push_back(now_us);
        while self
            .setpoints
            .front()
            .is_some_and(|&t| now_us.saturating_sub(t) > 1_000_000)
        {
            self.setpoints.pop_front();
        }
        self.last_setpoint_us = Some(now_us);
        let may_follow = self.behaviour == Behaviour::Guided
            && self.armed
            && (!self.landed || self.p.firmware == Firmware::Px4);
        if !may_follow {
            return false;
        }
        let here = self.position_ned_m;
        if sp.position_ned_m.iter().any(Option::is_some) {
            let base = if sp.offset { here } else { Vector3::zeros() };
            let axis = |i: usize| match sp.position_ned_m[i] {
                Some(v) => base[i] + v,
                None => here[i],
            };
            let target = Vector3::new(axis(0), axis(1), axis(2).min(0.0));
            self.guided = GuidedTarget::Position(target);
        } else if let Some(v) = sp.velocity_ned_mps {
            self.guided = GuidedTarget::Velocity(v, now_us);
        } else if sp.yaw_rad.is_none() {
            return false;
        }
        if let Some(y) = sp.yaw_rad {
            self.yaw_target_rad = Some(y);
        }
        // A setpoint replaces a takeoff in progress (ArduPilot).
        self.takeoff_alt_m = None;
        true
    }

    /// Advance by `dt_us` to simulation time `now_us`.
    pub fn step(&mut self, dt_us: u64, now_us: u64) {
        let dt = dt_us as f64 * 1e-6;
        if self.armed {
            self.armed_s += dt;
        } else {
            self.idle_s += dt;
        }
        self.failsafes(now_us);

        if !self.armed {
            self.accel_ned_mps2 = Vector3::zeros();
            if self.landed {
                self.velocity_ned_mps = Vector3::zeros();
            } else {
                // Motors off in the air: it falls.
                self.velocity_ned_mps.z += G_MPS2 * dt;
                self.integrate(dt, now_us);
            }
            return;
        }

        if self.landed {
            let lift_off = self.takeoff_alt_m.is_some()
                || (self.p.firmware == Firmware::Px4
                    && self.behaviour == Behaviour::Guided
                    && match self.guided {
                        GuidedTarget::Position(t) => t.z < self.position_ned_m.z - 0.3,
                        GuidedTarget::Velocity(v, _) => v.z < -0.1,
                    });
            if !lift_off {
                self.velocity_ned_mps = Vector3::zeros();
                self.accel_ned_mps2 = Vector3::zeros();
                if self.p.disarm_delay_us > 0
                    && now_us.saturating_sub(self.on_ground_since_us) >= self.p.disarm_delay_us
                {
                    self.disarm("Auto disarm on the ground");
                }
                return;
            }
            self.landed = false;
        }

        let v_des = self.desired_velocity(now_us);
        let a_max = self.p.max_accel_mps2;
        let dv_max = a_max * dt;
        let v = self.velocity_ned_mps;
        let mut dv_xy = v_des.xy() - v.xy();
        let n = dv_xy.norm();
        if n > dv_max {
            dv_xy *= dv_max / n;
        }
        let dv_z = (v_des.z - v.z).clamp(-dv_max, dv_max);
        let dv = Vector3::new(dv_xy.x, dv_xy.y, dv_z);
        self.velocity_ned_mps += dv;
        self.accel_ned_mps2 = if dt > 0.0 { dv / dt } else { Vector3::zeros() };

        // Yaw.
        let yaw_before = self.yaw_rad;
        if let Some(y) = self.yaw_target_rad {
            let err = wrap_pi(y - self.yaw_rad);
            let step = self.p.max_yaw_rate_rps * dt;
            self.yaw_rad = wrap_pi(self.yaw_rad + err.clamp(-step, step));
        }
        self.yaw_rate_rps = if dt > 0.0 {
            wrap_pi(self.yaw_rad - yaw_before) / dt
        } else {
            0.0
        };
        self.integrate(dt, now_us);
        self.after_step(now_us);
    }

    fn integrate(&mut self, dt: f64, now_us: u64) {
        self.position_ned_m += self.velocity_ned_mps * dt;
        if self.position_ned_m.z >= 0.0 {
            self.position_ned_m.z = 0.0;
            if !self.landed && self.velocity_ned_mps.z >= 0.0 {
                self.touch_down(now_us);
            }
            self.velocity_ned_mps.z = self.velocity_ned_mps.z.min(0.0);
        }
    }

    fn touch_down(&mut self, now_us: u64) {
        self.landed = true;
        self.velocity_ned_mps = Vector3::zeros();
        self.accel_ned_mps2 = Vector3::zeros();
        self.on_ground_since_us = now_us;
        self.hold_ned_m = self.position_ned_m;
        if self.armed && matches!(self.behaviour, Behaviour::Land | Behaviour::Rtl) {
            self.disarm("Land complete");
        }
    }

    fn position_velocity(&self, target: Vector3<f64>) -> Vector3<f64> {
        let p = self.position_ned_m;
        let a = self.p.max_accel_mps2;
        let err = target.xy() - p.xy();
        let d = err.norm();
        let v_xy = if d > 1e-9 {
            err / d * approach_speed(d, self.p.max_speed_mps, a)
        } else {
            Vector2::zeros()
        };
        let ez = target.z - p.z;
        let vz_max = if ez < 0.0 {
            self.p.climb_rate_mps
        } else {
            self.p.descent_rate_mps
        };
        let v_z = ez.signum() * approach_speed(ez.abs(), vz_max, a);
        Vector3::new(v_xy.x, v_xy.y, v_z)
    }

    fn desired_velocity(&mut self, now_us: u64) -> Vector3<f64> {
        let p = self.position_ned_m;
        match self.behaviour {
            Behaviour::Manual | Behaviour::Hold => self.position_velocity(self.hold_ned_m),
            Behaviour::Guided | Behaviour::Takeoff => {
                if let Some(alt) = self.takeoff_alt_m {
                    let t = Vector3::new(self.hold_ned_m.x, self.hold_ned_m.y, -alt);
                    return self.position_velocity(t);
                }
                match self.guided {
                    GuidedTarget::Position(t) => self.position_velocity(t),
                    GuidedTarget::Velocity(v, since) => {
                        if self.p.firmware == Firmware::ArduPilot
                            && now_us.saturating_sub(since) > VELOCITY_TIMEOUT_US
                        {
                            self.guided = GuidedTarget::Position(p);
                            return self.position_velocity(p);
                        }
                        let mut xy = v.xy();
                        if xy.norm() > self.p.max_speed_mps {
                            xy *= self.p.max_speed_mps / xy.norm();
                        }
                        let z = v.z.clamp(-self.p.climb_rate_mps, self.p.descent_rate_mps);
                        Vector3::new(xy.x, xy.y, z)
                    }
                }
            }
            Behaviour::Rtl => {
                let home = Vector3::new(self.p.start_ne_m.x, self.p.start_ne_m.y, 0.0);
                match self.rtl_phase {
                    RtlPhase::Climb => {
                        let t = Vector3::new(p.x, p.y, -self.rtl_alt_m);
                        self.position_velocity(t)
                    }
                    RtlPhase::Return => {
                        let t = Vector3::new(home.x, home.y, -self.rtl_alt_m);
                        self.position_velocity(t)
                    }
                    RtlPhase::Descend => {
                        let mut v = self.position_velocity(Vector3::new(home.x, home.y, p.z));
                        v.z = self.descent_speed();
                        v
                    }
                }
            }
            Behaviour::Land => {
                let mut v =
                    self.position_velocity(Vector3::new(self.hold_ned_m.x, self.hold_ned_m.y, p.z));
                v.z = self.descent_speed();
                v
            }
        }
    }

    /// Descent speed of a landing: the descent rate high up, the landing speed below 10 m.
    fn descent_speed(&self) -> f64 {
        if -self.position_ned_m.z > 10.0 {
            self.p.descent_rate_mps
        } else {
            self.p.land_speed_mps
        }
    }

    fn after_step(&mut self, _now_us: u64) {
        let p = self.position_ned_m;
        match self.behaviour {
            Behaviour::Guided | Behaviour::Takeoff => {
                if let Some(alt) = self.takeoff_alt_m {
                    if (p.z + alt).abs() < REACHED_M {
                        self.takeoff_alt_m = None;
                        let reached = Vector3::new(self.hold_ned_m.x, self.hold_ned_m.y, -alt);
                        if self.behaviour == Behaviour::Takeoff {
                            let m = self.hold_mode();
                            self.enter(m, Behaviour::Hold);
                            self.hold_ned_m = reached;
                        } else {
                            self.guided = GuidedTarget::Position(reached);
                        }
                        self.say(severity::INFO, "Takeoff complete");
                    }
                }
            }
            Behaviour::Rtl => {
                let home = self.p.start_ne_m;
                match self.rtl_phase {
                    RtlPhase::Climb if -p.z >= self.rtl_alt_m - REACHED_M => {
                        self.rtl_phase = RtlPhase::Return;
                    }
                    RtlPhase::Return if (p.xy() - home).norm() < 0.5 => {
                        self.rtl_phase = RtlPhase::Descend;
                    }
                    _ => {}
                }
            }
            _ => {}
        }
    }

    fn failsafes(&mut self, now_us: u64) {
        if self.p.firmware != Firmware::Px4 {
            return;
        }
        // COM_OF_LOSS_T: OFFBOARD without setpoints -> AUTO.LOITER (hold).
        if self.behaviour == Behaviour::Guided
            && self
                .last_setpoint_us
                .is_none_or(|t| now_us.saturating_sub(t) > self.p.offboard_loss_us)
            && self.armed
        {
            let m = self.hold_mode();
            self.enter(m, Behaviour::Hold);
            self.say(
                severity::WARNING,
                "Failsafe: no offboard setpoints, holding",
            );
        }
        // Data-link loss.
        if self.armed
            && !self.link_lost
            && self.p.link_loss_action != LinkLossAction::None
            && self
                .last_peer_heartbeat_us
                .is_some_and(|t| now_us.saturating_sub(t) > self.p.link_loss_us)
        {
            self.link_lost = true;
            self.say(severity::WARNING, "Failsafe: data link lost");
            match self.p.link_loss_action {
                LinkLossAction::None => {}
                LinkLossAction::Hold => {
                    let m = self.hold_mode();
                    self.enter(m, Behaviour::Hold);
                }
                LinkLossAction::Rtl => {
                    self.return_to_launch();
                }
                LinkLossAction::Land => {
                    self.land();
                }
                LinkLossAction::Disarm => self.disarm("Data link lost"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const DT: u64 = 20_000;

    fn vehicle(fw: Firmware) -> Vehicle {
        Vehicle::new(VehicleParams::from_config(&SitlConfig::default(), fw))
    }

    fn run(v: &mut Vehicle, t: &mut u64, seconds: f64) {
        let steps = (seconds * 1e6 / DT as f64).round() as u64;
        for _ in 0..steps {
            *t += DT;
            v.step(DT, *t);
        }
    }

    fn pos_sp(x: f64, y: f64, z: f64) -> Setpoint {
        Setpoint {
            position_ned_m: [Some(x), Some(y), Some(z)],
            velocity_ned_mps: None,
            yaw_rad: None,
            offset: false,
        }
    }

    #[test]
    fn ardupilot_guided_takeoff_goto_and_land() {
        let mut v = vehicle(Firmware::ArduPilot);
        let mut t = 0;
        assert_eq!(
            v.takeoff(10.0, t).result,
            MavResult::MAV_RESULT_FAILED,
            "not guided"
        );
        assert_eq!(
            v.set_mode(1, 4, 0, t).result,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(
            v.takeoff(10.0, t).result,
            MavResult::MAV_RESULT_FAILED,
            "disarmed"
        );
        assert!(!v.setpoint(&pos_sp(5.0, 0.0, -10.0), t));
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        assert!(!v.setpoint(&pos_sp(5.0, 0.0, -10.0), t), "on the ground");
        assert_eq!(v.takeoff(10.0, t).result, MavResult::MAV_RESULT_ACCEPTED);
        run(&mut v, &mut t, 8.0);
        assert!(!v.landed());
        assert_relative_eq!(v.position_ned_m().z, -10.0, epsilon = 0.1);
        assert!(v.setpoint(&pos_sp(30.0, 0.0, -10.0), t));
        let mut max_speed: f64 = 0.0;
        for _ in 0..500 {
            t += DT;
            v.step(DT, t);
            max_speed = max_speed.max(v.velocity_ned_mps().xy().norm());
        }
        assert!(max_speed <= 5.0 + 1e-9 && max_speed > 4.9, "{max_speed}");
        assert_relative_eq!(v.position_ned_m().x, 30.0, epsilon = 0.05);
        assert_eq!(v.arm(false, false, t).result, MavResult::MAV_RESULT_DENIED);
        assert_eq!(v.land().result, MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.custom_mode(), ardupilot::LAND);
        run(&mut v, &mut t, 30.0);
        assert!(v.landed() && !v.armed());
        assert_relative_eq!(v.position_ned_m().x, 30.0, epsilon = 0.05);
    }

    #[test]
    fn arm_delay_rtl_and_auto_disarm() {
        let mut cfg = SitlConfig::default();
        cfg.vehicle.arm_delay_s = 2.0;
        let mut v = Vehicle::new(VehicleParams::from_config(&cfg, Firmware::ArduPilot));
        let mut t = 0;
        v.set_mode(1, 4, 0, t);
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_DENIED);
        assert!(v
            .take_texts()
            .iter()
            .any(|(_, s)| s.contains("Need Position Estimate")));
        run(&mut v, &mut t, 2.0);
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        run(&mut v, &mut t, 10.5);
        assert!(!v.armed(), "auto disarm after 10 s on the ground");
        v.arm(true, false, t);
        v.takeoff(10.0, t);
        run(&mut v, &mut t, 6.0);
        v.setpoint(&pos_sp(20.0, 10.0, -10.0), t);
        run(&mut v, &mut t, 10.0);
        v.return_to_launch();
        run(&mut v, &mut t, 60.0);
        assert!(v.landed() && !v.armed());
        assert!(
            v.position_ned_m().xy().norm() < 0.5,
            "{}",
            v.position_ned_m()
        );
    }

    #[test]
    fn px4_offboard_needs_a_stream_and_falls_back_to_hold() {
        let mut v = vehicle(Firmware::Px4);
        let mut t = 0;
        let offboard = |v: &mut Vehicle, t| v.set_mode(1, 6, 0, t).result;
        assert_eq!(offboard(&mut v, t), MavResult::MAV_RESULT_DENIED);
        // One setpoint is not a stream.
        v.setpoint(&pos_sp(0.0, 0.0, -5.0), t);
        assert_eq!(offboard(&mut v, t), MavResult::MAV_RESULT_DENIED);
        for _ in 0..4 {
            t += 250_000;
            v.step(DT, t);
            v.setpoint(&pos_sp(0.0, 0.0, -5.0), t);
        }
        assert_eq!(offboard(&mut v, t), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.custom_mode(), 6 << 16);
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        // Keep streaming: it climbs from the ground to the setpoint.
        for _ in 0..200 {
            for _ in 0..5 {
                t += DT;
                v.step(DT, t);
            }
            v.setpoint(&pos_sp(3.0, 0.0, -5.0), t);
        }
        assert_relative_eq!(
            v.position_ned_m(),
            Vector3::new(3.0, 0.0, -5.0),
            epsilon = 0.05
        );
        // Stop streaming: after 1 s it holds in AUTO.LOITER.
        run(&mut v, &mut t, 1.2);
        assert_eq!(v.custom_mode(), px4::mode(4, 3));
        assert_eq!(v.behaviour(), Behaviour::Hold);
        run(&mut v, &mut t, 3.0);
        assert_relative_eq!(
            v.position_ned_m(),
            Vector3::new(3.0, 0.0, -5.0),
            epsilon = 0.05
        );
    }

    #[test]
    fn px4_link_loss_action() {
        let mut cfg = SitlConfig::default();
        cfg.px4.link_loss_action = LinkLossAction::Land;
        cfg.px4.link_loss_timeout_s = 2.0;
        let mut v = Vehicle::new(VehicleParams::from_config(&cfg, Firmware::Px4));
        let mut t = 0;
        v.peer_heartbeat(t);
        v.arm(true, false, t);
        v.takeoff(f64::NAN, t);
        run(&mut v, &mut t, 1.5);
        v.peer_heartbeat(t);
        run(&mut v, &mut t, 2.5);
        assert_eq!(v.custom_mode(), px4::mode(4, 6), "AUTO.LAND after the loss");
        run(&mut v, &mut t, 20.0);
        assert!(v.landed() && !v.armed());
    }
}
