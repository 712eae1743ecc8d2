//! Monte Carlo experiment configuration (TOML): the world, the truth and filter models, the
//! controller, and the rows to run as scenarios x strategies (`docs/experiments.md`).

use std::path::Path;

use radiovis::config::file::toml_error_at;
use radiovis::config::sections::validate_intrinsics;
use radiovis::config::{
    parse_toml, read_toml_file, ConfigError, FilterSection, Problems, Validate,
};
use radiovis::controller::ControllerConfig;
use radiovis::estimator::VisualMode;
pub use radiovis::estimator::{EstimateKind, VisualLikelihoodKind};
use radiovis::models::{Camera, DetectionModel, Mount, PathLoss, RadioModel};
use serde::{Deserialize, Serialize};

/// One experiment file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Label printed with the results.
    pub name: String,
    /// Master seed; each test's streams derive from `(seed, test, stream)`.
    pub seed: u64,
    /// Paired tests per row (>= 1).
    pub tests: usize,
    /// Frames per episode `T_W` (>= 1).
    pub frames: u32,
    /// Initial conditions and truth motion.
    pub world: WorldConfig,
    /// Radio truth and the filter's calibration error.
    pub radio: RadioConfig,
    /// Camera truth (the focal length is drawn per test).
    pub camera: CameraConfig,
    /// Detection probability `Upsilon`.
    pub detection: DetectionModel,
    /// Particle filter.
    pub filter: FilterSection,
    /// Gradient controller (strategies may zero its gains).
    pub controller: ControllerConfig,
    /// The scenarios, each with its list of strategies.
    #[serde(rename = "scenario")]
    pub scenarios: Vec<Scenario>,
    /// How `radiovis-sim sitl-batch` and `demo` fly these worlds end to end.
    #[serde(default)]
    pub e2e: E2eSection,
}

/// The vehicle and timing of end-to-end runs (SITL + service over UDP) of an experiment's
/// worlds. The Monte Carlo's UAV reaches its commanded pose within a frame (up to
/// `(tau_max + 1) G_c` = 20.1 m per frame in the paper's profile); the defaults let the
/// simulated vehicle and gimbal do the same, so only the wire, the timing and the autopilot
/// loop differ from the Monte Carlo.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct E2eSection {
    /// Camera frame period, seconds of simulation time (> 0). Default 3: the vehicle settles
    /// within ~0.1 m of a 20 m step (its position loop ends in a 0.5 s exponential tail).
    pub frame_period_s: f64,
    /// Vehicle horizontal speed limit, m/s (> 0); the service is given the same. Default 20.
    pub max_speed_mps: f64,
    /// Vehicle acceleration limit, m/s^2 (> 0). Default 40.
    pub max_accel_mps2: f64,
    /// Vehicle position-loop gain, 1/s (> 0; the SITL's `vehicle.position_gain_per_s`).
    /// Default 2: a 20 m step settles within ~0.1 m of a 3 s frame, like a tuned ArduPilot
    /// (its gain 0.5 x PSC_JERK_XY / WPNAV_ACCEL is 1.5 /s with PSC_JERK_XY 30 and WPNAV_ACCEL
    /// 1000, measured on ArduPilot Copter 4.7 SITL); the stock ArduPilot's 0.77 /s trails by 1.3 s.
    pub position_gain_per_s: f64,
    /// Gimbal rate limit per axis, rad/s (> 0); the service is given the same. Default 2.
    pub gimbal_rate_rps: f64,
    /// Take-off climb rate, m/s (> 0). Default 5.
    pub climb_rate_mps: f64,
    /// SITL physics rate, Hz of simulation time (10..=1000). Default 50.
    pub physics_rate_hz: f64,
}

impl Default for E2eSection {
    fn default() -> Self {
        Self {
            frame_period_s: 3.0,
            max_speed_mps: 20.0,
            max_accel_mps2: 40.0,
            position_gain_per_s: 2.0,
            gimbal_rate_rps: 2.0,
            climb_rate_mps: 5.0,
            physics_rate_hz: 50.0,
        }
    }
}

