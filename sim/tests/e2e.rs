//! End to end: the service and the SITL over loopback UDP in Monte Carlo worlds.
//!
//! - `sitl-batch` on the search planner's RF+V row (`search.toml`), 60 worlds: its success rate does not differ
//!   from the Monte Carlo's on the same worlds beyond chance (two-proportion test, p > 0.05),
//!   and nothing but unused messages is dropped on either side.
//! - The demo's world: detected within the frames the Monte Carlo predicts for it, then
//!   tracked; progress is reported while it runs.
//!
//! The two tests share the machine's two cores with nothing else (a lock keeps them apart):
//! at speed-up 20 a frame lasts 150 ms of wall-clock time (30 was too tight for a loaded
//! machine: 45/60 against 48/60 idle, with a CI run beside it).

use std::path::Path;
use std::sync::Mutex;
use std::time::Duration;

use radiovis::mavlink::DropReason;
use radiovis_sim::batch;
use radiovis_sim::e2e::{self, E2eEpisode, Prediction};
use radiovis_sim::experiment::{ExperimentConfig, Strategy};
use radiovis_sim::world::World;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn experiment(name: &str) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/experiments")
        .join(name);
    ExperimentConfig::load(&path).unwrap()
}

/// Everything either side dropped, apart from messages it does not use.
fn unexpected_drops(ep: &E2eEpisode) -> Vec<String> {
    let mut out = Vec::new();
    for reason in [
        DropReason::Malformed,
        DropReason::Unsigned,
        DropReason::NotFinite,
        DropReason::OutOfRange,
        DropReason::UnknownSource,
        DropReason::FutureTimestamp,
        DropReason::Reordered,
        DropReason::Duplicate,
    ] {
        let n = ep.status.counters.dropped(reason);
        if n > 0 {
            out.push(format!("service {reason:?} = {n}"));
        }
    }
    out.extend(
        ep.sitl
            .drops
            .iter()
            .filter(|(reason, _)| *reason != "unused")
            .map(|(reason, n)| format!("SITL {reason} = {n}")),
    );
    out
}

#[test]
fn sitl_batch_success_matches_the_monte_carlo_on_the_same_worlds() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = batch::single_row(&experiment("search.toml"), None, "RF+V", 60).unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let mut problems = Vec::new();
    let run = runtime
        .block_on(batch::run(&exp, 20.0, 3, 0, |test, ep, _mc| {
            for p in unexpected_drops(ep) {
                problems.push(format!("world {test}: {p}"));
            }
            assert_eq!(ep.result.frames as usize, ep.truth.len());
            assert!(ep.result.frames >= 1, "world {test}: no frame");
            if ep.status.rf_only_steps > 0 {
                problems.push(format!(
                    "world {test}: {} RF-only steps",
                    ep.status.rf_only_steps
                ));
            }
            // Every RSSI sample (frames 0, T_RF, 2 T_RF, ...) is fused.
            let rf_frames = ep.result.frames.div_ceil(exp.radio.period_frames);
            if ep.status.rssi_fused != u64::from(rf_frames) {
                problems.push(format!(
                    "world {test}: {} RSSI fused, {rf_frames} sent",
                    ep.status.rssi_fused
                ));
            }
            let missing = ep.estimates.iter().filter(|e| e.is_none()).count();
            if missing > 0 {
                problems.push(format!("world {test}: {missing} frames without a belief"));
            }
        }))
        .unwrap();
    let c = &run.comparison;
    eprintln!("{c}; {:.0} s", run.sitl.wall_s);
    assert!(problems.is_empty(), "{problems:#?}");
    assert_eq!(c.episodes, 60);
    assert!(
        c.p_value > 0.05,
        "end to end {:.3} vs Monte Carlo {:.3}: p = {:.4}",
        c.sitl_success_rate,
        c.mc_success_rate,
        c.p_value
    );

    // The same summary.json as `radiovis-sim mc`: same keys, one row, the same worlds.
    let sitl = serde_json::to_value(run.sitl.summary("sitl")).unwrap();
    let mc = serde_json::to_value(run.mc.summary("mc")).unwrap();
    let keys = |v: &serde_json::Value| -> Vec<String> {
        let mut k: Vec<String> = v["rows"][0].as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(keys(&sitl), keys(&mc));
    assert_eq!(sitl["rows"].as_array().unwrap().len(), 1);
    assert_eq!(sitl["rows"][0]["tests"], 60);
    assert_eq!(
        sitl["rows"][0]["detected"].as_u64().unwrap() as usize,
        c.sitl_detected
    );
}

/// The demo's world: its RF+V row, the strategy and world 0; and what the Monte Carlo
/// predicts for this world (the row's first scenario) over 100 independent estimator draws.
fn demo_world_and_prediction() -> (ExperimentConfig, Strategy, World, Prediction) {
    let cfg = experiment("demo.toml");
    let exp = batch::single_row(&cfg, None, "RF+V", 1).unwrap();
    let world = World::generate(&exp, 0);
    let strategy = Strategy::parse("RF+V").unwrap();
    let prediction = e2e::predict(&exp, &exp.scenarios[0], &strategy, &world, 100);
    (exp, strategy, world, prediction)
}

