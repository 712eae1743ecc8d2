//! The SITL configuration (`config/sitl.toml`): links, identities, clock, vehicle and gimbal
//! limits, the hidden world (target, radio, camera, detector), battery and PX4 parameters.
//! Every field has a default; [`SitlConfig::validate`] reports every problem with its field
//! path before any socket opens.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use radiovis::config::{
    micros, parse_toml, read_toml_file, ConfigError, Problems, RadioSection, Validate,
};
use radiovis::mavlink::link::{Endpoint, EndpointError};
use radiovis::mavlink::AutopilotKind;
use radiovis::models::{Camera, DetectionModel, Gaussian2, RadioModel};
use serde::{Deserialize, Serialize};

/// ArduPilot's default arming delay, seconds (its EKF uses GPS about 40 s after boot at
/// speed-up 1, measured on ArduPilot Copter 4.7 SITL).
pub const ARDUPILOT_ARM_DELAY_S: f64 = 40.0;
/// PX4's default arming delay, seconds ("Resolve system health failures first" for a few
/// seconds after boot).
pub const PX4_ARM_DELAY_S: f64 = 5.0;

/// The beacon id the SITL's radio reports when `[radio] beacon_id` is absent.
pub const DEFAULT_BEACON_ID: u32 = 1;

/// Which autopilot the SITL plays: "ardupilot", "px4" or "external" in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SitlAutopilot {
    /// The SITL simulates an ArduPilot Copter-like or a PX4-like vehicle (its HEARTBEAT, modes,
    /// commands and parameters; [`super::vehicle`]).
    Simulated(AutopilotKind),
    /// No autopilot: a real one runs beside the SITL, which plays only the target, the radio,
    /// the camera and the gimbal device (Gimbal Protocol v2, component 154).
    External,
}

impl SitlAutopilot {
    /// The word for an external autopilot.
    const EXTERNAL: &'static str = "external";

    /// The name used in the file and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            SitlAutopilot::Simulated(kind) => kind.name(),
            SitlAutopilot::External => Self::EXTERNAL,
        }
    }

    /// The simulated autopilot's kind; `None` for an external one.
    pub fn simulated(self) -> Option<AutopilotKind> {
        match self {
            SitlAutopilot::Simulated(kind) => Some(kind),
            SitlAutopilot::External => None,
        }
    }
}

impl std::str::FromStr for SitlAutopilot {
    type Err = String;

    fn from_str(word: &str) -> Result<Self, String> {
        AutopilotKind::parse_or(word, Self::EXTERNAL)
            .map(|kind| kind.map_or(SitlAutopilot::External, SitlAutopilot::Simulated))
    }
}

impl Serialize for SitlAutopilot {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for SitlAutopilot {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// The whole SITL configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SitlConfig {
    /// ardupilot | px4 | external. Default ardupilot.
    pub autopilot: SitlAutopilot,
    /// Simulation time runs at real time times this factor (> 0, <= 1000). Default 1.
    pub speedup: f64,
    /// Master seed of the target, radio-noise and detector streams. Default 1.
    pub seed: u64,
    /// Stop after this much simulation time, seconds (> 0); absent: run until shutdown.
    pub max_sim_s: Option<f64>,
    /// Stop after this many camera frames (>= 1); absent: no limit.
    pub max_frames: Option<u32>,
    /// Stop after the first camera frame in which the target is detected. Default false.
    pub stop_on_detection: bool,
    /// Ground-truth CSV, one row per camera frame; absent: kept in memory only.
    pub truth_path: Option<PathBuf>,
    /// Rate of the vehicle and gimbal integration, Hz of simulation time (10..=1000).
    /// Default 50.
    pub physics_rate_hz: f64,
    /// Stream the default telemetry on the autopilot and GCS links before any
    /// SET_MESSAGE_INTERVAL (friendly to simple tools; a real ArduPilot starts at 0).
    /// Default true.
    pub stream_defaults: bool,
    /// MAVLink endpoints.
    pub links: LinksSection,
    /// MAVLink identities.
    pub ids: IdsSection,
    /// Home (local NED origin) for GLOBAL_POSITION_INT.
    pub home: HomeSection,
    /// Vehicle kinematics and arming.
    pub vehicle: VehicleSection,
    /// Gimbal device.
    pub gimbal: GimbalSection,
    /// The hidden target.
    pub world: WorldSection,
    /// The radio truth: the beacon's path loss and noise.
    pub radio: RadioSection,
    /// The receiver at the UAV.
    pub receiver: ReceiverSection,
    /// The camera's intrinsics (the service's `[camera]` table; `focal_m` is the true lens).
    pub camera: Camera,
    /// The detector behind the camera: frame period, pixel noise and what it sends.
    pub detector: DetectorSection,
    /// Detection probability `Upsilon` (truth).
    pub detection: DetectionModel,
    /// Battery model.
    pub battery: BatterySection,
    /// PX4-like failsafe parameters.
    pub px4: Px4Section,
    /// `autopilot = "external"`: no LOCAL_POSITION_NED from the real autopilot within this
    /// much simulation time after the start stops the episode with an error (the run fails
    /// rather than computing truth at the origin), seconds (> 0). Default 120: a real
    /// ArduPilot sends its first LOCAL_POSITION_NED only once its EKF has an origin, about
    /// 42 s after boot in SITL.
    pub external_pose_timeout_s: f64,
}

/// MAVLink endpoints: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`,
/// `serial:PATH:BAUD`, parsed when the file is read (a bad one is reported at its line); an
/// empty string disables an optional link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinksSection {
    /// The autopilot's link to the service (or, with `autopilot = "external"`, the link to the
    /// real autopilot). Default "udpout:127.0.0.1:14550": the SITL sends to the service's
    /// udpin, as MAVProxy would.
    pub autopilot_link: Endpoint,
    /// The radio and camera link to the service; empty: they share the autopilot link.
    /// Default "udpout:127.0.0.1:14560".
    #[serde(with = "endpoint_or_empty")]
    pub sensors_link: Option<Endpoint>,
    /// A ground-station link (pymavlink, MAVProxy connect to it); empty: none.
    /// Default "udpin:127.0.0.1:14551".
    #[serde(with = "endpoint_or_empty")]
    pub gcs_link: Option<Endpoint>,
}