/// Initial conditions and the target's true motion.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// Flight altitude `h`, metres (> 0).
    pub altitude_m: f64,
    /// UAV start: uniform in `[lo, hi]^2`, metres NED (camera at nadir).
    pub uav_start_box_m: [f64; 2],
    /// Target start: uniform in `[lo, hi]^2`, metres NED.
    pub target_start_box_m: [f64; 2],
    /// Target drift `mu_q` per frame, metres (north, east).
    pub target_drift_m: [f64; 2],
    /// Target step covariance `Sigma_q`, m^2.
    pub target_step_cov_m2: [[f64; 2]; 2],
    /// Prior mean `mu_0`: uniform in `[lo, hi]^2` per test, metres (the prior's covariance
    /// is `filter.prior_cov_m2`).
    pub prior_mean_box_m: [f64; 2],
}

/// Radio truth, sampling period and calibration error.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadioConfig {
    /// True RSSI at `d0_m`, dBm.
    pub kappa_dbm: f64,
    /// True path-loss exponent `n`.
    pub exponent: f64,
    /// Reference distance, metres (> 0).
    pub d0_m: f64,
    /// True RSSI noise, dB (> 0).
    pub sigma_db: f64,
    /// RSSI every `period_frames` frames `T_RF`, frame 0 included (>= 1).
    pub period_frames: u32,
    /// The filter uses `kappa, n, sigma` plus independent `N(0, calibration_sigma^2)` errors,
    /// drawn per test (>= 0).
    pub calibration_sigma: f64,
}

impl RadioConfig {
    /// The true radio model.
    pub fn truth(&self) -> RadioModel {
        RadioModel {
            path_loss: PathLoss {
                kappa_dbm: self.kappa_dbm,
                exponent: self.exponent,
                d0_m: self.d0_m,
            },
            sigma_db: self.sigma_db,
        }
    }
}

/// Camera truth.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width, pixels.
    pub width_px: f64,
    /// Image height, pixels.
    pub height_px: f64,
    /// Pixel pitch, metres.
    pub pixel_pitch_m: f64,
    /// Focal length: uniform in `[lo, hi]` metres per test, fixed within it.
    pub focal_m_range: [f64; 2],
    /// Detector pixel noise (truth and `pixel` likelihood), pixels (> 0).
    pub pixel_sigma_px: f64,
    /// How the camera turns to a pan/tilt pose: `"pan-tilt"` (the paper's camera, default) or
    /// `"yaw-pitch"` (the roll-free gimbal the service commands and the SITL flies). Truth,
    /// filter and planner all use it.
    #[serde(default)]
    pub mount: Mount,
}

impl CameraConfig {
    /// The camera of a test whose focal length was drawn as `focal_m`.
    pub fn with_focal(&self, focal_m: f64) -> Camera {
        Camera {
            width_px: self.width_px,
            height_px: self.height_px,
            pixel_pitch_m: self.pixel_pitch_m,
            focal_m,
        }
    }
}

/// When an episode ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeEnd {
    /// After the frame of the first detection (the authors' episodes).
    #[default]
    Stop,
    /// Keep tracking until `T_W`.
    Continue,
}

/// One scenario: an energy budget, an episode end and the strategies to compare.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Label (e.g. `no-energy-limit`).
    pub name: String,
    /// Energy budget `E_tot`, metres; absent means no limit.
    #[serde(default)]
    pub energy_m: Option<f64>,
    /// Episode end.
    #[serde(default)]
    pub episode: EpisodeEnd,
    /// Overrides `filter.visual_likelihood`.
    #[serde(default)]
    pub visual_likelihood: Option<VisualLikelihoodKind>,
    /// Overrides `filter.estimate` (which estimate feeds the controller and is scored).
    #[serde(default)]
    pub estimate: Option<EstimateKind>,
    /// Strategy labels, e.g. `RF+V`, `RF+V:G_psi=0`, `RF+V:G_c=0`, `RF`, `V`, `2RF`.
    pub strategies: Vec<String>,
    /// The authors' success rates for this scenario, by strategy label (for the table).
    #[serde(default)]
    pub reference_success: std::collections::BTreeMap<String, f64>,
    /// The authors' out-of-energy rates, by strategy label.
    #[serde(default)]
    pub reference_out_of_energy: std::collections::BTreeMap<String, f64>,
}

/// What a strategy fuses and moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Strategy {
    /// Independent receivers at the UAV (0 when RF is not fused).
    pub receivers: usize,
    /// Fuse RSSI.
    pub fuse_rf: bool,
    /// Fuse camera frames (detections and misses).
    pub fuse_visual: bool,
    /// The platform moves (`G_c != 0`).
    pub move_platform: bool,
    /// The gimbal moves (`G_psi != 0`).
    pub move_gimbal: bool,
}

