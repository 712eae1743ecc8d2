//! Monte Carlo experiment configuration (TOML): the world, the truth and filter models, the
//! controller, and the rows to run as scenarios x strategies (`docs/experiments.md`).

use std::fmt;
use std::path::Path;

use nalgebra::Vector2;
use radiovis::controller::ControllerConfig;
use radiovis::estimator::{FilterConfig, VisualMode};
use radiovis::models::{DetectionModel, Gaussian2, PathLoss, RadioModel};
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
    /// 1000, `../shared/ardupilot-sitl.md`); the stock ArduPilot's 0.77 /s trails by 1.3 s.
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
    /// Prior mean `mu_0`: uniform in `[lo, hi]^2` per test, metres.
    pub prior_mean_box_m: [f64; 2],
    /// Prior covariance, m^2.
    pub prior_cov_m2: [[f64; 2]; 2],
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
}

/// Which estimate feeds the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimateKind {
    /// Highest-weight particle (the authors' choice).
    #[default]
    Map,
    /// Weighted mean.
    Mean,
}

/// Which visual likelihood the filter fuses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisualLikelihoodKind {
    /// Detection probability only (the authors' code).
    #[default]
    Binary,
    /// Pixel Gaussian times detection probability (eq. likelihood_V).
    Pixel,
}

/// Filter settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterSection {
    /// Particles `N_s` (>= 1).
    pub particles: usize,
    /// Resample when `N_eff < resample_threshold * N`.
    pub resample_threshold: f64,
    /// Weight floor added before normalising (the authors' 1e-300); absent: none.
    #[serde(default)]
    pub weight_floor: Option<f64>,
    /// Process model mean `mu_w`, metres per frame.
    pub process_mean_m: [f64; 2],
    /// Process model covariance `Sigma_w`, m^2.
    pub process_cov_m2: [[f64; 2]; 2],
    /// Estimate fed to the controller.
    #[serde(default)]
    pub estimate: EstimateKind,
    /// Visual likelihood (scenarios may override).
    #[serde(default)]
    pub visual_likelihood: VisualLikelihoodKind,
}

