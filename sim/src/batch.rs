//! `sitl-batch`: one row of an experiment flown end to end ([`crate::e2e`]) over the same
//! worlds as the Monte Carlo, and the two success rates compared.
//!
//! The row is run as an experiment of its own ([`single_row`]), so the Monte Carlo worlds draw
//! exactly what the SITL draws (one receiver's RSSI noise per frame).

use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use tokio::task::JoinSet;

use crate::e2e::{self, E2eEpisode};
use crate::episode::EpisodeResult;
use crate::experiment::{ExperimentConfig, Row, Strategy};
use crate::mc::{self, McRun, RowResult};
use crate::world::World;

/// `exp` reduced to one row: `scenario` (default the first) with only `strategy`, `tests`
/// worlds.
pub fn single_row(
    exp: &ExperimentConfig,
    scenario: Option<&str>,
    strategy: &str,
    tests: usize,
) -> anyhow::Result<ExperimentConfig> {
    let mut sc = match scenario {
        Some(name) => exp
            .scenarios
            .iter()
            .find(|s| s.name == name)
            .with_context(|| format!("no scenario `{name}` in {}", exp.name))?
            .clone(),
        None => exp.scenarios.first().context("no scenario")?.clone(),
    };
    Strategy::parse(strategy).map_err(anyhow::Error::msg)?;
    sc.strategies = vec![strategy.to_string()];
    let mut one = exp.clone();
    one.scenarios = vec![sc];
    one.tests = tests;
    one.validate()?;
    Ok(one)
}

/// The end-to-end and Monte Carlo success rates of one row over the same worlds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// Scenario name.
    pub scenario: String,
    /// Strategy label.
    pub strategy: String,
    /// Worlds flown.
    pub episodes: usize,
    /// Detections end to end.
    pub sitl_detected: usize,
    /// Detections in the Monte Carlo.
    pub mc_detected: usize,
    /// End-to-end success rate.
    pub sitl_success_rate: f64,
    /// Monte Carlo success rate.
    pub mc_success_rate: f64,
    /// Pooled two-proportion z statistic (SITL minus Monte Carlo).
    pub z: f64,
    /// Its two-sided p-value (the test the issue asks for; it treats the two samples as
    /// independent, which is conservative for paired worlds).
    pub p_value: f64,
    /// Exact two-sided McNemar p-value on the discordant worlds (`sitl_only` vs `mc_only`):
    /// the paired test.
    pub mcnemar_p_value: f64,
    /// Worlds detected by both, by the SITL only, by the Monte Carlo only, by neither.
    pub both: usize,
    /// See `both`.
    pub sitl_only: usize,
    /// See `both`.
    pub mc_only: usize,
    /// See `both`.
    pub neither: usize,
    /// Median detection frame of the detected worlds, end to end / in the Monte Carlo.
    pub sitl_median_t_d: Option<f64>,
    /// See `sitl_median_t_d`.
    pub mc_median_t_d: Option<f64>,
}

impl Comparison {
    /// Compare per-world results (same order, same worlds).
    pub fn new(row: &Row, scenario: &str, sitl: &[EpisodeResult], mc: &[EpisodeResult]) -> Self {
        let n = sitl.len().min(mc.len());
        let hit = |e: &EpisodeResult| e.t_d.is_some();
        let count = |f: &dyn Fn(bool, bool) -> bool| {
            sitl.iter()
                .zip(mc)
                .filter(|(s, m)| f(hit(s), hit(m)))
                .count()
        };
        let (ks, km) = (
            sitl.iter().take(n).filter(|e| hit(e)).count(),
            mc.iter().take(n).filter(|e| hit(e)).count(),
        );
        let (z, p_value) = two_proportion_test(ks, n, km, n);
        let median = |r: &[EpisodeResult]| {
            let mut t: Vec<f64> = r.iter().filter_map(|e| e.t_d).map(f64::from).collect();
            mc::median(&mut t)
        };
        let (sitl_only, mc_only) = (count(&|s, m| s && !m), count(&|s, m| !s && m));
        Self {
            scenario: scenario.to_string(),
            strategy: row.label.clone(),
            episodes: n,
            sitl_detected: ks,
            mc_detected: km,
            sitl_success_rate: ks as f64 / n.max(1) as f64,
            mc_success_rate: km as f64 / n.max(1) as f64,
            z,
            p_value,
            mcnemar_p_value: mcnemar_exact(sitl_only, mc_only),
            both: count(&|s, m| s && m),
            sitl_only,
            mc_only,
            neither: count(&|s, m| !s && !m),
            sitl_median_t_d: median(sitl),
            mc_median_t_d: median(mc),
        }
    }
}