impl Strategy {
    /// Parse a label: `[k]RF`, `V`, `[k]RF+V`, optionally followed by `:G_c=0` and/or
    /// `:G_psi=0` (comma- or colon-separated).
    pub fn parse(label: &str) -> Result<Self, String> {
        let mut parts = label.split(':');
        let base = parts.next().unwrap_or_default().trim();
        let (count, rest) = match base.find(|c: char| !c.is_ascii_digit()) {
            Some(0) => (None, base),
            Some(i) => (Some(&base[..i]), &base[i..]),
            None => return Err(format!("strategy `{label}`: no modality")),
        };
        let receivers = match count {
            None => 1,
            Some(k) => k
                .parse::<usize>()
                .ok()
                .filter(|&k| (1..=16).contains(&k))
                .ok_or_else(|| format!("strategy `{label}`: receiver count must be 1..=16"))?,
        };
        let (fuse_rf, fuse_visual) = match rest {
            "RF" => (true, false),
            "V" => (false, true),
            "RF+V" => (true, true),
            _ => return Err(format!("strategy `{label}`: expected RF, V or RF+V")),
        };
        if !fuse_rf && count.is_some() {
            return Err(format!("strategy `{label}`: a receiver count needs RF"));
        }
        let mut s = Strategy {
            receivers: if fuse_rf { receivers } else { 0 },
            fuse_rf,
            fuse_visual,
            move_platform: true,
            move_gimbal: true,
        };
        for m in parts.flat_map(|p| p.split(',')) {
            match m.trim().replace(' ', "").as_str() {
                "G_c=0" => s.move_platform = false,
                "G_psi=0" => s.move_gimbal = false,
                other => return Err(format!("strategy `{label}`: unknown modifier `{other}`")),
            }
        }
        Ok(s)
    }
}

/// A validated row: a scenario and one of its strategies.
#[derive(Debug, Clone)]
pub struct Row {
    /// Scenario index into `ExperimentConfig::scenarios`.
    pub scenario: usize,
    /// Strategy label as written.
    pub label: String,
    /// Parsed strategy.
    pub strategy: Strategy,
}

impl ExperimentConfig {
    /// Read and validate a TOML file. A file may start from another with
    /// `extends = "other.toml"` (relative to its own directory): its tables are merged key by
    /// key over the base, and arrays (such as `[[scenario]]`) replace the base's.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let origin = path.display().to_string();
        let mut chain = Vec::new();
        let value = load_value(path, 0, &mut chain)?;
        let cfg: Self = value
            .try_into()
            .map_err(|e: toml::de::Error| locate_in_chain(&chain, &origin, &e))?;
        let mut p = Problems::new();
        Validate::validate(&cfg, &mut p);
        p.into_result(&origin)?;
        Ok(cfg)
    }

    /// Parse and validate TOML text.
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        let cfg: Self = radiovis::config::parse_toml(text, "(text)")?;
        ExperimentConfig::validate(&cfg)?;
        Ok(cfg)
    }

    /// Check every field; report all problems at once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut p = Problems::new();
        Validate::validate(self, &mut p);
        p.into_result(&self.name)
    }

    /// The rows in file order.
    pub fn rows(&self) -> Vec<Row> {
        self.scenarios
            .iter()
            .enumerate()
            .flat_map(|(i, s)| {
                s.strategies.iter().map(move |label| Row {
                    scenario: i,
                    label: label.clone(),
                    strategy: Strategy::parse(label).expect("validated"),
                })
            })
            .collect()
    }

    /// Most receivers any row uses.
    pub fn max_receivers(&self) -> usize {
        self.rows()
            .iter()
            .map(|r| r.strategy.receivers)
            .max()
            .unwrap_or(0)
    }

    /// The visual mode a scenario fuses with.
    pub fn visual_mode(&self, scenario: &Scenario) -> VisualMode {
        scenario
            .visual_likelihood
            .unwrap_or(self.filter.visual_likelihood)
            .mode(self.filter.pixel_sigma_px)
    }
}

