//! The service's core in lockstep with Monte Carlo worlds (`radiovis_sim::lockstep`): with the
//! Monte Carlo's filter stream and the camera on the SITL's gimbal in both it flies the Monte
//! Carlo's episodes, and with the service's own seeds it detects as early as the Monte Carlo
//! expects, with the gradient controller (`clean.toml`) and with the search planner
//! (`search.toml`).
//!
//! `cargo test --release -p radiovis-sim --test lockstep -- --ignored --nocapture` runs the
//! 200-replica comparison quoted in docs/sitl.md (about 2 minutes on 2 cores).

use std::path::Path;

use radiovis_sim::batch;
use radiovis_sim::e2e;
use radiovis_sim::episode::run_episode_replica;
use radiovis_sim::experiment::{ExperimentConfig, Strategy};
use radiovis_sim::lockstep::fly;
use radiovis_sim::world::{estimator_rngs, World};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The first scenario's RF+V row of an experiment file, 60 worlds (the sitl-batch test's).
fn row(file: &str) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/experiments")
        .join(file);
    let cfg = ExperimentConfig::load(&path).unwrap();
    batch::single_row(&cfg, None, "RF+V", 60).unwrap()
}

fn clean_row() -> ExperimentConfig {
    row("clean.toml")
}

#[test]
fn the_core_flies_the_monte_carlo_episodes_world_by_world() {
    // The camera on the SITL's gimbal in both: the core flies its limits and footprints.
    let exp = e2e::as_flown(&clean_row());
    let (scenario, strategy) = (&exp.scenarios[0], Strategy::parse("RF+V").unwrap());
    let mut same = 0;
    let mut differ = Vec::new();
    for replica in 0..2 {
        for test in 0..exp.tests as u64 {
            let world = World::generate(&exp, test);
            let (filter_rng, _) = estimator_rngs(exp.seed, test, replica);
            let run = fly(&exp, scenario, &strategy, &world, filter_rng).unwrap();
            let mc = run_episode_replica(&exp, scenario, &strategy, &world, replica, |_, _| {});
            // Every frame and every RSSI sample of the episode was fused.
            assert_eq!(run.frames_fused, u64::from(run.frames), "test {test}");
            assert_eq!(
                run.rssi_fused,
                u64::from(run.frames.div_ceil(exp.radio.period_frames)),
                "test {test}"
            );
            if run.t_d == mc.t_d {
                same += 1;
            } else {
                differ.push((replica, test, run.t_d, mc.t_d));
            }
        }
    }
    // Measured: 119 of 120. The one that differs drifts apart late (frame 93): the gimbal's
    // pan/tilt goes through a quaternion and back, which is exact only to ~1e-16.
    assert!(
        same >= 118,
        "{same}/120 episodes as the Monte Carlo's; differ: {differ:?}"
    );
}

/// Mean and standard error of the replicas' counts.
type MeanSe = (f64, f64);

fn mean_se(xs: &[f64]) -> MeanSe {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

/// Detections by frame 10 and by the last frame over `replicas` service-seeded lockstep runs
/// of the 60 worlds of `exp`, and the Monte Carlo's over as many of its own replicas, both with
/// the camera on the SITL's yaw/pitch gimbal (`e2e::as_flown`, what `sitl-batch` compares).
fn compare(exp: &ExperimentConfig, replicas: u64) -> (MeanSe, MeanSe, MeanSe, MeanSe) {
    let exp = &e2e::as_flown(exp);
    let (scenario, strategy) = (&exp.scenarios[0], Strategy::parse("RF+V").unwrap());
    let worlds: Vec<World> = (0..exp.tests as u64)
        .map(|t| World::generate(exp, t))
        .collect();
    let count = |t_d: &[Option<u32>], by: u32| {
        t_d.iter().filter(|t| t.is_some_and(|t| t <= by)).count() as f64
    };
    let (mut core10, mut core_all, mut mc10, mut mc_all) = (vec![], vec![], vec![], vec![]);
    for replica in 0..replicas {
        let core: Vec<Option<u32>> = worlds
            .iter()
            .map(|w| {
                let rng = ChaCha8Rng::seed_from_u64(e2e::service_seed(exp.seed, w.test, replica));
                fly(exp, scenario, &strategy, w, rng).unwrap().t_d
            })
            .collect();
        let mc: Vec<Option<u32>> = worlds
            .iter()
            .map(|w| run_episode_replica(exp, scenario, &strategy, w, replica, |_, _| {}).t_d)
            .collect();
        core10.push(count(&core, 10));
        core_all.push(count(&core, exp.frames));
        mc10.push(count(&mc, 10));
        mc_all.push(count(&mc, exp.frames));
    }
    (
        mean_se(&core10),
        mean_se(&mc10),
        mean_se(&core_all),
        mean_se(&mc_all),
    )
}

#[test]
fn the_service_seeded_core_detects_early_as_the_monte_carlo_expects() {
    let ((c, cs), (m, ms), (ca, cas), (ma, mas)) = compare(&clean_row(), 30);
    eprintln!(
        "30 replicas of 60 worlds: detected by frame 10 core {c:.2} +- {cs:.2}, Monte Carlo \
         {m:.2} +- {ms:.2}; by frame 100 core {ca:.2} +- {cas:.2}, Monte Carlo {ma:.2} +- {mas:.2}"
    );
    let se = cs.hypot(ms);
    assert!(
        (c - m).abs() < 2.5 * se,
        "by frame 10: core {c:.2}, Monte Carlo {m:.2} (standard error of the difference {se:.2})"
    );
}

/// The search planner scores the footprints of the gimbal the service commands (roll-free
/// yaw/pitch, the SITL's), so the core in lockstep detects as often as the Monte Carlo with the
/// camera on the same gimbal.
#[test]
fn the_search_planner_on_the_sitl_gimbal_detects_as_the_monte_carlo_of_that_gimbal() {
    let (_, _, (c, cs), (m, ms)) = compare(&row("search.toml"), 20);
    eprintln!(
        "20 replicas of 60 worlds: detected by frame 100 core {c:.2} +- {cs:.2}, Monte Carlo \
         {m:.2} +- {ms:.2}"
    );
    let se = cs.hypot(ms);
    assert!(
        (c - m).abs() < 2.5 * se,
        "by frame 100: core {c:.2} +- {cs:.2}, Monte Carlo {m:.2} +- {ms:.2}"
    );
}

#[test]
#[ignore = "about 2 minutes: the 200-replica numbers of docs/sitl.md"]
fn two_hundred_replicas() {
    let ((c, cs), (m, ms), (ca, cas), (ma, mas)) = compare(&clean_row(), 200);
    println!(
        "200 replicas of 60 worlds: detected by frame 10 core {c:.2} +- {cs:.2}, Monte Carlo \
         {m:.2} +- {ms:.2}; by frame 100 core {ca:.2} +- {cas:.2}, Monte Carlo {ma:.2} +- {mas:.2}"
    );
}
