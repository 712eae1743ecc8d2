//! Typed events (what arrived) and commands (what to send): the pure boundary between MAVLink
//! frames and the service. `decode` maps frames to [`Event`]s, `encode` maps [`Command`]s to
//! frames; neither touches a socket.

use nalgebra::{UnitQuaternion, Vector3};

use super::apm::MavAutopilot;

/// Who sent a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Source {
    /// MAVLink system id.
    pub system: u8,
    /// MAVLink component id.
    pub component: u8,
}

impl Source {
    /// The sender `system`/`component`.
    pub const fn new(system: u8, component: u8) -> Self {
        Self { system, component }
    }
}

/// Autopilot firmware family: what HEARTBEAT.autopilot says, what the service is configured to
/// expect, what the SITL plays. Another or a generic autopilot is `None` where one may appear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AutopilotKind {
    /// ArduPilot Copter: MAV_AUTOPILOT_ARDUPILOTMEGA (3), GUIDED = custom mode 4.
    ArduPilot,
    /// PX4: MAV_AUTOPILOT_PX4 (12), OFFBOARD = main mode 6 in bits 16..24 of the custom mode.
    Px4,
}

impl AutopilotKind {
    /// Every kind.
    pub const ALL: [AutopilotKind; 2] = [AutopilotKind::ArduPilot, AutopilotKind::Px4];

    /// The kind's name in configuration files and on command lines: "ardupilot" or "px4".
    pub const fn name(self) -> &'static str {
        match self {
            AutopilotKind::ArduPilot => "ardupilot",
            AutopilotKind::Px4 => "px4",
        }
    }

    /// The kind a HEARTBEAT.autopilot names; `None` for another or a generic autopilot.
    pub fn from_mav(autopilot: MavAutopilot) -> Option<Self> {
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(AutopilotKind::ArduPilot),
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(AutopilotKind::Px4),
            _ => None,
        }
    }

    /// The HEARTBEAT.autopilot of this kind.
    pub const fn mav(self) -> MavAutopilot {
        match self {
            AutopilotKind::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            AutopilotKind::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
        }
    }

    /// The configuration word `word`: a kind's name, or `other` (`None`, e.g. "auto"); an
    /// error naming the accepted words otherwise.
    pub fn parse_or(word: &str, other: &str) -> Result<Option<AutopilotKind>, String> {
        if word == other {
            return Ok(None);
        }
        Self::ALL
            .into_iter()
            .find(|k| k.name() == word)
            .map(Some)
            .ok_or_else(|| {
                format!("unknown autopilot `{word}`, expected `{other}`, `ardupilot` or `px4`")
            })
    }
}

/// Where the vehicle is with respect to the ground (EXTENDED_SYS_STATE.landed_state).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandedState {
    /// MAV_LANDED_STATE_UNDEFINED: the autopilot does not know.
    Undefined,
    /// MAV_LANDED_STATE_ON_GROUND (ArduPilot: `land_complete`, including a take-off's motor
    /// spool-up before lift-off).
    OnGround,
    /// MAV_LANDED_STATE_IN_AIR.
    InAir,
    /// MAV_LANDED_STATE_TAKEOFF: airborne and climbing in a take-off.
    Takeoff,
    /// MAV_LANDED_STATE_LANDING.
    Landing,
}

