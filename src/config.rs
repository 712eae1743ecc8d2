//! Typed service configuration (TOML), with defaults and a validation pass that reports every
//! problem with its field path before any socket opens.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::controller::{ConstraintMode, ControllerConfig, ControllerKind, Gradient};
use crate::estimator::VisualMode;
use crate::models::{Camera, DetectionModel, Gaussian2, PathLoss};
use crate::planner::SearchConfig;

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
    /// Gradient controller.
    pub controller: ControllerSection,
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
/// `serial:PATH:BAUD`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinksSection {
    /// The autopilot's link. Default "udpin:127.0.0.1:14550".
    pub autopilot: String,
    /// The radio receiver and camera detector link; absent: they share the autopilot link.
    /// Default "udpin:127.0.0.1:14560" (ArduPilot drops radiovis ids, so they need their own).
    pub sensors: Option<String>,
    /// Optional GCS link that receives the service's status and estimates.
    pub gcs: Option<String>,
}

/// Which autopilot to expect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AutopilotChoice {
    /// Detect from HEARTBEAT.autopilot.
    Auto,
    /// ArduPilot Copter (GUIDED, custom_mode 4).
    Ardupilot,
    /// PX4 (OFFBOARD, custom_mode 6 << 16).
    Px4,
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
    /// Firmware: auto, ardupilot or px4. Default auto.
    pub kind: AutopilotChoice,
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

/// The filter's calibrated radio model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadioSection {
    /// `kappa_hat`, dBm at `d0_m`. Default -35.
    pub kappa_dbm: f64,
    /// `n_hat`. Default 2.
    pub exponent: f64,
    /// Reference distance, metres (> 0). Default 1.
    pub d0_m: f64,
    /// `sigma_hat`, dB (> 0). Default 3.5.
    pub sigma_db: f64,
    /// The target's beacon (RADIOVIS_RSSI `beacon_id`): RSSI of other beacons is counted
    /// (`other_beacon`) and ignored. Absent: the first beacon heard is the target's.
    pub beacon_id: Option<u32>,
}

/// Which visual likelihood to fuse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisualLikelihoodChoice {
    /// Detection probability only.
    Binary,
    /// Pixel Gaussian times detection probability (eq. likelihood_V).
    Pixel,
}

/// Which estimate the controller follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimateChoice {
    /// Highest-weight particle.
    Map,
    /// Weighted mean.
    Mean,
}

/// Particle filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSection {
    /// Particles (1..=10^7). Default 2000.
    pub particles: usize,
    /// Resample when `N_eff < threshold N` (0..=1). Default 0.5.
    pub resample_threshold: f64,
    /// Prior mean, north/east metres (local NED). Default [0, 0].
    pub prior_mean_m: [f64; 2],
    /// Prior covariance, m^2. Default 100^2 I.
    pub prior_cov_m2: [[f64; 2]; 2],
    /// Process model mean per frame, metres. Default [0, 0].
    pub process_mean_m: [f64; 2],
    /// Process model covariance per frame, m^2. Default [[10, 1], [1, 10]].
    pub process_cov_m2: [[f64; 2]; 2],
    /// Visual likelihood. Default binary.
    pub visual_likelihood: VisualLikelihoodChoice,
    /// Detector pixel noise for the pixel likelihood, pixels (> 0). Default 3.
    pub pixel_sigma_px: f64,
    /// Estimate fed to the controller. Default map.
    pub estimate: EstimateChoice,
}

/// Controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerSection {
    /// `search` (the search planner) or `gradient` (the paper's controller). Default search.
    pub kind: ControllerKind,
    /// The search planner's parameters.
    pub search: SearchConfig,
    /// normalized or raw. Default normalized.
    pub gradient: Gradient,
    /// `G_c`. Default 0.1.
    pub gain_position: f64,
    /// `G_psi`. Default 5e-4.
    pub gain_gimbal: f64,
    /// `tau_max`. Default 200.
    pub tau_max: u32,
    /// Pan/tilt box margin on theta. Default 1.5.
    pub pan_tilt_margin: f64,
    /// Diagonal margin on gamma_d. Default 1.2.
    pub diagonal_margin: f64,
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
            camera: Camera {
                width_px: 300.0,
                height_px: 300.0,
                pixel_pitch_m: 0.25e-3,
                focal_m: 0.05,
            },
            detection: DetectionModel {
                gamma: 1e-3,
                eps: 625.0,
            },
            radio: RadioSection::default(),
            filter: FilterSection::default(),
            controller: ControllerSection::default(),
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
            autopilot: "udpin:127.0.0.1:14550".into(),
            sensors: Some("udpin:127.0.0.1:14560".into()),
            gcs: None,
        }
    }
}

