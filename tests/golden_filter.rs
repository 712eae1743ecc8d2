//! A golden trajectory of the particle filter: 50 frames of scripted RSSI and camera
//! observations along a fixed flight, the filter seeded, and the per-frame MAP, mean and N_eff
//! compared with `tests/fixtures/filter_trajectory.csv`. Any change to the filter's numbers
//! (prediction, likelihoods, normalisation, resampling, the estimate) shows here, even one that
//! every property test still accepts.
//!
//! Each value must match within a relative tolerance of [`REL_TOL`] (1e-9, of the larger
//! magnitude or of 1 when both are smaller): room for a compiler's reordering of floating point
//! sums, not for a changed model.
//!
//! When a change of the numbers is intended, regenerate the fixture with
//! `RADIOVIS_BLESS=1 cargo test --test golden_filter` and commit it with the change that
//! explains it; without the variable the test only compares.

use std::fmt::Write as _;
use std::path::PathBuf;

use nalgebra::{Vector2, Vector3};
use radiovis::estimator::{
    Estimate, FilterConfig, ParticleFilter, RfLikelihood, VisualLikelihood, VisualMode,
    VisualObservation,
};
use radiovis::models::{Camera, CameraView, DetectionModel, Gaussian2, PathLoss, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Relative tolerance of every compared value.
const REL_TOL: f64 = 1e-9;
/// Frames of the scripted flight.
const FRAMES: u32 = 50;
/// The environment variable that rewrites the fixture instead of comparing with it.
const BLESS: &str = "RADIOVIS_BLESS";
const HEADER: &str = "frame,map_n_m,map_e_m,mean_n_m,mean_e_m,n_eff";

const TARGET_NE_M: [f64; 2] = [20.0, -15.0];
const ALTITUDE_M: f64 = 20.0;
const CAMERA: Camera = Camera {
    width_px: 640.0,
    height_px: 480.0,
    pixel_pitch_m: 6e-6,
    focal_m: 0.004,
};
const DETECTION: DetectionModel = DetectionModel::PAPER;
const PATH_LOSS: PathLoss = PathLoss::PAPER;
const SIGMA_DB: f64 = 4.0;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/filter_trajectory.csv")
}

/// The UAV at frame `k`: from the origin toward the target at 0.5 m a frame, camera at nadir.
fn uav_ne_m(k: u32) -> Vector2<f64> {
    let target = Vector2::from(TARGET_NE_M);
    target * (0.5 * f64::from(k) / target.norm()).min(1.0)
}

/// The RSSI received at frame `k`: the path loss at the true distance plus a fixed
/// pseudo-noise of up to 3 dB.
fn rssi_dbm(k: u32, receiver: &Vector3<f64>) -> f64 {
    let target = Vector3::new(TARGET_NE_M[0], TARGET_NE_M[1], 0.0);
    PATH_LOSS.rssi_dbm((receiver - target).norm()) + 3.0 * (1.7 * f64::from(k)).sin()
}

/// The detector at frame `k`: the target's pixel (1.5 px off) on every other frame that sees
/// it, a miss otherwise.
fn observation(k: u32, view: &CameraView) -> VisualObservation {
    let target = Vector2::from(TARGET_NE_M);
    match view.project_ground(&target) {
        Some(px) if k % 2 == 0 && view.sees_ground(&target) => VisualObservation::Hit {
            u_px: px.x + 1.5,
            v_px: px.y - 1.5,
        },
        _ => VisualObservation::Miss,
    }
}

/// The filter's estimate after each scripted frame.
fn trajectory() -> Vec<Estimate> {
    let mut rng = ChaCha8Rng::seed_from_u64(20_240_611);
    let prior = Gaussian2::isotropic(Vector2::new(5.0, 0.0), 25.0).unwrap();
    let process = Gaussian2::isotropic(Vector2::zeros(), 0.5).unwrap();
    let cfg = FilterConfig {
        particles: 2_000,
        resample_threshold: 0.5,
        weight_floor: None,
    };
    let mut filter = ParticleFilter::new(cfg, prior, process, &mut rng).unwrap();
    (0..FRAMES)
        .map(|k| {
            let c = uav_ne_m(k);
            let receiver = Vector3::new(c.x, c.y, -ALTITUDE_M);
            let rf = RfLikelihood::new(receiver, PATH_LOSS, SIGMA_DB, &[rssi_dbm(k, &receiver)]);
            let view = CameraView::from_pose(CAMERA, &Pose::nadir(c), ALTITUDE_M);
            let visual = VisualLikelihood::new(
                view,
                DETECTION,
                observation(k, &view),
                VisualMode::Pixel { sigma_px: 8.0 },
            );
            filter.step(&(rf, visual), &mut rng).0
        })
        .collect()
}