/// A decoded, validated input.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// HEARTBEAT.
    Heartbeat {
        /// Sender.
        src: Source,
        /// Firmware family; `None` for another or a generic autopilot, and for a component that
        /// is no autopilot (MAV_AUTOPILOT_INVALID).
        autopilot: Option<AutopilotKind>,
        /// MAV_TYPE.
        mav_type: u8,
        /// Custom (firmware) mode: ArduPilot Copter GUIDED = 4; PX4 main mode in bits 16..24
        /// (OFFBOARD = 6 << 16).
        custom_mode: u32,
        /// MAV_MODE_FLAG_SAFETY_ARMED set.
        armed: bool,
        /// MAV_STATE.
        system_status: u8,
    },
    /// LOCAL_POSITION_NED.
    LocalPosition {
        /// Sender.
        src: Source,
        /// Autopilot boot time, ms.
        time_boot_ms: u32,
        /// Position in the local NED frame, metres.
        position_ned_m: Vector3<f64>,
        /// Velocity in NED, m/s.
        velocity_ned_mps: Vector3<f64>,
    },
    /// GLOBAL_POSITION_INT.
    GlobalPosition {
        /// Sender.
        src: Source,
        /// Autopilot boot time, ms.
        time_boot_ms: u32,
        /// Latitude, degrees.
        lat_deg: f64,
        /// Longitude, degrees.
        lon_deg: f64,
        /// Altitude above mean sea level, metres.
        alt_amsl_m: f64,
        /// Altitude above home, metres.
        relative_alt_m: f64,
    },
    /// ATTITUDE.
    Attitude {
        /// Sender.
        src: Source,
        /// Autopilot boot time, ms.
        time_boot_ms: u32,
        /// Roll, pitch, yaw, radians (yaw relative to north).
        rpy_rad: Vector3<f64>,
    },
    /// GIMBAL_DEVICE_ATTITUDE_STATUS.
    GimbalAttitude {
        /// Sender.
        src: Source,
        /// Gimbal boot time, ms.
        time_boot_ms: u32,
        /// Attitude of the gimbal body (x forward, y right, z down); in the earth (NED) frame
        /// if `earth_frame`, else relative to the vehicle (yaw relative to the vehicle heading).
        q: UnitQuaternion<f64>,
        /// The quaternion's yaw is relative to north (GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME;
        /// YAW_IN_VEHICLE_FRAME takes precedence; with neither, YAW_LOCK decides).
        earth_frame: bool,
    },
    /// GIMBAL_MANAGER_INFORMATION: the limits the manager enforces.
    GimbalLimits {
        /// Sender.
        src: Source,
        /// Pitch range, radians (negative is down).
        pitch_min_rad: f64,
        /// Pitch range, radians.
        pitch_max_rad: f64,
        /// Yaw range, radians.
        yaw_min_rad: f64,
        /// Yaw range, radians.
        yaw_max_rad: f64,
    },
    /// SYS_STATUS: what the autopilot says of its own readiness.
    SysStatus {
        /// Sender.
        src: Source,
        /// MAV_SYS_STATUS_PREARM_CHECK: `Some(true)` when the pre-arm checks pass, `None` when
        /// the autopilot does not report them (the bit is not in `present`).
        prearm_ok: Option<bool>,
    },
    /// EXTENDED_SYS_STATE.
    ExtendedState {
        /// Sender.
        src: Source,
        /// Landed state.
        landed: LandedState,
    },
    /// EKF_STATUS_REPORT (ArduPilot): whether the EKF has an absolute horizontal position
    /// (EKF_POS_HORIZ_ABS and EKF_PRED_POS_HORIZ_ABS set, GPS_GLITCHING and UNINITIALIZED clear).
    EkfStatus {
        /// Sender.
        src: Source,
        /// An absolute horizontal position is available now and predicted for arming.
        horizontal_position_ok: bool,
    },
    /// PARAM_VALUE.
    ParamValue {
        /// Sender.
        src: Source,
        /// Parameter name (at most 16 ASCII characters).
        name: String,
        /// The value as sent (a REAL32 parameter's value; integers depend on the encoding).
        value: f32,
        /// MAV_PARAM_TYPE.
        param_type: u8,
    },
    /// GIMBAL_MANAGER_STATUS: who controls the gimbal.
    GimbalManagerStatus {
        /// Sender.
        src: Source,
        /// Gimbal device id the status is for.
        gimbal_device_id: u8,
        /// Primary controller (system 0: nobody).
        primary: Source,
    },
    /// COMMAND_ACK.
    CommandAck {
        /// Sender.
        src: Source,
        /// MAV_CMD acknowledged.
        command: u16,
        /// MAV_RESULT.
        result: u8,
    },
    /// BATTERY_STATUS.
    Battery {
        /// Sender.
        src: Source,
        /// Remaining charge, percent (None if unknown, -1 on the wire).
        remaining_pct: Option<f64>,
    },
    /// RADIOVIS_RSSI.
    Rssi {
        /// Sender.
        src: Source,
        /// Sample time, us (sensor clock).
        time_usec: u64,
        /// RSSI, dBm, in [-150, 0].
        rssi_dbm: f64,
        /// Noise floor, dBm (None if NaN).
        noise_dbm: Option<f64>,
        /// Beacon id.
        beacon_id: u32,
        /// Receiver instance.
        receiver_id: u8,
    },
    /// RADIOVIS_DETECTION.
    Detection {
        /// Sender.
        src: Source,
        /// Exposure time, us (sensor clock).
        time_usec: u64,
        /// Frame sequence number.
        frame_seq: u32,
        /// Normalised image coordinates `(u, v)` in [0, 1] when detected.
        detection: Option<(f64, f64)>,
        /// Detector confidence in [0, 1].
        confidence: f64,
        /// Detector class.
        class_id: u16,
    },
    /// CAMERA_TRACKING_IMAGE_STATUS of a camera with onboard tracking, as a detection: it has
    /// no time stamp or frame number (the service stamps it on arrival).
    TrackingImage {
        /// Sender.
        src: Source,
        /// Normalised image coordinates `(u, v)` in [0, 1] of the tracked point (or of the
        /// tracked rectangle's centre) while tracking is active; `None` when idle (no target).
        detection: Option<(f64, f64)>,
    },
}

