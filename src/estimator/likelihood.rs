//! Measurement models as log-likelihoods of a ground position (north, east, metres).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::models::{CameraView, DetectionModel, PathLoss};

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// `ln p(z | p)` for one kind of observation, evaluated at a candidate target position.
pub trait Likelihood {
    /// Log-likelihood of the observation if the target were at `p_ne_m` (may be `-inf`).
    fn log_likelihood(&self, p_ne_m: &Vector2<f64>) -> f64;
}

impl<L: Likelihood + ?Sized> Likelihood for &L {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        (**self).log_likelihood(p)
    }
}

/// A missing observation carries no information: log-likelihood 0.
impl<L: Likelihood> Likelihood for Option<L> {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.as_ref().map_or(0.0, |l| l.log_likelihood(p))
    }
}

/// Independent observations multiply (the paper's eq. bimodal_likelihood_radioVisual).
impl<A: Likelihood, B: Likelihood> Likelihood for (A, B) {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.0.log_likelihood(p) + self.1.log_likelihood(p)
    }
}

/// Independent observations multiply.
impl<L: Likelihood> Likelihood for [L] {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.iter().map(|l| l.log_likelihood(p)).sum()
    }
}

/// RF likelihood (eq. likelihood_RF): `prod_k N(z_k | r(d(c, p)), sigma_hat^2)` over the RSSI
/// samples `z_k` taken at one receiver position `c`, with the filter's calibrated path loss.
/// With no samples it is 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RfLikelihood {
    receiver_ned_m: nalgebra::Vector3<f64>,
    path_loss: PathLoss,
    inv_two_var: f64,
    count: f64,
    sum_z: f64,
    sum_z_sq: f64,
    log_norm: f64,
}

impl RfLikelihood {
    /// The likelihood of `samples_dbm` received at `receiver_ned_m` under `path_loss` and noise
    /// `sigma_db` (the filter's estimates `kappa_hat, n_hat, sigma_hat`).
    pub fn new(
        receiver_ned_m: nalgebra::Vector3<f64>,
        path_loss: PathLoss,
        sigma_db: f64,
        samples_dbm: &[f64],
    ) -> Self {
        let count = samples_dbm.len() as f64;
        // sum_k (z_k - r)^2 = sum z^2 - 2 r sum z + K r^2: O(1) per particle for K receivers.
        let sum_z = samples_dbm.iter().sum();
        let sum_z_sq = samples_dbm.iter().map(|z| z * z).sum();
        Self {
            receiver_ned_m,
            path_loss,
            inv_two_var: 0.5 / (sigma_db * sigma_db),
            count,
            sum_z,
            sum_z_sq,
            log_norm: count * (sigma_db.ln() + LN_SQRT_2PI),
        }
    }

    /// Number of RSSI samples in this observation.
    pub fn len(&self) -> usize {
        self.count as usize
    }

    /// Whether there are no samples (likelihood 1).
    pub fn is_empty(&self) -> bool {
        self.count == 0.0
    }
}

impl Likelihood for RfLikelihood {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        if self.count == 0.0 {
            return 0.0;
        }
        let dn = p.x - self.receiver_ned_m.x;
        let de = p.y - self.receiver_ned_m.y;
        let dd = self.receiver_ned_m.z;
        let r = self.path_loss.rssi_dbm_from_sq(dn * dn + de * de + dd * dd);
        let sq = (self.sum_z_sq - 2.0 * r * self.sum_z + self.count * r * r).max(0.0);
        -sq * self.inv_two_var - self.log_norm
    }
}

/// Which visual likelihood to fuse for a detection.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum VisualMode {
    /// Detected -> `Upsilon` in the FoV, 0 outside (what the authors' code fuses).
    #[default]
    Binary,
    /// Detected -> `N(z_px | proj(p), sigma_px^2 I) Upsilon` in the FoV, 0 outside
    /// (the paper's eq. likelihood_V).
    Pixel {
        /// Standard deviation of the detector's pixel coordinates, pixels (> 0).
        sigma_px: f64,
    },
}

/// What the detector reported for one camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VisualObservation {
    /// No detection in this frame (negative information).
    Miss,
    /// A detection at image coordinates `(u, v)`, pixels.
    Hit {
        /// Image column, pixels from the left edge.
        u_px: f64,
        /// Image row, pixels from the top edge.
        v_px: f64,
    },
}

/// Visual likelihood (eq. likelihood_V with eq. POD): uses the FoV of the camera `view` at
/// exposure and the detection probability `Upsilon(d)`.
/// Miss: `1 - Upsilon` in the FoV, 1 outside. Hit: see [`VisualMode`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisualLikelihood {
    view: CameraView,
    detection: DetectionModel,
    observation: VisualObservation,
    mode: VisualMode,
}

impl VisualLikelihood {
    /// The likelihood of `observation` taken through `view`.
    pub fn new(
        view: CameraView,
        detection: DetectionModel,
        observation: VisualObservation,
        mode: VisualMode,
    ) -> Self {
        Self {
            view,
            detection,
            observation,
            mode,
        }
    }
}

