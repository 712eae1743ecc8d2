//! Typed configuration (TOML). This module holds the service's file (`config/default.toml`);
//! [`sections`] the pure core's sections that the experiment and SITL files share with it;
//! [`problems`] the validation every file uses, which reports every problem with its field
//! path before any socket opens.

pub mod file;
pub mod problems;
pub mod sections;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use file::{parse_toml, read_toml_file};
pub use problems::{ConfigError, Problems, Validate};
pub use sections::{FilterSection, RadioSection};

use crate::controller::{ConstraintMode, ControllerConfig};
use crate::estimator::VisualMode;
use crate::mavlink::link::Endpoint;
use crate::mavlink::AutopilotKind;
use crate::models::{Camera, DetectionModel, Gaussian2, PathLoss};

/// The whole service configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Identity, logging and timing of the service itself.
    pub service: ServiceSection,
    /// MAVLink endpoints.
    pub links: LinksSection,
    /// The autopilot: who it is, how to talk to it, failsafes.
    pub autopilot: AutopilotSection,
    /// The radio, camera and gimbal components.
    pub sensors: SensorsSection,
    /// Search altitude, energy, geofence, output rates.
    pub mission: MissionSection,
    /// Camera intrinsics.
    pub camera: Camera,
    /// Detection probability `Upsilon`.
    pub detection: DetectionModel,
    /// The filter's calibrated radio model.
    pub radio: RadioSection,
    /// Particle filter.
    pub filter: FilterSection,
    /// The controller: the search planner or the gradient controller. The service always
    /// projects pan/tilt onto the feasible set (`constraints = "projection"`).
    pub controller: ControllerConfig,
    /// MAVLink 2 signing.
    pub signing: SigningSection,
}

/// Identity, logging and timing of the service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceSection {
    /// Our MAVLink system id (normally the vehicle's), 1..=255. Default 1.
    pub system_id: u8,
    /// Our component id. Default 191 (MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// Log filter (tracing `EnvFilter` syntax), e.g. "info" or "radiovis=debug". Default "info".
    pub log_level: String,
    /// Period of the status line (log + STATUSTEXT-free), seconds (> 0). Default 5.
    pub status_period_s: f64,
    /// Seed of the filter's random generator. Default 1.
    pub seed: u64,
    /// Send the MAP estimate as an ADSB_VEHICLE marker (callsign RVTARGET, 1 Hz) on the GCS
    /// link, for ground-station maps. Default true.
    pub gcs_target_marker: bool,
}

/// MAVLink endpoints: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`,
/// `serial:PATH:BAUD`, parsed when the file is read (a bad one is reported at its line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinksSection {
    /// The autopilot's link. Default "udpin:127.0.0.1:14550".
    pub autopilot: Endpoint,
    /// The radio receiver and camera detector link; absent: they share the autopilot link.
    /// Default "udpin:127.0.0.1:14560" (ArduPilot drops radiovis ids, so they need their own).
    pub sensors: Option<Endpoint>,
    /// Optional GCS link that receives the service's status and estimates.
    pub gcs: Option<Endpoint>,
}

/// `kind = "auto" | "ardupilot" | "px4"` as an `Option<AutopilotKind>`: "auto" (`None`)
/// detects the kind from HEARTBEAT.autopilot.
mod auto_kind {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    use crate::mavlink::AutopilotKind;

    const AUTO: &str = "auto";

    /// Writes the kind's name, or "auto".
    pub fn serialize<S: Serializer>(kind: &Option<AutopilotKind>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(kind.map_or(AUTO, AutopilotKind::name))
    }

    /// Reads a kind's name, or "auto" as `None`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<AutopilotKind>, D::Error> {
        AutopilotKind::parse_or(&String::deserialize(d)?, AUTO).map_err(D::Error::custom)
    }
}

/// What the camera sends as its detections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraSource {
    /// RADIOVIS_DETECTION, one per frame, stamped at exposure, on the sensors link.
    #[default]
    Radiovis,
    /// CAMERA_TRACKING_IMAGE_STATUS of a camera with onboard tracking (MAVLink camera
    /// protocol), on the sensors or the autopilot link, one per frame: idle is a frame without
    /// the target, active gives the tracked point or rectangle. It carries no time: a frame is
    /// taken as exposed `tracking_latency_s` before it arrived.
    TrackingStatus,
}