impl Event {
    /// The sender.
    pub fn source(&self) -> Source {
        match self {
            Event::Heartbeat { src, .. }
            | Event::LocalPosition { src, .. }
            | Event::GlobalPosition { src, .. }
            | Event::Attitude { src, .. }
            | Event::GimbalAttitude { src, .. }
            | Event::GimbalLimits { src, .. }
            | Event::SysStatus { src, .. }
            | Event::ExtendedState { src, .. }
            | Event::EkfStatus { src, .. }
            | Event::ParamValue { src, .. }
            | Event::GimbalManagerStatus { src, .. }
            | Event::CommandAck { src, .. }
            | Event::Battery { src, .. }
            | Event::Rssi { src, .. }
            | Event::Detection { src, .. }
            | Event::TrackingImage { src, .. } => *src,
        }
    }
}

/// Why an incoming frame was dropped. Counted per reason and logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DropReason {
    /// Bytes that are not a MAVLink frame, a bad CRC, or a payload that does not parse.
    Malformed,
    /// Unsigned or badly signed while signing is required.
    Unsigned,
    /// A field is NaN or infinite where a number is required.
    NotFinite,
    /// A field outside its range (RSSI outside [-150, 0] dBm, u/v outside [0, 1], ...).
    OutOfRange,
    /// From a system or component the configuration does not accept.
    UnknownSource,
    /// A timestamp equal to one already seen from that sender (duplicate).
    Duplicate,
    /// A timestamp older than the newest seen from that sender (reordered).
    Reordered,
    /// A timestamp too far ahead of the sender's clock (far future).
    FutureTimestamp,
    /// A message the service does not use.
    Unused,
    /// A known sender's message on a link whose role does not carry it (autopilot telemetry on
    /// the sensors link, RSSI on the GCS link, ...).
    WrongLink,
    /// A value no real vehicle or sensor produces: a position outside the geofence plus its
    /// margin, a speed or a jump faster than the vehicle flies, an attitude outside its range.
    Implausible,
    /// RSSI of a beacon other than the configured target's.
    OtherBeacon,
    /// The core's input queue was full: the event could not be taken.
    CoreBusy,
    /// From a network peer other than the one the link accepts (`udpin`: the first accepted
    /// peer, until the link times out; `udpout`: its target address).
    UnknownPeer,
    /// Over a link's per-datagram or per-peer rate limit.
    RateLimited,
}

impl DropReason {
    /// Every reason, for status lines.
    pub const ALL: [DropReason; 15] = [
        DropReason::Malformed,
        DropReason::Unsigned,
        DropReason::NotFinite,
        DropReason::OutOfRange,
        DropReason::UnknownSource,
        DropReason::Duplicate,
        DropReason::Reordered,
        DropReason::FutureTimestamp,
        DropReason::Unused,
        DropReason::WrongLink,
        DropReason::Implausible,
        DropReason::OtherBeacon,
        DropReason::CoreBusy,
        DropReason::UnknownPeer,
        DropReason::RateLimited,
    ];

    /// Short name for logs and status lines.
    pub fn name(self) -> &'static str {
        match self {
            DropReason::Malformed => "malformed",
            DropReason::Unsigned => "unsigned",
            DropReason::NotFinite => "not_finite",
            DropReason::OutOfRange => "out_of_range",
            DropReason::UnknownSource => "unknown_source",
            DropReason::Duplicate => "duplicate",
            DropReason::Reordered => "reordered",
            DropReason::FutureTimestamp => "future_timestamp",
            DropReason::Unused => "unused",
            DropReason::WrongLink => "wrong_link",
            DropReason::Implausible => "implausible",
            DropReason::OtherBeacon => "other_beacon",
            DropReason::CoreBusy => "core_busy",
            DropReason::UnknownPeer => "unknown_peer",
            DropReason::RateLimited => "rate_limited",
        }
    }
}