/// MAVLink identities (they must match the service's `[autopilot]` and `[sensors]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdsSection {
    /// System id of the vehicle and all its components. Default 1.
    pub system_id: u8,
    /// Autopilot component. Default 1.
    pub autopilot_component_id: u8,
    /// Gimbal device component. Default 154 (MAV_COMP_ID_GIMBAL).
    pub gimbal_component_id: u8,
    /// Radio receiver component. Default 25 (MAV_COMP_ID_USER1).
    pub radio_component_id: u8,
    /// Camera detector component. Default 100 (MAV_COMP_ID_CAMERA).
    pub camera_component_id: u8,
}

/// Home: the local NED origin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HomeSection {
    /// Latitude, degrees. Default 45.4064 (Padova).
    pub lat_deg: f64,
    /// Longitude, degrees. Default 11.8768.
    pub lon_deg: f64,
    /// Altitude above mean sea level, metres. Default 12.
    pub alt_m: f64,
}

/// Vehicle kinematics (a point mass with speed and acceleration limits), boot and arming.
/// The defaults are an ArduPilot Copter's (4.7) as measured and as its parameters say.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleSection {
    /// Start position on the ground, north/east metres. Default [0, 0].
    pub start_ne_m: [f64; 2],
    /// Largest horizontal speed, m/s (> 0). Default 10 (ArduPilot WPNAV_SPEED 1000 cm/s; PX4
    /// reports it as MPC_XY_VEL_MAX).
    pub max_speed_mps: f64,
    /// Largest horizontal acceleration, m/s^2 (> 0). Default 2.5 (ArduPilot WPNAV_ACCEL
    /// 250 cm/s^2; PX4 reports it as MPC_ACC_HOR).
    pub max_accel_mps2: f64,
    /// Gain of the position loop, 1/s (> 0): the speed asked for is this times the distance to
    /// the target (within the speed limit and the braking distance), so a moving setpoint is
    /// trailed by 1/gain seconds. Default 0.77 (the 1.3 s lag measured on ArduPilot; its
    /// trajectory gain is 0.5 x PSC_JERK_XY / WPNAV_ACCEL = 1.0 /s, its position loop adds the
    /// rest). Setting WPNAV_ACCEL or PSC_JERK_XY over the parameter protocol scales it the same
    /// way.
    pub position_gain_per_s: f64,
    /// Largest climb rate, m/s (> 0). Default 2.5 (ArduPilot WPNAV_SPEED_UP 250 cm/s).
    pub climb_rate_mps: f64,
    /// Largest descent rate, m/s (> 0). Default 1.5 (ArduPilot WPNAV_SPEED_DN 150 cm/s).
    pub descent_rate_mps: f64,
    /// Final descent rate of LAND and RTL, m/s (> 0). Default 0.5 (ArduPilot LAND_SPEED).
    pub land_speed_mps: f64,
    /// RTL climbs to at least this altitude before returning, metres (>= 0). Default 15
    /// (ArduPilot RTL_ALT 1500 cm).
    pub rtl_altitude_m: f64,
    /// Largest yaw rate, rad/s (> 0). Default 1.57.
    pub max_yaw_rate_rps: f64,
    /// A take-off (NAV_TAKEOFF, or a PX4 OFFBOARD setpoint above the vehicle) first spools the
    /// motors up for this long on the ground, seconds (>= 0). Default 1 (ArduPilot: MOT_SPOOL_TIME
    /// 0.5 s, then the throttle ramps until the land detector sees the climb; PX4
    /// COM_SPOOLUP_TIME 1 s).
    pub takeoff_spool_s: f64,
    /// ArduPilot only: the autopilot finishes booting at this simulation time, seconds (>= 0):
    /// HEARTBEAT system_status is BOOT before, it says "ArduPilot Ready" and reads its flight
    /// mode switch, which puts it in STABILIZE (a mode set before is overwritten). Default 5.
    pub boot_mode_change_s: f64,
    /// GPS_RAW_INT reports a 3D fix (10 satellites) from this simulation time on, seconds
    /// (>= 0; never later than the arming delay). Default 5.
    pub gps_fix_s: f64,
    /// Arming is refused until the estimator uses GPS, seconds of simulation time (>= 0):
    /// ArduPilot "PreArm: Need Position Estimate" (MAV_RESULT_FAILED), PX4 "Arming denied:
    /// Resolve system health failures first" (MAV_RESULT_TEMPORARILY_REJECTED). Until then
    /// SYS_STATUS reports the pre-arm check unhealthy, EKF_STATUS_REPORT has no absolute
    /// position and no HOME_POSITION is sent. Absent: the firmware's, 40 (ArduPilot at
    /// speed-up 1) or 5 (PX4).
    pub arm_delay_s: Option<f64>,
    /// Armed on the ground with the motors at idle for this long disarms, seconds (>= 0;
    /// 0 = never). Default 10 (ArduPilot DISARM_DELAY, PX4 COM_DISARM_PRFLT).
    pub disarm_delay_s: f64,
}

