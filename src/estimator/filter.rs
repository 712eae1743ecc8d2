//! SIR particle filter in the log domain (`docs/models.md`).

use nalgebra::{Matrix2, Vector2};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::likelihood::Likelihood;
use crate::models::Gaussian2;

/// Filter parameters that are not models.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterConfig {
    /// Number of particles `N_s` (>= 1, e.g. 300).
    pub particles: usize,
    /// Resample when `N_eff < resample_threshold * N` (in `[0, 1]`, e.g. 0.5).
    pub resample_threshold: f64,
    /// If set, add this to every normalised-then-reweighted weight before normalising, as the
    /// authors' code does with 1e-300. `None` (the default) keeps the plain Bayes update and
    /// re-initialises from the prior if every weight vanishes.
    #[serde(default)]
    pub weight_floor: Option<f64>,
}

/// A configuration the filter cannot run with.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FilterError {
    /// Zero particles.
    #[error("the filter needs at least one particle")]
    NoParticles,
    /// A threshold outside `[0, 1]`.
    #[error("resample_threshold {0} is outside [0, 1]")]
    BadThreshold(f64),
    /// A floor that is not a positive finite number.
    #[error("weight_floor {0} must be positive and finite")]
    BadFloor(f64),
}

/// The belief summarised for the controller and for telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    /// Highest-weight particle (the first one on ties), NED north/east metres.
    pub map_ne_m: Vector2<f64>,
    /// Weighted mean, NED north/east metres.
    pub mean_ne_m: Vector2<f64>,
    /// Weighted covariance, m^2.
    pub cov_m2: Matrix2<f64>,
    /// Effective sample size `1 / sum w^2`, in `[1, N]`.
    pub n_eff: f64,
}

/// Which point of an [`Estimate`] the controller follows (`estimate = "map" | "mean"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimateKind {
    /// The highest-weight particle (the authors' choice).
    #[default]
    Map,
    /// The weighted mean.
    Mean,
}

impl Estimate {
    /// The point `kind` selects.
    pub fn point(&self, kind: EstimateKind) -> Vector2<f64> {
        match kind {
            EstimateKind::Map => self.map_ne_m,
            EstimateKind::Mean => self.mean_ne_m,
        }
    }
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateOutcome {
    /// The weights were updated and normalised.
    Updated,
    /// Every weight vanished (an observation impossible under the belief): the particles were
    /// re-drawn from the prior.
    Reinitialised,
}

/// Counters of what the filter has done since it was built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct FilterStats {
    /// Updates applied.
    pub updates: u64,
    /// Resampling steps.
    pub resamples: u64,
    /// Re-initialisations from the prior after total weight underflow.
    pub reinitialisations: u64,
}

/// Particle filter over the target's planar position: particles as structure of arrays, weights
/// as normalised logarithms.
#[derive(Debug, Clone)]
pub struct ParticleFilter {
    north: Vec<f64>,
    east: Vec<f64>,
    log_w: Vec<f64>,
    prior: Gaussian2,
    process: Gaussian2,
    config: FilterConfig,
    n_eff: f64,
    stats: FilterStats,
    // Scratch buffers reused every step.
    w: Vec<f64>,
    idx: Vec<usize>,
    tmp: Vec<f64>,
    tmp_east: Vec<f64>,
}

impl ParticleFilter {
    /// A filter with `config.particles` particles drawn from `prior`, equal weights, moving by
    /// `process` every predict.
    pub fn new<R: Rng + ?Sized>(
        config: FilterConfig,
        prior: Gaussian2,
        process: Gaussian2,
        rng: &mut R,
    ) -> Result<Self, FilterError> {
        if config.particles == 0 {
            return Err(FilterError::NoParticles);
        }
        if !(0.0..=1.0).contains(&config.resample_threshold) {
            return Err(FilterError::BadThreshold(config.resample_threshold));
        }
        if let Some(f) = config.weight_floor {
            if !(f.is_finite() && f > 0.0) {
                return Err(FilterError::BadFloor(f));
            }
        }
        let n = config.particles;
        let mut filter = Self {
            north: vec![0.0; n],
            east: vec![0.0; n],
            log_w: vec![0.0; n],
            prior,
            process,
            config,
            n_eff: n as f64,
            stats: FilterStats::default(),
            w: vec![0.0; n],
            idx: vec![0; n],
            tmp: vec![0.0; n],
            tmp_east: vec![0.0; n],
        };
        filter.reinitialise(rng);
        Ok(filter)
    }

