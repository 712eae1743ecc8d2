//! Planar Gaussian steps: the target's biased random walk (truth, `p' = p + q`,
//! `q ~ N(mu_q, Sigma_q)`) and the filter's process model (`p' = p + w`, `w ~ N(mu_w, Sigma_w)`).

use nalgebra::{Matrix2, Vector2};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use thiserror::Error;

/// A model parameter that cannot describe a distribution.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// A covariance that is not symmetric positive semi-definite.
    #[error("covariance {0:?} is not symmetric positive semi-definite")]
    NotPositiveSemiDefinite([[f64; 2]; 2]),
    /// A value that must be finite is not.
    #[error("{0} must be finite")]
    NotFinite(&'static str),
}

/// A 2D Gaussian `N(mean, cov)` with a full covariance, sampled as `mean + L n`, `L L^T = cov`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian2 {
    mean: Vector2<f64>,
    cov: Matrix2<f64>,
    chol: Matrix2<f64>,
}

impl Gaussian2 {
    /// `N(mean, cov)`; `cov` must be symmetric positive semi-definite (zero is allowed: a
    /// deterministic step).
    pub fn new(mean: Vector2<f64>, cov: Matrix2<f64>) -> Result<Self, ModelError> {
        if !mean.iter().all(|x| x.is_finite()) {
            return Err(ModelError::NotFinite("mean"));
        }
        let (a, b, c) = (cov[(0, 0)], cov[(0, 1)], cov[(1, 1)]);
        let psd = cov.iter().all(|x| x.is_finite())
            && (cov[(1, 0)] - b).abs() <= 1e-12 * (1.0 + b.abs())
            && a >= 0.0
            && c >= 0.0
            && a * c - b * b >= -1e-12 * (1.0 + a * c);
        if !psd {
            return Err(ModelError::NotPositiveSemiDefinite([
                [a, b],
                [cov[(1, 0)], c],
            ]));
        }
        // Cholesky that tolerates a zero pivot.
        let l11 = a.sqrt();
        let l21 = if l11 > 0.0 { b / l11 } else { 0.0 };
        let l22 = (c - l21 * l21).max(0.0).sqrt();
        let chol = Matrix2::new(l11, 0.0, l21, l22);
        Ok(Self { mean, cov, chol })
    }

    /// `N(mean, cov)` from the row-major `[[a, b], [c, d]]` form the configuration files use.
    pub fn from_rows(mean: Vector2<f64>, cov_rows: [[f64; 2]; 2]) -> Result<Self, ModelError> {
        let [[a, b], [c, d]] = cov_rows;
        Self::new(mean, Matrix2::new(a, b, c, d))
    }

    /// Isotropic `N(mean, sigma^2 I)`.
    pub fn isotropic(mean: Vector2<f64>, sigma: f64) -> Result<Self, ModelError> {
        Self::new(mean, Matrix2::identity() * (sigma * sigma))
    }

    /// The mean.
    pub fn mean(&self) -> Vector2<f64> {
        self.mean
    }

    /// The covariance.
    pub fn cov(&self) -> Matrix2<f64> {
        self.cov
    }

    /// The same covariance around another mean.
    pub fn with_mean(&self, mean: Vector2<f64>) -> Self {
        Self { mean, ..*self }
    }

    /// One draw.
    #[inline]
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Vector2<f64> {
        let n = Vector2::new(StandardNormal.sample(rng), StandardNormal.sample(rng));
        self.mean + self.chol * n
    }

    /// The draw for given standard-normal values `n` (`mean + L n`).
    #[inline]
    pub fn transform(&self, n: Vector2<f64>) -> Vector2<f64> {
        self.mean + self.chol * n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rejects_indefinite_and_asymmetric() {
        let m = Vector2::zeros();
        assert!(Gaussian2::new(m, Matrix2::new(1.0, 2.0, 2.0, 1.0)).is_err());
        assert!(Gaussian2::new(m, Matrix2::new(1.0, 0.5, 0.0, 1.0)).is_err());
        assert!(Gaussian2::new(m, Matrix2::new(-1.0, 0.0, 0.0, 1.0)).is_err());
        assert!(Gaussian2::new(m, Matrix2::new(f64::NAN, 0.0, 0.0, 1.0)).is_err());
        assert!(Gaussian2::new(m, Matrix2::zeros()).is_ok());
    }

    #[test]
    fn samples_have_the_full_covariance() {
        // The paper code's process covariance [[10, 1], [1, 10]] with a drift.
        let g =
            Gaussian2::new(Vector2::new(1.0, -2.0), Matrix2::new(10.0, 1.0, 1.0, 10.0)).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 50_000;
        let xs: Vec<_> = (0..n).map(|_| g.sample(&mut rng)).collect();
        let mean = xs.iter().sum::<Vector2<f64>>() / n as f64;
        let cov = xs
            .iter()
            .map(|x| (x - mean) * (x - mean).transpose())
            .sum::<Matrix2<f64>>()
            / (n - 1) as f64;
        // SE of the mean sqrt(10 / 5e4) = 0.014; of each variance 10 sqrt(2 / 5e4) = 0.063;
        // of the covariance sqrt((10*10 + 1) / 5e4) = 0.045. Bounds are 5 SE.
        assert!(
            (mean - Vector2::new(1.0, -2.0)).abs().max() < 0.07,
            "{mean}"
        );
        assert!((cov[(0, 0)] - 10.0).abs() < 0.32 && (cov[(1, 1)] - 10.0).abs() < 0.32);
        assert!((cov[(0, 1)] - 1.0).abs() < 0.23, "{cov}");
    }
}
