//! The Monte Carlo runner: every row (scenario x strategy) over the same paired worlds, in
//! parallel, summarised as in the paper's Table I and Fig. 3.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::episode::{run_episode, EpisodeResult};
use crate::experiment::{EpisodeEnd, ExperimentConfig, Row};
use crate::world::World;

/// Results of one row.
#[derive(Debug, Clone)]
pub struct RowResult {
    /// The row.
    pub row: Row,
    /// One result per test, in test order.
    pub episodes: Vec<EpisodeResult>,
}

/// A whole run.
#[derive(Debug, Clone)]
pub struct McRun {
    /// Configuration (with `tests` and `seed` as run).
    pub config: ExperimentConfig,
    /// Rows in file order.
    pub rows: Vec<RowResult>,
    /// Wall-clock seconds of the simulation.
    pub wall_s: f64,
}

/// Run every row of `cfg`; `progress` is called once per finished episode.
pub fn run(cfg: &ExperimentConfig, progress: impl Fn() + Sync) -> McRun {
    let start = Instant::now();
    let worlds: Vec<World> = (0..cfg.tests as u64)
        .into_par_iter()
        .map(|t| World::generate(cfg, t))
        .collect();
    let rows = cfg.rows();
    let jobs: Vec<(usize, usize)> = (0..rows.len())
        .flat_map(|r| (0..worlds.len()).map(move |t| (r, t)))
        .collect();
    let results: Vec<EpisodeResult> = jobs
        .par_iter()
        .with_min_len(4)
        .map(|&(r, t)| {
            let row = &rows[r];
            let res = run_episode(
                cfg,
                &cfg.scenarios[row.scenario],
                &row.strategy,
                &worlds[t],
                |_, _| {},
            );
            progress();
            res
        })
        .collect();
    let mut it = results.into_iter();
    let rows = rows
        .into_iter()
        .map(|row| RowResult {
            row,
            episodes: it.by_ref().take(worlds.len()).collect(),
        })
        .collect();
    McRun {
        config: cfg.clone(),
        rows,
        wall_s: start.elapsed().as_secs_f64(),
    }
}

/// Detection-time ECDF at the paper's checkpoints: `P(t_D <= k)` over all tests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EcdfTd {
    #[serde(rename = "5")]
    pub at5: f64,
    #[serde(rename = "10")]
    pub at10: f64,
    #[serde(rename = "25")]
    pub at25: f64,
    #[serde(rename = "50")]
    pub at50: f64,
    #[serde(rename = "100")]
    pub at100: f64,
}

/// One row of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RowSummary {
    pub scenario: String,
    pub strategy: String,
    pub tests: usize,
    pub detected: usize,
    pub success_rate: f64,
    pub wilson95: [f64; 2],
    pub median_t_d: Option<f64>,
    pub ecdf_t_d: EcdfTd,
    pub out_of_energy_rate: f64,
    pub mean_residual_energy: Option<f64>,
    pub rmse_m: f64,
    /// Episode end (`stop` or `continue`).
    pub episode: EpisodeEnd,
    /// Authors' success rate, if the config gives one.
    pub reference_success: Option<f64>,
    /// Authors' out-of-energy rate, if the config gives one.
    pub reference_out_of_energy: Option<f64>,
    /// Localisation RMSE across tests at each frame (continue episodes only), metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rmse_by_frame_m: Option<Vec<f64>>,
    /// Localisation RMSE over the frames after the first detection (continue episodes with
    /// at least one detection), metres.
    pub rmse_after_detection_m: Option<f64>,
    /// Of the frames after the first detection (continue episodes), the fraction in which
    /// the target was detected again, over all tests.
    pub detected_after_detection: Option<f64>,
    /// Filter re-initialisations summed over tests.
    pub reinitialisations: u64,
    pub t_d: Vec<Option<u32>>,
}

/// The whole `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub config: String,
    pub seed: u64,
    pub tests: usize,
    pub wall_s: f64,
    pub rows: Vec<RowSummary>,
}

