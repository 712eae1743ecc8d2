//! The simulated vehicle: a kinematic point mass with speed, climb and acceleration limits,
//! and the boot, mode, arming and ground logic of an ArduPilot Copter or a PX4 multicopter, as
//! far as a companion computer or a ground station sees it. Pure: simulation time comes in as
//! microseconds.
//!
//! - ArduPilot (ArduCopter 4.7): STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9, BRAKE 17.
//!   It boots for `boot_mode_change_s` (HEARTBEAT BOOT), then says "ArduPilot Ready" and
//!   reads its flight-mode switch: STABILIZE, whatever was set before. DO_SET_MODE is accepted
//!   while disarmed; arming fails (MAV_RESULT_FAILED, "PreArm: Need Position Estimate") until
//!   the EKF uses GPS (`arm_delay_s`), and in RTL/LAND/BRAKE ("Arm: Mode not armable").
//!   NAV_TAKEOFF needs GUIDED, armed and landed; the motors spool up (`takeoff_spool_s`) and
//!   only then does the copter leave the ground. A position or velocity target received in
//!   GUIDED replaces the take-off target: before lift-off the copter stays on the ground (the
//!   GUIDED position controller does nothing while landed, `ModeGuided::pos_control_run`), its
//!   motors drop to idle and it disarms `disarm_delay_s` later (`Copter::auto_disarm_check`);
//!   once climbing the target is followed. BRAKE stops at 7.5 m/s^2 and holds
//!   (`BRAKE_MODE_DECEL_RATE`). LAND (and the end of RTL) touches down and disarms.
//! - PX4: main mode in bits 16..24, sub mode in 24..32 (MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4
//!   with TAKEOFF 2 / LOITER 3 / RTL 5 / LAND 6, OFFBOARD 6). Arming is temporarily rejected
//!   ("Arming denied: Resolve system health failures first") for `arm_delay_s`. OFFBOARD is
//!   denied unless setpoints arrived at `offboard_min_rate_hz` during the last second; in
//!   OFFBOARD the vehicle follows them (spooling up and lifting off when they are above it);
//!   armed without a setpoint for `offboard_loss_timeout_s` it applies
//!   `offboard_loss_action` (default RTL, climbing to `px4.rtl_altitude_m`, as PX4 SIH does
//!   without RC); AUTO.LOITER (DO_SET_MODE 1, 4, 3) is accepted at any time. On data-link
//!   loss it applies `link_loss_action`. Every disarm restores the last armable mode the user
//!   chose ([`Vehicle::mode_after_disarm`], PX4 `UserModeIntention::onDisarm`): after a LAND
//!   from OFFBOARD the disarmed vehicle reports OFFBOARD again while setpoints stream.
//!   Entering AUTO.LAND or AUTO.RTL counts a landing activation
//!   ([`Vehicle::landing_activations`]): the engine then neutralises the gimbal as PX4's
//!   navigator does.
//! - Both: armed on the ground with the motors at idle for `disarm_delay_s` disarms.
//!
//! The position loop asks for `gain x distance` (within the speed limit and the braking
//! distance): a moving setpoint is trailed by `1 / gain` seconds (ArduPilot measured 1.3 s).

use std::collections::VecDeque;

use nalgebra::{Vector2, Vector3};
use radiovis::config::micros;
use radiovis::mavlink::apm::{MavLandedState, MavResult, MavState, MavVtolState};
use radiovis::mavlink::consts::severity;
use radiovis::mavlink::AutopilotKind;

use super::config::{LinkLossAction, OffboardLossAction, SitlConfig, VehicleSection};

const G_MPS2: f64 = 9.81;
/// Position error below which a target counts as reached, metres.
const REACHED_M: f64 = 0.1;
/// ArduPilot stops after a velocity target this old (GUID_TIMEOUT), microseconds.
const VELOCITY_TIMEOUT_US: u64 = 3_000_000;
/// ArduPilot BRAKE: horizontal deceleration, m/s^2 (BRAKE_MODE_DECEL_RATE 750 cm/s^2).
pub const BRAKE_DECEL_MPS2: f64 = 7.5;
/// ArduPilot BRAKE: below this horizontal speed the vehicle has stopped and holds, m/s.
const BRAKE_STOPPED_MPS: f64 = 0.05;
/// Gain of the vertical position loop, 1/s (climbs and descents end in a short exponential).
const VERTICAL_GAIN_PER_S: f64 = 2.0;
/// ArduPilot's default PSC_JERK_XY, m/s^3 (`POSCONTROL_JERK_NE_MSSS`).
pub const DEFAULT_JERK_MPS3: f64 = 5.0;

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
    /// Stop at the braking deceleration, then hold (ArduPilot BRAKE).
    Brake,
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

/// Vehicle parameters (from [`SitlConfig`]; some change at run time through the parameter
/// protocol, see [`Vehicle::set_param`]).
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    /// ArduPilot or PX4.
    pub firmware: AutopilotKind,
    /// The speeds, accelerations, gain and RTL altitude as configured (`[vehicle]`, with the
    /// firmware's RTL altitude); the parameter protocol changes some at run time. Its
    /// durations in seconds are not read: the microsecond fields below are.
    pub vehicle: VehicleSection,
    /// Motor spool-up before a take-off leaves the ground, us.
    pub takeoff_spool_us: u64,
    /// ArduPilot: end of boot (mode switch read), us.
    pub boot_us: u64,
    /// GPS 3D fix from this sim time, us.
    pub gps_fix_us: u64,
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
    /// PX4 action when the OFFBOARD setpoints stop.
    pub offboard_loss_action: OffboardLossAction,
    /// PX4 default takeoff altitude, metres.
    pub takeoff_altitude_m: f64,
    /// Battery: full to empty while armed, s.
    pub armed_endurance_s: f64,
    /// Battery: full to empty while disarmed, s.
    pub idle_endurance_s: f64,
}

impl VehicleParams {
    /// The start position on the ground (home), NED metres.
    pub fn start_ned_m(&self) -> Vector3<f64> {
        let [n, e] = self.vehicle.start_ne_m;
        Vector3::new(n, e, 0.0)
    }

    /// The parameters of `cfg` for `firmware`.
    pub fn from_config(cfg: &SitlConfig, firmware: AutopilotKind) -> Self {
        let v = &cfg.vehicle;
        let arm_delay_us = micros(cfg.arm_delay_s(firmware));
        Self {
            firmware,
            vehicle: VehicleSection {
                rtl_altitude_m: match firmware {
                    AutopilotKind::ArduPilot => v.rtl_altitude_m,
                    AutopilotKind::Px4 => cfg.px4.rtl_altitude_m,
                },
                ..v.clone()
            },
            takeoff_spool_us: micros(v.takeoff_spool_s),
            boot_us: match firmware {
                AutopilotKind::ArduPilot => micros(v.boot_mode_change_s),
                AutopilotKind::Px4 => 0,
            },
            gps_fix_us: micros(v.gps_fix_s).min(arm_delay_us),
            arm_delay_us,
            disarm_delay_us: micros(v.disarm_delay_s),
            home_alt_m: cfg.home.alt_m,
            offboard_loss_us: micros(cfg.px4.offboard_loss_timeout_s),
            offboard_min_count: cfg.px4.offboard_min_rate_hz.ceil().max(1.0) as usize,
            link_loss_us: micros(cfg.px4.link_loss_timeout_s),
            link_loss_action: cfg.px4.link_loss_action,
            offboard_loss_action: cfg.px4.offboard_loss_action,
            takeoff_altitude_m: cfg.px4.takeoff_altitude_m,
            armed_endurance_s: cfg.battery.armed_endurance_s,
            idle_endurance_s: cfg.battery.idle_endurance_s,
        }
    }
}