/// Gimbal device: a roll-stabilised pitch/yaw gimbal with a rate limit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GimbalSection {
    /// Largest rate per axis, rad/s (> 0). Default 1 (the service's `max_gimbal_rate_rps`).
    pub max_rate_rps: f64,
    /// Lowest pitch, degrees (negative is down). Default -90.
    pub pitch_min_deg: f64,
    /// Highest pitch, degrees. Default 30.
    pub pitch_max_deg: f64,
    /// Yaw range relative to the vehicle, degrees; a full turn (-180..180) is continuous.
    /// Default -180.
    pub yaw_min_deg: f64,
    /// Default 180.
    pub yaw_max_deg: f64,
    /// Pitch at boot, degrees. Default -90 (nadir).
    pub initial_pitch_deg: f64,
}

/// The hidden target: `p_{t+1} = p_t + q`, `q ~ N(mu_q, Sigma_q)` per camera frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldSection {
    /// Target position before frame 0, north/east metres. Default [15, 15].
    pub target_start_ne_m: [f64; 2],
    /// Drift `mu_q` per camera frame, metres. Default [0, 0]: the service's filter assumes no
    /// drift (its `filter.process_mean_m`); the paper's worlds drift [1, 1].
    pub target_drift_m: [f64; 2],
    /// Step covariance `Sigma_q`, m^2. Default 0.2^2 I.
    pub target_step_cov_m2: [[f64; 2]; 2],
    /// Test index of the random streams: with `seed`, the SITL's target path, RSSI noise and
    /// detection draws are those of the Monte Carlo's world `(seed, test)`. Default 0.
    pub test: u64,
    /// Hold the world until the vehicle first climbs to this altitude above home (metres, must
    /// be positive): no camera frames, RSSI or target motion before, so frame 0 is taken at the
    /// search altitude as in the Monte Carlo. Absent: frames from simulation time 0. Default
    /// 10 (the service's search altitude, `mission.altitude_m`).
    pub start_altitude_m: Option<f64>,
}

/// The radio receiver at the UAV: when and how many RSSI samples it takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReceiverSection {
    /// RSSI every `T_RF` camera frames, frame 0 included (>= 1). Default 10.
    pub rf_period_frames: u32,
    /// Independent receivers (receiver_id 0..receivers) at the UAV (1..=8). Default 1.
    pub receivers: u8,
}