/// Everything the service sends.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID.
    Heartbeat {
        /// MAV_STATE (e.g. STANDBY = 3, ACTIVE = 4).
        system_status: u8,
    },
    /// SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, position-only type_mask (3576:
    /// ignore velocity, acceleration, yaw and yaw rate).
    PositionTarget {
        /// Service time, ms since start (time_boot_ms field).
        time_ms: u32,
        /// Target position in the autopilot's local NED frame, metres.
        position_ned_m: Vector3<f64>,
    },
    /// GIMBAL_MANAGER_SET_ATTITUDE with an earth-frame quaternion (flags YAW_LOCK) and NaN
    /// angular velocities.
    GimbalAttitude {
        /// Gimbal body attitude relative to NED (x forward, y right, z down).
        q: UnitQuaternion<f64>,
        /// Gimbal device id (0 = primary/all).
        gimbal_device_id: u8,
    },
    /// COMMAND_LONG MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: take primary control (sysid/compid =
    /// ours) or release it (-3 = remove control if in control; -1 = leave unchanged,
    /// -2 = set itself in control).
    GimbalConfigure {
        /// Take control if true, release it if false.
        take: bool,
        /// Our own system and component ids (who takes control).
        own: Source,
        /// Gimbal device id (0 = primary/all).
        gimbal_device_id: u8,
    },
    /// COMMAND_LONG MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and a custom mode
    /// (for PX4: main mode in param2, sub mode in param3, from `custom_mode`'s bytes).
    SetMode {
        /// Firmware family (decides how `custom_mode` is split).
        autopilot: AutopilotKind,
        /// Custom mode as in HEARTBEAT.
        custom_mode: u32,
    },
    /// COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM.
    Arm {
        /// Arm (true) or disarm.
        arm: bool,
    },
    /// COMMAND_LONG MAV_CMD_NAV_TAKEOFF to `altitude_m` (above home).
    Takeoff {
        /// Altitude, metres.
        altitude_m: f64,
    },
    /// COMMAND_LONG MAV_CMD_NAV_RETURN_TO_LAUNCH.
    ReturnToLaunch,
    /// COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL.
    SetMessageInterval {
        /// Message id.
        message_id: u32,
        /// Interval, us.
        interval_us: i32,
    },
    /// STATUSTEXT.
    StatusText {
        /// MAV_SEVERITY.
        severity: u8,
        /// Text (truncated to 50 bytes).
        text: String,
    },
    /// NAMED_VALUE_FLOAT.
    NamedValue {
        /// Service time, ms.
        time_ms: u32,
        /// Name (at most 10 characters).
        name: &'static str,
        /// Value.
        value: f32,
    },
    /// RADIOVIS_ESTIMATE.
    Estimate(EstimateReport),
    /// PARAM_REQUEST_READ by name (param_index -1).
    ParamRequestRead {
        /// Parameter name (at most 16 characters).
        name: &'static str,
    },
    /// ADSB_VEHICLE: the target estimate as a map marker that ground stations draw (MAVProxy's
    /// adsb module, QGroundControl's ADS-B traffic layer). Only on the GCS link: an autopilot
    /// with ADS-B avoidance would treat it as traffic.
    TargetMarker {
        /// ICAO address that identifies the marker.
        icao: u32,
        /// Latitude, degrees.
        lat_deg: f64,
        /// Longitude, degrees.
        lon_deg: f64,
        /// Altitude above mean sea level, metres.
        alt_amsl_m: f64,
        /// Callsign (at most 8 characters), e.g. "RVTARGET".
        callsign: &'static str,
    },
}

/// The content of RADIOVIS_ESTIMATE.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateReport {
    /// Exposure time of the frame this estimate follows, us (sensor clock).
    pub time_usec: u64,
    /// Weighted mean, north/east metres (local NED).
    pub mean_ne_m: [f32; 2],
    /// MAP particle, north/east metres.
    pub map_ne_m: [f32; 2],
    /// Covariance nn, ne, ee, m^2.
    pub cov_m2: [f32; 3],
    /// Effective sample size.
    pub n_eff: f32,
    /// Energy used (planar path flown under control), metres.
    pub energy_used_m: f32,
    /// Particles.
    pub particles: u32,
    /// frame_seq of the first detection, u32::MAX if none.
    pub first_detection_seq: u32,
    /// The target has been detected.
    pub detected: bool,
}