fn row(e: &Estimate) -> [f64; 5] {
    [
        e.map_ne_m.x,
        e.map_ne_m.y,
        e.mean_ne_m.x,
        e.mean_ne_m.y,
        e.n_eff,
    ]
}

/// The trajectory as CSV, each value in its shortest exact decimal form.
fn to_csv(estimates: &[Estimate]) -> String {
    let mut out = format!("{HEADER}\n");
    for (k, e) in estimates.iter().enumerate() {
        let values: Vec<String> = row(e).iter().map(|v| format!("{v:?}")).collect();
        writeln!(out, "{k},{}", values.join(",")).unwrap();
    }
    out
}

/// The fixture's rows, each `[map_n, map_e, mean_n, mean_e, n_eff]`.
fn parse_csv(text: &str) -> Vec<[f64; 5]> {
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(HEADER), "fixture header");
    lines
        .enumerate()
        .map(|(k, line)| {
            let fields: Vec<&str> = line.split(',').collect();
            assert_eq!(fields.len(), 6, "fixture line {}: {line}", k + 2);
            assert_eq!(fields[0], k.to_string(), "fixture frame number");
            let mut v = [0.0; 5];
            for (slot, f) in v.iter_mut().zip(&fields[1..]) {
                *slot = f
                    .parse()
                    .unwrap_or_else(|e| panic!("fixture line {}: {f}: {e}", k + 2));
            }
            v
        })
        .collect()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= REL_TOL * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn the_filter_follows_its_golden_trajectory() {
    let estimates = trajectory();
    if std::env::var_os(BLESS).is_some_and(|v| v == "1") {
        std::fs::create_dir_all(fixture().parent().unwrap()).unwrap();
        std::fs::write(fixture(), to_csv(&estimates)).unwrap();
        eprintln!("{BLESS}=1: wrote {}", fixture().display());
        return;
    }
    let text = std::fs::read_to_string(fixture()).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (create it with {BLESS}=1 cargo test --test golden_filter)",
            fixture().display()
        )
    });
    let golden = parse_csv(&text);
    assert_eq!(golden.len(), estimates.len(), "frames in the fixture");
    let names = ["map_n_m", "map_e_m", "mean_n_m", "mean_e_m", "n_eff"];
    for (k, (want, e)) in golden.iter().zip(&estimates).enumerate() {
        let got = row(e);
        for ((name, w), g) in names.iter().zip(want).zip(&got) {
            assert!(
                close(*w, *g),
                "frame {k}: {name} {g:?}, golden {w:?} (relative tolerance {REL_TOL:e}); if \
                 the change is intended, regenerate with {BLESS}=1"
            );
        }
    }
}

/// The scripted flight exercises what the golden file is meant to guard: the filter converges
/// on the target from RSSI and detections, and resamples on the way.
#[test]
fn the_scripted_flight_converges_and_resamples() {
    let estimates = trajectory();
    let target = Vector2::from(TARGET_NE_M);
    let first = (estimates[0].mean_ne_m - target).norm();
    let last = estimates.last().unwrap();
    assert!(
        (last.mean_ne_m - target).norm() < 2.0 && (last.map_ne_m - target).norm() < 2.0,
        "final estimate {last:?}, from {first:.1} m off"
    );
    let hits = (0..FRAMES)
        .filter(|&k| {
            let view = CameraView::from_pose(CAMERA, &Pose::nadir(uav_ne_m(k)), ALTITUDE_M);
            matches!(observation(k, &view), VisualObservation::Hit { .. })
        })
        .count();
    assert!(hits >= 5, "{hits} detections in the script");
    // A resampling step resets N_eff to N; the frames between show the weights' spread.
    let resampled = estimates.iter().filter(|e| e.n_eff == 2_000.0).count();
    let min_neff = estimates
        .iter()
        .map(|e| e.n_eff)
        .fold(f64::INFINITY, f64::min);
    assert!(resampled >= 3, "{resampled} resampling steps");
    assert!(
        min_neff < 1_500.0,
        "the weights never spread: N_eff >= {min_neff}"
    );
}

/// The CSV writer and reader round-trip every value exactly (the comparison's tolerance is
/// for the filter, not the file).
#[test]
fn the_fixture_format_round_trips_exactly() {
    let estimates = trajectory();
    let parsed = parse_csv(&to_csv(&estimates));
    for (p, e) in parsed.iter().zip(&estimates) {
        assert_eq!(p, &row(e));
    }
}
