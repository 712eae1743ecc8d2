//! SIR particle filter in the log domain (DESIGN §4).

use nalgebra::{Matrix2, Vector2};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::likelihood::Likelihood;
use super::resample::systematic_resample;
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
            idx: Vec::with_capacity(n),
            tmp: vec![0.0; n],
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
        for i in 0..self.north.len() {
            let p = Vector2::new(self.north[i], self.east[i]);
            let ll = likelihood.log_likelihood(&p);
            // A NaN likelihood is treated as "impossible" rather than poisoning every weight.
            self.log_w[i] += if ll.is_nan() { f64::NEG_INFINITY } else { ll };
        }
        if let Some(floor) = self.config.weight_floor {
            let ln_floor = floor.ln();
            for l in &mut self.log_w {
                *l = log_add_exp(*l, ln_floor);
            }
        }
        if self.normalise() {
            UpdateOutcome::Updated
        } else {
            self.stats.reinitialisations += 1;
            self.reinitialise(rng);
            UpdateOutcome::Reinitialised
        }
    }

    /// Normalise the log-weights (log-sum-exp), fill the linear weights and `N_eff`.
    /// Returns false if the total weight is zero or not finite.
    fn normalise(&mut self) -> bool {
        let max = self.log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !max.is_finite() {
            return false;
        }
        let mut sum = 0.0;
        for (w, l) in self.w.iter_mut().zip(&self.log_w) {
            *w = (l - max).exp();
            sum += *w;
        }
        let inv = 1.0 / sum;
        let log_total = max + sum.ln();
        let mut sum_sq = 0.0;
        for (w, l) in self.w.iter_mut().zip(self.log_w.iter_mut()) {
            *w *= inv;
            sum_sq += *w * *w;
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
    pub fn resample<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        let n = self.len();
        systematic_resample(&self.w, rng, &mut self.idx);
        for (t, &i) in self.tmp.iter_mut().zip(&self.idx) {
            *t = self.north[i];
        }
        std::mem::swap(&mut self.north, &mut self.tmp);
        for (t, &i) in self.tmp.iter_mut().zip(&self.idx) {
            *t = self.east[i];
        }
        std::mem::swap(&mut self.east, &mut self.tmp);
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
}