/// A vehicle setting the parameter protocol may change (see `super::params`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// Horizontal speed limit, m/s (ArduPilot WPNAV_SPEED, PX4 MPC_XY_VEL_MAX).
    MaxSpeed,
    /// Horizontal acceleration limit, m/s^2 (WPNAV_ACCEL, MPC_ACC_HOR); the position gain
    /// scales with its inverse.
    MaxAccel,
    /// Horizontal jerk limit, m/s^3 (PSC_JERK_XY); the position gain scales with it.
    Jerk,
    /// Climb rate, m/s.
    ClimbRate,
    /// Descent rate, m/s.
    DescentRate,
    /// Final landing speed, m/s.
    LandSpeed,
    /// RTL altitude, metres.
    RtlAltitude,
    /// Auto-disarm delay on the ground, seconds (0 = never).
    DisarmDelay,
    /// PX4 NAV_TAKEOFF default altitude, metres.
    TakeoffAltitude,
    /// PX4 OFFBOARD loss timeout, seconds.
    OffboardLoss,
    /// PX4 data-link loss timeout, seconds.
    LinkLossTimeout,
    /// PX4 data-link loss action (NAV_DLL_ACT: 0 none, 1 hold, 2 RTL, 3 land, 6 disarm).
    LinkLossAction,
    /// Motor spool-up before a take-off, seconds (PX4 COM_SPOOLUP_TIME).
    SpoolTime,
}

/// The vehicle.
#[derive(Debug, Clone)]
pub struct Vehicle {
    p: VehicleParams,
    /// Configured acceleration and PSC_JERK_XY, for the gain scaling of [`Setting::MaxAccel`]
    /// and [`Setting::Jerk`].
    accel0_mps2: f64,
    gain0_per_s: f64,
    jerk_mps3: f64,
    position_ned_m: Vector3<f64>,
    velocity_ned_mps: Vector3<f64>,
    accel_ned_mps2: Vector3<f64>,
    yaw_rad: f64,
    yaw_rate_rps: f64,
    yaw_target_rad: Option<f64>,
    booted: bool,
    armed: bool,
    landed: bool,
    custom_mode: u32,
    behaviour: Behaviour,
    hold_ned_m: Vector3<f64>,
    guided: GuidedTarget,
    takeoff_alt_m: Option<f64>,
    /// Motors spooling up for a take-off until this time.
    spool_until_us: Option<u64>,
    brake_stopped: bool,
    rtl_phase: RtlPhase,
    rtl_alt_m: f64,
    on_ground_since_us: u64,
    setpoints: VecDeque<u64>,
    last_setpoint_us: Option<u64>,
    last_peer_heartbeat_us: Option<u64>,
    link_lost: bool,
    /// PX4 `_nav_state_after_disarming`: the last mode the user chose that allows arming and
    /// is not a take-off (custom mode, behaviour).
    mode_after_disarm: Option<(u32, Behaviour)>,
    /// PX4: disarmed with OFFBOARD restored as the user's intention: OFFBOARD while the
    /// setpoints stream, AUTO.LOITER while they do not.
    offboard_intended: bool,
    landing_activations: u32,
    armed_s: f64,
    idle_s: f64,
    texts: Vec<(u8, String)>,
}