    /// Re-draw every particle from the prior with equal weights.
    pub fn reinitialise<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        let n = self.len();
        let log_uniform = -(n as f64).ln();
        for i in 0..n {
            let p = self.prior.sample(rng);
            self.north[i] = p.x;
            self.east[i] = p.y;
        }
        self.log_w.fill(log_uniform);
        self.w.fill(1.0 / n as f64);
        self.n_eff = n as f64;
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.north.len()
    }

    /// Always false: a filter has at least one particle.
    pub fn is_empty(&self) -> bool {
        self.north.is_empty()
    }

    /// Particle positions (north, east), metres.
    pub fn particles(&self) -> (&[f64], &[f64]) {
        (&self.north, &self.east)
    }

    /// Normalised log-weights.
    pub fn log_weights(&self) -> &[f64] {
        &self.log_w
    }

    /// Normalised weights.
    pub fn weights(&self) -> &[f64] {
        &self.w
    }

    /// Counters.
    pub fn stats(&self) -> FilterStats {
        self.stats
    }

    /// The prior the filter re-initialises from.
    pub fn prior(&self) -> &Gaussian2 {
        &self.prior
    }

    /// Replace particles and weights (tests, warm starts). Weights need not be normalised;
    /// they are normalised here. Lengths must equal [`ParticleFilter::len`].
    pub fn set_particles(&mut self, north: &[f64], east: &[f64], weights: &[f64]) {
        assert!(
            north.len() == self.len() && east.len() == self.len() && weights.len() == self.len()
        );
        self.north.copy_from_slice(north);
        self.east.copy_from_slice(east);
        for (l, w) in self.log_w.iter_mut().zip(weights) {
            *l = w.ln();
        }
        self.normalise();
    }

    /// Prediction (eq. prediction): every particle takes one step of the process model.
    pub fn predict<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        let process = self.process;
        for (n, e) in self.north.iter_mut().zip(self.east.iter_mut()) {
            let z = Vector2::new(StandardNormal.sample(rng), StandardNormal.sample(rng));
            let step = process.transform(z);
            *n += step.x;
            *e += step.y;
        }
    }

    /// Update (eq. update): `w_i <- w_i p(z | p_i)`, then normalise. If every weight vanishes
    /// the particles are re-drawn from the prior and [`UpdateOutcome::Reinitialised`] is
    /// returned; the weights are never NaN.
    pub fn update<L: Likelihood + ?Sized, R: Rng + ?Sized>(
        &mut self,
        likelihood: &L,
        rng: &mut R,
    ) -> UpdateOutcome {
        self.stats.updates += 1;
        if self.reweight(likelihood) {
            UpdateOutcome::Updated
        } else {
            self.stats.reinitialisations += 1;
            self.reinitialise(rng);
            UpdateOutcome::Reinitialised
        }
    }

    /// `log_w += ln p(z | p_i)` (a NaN likelihood counts as impossible), the optional floor,
    /// then [`ParticleFilter::normalise`]; false if every weight vanished.
    ///
    /// On x86-64 CPUs with AVX2 the same code runs compiled for AVX2 (twice the vector width of
    /// the SSE2 baseline). Both compilations perform the same IEEE operations in the same order
    /// (no contraction into fused multiply-adds), so the results are identical.
    fn reweight<L: Likelihood + ?Sized>(&mut self, likelihood: &L) -> bool {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.reweight_avx2(likelihood) };
        }
        self.reweight_portable(likelihood)
    }

    /// [`ParticleFilter::reweight_portable`] compiled with AVX2 enabled.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn reweight_avx2<L: Likelihood + ?Sized>(&mut self, likelihood: &L) -> bool {
        self.reweight_portable(likelihood)
    }

    /// See [`ParticleFilter::reweight`].
    #[inline(always)]
    fn reweight_portable<L: Likelihood + ?Sized>(&mut self, likelihood: &L) -> bool {
        let ll = &mut self.tmp[..];
        likelihood.log_likelihoods(&self.north, &self.east, ll);
        match self.config.weight_floor.map(f64::ln) {
            None => {
                for (l, &ll) in self.log_w.iter_mut().zip(&*ll) {
                    *l += sanitise(ll);
                }
            }
            Some(ln_floor) => {
                // Where the floor cannot change the weight (see `floor_is_negligible`), skip
                // `log_add_exp`: a branch-free pass, then the others.
                let mut any_floored = false;
                for (l, &ll) in self.log_w.iter_mut().zip(&*ll) {
                    *l += sanitise(ll);
                    any_floored |= !floor_is_negligible(*l, ln_floor);
                }
                if any_floored {
                    for l in self.log_w.iter_mut() {
                        if !floor_is_negligible(*l, ln_floor) {
                            *l = log_add_exp(*l, ln_floor);
                        }
                    }
                }
            }
        }
        let max = max_of(&self.log_w);
        self.normalise_with_max(max)
    }

    /// Normalise the log-weights (log-sum-exp), fill the linear weights and `N_eff`.
    /// Returns false if the total weight is zero or not finite.
    fn normalise(&mut self) -> bool {
        self.normalise_with_max(max_of(&self.log_w))
    }

    /// [`ParticleFilter::normalise`] given `max`, the maximum of the log-weights.
    #[inline(always)]
    fn normalise_with_max(&mut self, max: f64) -> bool {
        if !max.is_finite() {
            return false;
        }
        // `w = exp(l - max)`: branch-free (it vectorises) on the range where `exp_in_range`
        // holds; the rest (underflow to subnormals or zero, NaN) by the standard library.
        let mut any_outside = false;
        for (w, l) in self.w.iter_mut().zip(&self.log_w) {
            let x = l - max;
            let inside = in_exp_range(x);
            any_outside |= !inside;
            *w = exp_in_range(if inside { x } else { 0.0 });
        }
        if any_outside {
            for (w, l) in self.w.iter_mut().zip(&self.log_w) {
                let x = l - max;
                if !in_exp_range(x) {
                    *w = x.exp();
                }
            }
        }
        // Plain left-to-right sums: `N_eff` is compared with thresholds, and equal weights must
        // give exactly the `N_eff` they always gave.
        let mut sum = 0.0;
        for w in &self.w {
            sum += *w;
        }
        let inv = 1.0 / sum;
        let log_total = max + sum.ln();
        let mut sum_sq = 0.0;
        for w in self.w.iter_mut() {
            *w *= inv;
            sum_sq += *w * *w;
        }
        for l in self.log_w.iter_mut() {
            *l -= log_total;
        }
        self.n_eff = 1.0 / sum_sq;
        true
    }

    /// Effective sample size `1 / sum w_i^2`.
    pub fn n_eff(&self) -> f64 {
        self.n_eff
    }

    /// Systematic resampling when `N_eff < threshold * N`; returns whether it resampled.
    pub fn resample_if_needed<R: Rng + ?Sized>(&mut self, rng: &mut R) -> bool {
        let n = self.len();
        if self.n_eff >= self.config.resample_threshold * n as f64 {
            return false;
        }
        self.resample(rng);
        true
    }

    /// Systematic resampling: N copies in order of the source index, then equal weights.
    ///
    /// Exactly [`super::systematic_resample`]: the points `u_k` (`u_0 ~ U[0, 1/N)`,
    /// `u_{k+1} = u_k + 1/N`) and the running sums `C_i` of the weights are accumulated in
    /// the same order, and point `k` takes the first source `i` with `u_k <= C_i` (the last
    /// source if none). Instead of one data-dependent branch per point (mostly
    /// mispredicted), each source finds `m_i = #{k : u_k <= C_i}` from an estimate that is
    /// corrected against the stored points, and marks where its copies start.
    pub fn resample<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        let n = self.len();
        let step = 1.0 / n as f64;
        let u0 = rng.random::<f64>() * step;
        // The points, in the output buffer (free until the gather below).
        let points = &mut self.tmp[..];
        let mut u = u0;
        for p in points.iter_mut() {
            *p = u;
            u += step;
        }
        // Source i's copies are the points [m_{i-1}, m_i); mark each start with the source
        // (a later source with no copies overwrites an earlier one at the same start).
        self.idx.clear();
        self.idx.resize(n, 0);
        let nf = n as f64;
        let mut cumulative = 0.0;
        let mut start = 0;
        for (i, &w) in self.w.iter().enumerate() {
            cumulative += w;
            let end = if i + 1 == n {
                n
            } else {
                // Estimate from u_k ~ u0 + k / N, then correct (rarely needed).
                let mut m = (((cumulative - u0) * nf) as usize).saturating_add(1).min(n);
                while m < n && points[m] <= cumulative {
                    m += 1;
                }
                while m > 0 && points[m - 1] > cumulative {
                    m -= 1;
                }
                m
            };
            if start < n {
                self.idx[start] = i;
            }
            start = end;
        }
        if cumulative.is_nan() {
            // NaN weights (only from NaN weights given to `set_particles`): the comparisons
            // above are meaningless, run the reference loop with the same points.
            let mut cumulative = self.w[0];
            let mut i = 0;
            for (k, mark) in self.idx.iter_mut().enumerate() {
                while points[k] > cumulative && i + 1 < n {
                    i += 1;
                    cumulative += self.w[i];
                }
                *mark = i;
            }
        }
        // Carry each mark over its copies and gather.
        let mut source = 0;
        for ((&mark, tn), te) in self
            .idx
            .iter()
            .zip(self.tmp.iter_mut())
            .zip(self.tmp_east.iter_mut())
        {
            source = source.max(mark);
            *tn = self.north[source];
            *te = self.east[source];
        }
        std::mem::swap(&mut self.north, &mut self.tmp);
        std::mem::swap(&mut self.east, &mut self.tmp_east);
        self.log_w.fill(-(n as f64).ln());
        self.w.fill(1.0 / n as f64);
        self.n_eff = n as f64;
        self.stats.resamples += 1;
    }

    /// MAP (highest weight, first index on ties), weighted mean and covariance, `N_eff`.
    pub fn estimate(&self) -> Estimate {
        let mut best = 0;
        let mut mean = Vector2::zeros();
        for i in 0..self.len() {
            if self.log_w[i] > self.log_w[best] {
                best = i;
            }
            mean += self.w[i] * Vector2::new(self.north[i], self.east[i]);
        }
        let mut cov = Matrix2::zeros();
        for i in 0..self.len() {
            let d = Vector2::new(self.north[i], self.east[i]) - mean;
            cov += self.w[i] * d * d.transpose();
        }
        Estimate {
            map_ne_m: Vector2::new(self.north[best], self.east[best]),
            mean_ne_m: mean,
            cov_m2: cov,
            n_eff: self.n_eff,
        }
    }

    /// One frame: predict, update with `likelihood`, resample if needed, estimate.
    pub fn step<L: Likelihood + ?Sized, R: Rng + ?Sized>(
        &mut self,
        likelihood: &L,
        rng: &mut R,
    ) -> (Estimate, UpdateOutcome) {
        self.predict(rng);
        let outcome = self.update(likelihood, rng);
        self.resample_if_needed(rng);
        (self.estimate(), outcome)
    }
}

