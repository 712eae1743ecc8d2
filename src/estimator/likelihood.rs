//! Measurement models as log-likelihoods of a ground position (north, east, metres).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::models::radio::MIN_DISTANCE_M;
use crate::models::{CameraView, DetectionModel, PathLoss};

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// `ln p(z | p)` for one kind of observation, evaluated at a candidate target position.
pub trait Likelihood {
    /// Log-likelihood of the observation if the target were at `p_ne_m` (may be `-inf`).
    fn log_likelihood(&self, p_ne_m: &Vector2<f64>) -> f64;

    /// The batch form the filter calls: `out[i] = log_likelihood(&(north[i], east[i]))` for
    /// every particle (the three slices have the same length). Overrides must return exactly
    /// what [`Likelihood::log_likelihood`] returns; they exist to keep per-observation constants
    /// and branches out of the per-particle loop.
    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        debug_assert!(north.len() == out.len() && east.len() == out.len());
        for ((o, &n), &e) in out.iter_mut().zip(north).zip(east) {
            *o = self.log_likelihood(&Vector2::new(n, e));
        }
    }

    /// `out[i] += log_likelihood(&(north[i], east[i]))` for every particle; see
    /// [`Likelihood::log_likelihoods`].
    #[inline(always)]
    fn add_log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        debug_assert!(north.len() == out.len() && east.len() == out.len());
        for ((o, &n), &e) in out.iter_mut().zip(north).zip(east) {
            *o += self.log_likelihood(&Vector2::new(n, e));
        }
    }
}

impl<L: Likelihood + ?Sized> Likelihood for &L {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        (**self).log_likelihood(p)
    }

    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        (**self).log_likelihoods(north, east, out);
    }

    #[inline(always)]
    fn add_log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        (**self).add_log_likelihoods(north, east, out);
    }
}

/// A missing observation carries no information: log-likelihood 0.
impl<L: Likelihood> Likelihood for Option<L> {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.as_ref().map_or(0.0, |l| l.log_likelihood(p))
    }

    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        match self {
            Some(l) => l.log_likelihoods(north, east, out),
            None => out.fill(0.0),
        }
    }

    #[inline(always)]
    fn add_log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        match self {
            Some(l) => l.add_log_likelihoods(north, east, out),
            // `x + 0.0`, as the per-particle form computes it (it differs from `x` for -0).
            None => out.iter_mut().for_each(|o| *o += 0.0),
        }
    }
}

/// Independent observations multiply (the paper's eq. bimodal_likelihood_radioVisual).
impl<A: Likelihood, B: Likelihood> Likelihood for (A, B) {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.0.log_likelihood(p) + self.1.log_likelihood(p)
    }

    /// `a + b` per particle, one observation at a time.
    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        self.0.log_likelihoods(north, east, out);
        self.1.add_log_likelihoods(north, east, out);
    }
}

/// Independent observations multiply.
impl<L: Likelihood> Likelihood for [L] {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        self.iter().map(|l| l.log_likelihood(p)).sum()
    }

    /// The same sum, `((-0 + l_0) + l_1) + ...`, one observation at a time.
    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        out.fill(-0.0);
        for l in self {
            l.add_log_likelihoods(north, east, out);
        }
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
    inv_d0_sq: f64,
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
            inv_d0_sq: 1.0 / (path_loss.d0_m * path_loss.d0_m),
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

impl RfLikelihood {
    /// `d^2 / d0^2` for the ground position (north, east), with `d` clamped below at
    /// [`MIN_DISTANCE_M`] as in [`PathLoss::rssi_dbm_from_sq`].
    #[inline(always)]
    fn distance_ratio_sq(&self, north: f64, east: f64) -> f64 {
        let dn = north - self.receiver_ned_m.x;
        let de = east - self.receiver_ned_m.y;
        let dd = self.receiver_ned_m.z;
        let d_sq = (dn * dn + de * de + dd * dd).max(MIN_DISTANCE_M * MIN_DISTANCE_M);
        // `d_sq / d0^2`, exactly so when d0 is a power of two (the paper's 1 m), else within
        // half an ulp: the multiplication is off the latency chain that a division is on.
        d_sq * self.inv_d0_sq
    }

