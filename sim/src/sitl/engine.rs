//! The SITL core: simulation time, the vehicle, the gimbal, the world, what arrives and what
//! is due to be sent. Synchronous and socket-free: the async loop in `mod.rs` feeds it frames
//! and the clock and sends its outbox.

use std::collections::{BTreeMap, HashSet};

use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};
use radiovis::config::{micros, CameraSource};
use radiovis::mavlink::dialect::{apm, Msg};
use radiovis::mavlink::gimbal::yaw_in_earth_frame;
use radiovis::mavlink::link::Received;
use radiovis::mavlink::types::{DropReason, Event, Source};
use radiovis::mavlink::{decode, AutopilotKind, MavHeader};
use tracing::{debug, info, warn};

use super::config::{HomeSection, SitlConfig};
use super::gimbal::{Gimbal, GimbalLimits, YawTarget};
use super::messages as m;
use super::params::ParamTable;
use super::routing;
use super::truth::{Truth, TruthCsv, TruthRow};
use super::vehicle::{Setpoint, Vehicle, VehicleParams};
use super::{Drops, VehicleSummary};

/// Drop reason: addressed to another system or component.
pub const DROP_NOT_FOR_US: &str = "not_for_us";
/// Drop reason: a frame, mode or command variant the SITL does not simulate.
pub const DROP_UNSUPPORTED: &str = "unsupported";
/// Drop reason: a gimbal command from someone who is not the primary gimbal controller.
pub const DROP_NOT_IN_CONTROL: &str = "not_in_control";

/// The world starts when the vehicle is this close below `world.start_altitude_m`.
const START_ALTITUDE_TOLERANCE_M: f64 = 0.1;
const ID_HEARTBEAT: u32 = 0;
const ID_SYS_STATUS: u32 = 1;
const ID_GPS_RAW_INT: u32 = 24;
const ID_ATTITUDE: u32 = 30;
const ID_LOCAL_POSITION_NED: u32 = 32;
const ID_GLOBAL_POSITION_INT: u32 = 33;
const ID_AUTOPILOT_VERSION: u32 = 148;
const ID_BATTERY_STATUS: u32 = 147;
const ID_EKF_STATUS_REPORT: u32 = 193;
const ID_HOME_POSITION: u32 = 242;
const ID_EXTENDED_SYS_STATE: u32 = 245;
const ID_GIMBAL_MANAGER_INFORMATION: u32 = 280;
const ID_GIMBAL_MANAGER_STATUS: u32 = 281;
const ID_GIMBAL_DEVICE_INFORMATION: u32 = 283;
const ID_GIMBAL_DEVICE_ATTITUDE_STATUS: u32 = 285;

/// Streams of the autopilot with their default intervals, us (EKF_STATUS_REPORT is
/// ArduPilot's only; GIMBAL_DEVICE_ATTITUDE_STATUS is the device's own stream, or in
/// ArduPilot mode, asked of the autopilot, the manager's copy).
const AUTOPILOT_STREAMS: [(u32, u64); 12] = [
    (ID_LOCAL_POSITION_NED, 100_000),
    (ID_ATTITUDE, 100_000),
    (ID_GLOBAL_POSITION_INT, 200_000),
    (ID_BATTERY_STATUS, 1_000_000),
    (ID_GIMBAL_MANAGER_INFORMATION, 1_000_000),
    (ID_GIMBAL_MANAGER_STATUS, 1_000_000),
    (ID_GIMBAL_DEVICE_ATTITUDE_STATUS, 100_000),
    (ID_SYS_STATUS, 1_000_000),
    (ID_GPS_RAW_INT, 1_000_000),
    (ID_EXTENDED_SYS_STATE, 1_000_000),
    (ID_HOME_POSITION, 2_000_000),
    (ID_EKF_STATUS_REPORT, 1_000_000),
];
const GIMBAL_STATUS_DEFAULT_US: u64 = 100_000;

const HEARTBEAT_US: u64 = 1_000_000;
/// PX4: the navigator neutralises the gimbal this long after AUTO.LAND or AUTO.RTL is entered
/// (`Navigator::neutralize_gimbal_if_control_activated`, 250 ms "to allow flight tasks to
/// release gimbal control").
const PX4_GIMBAL_NEUTRAL_DELAY_US: u64 = 250_000;
/// External mode: re-request the autopilot's pose streams when silent for this long.
const EXTERNAL_POSE_STALE_US: u64 = 2_000_000;
const FORCE_ARM_MAGIC: f32 = 21196.0;

/// The links the SITL speaks on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Port {
    /// To the service (or to the real autopilot in external mode).
    Autopilot = 0,
    /// Radio and camera to the service.
    Sensors = 1,
    /// Ground station.
    Gcs = 2,
}

/// One frame to send.
#[derive(Debug, Clone)]
pub struct Out {
    /// The link.
    pub port: Port,
    /// Sender (the link numbers each sender's frames itself).
    pub header: MavHeader,
    /// The message.
    pub msg: Msg,
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    interval_us: u64,
    next_us: u64,
}

/// A stream: the sending component and the message id.
type StreamKey = (u8, u32);

#[derive(Debug, Clone, Default)]
struct PortState {
    present: bool,
    streams: BTreeMap<StreamKey, Stream>,
    next_heartbeat_us: u64,
    /// Senders heard on this link (ArduPilot's learned routes).
    routes: HashSet<Source>,
    /// HEARTBEATs forwarded to this link, sent just before our own (see `heartbeats`).
    forwarded_heartbeats: Vec<(MavHeader, Msg)>,
}

#[derive(Debug, Clone, Default)]
struct ExternalPose {
    position_ned_m: Vector3<f64>,
    yaw_rad: f64,
    last_position_us: Option<u64>,
    last_attitude_us: Option<u64>,
    last_request_us: Option<u64>,
}

/// A COMMAND_LONG or COMMAND_INT as the command handler reads it: COMMAND_INT's integer
/// `x`/`y` (degE7 or local metres x 1e4, by frame) stand where COMMAND_LONG has `param5`/`param6`.
#[derive(Debug, Clone, Copy)]
struct CommandIn {
    cmd: apm::MavCmd,
    target_system: u8,
    target_component: u8,
    params: [f32; 7],
}

impl CommandIn {
    fn long(d: &apm::COMMAND_LONG_DATA) -> Self {
        Self {
            cmd: d.command,
            target_system: d.target_system,
            target_component: d.target_component,
            params: [
                d.param1, d.param2, d.param3, d.param4, d.param5, d.param6, d.param7,
            ],
        }
    }

    fn int(d: &apm::COMMAND_INT_DATA) -> Self {
        Self {
            cmd: d.command,
            target_system: d.target_system,
            target_component: d.target_component,
            params: [
                d.param1, d.param2, d.param3, d.param4, d.x as f32, d.y as f32, d.z,
            ],
        }
    }
}

/// Who handles a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Handler {
    Autopilot,
    GimbalDevice,
}

/// The core.
pub struct Engine {
    sys: u8,
    ap_comp: u8,
    gimbal_comp: u8,
    radio_comp: u8,
    camera_comp: u8,
    home: HomeSection,
    beacon_id: u32,
    class_id: u16,
    camera_output: CameraSource,
    battery_full_v: f64,
    battery_empty_v: f64,
    battery_current_a: f64,
    dt_us: u64,
    frame_period_us: u64,
    max_sim_us: Option<u64>,
    t_us: u64,
    started: bool,
    finished: bool,
    vehicle: Option<Vehicle>,
    ext: ExternalPose,
    gimbal: Gimbal,
    primary: Option<Source>,
    secondary: Option<Source>,
    /// PX4: primary control has been configured (by anyone, the autopilot included); from then
    /// on "nobody" (0/0) refuses every gimbal command, as PX4's manager does. Before it, and
    /// always in ArduPilot mode, nobody in control lets anyone command.
    control_configured: bool,
    /// Landing activations of the vehicle already seen.
    landings_seen: u32,
    /// PX4: when the navigator's gimbal neutral (acquire, neutral, release) is due.
    gimbal_neutral_due_us: Option<u64>,
    /// External autopilot: no LOCAL_POSITION_NED by this simulation time fails the episode.
    pose_timeout_us: u64,
    /// Why the episode stopped with an error.
    failure: Option<String>,
    truth: Truth,
    /// The next camera frame's time; `None` until the world starts (`world.start_altitude_m`).
    next_frame_us: Option<u64>,
    start_altitude_m: Option<f64>,
    max_frames: Option<u32>,
    stop_on_detection: bool,
    ports: [PortState; 3],
    sensors_port: Port,
    /// Frames to send, in order.
    pub outbox: Vec<Out>,
    rows: Vec<TruthRow>,
    csv: Option<TruthCsv>,
    drops: Drops,
    warned: HashSet<&'static str>,
    frames_in: u64,
    first_detection: Option<u32>,
    consumed_mah: f64,
    params: Option<ParamTable>,
    version: Option<m::VersionInfo>,
    home_announced: bool,
    forwarded: u64,
    world_offset_ne_m: Option<Vector2<f64>>,
    start_ne_m: Vector2<f64>,
}

/// AUTOPILOT_VERSION of each firmware: the capability bits its source sets
/// (`GCS_MAVLINK_Copter::capabilities` + `GCS_MAVLINK::capabilities`; PX4
/// `Mavlink::send_autopilot_capabilities`), less FTP, which the SITL does not serve, and with
/// ArduPilot's parameter encoding stated (PARAM_ENCODE_C_CAST; ArduPilot 4.7 sets only the
/// older PARAM_FLOAT bit); ArduCopter 4.7.0-dev and PX4 1.16.0-dev.
#[allow(deprecated)] // MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT: ArduPilot and PX4 still set it.
fn version_info(firmware: AutopilotKind) -> m::VersionInfo {
    use apm::MavProtocolCapability as C;
    let common = C::MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | C::MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | C::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | C::MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
        | C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | C::MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        | C::MAV_PROTOCOL_CAPABILITY_MISSION_RALLY;
    const DEV: u32 = 0; // FIRMWARE_VERSION_TYPE_DEV
    match firmware {
        AutopilotKind::ArduPilot => m::VersionInfo {
            capabilities: common
                | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | C::MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
                | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
            flight_sw_version: (4 << 24) | (7 << 16) | DEV,
            uid: 0x5256_5349_544c_4150, // "RVSITLAP"
        },
        AutopilotKind::Px4 => m::VersionInfo {
            capabilities: common
                | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | C::MAV_PROTOCOL_CAPABILITY_COMPONENT_IMPLEMENTS_GIMBAL_MANAGER,
            flight_sw_version: (1 << 24) | (16 << 16) | DEV,
            uid: 0x5256_5349_544c_5834, // "RVSITLX4"
        },
    }
}

fn src_of(h: &MavHeader) -> Option<Source> {
    Some(Source {
        system: u8::try_from(h.system_id).ok()?,
        component: h.component_id,
    })
}