/// The largest element ignoring NaNs (`-inf` if none), as `fold(-inf, f64::max)`; with four
/// independent running maxima, so that it vectorises. The maximum does not depend on the
/// order (up to the sign of a zero maximum, which the normalisation does not see).
#[inline(always)]
fn max_of(xs: &[f64]) -> f64 {
    let mut m = [f64::NEG_INFINITY; 4];
    let chunks = xs.chunks_exact(4);
    let rest = chunks.remainder();
    for c in chunks {
        for (m, &x) in m.iter_mut().zip(c) {
            *m = m.max(x);
        }
    }
    let mut max = m[0].max(m[1]).max(m[2].max(m[3]));
    for &x in rest {
        max = max.max(x);
    }
    max
}

/// A NaN log-likelihood is treated as "impossible" rather than poisoning every weight.
#[inline(always)]
fn sanitise(ll: f64) -> f64 {
    if ll.is_nan() {
        f64::NEG_INFINITY
    } else {
        ll
    }
}

/// Whether `log_add_exp(l, ln_floor) == l` exactly, by a cheap sufficient test: if
/// `l - ln_floor > 40` then `e^(ln_floor - l) < 4.3e-18`, less than half an ulp of any
/// `|l| >= 1`, so `l + ln_1p(e^(ln_floor - l))` rounds to `l`.
#[inline(always)]
fn floor_is_negligible(l: f64, ln_floor: f64) -> bool {
    (l - ln_floor > 40.0) & (l.abs() >= 1.0)
}

