//! The SITL core: simulation time, the vehicle, the gimbal, the world, what arrives and what
//! is due to be sent. Synchronous and socket-free: the async loop in `mod.rs` feeds it frames
//! and the clock and sends its outbox.

use std::collections::{BTreeMap, HashSet};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use radiovis::mavlink::dialect::{apm, Msg};
use radiovis::mavlink::gimbal::yaw_in_earth_frame;
use radiovis::mavlink::link::Received;
use radiovis::mavlink::types::{DropReason, Event, Source};
use radiovis::mavlink::{decode, MavHeader};
use tracing::{debug, info, warn};

use super::config::{SitlAutopilot, SitlConfig};
use super::gimbal::{Gimbal, GimbalLimits, YawTarget};
use super::messages as m;
use super::truth::{Truth, TruthCsv, TruthRow};
use super::vehicle::{Firmware, Setpoint, Vehicle, VehicleParams};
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
const ID_ATTITUDE: u32 = 30;
const ID_LOCAL_POSITION_NED: u32 = 32;
const ID_GLOBAL_POSITION_INT: u32 = 33;
const ID_BATTERY_STATUS: u32 = 147;
const ID_GIMBAL_MANAGER_INFORMATION: u32 = 280;
const ID_GIMBAL_MANAGER_STATUS: u32 = 281;
const ID_GIMBAL_DEVICE_INFORMATION: u32 = 283;
const ID_GIMBAL_DEVICE_ATTITUDE_STATUS: u32 = 285;

/// Streams of the autopilot (and of the gimbal device, 285) with their default intervals, us.
const AUTOPILOT_STREAMS: [(u32, u64); 7] = [
    (ID_LOCAL_POSITION_NED, 100_000),
    (ID_ATTITUDE, 100_000),
    (ID_GLOBAL_POSITION_INT, 200_000),
    (ID_BATTERY_STATUS, 1_000_000),
    (ID_GIMBAL_MANAGER_INFORMATION, 1_000_000),
    (ID_GIMBAL_MANAGER_STATUS, 1_000_000),
    (ID_GIMBAL_DEVICE_ATTITUDE_STATUS, 100_000),
];
const GIMBAL_STATUS_DEFAULT_US: u64 = 100_000;
const HEARTBEAT_US: u64 = 1_000_000;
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
    /// Sender (sequence is the link's).
    pub header: MavHeader,
    /// The message.
    pub msg: Msg,
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    interval_us: u64,
    next_us: u64,
}

#[derive(Debug, Clone, Default)]
struct PortState {
    present: bool,
    streams: BTreeMap<u32, Stream>,
    next_heartbeat_us: u64,
}

#[derive(Debug, Clone, Default)]
struct ExternalPose {
    position_ned_m: Vector3<f64>,
    yaw_rad: f64,
    last_position_us: Option<u64>,
    last_attitude_us: Option<u64>,
    last_request_us: Option<u64>,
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
    home: (f64, f64, f64),
    beacon_id: u32,
    class_id: u16,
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
        let firmware = match cfg.autopilot {
            SitlAutopilot::Ardupilot => Some(Firmware::ArduPilot),
            SitlAutopilot::Px4 => Some(Firmware::Px4),
            SitlAutopilot::External => None,
        };
        let vehicle = firmware.map(|f| Vehicle::new(VehicleParams::from_config(cfg, f)));
        let limits = GimbalLimits::from_section(&cfg.gimbal);
        let gimbal = Gimbal::new(limits, cfg.gimbal.initial_pitch_deg.to_radians());
        let mut ports: [PortState; 3] = Default::default();
        for (p, on) in ports.iter_mut().zip(present) {
            p.present = on;
        }
        let internal = vehicle.is_some();
        for port in [Port::Autopilot, Port::Gcs] {
            let st = &mut ports[port as usize];
            if !st.present {
                continue;
            }
            if internal && cfg.stream_defaults {
                for (id, iv) in AUTOPILOT_STREAMS {
                    st.streams.insert(
                        id,
                        Stream {
                            interval_us: iv,
                            next_us: 0,
                        },
                    );
                }
            } else {
                // The mount is healthy only with attitude status at >= 1 Hz (DESIGN §7).
                st.streams.insert(
                    ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
                    Stream {
                        interval_us: GIMBAL_STATUS_DEFAULT_US,
                        next_us: 0,
                    },
                );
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
            home: (cfg.home.lat_deg, cfg.home.lon_deg, cfg.home.alt_m),
            beacon_id: cfg.radio.beacon_id,
            class_id: cfg.camera.class_id,
            battery_full_v: cfg.battery.full_voltage_v,
            battery_empty_v: cfg.battery.empty_voltage_v,
            battery_current_a: cfg.battery.armed_current_a,
            dt_us: cfg.physics_step_us(),
            frame_period_us: cfg.frame_period_us(),
            max_sim_us: cfg.max_sim_s.map(|s| (s * 1e6) as u64),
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
            truth: Truth::new(cfg),
            next_frame_us: cfg.world.start_altitude_m.is_none().then_some(0),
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
        }
    }