/// What to do when the energy budget is spent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnergyAction {
    /// Hold position (setpoint = where the vehicle is).
    Hold,
    /// Command return to launch.
    Rtl,
}

/// What the vehicle is left doing when the service stops while it commands it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopAction {
    /// Switch to the autopilot's hold mode (ArduPilot BRAKE, PX4 AUTO.LOITER), streaming hold
    /// setpoints until it reports the mode (PX4 would otherwise fail over from OFFBOARD).
    HoldMode,
    /// Only a hold setpoint: ArduPilot keeps holding it in GUIDED; PX4 leaves OFFBOARD after
    /// COM_OF_LOSS_T and applies its offboard-loss action (by default RTL).
    Setpoint,
}

/// The autopilot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotSection {
    /// Firmware: "ardupilot", "px4", or "auto" (`None`: detect from HEARTBEAT). Default auto.
    #[serde(with = "auto_kind")]
    pub kind: Option<AutopilotKind>,
    /// The autopilot's system id; telemetry and acks are accepted only from it. Default 1.
    pub system_id: u8,
    /// The autopilot's component id. Default 1.
    pub component_id: u8,
    /// Set the guided mode, arm and take off by ourselves. Default false.
    pub auto_start: bool,
    /// Link failsafe: no message from the autopilot for this long stops commanding, seconds
    /// (> 0). Default 2.
    pub link_timeout_s: f64,
    /// A command without COMMAND_ACK for this long is retried, seconds (> 0). Default 1.
    pub command_timeout_s: f64,
    /// Attempts per command before giving up (>= 1). Default 10.
    pub command_attempts: u32,
    /// Action when the energy budget is spent. Default hold.
    pub on_energy_exhausted: EnergyAction,
    /// Auto start waits this long for the autopilot to report itself ready (SYS_STATUS pre-arm
    /// checks passed, EKF_STATUS_REPORT with an absolute position) before it tries to arm
    /// anyway, seconds (> 0). Default 300.
    pub ready_timeout_s: f64,
    /// When the service stops (SIGTERM, Ctrl-C) while commanding: hold-mode or setpoint.
    /// Default hold-mode.
    pub on_stop: StopAction,
    /// How long a stop waits for the autopilot to report the hold mode, seconds (> 0).
    /// Default 3.
    pub stop_timeout_s: f64,
}

/// The sensor and gimbal components.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsSection {
    /// System id of the radio, camera and gimbal components. Default 1.
    pub system_id: u8,
    /// Radio receiver component id. Default 25 (MAV_COMP_ID_USER1).
    pub radio_component_id: u8,
    /// Camera detector component id. Default 100 (MAV_COMP_ID_CAMERA).
    pub camera_component_id: u8,
    /// Gimbal device component id. Default 154 (MAV_COMP_ID_GIMBAL).
    pub gimbal_component_id: u8,
    /// Expected camera frame period, seconds (> 0): the filter steps RF-only at this period
    /// when frames stop. Default 0.5.
    pub frame_period_s: f64,
    /// Camera failsafe: no frame for this long -> RF-only steps, seconds (> 0). Default 2.
    /// An RF-only step runs only when new RSSI arrived since the last step.
    pub camera_timeout_s: f64,
    /// Sensor failsafe: neither a camera frame nor an RSSI sample for this long -> hold
    /// position (no controller steps on a belief without new data), tell the GCS, resume when
    /// data returns; seconds (> 0). Default 10.
    pub data_timeout_s: f64,
    /// A sensor timestamp more than this far ahead of the sender's clock is dropped, seconds
    /// (> 0). Default 5.
    pub max_future_s: f64,
    /// How much gimbal attitude and vehicle position history is kept for projecting
    /// detections at their exposure time, seconds (> 0). Default 3.
    pub history_s: f64,
    /// What the camera sends: `radiovis` (RADIOVIS_DETECTION) or `tracking-status`
    /// (CAMERA_TRACKING_IMAGE_STATUS). Default `radiovis`.
    pub camera_source: CameraSource,
    /// With `camera_source = "tracking-status"`: time from exposure to the message's arrival,
    /// seconds (>= 0, below `history_s`). Default 0.
    pub tracking_latency_s: f64,
}