impl Validate for ExperimentConfig {
    fn validate(&self, p: &mut Problems) {
        p.at_least("tests", self.tests, 1);
        p.at_least("frames", self.frames, 1);
        p.section("e2e", &self.e2e);
        p.section("world", &self.world);
        p.section("radio", &self.radio);
        p.section("camera", &self.camera);
        p.section("detection", &self.detection);
        p.section("filter", &self.filter);
        p.at("filter", |p| {
            p.require(
                self.filter.prior_mean_m == [0.0; 2],
                "prior_mean_m",
                self.filter.prior_mean_m,
                "experiments draw the prior mean per test from world.prior_mean_box_m",
            );
        });
        p.section("controller", &self.controller);
        if self.scenarios.is_empty() {
            p.push("scenario", "at least one [[scenario]] is needed");
        }
        for (i, s) in self.scenarios.iter().enumerate() {
            p.at(format_args!("scenario[{i}]"), |p| s.validate(p));
        }
    }
}

impl Validate for E2eSection {
    fn validate(&self, p: &mut Problems) {
        p.positive("frame_period_s", self.frame_period_s);
        p.positive("max_speed_mps", self.max_speed_mps);
        p.positive("max_accel_mps2", self.max_accel_mps2);
        p.positive("position_gain_per_s", self.position_gain_per_s);
        p.positive("gimbal_rate_rps", self.gimbal_rate_rps);
        p.positive("climb_rate_mps", self.climb_rate_mps);
        p.in_range("physics_rate_hz", self.physics_rate_hz, 10.0..=1000.0);
    }
}

impl Validate for WorldConfig {
    fn validate(&self, p: &mut Problems) {
        p.positive("altitude_m", self.altitude_m);
        p.interval("uav_start_box_m", self.uav_start_box_m, false);
        p.interval("target_start_box_m", self.target_start_box_m, false);
        p.interval("prior_mean_box_m", self.prior_mean_box_m, false);
        p.gaussian(
            "target_step_cov_m2",
            self.target_drift_m,
            self.target_step_cov_m2,
        );
    }
}

impl Validate for RadioConfig {
    fn validate(&self, p: &mut Problems) {
        self.truth().validate(p);
        p.at_least("period_frames", self.period_frames, 1);
        p.non_negative("calibration_sigma", self.calibration_sigma);
    }
}

impl Validate for CameraConfig {
    fn validate(&self, p: &mut Problems) {
        validate_intrinsics(p, self.width_px, self.height_px, self.pixel_pitch_m);
        p.require(
            self.focal_m_range[0] > 0.0 && self.focal_m_range[0] <= self.focal_m_range[1],
            "focal_m_range",
            self.focal_m_range,
            "needs 0 < lo <= hi",
        );
        p.positive("pixel_sigma_px", self.pixel_sigma_px);
    }
}

impl Validate for Scenario {
    fn validate(&self, p: &mut Problems) {
        p.optional("energy_m", self.energy_m, Problems::non_negative);
        if self.strategies.is_empty() {
            p.push("strategies", "empty");
        }
        for (j, label) in self.strategies.iter().enumerate() {
            if let Err(e) = Strategy::parse(label) {
                p.push(&format!("strategies[{j}]"), e);
            }
        }
    }
}

/// The file at `path` merged over the files it `extends`; `chain` collects every file's path
/// and text (leaf first) so that an error found after merging can be placed in its file.
fn load_value(
    path: &Path,
    depth: usize,
    chain: &mut Vec<(String, String)>,
) -> anyhow::Result<toml::Value> {
    anyhow::ensure!(depth < 8, "{}: `extends` nests too deeply", path.display());
    let origin = path.display().to_string();
    let text = read_toml_file(path)?;
    let mut value: toml::Value = parse_toml(&text, &origin)?;
    chain.push((origin, text));
    let base = match value.as_table_mut().and_then(|t| t.remove("extends")) {
        None => return Ok(value),
        Some(toml::Value::String(b)) => b,
        Some(other) => anyhow::bail!(
            "{}: extends = {other}: expected a file name",
            path.display()
        ),
    };
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
    let mut merged = load_value(&base_path, depth + 1, chain)?;
    merge(&mut merged, value);
    Ok(merged)
}

