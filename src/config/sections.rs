//! The pure core's configuration sections, one set of types for every file that configures
//! it: the service's (`config/default.toml`), the Monte Carlo experiments'
//! (`config/experiments/*.toml`) and the SITL's (`config/sitl.toml`, for the truth models).
//! Each checks itself through [`Validate`]: adding a parameter to a section is one field and
//! one line of its `validate`.

use serde::{Deserialize, Serialize};

use super::problems::{Problems, Validate};
use crate::estimator::{EstimateKind, FilterConfig, VisualLikelihoodKind, VisualMode};
use crate::models::{Camera, DetectionModel, Gaussian2, PathLoss, RadioModel};

impl Validate for Camera {
    fn validate(&self, p: &mut Problems) {
        validate_intrinsics(p, self.width_px, self.height_px, self.pixel_pitch_m);
        p.positive("focal_m", self.focal_m);
    }
}

/// The image size and pixel pitch of a `[camera]` section (all `> 0`).
pub fn validate_intrinsics(p: &mut Problems, width_px: f64, height_px: f64, pixel_pitch_m: f64) {
    p.positive("width_px", width_px);
    p.positive("height_px", height_px);
    p.positive("pixel_pitch_m", pixel_pitch_m);
}

impl Validate for DetectionModel {
    fn validate(&self, p: &mut Problems) {
        p.positive("gamma", self.gamma);
        p.positive("eps", self.eps);
    }
}

impl Validate for RadioModel {
    fn validate(&self, p: &mut Problems) {
        validate_path_loss(p, &self.path_loss);
        p.positive("sigma_db", self.sigma_db);
    }
}

/// `[radio]`: the log-distance path loss `z = kappa - 10 n log10(d / d0) + N(0, sigma^2)` of
/// the target's beacon: the filter's calibrated model in the service, the truth in the SITL.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadioSection {
    /// `kappa`: RSSI at `d0_m`, dBm (finite). Default -35.
    pub kappa_dbm: f64,
    /// `n`: path-loss exponent (finite). Default 2.
    pub exponent: f64,
    /// `d0`: reference distance, metres (> 0). Default 1.
    pub d0_m: f64,
    /// `sigma`: RSSI noise, dB (>= 0; the service's filter needs > 0). Default 3.5.
    pub sigma_db: f64,
    /// The beacon (RADIOVIS_RSSI `beacon_id`). The service tracks only it and counts others
    /// (`other_beacon`); absent, the first beacon heard is the target's. The SITL's radio
    /// reports it; absent, 1.
    pub beacon_id: Option<u32>,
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

impl Validate for RadioSection {
    fn validate(&self, p: &mut Problems) {
        validate_path_loss(p, &self.path_loss());
        p.non_negative("sigma_db", self.sigma_db);
    }
}

impl RadioSection {
    /// The path loss.
    pub fn path_loss(&self) -> PathLoss {
        PathLoss {
            kappa_dbm: self.kappa_dbm,
            exponent: self.exponent,
            d0_m: self.d0_m,
        }
    }

    /// The path loss with its noise.
    pub fn model(&self) -> RadioModel {
        RadioModel {
            path_loss: self.path_loss(),
            sigma_db: self.sigma_db,
        }
    }
}

/// `kappa_dbm` and `exponent` finite, `d0_m > 0`.
pub fn validate_path_loss(p: &mut Problems, m: &PathLoss) {
    p.finite("kappa_dbm", m.kappa_dbm);
    p.finite("exponent", m.exponent);
    p.positive("d0_m", m.d0_m);
}

/// `[filter]`: the particle filter, its prior and process model, the visual likelihood and
/// the estimate the controller follows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSection {
    /// Particles `N_s` (1..=10^7). Default 2000.
    pub particles: usize,
    /// Resample (systematic) when `N_eff < resample_threshold N` (0..=1). Default 0.5.
    pub resample_threshold: f64,
    /// Added to every weight before normalising, as the authors' code does with 1e-300
    /// (> 0); absent: the plain Bayes update, re-initialised from the prior if every weight
    /// vanishes. Default absent.
    pub weight_floor: Option<f64>,
    /// Prior mean `mu_0`, north/east metres in the local NED frame. Default [0, 0].
    /// Experiments draw it per test from `world.prior_mean_box_m` instead.
    pub prior_mean_m: [f64; 2],
    /// Prior covariance, m^2 (symmetric positive definite). Default 100^2 I.
    pub prior_cov_m2: [[f64; 2]; 2],
    /// Process model mean `mu_w` per frame, metres. Default [0, 0].
    pub process_mean_m: [f64; 2],
    /// Process model covariance `Sigma_w` per frame, m^2. Default [[10, 1], [1, 10]].
    pub process_cov_m2: [[f64; 2]; 2],
    /// Visual likelihood: `binary` or `pixel`. Default pixel.
    pub visual_likelihood: VisualLikelihoodKind,
    /// Detector pixel noise assumed by the pixel likelihood, pixels (> 0). Default 3.
    pub pixel_sigma_px: f64,
    /// Estimate fed to the controller: `map` or `mean`. Default map.
    pub estimate: EstimateKind,
}

impl Default for FilterSection {
    fn default() -> Self {
        Self {
            particles: 2000,
            resample_threshold: 0.5,
            weight_floor: None,
            prior_mean_m: [0.0, 0.0],
            prior_cov_m2: [[1e4, 0.0], [0.0, 1e4]],
            process_mean_m: [0.0, 0.0],
            process_cov_m2: [[10.0, 1.0], [1.0, 10.0]],
            visual_likelihood: VisualLikelihoodKind::Pixel,
            pixel_sigma_px: 3.0,
            estimate: EstimateKind::Map,
        }
    }
}

impl Validate for FilterSection {
    fn validate(&self, p: &mut Problems) {
        p.in_range("particles", self.particles, 1..=10_000_000);
        p.in_range("resample_threshold", self.resample_threshold, 0.0..=1.0);
        p.optional("weight_floor", self.weight_floor, Problems::positive);
        p.gaussian("prior_cov_m2", self.prior_mean_m, self.prior_cov_m2);
        p.gaussian("process_cov_m2", self.process_mean_m, self.process_cov_m2);
        p.positive("pixel_sigma_px", self.pixel_sigma_px);
    }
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

    /// The visual likelihood with its pixel noise.
    pub fn visual_mode(&self) -> VisualMode {
        self.visual_likelihood.mode(self.pixel_sigma_px)
    }

    /// The prior `N(prior_mean_m, prior_cov_m2)` (validated: see [`Validate`]).
    pub fn prior(&self) -> Option<Gaussian2> {
        Gaussian2::from_rows(self.prior_mean_m.into(), self.prior_cov_m2).ok()
    }

    /// The process model `N(process_mean_m, process_cov_m2)` per frame.
    pub fn process(&self) -> Option<Gaussian2> {
        Gaussian2::from_rows(self.process_mean_m.into(), self.process_cov_m2).ok()
    }
}