    /// The log-likelihood given `log10(d^2 / d0^2)`: the path loss
    /// `r = kappa - 5 n log10(d^2 / d0^2)` ([`PathLoss::rssi_dbm_from_sq`]) and the Gaussian.
    #[inline(always)]
    fn given_log10_ratio(&self, log10_ratio: f64) -> f64 {
        let r = self.path_loss.kappa_dbm - 5.0 * self.path_loss.exponent * log10_ratio;
        let sq = (self.sum_z_sq - 2.0 * r * self.sum_z + self.count * r * r).max(0.0);
        -sq * self.inv_two_var - self.log_norm
    }

    /// The log-likelihood at ground position (north, east); `count > 0`.
    #[inline(always)]
    fn at(&self, north: f64, east: f64) -> f64 {
        self.given_log10_ratio(log10(self.distance_ratio_sq(north, east)))
    }

    /// `apply(&mut out[i], log-likelihood of particle i)` for every particle; `apply` either
    /// stores or adds, so that it may be given -0.0 first (nothing stored that stays, nothing
    /// added) and then the value.
    #[inline(always)]
    fn batch(&self, north: &[f64], east: &[f64], out: &mut [f64], apply: impl Fn(&mut f64, f64)) {
        debug_assert!(north.len() == out.len() && east.len() == out.len());
        if self.count == 0.0 {
            out.iter_mut().for_each(|o| apply(o, 0.0));
            return;
        }
        // Branch-free main loop (it vectorises); the rare ratios outside the normal range
        // (NaN positions, overflow) get -0.0 here and are redone with the general path
        // afterwards.
        let mut any_abnormal = false;
        for ((o, &n), &e) in out.iter_mut().zip(north).zip(east) {
            let x = self.distance_ratio_sq(n, e);
            let normal = is_normal_positive(x);
            any_abnormal |= !normal;
            let ll = self.given_log10_ratio(log10_normal(if normal { x } else { 1.0 }));
            apply(o, if normal { ll } else { -0.0 });
        }
        if any_abnormal {
            for ((o, &n), &e) in out.iter_mut().zip(north).zip(east) {
                if !is_normal_positive(self.distance_ratio_sq(n, e)) {
                    apply(o, self.at(n, e));
                }
            }
        }
    }
}

impl Likelihood for RfLikelihood {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        if self.count == 0.0 {
            return 0.0;
        }
        self.at(p.x, p.y)
    }

    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        self.batch(north, east, out, |o, ll| *o = ll);
    }

    #[inline(always)]
    fn add_log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        self.batch(north, east, out, |o, ll| *o += ll);
    }
}