/// The simulated detector: one frame every `frame_period_s`, the target's pixel with Gaussian
/// noise when it is detected, sent as RADIOVIS_DETECTION or CAMERA_TRACKING_IMAGE_STATUS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorSection {
    /// Camera frame period, seconds of simulation time (> 0, at least one physics step).
    /// Default 0.5.
    pub frame_period_s: f64,
    /// Pixel noise on the detected (u, v), pixels (>= 0). Default 3.
    pub pixel_sigma_px: f64,
    /// class_id in RADIOVIS_DETECTION. Default 0.
    pub class_id: u16,
    /// What the camera sends per frame: `radiovis` (RADIOVIS_DETECTION) or `tracking-status`
    /// (CAMERA_TRACKING_IMAGE_STATUS, as a gimbal camera with onboard tracking: idle without
    /// the target, active with the tracked point). Default `radiovis`.
    pub output: radiovis::config::CameraSource,
}

/// Battery: the remaining charge drops linearly with time, faster when armed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BatterySection {
    /// Time from full to empty while armed, seconds of simulation time (> 0). Default 1200.
    pub armed_endurance_s: f64,
    /// Time from full to empty while disarmed, seconds (> 0). Default 36000.
    pub idle_endurance_s: f64,
    /// Pack voltage when full, volts. Default 16.8 (4S).
    pub full_voltage_v: f64,
    /// Pack voltage when empty, volts. Default 14.0.
    pub empty_voltage_v: f64,
    /// Current while armed, amperes. Default 15.
    pub armed_current_a: f64,
}

/// What a PX4-like vehicle does when it loses the data link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkLossAction {
    /// Nothing.
    None,
    /// AUTO.LOITER.
    Hold,
    /// AUTO.RTL.
    Rtl,
    /// AUTO.LAND.
    Land,
    /// Disarm at once (in the air too: the vehicle falls).
    Disarm,
}

/// What a PX4-like vehicle does when the OFFBOARD setpoint stream stops (COM_OF_LOSS_T).
///
/// PX4's own rule is COM_OBL_RC_ACT (default 0: Position mode); without RC, Position mode
/// cannot run and the RC-loss action NAV_RCL_ACT (default 2: Return) takes over, which is what
/// a PX4 SIH companion link shows (RTL, climbing to 30 m, about
/// 1 s after the stream stops).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OffboardLossAction {
    /// AUTO.RTL: climb to `px4.rtl_altitude_m`, fly home, land, disarm.
    Rtl,
    /// AUTO.LOITER: hold where it is.
    Hold,
    /// AUTO.LAND: land where it is, disarm.
    Land,
}

/// PX4-like parameters (also the setpoint-stream rule for OFFBOARD).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Px4Section {
    /// COM_OF_LOSS_T: armed in OFFBOARD without a setpoint for this long applies
    /// `offboard_loss_action`, seconds (> 0). Default 1.
    pub offboard_loss_timeout_s: f64,
    /// What OFFBOARD does when the setpoints stop: rtl | hold | land. Default rtl (what PX4
    /// SIH does without RC: COM_OBL_RC_ACT Position, then the RC-loss RTL). A companion that
    /// wants a hold switches to AUTO.LOITER itself (DO_SET_MODE 1, 4, 3) before it stops.
    pub offboard_loss_action: OffboardLossAction,
    /// RTL_RETURN_ALT: PX4's RTL climbs to at least this altitude above home before it
    /// returns, metres (>= 0); used instead of `vehicle.rtl_altitude_m` (ArduPilot's RTL_ALT)
    /// when `autopilot = "px4"`. Default 30 (measured on PX4 SIH).
    pub rtl_altitude_m: f64,
    /// OFFBOARD is accepted only if SET_POSITION_TARGET_LOCAL_NED arrived at this rate during
    /// the last second, Hz (> 0). Default 2.
    pub offboard_min_rate_hz: f64,
    /// COM_DL_LOSS_T: no HEARTBEAT from any peer for this long is a data-link loss,
    /// seconds (> 0). Default 10.
    pub link_loss_timeout_s: f64,
    /// NAV_DLL_ACT: none | hold | rtl | land | disarm. Default none.
    pub link_loss_action: LinkLossAction,
    /// MIS_TAKEOFF_ALT: NAV_TAKEOFF altitude when param7 is NaN, metres (> 0). Default 2.5.
    pub takeoff_altitude_m: f64,
}