/// Mission geometry and outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MissionSection {
    /// Search altitude above the local origin, metres (> 0). Default 10.
    pub altitude_m: f64,
    /// The search (frame 0) starts once the vehicle is airborne and no more than this below
    /// the search altitude, metres (> 0, < altitude_m). Default 1.
    pub altitude_tolerance_m: f64,
    /// Energy budget as planar path length under control, metres (> 0); absent: no limit.
    pub energy_budget_m: Option<f64>,
    /// Geofence in the local NED frame: north range, metres. Default [-500, 500].
    pub geofence_north_m: [f64; 2],
    /// Geofence: east range, metres. Default [-500, 500].
    pub geofence_east_m: [f64; 2],
    /// SET_POSITION_TARGET_LOCAL_NED stream rate while engaged, Hz (>= 2). Default 4.
    pub setpoint_rate_hz: f64,
    /// GIMBAL_MANAGER_SET_ATTITUDE stream rate while engaged, Hz (>= 5). Default 10.
    pub gimbal_rate_hz: f64,
    /// Largest horizontal speed commanded, m/s (> 0): caps the per-frame displacement at
    /// speed x frame period. The autopilot's own limit (ArduPilot WPNAV_SPEED, PX4
    /// MPC_XY_VEL_MAX, read at connect) caps it further. Default 5.
    pub max_speed_mps: f64,
    /// Largest gimbal rate commanded, rad/s (> 0). Default 1.
    pub max_gimbal_rate_rps: f64,
    /// Reported positions further outside the geofence than this are implausible and dropped,
    /// metres (>= 0). Default 50.
    pub fence_margin_m: f64,
    /// The fastest the vehicle can really fly, m/s (>= max_speed_mps): reported velocities
    /// above it, and position jumps that would need more, are implausible and dropped (a jump
    /// reported consistently for 3 samples is believed: an EKF reset). Default 40.
    pub plausible_speed_mps: f64,
}

/// MAVLink 2 signing.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SigningSection {
    /// 32-byte key file (raw bytes or 64 hex characters); absent: no signing.
    pub key_file: Option<PathBuf>,
    /// Reject every unsigned or badly signed incoming frame. Needs `key_file`. Default false.
    pub require_signed: bool,
    /// Our signing link id. Default 0.
    pub link_id: u8,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            service: ServiceSection::default(),
            links: LinksSection::default(),
            autopilot: AutopilotSection::default(),
            sensors: SensorsSection::default(),
            mission: MissionSection::default(),
            camera: Camera::paper(0.05),
            detection: DetectionModel::PAPER,
            radio: RadioSection::default(),
            filter: FilterSection::default(),
            controller: ControllerConfig::default(),
            signing: SigningSection::default(),
        }
    }
}

impl Default for ServiceSection {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 191,
            log_level: "info".into(),
            status_period_s: 5.0,
            seed: 1,
            gcs_target_marker: true,
        }
    }
}

impl Default for LinksSection {
    fn default() -> Self {
        Self {
            autopilot: Endpoint::UdpIn(SocketAddr::from(([127, 0, 0, 1], 14550))),
            sensors: Some(Endpoint::UdpIn(SocketAddr::from(([127, 0, 0, 1], 14560)))),
            gcs: None,
        }
    }
}

impl Default for AutopilotSection {
    fn default() -> Self {
        Self {
            kind: None,
            system_id: 1,
            component_id: 1,
            auto_start: false,
            link_timeout_s: 2.0,
            command_timeout_s: 1.0,
            command_attempts: 10,
            on_energy_exhausted: EnergyAction::Hold,
            ready_timeout_s: 300.0,
            on_stop: StopAction::HoldMode,
            stop_timeout_s: 3.0,
        }
    }
}

impl Default for SensorsSection {
    fn default() -> Self {
        Self {
            system_id: 1,
            radio_component_id: 25,
            camera_component_id: 100,
            gimbal_component_id: 154,
            frame_period_s: 0.5,
            camera_timeout_s: 2.0,
            data_timeout_s: 10.0,
            max_future_s: 5.0,
            history_s: 3.0,
            camera_source: CameraSource::Radiovis,
            tracking_latency_s: 0.0,
        }
    }
}