    /// Simulation time reached, microseconds.
    pub fn sim_time_us(&self) -> u64 {
        self.t_us
    }

    /// `max_sim_s` was reached.
    pub fn finished(&self) -> bool {
        self.finished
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
        if self.ports[port as usize].present {
            let header = self.header(component);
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
        // Streams.
        let dt_us = self.dt_us;
        for port in [Port::Autopilot, Port::Gcs] {
            let due: Vec<u32> = self.ports[port as usize]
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
            for id in due {
                if let Some((comp, msg)) = self.message(id) {
                    self.push(port, comp, msg);
                }
            }
        }
        // Camera frames (and RSSI every T_RF of them), once the world has started.
        if self.next_frame_us.is_none() {
            let (c, _) = self.vehicle_pose();
            if self
                .start_altitude_m
                .is_some_and(|a| -c.z >= a - START_ALTITUDE_TOLERANCE_M)
            {
                info!(
                    sim_time_s = t as f64 * 1e-6,
                    "world started at the search altitude"
                );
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

    fn heartbeats(&mut self, port: Port) {
        use apm::{MavAutopilot as A, MavState as S, MavType as T};
        let gimbal_hb = m::heartbeat(
            T::MAV_TYPE_GIMBAL,
            A::MAV_AUTOPILOT_INVALID,
            0,
            false,
            S::MAV_STATE_ACTIVE,
        );
        if matches!(port, Port::Autopilot | Port::Gcs) {
            if let Some(v) = &self.vehicle {
                let autopilot = match v.firmware() {
                    Firmware::ArduPilot => A::MAV_AUTOPILOT_ARDUPILOTMEGA,
                    Firmware::Px4 => A::MAV_AUTOPILOT_PX4,
                };
                let state = if v.armed() {
                    S::MAV_STATE_ACTIVE
                } else {
                    S::MAV_STATE_STANDBY
                };
                let hb = m::heartbeat(
                    T::MAV_TYPE_QUADROTOR,
                    autopilot,
                    v.custom_mode(),
                    v.armed(),
                    state,
                );
                self.push(port, self.ap_comp, hb);
            }
            self.push(port, self.gimbal_comp, gimbal_hb);
        }
        // The sensors' own link, and the GCS (as a router would forward them).
        if port == self.sensors_port || port == Port::Gcs {
            let radio = m::heartbeat(
                T::MAV_TYPE_GENERIC,
                A::MAV_AUTOPILOT_INVALID,
                0,
                false,
                S::MAV_STATE_ACTIVE,
            );
            let camera = m::heartbeat(
                T::MAV_TYPE_CAMERA,
                A::MAV_AUTOPILOT_INVALID,
                0,
                false,
                S::MAV_STATE_ACTIVE,
            );
            self.push(port, self.radio_comp, radio);
            self.push(port, self.camera_comp, camera);
        }
    }

    fn manager_device_id(&self) -> u8 {
        match self.vehicle.as_ref().map(Vehicle::firmware) {
            Some(Firmware::Px4) => self.gimbal_comp,
            _ => 1,
        }
    }

    /// The message `id` as its sender would send it now: (component, message).
    fn message(&self, id: u32) -> Option<(u8, Msg)> {
        let ms = self.time_boot_ms();
        let (_, vehicle_yaw) = self.vehicle_pose();
        let g = &self.gimbal;
        match id {
            ID_GIMBAL_DEVICE_ATTITUDE_STATUS => {
                // Earth frame beside our own autopilot; beside a real one, as ArduPilot expects
                // from a Gimbal v2 device: yaw relative to the vehicle.
                let earth = self.vehicle.is_some();
                let q = if earth {
                    g.q_earth(vehicle_yaw)
                } else {
                    g.q_vehicle()
                };
                let msg = m::gimbal_device_attitude_status(
                    ms,
                    &q,
                    earth,
                    g.yaw_locked(),
                    g.rates_rps(),
                    vehicle_yaw,
                );
                Some((self.gimbal_comp, msg))
            }
            ID_GIMBAL_DEVICE_INFORMATION => Some((
                self.gimbal_comp,
                m::gimbal_device_information(ms, g.limits()),
            )),
            _ => {
                let v = self.vehicle.as_ref()?;
                let msg = match id {
                    ID_HEARTBEAT => return None,
                    ID_LOCAL_POSITION_NED => {
                        m::local_position(ms, v.position_ned_m(), v.velocity_ned_mps())
                    }
                    ID_ATTITUDE => m::attitude(ms, v.attitude_rpy_rad(), v.yaw_rate_rps()),
                    ID_GLOBAL_POSITION_INT => m::global_position(
                        ms,
                        self.home,
                        v.position_ned_m(),
                        v.velocity_ned_mps(),
                        v.yaw_rad(),
                    ),
                    ID_BATTERY_STATUS => {
                        let pct = v.battery_pct();
                        let volts = self.battery_empty_v
                            + (self.battery_full_v - self.battery_empty_v) * pct / 100.0;
                        let amps = if v.armed() {
                            self.battery_current_a
                        } else {
                            0.2
                        };
                        m::battery(pct, volts, amps, self.consumed_mah)
                    }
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
                    _ => return None,
                };
                Some((self.ap_comp, msg))
            }
        }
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
        let msg = m::detection(
            at_us,
            f.row.frame_seq,
            f.detection,
            confidence,
            self.class_id,
        );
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
                self.on_frame(port, &f.header, &f.msg);
            }
        }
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
            M::COMMAND_LONG(d) => {
                let p = [
                    d.param1, d.param2, d.param3, d.param4, d.param5, d.param6, d.param7,
                ];
                self.command(
                    port,
                    sender,
                    d.command,
                    d.target_system,
                    d.target_component,
                    p,
                );
            }
            M::COMMAND_INT(d) => {
                let p = [
                    d.param1, d.param2, d.param3, d.param4, d.x as f32, d.y as f32, d.z,
                ];
                self.command(
                    port,
                    sender,
                    d.command,
                    d.target_system,
                    d.target_component,
                    p,
                );
            }
            #[allow(deprecated)] // pymavlink's set_mode() for ArduPilot still sends SET_MODE
            M::SET_MODE(d) => self.set_mode_message(port, d),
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
            Firmware::ArduPilot => (c, 0),
            Firmware::Px4 => ((c >> 16) & 0xff, c >> 24),
        };
        let out = v.set_mode(u32::from(d.base_mode.bits()), main, sub, t);
        info!(custom_mode = c, result = ?out.result, "SET_MODE");
        self.emit_texts();
    }

    fn addressed(&self, target_system: u8, target_component: u8, component: u8) -> bool {
        (target_system == 0 || target_system == self.sys)
            && (target_component == 0 || target_component == component)
    }

    fn ack(&mut self, port: Port, from: u8, cmd: apm::MavCmd, result: apm::MavResult, to: Source) {
        debug!(command = ?cmd, ?result, ?port, "COMMAND_ACK");
        self.push(port, from, m::command_ack(cmd, result, to));
    }

    fn command(
        &mut self,
        port: Port,
        sender: Source,
        cmd: apm::MavCmd,
        target_system: u8,
        target_component: u8,
        p: [f32; 7],
    ) {
        use apm::{MavCmd as C, MavResult as R};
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
                let allowed = match handler {
                    Handler::GimbalDevice => matches!(
                        id,
                        ID_GIMBAL_DEVICE_INFORMATION | ID_GIMBAL_DEVICE_ATTITUDE_STATUS
                    ),
                    Handler::Autopilot => true,
                };
                match self.message(id).filter(|_| allowed) {
                    Some((comp, msg)) => {
                        self.ack(port, from, cmd, R::MAV_RESULT_ACCEPTED, sender);
                        self.push(port, comp, msg);
                        return;
                    }
                    None => R::MAV_RESULT_UNSUPPORTED,
                }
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
                    info!(primary = ?self.primary, secondary = ?self.secondary, "gimbal manager control");
                    self.ack(port, from, cmd, R::MAV_RESULT_ACCEPTED, sender);
                    if let Some((comp, msg)) = self.message(ID_GIMBAL_MANAGER_STATUS) {
                        self.push(port, comp, msg);
                    }
                    return;
                }
            }
            (Handler::Autopilot, C::MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) => {
                if self.primary.is_some_and(|c| c != sender) {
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

    fn set_interval(
        &mut self,
        port: Port,
        handler: Handler,
        id: f32,
        interval: f32,
    ) -> apm::MavResult {
        use apm::MavResult as R;
        let id = id.round() as i64;
        let default_us = match handler {
            Handler::GimbalDevice => (id == i64::from(ID_GIMBAL_DEVICE_ATTITUDE_STATUS))
                .then_some(GIMBAL_STATUS_DEFAULT_US),
            Handler::Autopilot => AUTOPILOT_STREAMS
                .iter()
                .find(|(s, _)| i64::from(*s) == id)
                .map(|(_, iv)| *iv),
        };
        let Some(default_us) = default_us else {
            return R::MAV_RESULT_UNSUPPORTED;
        };
        let id = id as u32;
        let t = self.t_us;
        let streams = &mut self.ports[port as usize].streams;
        if interval < -0.5 {
            streams.remove(&id);
        } else {
            let interval_us = if interval < 0.5 {
                default_us
            } else {
                (interval.round() as u64).max(1)
            };
            streams.insert(
                id,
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
        if self.primary.is_some_and(|c| c != sender) {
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