impl Default for SitlConfig {
    fn default() -> Self {
        Self {
            autopilot: SitlAutopilot::Simulated(AutopilotKind::ArduPilot),
            speedup: 1.0,
            seed: 1,
            max_sim_s: None,
            max_frames: None,
            stop_on_detection: false,
            truth_path: None,
            physics_rate_hz: 50.0,
            stream_defaults: true,
            links: LinksSection::default(),
            ids: IdsSection::default(),
            home: HomeSection::default(),
            vehicle: VehicleSection::default(),
            gimbal: GimbalSection::default(),
            world: WorldSection::default(),
            radio: RadioSection {
                beacon_id: Some(DEFAULT_BEACON_ID),
                ..RadioSection::default()
            },
            receiver: ReceiverSection::default(),
            camera: Camera::default(),
            detector: DetectorSection::default(),
            detection: DetectionModel::PAPER,
            battery: BatterySection::default(),
            px4: Px4Section::default(),
            external_pose_timeout_s: 120.0,
        }
    }
}

/// An optional link as its endpoint text, `""` for none: [`parse_optional_endpoint`].
mod endpoint_or_empty {
    use radiovis::mavlink::link::Endpoint;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(e: &Option<Endpoint>, s: S) -> Result<S::Ok, S::Error> {
        match e {
            Some(e) => s.collect_str(e),
            None => s.serialize_str(""),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Endpoint>, D::Error> {
        super::parse_optional_endpoint(&String::deserialize(d)?).map_err(serde::de::Error::custom)
    }
}

/// An optional link's endpoint text: empty (or blank) is none, anything else must parse.
pub fn parse_optional_endpoint(spec: &str) -> Result<Option<Endpoint>, EndpointError> {
    match spec.trim() {
        "" => Ok(None),
        spec => spec.parse().map(Some),
    }
}

impl Default for LinksSection {
    fn default() -> Self {
        Self {
            autopilot_link: Endpoint::UdpOut(SocketAddr::from(([127, 0, 0, 1], 14550))),
            sensors_link: Some(Endpoint::UdpOut(SocketAddr::from(([127, 0, 0, 1], 14560)))),
            gcs_link: Some(Endpoint::UdpIn(SocketAddr::from(([127, 0, 0, 1], 14551)))),
        }
    }
}

impl Default for IdsSection {
    fn default() -> Self {
        Self {
            system_id: 1,
            autopilot_component_id: 1,
            gimbal_component_id: 154,
            radio_component_id: 25,
            camera_component_id: 100,
        }
    }
}

impl Default for HomeSection {
    fn default() -> Self {
        Self {
            lat_deg: 45.4064,
            lon_deg: 11.8768,
            alt_m: 12.0,
        }
    }
}

impl Default for VehicleSection {
    fn default() -> Self {
        Self {
            start_ne_m: [0.0, 0.0],
            max_speed_mps: 10.0,
            max_accel_mps2: 2.5,
            position_gain_per_s: 0.77,
            climb_rate_mps: 2.5,
            descent_rate_mps: 1.5,
            land_speed_mps: 0.5,
            rtl_altitude_m: 15.0,
            max_yaw_rate_rps: 1.57,
            takeoff_spool_s: 1.0,
            boot_mode_change_s: 5.0,
            gps_fix_s: 5.0,
            arm_delay_s: None,
            disarm_delay_s: 10.0,
        }
    }
}

impl Default for GimbalSection {
    fn default() -> Self {
        Self {
            max_rate_rps: 1.0,
            pitch_min_deg: -90.0,
            pitch_max_deg: 30.0,
            yaw_min_deg: -180.0,
            yaw_max_deg: 180.0,
            initial_pitch_deg: -90.0,
        }
    }
}

impl Default for WorldSection {
    fn default() -> Self {
        Self {
            target_start_ne_m: [15.0, 15.0],
            target_drift_m: [0.0, 0.0],
            target_step_cov_m2: [[0.04, 0.0], [0.0, 0.04]],
            test: 0,
            start_altitude_m: Some(10.0),
        }
    }
}

impl Default for ReceiverSection {
    fn default() -> Self {
        Self {
            rf_period_frames: 10,
            receivers: 1,
        }
    }
}

impl Default for DetectorSection {
    fn default() -> Self {
        Self {
            frame_period_s: 0.5,
            pixel_sigma_px: 3.0,
            class_id: 0,
            output: radiovis::config::CameraSource::Radiovis,
        }
    }
}

impl Default for BatterySection {
    fn default() -> Self {
        Self {
            armed_endurance_s: 1200.0,
            idle_endurance_s: 36000.0,
            full_voltage_v: 16.8,
            empty_voltage_v: 14.0,
            armed_current_a: 15.0,
        }
    }
}

impl Default for Px4Section {
    fn default() -> Self {
        Self {
            offboard_loss_timeout_s: 1.0,
            offboard_min_rate_hz: 2.0,
            link_loss_timeout_s: 10.0,
            link_loss_action: LinkLossAction::None,
            takeoff_altitude_m: 2.5,
            offboard_loss_action: OffboardLossAction::Rtl,
            rtl_altitude_m: 30.0,
        }
    }
}

/// Every problem found in a SITL configuration: the service's [`ConfigError`], one line per
/// problem with its field path.
pub type SitlConfigError = ConfigError;

impl SitlConfig {
    /// Read, parse and validate a TOML file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, SitlConfigError> {
        let path = path.as_ref();
        Self::from_toml(&read_toml_file(path)?, &path.display().to_string())
    }

    /// Parse and validate TOML text.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, SitlConfigError> {
        let cfg: Self = parse_toml(text, origin)?;
        cfg.validate_as(origin)?;
        Ok(cfg)
    }