fn wire_quaternion(q: [f32; 4]) -> Result<UnitQuaternion<f64>, &'static str> {
    if q.iter().any(|x| x.is_nan()) {
        return Err(DROP_UNSUPPORTED); // NaN quaternion: rate control, not simulated
    }
    if !q.iter().all(|x| x.is_finite()) {
        return Err(DropReason::NotFinite.name());
    }
    let q = Quaternion::new(
        f64::from(q[0]),
        f64::from(q[1]),
        f64::from(q[2]),
        f64::from(q[3]),
    );
    if !(0.9..=1.1).contains(&q.norm()) {
        return Err(DropReason::OutOfRange.name());
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

impl Engine {
    /// A core for a validated configuration; `present` tells which links exist
    /// (autopilot, sensors, gcs); `csv` receives the truth rows.
    pub fn new(cfg: &SitlConfig, present: [bool; 3], csv: Option<TruthCsv>) -> Self {
        let firmware = cfg.autopilot.simulated();
        let vehicle = firmware.map(|f| Vehicle::new(VehicleParams::from_config(cfg, f)));
        let params = firmware.map(|f| ParamTable::new(cfg, f));
        let version = firmware.map(version_info);
        let limits = GimbalLimits::from_section(&cfg.gimbal);
        let gimbal = Gimbal::new(limits, cfg.gimbal.initial_pitch_deg.to_radians());
        let mut ports: [PortState; 3] = Default::default();
        for (p, on) in ports.iter_mut().zip(present) {
            p.present = on;
        }
        let ap_comp = cfg.ids.autopilot_component_id;
        let gimbal_comp = cfg.ids.gimbal_component_id;
        for port in [Port::Autopilot, Port::Gcs] {
            let st = &mut ports[port as usize];
            if !st.present {
                continue;
            }
            let stream = |interval_us| Stream {
                interval_us,
                next_us: 0,
            };
            // The device streams its attitude by itself: the mount is healthy only with it at
            // >= 1 Hz (`docs/deployment.md`).
            st.streams.insert(
                (gimbal_comp, ID_GIMBAL_DEVICE_ATTITUDE_STATUS),
                stream(GIMBAL_STATUS_DEFAULT_US),
            );
            let Some(fw) = firmware.filter(|_| cfg.stream_defaults) else {
                continue;
            };
            for (id, iv) in AUTOPILOT_STREAMS {
                let key = match (id, fw) {
                    (ID_EKF_STATUS_REPORT, AutopilotKind::Px4) => continue,
                    // ArduPilot's copy of the device attitude is part of its GCS streams
                    // (SRn_EXTRA3); the companion's link leaves it out (the service uses the
                    // device's own).
                    (ID_GIMBAL_DEVICE_ATTITUDE_STATUS, AutopilotKind::ArduPilot)
                        if port == Port::Gcs =>
                    {
                        (ap_comp, id)
                    }
                    (ID_GIMBAL_DEVICE_ATTITUDE_STATUS, _) => continue,
                    _ => (ap_comp, id),
                };
                st.streams.insert(key, stream(iv));
            }
        }
        let sensors_port = if present[Port::Sensors as usize] {
            Port::Sensors
        } else {
            Port::Autopilot
        };
        let start = Vector3::new(cfg.vehicle.start_ne_m[0], cfg.vehicle.start_ne_m[1], 0.0);
        Self {
            sys: cfg.ids.system_id,
            ap_comp: cfg.ids.autopilot_component_id,
            gimbal_comp: cfg.ids.gimbal_component_id,
            radio_comp: cfg.ids.radio_component_id,
            camera_comp: cfg.ids.camera_component_id,
            home: cfg.home.clone(),
            beacon_id: cfg.beacon_id(),
            class_id: cfg.detector.class_id,
            camera_output: cfg.detector.output,
            battery_full_v: cfg.battery.full_voltage_v,
            battery_empty_v: cfg.battery.empty_voltage_v,
            battery_current_a: cfg.battery.armed_current_a,
            dt_us: cfg.physics_step_us(),
            frame_period_us: cfg.frame_period_us(),
            max_sim_us: cfg.max_sim_s.map(micros),
            t_us: 0,
            started: false,
            finished: false,
            vehicle,
            ext: ExternalPose {
                position_ned_m: start,
                ..ExternalPose::default()
            },
            gimbal,
            primary: None,
            secondary: None,
            control_configured: false,
            landings_seen: 0,
            gimbal_neutral_due_us: None,
            pose_timeout_us: micros(cfg.external_pose_timeout_s),
            failure: None,
            truth: Truth::new(cfg),
            next_frame_us: None,
            start_altitude_m: cfg.world.start_altitude_m,
            max_frames: cfg.max_frames,
            stop_on_detection: cfg.stop_on_detection,
            ports,
            sensors_port,
            outbox: Vec::new(),
            rows: Vec::new(),
            csv,
            drops: Drops::default(),
            warned: HashSet::new(),
            frames_in: 0,
            first_detection: None,
            consumed_mah: 0.0,
            params,
            version,
            home_announced: false,
            forwarded: 0,
            world_offset_ne_m: None,
            start_ne_m: Vector2::from(cfg.vehicle.start_ne_m),
        }
    }

    /// Simulation time reached, microseconds.
    pub fn sim_time_us(&self) -> u64 {
        self.t_us
    }

    /// `max_sim_s` was reached (or another stop condition, or a [`Engine::failure`]).
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// The episode stopped with an error (external mode without a vehicle pose).
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    fn px4(&self) -> bool {
        self.vehicle
            .as_ref()
            .is_some_and(|v| v.firmware() == AutopilotKind::Px4)
    }

    /// Whether `sender` may command the gimbal through the manager: the primary controller;
    /// with nobody in control, anyone until (PX4) control was first configured.
    fn may_command_gimbal(&self, sender: Source) -> bool {
        match self.primary {
            Some(c) => c == sender,
            None => !(self.control_configured && self.px4()),
        }
    }

    /// PX4's navigator on AUTO.LAND / AUTO.RTL (`Land::on_activation`, `RTL::on_activation`
    /// start the timer; `neutralize_gimbal_if_control_activated` fires 250 ms later): it takes
    /// primary control (DO_GIMBAL_MANAGER_CONFIGURE 1/1), sends the gimbal to neutral (pitch 0,
    /// yaw 0 relative to the vehicle) and releases control (-3), leaving nobody (0/0) in
    /// control: a companion must configure again before its commands are followed. Both
    /// GIMBAL_MANAGER_STATUS states go out at once (the autopilot's, then nobody's).
    fn px4_landing_gimbal(&mut self) {
        let t = self.t_us;
        let Some(n) = self.vehicle.as_ref().map(Vehicle::landing_activations) else {
            return;
        };
        if n != self.landings_seen {
            self.landings_seen = n;
            self.gimbal_neutral_due_us
                .get_or_insert(t + PX4_GIMBAL_NEUTRAL_DELAY_US);
        }
        if self.gimbal_neutral_due_us.is_none_or(|due| t < due) {
            return;
        }
        self.gimbal_neutral_due_us = None;
        self.control_configured = true;
        self.primary = Some(Source {
            system: self.sys,
            component: self.ap_comp,
        });
        self.push_manager_status();
        self.gimbal.command(0.0, YawTarget::Vehicle(0.0));
        self.primary = None;
        self.push_manager_status();
        info!("PX4 landing: gimbal to neutral, primary control released to nobody");
    }

    fn push_manager_status(&mut self) {
        if let Some(msg) = self.message(self.ap_comp, ID_GIMBAL_MANAGER_STATUS) {
            for port in [Port::Autopilot, Port::Gcs] {
                self.push(port, self.ap_comp, msg.clone());
            }
        }
    }

    /// Ground truth of the camera frames so far.
    pub fn rows(&self) -> &[TruthRow] {
        &self.rows
    }

    fn header(&self, component: u8) -> MavHeader {
        MavHeader {
            system_id: u32::from(self.sys),
            component_id: component,
            sequence: 0,
        }
    }

    fn push(&mut self, port: Port, component: u8, msg: Msg) {
        let header = self.header(component);
        self.push_from(port, header, msg);
    }

    /// Queue `msg` from any sender (a forwarded frame keeps its sender).
    fn push_from(&mut self, port: Port, header: MavHeader, msg: Msg) {
        if self.ports[port as usize].present {
            self.outbox.push(Out { port, header, msg });
        }
    }

    fn time_boot_ms(&self) -> u32 {
        (self.t_us / 1000) as u32
    }

    fn count_drop(&mut self, reason: &'static str, what: &str, port: Port) {
        self.drops.add(reason);
        if self.warned.insert(reason) {
            if reason == DropReason::Unused.name() {
                info!(
                    reason,
                    what,
                    ?port,
                    "SITL ignores an input (further ones at debug)"
                );
            } else {
                warn!(
                    reason,
                    what,
                    ?port,
                    "SITL dropped an input (further ones at debug)"
                );
            }
        } else {
            debug!(reason, what, ?port, "SITL dropped an input");
        }
    }

    /// Bring simulation time up to `now_us` in physics steps, emitting what falls due.
    pub fn advance(&mut self, now_us: u64) {
        if !self.started {
            self.started = true;
            self.emit_due();
        }
        while !self.finished && self.t_us + self.dt_us <= now_us {
            self.t_us += self.dt_us;
            self.step_physics();
            self.emit_due();
            if self.max_sim_us.is_some_and(|m| self.t_us >= m) {
                self.finished = true;
            }
        }
    }

    /// The vehicle's pose is known: always for our own vehicle, after the first
    /// LOCAL_POSITION_NED of a real one.
    fn pose_known(&self) -> bool {
        self.vehicle.is_some() || self.ext.last_position_us.is_some()
    }

    /// External autopilot: the world was drawn around `vehicle.start_ne_m`; the real vehicle is
    /// at `at` when the world starts. Move the world (the target) by the difference, so the
    /// target is where the world put it relative to the vehicle.
    fn place_world(&mut self, at: Vector2<f64>) {
        let offset = at - self.start_ne_m;
        self.truth.translate(offset);
        self.world_offset_ne_m = Some(offset);
        info!(
            offset_north_m = offset.x,
            offset_east_m = offset.y,
            vehicle_north_m = at.x,
            vehicle_east_m = at.y,
            target_north_m = self.truth.target_ne_m().x,
            target_east_m = self.truth.target_ne_m().y,
            "world placed relative to the real vehicle (target and UAV start moved by the offset)"
        );
    }

    fn vehicle_pose(&self) -> (Vector3<f64>, f64) {
        match &self.vehicle {
            Some(v) => (v.position_ned_m(), v.yaw_rad()),
            None => (self.ext.position_ned_m, self.ext.yaw_rad),
        }
    }

    fn step_physics(&mut self) {
        let (dt_us, t) = (self.dt_us, self.t_us);
        if let Some(v) = &mut self.vehicle {
            v.step(dt_us, t);
            if v.armed() {
                self.consumed_mah += self.battery_current_a * dt_us as f64 * 1e-6 / 3.6;
            }
        }
        if self.px4() {
            self.px4_landing_gimbal();
        }
        let (_, yaw) = self.vehicle_pose();
        self.gimbal.step(dt_us as f64 * 1e-6, yaw);
    }

    fn emit_due(&mut self) {
        let t = self.t_us;
        // Status texts from the vehicle.
        if let Some(v) = &mut self.vehicle {
            for (sev, text) in v.take_texts() {
                info!(severity = sev, text = %text, "vehicle");
                for port in [Port::Autopilot, Port::Gcs] {
                    self.push(port, self.ap_comp, m::status_text(sev, &text));
                }
            }
        }
        // Heartbeats.
        for port in [Port::Autopilot, Port::Sensors, Port::Gcs] {
            let st = &mut self.ports[port as usize];
            if !st.present || t < st.next_heartbeat_us {
                continue;
            }
            st.next_heartbeat_us = t + HEARTBEAT_US;
            self.heartbeats(port);
        }
        // HOME_POSITION once, on every link, when home is set (`AP_AHRS::set_home`).
        if !self.home_announced && self.vehicle.as_ref().is_some_and(|v| v.home_set(t)) {
            self.home_announced = true;
            for port in [Port::Autopilot, Port::Gcs] {
                if let Some(msg) = self.message(self.ap_comp, ID_HOME_POSITION) {
                    self.push(port, self.ap_comp, msg);
                }
            }
        }
        // Streams.
        let dt_us = self.dt_us;
        for port in [Port::Autopilot, Port::Gcs] {
            let due: Vec<StreamKey> = self.ports[port as usize]
                .streams
                .iter_mut()
                .filter(|(_, s)| t >= s.next_us)
                .map(|(id, s)| {
                    // On schedule (or late by less than a step): keep the phase; later (a new
                    // interval, a stall): restart the schedule now.
                    s.next_us = if t - s.next_us >= dt_us {
                        t + s.interval_us
                    } else {
                        (s.next_us + s.interval_us).max(t + 1)
                    };
                    *id
                })
                .collect();
            for (comp, id) in due {
                if let Some(msg) = self.message(comp, id) {
                    self.push(port, comp, msg);
                }
            }
        }
        // Camera frames (and RSSI every T_RF of them), once the world has started: at the
        // search altitude (or at once without one), beside a real autopilot once its position
        // is known.
        if self.next_frame_us.is_none() && self.pose_known() {
            let (c, _) = self.vehicle_pose();
            if self
                .start_altitude_m
                .is_none_or(|a| -c.z >= a - START_ALTITUDE_TOLERANCE_M)
            {
                info!(
                    sim_time_s = t as f64 * 1e-6,
                    altitude_m = -c.z,
                    "world started"
                );
                if self.vehicle.is_none() {
                    self.place_world(c.xy());
                }
                self.next_frame_us = Some(t);
            }
        }
        while let Some(at) = self.next_frame_us.filter(|&at| at <= t && !self.finished) {
            self.frame(at);
            self.next_frame_us = Some(at + self.frame_period_us);
            let frames = self.truth.next_seq();
            if self.max_frames.is_some_and(|m| frames >= m)
                || (self.stop_on_detection && self.first_detection.is_some())
            {
                self.finished = true;
            }
        }
        // External autopilot: no pose at all within `external_pose_timeout_s` stops the episode
        // (truth at the origin would be meaningless).
        if self.vehicle.is_none()
            && self.ext.last_position_us.is_none()
            && self.failure.is_none()
            && t >= self.pose_timeout_us
        {
            let msg = format!(
                "no vehicle pose (LOCAL_POSITION_NED) from the autopilot {}/{} within {:.1} s of \
                 simulation time: PX4's `-m gimbal` MAVLink instance ignores position/attitude \
                 stream requests: run the sim on an `onboard` instance (`mavlink start -u <port> \
                 -o <port> -m onboard`); with ArduPilot, check that the link's SERIALn_PROTOCOL is \
                 2 (MAVLink2) and that the SITL's autopilot_link reaches it",
                self.sys,
                self.ap_comp,
                t as f64 * 1e-6
            );
            warn!("{msg}");
            self.failure = Some(msg);
            self.finished = true;
        }
        // External autopilot: ask for its pose streams until they flow.
        if self.vehicle.is_none() {
            let stale = |last: Option<u64>| {
                last.is_none_or(|l| t.saturating_sub(l) > EXTERNAL_POSE_STALE_US)
            };
            let want = stale(self.ext.last_position_us) || stale(self.ext.last_attitude_us);
            let due = self
                .ext
                .last_request_us
                .is_none_or(|l| t.saturating_sub(l) >= EXTERNAL_POSE_STALE_US);
            if want && due {
                self.ext.last_request_us = Some(t);
                let ap = Source {
                    system: self.sys,
                    component: self.ap_comp,
                };
                for id in [ID_LOCAL_POSITION_NED, ID_ATTITUDE] {
                    let msg = m::set_message_interval(id, 100_000, ap);
                    self.push(Port::Autopilot, self.gimbal_comp, msg);
                }
            }
        }
    }

    /// The HEARTBEATs of one link, the autopilot's last: pymavlink's `set_mode` picks its mode
    /// table from the autopilot field of the last HEARTBEAT of the system (`mavutil.py`
    /// `field('HEARTBEAT', 'autopilot')`), so the gimbal's, the radio's and the camera's
    /// (autopilot INVALID, as MAVSDK and pymavlink's `probably_vehicle_heartbeat` need them),
    /// and the companion's forwarded ones, go first.
    fn heartbeats(&mut self, port: Port) {
        use apm::MavType;
        let t = self.t_us;
        for (header, msg) in std::mem::take(&mut self.ports[port as usize].forwarded_heartbeats) {
            self.forwarded += 1;
            self.push_from(port, header, msg);
        }
        if matches!(port, Port::Autopilot | Port::Gcs) {
            let gimbal_hb = m::component_heartbeat(MavType::MAV_TYPE_GIMBAL);
            self.push(port, self.gimbal_comp, gimbal_hb);
        }
        // The sensors' own link, and the GCS (as a router would forward them).
        if port == self.sensors_port || port == Port::Gcs {
            let radio = m::component_heartbeat(MavType::MAV_TYPE_GENERIC);
            let camera = m::component_heartbeat(MavType::MAV_TYPE_CAMERA);
            self.push(port, self.radio_comp, radio);
            self.push(port, self.camera_comp, camera);
        }
        if matches!(port, Port::Autopilot | Port::Gcs) {
            if let Some(v) = &self.vehicle {
                let hb = m::autopilot_heartbeat(
                    v.firmware(),
                    v.custom_mode(),
                    v.armed(),
                    v.system_status(t),
                );
                self.push(port, self.ap_comp, hb);
            }
        }
    }

    fn manager_device_id(&self) -> u8 {
        match self.vehicle.as_ref().map(Vehicle::firmware) {
            Some(AutopilotKind::Px4) => self.gimbal_comp,
            _ => 1,
        }
    }

    /// Battery: (remaining percent, volts, amperes).
    fn battery_state(&self, v: &Vehicle) -> (f64, f64, f64) {
        let pct = v.battery_pct();
        let volts =
            self.battery_empty_v + (self.battery_full_v - self.battery_empty_v) * pct / 100.0;
        let amps = if v.armed() {
            self.battery_current_a
        } else {
            0.2
        };
        (pct, volts, amps)
    }

    /// The message `id` as component `comp` would send it now.
    fn message(&self, comp: u8, id: u32) -> Option<Msg> {
        let ms = self.time_boot_ms();
        let t = self.t_us;
        let (_, vehicle_yaw) = self.vehicle_pose();
        let g = &self.gimbal;
        if comp == self.gimbal_comp {
            return match id {
                ID_GIMBAL_DEVICE_ATTITUDE_STATUS => {
                    // Earth frame beside our own autopilot; beside a real one, as ArduPilot
                    // expects from a Gimbal v2 device: yaw relative to the vehicle.
                    let earth = self.vehicle.is_some();
                    let q = if earth {
                        g.q_earth(vehicle_yaw)
                    } else {
                        g.q_vehicle()
                    };
                    Some(m::gimbal_device_attitude_status(
                        ms,
                        &q,
                        earth,
                        g.yaw_locked(),
                        g.rates_rps(),
                        vehicle_yaw,
                        0,
                    ))
                }
                ID_GIMBAL_DEVICE_INFORMATION => Some(m::gimbal_device_information(ms, g.limits())),
                _ => None,
            };
        }
        if comp != self.ap_comp {
            return None;
        }
        let v = self.vehicle.as_ref()?;
        let ardupilot = v.firmware() == AutopilotKind::ArduPilot;
        Some(match id {
            ID_HEARTBEAT => return None,
            ID_LOCAL_POSITION_NED => {
                m::local_position(ms, v.position_ned_m(), v.velocity_ned_mps())
            }
            ID_ATTITUDE => m::attitude(ms, v.attitude_rpy_rad(), v.yaw_rate_rps()),
            ID_GLOBAL_POSITION_INT => m::global_position(
                ms,
                &self.home,
                v.position_ned_m(),
                v.velocity_ned_mps(),
                v.yaw_rad(),
            ),
            ID_BATTERY_STATUS => {
                let (pct, volts, amps) = self.battery_state(v);
                m::battery(pct, volts, amps, self.consumed_mah)
            }
            ID_SYS_STATUS => {
                let (pct, volts, amps) = self.battery_state(v);
                m::sys_status(v.gps_fix(t), v.armed() || v.ready(t), volts, amps, pct)
            }
            ID_GPS_RAW_INT => m::gps_raw_int(
                t,
                &self.home,
                v.position_ned_m(),
                v.velocity_ned_mps(),
                v.gps_fix(t),
            ),
            ID_EKF_STATUS_REPORT if ardupilot => m::ekf_status_report(v.ready(t)),
            ID_EXTENDED_SYS_STATE => m::extended_sys_state(v.vtol_state(), v.landed_state()),
            ID_HOME_POSITION if v.home_set(t) => {
                m::home_position(t, &self.home, v.params().start_ned_m())
            }
            ID_AUTOPILOT_VERSION => m::autopilot_version(self.version.as_ref()?),
            ID_GIMBAL_MANAGER_INFORMATION => {
                m::gimbal_manager_information(ms, g.limits(), self.manager_device_id())
            }
            ID_GIMBAL_MANAGER_STATUS => m::gimbal_manager_status(
                ms,
                g.yaw_locked(),
                self.manager_device_id(),
                self.primary,
                self.secondary,
            ),
            // ArduPilot re-broadcasts its mount's attitude as its own, instance 1, yaw in the
            // vehicle frame, delta_yaw unknown.
            ID_GIMBAL_DEVICE_ATTITUDE_STATUS if ardupilot => m::gimbal_device_attitude_status(
                ms,
                &g.q_vehicle(),
                false,
                g.yaw_locked(),
                g.rates_rps(),
                f64::NAN,
                1,
            ),
            _ => return None,
        })
    }

    fn frame(&mut self, at_us: u64) {
        let (c, yaw) = self.vehicle_pose();
        let pitch = self.gimbal.pitch_rad();
        let f = self
            .truth
            .frame(at_us, c, pitch, self.gimbal.yaw_earth_rad(yaw));
        let port = self.sensors_port;
        for (i, r) in f.rssi_dbm.iter().enumerate() {
            let msg = m::rssi(at_us, *r, self.beacon_id, i as u8);
            self.push(port, self.radio_comp, msg);
        }
        let confidence = if f.detection.is_some() {
            f.row.upsilon
        } else {
            0.0
        };
        let msg = match self.camera_output {
            CameraSource::Radiovis => m::detection(
                at_us,
                f.row.frame_seq,
                f.detection,
                confidence,
                self.class_id,
            ),
            CameraSource::TrackingStatus => m::tracking_image(f.detection),
        };
        self.push(port, self.camera_comp, msg);
        if f.row.detected && self.first_detection.is_none() {
            self.first_detection = Some(f.row.frame_seq);
            info!(
                frame_seq = f.row.frame_seq,
                sim_time_s = f.row.sim_time_s,
                "first detection (truth)"
            );
        }
        if let Some(csv) = &mut self.csv {
            csv.write(&f.row);
        }
        self.rows.push(f.row);
    }

    /// What a link delivered (after [`Engine::advance`] to its arrival time).
    pub fn on_received(&mut self, port: Port, received: Received) {
        match received {
            Received::Dropped(reason) => self.count_drop(reason.name(), "bytes", port),
            Received::Frame(f) => {
                self.frames_in += 1;
                if self.route(port, &f.header, &f.msg) {
                    self.on_frame(port, &f.header, &f.msg);
                }
            }
        }
    }

    /// ArduPilot's routing between the companion (autopilot) link and the GCS link
    /// ([`super::routing`]): learn the sender's route, forward what is for the other side.
    /// Returns whether the SITL's own components should handle the frame.
    fn route(&mut self, port: Port, header: &MavHeader, msg: &Msg) -> bool {
        let other = match port {
            Port::Autopilot => Port::Gcs,
            Port::Gcs => Port::Autopilot,
            Port::Sensors => return true,
        };
        let Some(sender) = src_of(header) else {
            return true;
        };
        if self.vehicle.is_none() || self.ours(sender) || sender.system == 0 {
            return true;
        }
        self.ports[port as usize].routes.insert(sender);
        if routing::never_forwarded(msg) || !self.ports[other as usize].present {
            return true;
        }
        if let Msg::Std(apm::MavMessage::HEARTBEAT(_)) = msg {
            let out = &mut self.ports[other as usize];
            if !out.routes.contains(&sender) {
                let from = |h: &MavHeader| (h.system_id, h.component_id);
                out.forwarded_heartbeats
                    .retain(|(h, _)| from(h) != from(header));
                out.forwarded_heartbeats.push((*header, msg.clone()));
            }
            return true;
        }
        let own = [
            self.ap_comp,
            self.gimbal_comp,
            self.radio_comp,
            self.camera_comp,
        ];
        let d = routing::decide(
            self.sys,
            &own,
            routing::targets(msg),
            &self.ports[other as usize].routes,
        );
        if d.forward {
            self.forwarded += 1;
            self.push_from(other, *header, msg.clone());
        }
        d.local
    }

    fn ours(&self, s: Source) -> bool {
        s.system == self.sys
            && [
                self.ap_comp,
                self.gimbal_comp,
                self.radio_comp,
                self.camera_comp,
            ]
            .contains(&s.component)
            && !(s.component == self.ap_comp && self.vehicle.is_none())
    }

    fn on_frame(&mut self, port: Port, header: &MavHeader, msg: &Msg) {
        let Some(sender) = src_of(header) else {
            self.count_drop(DropReason::UnknownSource.name(), "sysid > 255", port);
            return;
        };
        let std = match msg {
            Msg::Std(s) => s,
            Msg::Rv(_) => {
                self.count_drop(DropReason::Unused.name(), &m::name(msg), port);
                return;
            }
        };
        use apm::MavMessage as M;
        let t = self.t_us;
        match std {
            M::HEARTBEAT(_) => {
                if self.ours(sender) {
                    return;
                }
                if let Some(v) = &mut self.vehicle {
                    if port != Port::Sensors {
                        v.peer_heartbeat(t);
                    }
                }
            }
            M::COMMAND_LONG(d) => self.command(port, sender, CommandIn::long(d)),
            M::COMMAND_INT(d) => self.command(port, sender, CommandIn::int(d)),
            #[allow(deprecated)] // pymavlink's set_mode() for ArduPilot still sends SET_MODE
            M::SET_MODE(d) => self.set_mode_message(port, d),
            M::PARAM_REQUEST_LIST(d) if self.for_autopilot(d.target_system, d.target_component) => {
                self.param_list(port);
            }
            M::PARAM_REQUEST_READ(d) if self.for_autopilot(d.target_system, d.target_component) => {
                let name = d.param_id.to_str().unwrap_or("");
                self.param_read(port, d.param_index, name);
            }
            M::PARAM_SET(d) if self.for_autopilot(d.target_system, d.target_component) => {
                let name = d.param_id.to_str().unwrap_or("");
                self.param_set(port, name, d.param_value);
            }
            M::MISSION_REQUEST_LIST(d)
                if self.for_autopilot(d.target_system, d.target_component) =>
            {
                // No missions: an empty list, so a ground station's download ends at once.
                self.push(port, self.ap_comp, m::mission_count(sender, d.mission_type));
            }
            M::FILE_TRANSFER_PROTOCOL(d)
                if self.for_autopilot(d.target_system, d.target_component) =>
            {
                self.push(port, self.ap_comp, m::ftp_nak(sender, &d.payload));
            }
            M::SET_POSITION_TARGET_LOCAL_NED(d) => self.setpoint(port, d),
            M::GIMBAL_MANAGER_SET_ATTITUDE(d) => self.manager_set_attitude(port, sender, d),
            M::GIMBAL_DEVICE_SET_ATTITUDE(d) => {
                if !self.addressed(d.target_system, d.target_component, self.gimbal_comp) {
                    self.count_drop(DROP_NOT_FOR_US, "GIMBAL_DEVICE_SET_ATTITUDE", port);
                    return;
                }
                let earth = yaw_in_earth_frame(d.flags);
                self.command_gimbal(d.q, earth, "GIMBAL_DEVICE_SET_ATTITUDE", port);
            }
            M::LOCAL_POSITION_NED(_) | M::ATTITUDE(_) if self.vehicle.is_none() => {
                let from_autopilot = sender
                    == Source {
                        system: self.sys,
                        component: self.ap_comp,
                    };
                if !from_autopilot {
                    self.count_drop(DropReason::UnknownSource.name(), &m::name(msg), port);
                    return;
                }
                match decode(header, msg) {
                    Ok(Event::LocalPosition { position_ned_m, .. }) => {
                        self.ext.position_ned_m = position_ned_m;
                        self.ext.last_position_us = Some(t);
                    }
                    Ok(Event::Attitude { rpy_rad, .. }) => {
                        self.ext.yaw_rad = rpy_rad.z;
                        self.ext.last_attitude_us = Some(t);
                    }
                    Ok(_) => {}
                    Err(reason) => self.count_drop(reason.name(), &m::name(msg), port),
                }
            }
            _ => self.count_drop(DropReason::Unused.name(), &m::name(msg), port),
        }
    }

    #[allow(deprecated)]
    fn set_mode_message(&mut self, port: Port, d: &apm::SET_MODE_DATA) {
        let t = self.t_us;
        let sys = self.sys;
        let Some(v) = self
            .vehicle
            .as_mut()
            .filter(|_| d.target_system == 0 || d.target_system == sys)
        else {
            self.count_drop(DROP_NOT_FOR_US, "SET_MODE", port);
            return;
        };
        let c = d.custom_mode;
        let (main, sub) = match v.firmware() {
            AutopilotKind::ArduPilot => (c, 0),
            AutopilotKind::Px4 => ((c >> 16) & 0xff, c >> 24),
        };
        let out = v.set_mode(u32::from(d.base_mode.bits()), main, sub, t);
        info!(custom_mode = c, result = ?out.result, "SET_MODE");
        self.emit_texts();
    }

    /// A message for our own autopilot (broadcast component included).
    fn for_autopilot(&self, target_system: u8, target_component: u8) -> bool {
        self.vehicle.is_some() && self.addressed(target_system, target_component, self.ap_comp)
    }

    /// PARAM_VALUE of parameter `index` with PARAM_VALUE.param_index `reply_index`.
    fn param_value(&self, index: usize, reply_index: u16) -> Option<Msg> {
        let t = self.params.as_ref()?;
        let p = t.get(index)?;
        Some(m::param_value(
            p.name,
            t.wire_value(index)?,
            p.kind.mav_type(),
            t.len(),
            reply_index,
        ))
    }

    /// PARAM_REQUEST_LIST: every parameter with its index and the count, on this link.
    fn param_list(&mut self, port: Port) {
        let n = self.params.as_ref().map_or(0, ParamTable::len);
        debug!(?port, count = n, "PARAM_REQUEST_LIST");
        for i in 0..n {
            if let Some(msg) = self.param_value(i, i as u16) {
                self.push(port, self.ap_comp, msg);
            }
        }
    }

    /// PARAM_REQUEST_READ by index (>= 0) or name, answered on this link. ArduPilot echoes the
    /// requested index (-1 for a read by name, `GCS_MAVLINK::param_io_timer`); PX4 gives the
    /// parameter's own. Unknown names get no answer, as from both firmwares.
    fn param_read(&mut self, port: Port, index: i16, name: &str) {
        let Some(t) = &self.params else {
            return;
        };
        let found = match usize::try_from(index) {
            Ok(i) => (i < t.len()).then_some(i),
            Err(_) => t.find(name),
        };
        let Some(i) = found else {
            self.count_drop(
                DROP_UNSUPPORTED,
                "PARAM_REQUEST_READ of an unknown parameter",
                port,
            );
            return;
        };
        let reply_index = match self.vehicle.as_ref().map(Vehicle::firmware) {
            Some(AutopilotKind::ArduPilot) => index as u16,
            _ => i as u16,
        };
        debug!(?port, name = t.get(i).map(|p| p.name), "PARAM_REQUEST_READ");
        if let Some(msg) = self.param_value(i, reply_index) {
            self.push(port, self.ap_comp, msg);
        }
    }

    /// PARAM_SET: store the value (driving the vehicle where it maps onto the simulation) and
    /// send the PARAM_VALUE to every link (`GCS::send_parameter_value`). A value the vehicle
    /// cannot take (NaN, a speed <= 0) is refused and the old value echoed.
    fn param_set(&mut self, port: Port, name: &str, wire: f32) {
        let (Some(t), Some(v)) = (&mut self.params, &mut self.vehicle) else {
            return;
        };
        let Some(i) = t.find(name) else {
            self.count_drop(DROP_UNSUPPORTED, "PARAM_SET of an unknown parameter", port);
            return;
        };
        let p = t.get(i).expect("found").clone();
        let accepted = match t.decode(i, wire) {
            None => false,
            Some(value) => match p.setting {
                Some((setting, scale)) => {
                    v.set_param(setting, value * scale) && t.set(i, value).is_some()
                }
                None => t.set(i, value).is_some(),
            },
        };
        let now = t.get(i).map(|q| q.value);
        let reply_index = match v.firmware() {
            AutopilotKind::ArduPilot => u16::MAX,
            AutopilotKind::Px4 => i as u16,
        };
        if accepted {
            info!(name = p.name, value = now, "parameter set");
        } else {
            warn!(name = p.name, wire, "parameter value refused");
            self.count_drop(DropReason::OutOfRange.name(), "PARAM_SET", port);
        }
        for out in [Port::Autopilot, Port::Gcs] {
            if let Some(msg) = self.param_value(i, reply_index) {
                self.push(out, self.ap_comp, msg);
            }
        }
    }

    fn addressed(&self, target_system: u8, target_component: u8, component: u8) -> bool {
        (target_system == 0 || target_system == self.sys)
            && (target_component == 0 || target_component == component)
    }

    fn ack(&mut self, port: Port, from: u8, cmd: apm::MavCmd, result: apm::MavResult, to: Source) {
        debug!(command = ?cmd, ?result, ?port, "COMMAND_ACK");
        self.push(port, from, m::command_ack(cmd, result, to));
    }

    fn command(&mut self, port: Port, sender: Source, c: CommandIn) {
        use apm::{MavCmd as C, MavResult as R};
        let CommandIn {
            cmd,
            target_system,
            target_component,
            params: p,
        } = c;
        if !(target_system == 0 || target_system == self.sys) {
            self.count_drop(DROP_NOT_FOR_US, "COMMAND", port);
            return;
        }
        let internal = self.vehicle.is_some();
        let handler = if target_component == self.gimbal_comp {
            Handler::GimbalDevice
        } else if internal && (target_component == 0 || target_component == self.ap_comp) {
            Handler::Autopilot
        } else if !internal && target_component == 0 && cmd == C::MAV_CMD_REQUEST_MESSAGE {
            Handler::GimbalDevice
        } else {
            self.count_drop(DROP_NOT_FOR_US, "COMMAND", port);
            return;
        };
        let from = match handler {
            Handler::Autopilot => self.ap_comp,
            Handler::GimbalDevice => self.gimbal_comp,
        };
        let t = self.t_us;
        let finite = |i: usize| p[i].is_finite();
        let result = match (handler, cmd) {
            (_, C::MAV_CMD_SET_MESSAGE_INTERVAL) => {
                if !finite(0) || !finite(1) {
                    self.count_drop(DropReason::NotFinite.name(), "SET_MESSAGE_INTERVAL", port);
                    R::MAV_RESULT_DENIED
                } else {
                    self.set_interval(port, handler, p[0], p[1])
                }
            }
            (_, C::MAV_CMD_REQUEST_MESSAGE) => {
                let id = if finite(0) && p[0] >= 0.0 {
                    p[0].round() as u32
                } else {
                    u32::MAX
                };
                let comp = self.stream_component(handler, id);
                match self.message(comp, id) {
                    Some(msg) => {
                        self.ack(port, from, cmd, R::MAV_RESULT_ACCEPTED, sender);
                        self.push(port, comp, msg);
                        return;
                    }
                    // Known, not available yet (HOME_POSITION before home is set): ArduPilot
                    // accepts and sends nothing.
                    None if handler == Handler::Autopilot && id == ID_HOME_POSITION => {
                        R::MAV_RESULT_ACCEPTED
                    }
                    // An id the component does not send: both firmwares say FAILED
                    // (`handle_command_request_message`, PX4 `mavlink_receiver`).
                    None => R::MAV_RESULT_FAILED,
                }
            }
            #[allow(deprecated)] // MAVSDK still asks for the capabilities this way.
            (Handler::Autopilot, C::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES) => {
                self.ack(port, from, cmd, R::MAV_RESULT_ACCEPTED, sender);
                if let Some(msg) = self.message(self.ap_comp, ID_AUTOPILOT_VERSION) {
                    self.push(port, self.ap_comp, msg);
                }
                return;
            }
            (Handler::Autopilot, C::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) => {
                if !(finite(0) && finite(1) && finite(2) && finite(3)) {
                    self.count_drop(
                        DropReason::NotFinite.name(),
                        "GIMBAL_MANAGER_CONFIGURE",
                        port,
                    );
                    R::MAV_RESULT_DENIED
                } else {
                    self.primary = configure(self.primary, p[0], p[1], sender);
                    self.secondary = configure(self.secondary, p[2], p[3], sender);
                    self.control_configured = true;
                    info!(primary = ?self.primary, secondary = ?self.secondary, "gimbal manager control");
                    self.ack(port, from, cmd, R::MAV_RESULT_ACCEPTED, sender);
                    if let Some(msg) = self.message(self.ap_comp, ID_GIMBAL_MANAGER_STATUS) {
                        self.push(port, self.ap_comp, msg);
                    }
                    return;
                }
            }
            (Handler::Autopilot, C::MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) => {
                if !self.may_command_gimbal(sender) {
                    self.count_drop(DROP_NOT_IN_CONTROL, "GIMBAL_MANAGER_PITCHYAW", port);
                    R::MAV_RESULT_DENIED
                } else if !(finite(0) && finite(1)) {
                    R::MAV_RESULT_UNSUPPORTED // NaN angles: rate control, not simulated
                } else {
                    let flags = if finite(4) { p[4].max(0.0) as u32 } else { 0 };
                    let lock = apm::GimbalManagerFlags::GIMBAL_MANAGER_FLAGS_YAW_LOCK.bits();
                    let yaw = f64::from(p[1]).to_radians();
                    let yaw = if flags & lock != 0 {
                        YawTarget::Earth(yaw)
                    } else {
                        YawTarget::Vehicle(yaw)
                    };
                    self.gimbal.command(f64::from(p[0]).to_radians(), yaw);
                    R::MAV_RESULT_ACCEPTED
                }
            }
            (Handler::Autopilot, _) => {
                let v = self
                    .vehicle
                    .as_mut()
                    .expect("autopilot handler is internal");
                let out = match cmd {
                    C::MAV_CMD_DO_SET_MODE if finite(0) && finite(1) => {
                        let sub = if finite(2) { p[2].max(0.0) as u32 } else { 0 };
                        Some(v.set_mode(p[0].max(0.0) as u32, p[1].max(0.0) as u32, sub, t))
                    }
                    C::MAV_CMD_COMPONENT_ARM_DISARM if finite(0) => {
                        if p[0] == 1.0 || p[0] == 0.0 {
                            Some(v.arm(p[0] == 1.0, p[1] == FORCE_ARM_MAGIC, t))
                        } else {
                            None
                        }
                    }
                    C::MAV_CMD_NAV_TAKEOFF => Some(v.takeoff(f64::from(p[6]), t)),
                    C::MAV_CMD_NAV_RETURN_TO_LAUNCH => Some(v.return_to_launch()),
                    C::MAV_CMD_NAV_LAND => Some(v.land()),
                    C::MAV_CMD_DO_SET_MODE | C::MAV_CMD_COMPONENT_ARM_DISARM => {
                        self.count_drop(DropReason::NotFinite.name(), "COMMAND_LONG", port);
                        None
                    }
                    _ => {
                        debug!(command = ?cmd, "unsupported command");
                        self.drops.add(DROP_UNSUPPORTED);
                        self.ack(port, from, cmd, R::MAV_RESULT_UNSUPPORTED, sender);
                        return;
                    }
                };
                out.map_or(R::MAV_RESULT_DENIED, |o| o.result)
            }
            (Handler::GimbalDevice, _) => R::MAV_RESULT_UNSUPPORTED,
        };
        info!(command = ?cmd, result = ?result, ?sender, "command");
        self.ack(port, from, cmd, result, sender);
        // Texts queued by the vehicle go out with the ack.
        self.emit_texts();
    }

    fn emit_texts(&mut self) {
        if let Some(v) = &mut self.vehicle {
            let texts = v.take_texts();
            for (sev, text) in texts {
                info!(severity = sev, text = %text, "vehicle");
                for port in [Port::Autopilot, Port::Gcs] {
                    self.push(port, self.ap_comp, m::status_text(sev, &text));
                }
            }
        }
    }

    /// The component whose stream (or message) `id` is when asked of `handler`: the device's
    /// own attitude status, unless ArduPilot's autopilot is asked (its copy, from 1/1); PX4
    /// forwards its device's.
    fn stream_component(&self, handler: Handler, id: u32) -> u8 {
        match handler {
            Handler::GimbalDevice => self.gimbal_comp,
            Handler::Autopilot => {
                let px4 = self
                    .vehicle
                    .as_ref()
                    .is_some_and(|v| v.firmware() == AutopilotKind::Px4);
                if id == ID_GIMBAL_DEVICE_ATTITUDE_STATUS && px4 {
                    self.gimbal_comp
                } else {
                    self.ap_comp
                }
            }
        }
    }

    fn set_interval(
        &mut self,
        port: Port,
        handler: Handler,
        id: f32,
        interval: f32,
    ) -> apm::MavResult {
        use apm::MavResult as R;
        let Ok(id) = u32::try_from(id.round() as i64) else {
            return R::MAV_RESULT_FAILED;
        };
        let comp = self.stream_component(handler, id);
        let default_us = match handler {
            Handler::GimbalDevice => {
                (id == ID_GIMBAL_DEVICE_ATTITUDE_STATUS).then_some(GIMBAL_STATUS_DEFAULT_US)
            }
            Handler::Autopilot => AUTOPILOT_STREAMS
                .iter()
                .find(|(s, _)| *s == id)
                .map(|(_, iv)| *iv)
                .filter(|_| self.message(comp, id).is_some() || id == ID_HOME_POSITION),
        };
        let Some(default_us) = default_us else {
            // Not a stream of this component: FAILED, as both firmwares answer.
            return R::MAV_RESULT_FAILED;
        };
        let t = self.t_us;
        let streams = &mut self.ports[port as usize].streams;
        if interval < -0.5 {
            streams.remove(&(comp, id));
        } else {
            let interval_us = if interval < 0.5 {
                default_us
            } else {
                (interval.round() as u64).max(1)
            };
            streams.insert(
                (comp, id),
                Stream {
                    interval_us,
                    next_us: t,
                },
            );
        }
        R::MAV_RESULT_ACCEPTED
    }

    fn setpoint(&mut self, port: Port, d: &apm::SET_POSITION_TARGET_LOCAL_NED_DATA) {
        if self.vehicle.is_none()
            || !self.addressed(d.target_system, d.target_component, self.ap_comp)
        {
            self.count_drop(DROP_NOT_FOR_US, "SET_POSITION_TARGET_LOCAL_NED", port);
            return;
        }
        let offset = match d.coordinate_frame {
            apm::MavFrame::MAV_FRAME_LOCAL_NED => false,
            apm::MavFrame::MAV_FRAME_LOCAL_OFFSET_NED => true,
            _ => {
                self.count_drop(
                    DROP_UNSUPPORTED,
                    "SET_POSITION_TARGET_LOCAL_NED frame",
                    port,
                );
                return;
            }
        };
        let mask = d.type_mask.bits();
        let used = |bit: u16| mask & bit == 0;
        let check = |x: f32| -> Result<f64, &'static str> {
            if !x.is_finite() {
                Err(DropReason::NotFinite.name())
            } else if x.abs() > 1e5 {
                Err(DropReason::OutOfRange.name())
            } else {
                Ok(f64::from(x))
            }
        };
        let parsed = (|| -> Result<Setpoint, &'static str> {
            let mut pos = [None; 3];
            for (i, (bit, x)) in [(1u16, d.x), (2, d.y), (4, d.z)].into_iter().enumerate() {
                if used(bit) {
                    pos[i] = Some(check(x)?);
                }
            }
            let vel_used = used(8) || used(16) || used(32);
            let velocity = if vel_used {
                let pick = |bit: u16, x: f32| if used(bit) { check(x) } else { Ok(0.0) };
                Some(Vector3::new(
                    pick(8, d.vx)?,
                    pick(16, d.vy)?,
                    pick(32, d.vz)?,
                ))
            } else {
                None
            };
            let yaw = if used(1024) {
                Some(check(d.yaw)?)
            } else {
                None
            };
            Ok(Setpoint {
                position_ned_m: pos,
                velocity_ned_mps: velocity,
                yaw_rad: yaw,
                offset,
            })
        })();
        match parsed {
            Ok(sp) => {
                let t = self.t_us;
                let v = self.vehicle.as_mut().expect("checked");
                let followed = v.setpoint(&sp, t);
                debug!(?sp, followed, "setpoint");
            }
            Err(reason) => self.count_drop(reason, "SET_POSITION_TARGET_LOCAL_NED", port),
        }
    }

    fn manager_set_attitude(
        &mut self,
        port: Port,
        sender: Source,
        d: &apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA,
    ) {
        let name = "GIMBAL_MANAGER_SET_ATTITUDE";
        if self.vehicle.is_none()
            || !self.addressed(d.target_system, d.target_component, self.ap_comp)
        {
            self.count_drop(DROP_NOT_FOR_US, name, port);
            return;
        }
        if ![0, 1, self.gimbal_comp].contains(&d.gimbal_device_id) {
            self.count_drop(DROP_NOT_FOR_US, name, port);
            return;
        }
        if !self.may_command_gimbal(sender) {
            self.count_drop(DROP_NOT_IN_CONTROL, name, port);
            return;
        }
        use apm::GimbalManagerFlags as F;
        if d.flags
            .intersects(F::GIMBAL_MANAGER_FLAGS_RETRACT | F::GIMBAL_MANAGER_FLAGS_NEUTRAL)
        {
            self.gimbal.command(0.0, YawTarget::Vehicle(0.0));
            return;
        }
        // The manager's yaw-frame bits are the device's.
        let earth = yaw_in_earth_frame(apm::GimbalDeviceFlags::from_bits_truncate(
            d.flags.bits() as u16
        ));
        self.command_gimbal(d.q, earth, name, port);
    }

    /// Point the gimbal at the wire quaternion `q` (earth-frame yaw or not), or count it.
    fn command_gimbal(&mut self, q: [f32; 4], earth: bool, what: &'static str, port: Port) {
        match wire_quaternion(q) {
            Ok(q) => self.gimbal.command_q(&q, earth),
            Err(reason) => self.count_drop(reason, what, port),
        }
    }

    /// What the run produced (consumes the rows and the CSV writer).
    pub fn finish(self) -> EngineResult {
        let vehicle = self.vehicle.as_ref().map(|v| {
            let p = v.position_ned_m();
            VehicleSummary {
                position_ned_m: [p.x, p.y, p.z],
                armed: v.armed(),
                landed: v.landed(),
                custom_mode: v.custom_mode(),
            }
        });
        EngineResult {
            failure: self.failure,
            forwarded: self.forwarded,
            world_offset_ne_m: self.world_offset_ne_m.map(|o| [o.x, o.y]),
            rows: self.rows,
            drops: self.drops,
            first_detection: self.first_detection,
            frames_in: self.frames_in,
            sim_time_us: self.t_us,
            vehicle,
            csv: self.csv,
        }
    }
}