impl std::fmt::Display for Comparison {
    /// One line: both rates, both tests, the per-world agreement, the median detection frames.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let median = |m: Option<f64>| m.map_or_else(|| "-".to_string(), |m| format!("{m:.1}"));
        write!(
            f,
            "{} {}: end to end {}/{} ({:.1} %), Monte Carlo {}/{} ({:.1} %) on the same worlds; \
             two-proportion z = {:.2}, p = {:.3}; both {}, SITL only {}, MC only {}, neither {} \
             (exact McNemar p = {:.3}); median t_D of the detected {} vs {}",
            self.scenario,
            self.strategy,
            self.sitl_detected,
            self.episodes,
            100.0 * self.sitl_success_rate,
            self.mc_detected,
            self.episodes,
            100.0 * self.mc_success_rate,
            self.z,
            self.p_value,
            self.both,
            self.sitl_only,
            self.mc_only,
            self.neither,
            self.mcnemar_p_value,
            median(self.sitl_median_t_d),
            median(self.mc_median_t_d),
        )
    }
}

/// Pooled two-proportion z test of `k1/n1` against `k2/n2`: `(z, two-sided p)`. Equal rates
/// (including all-or-nothing in both) give `(0, 1)`.
pub fn two_proportion_test(k1: usize, n1: usize, k2: usize, n2: usize) -> (f64, f64) {
    if n1 == 0 || n2 == 0 {
        return (0.0, 1.0);
    }
    let (n1f, n2f) = (n1 as f64, n2 as f64);
    let (p1, p2) = (k1 as f64 / n1f, k2 as f64 / n2f);
    let p = (k1 + k2) as f64 / (n1f + n2f);
    let se = (p * (1.0 - p) * (1.0 / n1f + 1.0 / n2f)).sqrt();
    if se == 0.0 {
        return (0.0, 1.0);
    }
    let z = (p1 - p2) / se;
    (z, erfc(z.abs() / std::f64::consts::SQRT_2))
}