    /// Check every field; report all problems at once.
    pub fn validate(&self) -> Result<(), SitlConfigError> {
        self.validate_as("(in memory)")
    }

    /// [`SitlConfig::validate`] naming where the configuration came from.
    pub fn validate_as(&self, origin: &str) -> Result<(), SitlConfigError> {
        let mut p = Problems::new();
        Validate::validate(self, &mut p);
        p.into_result(origin)
    }

    /// The arming delay of a simulated `kind`, seconds: `vehicle.arm_delay_s`, or the
    /// firmware's when absent (40 s for ArduPilot, whose EKF waits that long for GPS at
    /// speed-up 1; 5 s for PX4).
    pub fn arm_delay_s(&self, kind: AutopilotKind) -> f64 {
        self.vehicle.arm_delay_s.unwrap_or(match kind {
            AutopilotKind::ArduPilot => ARDUPILOT_ARM_DELAY_S,
            AutopilotKind::Px4 => PX4_ARM_DELAY_S,
        })
    }

    /// The beacon id the radio reports in RADIOVIS_RSSI.
    pub fn beacon_id(&self) -> u32 {
        self.radio.beacon_id.unwrap_or(DEFAULT_BEACON_ID)
    }

    /// The true radio model.
    pub fn radio_model(&self) -> RadioModel {
        self.radio.model()
    }

    /// The target's step distribution (validated).
    pub fn target_step(&self) -> Gaussian2 {
        Gaussian2::from_rows(
            Vector2::from(self.world.target_drift_m),
            self.world.target_step_cov_m2,
        )
        .expect("validated target step")
    }

    /// Simulation time of one physics step, microseconds (at least 1).
    pub fn physics_step_us(&self) -> u64 {
        micros(1.0 / self.physics_rate_hz).max(1)
    }

    /// Camera frame period, microseconds of simulation time (at least 1).
    pub fn frame_period_us(&self) -> u64 {
        micros(self.detector.frame_period_s).max(1)
    }
}

impl Validate for SitlConfig {
    fn validate(&self, p: &mut Problems) {
        p.require(
            self.speedup > 0.0 && self.speedup <= 1000.0,
            "speedup",
            self.speedup,
            "must be in (0, 1000]",
        );
        p.optional("max_sim_s", self.max_sim_s, Problems::positive);
        p.optional("max_frames", self.max_frames, |p, f, x| p.at_least(f, x, 1));
        p.in_range("physics_rate_hz", self.physics_rate_hz, 10.0..=1000.0);
        p.positive("external_pose_timeout_s", self.external_pose_timeout_s);
        p.section("ids", &self.ids);
        p.section("home", &self.home);
        p.section("vehicle", &self.vehicle);
        p.section("gimbal", &self.gimbal);
        p.section("world", &self.world);
        p.section("radio", &self.radio);
        p.section("receiver", &self.receiver);
        p.section("camera", &self.camera);
        p.section("detector", &self.detector);
        p.at("detector", |p| {
            let (period_s, step_s) = (self.detector.frame_period_s, 1.0 / self.physics_rate_hz);
            p.require(
                period_s.is_nan() || period_s <= 0.0 || period_s >= step_s - 1e-12,
                "frame_period_s",
                self.detector.frame_period_s,
                "must be at least one physics step (1 / physics_rate_hz)",
            );
        });
        p.section("detection", &self.detection);
        p.section("battery", &self.battery);
        p.section("px4", &self.px4);
    }
}

