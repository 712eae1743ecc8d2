//! Log-distance path loss and the RSSI observation (the paper's eq. path_loss_model, obs_Rx).

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Shortest distance the model evaluates, metres: keeps `log10(d)` finite at the antenna.
pub const MIN_DISTANCE_M: f64 = 1e-3;

/// Log-distance path loss `r(d) = kappa - 10 n log10(d / d0)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathLoss {
    /// RSSI at the reference distance `d0`, dBm (e.g. -35).
    pub kappa_dbm: f64,
    /// Attenuation (path-loss) exponent `n`, dimensionless (e.g. 2).
    pub exponent: f64,
    /// Reference distance `d0`, metres (> 0, e.g. 1).
    pub d0_m: f64,
}

impl PathLoss {
    /// The paper's path loss: `kappa = -35 dBm` at `d0 = 1 m`, exponent `n = 2`.
    pub const PAPER: Self = Self {
        kappa_dbm: -35.0,
        exponent: 2.0,
        d0_m: 1.0,
    };

    /// Expected RSSI at distance `d_m` (clamped below at [`MIN_DISTANCE_M`]), dBm.
    #[inline]
    pub fn rssi_dbm(&self, d_m: f64) -> f64 {
        self.kappa_dbm - 10.0 * self.exponent * (d_m.max(MIN_DISTANCE_M) / self.d0_m).log10()
    }

    /// Expected RSSI from a squared distance, dBm: `kappa - 5 n log10(d^2 / d0^2)`. One
    /// logarithm and no square root, for the per-particle likelihood.
    #[inline]
    pub fn rssi_dbm_from_sq(&self, d_sq_m2: f64) -> f64 {
        let d_sq = d_sq_m2.max(MIN_DISTANCE_M * MIN_DISTANCE_M);
        self.kappa_dbm - 5.0 * self.exponent * (d_sq / (self.d0_m * self.d0_m)).log10()
    }
}

/// RSSI observation model: path loss plus Gaussian noise `N(0, sigma^2)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadioModel {
    /// Path-loss parameters.
    pub path_loss: PathLoss,
    /// Standard deviation of the RSSI noise, dB (> 0, e.g. 3.5).
    pub sigma_db: f64,
}

impl RadioModel {
    /// The paper's radio: [`PathLoss::PAPER`] with `sigma = 3.5 dB`.
    pub const PAPER: Self = Self {
        path_loss: PathLoss::PAPER,
        sigma_db: 3.5,
    };

    /// One RSSI sample `z = r(d) + v`, `v ~ N(0, sigma^2)`, dBm.
    pub fn sample<R: Rng + ?Sized>(&self, d_m: f64, rng: &mut R) -> f64 {
        let n: f64 = StandardNormal.sample(rng);
        self.rssi_with_noise(d_m, n)
    }

    /// RSSI at distance `d_m` with a given standard-normal draw `n`: `r(d) + sigma n`, dBm.
    /// Lets paired experiments share noise draws between strategies.
    pub fn rssi_with_noise(&self, d_m: f64, standard_normal: f64) -> f64 {
        self.path_loss.rssi_dbm(d_m) + self.sigma_db * standard_normal
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const PAPER: PathLoss = PathLoss::PAPER;

    #[test]
    fn path_loss_by_hand() {
        assert_relative_eq!(PAPER.rssi_dbm(1.0), -35.0, epsilon = 1e-12);
        assert_relative_eq!(PAPER.rssi_dbm(10.0), -55.0, epsilon = 1e-12);
        assert_relative_eq!(PAPER.rssi_dbm(100.0), -75.0, epsilon = 1e-12);
        // d = 50 m: -35 - 20 log10(50) = -68.9794 dBm.
        assert_relative_eq!(PAPER.rssi_dbm(50.0), -68.979_400_086_720_38, epsilon = 1e-9);
        let other = PathLoss {
            kappa_dbm: -40.0,
            exponent: 3.0,
            d0_m: 2.0,
        };
        // -40 - 30 log10(20 / 2) = -70 dBm.
        assert_relative_eq!(other.rssi_dbm(20.0), -70.0, epsilon = 1e-12);
        assert_relative_eq!(other.rssi_dbm_from_sq(400.0), -70.0, epsilon = 1e-12);
    }

    #[test]
    fn distance_is_clamped_not_infinite() {
        assert!(PAPER.rssi_dbm(0.0).is_finite());
        assert!(PAPER.rssi_dbm_from_sq(0.0).is_finite());
    }

    #[test]
    fn sample_noise_has_the_configured_spread() {
        use rand::SeedableRng;
        let model = RadioModel::PAPER;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| model.sample(10.0, &mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        // Standard error of the mean 3.5 / sqrt(2e4) = 0.025 dB; 5 sigma.
        assert!((mean + 55.0).abs() < 0.125, "mean {mean}");
        // Standard error of the variance ~ sigma^2 sqrt(2 / n) = 0.12; 5 sigma.
        assert!((var - 12.25).abs() < 0.6, "var {var}");
    }
}