impl Default for AutopilotSection {
    fn default() -> Self {
        Self {
            kind: AutopilotChoice::Auto,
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

impl Default for RadioSection {
    fn default() -> Self {
        Self {
            kappa_dbm: -35.0,
            exponent: 2.0,
            d0_m: 1.0,
            sigma_db: 3.5,
            beacon_id: None,
        }
    }
}

impl Default for FilterSection {
    fn default() -> Self {
        Self {
            particles: 2000,
            resample_threshold: 0.5,
            prior_mean_m: [0.0, 0.0],
            prior_cov_m2: [[1e4, 0.0], [0.0, 1e4]],
            process_mean_m: [0.0, 0.0],
            process_cov_m2: [[10.0, 1.0], [1.0, 10.0]],
            visual_likelihood: VisualLikelihoodChoice::Pixel,
            pixel_sigma_px: 3.0,
            estimate: EstimateChoice::Map,
        }
    }
}

impl Default for ControllerSection {
    fn default() -> Self {
        Self {
            kind: ControllerKind::Search,
            search: SearchConfig::default(),
            gradient: Gradient::Normalized,
            gain_position: 0.1,
            gain_gimbal: 5e-4,
            tau_max: 200,
            pan_tilt_margin: 1.5,
            diagonal_margin: 1.2,
        }
    }
}

/// Every problem found in a configuration, each with its field path.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// Where the configuration came from.
    pub origin: String,
    /// One line per problem, each starting with the field path.
    pub problems: Vec<String>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "invalid configuration {}:", self.origin)?;
        for p in &self.problems {
            writeln!(f, "  - {p}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigError {}

/// The text of the configuration file `path`, with the path as the error's origin.
pub fn read_toml_file(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError {
        origin: path.display().to_string(),
        problems: vec![format!("cannot read the file: {e}")],
    })
}

/// `text` parsed as a `T` (unknown fields and wrong types are one problem line, from `toml`).
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    origin: &str,
) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError {
        origin: origin.to_string(),
        problems: vec![e.to_string().trim().replace('\n', " ")],
    })
}