/// What [`Engine::finish`] returns.
pub struct EngineResult {
    /// Why the episode stopped with an error.
    pub failure: Option<String>,
    /// Frames forwarded between the autopilot and GCS links.
    pub forwarded: u64,
    /// External autopilot: how far the world was moved (north, east metres).
    pub world_offset_ne_m: Option<[f64; 2]>,
    /// Truth rows.
    pub rows: Vec<TruthRow>,
    /// Drops per reason.
    pub drops: Drops,
    /// First detected frame.
    pub first_detection: Option<u32>,
    /// Frames accepted from the links.
    pub frames_in: u64,
    /// Simulation time reached, us.
    pub sim_time_us: u64,
    /// The vehicle at the end.
    pub vehicle: Option<VehicleSummary>,
    /// The CSV writer, to finish.
    pub csv: Option<TruthCsv>,
}

/// DO_GIMBAL_MANAGER_CONFIGURE for one of primary/secondary control: -1 leave unchanged,
/// -2 the sender takes control, -3 the sender releases control if it has it, 0 nobody,
/// otherwise the given system/component.
fn configure(cur: Option<Source>, sysid: f32, compid: f32, sender: Source) -> Option<Source> {
    match sysid.round() as i32 {
        -1 => cur,
        -2 => Some(sender),
        -3 => cur.filter(|c| *c != sender),
        0 => None,
        s @ 1..=255 => Some(Source {
            system: s as u8,
            component: compid.round().clamp(0.0, 255.0) as u8,
        }),
        _ => cur,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sitl::SitlAutopilot;
    use radiovis::mavlink::encode::command_long;
    use radiovis::mavlink::link::{deframe, to_frame};

    const GCS: Source = Source::new(255, 190);
    const COMPANION: Source = Source::new(1, 191);
    const AP: Source = Source::new(1, 1);

    /// An engine simulating `kind` on all three links, stepped once at t = 0.
    fn engine(kind: AutopilotKind) -> Engine {
        let mut cfg = SitlConfig {
            autopilot: SitlAutopilot::Simulated(kind),
            ..SitlConfig::default()
        };
        cfg.world.start_altitude_m = None;
        let mut e = Engine::new(&cfg, [true, true, true], None);
        e.advance(0);
        e
    }

    /// [`engine`] without what it sent at t = 0.
    fn quiet_engine(kind: AutopilotKind) -> Engine {
        let mut e = engine(kind);
        e.outbox.clear();
        e
    }

    /// `msg` as it arrives from `from` (through the real framing).
    fn rx(from: Source, msg: &Msg) -> Received {
        let header = MavHeader {
            system_id: u32::from(from.system),
            component_id: from.component,
            sequence: 0,
        };
        deframe(&to_frame(header, msg, None), None).remove(0)
    }

    fn take(e: &mut Engine, port: Port) -> Vec<(u8, Msg)> {
        let (ours, rest): (Vec<Out>, Vec<Out>) = e.outbox.drain(..).partition(|o| o.port == port);
        e.outbox = rest;
        ours.into_iter()
            .map(|o| (o.header.component_id, o.msg))
            .collect()
    }

    fn param_request_read(name: &str, index: i16) -> Msg {
        Msg::Std(apm::MavMessage::PARAM_REQUEST_READ(
            apm::PARAM_REQUEST_READ_DATA {
                param_index: index,
                target_system: 1,
                target_component: 1,
                param_id: name.into(),
            },
        ))
    }

    fn param_values(out: &[(u8, Msg)]) -> Vec<apm::PARAM_VALUE_DATA> {
        out.iter()
            .filter_map(|(_, m)| match m {
                Msg::Std(apm::MavMessage::PARAM_VALUE(d)) => Some(d.clone()),
                _ => None,
            })
            .collect()
    }

    /// The components of the HEARTBEATs in `out`, in order.
    fn heartbeat_senders(out: &[(u8, Msg)]) -> Vec<u8> {
        out.iter()
            .filter(|(_, m)| matches!(m, Msg::Std(apm::MavMessage::HEARTBEAT(_))))
            .map(|(c, _)| *c)
            .collect()
    }

    #[test]
    fn frames_are_routed_between_the_companion_and_the_gcs_like_ardupilot() {
        let mut e = quiet_engine(AutopilotKind::ArduPilot);
        // Both sides introduce themselves.
        e.on_received(
            Port::Gcs,
            rx(GCS, &m::component_heartbeat(apm::MavType::MAV_TYPE_GCS)),
        );
        e.on_received(
            Port::Autopilot,
            rx(
                COMPANION,
                &m::component_heartbeat(apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER),
            ),
        );
        // The service's STATUSTEXT reaches the GCS; its RADIOVIS_ESTIMATE does not.
        e.on_received(
            Port::Autopilot,
            rx(COMPANION, &m::status_text(6, "radiovis: hi")),
        );
        e.on_received(
            Port::Autopilot,
            rx(COMPANION, &m::detection(5, 1, None, 0.0, 0)),
        );
        let to_gcs = take(&mut e, Port::Gcs);
        assert_eq!(to_gcs.len(), 1, "{to_gcs:?}");
        assert_eq!(to_gcs[0].0, 191, "forwarded frames keep their sender");
        assert!(matches!(
            to_gcs[0].1,
            Msg::Std(apm::MavMessage::STATUSTEXT(_))
        ));
        // A GCS command for the companion goes to it; the SITL neither acks nor drops it.
        let cmd = command_long(COMPANION, apm::MavCmd::MAV_CMD_DO_SET_MODE, [0.0; 7]);
        e.on_received(Port::Gcs, rx(GCS, &cmd));
        let to_companion = take(&mut e, Port::Autopilot);
        assert_eq!(to_companion.len(), 1);
        assert_eq!(to_companion[0], (190, cmd), "from the GCS");
        assert!(
            take(&mut e, Port::Gcs).is_empty(),
            "no COMMAND_ACK from the SITL"
        );
        // The companion's ack to the GCS goes back.
        let ack = m::command_ack(
            apm::MavCmd::MAV_CMD_DO_SET_MODE,
            apm::MavResult::MAV_RESULT_ACCEPTED,
            GCS,
        );
        e.on_received(Port::Autopilot, rx(COMPANION, &ack));
        assert_eq!(take(&mut e, Port::Gcs), vec![(191, ack)]);
        // A command for our autopilot stays here.
        let arm = command_long(AP, apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7]);
        e.on_received(Port::Gcs, rx(GCS, &arm));
        assert!(take(&mut e, Port::Autopilot).is_empty());
        assert_eq!(e.forwarded, 3);
        assert_eq!(e.drops.get(DROP_NOT_FOR_US), 0, "{}", e.drops);
        // Heartbeats cross too, just before the autopilot's own, which comes last.
        e.advance(1_000_000);
        let burst = heartbeat_senders(&take(&mut e, Port::Gcs));
        assert_eq!(
            burst,
            vec![191, 154, 25, 100, 1],
            "the autopilot's HEARTBEAT is last"
        );
        let burst = heartbeat_senders(&take(&mut e, Port::Autopilot));
        assert_eq!(
            burst,
            vec![190, 154, 1],
            "the GCS's HEARTBEAT reaches the companion"
        );
        assert_eq!(e.forwarded, 5);
    }

    #[test]
    fn ardupilot_parameters_over_the_parameter_protocol() {
        let mut e = quiet_engine(AutopilotKind::ArduPilot);
        let list = Msg::Std(apm::MavMessage::PARAM_REQUEST_LIST(
            apm::PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            },
        ));
        e.on_received(Port::Gcs, rx(GCS, &list));
        let all = param_values(&take(&mut e, Port::Gcs));
        let n = e.params.as_ref().unwrap().len();
        assert!(n >= 20 && all.len() == n);
        for (i, p) in all.iter().enumerate() {
            assert_eq!(
                (usize::from(p.param_index), usize::from(p.param_count)),
                (i, n)
            );
        }
        assert!(
            take(&mut e, Port::Autopilot).is_empty(),
            "only on the asking link"
        );
        // The service reads WPNAV_SPEED by name on its link: cm/s, a C-cast float.
        e.on_received(
            Port::Autopilot,
            rx(COMPANION, &param_request_read("WPNAV_SPEED", -1)),
        );
        let got = param_values(&take(&mut e, Port::Autopilot));
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].param_id.to_str().unwrap(), "WPNAV_SPEED");
        assert_eq!(got[0].param_value, 1000.0);
        assert_eq!(got[0].param_type, apm::MavParamType::MAV_PARAM_TYPE_REAL32);
        assert_eq!(got[0].param_index, u16::MAX, "ArduPilot echoes index -1");
        assert!(take(&mut e, Port::Gcs).is_empty());
        // By index.
        e.on_received(Port::Gcs, rx(GCS, &param_request_read("", 0)));
        let got = param_values(&take(&mut e, Port::Gcs));
        assert_eq!(got[0].param_id.to_str().unwrap(), "ANGLE_MAX");
        assert_eq!(got[0].param_type, apm::MavParamType::MAV_PARAM_TYPE_INT16);
        // PARAM_SET WPNAV_SPEED 2000: the speed limit becomes 20 m/s; echoed on every link.
        let set = Msg::Std(apm::MavMessage::PARAM_SET(apm::PARAM_SET_DATA {
            param_value: 2000.0,
            target_system: 1,
            target_component: 1,
            param_id: "WPNAV_SPEED".into(),
            param_type: apm::MavParamType::MAV_PARAM_TYPE_REAL32,
        }));
        e.on_received(Port::Gcs, rx(GCS, &set));
        assert_eq!(
            e.vehicle.as_ref().unwrap().params().vehicle.max_speed_mps,
            20.0
        );
        for port in [Port::Gcs, Port::Autopilot] {
            let echo = param_values(&take(&mut e, port));
            assert_eq!(echo.len(), 1, "{port:?}");
            assert_eq!(echo[0].param_value, 2000.0);
        }
        // An unknown name: no answer.
        e.on_received(Port::Gcs, rx(GCS, &param_request_read("NO_SUCH", -1)));
        assert!(param_values(&take(&mut e, Port::Gcs)).is_empty());
    }

    #[test]
    fn px4_parameters_are_bytewise() {
        let mut e = quiet_engine(AutopilotKind::Px4);
        e.on_received(
            Port::Autopilot,
            rx(COMPANION, &param_request_read("MPC_XY_VEL_MAX", -1)),
        );
        let got = param_values(&take(&mut e, Port::Autopilot));
        assert_eq!(got[0].param_value, 10.0);
        let index = usize::from(got[0].param_index);
        assert_eq!(
            e.params.as_ref().unwrap().find("MPC_XY_VEL_MAX"),
            Some(index)
        );
        let set = Msg::Std(apm::MavMessage::PARAM_SET(apm::PARAM_SET_DATA {
            param_value: f32::from_bits(2),
            target_system: 1,
            target_component: 1,
            param_id: "NAV_DLL_ACT".into(),
            param_type: apm::MavParamType::MAV_PARAM_TYPE_INT32,
        }));
        e.on_received(Port::Gcs, rx(GCS, &set));
        let echo = param_values(&take(&mut e, Port::Gcs));
        assert_eq!(echo[0].param_value.to_bits(), 2);
        assert_eq!(echo[0].param_type, apm::MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(
            e.vehicle.as_ref().unwrap().params().link_loss_action,
            super::super::config::LinkLossAction::Rtl
        );
    }

    fn find<'a, T>(out: &'a [(u8, Msg)], f: impl Fn(&'a Msg) -> Option<T>) -> Vec<(u8, T)> {
        out.iter()
            .filter_map(|(c, m)| f(m).map(|x| (*c, x)))
            .collect()
    }

    #[test]
    fn readiness_on_the_wire_follows_the_ekf() {
        use apm::MavMessage as M;
        let mut e = engine(AutopilotKind::ArduPilot);
        e.advance(10_000_000);
        let out = take(&mut e, Port::Autopilot);
        let sys = find(&out, |m| match m {
            Msg::Std(M::SYS_STATUS(d)) => Some(d.clone()),
            _ => None,
        });
        assert!((10..=12).contains(&sys.len()), "1 Hz: {}", sys.len());
        let prearm = apm::MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
        let gps = apm::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS;
        let last = &sys.last().unwrap().1;
        assert!(last.onboard_control_sensors_present.contains(prearm | gps));
        assert!(
            !last.onboard_control_sensors_health.contains(prearm),
            "EKF not ready"
        );
        assert!(
            last.onboard_control_sensors_health.contains(gps),
            "GPS fix from 5 s"
        );
        assert!(!sys[0].1.onboard_control_sensors_health.contains(gps));
        let ekf = find(&out, |m| match m {
            Msg::Std(M::EKF_STATUS_REPORT(d)) => Some(d.flags),
            _ => None,
        });
        let abs =
            apm::EkfStatusFlags::EKF_POS_HORIZ_ABS | apm::EkfStatusFlags::EKF_PRED_POS_HORIZ_ABS;
        assert!(ekf.iter().all(|(_, f)| !f.intersects(abs)));
        let home = find(&out, |m| {
            matches!(m, Msg::Std(M::HOME_POSITION(_))).then_some(())
        });
        assert!(home.is_empty(), "no home before the EKF is ready");
        let landed = find(&out, |m| match m {
            Msg::Std(M::EXTENDED_SYS_STATE(d)) => Some((d.vtol_state, d.landed_state)),
            _ => None,
        });
        assert_eq!(
            landed.last().unwrap().1,
            (
                apm::MavVtolState::MAV_VTOL_STATE_MC,
                apm::MavLandedState::MAV_LANDED_STATE_ON_GROUND
            )
        );
        let gps_raw = find(&out, |m| match m {
            Msg::Std(M::GPS_RAW_INT(d)) => Some((d.fix_type, d.satellites_visible)),
            _ => None,
        });
        assert_eq!(
            gps_raw.last().unwrap().1,
            (apm::GpsFixType::GPS_FIX_TYPE_3D_FIX, 10)
        );
        // At 40 s: pre-arm healthy, absolute position, home announced once on every link.
        e.advance(40_020_000);
        let out = take(&mut e, Port::Autopilot);
        let homes = find(&out, |m| match m {
            Msg::Std(M::HOME_POSITION(d)) => Some(d.latitude),
            _ => None,
        });
        assert!(!homes.is_empty());
        assert_eq!(homes[0].1, (45.4064f64 * 1e7).round() as i32);
        let sys = find(&out, |m| match m {
            Msg::Std(M::SYS_STATUS(d)) => Some(d.onboard_control_sensors_health),
            _ => None,
        });
        assert!(sys.last().unwrap().1.contains(prearm));
        let ekf = find(&out, |m| match m {
            Msg::Std(M::EKF_STATUS_REPORT(d)) => Some(d.flags),
            _ => None,
        });
        assert_eq!(ekf.last().unwrap().1.bits(), 0x33f);
        let gcs_homes = find(&take(&mut e, Port::Gcs), |m| {
            matches!(m, Msg::Std(M::HOME_POSITION(_))).then_some(())
        });
        assert!(!gcs_homes.is_empty(), "home announced on the GCS link too");
    }

    #[test]
    fn autopilot_version_on_request_message_and_request_autopilot_capabilities() {
        use apm::MavProtocolCapability as C;
        for (autopilot, encoding) in [
            (
                AutopilotKind::ArduPilot,
                C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
            ),
            (
                AutopilotKind::Px4,
                C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
            ),
        ] {
            let mut e = quiet_engine(autopilot);
            let request = command_long(
                AP,
                apm::MavCmd::MAV_CMD_REQUEST_MESSAGE,
                [148.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
            #[allow(deprecated)]
            let capabilities = command_long(
                AP,
                apm::MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
            for cmd in [request, capabilities] {
                e.on_received(Port::Gcs, rx(GCS, &cmd));
                let out = take(&mut e, Port::Gcs);
                let acks = find(&out, |m| match m {
                    Msg::Std(apm::MavMessage::COMMAND_ACK(d)) => Some(d.result),
                    _ => None,
                });
                assert_eq!(acks, vec![(1, apm::MavResult::MAV_RESULT_ACCEPTED)]);
                let v = find(&out, |m| match m {
                    Msg::Std(apm::MavMessage::AUTOPILOT_VERSION(d)) => Some(d.clone()),
                    _ => None,
                });
                assert_eq!(v.len(), 1, "{autopilot:?}");
                let caps = v[0].1.capabilities;
                assert!(caps.contains(
                    C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
                        | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                        | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                        | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT
                        | encoding
                ));
                assert!(
                    !caps.contains(C::MAV_PROTOCOL_CAPABILITY_FTP),
                    "no FTP served"
                );
                assert_ne!(v[0].1.uid, 0);
                let major = v[0].1.flight_sw_version >> 24;
                assert_eq!(
                    major,
                    if autopilot == AutopilotKind::Px4 {
                        1
                    } else {
                        4
                    }
                );
            }
            // Unknown ids: FAILED, as from both firmwares.
            let bogus = command_long(
                AP,
                apm::MavCmd::MAV_CMD_REQUEST_MESSAGE,
                [264.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
            e.on_received(Port::Gcs, rx(GCS, &bogus));
            let acks = find(&take(&mut e, Port::Gcs), |m| match m {
                Msg::Std(apm::MavMessage::COMMAND_ACK(d)) => Some(d.result),
                _ => None,
            });
            assert_eq!(acks, vec![(1, apm::MavResult::MAV_RESULT_FAILED)]);
        }
    }

    /// MAVSDK's `gimbal_device_message_matches` (gimbal_device_matching.cpp, the rule of the
    /// mavsdk 4.1.0 wheel): a device message with id 0 matches the manager that advertised the
    /// message's component; with id 1..6 it must come from the manager's component.
    fn mavsdk_matches(manager: u8, advertised: u8, device_comp: u8, device_id: u8) -> bool {
        if device_id == 0 {
            advertised == device_comp
        } else {
            manager == device_comp && advertised == device_id
        }
    }

    #[test]
    fn mavsdk_sees_exactly_one_gimbal_in_both_modes() {
        use apm::MavMessage as M;
        for autopilot in AutopilotKind::ALL {
            let mut e = engine(autopilot);
            e.advance(2_000_000);
            let out = take(&mut e, Port::Gcs);
            let managers = find(&out, |m| match m {
                Msg::Std(M::GIMBAL_MANAGER_INFORMATION(d)) => Some(d.gimbal_device_id),
                _ => None,
            });
            let statuses = find(&out, |m| match m {
                Msg::Std(M::GIMBAL_DEVICE_ATTITUDE_STATUS(d)) => Some(d.gimbal_device_id),
                _ => None,
            });
            let (manager, advertised) = managers[0];
            assert_eq!(manager, 1);
            let matched: HashSet<(u8, u8)> = statuses
                .iter()
                .filter(|(c, id)| mavsdk_matches(manager, advertised, *c, *id))
                .copied()
                .collect();
            assert_eq!(matched.len(), 1, "{autopilot:?}: {statuses:?}");
            match autopilot {
                AutopilotKind::ArduPilot => {
                    assert_eq!(advertised, 1);
                    assert_eq!(matched, HashSet::from([(1, 1)]), "the manager's copy");
                    assert!(statuses.contains(&(154, 0)), "the device keeps its own");
                }
                AutopilotKind::Px4 => {
                    assert_eq!(advertised, 154);
                    assert_eq!(matched, HashSet::from([(154, 0)]));
                }
            }
            // The companion's link carries only the device's own.
            let to_companion = take(&mut e, Port::Autopilot);
            let statuses = find(&to_companion, |m| match m {
                Msg::Std(M::GIMBAL_DEVICE_ATTITUDE_STATUS(d)) => Some(d.gimbal_device_id),
                _ => None,
            });
            assert!(!statuses.is_empty() && statuses.iter().all(|s| *s == (154, 0)));
        }
    }

    fn acks(out: &[(u8, Msg)]) -> Vec<apm::MavResult> {
        find(out, |m| match m {
            Msg::Std(apm::MavMessage::COMMAND_ACK(d)) => Some(d.result),
            _ => None,
        })
        .into_iter()
        .map(|(_, r)| r)
        .collect()
    }

    fn manager_primaries(out: &[(u8, Msg)]) -> Vec<(u8, u8)> {
        find(out, |m| match m {
            Msg::Std(apm::MavMessage::GIMBAL_MANAGER_STATUS(d)) => {
                Some((d.primary_control_sysid, d.primary_control_compid))
            }
            _ => None,
        })
        .into_iter()
        .map(|(_, p)| p)
        .collect()
    }

    #[test]
    fn px4_land_takes_the_gimbal_to_neutral_and_releases_it_to_nobody() {
        use apm::{MavCmd as C, MavResult as R};
        let mut e = engine(AutopilotKind::Px4);
        let take_control = [-2.0, -2.0, -1.0, -1.0, 0.0, 0.0, 0.0];
        let configure = command_long(AP, C::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, take_control);
        let pitch = command_long(
            AP,
            C::MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
            [-57.0, 20.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
        e.on_received(Port::Autopilot, rx(COMPANION, &configure));
        e.on_received(Port::Autopilot, rx(COMPANION, &pitch));
        e.advance(3_000_000);
        assert!((e.gimbal.pitch_rad() + 57f64.to_radians()).abs() < 1e-6);
        e.outbox.clear();
        let land = command_long(AP, C::MAV_CMD_NAV_LAND, [0.0; 7]);
        e.on_received(Port::Autopilot, rx(COMPANION, &land));
        e.advance(3_200_000);
        assert_eq!(
            e.primary,
            Some(COMPANION),
            "not yet: 250 ms after AUTO.LAND"
        );
        e.advance(3_300_000);
        let out = take(&mut e, Port::Autopilot);
        // The navigator acquires (1/1), sets neutral, releases (-3): nobody.
        let primaries = manager_primaries(&out);
        let at = primaries.iter().position(|p| *p == (1, 1)).expect("1/1");
        assert_eq!(primaries[at + 1], (0, 0), "{primaries:?}");
        assert_eq!(e.primary, None);
        e.advance(5_000_000);
        assert!(e.gimbal.pitch_rad().abs() < 1e-9, "ahead");
        assert!(e.gimbal.yaw_rel_rad().abs() < 1e-9);
        // Nobody in control: the companion's commands are refused until it configures again.
        e.outbox.clear();
        e.on_received(Port::Autopilot, rx(COMPANION, &pitch));
        assert_eq!(
            acks(&take(&mut e, Port::Autopilot)),
            vec![R::MAV_RESULT_DENIED]
        );
        assert!(e.drops.get(DROP_NOT_IN_CONTROL) >= 1);
        e.on_received(Port::Autopilot, rx(COMPANION, &configure));
        e.on_received(Port::Autopilot, rx(COMPANION, &pitch));
        assert_eq!(
            acks(&take(&mut e, Port::Autopilot)),
            vec![R::MAV_RESULT_ACCEPTED, R::MAV_RESULT_ACCEPTED]
        );
        e.advance(7_000_000);
        assert!((e.gimbal.pitch_rad() + 57f64.to_radians()).abs() < 1e-6);
    }

    #[test]
    fn ardupilot_land_leaves_the_gimbal_alone() {
        use apm::MavCmd as C;
        let mut e = engine(AutopilotKind::ArduPilot);
        let pitch = command_long(
            AP,
            C::MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
            [-57.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
        e.on_received(Port::Autopilot, rx(COMPANION, &pitch));
        let land = command_long(AP, C::MAV_CMD_NAV_LAND, [0.0; 7]);
        e.on_received(Port::Autopilot, rx(COMPANION, &land));
        e.advance(3_000_000);
        assert!((e.gimbal.pitch_rad() + 57f64.to_radians()).abs() < 1e-6);
    }

    #[test]
    fn external_mode_without_a_pose_fails_after_the_timeout() {
        // The default waits 120 s (a real ArduPilot's first pose comes ~42 s after boot); the
        // mechanism is the same at 5 s.
        assert_eq!(SitlConfig::default().external_pose_timeout_s, 120.0);
        let cfg = SitlConfig {
            autopilot: SitlAutopilot::External,
            external_pose_timeout_s: 5.0,
            ..SitlConfig::default()
        };
        let mut e = Engine::new(&cfg, [true, true, false], None);
        e.advance(4_980_000);
        assert!(e.failure().is_none() && !e.finished());
        e.advance(5_020_000);
        let why = e.failure().expect("failed at 5 s");
        assert!(
            why.contains("`-m gimbal`") && why.contains("`onboard`"),
            "{why}"
        );
        assert!(e.finished() && e.rows().is_empty());
        // With a pose in time there is no failure.
        let mut e = Engine::new(&cfg, [true, true, false], None);
        e.advance(1_000_000);
        let pos = Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(
            apm::LOCAL_POSITION_NED_DATA {
                time_boot_ms: 1000,
                x: 0.0,
                y: 0.0,
                z: -1.0,
                vx: 0.0,
                vy: 0.0,
                vz: 0.0,
            },
        ));
        e.on_received(Port::Autopilot, rx(AP, &pos));
        e.advance(20_000_000);
        assert!(e.failure().is_none() && !e.finished());
    }

    #[test]
    fn external_mode_places_the_world_at_the_real_vehicle() {
        let mut cfg = SitlConfig {
            autopilot: SitlAutopilot::External,
            ..SitlConfig::default()
        };
        cfg.vehicle.start_ne_m = [-20.0, 13.0];
        cfg.world.target_start_ne_m = [5.0, 5.0];
        let mut e = Engine::new(&cfg, [true, true, false], None);
        e.advance(0);
        // The real vehicle climbs at its own home, 30 m north and 20 m west of its origin.
        for (k, z) in [(1u64, -2.0f32), (2, -9.95)] {
            let pos = Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(
                apm::LOCAL_POSITION_NED_DATA {
                    time_boot_ms: k as u32 * 1000,
                    x: 30.0,
                    y: -20.0,
                    z,
                    vx: 0.0,
                    vy: 0.0,
                    vz: 0.0,
                },
            ));
            e.advance(k * 1_000_000);
            e.on_received(Port::Autopilot, rx(AP, &pos));
            e.advance(k * 1_000_000 + 20_000);
            if k == 1 {
                assert!(e.rows().is_empty(), "below the search altitude");
            }
        }
        let offset = e.world_offset_ne_m.expect("world started");
        assert_eq!(offset, Vector2::new(50.0, -33.0));
        let row = e.rows()[0];
        assert_eq!(
            row.uav_ned_m[..2],
            [30.0, -20.0],
            "truth follows the real vehicle"
        );
        // Frame 0 moved the target by one step of 0.2 m sd from (5, 5) + offset.
        let moved = Vector2::from(row.target_ne_m) - Vector2::new(55.0, -28.0);
        assert!(moved.norm() < 1.5, "{:?}", row.target_ne_m);
    }
}