/// Whether [`exp_in_range`] applies to `x`.
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&`, not `&&`: keep it branch-free
fn in_exp_range(x: f64) -> bool {
    (x >= -708.0) & (x <= 709.0)
}

/// `e^x` for `x` in `[-708, 709]` (normal results), within 1 ulp; branch-free so that the
/// normalisation loop vectorises (the libm call dominates it otherwise). The algorithm and the
/// coefficients are fdlibm's `e_exp.c` (Copyright (C) 2004 by Sun Microsystems, Inc.:
/// "Permission to use, copy, modify, and distribute this software is freely granted, provided
/// that this notice is preserved."): `x = k ln2 + r`, `|r| <= ln2 / 2`, `e^r` from a rational
/// approximation, then scaled by `2^k`.
#[inline(always)]
fn exp_in_range(x: f64) -> f64 {
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // 6.93147180369123816490e-1
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // 1.90821492927058770002e-10
    const INV_LN2: f64 = f64::from_bits(0x3ff7_1547_652b_82fe); // 1.44269504088896338700
    const P1: f64 = f64::from_bits(0x3fc5_5555_5555_553e); // 1.66666666666666019037e-1
    const P2: f64 = f64::from_bits(0xbf66_c16c_16be_bd93); // -2.77777777770155933842e-3
    const P3: f64 = f64::from_bits(0x3f11_566a_af25_de2c); // 6.61375632143793436117e-5
    const P4: f64 = f64::from_bits(0xbebb_bd41_c5d2_6bf1); // -1.65339022054652515390e-6
    const P5: f64 = f64::from_bits(0x3e66_3769_72be_a4d0); // 4.13813679705723846039e-8

    // 1.5 * 2^52: adding it rounds to an integer k held in the low mantissa bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let k_shifted = x * INV_LN2 + SHIFT;
    let k = k_shifted - SHIFT;
    let hi = x - k * LN2_HI; // k * LN2_HI is exact: LN2_HI has 32 trailing zero bits
    let lo = k * LN2_LO;
    let r = hi - lo;
    let t = r * r;
    let c = r - t * (P1 + t * (P2 + t * (P3 + t * (P4 + t * P5))));
    let y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    // 2^k from the bits of k_shifted (0x4338... + k): (k + 1023) << 52.
    let scale = f64::from_bits(k_shifted.to_bits().wrapping_add(1023) << 52);
    y * scale
}

/// `ln(e^a + e^b)` without overflow.
#[inline]
fn log_add_exp(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a > b { (a, b) } else { (b, a) };
    if lo == f64::NEG_INFINITY {
        return hi;
    }
    hi + (lo - hi).exp().ln_1p()
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    struct Fixed(Vec2Fn);
    type Vec2Fn = fn(&Vector2<f64>) -> f64;
    impl Likelihood for Fixed {
        fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
            (self.0)(p)
        }
    }

    fn filter(n: usize, floor: Option<f64>) -> (ParticleFilter, ChaCha8Rng) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let prior = Gaussian2::isotropic(Vector2::new(0.0, 0.0), 10.0).unwrap();
        let process = Gaussian2::isotropic(Vector2::zeros(), 1.0).unwrap();
        let config = FilterConfig {
            particles: n,
            resample_threshold: 0.5,
            weight_floor: floor,
        };
        let f = ParticleFilter::new(config, prior, process, &mut rng).unwrap();
        (f, rng)
    }

    #[test]
    fn update_is_bayes_rule_by_hand() {
        let (mut f, mut rng) = filter(3, None);
        f.set_particles(&[0.0, 1.0, 2.0], &[0.0; 3], &[0.2, 0.3, 0.5]);
        // Likelihood e^{-x}: posterior proportional to 0.2, 0.3/e, 0.5/e^2.
        f.update(&Fixed(|p| -p.x), &mut rng);
        let raw = [0.2, 0.3 * (-1f64).exp(), 0.5 * (-2f64).exp()];
        let total: f64 = raw.iter().sum();
        for (w, r) in f.weights().iter().zip(raw) {
            assert_relative_eq!(*w, r / total, epsilon = 1e-12);
        }
        let sum_sq: f64 = raw.iter().map(|r| (r / total).powi(2)).sum();
        assert_relative_eq!(f.n_eff(), 1.0 / sum_sq, epsilon = 1e-12);
        let est = f.estimate();
        assert_eq!(est.map_ne_m, Vector2::new(0.0, 0.0));
        let mean: f64 = raw
            .iter()
            .enumerate()
            .map(|(i, r)| i as f64 * r / total)
            .sum();
        assert_relative_eq!(est.mean_ne_m.x, mean, epsilon = 1e-12);
    }

    #[test]
    fn weight_floor_is_added_before_normalising() {
        let (mut f, mut rng) = filter(2, Some(1e-300));
        f.set_particles(&[0.0, 1.0], &[0.0; 2], &[0.5, 0.5]);
        // Second particle impossible: weights 0.5 + 1e-300 and 0 + 1e-300.
        let out = f.update(
            &Fixed(|p| if p.x > 0.5 { f64::NEG_INFINITY } else { 0.0 }),
            &mut rng,
        );
        assert_eq!(out, UpdateOutcome::Updated);
        assert_relative_eq!(
            f.log_weights()[1],
            (1e-300f64).ln() - 0.5f64.ln(),
            epsilon = 1e-9
        );
        // Everything impossible: every weight is the floor, so they become equal.
        f.update(&Fixed(|_| f64::NEG_INFINITY), &mut rng);
        assert_relative_eq!(f.weights()[0], 0.5, epsilon = 1e-12);
        assert_eq!(f.stats().reinitialisations, 0);
    }

    #[test]
    fn total_underflow_reinitialises_from_the_prior_without_nan() {
        let (mut f, mut rng) = filter(500, None);
        let out = f.update(&Fixed(|_| f64::NEG_INFINITY), &mut rng);
        assert_eq!(out, UpdateOutcome::Reinitialised);
        assert_eq!(f.stats().reinitialisations, 1);
        assert!(f.weights().iter().all(|w| (w - 1.0 / 500.0).abs() < 1e-15));
        let est = f.estimate();
        assert!(est.mean_ne_m.iter().all(|x| x.is_finite()));
        // Also NaN likelihoods (treated as impossible) and huge ones.
        assert_eq!(
            f.update(&Fixed(|_| f64::NAN), &mut rng),
            UpdateOutcome::Reinitialised
        );
        assert_eq!(
            f.update(&Fixed(|p| 1e300 * p.x.signum()), &mut rng),
            UpdateOutcome::Updated
        );
        assert!(f.weights().iter().all(|w| w.is_finite()));
    }

    #[test]
    fn map_takes_the_first_index_on_ties() {
        let (mut f, mut rng) = filter(4, None);
        f.set_particles(&[5.0, 6.0, 7.0, 8.0], &[0.0; 4], &[0.1, 0.4, 0.4, 0.1]);
        assert_eq!(f.estimate().map_ne_m.x, 6.0);
        f.resample(&mut rng);
        // After resampling all weights are equal: the MAP is particle 0.
        let (n, _) = f.particles();
        assert_eq!(f.estimate().map_ne_m.x, n[0]);
    }

    #[test]
    fn resamples_only_below_threshold() {
        let (mut f, mut rng) = filter(4, None);
        f.set_particles(&[0.0, 1.0, 2.0, 3.0], &[0.0; 4], &[0.25; 4]);
        assert!(!f.resample_if_needed(&mut rng));
        f.set_particles(
            &[0.0, 1.0, 2.0, 3.0],
            &[0.97, 0.01, 0.01, 0.01],
            &[0.97, 0.01, 0.01, 0.01],
        );
        assert!(f.n_eff() < 2.0);
        assert!(f.resample_if_needed(&mut rng));
        assert_eq!(f.stats().resamples, 1);
        assert_eq!(f.n_eff(), 4.0);
    }

    #[test]
    fn predict_moves_by_the_process_model() {
        let (mut f, mut rng) = filter(20_000, None);
        let (n0, e0) = (f.particles().0.to_vec(), f.particles().1.to_vec());
        f.predict(&mut rng);
        let (n1, e1) = f.particles();
        let dn: Vec<f64> = n1.iter().zip(&n0).map(|(a, b)| a - b).collect();
        let de: Vec<f64> = e1.iter().zip(&e0).map(|(a, b)| a - b).collect();
        let var = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64;
        // Unit variance; SE sqrt(2 / 2e4) = 0.01; 5 SE.
        assert!((var(&dn) - 1.0).abs() < 0.05 && (var(&de) - 1.0).abs() < 0.05);
    }

    #[test]
    fn fast_exp_is_within_one_ulp_of_the_standard_library() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut xs: Vec<f64> = (0..200_000)
            .map(|_| rng.random_range(-708.0..709.0))
            .collect();
        xs.extend((0..20_000).map(|_| rng.random_range(-1.0..1.0)));
        xs.extend((0..20_000).map(|_| rng.random_range(-1e-9..1e-9)));
        // Half-integer multiples of ln 2, where the reduction switches k.
        xs.extend((-2040..2040).map(|k| k as f64 * 0.5 * std::f64::consts::LN_2));
        xs.extend([-708.0, 709.0, 0.0, -0.0]);
        for x in xs {
            assert!(in_exp_range(x));
            let (fast, std) = (exp_in_range(x), x.exp());
            let ulps = (fast.to_bits() as i64 - std.to_bits() as i64).unsigned_abs();
            assert!(ulps <= 1, "exp({x:e}): {fast:e} vs {std:e}");
        }
        assert!(!in_exp_range(-708.5) && !in_exp_range(f64::NAN) && !in_exp_range(710.0));
    }

    #[test]
    fn negligible_floor_is_exactly_a_no_op() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for floor in [1e-300f64, 1e-30, 1e-3] {
            let ln_floor = floor.ln();
            for _ in 0..200_000 {
                let l = rng.random_range(-800.0..50.0) * rng.random::<f64>().powi(3);
                if floor_is_negligible(l, ln_floor) {
                    assert_eq!(log_add_exp(l, ln_floor).to_bits(), l.to_bits(), "{l:e}");
                }
            }
        }
    }

    #[test]
    fn resample_is_systematic_resample() {
        use crate::estimator::systematic_resample;
        use rand::{Rng, RngCore};
        let mut wrng = ChaCha8Rng::seed_from_u64(8);
        for n in [1usize, 2, 3, 7, 64, 1000, 4099] {
            for case in 0..7 {
                let (mut f, _) = filter(n, None);
                let north: Vec<f64> = (0..n).map(|i| i as f64).collect();
                let east: Vec<f64> = (0..n).map(|i| -(i as f64) - 0.5).collect();
                let weights: Vec<f64> = (0..n)
                    .map(|i| match case {
                        0 => 1.0,
                        1 => wrng.random::<f64>(),
                        2 if i % 5 == 0 => wrng.random::<f64>() + 1e-9,
                        2 => 0.0,
                        3 => (-wrng.random::<f64>() * 60.0).exp(),
                        4 if i + 1 == n => 1.0,
                        4 => 1e-300,
                        5 => f64::from(u8::from(i == 0)),
                        _ => f64::NAN,
                    })
                    .collect();
                f.set_particles(&north, &east, &weights);
                let w = f.weights().to_vec();
                let mut r1 = ChaCha8Rng::seed_from_u64(100 + case);
                let mut r2 = r1.clone();
                let mut idx = Vec::new();
                systematic_resample(&w, &mut r1, &mut idx);
                f.resample(&mut r2);
                let (rn, re) = f.particles();
                for (k, &i) in idx.iter().enumerate() {
                    assert_eq!(rn[k], north[i], "n {n} case {case} k {k}");
                    assert_eq!(re[k], east[i], "n {n} case {case} k {k}");
                }
                assert_eq!(r1.next_u64(), r2.next_u64(), "same draws");
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_and_portable_updates_agree_bit_for_bit() {
        use crate::estimator::{RfLikelihood, VisualLikelihood, VisualMode, VisualObservation};
        use crate::models::{Camera, CameraView, DetectionModel, PathLoss, Pose};
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let cam = Camera {
            width_px: 300.0,
            height_px: 300.0,
            pixel_pitch_m: 0.25e-3,
            focal_m: 0.05,
        };
        let pose = Pose {
            c_ne_m: Vector2::new(1.0, 2.0),
            pan_rad: 0.2,
            tilt_rad: -0.3,
        };
        let view = CameraView::from_pose(cam, &pose, 10.0);
        let rf = RfLikelihood::new(view.position_ned_m(), PathLoss::PAPER, 3.5, &[-57.0]);
        let vis = VisualLikelihood::new(
            view,
            DetectionModel::PAPER,
            VisualObservation::Miss,
            VisualMode::Binary,
        );
        for floor in [None, Some(1e-300)] {
            let (mut a, _) = filter(10_001, floor);
            let mut b = a.clone();
            for _ in 0..3 {
                assert!(a.reweight(&(Some(rf), Some(vis))));
                assert!(b.reweight_portable(&(Some(rf), Some(vis))));
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(a.log_weights()), bits(b.log_weights()));
                assert_eq!(bits(a.weights()), bits(b.weights()));
                assert_eq!(a.n_eff().to_bits(), b.n_eff().to_bits());
            }
        }
    }
}