/// Wilson score interval for `k` successes in `n` trials at 95 %.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2n = z * z / n;
    let centre = (p + z2n / 2.0) / (1.0 + z2n);
    let half = z / (1.0 + z2n) * (p * (1.0 - p) / n + z2n / (4.0 * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Median of a non-empty list (mean of the two middle values for an even count).
pub fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let m = values.len() / 2;
    Some(if values.len() % 2 == 1 {
        values[m]
    } else {
        0.5 * (values[m - 1] + values[m])
    })
}

impl RowResult {
    /// Summary statistics of this row.
    pub fn summary(&self, cfg: &ExperimentConfig) -> RowSummary {
        let scenario = &cfg.scenarios[self.row.scenario];
        let n = self.episodes.len();
        let t_d: Vec<Option<u32>> = self.episodes.iter().map(|e| e.t_d).collect();
        let detected = t_d.iter().flatten().count();
        let mut times: Vec<f64> = t_d.iter().flatten().map(|&t| t as f64).collect();
        let frac = |k: usize| k as f64 / n.max(1) as f64;
        let ecdf = |k: u32| frac(t_d.iter().flatten().filter(|&&t| t <= k).count());
        let limited = scenario.energy_m.is_some();
        let sq: f64 = self
            .episodes
            .iter()
            .flat_map(|e| &e.error_m)
            .map(|e| e * e)
            .sum();
        let count: usize = self.episodes.iter().map(|e| e.error_m.len()).sum();
        let rmse_by_frame_m = (scenario.episode == EpisodeEnd::Continue).then(|| {
            (0..cfg.frames as usize)
                .map(|t| {
                    let errs: Vec<f64> = self
                        .episodes
                        .iter()
                        .filter_map(|e| e.error_m.get(t).copied())
                        .collect();
                    (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt()
                })
                .collect()
        });
        let after: Vec<f64> = self
            .episodes
            .iter()
            .filter_map(|e| {
                e.t_d
                    .map(|t| &e.error_m[(t as usize + 1).min(e.error_m.len())..])
            })
            .flatten()
            .copied()
            .collect();
        let rmse_after_detection_m = (scenario.episode == EpisodeEnd::Continue
            && !after.is_empty())
        .then(|| (after.iter().map(|e| e * e).sum::<f64>() / after.len() as f64).sqrt());
        RowSummary {
            scenario: scenario.name.clone(),
            strategy: self.row.label.clone(),
            tests: n,
            detected,
            success_rate: frac(detected),
            wilson95: wilson95(detected, n),
            median_t_d: median(&mut times),
            ecdf_t_d: EcdfTd {
                at5: ecdf(5),
                at10: ecdf(10),
                at25: ecdf(25),
                at50: ecdf(50),
                at100: ecdf(100),
            },
            out_of_energy_rate: frac(self.episodes.iter().filter(|e| e.out_of_energy).count()),
            mean_residual_energy: limited.then(|| {
                self.episodes
                    .iter()
                    .map(|e| e.residual_energy_m)
                    .sum::<f64>()
                    / n.max(1) as f64
            }),
            rmse_m: (sq / count.max(1) as f64).sqrt(),
            episode: scenario.episode,
            reference_success: scenario.reference_success.get(&self.row.label).copied(),
            reference_out_of_energy: scenario
                .reference_out_of_energy
                .get(&self.row.label)
                .copied(),
            rmse_by_frame_m,
            rmse_after_detection_m,
            detected_after_detection: {
                let frames: u64 = self
                    .episodes
                    .iter()
                    .map(|e| e.frames_after_detection as u64)
                    .sum();
                let hits: u64 = self
                    .episodes
                    .iter()
                    .map(|e| e.detections_after_detection as u64)
                    .sum();
                (scenario.episode == EpisodeEnd::Continue && frames > 0)
                    .then(|| hits as f64 / frames as f64)
            },
            reinitialisations: self.episodes.iter().map(|e| e.reinitialisations).sum(),
            t_d,
        }
    }
}

impl McRun {
    /// The `summary.json` document.
    pub fn summary(&self, config_label: &str) -> Summary {
        Summary {
            config: config_label.to_string(),
            seed: self.config.seed,
            tests: self.config.tests,
            wall_s: self.wall_s,
            rows: self.rows.iter().map(|r| r.summary(&self.config)).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn wilson_by_hand() {
        // 115 of 150: p = 0.7667; Wilson 95 % = [0.6928, 0.8272].
        let [lo, hi] = wilson95(115, 150);
        assert_relative_eq!(lo, 0.692_8, epsilon = 1e-4);
        assert_relative_eq!(hi, 0.827_2, epsilon = 1e-4);
        assert_eq!(wilson95(0, 10)[0], 0.0);
        assert_relative_eq!(wilson95(10, 10)[1], 1.0, epsilon = 1e-12);
    }

    #[test]
    fn median_by_hand() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&mut []), None);
    }
}