impl Config {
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
        let mut p = Vec::new();
        let mut need = |ok: bool, msg: String| {
            if !ok {
                p.push(msg);
            }
        };
        let pos = |x: f64| x.is_finite() && x > 0.0;
        need(
            self.service.system_id >= 1,
            "service.system_id: must be 1..=255".into(),
        );
        need(
            pos(self.service.status_period_s),
            format!(
                "service.status_period_s = {}: must be > 0",
                self.service.status_period_s
            ),
        );
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.service.log_level) {
            need(
                false,
                format!("service.log_level = {:?}: {e}", self.service.log_level),
            );
        }
        for (name, ep) in [
            ("links.autopilot", Some(&self.links.autopilot)),
            ("links.sensors", self.links.sensors.as_ref()),
            ("links.gcs", self.links.gcs.as_ref()),
        ] {
            if let Some(ep) = ep {
                if let Err(e) = ep.parse::<crate::mavlink::link::Endpoint>() {
                    need(false, format!("{name} = {ep:?}: {e}"));
                }
            }
        }
        let a = &self.autopilot;
        need(
            a.system_id >= 1,
            "autopilot.system_id: must be 1..=255".into(),
        );
        need(
            pos(a.link_timeout_s),
            format!(
                "autopilot.link_timeout_s = {}: must be > 0",
                a.link_timeout_s
            ),
        );
        need(
            pos(a.command_timeout_s),
            format!(
                "autopilot.command_timeout_s = {}: must be > 0",
                a.command_timeout_s
            ),
        );
        need(
            a.command_attempts >= 1,
            "autopilot.command_attempts: must be >= 1".into(),
        );
        need(
            pos(a.stop_timeout_s),
            format!(
                "autopilot.stop_timeout_s = {}: must be > 0",
                a.stop_timeout_s
            ),
        );
        need(
            pos(a.ready_timeout_s),
            format!(
                "autopilot.ready_timeout_s = {}: must be > 0",
                a.ready_timeout_s
            ),
        );
        let s = &self.sensors;
        for (name, v) in [
            ("sensors.frame_period_s", s.frame_period_s),
            ("sensors.camera_timeout_s", s.camera_timeout_s),
            ("sensors.max_future_s", s.max_future_s),
            ("sensors.history_s", s.history_s),
            ("sensors.data_timeout_s", s.data_timeout_s),
        ] {
            need(pos(v), format!("{name} = {v}: must be > 0"));
        }
        need(
            s.tracking_latency_s.is_finite()
                && s.tracking_latency_s >= 0.0
                && s.tracking_latency_s < s.history_s,
            format!(
                "sensors.tracking_latency_s = {}: must be >= 0 and below sensors.history_s",
                s.tracking_latency_s
            ),
        );

        let m = &self.mission;
        need(
            pos(m.altitude_m),
            format!("mission.altitude_m = {}: must be > 0", m.altitude_m),
        );
        need(
            pos(m.altitude_tolerance_m)
                && (!pos(m.altitude_m) || m.altitude_tolerance_m < m.altitude_m),
            format!(
                "mission.altitude_tolerance_m = {}: must be > 0 and below mission.altitude_m",
                m.altitude_tolerance_m
            ),
        );
        if let Some(e) = m.energy_budget_m {
            need(
                pos(e),
                format!("mission.energy_budget_m = {e}: must be > 0 (omit it for no limit)"),
            );
        }
        for (name, r) in [
            ("mission.geofence_north_m", m.geofence_north_m),
            ("mission.geofence_east_m", m.geofence_east_m),
        ] {
            need(
                r.iter().all(|x| x.is_finite()) && r[0] < r[1],
                format!("{name} = {r:?}: need finite lo < hi"),
            );
        }
        need(
            m.setpoint_rate_hz.is_finite() && m.setpoint_rate_hz >= 2.0,
            format!(
                "mission.setpoint_rate_hz = {}: must be >= 2",
                m.setpoint_rate_hz
            ),
        );
        need(
            m.gimbal_rate_hz.is_finite() && m.gimbal_rate_hz >= 5.0,
            format!(
                "mission.gimbal_rate_hz = {}: must be >= 5",
                m.gimbal_rate_hz
            ),
        );
        need(
            pos(m.max_speed_mps),
            format!("mission.max_speed_mps = {}: must be > 0", m.max_speed_mps),
        );
        need(
            m.fence_margin_m.is_finite() && m.fence_margin_m >= 0.0,
            format!(
                "mission.fence_margin_m = {}: must be >= 0",
                m.fence_margin_m
            ),
        );
        need(
            m.plausible_speed_mps.is_finite() && m.plausible_speed_mps >= m.max_speed_mps,
            format!(
                "mission.plausible_speed_mps = {}: must be >= mission.max_speed_mps ({})",
                m.plausible_speed_mps, m.max_speed_mps
            ),
        );
        need(
            pos(m.max_gimbal_rate_rps),
            format!(
                "mission.max_gimbal_rate_rps = {}: must be > 0",
                m.max_gimbal_rate_rps
            ),
        );
        let c = &self.camera;
        for (name, v) in [
            ("camera.width_px", c.width_px),
            ("camera.height_px", c.height_px),
            ("camera.pixel_pitch_m", c.pixel_pitch_m),
            ("camera.focal_m", c.focal_m),
        ] {
            need(pos(v), format!("{name} = {v}: must be > 0"));
        }
        need(
            pos(self.detection.gamma),
            format!("detection.gamma = {}: must be > 0", self.detection.gamma),
        );
        need(
            pos(self.detection.eps),
            format!("detection.eps = {}: must be > 0", self.detection.eps),
        );
        let r = &self.radio;
        need(
            r.kappa_dbm.is_finite() && r.exponent.is_finite(),
            "radio.kappa_dbm/exponent: must be finite".into(),
        );
        need(pos(r.d0_m), format!("radio.d0_m = {}: must be > 0", r.d0_m));
        need(
            pos(r.sigma_db),
            format!("radio.sigma_db = {}: must be > 0", r.sigma_db),
        );
        let f = &self.filter;
        need(
            (1..=10_000_000).contains(&f.particles),
            format!("filter.particles = {}: must be 1..=10000000", f.particles),
        );
        need(
            (0.0..=1.0).contains(&f.resample_threshold),
            format!(
                "filter.resample_threshold = {}: must be in [0, 1]",
                f.resample_threshold
            ),
        );
        for (name, cov, mean) in [
            ("filter.prior", f.prior_cov_m2, f.prior_mean_m),
            ("filter.process", f.process_cov_m2, f.process_mean_m),
        ] {
            if let Err(e) = Gaussian2::from_rows(Vector2::from(mean), cov) {
                need(false, format!("{name}: {e}"));
            }
        }
        need(
            pos(f.pixel_sigma_px),
            format!("filter.pixel_sigma_px = {}: must be > 0", f.pixel_sigma_px),
        );
        let k = &self.controller;
        for (name, v) in [
            ("controller.gain_position", k.gain_position),
            ("controller.gain_gimbal", k.gain_gimbal),
            ("controller.pan_tilt_margin", k.pan_tilt_margin),
            ("controller.diagonal_margin", k.diagonal_margin),
        ] {
            need(
                v.is_finite() && v >= 0.0,
                format!("{name} = {v}: must be >= 0"),
            );
        }
        if let Err(e) = k.search.check() {
            need(false, format!("controller.{e}"));
        }
        need(
            k.tau_max <= 100_000,
            format!("controller.tau_max = {}: must be <= 100000", k.tau_max),
        );
        need(
            !self.signing.require_signed || self.signing.key_file.is_some(),
            "signing.require_signed: needs signing.key_file".into(),
        );
        if p.is_empty() {
            Ok(())
        } else {
            Err(ConfigError {
                origin: origin.to_string(),
                problems: p,
            })
        }
    }

    /// The controller configuration the service flies: projected constraints, with the
    /// per-frame displacement and gimbal step capped by the speed and rate limits.
    pub fn controller_config(&self) -> ControllerConfig {
        let k = &self.controller;
        ControllerConfig {
            kind: k.kind,
            search: k.search,
            gradient: k.gradient,
            gain_position: k.gain_position,
            gain_gimbal: k.gain_gimbal,
            tau_max: k.tau_max,
            constraints: ConstraintMode::Projection,
            pan_tilt_margin: k.pan_tilt_margin,
            diagonal_margin: k.diagonal_margin,
            max_step_m: Some(self.mission.max_speed_mps * self.sensors.frame_period_s),
            max_gimbal_step_rad: Some(
                self.mission.max_gimbal_rate_rps * self.sensors.frame_period_s,
            ),
        }
    }

    /// The filter's path loss.
    pub fn path_loss(&self) -> PathLoss {
        PathLoss {
            kappa_dbm: self.radio.kappa_dbm,
            exponent: self.radio.exponent,
            d0_m: self.radio.d0_m,
        }
    }

    /// The visual likelihood mode.
    pub fn visual_mode(&self) -> VisualMode {
        match self.filter.visual_likelihood {
            VisualLikelihoodChoice::Binary => VisualMode::Binary,
            VisualLikelihoodChoice::Pixel => VisualMode::Pixel {
                sigma_px: self.filter.pixel_sigma_px,
            },
        }
    }

    /// Prior and process model.
    pub fn filter_models(&self) -> (Gaussian2, Gaussian2) {
        let f = &self.filter;
        (
            Gaussian2::from_rows(Vector2::from(f.prior_mean_m), f.prior_cov_m2).expect("validated"),
            Gaussian2::from_rows(Vector2::from(f.process_mean_m), f.process_cov_m2)
                .expect("validated"),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            [links]
            autopilot = "udpx:1.2.3.4:5"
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
            "links.autopilot",
            "mission.altitude_m",
            "mission.setpoint_rate_hz",
            "filter.particles",
            "filter.process",
            "signing.require_signed",
        ] {
            assert!(all.contains(path), "{path} missing from\n{all}");
        }
        assert_eq!(err.problems.len(), 6, "{all}");
    }

    #[test]
    fn the_documented_defaults_are_the_defaults() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let cfg = Config::from_toml(&text, "config/default.toml").unwrap();
        assert_eq!(cfg.controller, Config::default().controller);
        assert_eq!(cfg.controller.kind, ControllerKind::Search);
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = Config::from_toml("[mission]\naltitude_ft = 30\n", "test").unwrap_err();
        assert!(err.to_string().contains("altitude_ft"), "{err}");
    }
}