impl FilterSection {
    /// The filter's own parameters.
    pub fn core(&self) -> FilterConfig {
        FilterConfig {
            particles: self.particles,
            resample_threshold: self.resample_threshold,
            weight_floor: self.weight_floor,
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

/// Every problem found in a configuration, each with its field path.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigErrors(pub Vec<String>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "invalid experiment configuration:")?;
        for e in &self.0 {
            writeln!(f, "  - {e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigErrors {}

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
        let value = load_value(path, 0)?;
        let cfg: Self = value
            .try_into()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    /// Parse and validate TOML text.
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        let cfg: Self = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check every field; report all problems at once.
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut errs = Vec::new();
        let mut need = |ok: bool, msg: String| {
            if !ok {
                errs.push(msg);
            }
        };
        need(
            self.tests >= 1,
            format!("tests = {}: must be >= 1", self.tests),
        );
        need(
            self.frames >= 1,
            format!("frames = {}: must be >= 1", self.frames),
        );
        let e = &self.e2e;
        for (field, v) in [
            ("e2e.frame_period_s", e.frame_period_s),
            ("e2e.max_speed_mps", e.max_speed_mps),
            ("e2e.max_accel_mps2", e.max_accel_mps2),
            ("e2e.position_gain_per_s", e.position_gain_per_s),
            ("e2e.gimbal_rate_rps", e.gimbal_rate_rps),
            ("e2e.climb_rate_mps", e.climb_rate_mps),
        ] {
            need(
                v.is_finite() && v > 0.0,
                format!("{field} = {v}: must be > 0"),
            );
        }
        need(
            (10.0..=1000.0).contains(&e.physics_rate_hz),
            format!(
                "e2e.physics_rate_hz = {}: must be in [10, 1000]",
                e.physics_rate_hz
            ),
        );
        let w = &self.world;
        need(
            w.altitude_m.is_finite() && w.altitude_m > 0.0,
            format!("world.altitude_m = {}: must be > 0", w.altitude_m),
        );
        for (name, b) in [
            ("world.uav_start_box_m", w.uav_start_box_m),
            ("world.target_start_box_m", w.target_start_box_m),
            ("world.prior_mean_box_m", w.prior_mean_box_m),
        ] {
            need(
                b.iter().all(|x| x.is_finite()) && b[0] <= b[1],
                format!("{name} = {b:?}: need finite lo <= hi"),
            );
        }
        need(
            w.target_drift_m.iter().all(|x| x.is_finite()),
            "world.target_drift_m: must be finite".into(),
        );
        for (name, m) in [
            ("world.target_step_cov_m2", w.target_step_cov_m2),
            ("world.prior_cov_m2", w.prior_cov_m2),
            ("filter.process_cov_m2", self.filter.process_cov_m2),
        ] {
            if let Err(e) = Gaussian2::from_rows(Vector2::zeros(), m) {
                need(false, format!("{name}: {e}"));
            }
        }
        let r = &self.radio;
        need(
            r.sigma_db > 0.0,
            format!("radio.sigma_db = {}: must be > 0", r.sigma_db),
        );
        need(
            r.d0_m > 0.0,
            format!("radio.d0_m = {}: must be > 0", r.d0_m),
        );
        need(
            r.kappa_dbm.is_finite() && r.exponent.is_finite(),
            "radio.kappa_dbm and radio.exponent: must be finite".into(),
        );
        need(
            r.period_frames >= 1,
            format!("radio.period_frames = {}: must be >= 1", r.period_frames),
        );
        need(
            r.calibration_sigma >= 0.0,
            format!(
                "radio.calibration_sigma = {}: must be >= 0",
                r.calibration_sigma
            ),
        );
        let c = &self.camera;
        need(
            c.width_px > 0.0 && c.height_px > 0.0,
            "camera.width_px/height_px: must be > 0".into(),
        );
        need(
            c.pixel_pitch_m > 0.0,
            format!("camera.pixel_pitch_m = {}: must be > 0", c.pixel_pitch_m),
        );
        need(
            c.focal_m_range[0] > 0.0 && c.focal_m_range[0] <= c.focal_m_range[1],
            format!(
                "camera.focal_m_range = {:?}: need 0 < lo <= hi",
                c.focal_m_range
            ),
        );
        need(
            c.pixel_sigma_px > 0.0,
            format!("camera.pixel_sigma_px = {}: must be > 0", c.pixel_sigma_px),
        );
        need(
            self.detection.gamma > 0.0 && self.detection.eps > 0.0,
            "detection.gamma and detection.eps: must be > 0".into(),
        );
        let f = &self.filter;
        need(f.particles >= 1, "filter.particles: must be >= 1".into());
        need(
            (0.0..=1.0).contains(&f.resample_threshold),
            format!(
                "filter.resample_threshold = {}: must be in [0, 1]",
                f.resample_threshold
            ),
        );
        if let Some(fl) = f.weight_floor {
            need(
                fl > 0.0 && fl.is_finite(),
                format!("filter.weight_floor = {fl}: must be > 0"),
            );
        }
        let k = &self.controller;
        need(
            k.gain_position >= 0.0,
            "controller.gain_position: must be >= 0".into(),
        );
        need(
            k.gain_gimbal >= 0.0,
            "controller.gain_gimbal: must be >= 0".into(),
        );
        if let Err(e) = k.search.check() {
            need(false, format!("controller.{e}"));
        }
        need(
            !self.scenarios.is_empty(),
            "scenario: at least one [[scenario]] is needed".into(),
        );
        for (i, s) in self.scenarios.iter().enumerate() {
            if let Some(e) = s.energy_m {
                need(
                    e >= 0.0,
                    format!("scenario[{i}].energy_m = {e}: must be >= 0"),
                );
            }
            need(
                !s.strategies.is_empty(),
                format!("scenario[{i}].strategies: empty"),
            );
            for (j, label) in s.strategies.iter().enumerate() {
                if let Err(e) = Strategy::parse(label) {
                    need(false, format!("scenario[{i}].strategies[{j}]: {e}"));
                }
            }
        }
        if errs.is_empty() {
            Ok(())
        } else {
            Err(ConfigErrors(errs))
        }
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
        match scenario
            .visual_likelihood
            .unwrap_or(self.filter.visual_likelihood)
        {
            VisualLikelihoodKind::Binary => VisualMode::Binary,
            VisualLikelihoodKind::Pixel => VisualMode::Pixel {
                sigma_px: self.camera.pixel_sigma_px,
            },
        }
    }
}

fn load_value(path: &Path, depth: usize) -> anyhow::Result<toml::Value> {
    anyhow::ensure!(depth < 8, "{}: `extends` nests too deeply", path.display());
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    let mut value: toml::Value =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let base = match value.as_table_mut().and_then(|t| t.remove("extends")) {
        None => return Ok(value),
        Some(toml::Value::String(b)) => b,
        Some(other) => anyhow::bail!(
            "{}: extends = {other}: expected a file name",
            path.display()
        ),
    };
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
    let mut merged = load_value(&base_path, depth + 1)?;
    merge(&mut merged, value);
    Ok(merged)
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
