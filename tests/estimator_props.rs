//! Property tests of the particle filter: normalised weights, resampling keeps N and is
//! unbiased in expectation.

use nalgebra::Vector2;
use proptest::prelude::*;
use radiovis::estimator::{systematic_resample, FilterConfig, Likelihood, ParticleFilter};
use radiovis::models::Gaussian2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A likelihood with arbitrary per-particle values (looked up by a hash of the position).
struct Table(Vec<f64>);
impl Likelihood for Table {
    fn log_likelihood(&self, p: &Vector2<f64>) -> f64 {
        let k = ((p.x * 1e3).to_bits() ^ (p.y * 1e3).to_bits()) as usize % self.0.len();
        self.0[k]
    }
}

fn filter(n: usize, seed: u64) -> (ParticleFilter, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let prior = Gaussian2::isotropic(Vector2::new(3.0, -4.0), 50.0).unwrap();
    let process = Gaussian2::new(
        Vector2::zeros(),
        nalgebra::Matrix2::new(10.0, 1.0, 1.0, 10.0),
    )
    .unwrap();
    let cfg = FilterConfig {
        particles: n,
        resample_threshold: 0.5,
        weight_floor: None,
    };
    (
        ParticleFilter::new(cfg, prior, process, &mut rng).unwrap(),
        rng,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, rng_seed: proptest::test_runner::RngSeed::Fixed(9), ..ProptestConfig::default() })]

    #[test]
    fn weights_stay_normalised_and_n_is_kept(
        n in 1usize..400,
        seed in any::<u64>(),
        logs in proptest::collection::vec(prop_oneof![-800.0..50.0f64, Just(f64::NEG_INFINITY)], 1..64),
        steps in 1usize..6,
    ) {
        let (mut f, mut rng) = filter(n, seed);
        let lik = Table(logs);
        for _ in 0..steps {
            let (est, _) = f.step(&lik, &mut rng);
            prop_assert_eq!(f.len(), n);
            let sum: f64 = f.weights().iter().sum();
            prop_assert!((sum - 1.0).abs() < 1e-9, "sum {}", sum);
            prop_assert!(f.weights().iter().all(|w| w.is_finite() && *w >= 0.0));
            prop_assert!(est.n_eff >= 1.0 - 1e-9 && est.n_eff <= n as f64 + 1e-9);
            prop_assert!(est.mean_ne_m.iter().all(|x| x.is_finite()));
        }
    }

    #[test]
    fn systematic_resampling_returns_n_sorted_indices(
        raw in proptest::collection::vec(0.0..1.0f64, 1..200),
        seed in any::<u64>(),
    ) {
        let total: f64 = raw.iter().sum();
        prop_assume!(total > 0.0);
        let w: Vec<f64> = raw.iter().map(|x| x / total).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        systematic_resample(&w, &mut rng, &mut out);
        prop_assert_eq!(out.len(), w.len());
        prop_assert!(out.windows(2).all(|p| p[0] <= p[1]));
        // Each particle gets floor(N w) or ceil(N w) copies (systematic resampling's low variance).
        for (i, wi) in w.iter().enumerate() {
            let copies = out.iter().filter(|&&k| k == i).count() as f64;
            let expect = w.len() as f64 * wi;
            prop_assert!(copies >= expect.floor() - 1.0 && copies <= expect.ceil() + 1.0,
                "particle {} got {} copies for N w = {}", i, copies, expect);
        }
    }
}

#[test]
fn systematic_resampling_is_unbiased_in_expectation() {
    // E[copies_i] = N w_i. 20 000 draws with N = 7; each count has variance <= 1/4, so the mean
    // has standard error <= 0.0036; the bound is 5 standard errors.
    let w = [0.31, 0.02, 0.17, 0.005, 0.245, 0.11, 0.14];
    let n = w.len() as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut counts = [0.0f64; 7];
    let mut out = Vec::new();
    let draws = 20_000;
    for _ in 0..draws {
        systematic_resample(&w, &mut rng, &mut out);
        for &k in &out {
            counts[k] += 1.0;
        }
    }
    for (i, c) in counts.iter().enumerate() {
        let mean = c / draws as f64;
        assert!(
            (mean - n * w[i]).abs() < 0.018,
            "particle {i}: {mean} vs {}",
            n * w[i]
        );
    }
}

#[test]
fn filter_resampling_keeps_the_weighted_mean_in_expectation() {
    // Resampling does not move the belief on average: E[mean after] = weighted mean before.
    let (mut f, mut rng) = filter(200, 3);
    let lik = Table((0..64).map(|k| -(k as f64) * 0.1).collect());
    f.update(&lik, &mut rng);
    let before = f.estimate().mean_ne_m;
    let spread = f.estimate().cov_m2.trace().sqrt();
    let reps = 400;
    let mut acc = Vector2::zeros();
    for _ in 0..reps {
        let mut g = f.clone();
        g.resample(&mut rng);
        acc += g.estimate().mean_ne_m;
    }
    let after = acc / reps as f64;
    // The resampled mean's standard deviation is below spread / sqrt(N); average of 400.
    assert!(
        (after - before).norm() < 5.0 * spread / (200.0f64 * reps as f64).sqrt(),
        "{after} vs {before}"
    );
}