/// Whether `x` is a positive normal finite number (the domain of [`log10_normal`]).
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&`, not `&&`: keep it branch-free
fn is_normal_positive(x: f64) -> bool {
    (x >= f64::MIN_POSITIVE) & (x <= f64::MAX)
}

/// `log10(x)`: [`log10_normal`] on its domain, the standard library elsewhere.
#[inline(always)]
fn log10(x: f64) -> f64 {
    if is_normal_positive(x) {
        log10_normal(x)
    } else {
        x.log10()
    }
}

/// `log10(x)` for a positive normal finite `x`, within 1 ulp; branch-free so that the RF loop
/// vectorises (the libm call is most of the cost of an RF update otherwise). The algorithm and
/// the coefficients are fdlibm's `e_log10.c` as revised in musl (Copyright (C) 1993 by Sun
/// Microsystems, Inc.: "Permission to use, copy, modify, and distribute this software is
/// freely granted, provided that this notice is preserved."): `x = 2^k (1 + f)` with
/// `1 + f` in `[sqrt(2)/2, sqrt(2))`, `log(1 + f)` from a minimax polynomial in
/// `s = f / (2 + f)`, and `k log10(2)` and `log(1 + f) / ln(10)` summed in extra precision.
#[inline(always)]
fn log10_normal(x: f64) -> f64 {
    const IVLN10_HI: f64 = f64::from_bits(0x3fdb_cb7b_1520_0000); // 4.34294481878168880939e-1
    const IVLN10_LO: f64 = f64::from_bits(0x3dbb_9438_ca9a_add5); // 2.50829467116452752298e-11
    const LOG10_2_HI: f64 = f64::from_bits(0x3fd3_4413_509f_6000); // 3.01029995663611771306e-1
    const LOG10_2_LO: f64 = f64::from_bits(0x3d59_fef3_11f1_2b36); // 3.69423907715893078616e-13
    const LG1: f64 = f64::from_bits(0x3fe5_5555_5555_5593); // 6.666666666666735130e-1
    const LG2: f64 = f64::from_bits(0x3fd9_9999_9997_fa04); // 3.999999999940941908e-1
    const LG3: f64 = f64::from_bits(0x3fd2_4924_9422_9359); // 2.857142874366239149e-1
    const LG4: f64 = f64::from_bits(0x3fcc_71c5_1d8e_78af); // 2.222219843214978396e-1
    const LG5: f64 = f64::from_bits(0x3fc7_4664_96cb_03de); // 1.818357216161805012e-1
    const LG6: f64 = f64::from_bits(0x3fc3_9a09_d078_c69f); // 1.531383769920937332e-1
    const LG7: f64 = f64::from_bits(0x3fc2_f112_df3e_5244); // 1.479819860511658591e-1

    // 2^52 + 1023: `from_bits(0x4330... | e) - K_BIAS` is the unbiased exponent `e - 1023`.
    const K_BIAS: f64 = 4_503_599_627_371_519.0;
    // Shift the mantissa range to [sqrt(2)/2, sqrt(2)): add 1 - 0x3fe6a09e (high words) so
    // that mantissas at or above sqrt(2) carry into the exponent.
    let ix = x
        .to_bits()
        .wrapping_add((0x3ff0_0000_u64 - 0x3fe6_a09e) << 32);
    let biased_k = ix >> 52;
    let dk = f64::from_bits(0x4330_0000_0000_0000 | biased_k) - K_BIAS;
    let m = f64::from_bits((ix & 0x000f_ffff_ffff_ffff) + (0x3fe6_a09e_u64 << 32));
    let f = m - 1.0;
    let hfsq = 0.5 * f * f;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG2 + w * (LG4 + w * LG6));
    let t2 = z * (LG1 + w * (LG3 + w * (LG5 + w * LG7)));
    let r = t2 + t1;
    // hi + lo = f - hfsq + s (hfsq + r) ~ log(1 + f), hi with the low 32 bits cleared.
    let hi = f64::from_bits((f - hfsq).to_bits() & 0xffff_ffff_0000_0000);
    let lo = f - hi - hfsq + s * (hfsq + r);
    let val_hi = hi * IVLN10_HI;
    let y = dk * LOG10_2_HI;
    let mut val_lo = dk * LOG10_2_LO + (lo + hi) * IVLN10_LO + lo * IVLN10_HI;
    let sum = y + val_hi;
    val_lo += (y - sum) + val_hi;
    val_lo + sum
}

/// Which visual likelihood a configuration selects (`visual_likelihood = "binary" | "pixel"`);
/// [`VisualLikelihoodKind::mode`] gives the [`VisualMode`] with its pixel noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisualLikelihoodKind {
    /// Detection probability only (the authors' code).
    #[default]
    Binary,
    /// Pixel Gaussian times detection probability (eq. likelihood_V).
    Pixel,
}

impl VisualLikelihoodKind {
    /// The likelihood to fuse, with the detector's pixel noise `sigma_px` for `Pixel`.
    pub fn mode(self, sigma_px: f64) -> VisualMode {
        match self {
            Self::Binary => VisualMode::Binary,
            Self::Pixel => VisualMode::Pixel { sigma_px },
        }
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

impl VisualLikelihood {
    /// Whether the ground point (north, east) is in the field of view, and its pixel
    /// coordinates (meaningless when it is not).
    #[inline(always)]
    fn fov(&self, north: f64, east: f64) -> (bool, Vector2<f64>) {
        let camera = self.view.camera();
        // In the FoV iff in front of the camera and `Camera::contains_px`. Spelt out with `&`
        // rather than `&&`: most particles fail one of the four bounds at random, and one
        // well-predicted branch on the conjunction is much cheaper than four unpredictable
        // ones (the result is the same).
        let (in_front, px) = match self.view.project_ground(&Vector2::new(north, east)) {
            Some(px) => (true, px),
            None => (false, Vector2::zeros()),
        };
        let in_fov = in_front
            & (px.x >= 0.0)
            & (px.x <= camera.width_px)
            & (px.y >= 0.0)
            & (px.y <= camera.height_px);
        (in_fov, px)
    }

    /// The log-likelihood outside the field of view.
    #[inline(always)]
    fn outside(&self) -> f64 {
        match self.observation {
            VisualObservation::Miss => 0.0,
            VisualObservation::Hit { .. } => f64::NEG_INFINITY,
        }
    }

    /// The log-likelihood at `p`, in the field of view at pixel `px`.
    #[inline(always)]
    fn inside(&self, p: &Vector2<f64>, px: Vector2<f64>) -> f64 {
        let upsilon = self.detection.probability(
            self.view.distance_to_ground_m(p),
            self.view.camera().focal_m,
        );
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

    /// `apply(out[i], log_likelihood(p_i))` for every particle, in blocks: first the FoV test
    /// of a block (branch-free, so it vectorises), then the few particles inside it.
    #[inline(always)]
    fn batch(&self, north: &[f64], east: &[f64], out: &mut [f64], apply: impl Fn(&mut f64, f64)) {
        debug_assert!(north.len() == out.len() && east.len() == out.len());
        const BLOCK: usize = 64;
        let outside = self.outside();
        for ((o, n), e) in out
            .chunks_mut(BLOCK)
            .zip(north.chunks(BLOCK))
            .zip(east.chunks(BLOCK))
        {
            let mut in_fov = [false; BLOCK];
            for ((f, &n), &e) in in_fov.iter_mut().zip(n).zip(e) {
                *f = self.fov(n, e).0;
            }
            for (((o, &n), &e), &f) in o.iter_mut().zip(n).zip(e).zip(&in_fov) {
                let ll = if f {
                    let (_, px) = self.fov(n, e);
                    self.inside(&Vector2::new(n, e), px)
                } else {
                    outside
                };
                apply(o, ll);
            }
        }
    }
}

impl Likelihood for VisualLikelihood {
    #[inline]
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        match self.fov(p.x, p.y) {
            (true, px) => self.inside(p, px),
            (false, _) => self.outside(),
        }
    }

    #[inline(always)]
    fn log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        self.batch(north, east, out, |o, ll| *o = ll);
    }

    #[inline(always)]
    fn add_log_likelihoods(&self, north: &[f64], east: &[f64], out: &mut [f64]) {
        self.batch(north, east, out, |o, ll| *o += ll);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::{Camera, Pose};
    use approx::assert_relative_eq;
    use nalgebra::Vector3;

    const PL: PathLoss = PathLoss::PAPER;
    const DET: DetectionModel = DetectionModel::PAPER;

    fn view() -> CameraView {
        let cam = Camera::paper(0.05);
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

    /// Distance in units in the last place (same sign, finite).
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn fast_log10_is_within_two_ulps_of_the_standard_library() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut xs: Vec<f64> = (0..200_000)
            .map(|_| 10f64.powf(rng.random_range(-300.0..300.0)))
            .collect();
        // Around 1 (where log10 is small), the sqrt(2) reduction boundary and powers of 2 and 10.
        xs.extend((0..20_000).map(|_| 1.0 + rng.random_range(-0.3..0.5)));
        xs.extend((0..2_000).map(|i| std::f64::consts::SQRT_2 * (1.0 + (i as f64 - 1e3) * 1e-15)));
        xs.extend((-1022..1023).map(|e| 2f64.powi(e)));
        xs.extend((-300..300).map(|e| 10f64.powi(e)));
        xs.extend([f64::MIN_POSITIVE, f64::MAX, 1e-6, 1.0]);
        for x in xs {
            let (fast, std) = (log10_normal(x), x.log10());
            if std == 0.0 {
                assert_eq!(fast, 0.0, "log10({x:e})");
            } else {
                // Both are within 1 ulp of the exact value.
                assert!(ulps(fast, std) <= 2, "log10({x:e}): {fast:e} vs {std:e}");
            }
        }
        // Outside the normal range the standard library answers.
        for x in [0.0, -0.0, 1e-310, -1.0, f64::INFINITY, f64::NAN] {
            let (a, b) = (log10(x), x.log10());
            assert!(
                a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                "{x:e}"
            );
        }
    }

    #[test]
    fn rf_agrees_with_the_path_loss_model() {
        // The likelihood evaluates `PathLoss::rssi_dbm_from_sq` with its own log10: the same
        // value to rounding.
        let pl = PathLoss {
            kappa_dbm: -41.3,
            exponent: 2.7,
            d0_m: 1.7,
        };
        let c = Vector3::new(3.0, -4.0, -10.0);
        let samples = [-60.0, -57.5, -71.2];
        let l = RfLikelihood::new(c, pl, 3.1, &samples);
        for i in -50..50 {
            for j in -50..50 {
                let p = Vector2::new(i as f64 * 3.7, j as f64 * 2.9);
                let d_sq = (p.x - c.x).powi(2) + (p.y - c.y).powi(2) + c.z * c.z;
                let r = pl.rssi_dbm_from_sq(d_sq);
                let expect = samples
                    .iter()
                    .map(|z| -(z - r).powi(2) / (2.0 * 3.1 * 3.1) - (3.1f64.ln() + LN_SQRT_2PI))
                    .sum::<f64>();
                assert_relative_eq!(l.log_likelihood(&p), expect, max_relative = 1e-12);
            }
        }
    }

    /// Positions around and inside the footprint of `view`, and some pathological ones.
    fn positions(view: &CameraView) -> (Vec<f64>, Vec<f64>) {
        let c = view.position_ned_m();
        let (mut north, mut east) = (Vec::new(), Vec::new());
        for i in -60..=60 {
            for j in -60..=60 {
                north.push(c.x + i as f64 * 0.37);
                east.push(c.y + j as f64 * 0.41);
            }
        }
        for (n, e) in [
            (f64::NAN, 0.0),
            (0.0, f64::NAN),
            (f64::INFINITY, 0.0),
            (-1e200, 1e200),
            (c.x, c.y),
        ] {
            north.push(n);
            east.push(e);
        }
        (north, east)
    }

    /// The batch forms return exactly what the per-particle form does.
    fn assert_batch_matches<L: Likelihood + ?Sized>(l: &L, north: &[f64], east: &[f64]) {
        let same = |a: f64, b: f64| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        let mut out = vec![f64::NAN; north.len()];
        l.log_likelihoods(north, east, &mut out);
        let init: Vec<f64> = (0..north.len()).map(|i| (i % 7) as f64 - 3.5).collect();
        let mut added = init.clone();
        l.add_log_likelihoods(north, east, &mut added);
        for i in 0..north.len() {
            let p = Vector2::new(north[i], east[i]);
            let one = l.log_likelihood(&p);
            assert!(same(out[i], one), "{p:?}: {} vs {one}", out[i]);
            assert!(
                same(added[i], init[i] + one),
                "{p:?}: {} vs {}",
                added[i],
                init[i] + one
            );
        }
    }

    #[test]
    fn batch_forms_match_the_per_particle_form() {
        let cam = Camera::paper(0.05);
        let hit = VisualObservation::Hit {
            u_px: 120.0,
            v_px: 170.0,
        };
        for (pan, tilt) in [(0.0, 0.0), (0.2, -0.3), (-0.5, 0.4), (1.2, 0.3)] {
            let pose = Pose {
                c_ne_m: Vector2::new(2.0, -1.0),
                pan_rad: pan,
                tilt_rad: tilt,
            };
            let view = CameraView::from_pose(cam, &pose, 10.0);
            let (north, east) = positions(&view);
            let c = view.position_ned_m();
            let rf = RfLikelihood::new(c, PL, 3.5, &[-58.0]);
            let rf3 = RfLikelihood::new(c, PL, 2.0, &[-58.0, -61.0, -49.0]);
            let rf0 = RfLikelihood::new(c, PL, 3.5, &[]);
            let miss =
                VisualLikelihood::new(view, DET, VisualObservation::Miss, VisualMode::Binary);
            let bin = VisualLikelihood::new(view, DET, hit, VisualMode::Binary);
            let pix = VisualLikelihood::new(view, DET, hit, VisualMode::Pixel { sigma_px: 3.0 });
            assert_batch_matches(&rf, &north, &east);
            assert_batch_matches(&rf3, &north, &east);
            assert_batch_matches(&rf0, &north, &east);
            assert_batch_matches(&miss, &north, &east);
            assert_batch_matches(&bin, &north, &east);
            assert_batch_matches(&pix, &north, &east);
            assert_batch_matches(&(Some(rf), Some(miss)), &north, &east);
            assert_batch_matches(&(None::<RfLikelihood>, Some(pix)), &north, &east);
            assert_batch_matches(&(Some(rf3), None::<VisualLikelihood>), &north, &east);
            assert_batch_matches(&((rf, bin), &[rf3, rf][..]), &north, &east);
            assert_batch_matches(&[rf, rf3, rf0][..], &north, &east);
            assert_batch_matches(&(rf, &pix as &dyn Likelihood), &north, &east);
        }
    }
}