/// Speed towards a target `dist` away: the speed limit, the braking distance under `a_max`
/// and the position gain `kp` near the target.
fn approach_speed(dist: f64, v_max: f64, a_max: f64, kp: f64) -> f64 {
    v_max.min((2.0 * a_max * dist).sqrt()).min(kp * dist)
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
    /// A disarmed vehicle on the ground at its start position, in STABILIZE / MANUAL, booting.
    pub fn new(p: VehicleParams) -> Self {
        let start = p.start_ned_m();
        let (custom_mode, behaviour) = match p.firmware {
            AutopilotKind::ArduPilot => (ardupilot::STABILIZE, Behaviour::Manual),
            AutopilotKind::Px4 => (px4::mode(px4::MANUAL, 0), Behaviour::Manual),
        };
        Self {
            accel0_mps2: p.vehicle.max_accel_mps2,
            gain0_per_s: p.vehicle.position_gain_per_s,
            jerk_mps3: DEFAULT_JERK_MPS3,
            booted: p.firmware == AutopilotKind::Px4 || p.boot_us == 0,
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
            spool_until_us: None,
            brake_stopped: false,
            rtl_phase: RtlPhase::Climb,
            rtl_alt_m: 0.0,
            on_ground_since_us: 0,
            setpoints: VecDeque::new(),
            last_setpoint_us: None,
            last_peer_heartbeat_us: None,
            link_lost: false,
            mode_after_disarm: None,
            offboard_intended: false,
            landing_activations: 0,
            armed_s: 0.0,
            idle_s: 0.0,
            texts: Vec::new(),
        }
    }

    /// The firmware.
    pub fn firmware(&self) -> AutopilotKind {
        self.p.firmware
    }

    /// The parameters now (as changed by [`Vehicle::set_param`]).
    pub fn params(&self) -> &VehicleParams {
        &self.p
    }

    /// PSC_JERK_XY now, m/s^3.
    pub fn jerk_mps3(&self) -> f64 {
        self.jerk_mps3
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

    /// Booted (ArduPilot: past `boot_mode_change_s`; PX4: always).
    pub fn booted(&self) -> bool {
        self.booted
    }

    /// The custom mode as in HEARTBEAT.
    pub fn custom_mode(&self) -> u32 {
        self.custom_mode
    }

    /// What the current mode does.
    pub fn behaviour(&self) -> Behaviour {
        self.behaviour
    }

    /// PX4: how many times AUTO.LAND or AUTO.RTL was entered (from another behaviour). PX4's
    /// `Land::on_activation` and `RTL::on_activation` start the navigator's gimbal-neutral
    /// timer; the engine watches this count.
    pub fn landing_activations(&self) -> u32 {
        self.landing_activations
    }

    /// PX4: the mode (custom mode) a disarm restores, if the user chose one
    /// (`UserModeIntention::change` keeps it unless the mode prevents arming, as LAND and RTL
    /// do, or is a take-off).
    pub fn mode_after_disarm(&self) -> Option<u32> {
        self.mode_after_disarm.map(|(m, _)| m)
    }

    /// The pre-arm checks pass (the estimator uses GPS and the autopilot has booted): arming
    /// would be accepted in an armable mode.
    pub fn ready(&self, now_us: u64) -> bool {
        self.booted && now_us >= self.p.arm_delay_us
    }

    /// The GPS has a 3D fix.
    pub fn gps_fix(&self, now_us: u64) -> bool {
        now_us >= self.p.gps_fix_us
    }

    /// Home is set (the estimator has an absolute position): HOME_POSITION is sent.
    pub fn home_set(&self, now_us: u64) -> bool {
        self.ready(now_us)
    }

    /// EXTENDED_SYS_STATE.landed_state, as each autopilot reports it (ArduPilot
    /// `GCS_MAVLINK_Copter::landed_state`: landed first, then landing, then taking off; PX4
    /// `EXTENDED_SYS_STATE.hpp`: landed, else in air, TAKEOFF/LANDING in those auto modes).
    pub fn landed_state(&self) -> MavLandedState {
        let landing = matches!(self.behaviour, Behaviour::Land)
            || (self.behaviour == Behaviour::Rtl && self.rtl_phase == RtlPhase::Descend);
        let taking_off = self.takeoff_alt_m.is_some()
            && matches!(self.behaviour, Behaviour::Guided | Behaviour::Takeoff);
        if self.landed {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else if landing {
            MavLandedState::MAV_LANDED_STATE_LANDING
        } else if taking_off {
            MavLandedState::MAV_LANDED_STATE_TAKEOFF
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        }
    }

    /// EXTENDED_SYS_STATE.vtol_state: ArduPilot Copter says MC, PX4 says UNDEFINED for a
    /// multicopter that is not a VTOL.
    pub fn vtol_state(&self) -> MavVtolState {
        match self.p.firmware {
            AutopilotKind::ArduPilot => MavVtolState::MAV_VTOL_STATE_MC,
            AutopilotKind::Px4 => MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        }
    }

    /// HEARTBEAT.system_status: ArduPilot BOOT while booting, STANDBY on the ground (armed or
    /// not), ACTIVE in the air; PX4 UNINIT until the pre-flight checks pass, STANDBY disarmed,
    /// ACTIVE armed.
    pub fn system_status(&self, now_us: u64) -> MavState {
        match self.p.firmware {
            AutopilotKind::ArduPilot if !self.booted => MavState::MAV_STATE_BOOT,
            AutopilotKind::ArduPilot if self.landed => MavState::MAV_STATE_STANDBY,
            AutopilotKind::ArduPilot => MavState::MAV_STATE_ACTIVE,
            AutopilotKind::Px4 if self.armed => MavState::MAV_STATE_ACTIVE,
            AutopilotKind::Px4 if self.ready(now_us) => MavState::MAV_STATE_STANDBY,
            AutopilotKind::Px4 => MavState::MAV_STATE_UNINIT,
        }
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

    /// The position loop gain now: the configured one, scaled like ArduPilot's trajectory gain
    /// 0.5 x PSC_JERK_XY / WPNAV_ACCEL when those change.
    pub fn position_gain_per_s(&self) -> f64 {
        self.gain0_per_s
            * (self.jerk_mps3 / DEFAULT_JERK_MPS3)
            * (self.accel0_mps2 / self.p.vehicle.max_accel_mps2)
    }

    /// Apply a parameter-protocol setting (validated: finite; speeds, rates and the jerk > 0,
    /// delays and altitudes >= 0). Returns false if `value` is out of range (nothing changes).
    pub fn set_param(&mut self, setting: Setting, value: f64) -> bool {
        let positive = value.is_finite() && value > 0.0;
        let nonneg = value.is_finite() && value >= 0.0;
        let p = &mut self.p;
        match setting {
            Setting::MaxSpeed if positive => p.vehicle.max_speed_mps = value,
            Setting::MaxAccel if positive => p.vehicle.max_accel_mps2 = value,
            Setting::Jerk if positive => self.jerk_mps3 = value,
            Setting::ClimbRate if positive => p.vehicle.climb_rate_mps = value,
            Setting::DescentRate if positive => p.vehicle.descent_rate_mps = value,
            Setting::LandSpeed if positive => p.vehicle.land_speed_mps = value,
            Setting::RtlAltitude if nonneg => p.vehicle.rtl_altitude_m = value,
            Setting::DisarmDelay if nonneg => p.disarm_delay_us = micros(value),
            Setting::TakeoffAltitude if positive => p.takeoff_altitude_m = value,
            Setting::OffboardLoss if positive => p.offboard_loss_us = micros(value),
            Setting::LinkLossTimeout if positive => p.link_loss_us = micros(value),
            Setting::SpoolTime if nonneg => p.takeoff_spool_us = micros(value),
            Setting::LinkLossAction => {
                p.link_loss_action = match value.round() as i64 {
                    0 => LinkLossAction::None,
                    1 => LinkLossAction::Hold,
                    2 => LinkLossAction::Rtl,
                    3 => LinkLossAction::Land,
                    6 => LinkLossAction::Disarm,
                    _ => return false,
                }
            }
            _ => return false,
        }
        true
    }

    fn enter(&mut self, custom_mode: u32, behaviour: Behaviour) {
        self.custom_mode = custom_mode;
        if behaviour == self.behaviour {
            return;
        }
        self.behaviour = behaviour;
        if self.p.firmware == AutopilotKind::Px4
            && matches!(behaviour, Behaviour::Land | Behaviour::Rtl)
        {
            self.landing_activations += 1;
        }
        self.hold_ned_m = self.position_ned_m;
        self.takeoff_alt_m = None;
        match behaviour {
            Behaviour::Guided => self.guided = GuidedTarget::Position(self.position_ned_m),
            Behaviour::Rtl => {
                self.rtl_phase = RtlPhase::Climb;
                self.rtl_alt_m = self.p.vehicle.rtl_altitude_m.max(-self.position_ned_m.z);
            }
            Behaviour::Brake => self.brake_stopped = false,
            _ => {}
        }
    }

    fn hold_mode(&self) -> u32 {
        match self.p.firmware {
            AutopilotKind::ArduPilot => ardupilot::LOITER,
            AutopilotKind::Px4 => px4::mode(px4::AUTO, px4::SUB_LOITER),
        }
    }

    fn rtl_mode(&self) -> u32 {
        match self.p.firmware {
            AutopilotKind::ArduPilot => ardupilot::RTL,
            AutopilotKind::Px4 => px4::mode(px4::AUTO, px4::SUB_RTL),
        }
    }

    fn land_mode(&self) -> u32 {
        match self.p.firmware {
            AutopilotKind::ArduPilot => ardupilot::LAND,
            AutopilotKind::Px4 => px4::mode(px4::AUTO, px4::SUB_LAND),
        }
    }

    /// MAV_RESULT of a refused arming or disarming: ArduPilot FAILED
    /// (`handle_command_component_arm_disarm`), PX4 TEMPORARILY_REJECTED (Commander).
    fn refused(&self) -> Outcome {
        Outcome::with(match self.p.firmware {
            AutopilotKind::ArduPilot => MavResult::MAV_RESULT_FAILED,
            AutopilotKind::Px4 => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        })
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
            AutopilotKind::ArduPilot => match main {
                ardupilot::STABILIZE => Some((main, Behaviour::Manual)),
                ardupilot::GUIDED => Some((main, Behaviour::Guided)),
                ardupilot::LOITER => Some((main, Behaviour::Hold)),
                ardupilot::RTL => Some((main, Behaviour::Rtl)),
                ardupilot::LAND => Some((main, Behaviour::Land)),
                ardupilot::BRAKE => Some((main, Behaviour::Brake)),
                _ => None,
            },
            AutopilotKind::Px4 => match (main, sub) {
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
        if self.p.firmware == AutopilotKind::Px4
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
        if self.p.firmware == AutopilotKind::Px4 {
            // The user's choice replaces a restored intention; it is what a disarm restores
            // unless it prevents arming or is a take-off.
            self.offboard_intended = false;
            if !matches!(
                behaviour,
                Behaviour::Takeoff | Behaviour::Land | Behaviour::Rtl
            ) {
                self.mode_after_disarm = Some((custom, behaviour));
            }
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
                return self.refused();
            }
            self.disarm("Disarmed by command");
            return Outcome::accepted();
        }
        if self.armed {
            return Outcome::accepted();
        }
        if !self.ready(now_us) && !force {
            self.say(
                severity::WARNING,
                match self.p.firmware {
                    AutopilotKind::ArduPilot => "PreArm: Need Position Estimate",
                    AutopilotKind::Px4 => "Arming denied: Resolve system health failures first",
                },
            );
            return self.refused();
        }
        if matches!(
            self.behaviour,
            Behaviour::Rtl | Behaviour::Land | Behaviour::Brake
        ) && !force
        {
            self.say(severity::WARNING, "Arm: Mode not armable");
            return self.refused();
        }
        self.armed = true;
        self.offboard_intended = false;
        self.on_ground_since_us = now_us;
        self.say(severity::INFO, "Arming motors");
        Outcome::accepted()
    }

    fn disarm(&mut self, why: &str) {
        self.armed = false;
        self.takeoff_alt_m = None;
        self.spool_until_us = None;
        let text = format!("{why}: disarming");
        self.say(severity::NOTICE, text);
        // PX4 `UserModeIntention::onDisarm`: the user's last armable mode comes back; OFFBOARD
        // only while its setpoints stream (`restore_intention`).
        if self.p.firmware == AutopilotKind::Px4 {
            match self.mode_after_disarm {
                Some((_, Behaviour::Guided)) => self.offboard_intended = true,
                Some((custom, behaviour)) => self.enter(custom, behaviour),
                None => {}
            }
        }
    }

    /// PX4, disarmed with OFFBOARD as the restored intention: OFFBOARD while setpoints arrive
    /// at the OFFBOARD rate, else the fallback AUTO.LOITER (PX4 falls back from a mode that
    /// cannot run and returns to it when it can).
    fn restore_intention(&mut self, now_us: u64) {
        if !self.offboard_intended || self.armed {
            return;
        }
        let ok = self.setpoint_stream_ok(now_us);
        if ok && self.behaviour != Behaviour::Guided {
            self.enter(px4::mode(px4::OFFBOARD, 0), Behaviour::Guided);
        } else if !ok && self.behaviour != Behaviour::Hold {
            let m = self.hold_mode();
            self.enter(m, Behaviour::Hold);
        }
    }

    /// MAV_CMD_NAV_TAKEOFF with param7.
    pub fn takeoff(&mut self, param7: f64, _now_us: u64) -> Outcome {
        match self.p.firmware {
            AutopilotKind::ArduPilot => {
                // `Mode::do_user_takeoff`: armed, landed, a mode with user take-off, above.
                if self.behaviour != Behaviour::Guided || !self.armed || !self.landed {
                    self.say(
                        severity::WARNING,
                        "Takeoff: needs GUIDED, armed, on the ground",
                    );
                    return Outcome::with(MavResult::MAV_RESULT_FAILED);
                }
                if !(param7.is_finite() && param7 > 0.0) {
                    return Outcome::with(MavResult::MAV_RESULT_FAILED);
                }
                self.takeoff_alt_m = Some(param7);
                self.say(severity::INFO, format!("Takeoff to {param7:.1} m"));
                Outcome::accepted()
            }
            AutopilotKind::Px4 => {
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

    /// SET_POSITION_TARGET_LOCAL_NED (validated). Returns whether the vehicle is following it
    /// (armed and airborne, or a PX4 about to lift off).
    ///
    /// In GUIDED (OFFBOARD) the target replaces the current one, armed or not, and replaces a
    /// take-off in progress: an ArduPilot that has not left the ground stays there (its motors
    /// spool down) and disarms after `disarm_delay_s`.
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
        if self.behaviour != Behaviour::Guided {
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
        // A target replaces a take-off in progress (ArduPilot `set_destination` ->
        // `pos_control_start`; on the ground `pos_control_run` then does nothing).
        self.takeoff_alt_m = None;
        self.armed && (!self.landed || self.p.firmware == AutopilotKind::Px4)
    }

    /// The vehicle, landed and armed, is asked to leave the ground.
    fn wants_lift_off(&self) -> bool {
        if self.takeoff_alt_m.is_some()
            && matches!(self.behaviour, Behaviour::Guided | Behaviour::Takeoff)
        {
            return true;
        }
        self.p.firmware == AutopilotKind::Px4
            && self.behaviour == Behaviour::Guided
            && match self.guided {
                GuidedTarget::Position(t) => t.z < self.position_ned_m.z - 0.3,
                GuidedTarget::Velocity(v, _) => v.z < -0.1,
            }
    }

    fn boot(&mut self, now_us: u64) {
        if self.booted || now_us < self.p.boot_us {
            return;
        }
        self.booted = true;
        // `AP_Vehicle::setup` ends with "ArduPilot Ready"; then the flight mode switch is read
        // (`RC_Channel::read_mode_switch` -> `mode_switch_changed`): STABILIZE by default.
        self.say(severity::INFO, "ArduPilot Ready");
        if self.custom_mode != ardupilot::STABILIZE {
            self.enter(ardupilot::STABILIZE, Behaviour::Manual);
        }
    }

    /// Advance by `dt_us` to simulation time `now_us`.
    pub fn step(&mut self, dt_us: u64, now_us: u64) {
        let dt = dt_us as f64 * 1e-6;
        if self.armed {
            self.armed_s += dt;
        } else {
            self.idle_s += dt;
        }
        self.boot(now_us);
        self.failsafes(now_us);
        if self.p.firmware == AutopilotKind::Px4 {
            self.restore_intention(now_us);
        }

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
            self.velocity_ned_mps = Vector3::zeros();
            self.accel_ned_mps2 = Vector3::zeros();
            if self.wants_lift_off() {
                let until = *self
                    .spool_until_us
                    .get_or_insert(now_us + self.p.takeoff_spool_us);
                // Spinning up: no auto-disarm (`auto_disarm_check` above GROUND_IDLE).
                self.on_ground_since_us = now_us;
                if now_us < until {
                    return;
                }
                self.spool_until_us = None;
                self.landed = false;
            } else {
                if self.spool_until_us.take().is_some() {
                    // The take-off was replaced before lift-off: back to ground idle.
                    self.on_ground_since_us = now_us;
                }
                if self.p.disarm_delay_us > 0
                    && now_us.saturating_sub(self.on_ground_since_us) >= self.p.disarm_delay_us
                {
                    self.disarm("Auto disarm on the ground");
                }
                return;
            }
        }

        let v_des = self.desired_velocity(now_us);
        let a_max = self.accel_limit();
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
            let step = self.p.vehicle.max_yaw_rate_rps * dt;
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

    /// The acceleration limit of the current behaviour (BRAKE brakes harder).
    fn accel_limit(&self) -> f64 {
        match self.behaviour {
            Behaviour::Brake => BRAKE_DECEL_MPS2,
            _ => self.p.vehicle.max_accel_mps2,
        }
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
        let a = self.accel_limit();
        let kp = self.position_gain_per_s();
        let err = target.xy() - p.xy();
        let d = err.norm();
        let v_xy = if d > 1e-9 {
            err / d * approach_speed(d, self.p.vehicle.max_speed_mps, a, kp)
        } else {
            Vector2::zeros()
        };
        let ez = target.z - p.z;
        let vz_max = if ez < 0.0 {
            self.p.vehicle.climb_rate_mps
        } else {
            self.p.vehicle.descent_rate_mps
        };
        let v_z = ez.signum() * approach_speed(ez.abs(), vz_max, a, VERTICAL_GAIN_PER_S);
        Vector3::new(v_xy.x, v_xy.y, v_z)
    }

    fn desired_velocity(&mut self, now_us: u64) -> Vector3<f64> {
        let p = self.position_ned_m;
        match self.behaviour {
            Behaviour::Manual | Behaviour::Hold => self.position_velocity(self.hold_ned_m),
            Behaviour::Brake => {
                if !self.brake_stopped {
                    if self.velocity_ned_mps.xy().norm() > BRAKE_STOPPED_MPS {
                        // Decelerate to a stop (at the braking limit), holding the altitude.
                        let mut v =
                            self.position_velocity(Vector3::new(p.x, p.y, self.hold_ned_m.z));
                        v.x = 0.0;
                        v.y = 0.0;
                        return v;
                    }
                    self.brake_stopped = true;
                    self.hold_ned_m = Vector3::new(p.x, p.y, self.hold_ned_m.z);
                }
                self.position_velocity(self.hold_ned_m)
            }
            Behaviour::Guided | Behaviour::Takeoff => {
                if let Some(alt) = self.takeoff_alt_m {
                    let t = Vector3::new(self.hold_ned_m.x, self.hold_ned_m.y, -alt);
                    return self.position_velocity(t);
                }
                match self.guided {
                    GuidedTarget::Position(t) => self.position_velocity(t),
                    GuidedTarget::Velocity(v, since) => {
                        if self.p.firmware == AutopilotKind::ArduPilot
                            && now_us.saturating_sub(since) > VELOCITY_TIMEOUT_US
                        {
                            self.guided = GuidedTarget::Position(p);
                            return self.position_velocity(p);
                        }
                        let mut xy = v.xy();
                        if xy.norm() > self.p.vehicle.max_speed_mps {
                            xy *= self.p.vehicle.max_speed_mps / xy.norm();
                        }
                        let z = v.z.clamp(
                            -self.p.vehicle.climb_rate_mps,
                            self.p.vehicle.descent_rate_mps,
                        );
                        Vector3::new(xy.x, xy.y, z)
                    }
                }
            }
            Behaviour::Rtl => {
                let home = self.p.start_ned_m();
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
            self.p.vehicle.descent_rate_mps
        } else {
            self.p.vehicle.land_speed_mps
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
                let home = self.p.start_ned_m().xy();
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
        if self.p.firmware != AutopilotKind::Px4 {
            return;
        }
        // COM_OF_LOSS_T: armed in OFFBOARD without setpoints -> `offboard_loss_action`.
        if self.behaviour == Behaviour::Guided
            && self
                .last_setpoint_us
                .is_none_or(|t| now_us.saturating_sub(t) > self.p.offboard_loss_us)
            && self.armed
        {
            match self.p.offboard_loss_action {
                OffboardLossAction::Rtl => {
                    self.return_to_launch();
                    self.say(
                        severity::WARNING,
                        "Failsafe activated: no offboard setpoints, returning",
                    );
                }
                OffboardLossAction::Hold => {
                    let m = self.hold_mode();
                    self.enter(m, Behaviour::Hold);
                    self.say(
                        severity::WARNING,
                        "Failsafe activated: no offboard setpoints, holding",
                    );
                }
                OffboardLossAction::Land => {
                    self.land();
                    self.say(
                        severity::WARNING,
                        "Failsafe activated: no offboard setpoints, landing",
                    );
                }
            }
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
    use crate::sitl::config::Px4Section;
    use approx::assert_relative_eq;

    const DT: u64 = 20_000;

    /// A vehicle of the default configuration with the arming delay and boot shortened.
    fn quick(fw: AutopilotKind) -> Vehicle {
        let mut cfg = SitlConfig::default();
        cfg.vehicle.arm_delay_s = Some(0.0);
        cfg.vehicle.boot_mode_change_s = 0.0;
        Vehicle::new(VehicleParams::from_config(&cfg, fw))
    }

    /// A PX4 without the arming delay, with its failsafe parameters changed by `px4`.
    fn px4_with(px4: impl FnOnce(&mut Px4Section)) -> Vehicle {
        let mut cfg = SitlConfig::default();
        cfg.vehicle.arm_delay_s = Some(0.0);
        px4(&mut cfg.px4);
        Vehicle::new(VehicleParams::from_config(&cfg, AutopilotKind::Px4))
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

    /// Sets main mode `main` (no sub mode), then arms, both at `t`: the two results.
    fn set_mode_and_arm(v: &mut Vehicle, main: u32, t: u64) -> (MavResult, MavResult) {
        (
            v.set_mode(1, main, 0, t).result,
            v.arm(true, false, t).result,
        )
    }

    /// A quick ArduPilot put in GUIDED and armed at 0.1 s, the answers not checked: the
    /// vehicle and the time.
    fn ardupilot_guided_and_armed() -> (Vehicle, u64) {
        let mut v = quick(AutopilotKind::ArduPilot);
        let t = 100_000;
        set_mode_and_arm(&mut v, ardupilot::GUIDED, t);
        (v, t)
    }

    /// GUIDED, armed, NAV_TAKEOFF to 10 m, and the climb to it.
    fn airborne(v: &mut Vehicle, t: &mut u64) {
        run(v, t, 0.1);
        assert_eq!(
            set_mode_and_arm(v, 4, *t),
            (
                MavResult::MAV_RESULT_ACCEPTED,
                MavResult::MAV_RESULT_ACCEPTED
            )
        );
        assert_eq!(v.takeoff(10.0, *t).result, MavResult::MAV_RESULT_ACCEPTED);
        run(v, t, 8.0);
        assert!(!v.landed());
        assert_relative_eq!(v.position_ned_m().z, -10.0, epsilon = 0.1);
    }

    #[test]
    fn ardupilot_guided_takeoff_goto_and_land() {
        let mut v = quick(AutopilotKind::ArduPilot);
        let mut t = 0;
        run(&mut v, &mut t, 0.1);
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
        run(&mut v, &mut t, 2.0);
        assert!(v.landed(), "a setpoint never lifts an ArduPilot off");
        assert_eq!(v.takeoff(10.0, t).result, MavResult::MAV_RESULT_ACCEPTED);
        run(&mut v, &mut t, 8.0);
        assert!(!v.landed());
        assert_relative_eq!(v.position_ned_m().z, -10.0, epsilon = 0.1);
        assert!(v.setpoint(&pos_sp(60.0, 0.0, -10.0), t));
        let mut max_speed: f64 = 0.0;
        for _ in 0..1500 {
            t += DT;
            v.step(DT, t);
            max_speed = max_speed.max(v.velocity_ned_mps().xy().norm());
        }
        // WPNAV_SPEED 1000 cm/s.
        assert!(max_speed <= 10.0 + 1e-9 && max_speed > 9.9, "{max_speed}");
        assert_relative_eq!(v.position_ned_m().x, 60.0, epsilon = 0.05);
        assert_eq!(
            v.arm(false, false, t).result,
            MavResult::MAV_RESULT_FAILED,
            "no disarm in the air"
        );
        assert_eq!(v.land().result, MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.custom_mode(), ardupilot::LAND);
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_LANDING);
        run(&mut v, &mut t, 30.0);
        assert!(v.landed() && !v.armed());
        assert_relative_eq!(v.position_ned_m().x, 60.0, epsilon = 0.05);
    }

    #[test]
    fn ardupilot_takeoff_spools_up_then_climbs() {
        let (mut v, mut t) = ardupilot_guided_and_armed();
        v.takeoff(10.0, t);
        let t0 = t;
        let mut lift_off = None;
        while t - t0 < 3_000_000 {
            t += DT;
            v.step(DT, t);
            if lift_off.is_none() && v.position_ned_m().z < -0.01 {
                lift_off = Some(t - t0);
            }
            if t - t0 < 1_000_000 {
                assert!(v.landed(), "spooling up at {} us", t - t0);
                assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_ON_GROUND);
            }
        }
        // takeoff_spool_s = 1 s, then the climb (2.5 m/s^2 to 2.5 m/s).
        let lift_off = lift_off.expect("lifted off");
        assert!((1_000_000..=1_200_000).contains(&lift_off), "{lift_off} us");
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_TAKEOFF);
        run(&mut v, &mut t, 8.0);
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_IN_AIR);
        assert!(v.take_texts().iter().any(|(_, s)| s == "Takeoff complete"));
    }

    /// The measured failure: a companion streaming z = -10 at 4 Hz from arming; NAV_TAKEOFF is
    /// accepted, the next setpoint replaces it, the copter stays on the ground and disarms
    /// DISARM_DELAY later.
    #[test]
    fn ardupilot_setpoints_on_the_ground_replace_the_takeoff_and_it_disarms() {
        let (mut v, mut t) = ardupilot_guided_and_armed();
        let mut replaced_at = None;
        let mut disarmed_at = None;
        for k in 0..(20 * 4) {
            // 4 Hz setpoints; NAV_TAKEOFF half a second after arming.
            assert!(!v.setpoint(&pos_sp(0.0, 0.0, -10.0), t), "not followed");
            if k == 2 {
                assert_eq!(v.takeoff(10.0, t).result, MavResult::MAV_RESULT_ACCEPTED);
            }
            if k == 3 {
                replaced_at = Some(t);
            }
            for _ in 0..(250_000 / DT) {
                t += DT;
                v.step(DT, t);
                assert!(v.landed() && v.position_ned_m().norm() < 1e-9, "moved");
                if !v.armed() && disarmed_at.is_none() {
                    disarmed_at = Some(t);
                }
            }
        }
        let after = disarmed_at.expect("disarmed") - replaced_at.unwrap();
        // DISARM_DELAY 10 s after the motors dropped to idle (the real one: 7-10 s).
        assert!(
            (9_900_000..=10_300_000).contains(&after),
            "disarmed {after} us after the take-off was replaced"
        );
        assert!(v
            .take_texts()
            .iter()
            .any(|(_, s)| s.contains("Auto disarm")));
    }

    #[test]
    fn ardupilot_a_setpoint_during_the_climb_replaces_the_takeoff_and_is_followed() {
        let (mut v, mut t) = ardupilot_guided_and_armed();
        v.takeoff(10.0, t);
        run(&mut v, &mut t, 2.0);
        assert!(!v.landed() && v.position_ned_m().z < -0.5);
        assert!(v.setpoint(&pos_sp(5.0, 0.0, -10.0), t), "followed");
        run(&mut v, &mut t, 15.0);
        assert_relative_eq!(
            v.position_ned_m(),
            Vector3::new(5.0, 0.0, -10.0),
            epsilon = 0.05
        );
        assert!(v.armed());
    }

    #[test]
    fn ardupilot_boots_into_stabilize_and_refuses_arming_until_the_ekf_is_ready() {
        let mut v = Vehicle::new(VehicleParams::from_config(
            &SitlConfig::default(),
            AutopilotKind::ArduPilot,
        ));
        let mut t = 0;
        assert_eq!(v.system_status(t), MavState::MAV_STATE_BOOT);
        run(&mut v, &mut t, 1.0);
        assert_eq!(
            v.set_mode(1, ardupilot::GUIDED, 0, t).result,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(v.custom_mode(), ardupilot::GUIDED);
        run(&mut v, &mut t, 3.9);
        assert_eq!(v.custom_mode(), ardupilot::GUIDED, "still booting at 4.9 s");
        assert!(v.take_texts().is_empty());
        run(&mut v, &mut t, 0.2);
        assert_eq!(
            v.custom_mode(),
            ardupilot::STABILIZE,
            "the mode switch at 5 s"
        );
        assert_eq!(v.system_status(t), MavState::MAV_STATE_STANDBY);
        assert!(v.take_texts().iter().any(|(_, s)| s == "ArduPilot Ready"));
        // The EKF uses GPS from 40 s.
        assert!(v.gps_fix(t) && !v.ready(t));
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_FAILED);
        assert!(v
            .take_texts()
            .iter()
            .any(|(_, s)| s == "PreArm: Need Position Estimate"));
        run(&mut v, &mut t, 34.8);
        assert_eq!(
            v.arm(true, false, t).result,
            MavResult::MAV_RESULT_FAILED,
            "39.9 s"
        );
        run(&mut v, &mut t, 0.2);
        assert!(v.ready(t) && v.home_set(t));
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.system_status(t), MavState::MAV_STATE_STANDBY, "landed");
    }

    #[test]
    fn px4_arming_is_temporarily_rejected_for_a_few_seconds() {
        let cfg = SitlConfig {
            autopilot: crate::sitl::SitlAutopilot::Simulated(AutopilotKind::Px4),
            ..SitlConfig::default()
        };
        assert_eq!(cfg.arm_delay_s(AutopilotKind::Px4), 5.0);
        let mut v = Vehicle::new(VehicleParams::from_config(&cfg, AutopilotKind::Px4));
        let mut t = 0;
        assert_eq!(v.system_status(t), MavState::MAV_STATE_UNINIT);
        run(&mut v, &mut t, 4.9);
        assert_eq!(
            v.arm(true, false, t).result,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        assert!(v
            .take_texts()
            .iter()
            .any(|(_, s)| s == "Arming denied: Resolve system health failures first"));
        run(&mut v, &mut t, 0.2);
        assert_eq!(v.system_status(t), MavState::MAV_STATE_STANDBY);
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(v.system_status(t), MavState::MAV_STATE_ACTIVE);
        assert_eq!(
            v.custom_mode(),
            px4::mode(px4::MANUAL, 0),
            "no boot mode change"
        );
    }

    #[test]
    fn a_moving_setpoint_is_trailed_by_the_inverse_position_gain() {
        let mut v = quick(AutopilotKind::ArduPilot);
        let mut t = 0;
        airborne(&mut v, &mut t);
        // A setpoint moving north at 3 m/s, sent at 10 Hz for 30 s.
        let speed = 3.0;
        let t0 = t;
        let (mut lag_s, mut xs) = (Vec::new(), Vec::new());
        for k in 0..300 {
            let target_x = speed * (t - t0) as f64 * 1e-6;
            v.setpoint(&pos_sp(target_x, 0.0, -10.0), t);
            run(&mut v, &mut t, 0.1);
            if k > 200 {
                let target_now = speed * (t - t0) as f64 * 1e-6;
                lag_s.push((target_now - v.position_ned_m().x) / speed);
                xs.push(v.position_ned_m().x);
            }
        }
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        // It keeps up: the same speed over the last 10 s.
        let travelled = xs.last().unwrap() - xs.first().unwrap();
        assert_relative_eq!(
            travelled / (0.1 * (xs.len() - 1) as f64),
            speed,
            epsilon = 0.02
        );
        let lag = mean(&lag_s);
        // 1 / 0.77 = 1.30 s, plus up to one 0.1 s setpoint period of staleness.
        assert!((1.28..=1.42).contains(&lag), "lag {lag} s");
    }

    #[test]
    fn wpnav_accel_and_psc_jerk_scale_the_position_gain_like_ardupilot() {
        let mut v = quick(AutopilotKind::ArduPilot);
        assert_relative_eq!(v.position_gain_per_s(), 0.77);
        assert!(v.set_param(Setting::MaxAccel, 10.0)); // WPNAV_ACCEL 1000
        assert_relative_eq!(v.position_gain_per_s(), 0.77 / 4.0);
        assert!(v.set_param(Setting::Jerk, 30.0)); // PSC_JERK_XY 30
        assert_relative_eq!(v.position_gain_per_s(), 0.77 * 6.0 / 4.0);
        assert!(v.set_param(Setting::MaxSpeed, 20.0));
        assert_eq!(v.params().vehicle.max_speed_mps, 20.0);
        assert!(!v.set_param(Setting::MaxSpeed, 0.0), "refused");
        assert!(!v.set_param(Setting::MaxAccel, f64::NAN), "refused");
        assert_eq!(v.params().vehicle.max_speed_mps, 20.0);
        assert!(v.set_param(Setting::DisarmDelay, 0.0));
        assert_eq!(v.params().disarm_delay_us, 0);
        assert!(v.set_param(Setting::LinkLossAction, 2.0));
        assert_eq!(v.params().link_loss_action, LinkLossAction::Rtl);
        assert!(!v.set_param(Setting::LinkLossAction, 4.0));
    }

    #[test]
    fn brake_stops_at_the_braking_deceleration_and_holds() {
        let mut v = quick(AutopilotKind::ArduPilot);
        let mut t = 0;
        airborne(&mut v, &mut t);
        v.setpoint(&pos_sp(500.0, 0.0, -10.0), t);
        run(&mut v, &mut t, 10.0);
        assert_relative_eq!(v.velocity_ned_mps().x, 10.0, epsilon = 1e-6);
        let x0 = v.position_ned_m().x;
        assert_eq!(
            v.set_mode(1, ardupilot::BRAKE, 0, t).result,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(v.custom_mode(), 17);
        let mut stop_time = None;
        for k in 0..500 {
            t += DT;
            v.step(DT, t);
            if stop_time.is_none() && v.velocity_ned_mps().xy().norm() < 1e-6 {
                stop_time = Some(k as f64 * DT as f64 * 1e-6);
            }
        }
        // 10 m/s at 7.5 m/s^2: 1.33 s and 6.7 m.
        let stop_time = stop_time.expect("stopped");
        assert!((1.3..=1.45).contains(&stop_time), "{stop_time} s");
        let travelled = v.position_ned_m().x - x0;
        assert!((6.4..=7.0).contains(&travelled), "{travelled} m");
        let held = v.position_ned_m();
        run(&mut v, &mut t, 5.0);
        assert_relative_eq!(v.position_ned_m(), held, epsilon = 0.05);
        assert_relative_eq!(held.z, -10.0, epsilon = 0.05);
        // Not armable in BRAKE.
        let mut w = quick(AutopilotKind::ArduPilot);
        w.set_mode(1, ardupilot::BRAKE, 0, 0);
        assert_eq!(w.arm(true, false, 0).result, MavResult::MAV_RESULT_FAILED);
    }

    #[test]
    fn rtl_and_auto_disarm() {
        let mut v = quick(AutopilotKind::ArduPilot);
        let mut t = 0;
        run(&mut v, &mut t, 0.1);
        v.set_mode(1, 4, 0, t);
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        run(&mut v, &mut t, 10.5);
        assert!(!v.armed(), "auto disarm after 10 s on the ground");
        airborne(&mut v, &mut t);
        v.setpoint(&pos_sp(20.0, 10.0, -10.0), t);
        run(&mut v, &mut t, 15.0);
        v.return_to_launch();
        run(&mut v, &mut t, 60.0);
        assert!(v.landed() && !v.armed());
        assert!(
            v.position_ned_m().xy().norm() < 0.5,
            "{}",
            v.position_ned_m()
        );
    }

    /// A PX4 armed in OFFBOARD at `z` (streaming at 5 Hz from t).
    fn px4_offboard_at(v: &mut Vehicle, t: &mut u64, z: f64) {
        for _ in 0..5 {
            v.setpoint(&pos_sp(0.0, 0.0, z), *t);
            run(v, t, 0.2);
        }
        assert_eq!(
            set_mode_and_arm(v, 6, *t),
            (
                MavResult::MAV_RESULT_ACCEPTED,
                MavResult::MAV_RESULT_ACCEPTED
            )
        );
        for _ in 0..100 {
            v.setpoint(&pos_sp(0.0, 0.0, z), *t);
            run(v, t, 0.2);
        }
        assert_relative_eq!(v.position_ned_m().z, z, epsilon = 0.05);
        assert_eq!(v.custom_mode(), px4::mode(px4::OFFBOARD, 0));
    }

    #[test]
    fn px4_offboard_loss_returns_home_at_the_rtl_altitude() {
        let mut v = quick(AutopilotKind::Px4);
        let mut t = 0;
        px4_offboard_at(&mut v, &mut t, -10.0);
        run(&mut v, &mut t, 0.7);
        assert_eq!(
            v.custom_mode(),
            px4::mode(px4::OFFBOARD, 0),
            "within COM_OF_LOSS_T"
        );
        run(&mut v, &mut t, 0.3);
        assert_eq!(v.custom_mode(), px4::mode(px4::AUTO, px4::SUB_RTL));
        assert!(v
            .take_texts()
            .iter()
            .any(|(_, s)| s.contains("no offboard setpoints, returning")));
        assert_eq!(v.landing_activations(), 1);
        let mut top: f64 = 0.0;
        for _ in 0..(15 * 50) {
            t += DT;
            v.step(DT, t);
            top = top.max(-v.position_ned_m().z);
        }
        // RTL_RETURN_ALT 30 m (px4.rtl_altitude_m), not ArduPilot's 15 m.
        assert!((29.85..=30.2).contains(&top), "climbed to {top} m");
        run(&mut v, &mut t, 120.0);
        assert!(v.landed() && !v.armed());
    }

    #[test]
    fn px4_offboard_loss_action_land_and_hold_any_time() {
        let mut v = px4_with(|p| p.offboard_loss_action = OffboardLossAction::Land);
        let mut t = 0;
        px4_offboard_at(&mut v, &mut t, -5.0);
        run(&mut v, &mut t, 1.2);
        assert_eq!(v.custom_mode(), px4::mode(px4::AUTO, px4::SUB_LAND));
        // AUTO.LOITER is accepted at any time: here during the landing.
        assert_eq!(
            v.set_mode(1, 4, 3, t).result,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(v.behaviour(), Behaviour::Hold);
        let held = v.position_ned_m();
        run(&mut v, &mut t, 3.0);
        assert_relative_eq!(v.position_ned_m(), held, epsilon = 0.1);
    }

    /// PX4 `UserModeIntention::onDisarm`: LAND from OFFBOARD, touch-down, disarm; the user's
    /// last armable mode (OFFBOARD) comes back while setpoints stream, AUTO.LOITER while not;
    /// arming then lifts off to a setpoint above.
    #[test]
    fn px4_after_landing_a_streamed_vehicle_falls_back_to_offboard_disarmed() {
        let mut v = quick(AutopilotKind::Px4);
        let mut t = 0;
        px4_offboard_at(&mut v, &mut t, -10.0);
        assert_eq!(v.mode_after_disarm(), Some(px4::mode(px4::OFFBOARD, 0)));
        assert_eq!(v.land().result, MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(
            v.mode_after_disarm(),
            Some(px4::mode(px4::OFFBOARD, 0)),
            "LAND kept out"
        );
        let mut seen_land_disarmed = false;
        for _ in 0..(60 * 4) {
            v.setpoint(&pos_sp(0.0, 0.0, -10.0), t); // the companion's stale 10 m hold
            run(&mut v, &mut t, 0.25);
            if v.landed() && !v.armed() {
                break;
            }
            seen_land_disarmed |= v.custom_mode() == px4::mode(px4::AUTO, px4::SUB_LAND);
        }
        assert!(seen_land_disarmed && v.landed() && !v.armed());
        v.setpoint(&pos_sp(0.0, 0.0, -10.0), t);
        run(&mut v, &mut t, 0.1);
        assert_eq!(
            v.custom_mode(),
            px4::mode(px4::OFFBOARD, 0),
            "OFFBOARD, disarmed"
        );
        assert!(v.position_ned_m().z.abs() < 1e-9);
        // No setpoints: the fallback AUTO.LOITER; they resume: OFFBOARD again.
        run(&mut v, &mut t, 1.5);
        assert_eq!(v.custom_mode(), px4::mode(px4::AUTO, px4::SUB_LOITER));
        for _ in 0..5 {
            v.setpoint(&pos_sp(0.0, 0.0, -10.0), t);
            run(&mut v, &mut t, 0.25);
        }
        assert_eq!(v.custom_mode(), px4::mode(px4::OFFBOARD, 0));
        assert!(!v.armed());
        // Whoever arms now gets the climb.
        assert_eq!(v.arm(true, false, t).result, MavResult::MAV_RESULT_ACCEPTED);
        for _ in 0..12 {
            v.setpoint(&pos_sp(0.0, 0.0, -10.0), t);
            run(&mut v, &mut t, 0.25);
        }
        assert!(!v.landed() && v.position_ned_m().z < -1.0);
    }

    #[test]
    fn px4_disarm_does_not_restore_takeoff_land_or_rtl() {
        let mut v = quick(AutopilotKind::Px4);
        let mut t = 0;
        assert_eq!(v.mode_after_disarm(), None);
        v.set_mode(1, 4, 3, t);
        assert_eq!(v.mode_after_disarm(), Some(px4::mode(4, 3)));
        v.set_mode(1, 4, 2, t); // AUTO.TAKEOFF
        v.set_mode(1, 4, 6, t); // AUTO.LAND
        v.set_mode(1, 4, 5, t); // AUTO.RTL
        assert_eq!(v.mode_after_disarm(), Some(px4::mode(4, 3)));
        assert_eq!(v.landing_activations(), 2);
        v.set_mode(1, 4, 3, t);
        v.arm(true, false, t);
        assert_eq!(
            v.takeoff(f64::NAN, t).result,
            MavResult::MAV_RESULT_ACCEPTED
        );
        run(&mut v, &mut t, 8.0);
        v.land();
        run(&mut v, &mut t, 30.0);
        assert!(v.landed() && !v.armed());
        assert_eq!(v.custom_mode(), px4::mode(4, 3), "AUTO.LOITER restored");
        // ArduPilot counts no landing activations and keeps LAND.
        let mut a = quick(AutopilotKind::ArduPilot);
        a.land();
        assert_eq!(a.landing_activations(), 0);
    }

    #[test]
    fn px4_offboard_needs_a_stream_and_falls_back_to_hold() {
        let mut v = px4_with(|p| p.offboard_loss_action = OffboardLossAction::Hold);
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
        // Keep streaming: it spools up and climbs from the ground to the setpoint.
        for _ in 0..300 {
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
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_IN_AIR);
        assert_eq!(v.vtol_state(), MavVtolState::MAV_VTOL_STATE_UNDEFINED);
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
        let mut v = px4_with(|p| {
            p.link_loss_action = LinkLossAction::Land;
            p.link_loss_timeout_s = 2.0;
        });
        let mut t = 0;
        v.peer_heartbeat(t);
        v.arm(true, false, t);
        v.takeoff(f64::NAN, t);
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        run(&mut v, &mut t, 1.5);
        assert_eq!(v.landed_state(), MavLandedState::MAV_LANDED_STATE_TAKEOFF);
        v.peer_heartbeat(t);
        run(&mut v, &mut t, 2.5);
        assert_eq!(v.custom_mode(), px4::mode(4, 6), "AUTO.LAND after the loss");
        run(&mut v, &mut t, 20.0);
        assert!(v.landed() && !v.armed());
    }
}