impl Validate for IdsSection {
    fn validate(&self, p: &mut Problems) {
        p.at_least("system_id", self.system_id, 1);
        let comps = [
            ("autopilot_component_id", self.autopilot_component_id),
            ("gimbal_component_id", self.gimbal_component_id),
            ("radio_component_id", self.radio_component_id),
            ("camera_component_id", self.camera_component_id),
        ];
        for (i, (name, c)) in comps.iter().enumerate() {
            p.at_least(name, *c, 1);
            for (other, d) in &comps[..i] {
                if c == d {
                    p.push(name, format_args!("{c}: the same as ids.{other}"));
                }
            }
        }
    }
}

impl Validate for HomeSection {
    fn validate(&self, p: &mut Problems) {
        p.require(
            self.lat_deg.abs() < 89.0,
            "lat_deg",
            self.lat_deg,
            "must be in (-89, 89)",
        );
        p.in_range("lon_deg", self.lon_deg, -180.0..=180.0);
        p.require(
            self.alt_m.abs() < 10_000.0,
            "alt_m",
            self.alt_m,
            "must be finite, |alt| < 10000",
        );
    }
}

impl Validate for VehicleSection {
    fn validate(&self, p: &mut Problems) {
        p.finite_vector("start_ne_m", self.start_ne_m);
        p.positive("max_speed_mps", self.max_speed_mps);
        p.positive("max_accel_mps2", self.max_accel_mps2);
        p.positive("climb_rate_mps", self.climb_rate_mps);
        p.positive("descent_rate_mps", self.descent_rate_mps);
        p.positive("land_speed_mps", self.land_speed_mps);
        p.positive("max_yaw_rate_rps", self.max_yaw_rate_rps);
        p.positive("position_gain_per_s", self.position_gain_per_s);
        p.non_negative("rtl_altitude_m", self.rtl_altitude_m);
        p.non_negative("disarm_delay_s", self.disarm_delay_s);
        p.non_negative("takeoff_spool_s", self.takeoff_spool_s);
        p.non_negative("boot_mode_change_s", self.boot_mode_change_s);
        p.non_negative("gps_fix_s", self.gps_fix_s);
        p.optional("arm_delay_s", self.arm_delay_s, Problems::non_negative);
    }
}

impl Validate for GimbalSection {
    fn validate(&self, p: &mut Problems) {
        p.positive("max_rate_rps", self.max_rate_rps);
        p.require(
            -90.0 <= self.pitch_min_deg
                && self.pitch_min_deg < self.pitch_max_deg
                && self.pitch_max_deg <= 90.0,
            "pitch_min_deg/pitch_max_deg",
            [self.pitch_min_deg, self.pitch_max_deg],
            "need -90 <= min < max <= 90",
        );
        p.require(
            -180.0 <= self.yaw_min_deg
                && self.yaw_min_deg <= 0.0
                && 0.0 <= self.yaw_max_deg
                && self.yaw_max_deg <= 180.0
                && self.yaw_min_deg < self.yaw_max_deg,
            "yaw_min_deg/yaw_max_deg",
            [self.yaw_min_deg, self.yaw_max_deg],
            "need -180 <= min <= 0 <= max <= 180, min < max",
        );
        p.require(
            (self.pitch_min_deg..=self.pitch_max_deg).contains(&self.initial_pitch_deg),
            "initial_pitch_deg",
            self.initial_pitch_deg,
            "must lie within the pitch limits",
        );
    }
}

impl Validate for WorldSection {
    fn validate(&self, p: &mut Problems) {
        p.finite_vector("target_start_ne_m", self.target_start_ne_m);
        p.optional(
            "start_altitude_m",
            self.start_altitude_m,
            Problems::positive,
        );
        p.gaussian(
            "target_drift_m/target_step_cov_m2",
            self.target_drift_m,
            self.target_step_cov_m2,
        );
    }
}

impl Validate for ReceiverSection {
    fn validate(&self, p: &mut Problems) {
        p.at_least("rf_period_frames", self.rf_period_frames, 1);
        p.in_range("receivers", self.receivers, 1..=8);
    }
}

impl Validate for DetectorSection {
    fn validate(&self, p: &mut Problems) {
        p.positive("frame_period_s", self.frame_period_s);
        p.non_negative("pixel_sigma_px", self.pixel_sigma_px);
    }
}