impl Default for MissionSection {
    fn default() -> Self {
        Self {
            altitude_m: 10.0,
            altitude_tolerance_m: 1.0,
            energy_budget_m: None,
            geofence_north_m: [-500.0, 500.0],
            geofence_east_m: [-500.0, 500.0],
            setpoint_rate_hz: 4.0,
            gimbal_rate_hz: 10.0,
            max_speed_mps: 5.0,
            max_gimbal_rate_rps: 1.0,
            fence_margin_m: 50.0,
            plausible_speed_mps: 40.0,
        }
    }
}

/// The service's durations and rates as service-time microseconds, converted once from the
/// (validated) configuration by [`Config::periods`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Periods {
    /// Setpoint stream period (`1 / mission.setpoint_rate_hz`).
    pub setpoint_us: u64,
    /// Gimbal stream period (`1 / mission.gimbal_rate_hz`).
    pub gimbal_us: u64,
    /// Expected camera frame period (`sensors.frame_period_s`).
    pub frame_us: u64,
    /// Camera failsafe (`sensors.camera_timeout_s`).
    pub camera_timeout_us: u64,
    /// Sensor failsafe (`sensors.data_timeout_s`).
    pub data_timeout_us: u64,
    /// Command retry (`autopilot.command_timeout_s`).
    pub command_timeout_us: u64,
    /// Status line period (`service.status_period_s`).
    pub status_us: u64,
    /// Exposure to arrival of a tracking camera's message (`sensors.tracking_latency_s`).
    pub tracking_latency_us: u64,
    /// Attitude and position history kept for projecting at exposure (`sensors.history_s`).
    pub history_us: u64,
    /// Sensor stamps further ahead than this are dropped (`sensors.max_future_s`).
    pub max_future_us: u64,
    /// Autopilot link failsafe (`autopilot.link_timeout_s`).
    pub link_timeout_us: u64,
    /// Auto start's wait for the autopilot to be ready (`autopilot.ready_timeout_s`).
    pub ready_timeout_us: u64,
}

/// `seconds` as whole microseconds, rounded (negative and NaN give 0): the one conversion of
/// a configured duration.
pub fn micros(seconds: f64) -> u64 {
    (seconds * 1e6).round().max(0.0) as u64
}

impl Config {
    /// The durations and rates, in microseconds.
    pub fn periods(&self) -> Periods {
        Periods {
            setpoint_us: micros(1.0 / self.mission.setpoint_rate_hz),
            gimbal_us: micros(1.0 / self.mission.gimbal_rate_hz),
            frame_us: micros(self.sensors.frame_period_s),
            camera_timeout_us: micros(self.sensors.camera_timeout_s),
            data_timeout_us: micros(self.sensors.data_timeout_s),
            command_timeout_us: micros(self.autopilot.command_timeout_s),
            status_us: micros(self.service.status_period_s),
            tracking_latency_us: micros(self.sensors.tracking_latency_s),
            history_us: micros(self.sensors.history_s),
            max_future_us: micros(self.sensors.max_future_s),
            link_timeout_us: micros(self.autopilot.link_timeout_s),
            ready_timeout_us: micros(self.autopilot.ready_timeout_s),
        }
    }

    /// Read, parse and validate a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::from_toml(&read_toml_file(path)?, &path.display().to_string())
    }

    /// Parse and validate TOML text.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Self = parse_toml(text, origin)?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Check every field; report all problems at once.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let mut p = Problems::new();
        Validate::validate(self, &mut p);
        p.into_result(origin)
    }

    /// The controller configuration the service flies: projected constraints, with the
    /// per-frame displacement and gimbal step capped by the speed and rate limits (and by
    /// `controller.max_step_m` / `max_gimbal_step_rad` when they are smaller).
    pub fn controller_config(&self) -> ControllerConfig {
        let period_s = self.sensors.frame_period_s;
        let cap = |limit: f64, own: Option<f64>| Some(own.map_or(limit, |own| own.min(limit)));
        ControllerConfig {
            constraints: ConstraintMode::Projection,
            max_step_m: cap(
                self.mission.max_speed_mps * period_s,
                self.controller.max_step_m,
            ),
            max_gimbal_step_rad: cap(
                self.mission.max_gimbal_rate_rps * period_s,
                self.controller.max_gimbal_step_rad,
            ),
            ..self.controller
        }
    }

    /// The filter's path loss.
    pub fn path_loss(&self) -> PathLoss {
        self.radio.path_loss()
    }

    /// The visual mode.
    pub fn visual_mode(&self) -> VisualMode {
        self.filter.visual_mode()
    }

    /// Prior and process model.
    pub fn filter_models(&self) -> (Gaussian2, Gaussian2) {
        let f = &self.filter;
        (
            f.prior().expect("validated prior"),
            f.process().expect("validated process model"),
        )
    }
}

