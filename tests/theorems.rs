//! The paper's three theorems, checked numerically with the library's own filter.
//!
//! Two groups of particles start at the same distance from the receiver, on different bearings.
//! Every particle random-walks (unbiased, `sigma^2 I`) and is reweighted by the likelihood of a
//! fixed observation sequence; without resampling, a particle's weight is the product of its
//! likelihoods, so each group's mean weight estimates `E[w | z_1:t]` for its starting point.
//! The groups are compared by `z = |m_i - m_j| / sqrt(se_i^2 + se_j^2)`.

use nalgebra::{Vector2, Vector3};
use radiovis::estimator::{
    FilterConfig, ParticleFilter, RfLikelihood, VisualLikelihood, VisualMode, VisualObservation,
};
use radiovis::models::{Camera, CameraView, DetectionModel, Gaussian2, Pose, RadioModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const H: f64 = 10.0;
const GROUP: usize = 20_000;
const FRAMES: usize = 8;
const RADIO: RadioModel = RadioModel::PAPER;
const DETECTION: DetectionModel = DetectionModel::PAPER;

/// The paper's camera: 300 x 300 px, 0.25 mm pitch, f = 50 mm.
fn camera() -> Camera {
    Camera::paper(0.05)
}

/// Starting points 20 m north and 20 m east of the receiver's start: the same distance.
fn starts() -> (Vector2<f64>, Vector2<f64>) {
    (Vector2::new(20.0, 0.0), Vector2::new(0.0, 20.0))
}

/// Run the two groups through `FRAMES` frames with the receiver at `receiver(t)` and, if
/// `camera_view` is given, a camera miss each frame; return the z-score of the difference of the
/// groups' mean weights.
fn weight_gap(receiver: impl Fn(usize) -> Vector2<f64>, camera_view: Option<CameraView>) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let config = FilterConfig {
        particles: 2 * GROUP,
        resample_threshold: 0.0,
        weight_floor: None,
    };
    let prior = Gaussian2::isotropic(Vector2::zeros(), 1.0).unwrap();
    let process = Gaussian2::isotropic(Vector2::zeros(), 1.0).unwrap();
    let mut filter = ParticleFilter::new(config, prior, process, &mut rng).unwrap();
    let (pi, pj) = starts();
    let north: Vec<f64> = (0..2 * GROUP)
        .map(|k| if k < GROUP { pi.x } else { pj.x })
        .collect();
    let east: Vec<f64> = (0..2 * GROUP)
        .map(|k| if k < GROUP { pi.y } else { pj.y })
        .collect();
    filter.set_particles(&north, &east, &vec![1.0; 2 * GROUP]);
    // The observations: RSSI of a target that sits 14 m south-west, fixed for both groups.
    let target = Vector2::new(-10.0, -10.0);
    let mut obs_rng = ChaCha8Rng::seed_from_u64(7);
    for t in 0..FRAMES {
        filter.predict(&mut rng);
        let c = receiver(t);
        let c3 = Vector3::new(c.x, c.y, -H);
        let d = (Vector3::new(target.x, target.y, 0.0) - c3).norm();
        let z = [RADIO.sample(d, &mut obs_rng)];
        let rf = RfLikelihood::new(c3, RADIO.path_loss, RADIO.sigma_db, &z);
        let visual = camera_view.map(|v| {
            VisualLikelihood::new(v, DETECTION, VisualObservation::Miss, VisualMode::Binary)
        });
        filter.update(&(rf, visual), &mut rng);
    }
    let w = filter.weights();
    let stats = |s: &[f64]| {
        let m = s.iter().sum::<f64>() / s.len() as f64;
        let var = s.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (s.len() - 1) as f64;
        (m, (var / s.len() as f64).sqrt())
    };
    let (mi, si) = stats(&w[..GROUP]);
    let (mj, sj) = stats(&w[GROUP..]);
    (mi - mj).abs() / si.hypot(sj)
}

#[test]
fn theorem_1_static_receiver_rf_only_keeps_the_ring_ambiguity() {
    let z = weight_gap(|_| Vector2::zeros(), None);
    assert!(
        z < 4.0,
        "equal-distance groups differ by {z:.2} standard errors"
    );
}

#[test]
fn theorem_2_a_moving_receiver_breaks_the_ambiguity() {
    // The receiver flies east at 4 m per frame.
    let z = weight_gap(|t| Vector2::new(0.0, 4.0 * (t + 1) as f64), None);
    assert!(
        z > 10.0,
        "moving receiver: groups differ by only {z:.2} standard errors"
    );
}

#[test]
fn theorem_3_vision_breaks_the_ambiguity_on_a_static_platform() {
    // Static platform; the camera tilts north so the first group's region is in its FoV
    // (tilt atan(2) puts the axis 20 m north) and misses the target every frame.
    let pose = Pose {
        c_ne_m: Vector2::zeros(),
        pan_rad: 0.0,
        tilt_rad: 2f64.atan(),
    };
    let view = CameraView::from_pose(camera(), &pose, H);
    assert!(view.sees_ground(&starts().0) && !view.sees_ground(&starts().1));
    let z = weight_gap(|_| Vector2::zeros(), Some(view));
    assert!(
        z > 10.0,
        "radio-visual: groups differ by only {z:.2} standard errors"
    );
}