#[test]
fn demo_world_is_detected_within_the_predicted_frames_and_tracked() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (exp, strategy, world, prediction) = demo_world_and_prediction();
    let scenario = &exp.scenarios[0];
    let latest = prediction.t_d.iter().flatten().max().copied();
    eprintln!(
        "demo world (seed {}): Monte Carlo detects in {}/100, t_D median {:?}, p90 {:?}, \
         latest {latest:?}",
        exp.seed, prediction.detected, prediction.t_d_p50, prediction.t_d_p90
    );
    assert!(
        prediction.detect_rate >= 0.99,
        "the demo's world should be one the Monte Carlo nearly always solves: {prediction:?}"
    );

    let setup = e2e::setup(&exp, scenario, &strategy, &world, 30.0).unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let mut progress = Vec::new();
    let ep = runtime
        .block_on(e2e::run(
            setup,
            Duration::from_secs(60),
            Duration::from_millis(250),
            |p| progress.push(p.clone()),
        ))
        .unwrap();
    assert!(
        unexpected_drops(&ep).is_empty(),
        "{:?}",
        unexpected_drops(&ep)
    );
    assert_eq!(
        ep.result.frames, exp.frames,
        "a continue episode runs T_W frames"
    );
    let t_d = ep.result.t_d.expect("the target is detected");
    eprintln!(
        "end to end: t_D {t_d}, {} detections, error after detection {:?}",
        ep.truth.iter().filter(|t| t.detected).count(),
        &ep.result.error_m[t_d as usize..]
            .iter()
            .map(|e| e.round())
            .collect::<Vec<_>>()
    );
    assert!(
        t_d <= latest.unwrap(),
        "detected at frame {t_d}, later than any of the Monte Carlo's 100 replicas ({latest:?})"
    );
    // Tracked: over the last 50 frames the followed estimate stays as close to the target as
    // the Monte Carlo (the camera on the SITL's gimbal) keeps it in this world. The pixel
    // likelihood (demo.toml extends search.toml) holds the replicas' median errors within
    // 0.4-0.7 m; the end-to-end median may exceed the worst of them by at most 1 m (a frame's
    // timing, the target moving 1.4 m per frame). With the binary likelihood they were
    // 7.6-105 m (docs/experiments.md).
    let tail_median = |errors: &[f64]| {
        let mut tail = errors[errors.len() - 50..].to_vec();
        tail.sort_by(f64::total_cmp);
        0.5 * (tail[24] + tail[25])
    };
    let flown = e2e::as_flown(&exp);
    let mut mc_tails: Vec<f64> = (0..100)
        .map(|k| {
            let r = radiovis_sim::episode::run_episode_replica(
                &flown,
                scenario,
                &strategy,
                &world,
                k,
                |_, _| {},
            );
            tail_median(&r.error_m)
        })
        .collect();
    mc_tails.sort_by(f64::total_cmp);
    let e2e_tail = tail_median(&ep.result.error_m);
    eprintln!(
        "median error over the last 50 frames: end to end {e2e_tail:.1} m; Monte Carlo \
         replicas {:.1} / {:.1} / {:.1} m (min / median / max)",
        mc_tails[0], mc_tails[50], mc_tails[99]
    );
    assert!(
        e2e_tail <= mc_tails[99] + 1.0,
        "tracking error {e2e_tail:.1} m, Monte Carlo replicas' worst {:.1} m",
        mc_tails[99]
    );
    // Progress was reported while the episode ran, with beliefs and errors.
    assert!(progress.len() >= 8, "{} progress reports", progress.len());
    assert!(progress
        .iter()
        .any(|p| p.error_m.is_some() && p.estimate.is_some()));
    // The camera's footprint of every frame is on the ground (the map can draw it).
    let camera = e2e::setup(&exp, scenario, &strategy, &world, 30.0)
        .unwrap()
        .service
        .camera;
    for t in &ep.truth {
        let q =
            nalgebra::UnitQuaternion::from_euler_angles(0.0, t.gimbal_pitch_rad, t.gimbal_yaw_rad);
        let view = radiovis::models::CameraView::from_gimbal_attitude(
            camera,
            nalgebra::Vector3::from(t.uav_ned_m),
            &q,
        );
        assert!(view.footprint().is_some(), "frame {}: {t:?}", t.frame_seq);
    }
}

/// A gimbal camera with onboard tracking (CAMERA_TRACKING_IMAGE_STATUS instead of
/// RADIOVIS_DETECTION, stamped on arrival): the service fuses its frames and detects the demo's
/// target end to end.
#[test]
fn a_tracking_status_camera_reaches_a_detection() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (exp, strategy, world, prediction) = demo_world_and_prediction();
    let scenario = &exp.scenarios[0];
    let latest = prediction.t_d.iter().flatten().max().copied().unwrap();
    let mut setup = e2e::setup(&exp, scenario, &strategy, &world, 30.0).unwrap();
    setup.sitl.detector.output = radiovis::config::CameraSource::TrackingStatus;
    setup.service.sensors.camera_source = radiovis::config::CameraSource::TrackingStatus;
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let ep = runtime
        .block_on(e2e::run(
            setup,
            Duration::from_secs(60),
            Duration::from_secs(3600),
            |_| {},
        ))
        .unwrap();
    assert!(
        unexpected_drops(&ep).is_empty(),
        "{:?}",
        unexpected_drops(&ep)
    );
    // Every frame the SITL exposed was fused (the service numbers them in arrival order).
    assert!(
        ep.status.frames + ep.status.frames_before_search >= u64::from(exp.frames),
        "{} frames fused, {} before the search, of {}",
        ep.status.frames,
        ep.status.frames_before_search,
        exp.frames
    );
    let t_d = ep.result.t_d.expect("the target is detected");
    assert!(
        t_d <= latest,
        "detected at frame {t_d}, later than any of the Monte Carlo's 100 replicas ({latest})"
    );
    assert!(
        ep.status.first_detection_seq.is_some(),
        "the service saw the detection"
    );
}