/// Exact two-sided McNemar test: under equal rates each of the `b + c` discordant pairs is a
/// fair coin, `p = min(1, 2 P(X <= min(b, c)))`, `X ~ Binomial(b + c, 1/2)`.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // P(X = i) = C(n, i) / 2^n, accumulated in the log domain.
    let ln_half_n = n as f64 * 0.5f64.ln();
    let mut ln_c = 0.0; // ln C(n, 0)
    let mut tail = 0.0;
    for i in 0..=b.min(c) {
        if i > 0 {
            ln_c += ((n - i + 1) as f64 / i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// Complementary error function, `|error| < 1.2e-7` (Numerical Recipes' `erfcc`, a Chebyshev
/// fit).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// A finished batch.
#[derive(Debug, Clone)]
pub struct BatchRun {
    /// The end-to-end results as a Monte Carlo run (for `summary.json` and the plots).
    pub sitl: McRun,
    /// The Monte Carlo over the same worlds.
    pub mc: McRun,
    /// The comparison.
    pub comparison: Comparison,
}

/// Fly every world of `exp` (a [`single_row`] experiment) end to end at `speedup`, `jobs`
/// episodes at a time, the service's filter seeded for estimator `replica`
/// ([`e2e::service_seed`]), and run the Monte Carlo over the same worlds with the SITL's
/// gimbal ([`e2e::as_flown`]). `on_episode` sees
/// each finished episode (in completion order) with the Monte Carlo's result for its world.
pub async fn run(
    exp: &ExperimentConfig,
    speedup: f64,
    jobs: usize,
    replica: u64,
    mut on_episode: impl FnMut(u64, &E2eEpisode, &EpisodeResult),
) -> anyhow::Result<BatchRun> {
    anyhow::ensure!(
        exp.rows().len() == 1,
        "a batch runs one row (see single_row)"
    );
    let row = exp.rows().remove(0);
    let scenario = &exp.scenarios[row.scenario];
    let mc_run = mc::run(&e2e::as_flown(exp), || {});
    let mc_results = &mc_run.rows[0].episodes;
    let started = Instant::now();
    let limit = e2e::wall_limit(exp, speedup);
    let mut pending = 0..exp.tests as u64;
    let mut running = JoinSet::new();
    let mut results: Vec<Option<EpisodeResult>> = vec![None; exp.tests];
    loop {
        while running.len() < jobs.max(1) {
            let Some(test) = pending.next() else { break };
            let world = World::generate(exp, test);
            let mut setup = e2e::setup(exp, scenario, &row.strategy, &world, speedup)?;
            setup.service.service.seed = e2e::service_seed(exp.seed, test, replica);
            running.spawn(async move {
                let ep = e2e::run(setup, limit, Duration::from_secs(3600), |_| {}).await;
                (test, ep)
            });
        }
        let Some(joined) = running.join_next().await else {
            break;
        };
        let (test, ep) = joined.context("episode task")?;
        let ep = ep.with_context(|| format!("episode {test}"))?;
        on_episode(test, &ep, &mc_results[test as usize]);
        results[test as usize] = Some(ep.result);
    }
    let episodes: Vec<EpisodeResult> = results.into_iter().flatten().collect();
    let comparison = Comparison::new(&row, &scenario.name, &episodes, mc_results);
    let sitl = McRun {
        config: exp.clone(),
        rows: vec![RowResult { row, episodes }],
        wall_s: started.elapsed().as_secs_f64(),
    };
    Ok(BatchRun {
        sitl,
        mc: mc_run,
        comparison,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn two_proportion_by_hand() {
        // 45/60 vs 40/60: pooled p = 85/120, se = sqrt(p q (2/60)) = 0.0829848, z = 1.004193,
        // two-sided p = 0.315286.
        let (z, p) = two_proportion_test(45, 60, 40, 60);
        assert_relative_eq!(z, 1.004_193, epsilon = 1e-6);
        assert_relative_eq!(p, 0.315_286, epsilon = 1e-6);
        // z = 1.959964 is the 5 % point.
        assert_relative_eq!(
            erfc(1.959_964 / std::f64::consts::SQRT_2),
            0.05,
            epsilon = 1e-6
        );
        assert_eq!(two_proportion_test(60, 60, 60, 60), (0.0, 1.0));
        assert_eq!(two_proportion_test(3, 0, 1, 5), (0.0, 1.0));
        let (z, _) = two_proportion_test(10, 60, 40, 60);
        assert!(z < -5.0, "{z}");
    }

    #[test]
    fn mcnemar_by_hand() {
        // 2 vs 8 discordant: 2 (1 + 10 + 45) / 1024 = 0.109375.
        assert_relative_eq!(mcnemar_exact(2, 8), 0.109_375, epsilon = 1e-12);
        assert_relative_eq!(mcnemar_exact(8, 2), 0.109_375, epsilon = 1e-12);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        // 0 vs 10: 2 / 1024.
        assert_relative_eq!(mcnemar_exact(0, 10), 2.0 / 1024.0, epsilon = 1e-15);
    }
}