/// A deserialisation error of the merged files, placed at its line and column in the first
/// file of `chain` (leaf first) that has what it names: the key of an unknown field, or the
/// quoted value of an unknown variant (`mount = "gimbal"`); otherwise reported for the whole
/// chain, from `origin`.
fn locate_in_chain(chain: &[(String, String)], origin: &str, e: &toml::de::Error) -> ConfigError {
    let message = e.message().trim();
    let named = |prefix: &str| {
        message
            .strip_prefix(prefix)
            .and_then(|rest| rest.split('`').next())
    };
    // A key stands before `=`; a variant stands quoted after it.
    let (name, is_value) = match named("unknown field `") {
        Some(key) => (Some(key), false),
        None => (named("unknown variant `"), true),
    };
    // The column of `name` in `line` (left-trimmed), if it stands there.
    let column = |line: &str, name: &str| -> Option<usize> {
        if is_value {
            let value = line.split_once('=')?.1;
            let at = value.find(&format!("\"{name}\""))? + 1;
            Some(line.len() - value.len() + at)
        } else {
            let after = line.strip_prefix(name)?.trim_start();
            after.starts_with('=').then_some(0)
        }
    };
    let found = name.and_then(|name| {
        chain.iter().find_map(|(file, text)| {
            let mut offset = 0;
            for line in text.split_inclusive('\n') {
                let trimmed = line.trim_start();
                if let Some(col) = column(trimmed, name) {
                    let start = offset + (line.len() - trimmed.len()) + col;
                    return Some((file, text, start..start + name.len()));
                }
                offset += line.len();
            }
            None
        })
    });
    match found {
        Some((file, text, span)) => toml_error_at(text, file, message, span),
        None => ConfigError::one(origin, message.to_string()),
    }
}

/// Merge `over` into `base`: tables key by key, everything else replaced.
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each of `leaves` loaded as `leaf.toml` beside a copy of `paper.toml` (which it may
    /// extend), in a temporary directory removed before returning.
    fn load_beside_paper(leaves: &[&str]) -> Vec<anyhow::Result<ExperimentConfig>> {
        let dir = std::env::temp_dir().join(format!(
            "radiovis-experiment-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let paper = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/experiments/paper.toml"
        );
        std::fs::copy(paper, dir.join("paper.toml")).unwrap();
        let leaf = dir.join("leaf.toml");
        let loaded = leaves
            .iter()
            .map(|text| {
                std::fs::write(&leaf, text).unwrap();
                ExperimentConfig::load(&leaf)
            })
            .collect();
        std::fs::remove_dir_all(&dir).unwrap();
        loaded
    }

    #[test]
    fn an_unknown_key_is_placed_in_the_file_of_an_extends_chain_that_has_it() {
        let loaded =
            load_beside_paper(&["extends = \"paper.toml\"\n\n[world]\naltitude_ft = 33\n"]);
        let err = loaded[0].as_ref().unwrap_err().to_string();
        assert!(err.contains("leaf.toml"), "{err}");
        assert!(
            err.contains("line 4, column 1: unknown field `altitude_ft`"),
            "{err}"
        );
        assert!(err.contains("4 | altitude_ft = 33"), "{err}");
    }

    #[test]
    fn the_camera_mount_is_pan_tilt_unless_the_file_says_yaw_pitch() {
        let loaded = load_beside_paper(&[
            "extends = \"paper.toml\"\n",
            "extends = \"paper.toml\"\n\n[camera]\nmount = \"yaw-pitch\"\n",
            "extends = \"paper.toml\"\n\n[camera]\nmount = \"roll-pitch-yaw\"\n",
        ]);
        let mount = |k: usize| loaded[k].as_ref().map(|c| c.camera.mount);
        assert_eq!(mount(0).unwrap(), Mount::PanTilt);
        assert_eq!(mount(1).unwrap(), Mount::YawPitch);
        let err = mount(2).unwrap_err().to_string();
        assert!(err.contains("leaf.toml"), "{err}");
        assert!(
            err.contains("line 4, column 10: unknown variant `roll-pitch-yaw`"),
            "{err}"
        );
    }

    #[test]
    fn strategy_labels() {
        let s = Strategy::parse("RF+V").unwrap();
        assert_eq!(
            (
                s.receivers,
                s.fuse_rf,
                s.fuse_visual,
                s.move_platform,
                s.move_gimbal
            ),
            (1, true, true, true, true)
        );
        let s = Strategy::parse("RF+V:G_psi=0").unwrap();
        assert!(!s.move_gimbal && s.move_platform);
        let s = Strategy::parse("RF+V:G_c=0").unwrap();
        assert!(s.move_gimbal && !s.move_platform);
        assert_eq!(Strategy::parse("2RF").unwrap().receivers, 2);
        assert_eq!(Strategy::parse("V").unwrap().receivers, 0);
        assert!(Strategy::parse("2V").is_err());
        assert!(Strategy::parse("RF+X").is_err());
        assert!(Strategy::parse("RF:G_x=0").is_err());
        assert!(Strategy::parse("0RF").is_err());
    }
}