impl Validate for Config {
    fn validate(&self, p: &mut Problems) {
        p.section("service", &self.service);
        p.section("autopilot", &self.autopilot);
        p.section("sensors", &self.sensors);
        p.section("mission", &self.mission);
        p.section("camera", &self.camera);
        p.section("detection", &self.detection);
        p.section("radio", &self.radio);
        p.at("radio", |p| {
            let sigma = self.radio.sigma_db;
            p.require(
                sigma != 0.0,
                "sigma_db",
                sigma,
                "the filter needs sigma_db > 0",
            );
        });
        p.section("filter", &self.filter);
        p.section("controller", &self.controller);
        p.at("controller", |p| {
            p.require(
                self.controller.constraints == ConstraintMode::Projection,
                "constraints",
                self.controller.constraints,
                "the service flies projected constraints only (\"projection\")",
            );
        });
        p.section("signing", &self.signing);
    }
}

impl Validate for ServiceSection {
    fn validate(&self, p: &mut Problems) {
        p.at_least("system_id", self.system_id, 1);
        p.positive("status_period_s", self.status_period_s);
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.log_level) {
            p.push("log_level", format_args!("{:?}: {e}", self.log_level));
        }
    }
}

impl Validate for AutopilotSection {
    fn validate(&self, p: &mut Problems) {
        p.at_least("system_id", self.system_id, 1);
        p.positive("link_timeout_s", self.link_timeout_s);
        p.positive("command_timeout_s", self.command_timeout_s);
        p.at_least("command_attempts", self.command_attempts, 1);
        p.positive("stop_timeout_s", self.stop_timeout_s);
        p.positive("ready_timeout_s", self.ready_timeout_s);
    }
}

impl Validate for SensorsSection {
    fn validate(&self, p: &mut Problems) {
        p.positive("frame_period_s", self.frame_period_s);
        p.positive("camera_timeout_s", self.camera_timeout_s);
        p.positive("max_future_s", self.max_future_s);
        p.positive("history_s", self.history_s);
        p.positive("data_timeout_s", self.data_timeout_s);
        p.require(
            self.tracking_latency_s.is_finite()
                && self.tracking_latency_s >= 0.0
                && self.tracking_latency_s < self.history_s,
            "tracking_latency_s",
            self.tracking_latency_s,
            "must be >= 0 and below sensors.history_s",
        );
    }
}

impl Validate for MissionSection {
    fn validate(&self, p: &mut Problems) {
        p.positive("altitude_m", self.altitude_m);
        p.require(
            // (Below an invalid altitude is not checked: that is the altitude's problem.)
            self.altitude_tolerance_m > 0.0
                && (self.altitude_m.is_nan()
                    || self.altitude_m <= 0.0
                    || self.altitude_tolerance_m < self.altitude_m),
            "altitude_tolerance_m",
            self.altitude_tolerance_m,
            "must be > 0 and below mission.altitude_m",
        );
        p.optional("energy_budget_m", self.energy_budget_m, Problems::positive);
        p.interval("geofence_north_m", self.geofence_north_m, true);
        p.interval("geofence_east_m", self.geofence_east_m, true);
        p.at_least("setpoint_rate_hz", self.setpoint_rate_hz, 2.0);
        p.at_least("gimbal_rate_hz", self.gimbal_rate_hz, 5.0);
        p.positive("max_speed_mps", self.max_speed_mps);
        p.non_negative("fence_margin_m", self.fence_margin_m);
        p.require(
            self.plausible_speed_mps >= self.max_speed_mps,
            "plausible_speed_mps",
            self.plausible_speed_mps,
            "must be >= mission.max_speed_mps",
        );
        p.positive("max_gimbal_rate_rps", self.max_gimbal_rate_rps);
    }
}

