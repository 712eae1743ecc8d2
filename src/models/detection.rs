//! Probability of visual detection (the paper's eq. POD and Upsilon).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::CameraView;

/// `Upsilon(d) = (1 + exp(-gamma eps)) / (1 + exp(gamma (d / f - eps)))`, where `d / f` is the
/// resolution at which the target is seen (distance over focal length, both in metres).
/// `Upsilon(0) = 1` and it decreases with `d`; at `d / f = eps` it is `(1 + exp(-gamma eps)) / 2`
/// (0.768 for the paper's `gamma eps = 0.625`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectionModel {
    /// Rate of the detectability decrease `gamma`, per unit of `d / f` (> 0, e.g. 1e-3).
    pub gamma: f64,
    /// Resolution `eps` (`d / f`) at which the target is no longer well detectable (> 0,
    /// e.g. 625 = 50 m / 0.08 m).
    pub eps: f64,
}

impl DetectionModel {
    /// The paper's detection model: `gamma = 1e-3`, `eps = 625` (50 m / 0.08 m).
    pub const PAPER: Self = Self {
        gamma: 1e-3,
        eps: 625.0,
    };

    /// Detection probability for a target in the field of view at 3D distance `d_m` seen with
    /// focal length `focal_m`; in `[0, 1]`.
    #[inline]
    pub fn probability(&self, d_m: f64, focal_m: f64) -> f64 {
        self.at_focal(focal_m).probability(d_m)
    }

    /// `Upsilon` for one focal length, with its constant numerator computed once (for loops
    /// over many distances; the values are those of [`DetectionModel::probability`]).
    #[inline]
    pub fn at_focal(&self, focal_m: f64) -> Upsilon {
        Upsilon {
            num: 1.0 + (-self.gamma * self.eps).exp(),
            gamma: self.gamma,
            eps: self.eps,
            focal_m,
        }
    }

    /// Probability of detecting a target at ground point `p_ne_m` through `view` (eq. POD):
    /// `Upsilon(d)` if the point is in the field of view ([`CameraView::sees_ground`]), 0
    /// otherwise.
    #[inline]
    pub fn probability_in_view(&self, view: &CameraView, p_ne_m: &Vector2<f64>) -> f64 {
        if view.sees_ground(p_ne_m) {
            self.probability(view.distance_to_ground_m(p_ne_m), view.camera().focal_m)
        } else {
            0.0
        }
    }
}

/// [`DetectionModel`]'s `Upsilon(d)` at one focal length ([`DetectionModel::at_focal`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Upsilon {
    num: f64,
    gamma: f64,
    eps: f64,
    focal_m: f64,
}

impl Upsilon {
    /// Detection probability at 3D distance `d_m`; in `[0, 1]`.
    #[inline]
    pub fn probability(&self, d_m: f64) -> f64 {
        let den = 1.0 + (self.gamma * (d_m / self.focal_m - self.eps)).exp();
        (self.num / den).min(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const PAPER: DetectionModel = DetectionModel::PAPER;

    #[test]
    fn upsilon_by_hand() {
        assert_relative_eq!(PAPER.probability(0.0, 0.05), 1.0, epsilon = 1e-15);
        // d = 10 m, f = 50 mm: d/f = 200; (1 + e^-0.625) / (1 + e^-0.425).
        let expect = (1.0 + (-0.625f64).exp()) / (1.0 + (-0.425f64).exp());
        assert_relative_eq!(PAPER.probability(10.0, 0.05), expect, epsilon = 1e-15);
        assert_relative_eq!(expect, 0.928_340_475_393_585_6, epsilon = 1e-12);
        // d / f = eps: (1 + e^-0.625) / 2.
        assert_relative_eq!(
            PAPER.probability(31.25, 0.05),
            (1.0 + (-0.625f64).exp()) / 2.0,
            epsilon = 1e-15
        );
    }

    #[test]
    fn upsilon_decreases_and_stays_a_probability() {
        let mut last = 1.0;
        for k in 0..2000 {
            let p = PAPER.probability(k as f64, 0.02);
            assert!((0.0..=1.0).contains(&p));
            assert!(p <= last);
            last = p;
        }
        assert_eq!(PAPER.probability(1e9, 0.02), 0.0);
    }
}
