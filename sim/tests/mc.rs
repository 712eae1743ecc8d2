//! Monte Carlo runner: determinism, pairing, configuration errors, and the reproduction of the
//! authors' Table I (`docs/experiments.md`).

use std::path::PathBuf;

use radiovis_sim::experiment::ExperimentConfig;
use radiovis_sim::mc;

fn config(name: &str) -> ExperimentConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../config/experiments")
        .join(name);
    ExperimentConfig::load(&path).unwrap()
}

/// The summary of `tests` paired tests of the experiment `name`.
fn summary_of(name: &str, tests: usize) -> mc::Summary {
    let mut cfg = config(name);
    cfg.tests = tests;
    mc::run(&cfg, || {}).summary(name)
}

fn summary_json(cfg: &ExperimentConfig) -> serde_json::Value {
    let run = mc::run(cfg, || {});
    let mut v = serde_json::to_value(run.summary("paper.toml")).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

#[test]
fn same_seed_gives_the_same_summary() {
    let mut cfg = config("paper.toml");
    cfg.tests = 24;
    let a = summary_json(&cfg);
    let b = summary_json(&cfg);
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    cfg.seed += 1;
    assert_ne!(a, summary_json(&cfg), "another seed gives other worlds");
}

#[test]
fn rows_are_paired_and_strategies_do_what_they_say() {
    let mut cfg = config("paper.toml");
    cfg.tests = 40;
    let run = mc::run(&cfg, || {});
    let row = |scenario: &str, label: &str| {
        run.rows
            .iter()
            .find(|r| cfg.scenarios[r.row.scenario].name == scenario && r.row.label == label)
            .unwrap()
    };
    // Same worlds in every row: the same focal length per test.
    let focal: Vec<f64> = row("no-energy-limit", "RF+V")
        .episodes
        .iter()
        .map(|e| e.focal_m)
        .collect();
    for r in &run.rows {
        let f: Vec<f64> = r.episodes.iter().map(|e| e.focal_m).collect();
        assert_eq!(f, focal);
    }
    // A static platform spends nothing.
    assert!(row("no-energy-limit", "RF+V:G_c=0")
        .episodes
        .iter()
        .all(|e| e.energy_used_m == 0.0));
    // The energy budget is never exceeded, and out-of-energy means it is spent.
    for e in &row("energy-300", "RF").episodes {
        assert!(e.energy_used_m <= 300.0 + 1e-6, "{}", e.energy_used_m);
        assert_eq!(e.out_of_energy, e.residual_energy_m <= 1e-9);
    }
    // Stop episodes end at the first detection.
    for e in &row("no-energy-limit", "RF+V").episodes {
        match e.t_d {
            Some(t) => assert_eq!(e.frames, t + 1),
            None => assert_eq!(e.frames, cfg.frames),
        }
    }
}

#[test]
fn invalid_configs_list_every_problem_with_its_path() {
    let base = std::fs::read_to_string(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/experiments/paper.toml"),
    )
    .unwrap();
    let bad = base
        .replace("particles = 300", "particles = 0")
        .replace("sigma_db = 3.5", "sigma_db = -1.0")
        .replace("\"RF+V:G_c=0\"", "\"RF+W\"")
        .replace(
            "process_cov_m2 = [[10.0, 1.0], [1.0, 10.0]]",
            "process_cov_m2 = [[1.0, 5.0], [5.0, 1.0]]",
        );
    let err = ExperimentConfig::from_toml(&bad).unwrap_err().to_string();
    for needle in [
        "filter.particles",
        "radio.sigma_db",
        "scenario[0].strategies[2]",
        "filter.process_cov_m2",
    ] {
        assert!(err.contains(needle), "missing {needle} in:\n{err}");
    }
    let unknown = base.replace("altitude_m = 10.0", "altitude_m = 10.0\naltitude_ft = 33.0");
    assert!(ExperimentConfig::from_toml(&unknown)
        .unwrap_err()
        .to_string()
        .contains("altitude_ft"));
}

/// With 2000 paired tests every row's success rate is within 7 points of the authors' figure
/// and the energy-300 out-of-energy rates within 8 points — except the energy-300 `RF` row,
/// whose documented deviation (docs/experiments.md) is bounded here so that it cannot grow
/// unnoticed. Seed 1, as in paper.toml.
#[test]
fn paper_profile_reproduces_table_one() {
    let mut cfg = config("paper.toml");
    cfg.tests = 2000;
    let run = mc::run(&cfg, || {});
    let summary = run.summary("paper.toml");
    let mut report = String::new();
    for r in &summary.rows {
        let reference = r
            .reference_success
            .expect("paper.toml gives every row's figure");
        let gap = (r.success_rate - reference).abs();
        let known = r.scenario == "energy-300" && r.strategy == "RF";
        let limit = if known { 0.10 } else { 0.07 };
        report += &format!(
            "{} {}: {:.3} vs {:.3}\n",
            r.scenario, r.strategy, r.success_rate, reference
        );
        assert!(
            gap <= limit,
            "{report}row {} {} is {gap:.3} away",
            r.scenario,
            r.strategy
        );
        if let Some(ooe) = r.reference_out_of_energy {
            assert!(
                (r.out_of_energy_rate - ooe).abs() <= 0.08,
                "{} {} out-of-energy {:.3} vs {ooe}",
                r.scenario,
                r.strategy,
                r.out_of_energy_rate
            );
        }
    }
    // The detection-time ECDF of RF+V at the paper's checkpoints (0.23 / 0.45 / 0.62).
    let rfv = &summary.rows[0];
    assert_eq!(
        (rfv.scenario.as_str(), rfv.strategy.as_str()),
        ("no-energy-limit", "RF+V")
    );
    for (got, want) in [
        (rfv.ecdf_t_d.at10, 0.23),
        (rfv.ecdf_t_d.at25, 0.45),
        (rfv.ecdf_t_d.at50, 0.62),
    ] {
        assert!((got - want).abs() < 0.05, "ECDF {got} vs {want}");
    }
}

#[test]
fn clean_and_pixel_profiles_load_and_run() {
    for name in ["clean.toml", "pixel.toml"] {
        let mut cfg = config(name);
        cfg.tests = 6;
        let run = mc::run(&cfg, || {});
        let s = run.summary(name);
        assert_eq!(s.rows.len(), cfg.rows().len());
    }
    let pixel = config("pixel.toml");
    assert!(pixel
        .scenarios
        .iter()
        .any(|s| s.episode == radiovis_sim::experiment::EpisodeEnd::Continue));
}

/// `cfg` with only the `RF+V` rows, and the `2RF` row that makes every world draw the noise
/// of two receivers: the worlds stay those of the whole profile (they depend on the largest
/// receiver count of any row), so the rates are the documented ones.
fn rf_v_only(mut cfg: ExperimentConfig) -> ExperimentConfig {
    for s in &mut cfg.scenarios {
        s.strategies
            .retain(|label| label == "RF+V" || label == "2RF");
    }
    assert_eq!(cfg.max_receivers(), 2);
    cfg
}

/// The search planner at 2000 paired tests, seed 1 (`docs/experiments.md`, "The search
/// planner"): with the diagonal rule (`search.toml`) RF+V detects in at least 90 % of searches
/// without an energy limit and 65 % with `E_tot = 300`, with a median `t_D` of at most 10
/// frames; without it (`search-free.toml`) in at least 95 % and 85 % (measured: 94.3 / 65.5 %
/// and 97.8 / 86.0 %).
#[test]
fn search_planner_meets_its_targets() {
    for (name, no_limit, energy_300) in [
        ("search.toml", 0.90, 0.65),
        ("search-free.toml", 0.95, 0.85),
    ] {
        let mut cfg = rf_v_only(config(name));
        cfg.tests = 2000;
        let summary = mc::run(&cfg, || {}).summary(name);
        let row = |scenario: &str| {
            summary
                .rows
                .iter()
                .find(|r| r.scenario == scenario)
                .unwrap_or_else(|| panic!("{name}: no {scenario} row"))
        };
        let free = row("no-energy-limit");
        let budget = row("energy-300");
        eprintln!(
            "{name}: no limit {:.4} (median t_D {:?}), energy-300 {:.4}",
            free.success_rate, free.median_t_d, budget.success_rate
        );
        assert!(
            free.success_rate >= no_limit,
            "{name}: {:.3}",
            free.success_rate
        );
        assert!(
            budget.success_rate >= energy_300,
            "{name}: {:.3}",
            budget.success_rate
        );
        if name == "search.toml" {
            assert!(
                free.median_t_d.is_some_and(|t| t <= 10.0),
                "{:?}",
                free.median_t_d
            );
        }
    }
}

/// Every row of `search.toml` does at least as well as the same row of `clean.toml`, less the
/// clean row's Wilson half-width (300 paired tests).
#[test]
fn search_rows_are_no_worse_than_the_gradient_controller() {
    let run = |name: &str| summary_of(name, 300);
    let (search, clean) = (run("search.toml"), run("clean.toml"));
    assert_eq!(search.rows.len(), clean.rows.len());
    for (s, c) in search.rows.iter().zip(&clean.rows) {
        assert_eq!((&s.scenario, &s.strategy), (&c.scenario, &c.strategy));
        let half = 0.5 * (c.wilson95[1] - c.wilson95[0]);
        assert!(
            s.success_rate >= c.success_rate - half,
            "{} {}: search {:.3} vs clean {:.3} +- {half:.3}",
            s.scenario,
            s.strategy,
            s.success_rate,
            c.success_rate
        );
    }
}

/// Tracking in continue episodes (RF+V, no energy limit, 400 paired tests, seed 1;
/// `docs/experiments.md`, "Tracking"): with the pixel likelihood that `search.toml` selects,
/// the planner sees the target again in at least 80 % of the frames after its first detection
/// (92.0 % at 2000 tests; asked: 70 %), and its RMSE after detection is below the gradient
/// controller's in `clean-continue.toml` with either likelihood.
#[test]
fn search_planner_keeps_the_target_in_view_after_detection() {
    let run = |name: &str| summary_of(name, 400);
    let (search, clean) = (run("search-continue.toml"), run("clean-continue.toml"));
    let row = |s: &radiovis_sim::mc::Summary, scenario: &str| {
        let r = s
            .rows
            .iter()
            .find(|r| r.scenario == scenario)
            .unwrap_or_else(|| panic!("{}: no {scenario} row", s.config))
            .clone();
        (
            r.detected_after_detection.expect("continue row"),
            r.rmse_after_detection_m.expect("continue row"),
        )
    };
    let (seen, rmse) = row(&search, "continue");
    let (seen_binary, _) = row(&search, "continue-binary");
    let (clean_seen, clean_rmse) = row(&clean, "continue");
    let (clean_pixel_seen, clean_pixel_rmse) = row(&clean, "continue-pixel");
    eprintln!(
        "search: seen {seen:.3}, RMSE {rmse:.1} m (binary: seen {seen_binary:.3}); clean: seen \
         {clean_seen:.3} / {clean_pixel_seen:.3}, RMSE {clean_rmse:.1} / {clean_pixel_rmse:.1} m"
    );
    assert!(seen >= 0.80, "seen after detection {seen:.3}");
    assert!(seen > clean_pixel_seen && seen > seen_binary);
    assert!(
        rmse < clean_rmse && rmse < clean_pixel_rmse,
        "RMSE {rmse:.1} m"
    );
}

/// Before the first detection only misses are fused, and the binary and pixel likelihoods
/// treat a miss the same: stop episodes end identically with either.
#[test]
fn the_visual_likelihood_does_not_change_stop_episodes() {
    let mut cfg = rf_v_only(config("search.toml"));
    cfg.tests = 120;
    let t_d = |cfg: &ExperimentConfig| -> Vec<Vec<Option<u32>>> {
        mc::run(cfg, || {})
            .summary("search.toml")
            .rows
            .into_iter()
            .map(|r| r.t_d)
            .collect()
    };
    let pixel = t_d(&cfg);
    cfg.filter.visual_likelihood = radiovis_sim::experiment::VisualLikelihoodKind::Binary;
    assert_eq!(pixel, t_d(&cfg));
}