impl Validate for SigningSection {
    fn validate(&self, p: &mut Problems) {
        p.require(
            !self.require_signed || self.key_file.is_some(),
            "require_signed",
            self.require_signed,
            "needs signing.key_file",
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::ControllerKind;

    #[test]
    fn defaults_are_valid() {
        Config::default().validate("defaults").unwrap();
        let text = toml::to_string(&Config::default()).unwrap();
        assert_eq!(
            Config::from_toml(&text, "round trip").unwrap(),
            Config::default()
        );
    }

    #[test]
    fn every_problem_is_listed_with_its_path() {
        let text = r#"
            [mission]
            altitude_m = -3
            setpoint_rate_hz = 1
            [filter]
            particles = 0
            process_cov_m2 = [[1.0, 3.0], [3.0, 1.0]]
            [signing]
            require_signed = true
        "#;
        let err = Config::from_toml(text, "test").unwrap_err();
        let all = err.to_string();
        for path in [
            "mission.altitude_m",
            "mission.setpoint_rate_hz",
            "filter.particles",
            "filter.process",
            "signing.require_signed",
        ] {
            assert!(all.contains(path), "{path} missing from\n{all}");
        }
        assert_eq!(err.problems.len(), 5, "{all}");
    }

    #[test]
    fn endpoints_are_parsed_when_the_file_is_read() {
        let err = Config::from_toml("[links]\nautopilot = \"udpx:1.2.3.4:5\"\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("line 2, column 13"), "{err}");
        assert!(err.contains("unknown scheme `udpx`"), "{err}");
        let cfg = Config::from_toml("[links]\ngcs = \"udpout:10.0.0.2:14570\"\n", "t").unwrap();
        assert_eq!(
            cfg.links.gcs,
            Some(Endpoint::UdpOut("10.0.0.2:14570".parse().unwrap()))
        );
    }

    #[test]
    fn the_autopilot_kind_is_auto_ardupilot_or_px4() {
        for (word, kind) in [
            ("auto", None),
            ("ardupilot", Some(AutopilotKind::ArduPilot)),
            ("px4", Some(AutopilotKind::Px4)),
        ] {
            let text = format!("[autopilot]\nkind = \"{word}\"\n");
            let cfg = Config::from_toml(&text, "t").unwrap();
            assert_eq!(cfg.autopilot.kind, kind, "{word}");
            let again = toml::to_string(&cfg).unwrap();
            assert!(again.contains(&format!("kind = \"{word}\"")), "{again}");
        }
        let err = Config::from_toml("[autopilot]\nkind = \"apm\"\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("line 2"), "{err}");
        assert!(
            err.contains("unknown autopilot `apm`, expected `auto`, `ardupilot` or `px4`"),
            "{err}"
        );
    }

    #[test]
    fn the_documented_defaults_are_the_defaults() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let cfg = Config::from_toml(&text, "config/default.toml").unwrap();
        assert_eq!(cfg, Config::default());
        assert_eq!(cfg.controller.kind, ControllerKind::Search);
    }

    #[test]
    fn every_field_of_the_documented_defaults_is_explained() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let bare: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.starts_with('#') && !l.starts_with('[') && l.contains('='))
            .filter(|l| !l.contains('#'))
            .collect();
        assert!(bare.is_empty(), "fields without a comment: {bare:#?}");
    }

    #[test]
    fn seconds_convert_to_whole_microseconds() {
        assert_eq!(micros(0.25), 250_000);
        assert_eq!(micros(1.0 / 3.0), 333_333);
        assert_eq!(micros(0.000_000_9), 1, "rounded, not truncated");
        assert_eq!(micros(-1.0), 0);
        assert_eq!(micros(f64::NAN), 0);
        let p = Config::default().periods();
        assert_eq!(
            (p.setpoint_us, p.gimbal_us, p.frame_us),
            (250_000, 100_000, 500_000)
        );
        assert_eq!(p.history_us, 3_000_000);
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = Config::from_toml("[mission]\naltitude_ft = 30\n", "test").unwrap_err();
        assert!(err.to_string().contains("altitude_ft"), "{err}");
    }
}