impl Likelihood for VisualLikelihood {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        let camera = self.view.camera();
        let in_fov = match self.view.project_ground(p) {
            Some(px) if camera.contains_px(px.x, px.y) => Some(px),
            _ => None,
        };
        let Some(px) = in_fov else {
            return match self.observation {
                VisualObservation::Miss => 0.0,
                VisualObservation::Hit { .. } => f64::NEG_INFINITY,
            };
        };
        let upsilon = self
            .detection
            .probability(self.view.distance_to_ground_m(p), camera.focal_m);
        match (self.observation, self.mode) {
            (VisualObservation::Miss, _) => (1.0 - upsilon).ln(),
            (VisualObservation::Hit { .. }, VisualMode::Binary) => upsilon.ln(),
            (VisualObservation::Hit { u_px, v_px }, VisualMode::Pixel { sigma_px }) => {
                let r_sq = (u_px - px.x).powi(2) + (v_px - px.y).powi(2);
                upsilon.ln()
                    - 0.5 * r_sq / (sigma_px * sigma_px)
                    - 2.0 * (sigma_px.ln() + LN_SQRT_2PI)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Camera, Pose};
    use approx::assert_relative_eq;
    use nalgebra::Vector3;

    const PL: PathLoss = PathLoss {
        kappa_dbm: -35.0,
        exponent: 2.0,
        d0_m: 1.0,
    };
    const DET: DetectionModel = DetectionModel {
        gamma: 1e-3,
        eps: 625.0,
    };

    fn view() -> CameraView {
        let cam = Camera {
            width_px: 300.0,
            height_px: 300.0,
            pixel_pitch_m: 0.25e-3,
            focal_m: 0.05,
        };
        CameraView::from_pose(cam, &Pose::nadir(Vector2::zeros()), 10.0)
    }

    #[test]
    fn rf_is_the_gaussian_density_product() {
        let c = Vector3::new(0.0, 0.0, -10.0);
        let samples = [-60.0, -57.5];
        let l = RfLikelihood::new(c, PL, 3.5, &samples);
        // Target 10 m east: d = sqrt(200), r = -35 - 10 log10(200) = -58.0103 dBm.
        let p = Vector2::new(0.0, 10.0);
        let r = -35.0 - 10.0 * 200f64.log10();
        let density = |z: f64| {
            (-(z - r).powi(2) / (2.0 * 3.5 * 3.5)).exp()
                / (3.5 * (2.0 * std::f64::consts::PI).sqrt())
        };
        let expect = (density(samples[0]) * density(samples[1])).ln();
        assert_relative_eq!(l.log_likelihood(&p), expect, epsilon = 1e-10);
        assert_eq!(RfLikelihood::new(c, PL, 3.5, &[]).log_likelihood(&p), 0.0);
    }

    #[test]
    fn visual_miss_and_hit_inside_and_outside_the_fov() {
        let inside = Vector2::new(1.0, 2.0);
        let outside = Vector2::new(30.0, 0.0);
        let d = (1.0f64 + 4.0 + 100.0).sqrt();
        let ups = DET.probability(d, 0.05);
        let miss = VisualLikelihood::new(view(), DET, VisualObservation::Miss, VisualMode::Binary);
        assert_relative_eq!(
            miss.log_likelihood(&inside),
            (1.0 - ups).ln(),
            epsilon = 1e-12
        );
        assert_eq!(miss.log_likelihood(&outside), 0.0);
        let hit_obs = VisualObservation::Hit {
            u_px: 190.0,
            v_px: 130.0,
        };
        let hit = VisualLikelihood::new(view(), DET, hit_obs, VisualMode::Binary);
        assert_relative_eq!(hit.log_likelihood(&inside), ups.ln(), epsilon = 1e-12);
        assert_eq!(hit.log_likelihood(&outside), f64::NEG_INFINITY);
        // Pixel mode: (1, 2) projects to u = 150 + 20 * 2 = 190, v = 150 - 20 * 1 = 130.
        let pix = VisualLikelihood::new(view(), DET, hit_obs, VisualMode::Pixel { sigma_px: 4.0 });
        let norm = -(2.0 * std::f64::consts::PI * 16.0).ln();
        assert_relative_eq!(pix.log_likelihood(&inside), ups.ln() + norm, epsilon = 1e-9);
        // One metre further east is 20 px off: exp(-20^2 / (2 * 16)).
        let east = Vector2::new(1.0, 3.0);
        let ups_e = DET.probability((1.0f64 + 9.0 + 100.0).sqrt(), 0.05);
        assert_relative_eq!(
            pix.log_likelihood(&east),
            ups_e.ln() + norm - 400.0 / 32.0,
            epsilon = 1e-9
        );
    }

    #[test]
    fn combinators_add_log_likelihoods() {
        let c = Vector3::new(0.0, 0.0, -10.0);
        let rf = RfLikelihood::new(c, PL, 3.5, &[-58.0]);
        let vis = VisualLikelihood::new(view(), DET, VisualObservation::Miss, VisualMode::Binary);
        let p = Vector2::new(1.0, 2.0);
        let both = (rf, Some(vis));
        assert_relative_eq!(
            both.log_likelihood(&p),
            rf.log_likelihood(&p) + vis.log_likelihood(&p),
            epsilon = 1e-12
        );
        assert_eq!(
            (rf, None::<VisualLikelihood>).log_likelihood(&p),
            rf.log_likelihood(&p)
        );
        let many = [rf, rf];
        assert_relative_eq!(
            many[..].log_likelihood(&p),
            2.0 * rf.log_likelihood(&p),
            epsilon = 1e-12
        );
    }
}