impl Validate for BatterySection {
    fn validate(&self, p: &mut Problems) {
        p.positive("armed_endurance_s", self.armed_endurance_s);
        p.positive("idle_endurance_s", self.idle_endurance_s);
        p.positive("full_voltage_v", self.full_voltage_v);
        p.require(
            self.empty_voltage_v >= 0.0 && self.empty_voltage_v < self.full_voltage_v,
            "empty_voltage_v",
            self.empty_voltage_v,
            "must be >= 0 and below full_voltage_v",
        );
        p.require(
            (0.0..327.0).contains(&self.armed_current_a),
            "armed_current_a",
            self.armed_current_a,
            "must be in [0, 327)",
        );
    }
}

impl Validate for Px4Section {
    fn validate(&self, p: &mut Problems) {
        p.positive("offboard_loss_timeout_s", self.offboard_loss_timeout_s);
        p.positive("offboard_min_rate_hz", self.offboard_min_rate_hz);
        p.positive("link_loss_timeout_s", self.link_loss_timeout_s);
        p.positive("takeoff_altitude_m", self.takeoff_altitude_m);
        p.non_negative("rtl_altitude_m", self.rtl_altitude_m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        SitlConfig::default().validate().unwrap();
        let text = toml::to_string(&SitlConfig::default()).unwrap();
        assert_eq!(
            SitlConfig::from_toml(&text, "round trip").unwrap(),
            SitlConfig::default()
        );
    }

    #[test]
    fn every_problem_is_listed_with_its_path() {
        let text = r#"
            speedup = 0
            [ids]
            radio_component_id = 154
            [gimbal]
            pitch_min_deg = 10
            pitch_max_deg = 0
            [world]
            target_step_cov_m2 = [[1.0, 3.0], [3.0, 1.0]]
            [receiver]
            rf_period_frames = 0
            [detector]
            frame_period_s = -1
        "#;
        let err = SitlConfig::from_toml(text, "test").unwrap_err();
        let all = err.to_string();
        for path in [
            "speedup",
            "ids.radio_component_id",
            "gimbal.pitch_min_deg",
            "gimbal.initial_pitch_deg",
            "world.target_drift_m",
            "receiver.rf_period_frames",
            "detector.frame_period_s",
        ] {
            assert!(all.contains(path), "{path} missing from\n{all}");
        }
        assert_eq!(err.problems.len(), 7, "{all}");
    }

    #[test]
    fn the_autopilot_is_ardupilot_px4_or_external() {
        for (word, autopilot) in [
            (
                "ardupilot",
                SitlAutopilot::Simulated(AutopilotKind::ArduPilot),
            ),
            ("px4", SitlAutopilot::Simulated(AutopilotKind::Px4)),
            ("external", SitlAutopilot::External),
        ] {
            let cfg = SitlConfig::from_toml(&format!("autopilot = \"{word}\"\n"), "t").unwrap();
            assert_eq!(cfg.autopilot, autopilot, "{word}");
            assert_eq!(autopilot.name(), word);
            assert_eq!(word.parse(), Ok(autopilot));
            let again = toml::to_string(&cfg).unwrap();
            assert!(
                again.contains(&format!("autopilot = \"{word}\"")),
                "{again}"
            );
        }
        let err = SitlConfig::from_toml("autopilot = \"auto\"\n", "t").unwrap_err();
        assert!(
            err.to_string()
                .contains("unknown autopilot `auto`, expected `external`, `ardupilot` or `px4`"),
            "{err}"
        );
    }

    #[test]
    fn links_are_endpoints_read_with_the_file_and_empty_disables_one() {
        let cfg = SitlConfig::from_toml(
            "[links]\nautopilot_link = \"tcpout:10.0.0.2:5760\"\ngcs_link = \" \"\n",
            "t",
        )
        .unwrap();
        assert_eq!(
            cfg.links.autopilot_link,
            Endpoint::TcpOut("10.0.0.2:5760".parse().unwrap())
        );
        assert_eq!(cfg.links.sensors_link, LinksSection::default().sensors_link);
        assert_eq!(cfg.links.gcs_link, None);
        let again = toml::to_string(&cfg).unwrap();
        assert!(again.contains("gcs_link = \"\""), "{again}");
        assert_eq!(SitlConfig::from_toml(&again, "again").unwrap(), cfg);
        // A bad endpoint is reported where it stands, before anything opens.
        let err = SitlConfig::from_toml("[links]\nsensors_link = \"udp:1.2.3.4:5\"\n", "t")
            .unwrap_err()
            .to_string();
        assert!(err.contains("line 2, column 16"), "{err}");
        assert!(err.contains("udp:1.2.3.4:5"), "{err}");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = SitlConfig::from_toml("[vehicle]\nmax_speed_kts = 3\n", "t").unwrap_err();
        assert!(err.to_string().contains("max_speed_kts"), "{err}");
    }
}
