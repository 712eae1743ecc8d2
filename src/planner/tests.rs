use super::*;
use crate::controller::{Controller, ControllerKind};
use approx::assert_relative_eq;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const H: f64 = 10.0;

fn camera(focal_m: f64) -> Camera {
    Camera::paper(focal_m)
}

const DETECTION: DetectionModel = DetectionModel::PAPER;

/// The paper's controller limits (20.1 m per frame, margins 1.5 / 1.2) with the planner on.
fn config() -> ControllerConfig {
    let config = ControllerConfig::default();
    assert_eq!(config.kind, ControllerKind::Search);
    config
}

fn still() -> Gaussian2 {
    Gaussian2::isotropic(Vector2::zeros(), 0.0).unwrap()
}

fn planner(cfg: ControllerConfig, focal_m: f64) -> Planner {
    Planner::new(&cfg, &camera(focal_m), DETECTION, H, &still()).unwrap()
}

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(11)
}

/// The particles of a belief, owned.
struct Cloud {
    north: Vec<f64>,
    east: Vec<f64>,
    weights: Vec<f64>,
}

impl Cloud {
    /// The belief over these particles.
    fn belief(&self) -> Belief<'_> {
        Belief {
            north: &self.north,
            east: &self.east,
            weights: &self.weights,
        }
    }
}

/// `n` particles around `centre` (a seeded Gaussian cloud), equal weights.
fn cloud(n: usize, centre: Vector2<f64>, sigma: f64, seed: u64) -> Cloud {
    let g = Gaussian2::isotropic(centre, sigma).unwrap();
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let (mut north, mut east) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let p = g.sample(&mut r);
        north.push(p.x);
        east.push(p.y);
    }
    Cloud {
        north,
        east,
        weights: vec![1.0 / n as f64; n],
    }
}

/// Searching (not tracking) from `pose` with `belief`, `residual_energy_m` left and
/// `frames_left` to go.
fn searching(
    pose: Pose,
    belief: Belief<'_>,
    residual_energy_m: f64,
    frames_left: Option<u32>,
) -> Situation<'_> {
    Situation {
        pose,
        belief,
        residual_energy_m,
        frames_left,
        tracking: false,
    }
}

/// Searching from straight above the origin, looking down.
fn searching_from_origin(
    belief: Belief<'_>,
    residual_energy_m: f64,
    frames_left: Option<u32>,
) -> Situation<'_> {
    searching(
        Pose::nadir(Vector2::zeros()),
        belief,
        residual_energy_m,
        frames_left,
    )
}

#[test]
fn one_particle_in_and_out_of_view_by_hand() {
    // f = 50 mm at 10 m: the nadir footprint is +-7.5 m. A particle 3 m north of the point
    // below the camera is seen at d = sqrt(109) m with Upsilon(d); one 8 m east is not.
    let p = planner(config(), 0.05);
    let at = Pose::nadir(Vector2::new(1.0, 2.0));
    let inside = Belief {
        north: &[4.0],
        east: &[2.0],
        weights: &[1.0],
    };
    let upsilon = DETECTION.probability(109f64.sqrt(), 0.05);
    assert_relative_eq!(
        p.detection_probability(&inside, &[at]),
        upsilon,
        epsilon = 1e-12
    );
    let outside = Belief {
        north: &[1.0],
        east: &[10.0],
        weights: &[1.0],
    };
    assert_eq!(p.detection_probability(&outside, &[at]), 0.0);
    // Weights scale it: half the mass inside, half outside.
    let both = Belief {
        north: &[4.0, 1.0],
        east: &[2.0, 10.0],
        weights: &[0.5, 0.5],
    };
    assert_relative_eq!(
        p.detection_probability(&both, &[at]),
        0.5 * upsilon,
        epsilon = 1e-12
    );
}

#[test]
fn the_footprints_scored_are_the_mounts() {
    // Off its axes a pan-tilt camera's image is rolled against a yaw/pitch gimbal's: a ground
    // point seen by one and not by the other is scored by the mount the planner is told.
    let mut p = planner(config(), 0.05);
    let at = Pose {
        c_ne_m: Vector2::new(1.0, 2.0),
        pan_rad: 0.4,
        tilt_rad: 0.5,
    };
    let views = |mount| CameraView::from_pose_on(mount, camera(0.05), &at, H);
    let (pan_tilt, yaw_pitch) = (views(Mount::PanTilt), views(Mount::YawPitch));
    let only = |a: &CameraView, b: &CameraView| {
        (-40..=40)
            .flat_map(|i| (-40..=40).map(move |j| Vector2::new(i as f64, j as f64)))
            .find(|g| a.sees_ground(g) && !b.sees_ground(g))
            .expect("the footprints differ")
    };
    let cases = [
        (only(&pan_tilt, &yaw_pitch), Mount::PanTilt),
        (only(&yaw_pitch, &pan_tilt), Mount::YawPitch),
    ];
    for (g, seen_by) in cases {
        let belief = Belief {
            north: &[g.x],
            east: &[g.y],
            weights: &[1.0],
        };
        for mount in [Mount::PanTilt, Mount::YawPitch] {
            p.set_mount(mount);
            assert_eq!(p.mount(), mount);
            let pd = p.detection_probability(&belief, &[at]);
            assert_eq!(pd > 0.0, mount == seen_by, "{g:?} on {mount:?}: {pd}");
        }
    }
}

#[test]
fn overlapping_frames_count_a_particle_once() {
    let p = planner(config(), 0.05);
    let belief = Belief {
        north: &[0.0, 30.0],
        east: &[0.0, 0.0],
        weights: &[0.5, 0.5],
    };
    let u = DETECTION.probability(H, 0.05);
    let here = Pose::nadir(Vector2::zeros());
    let there = Pose::nadir(Vector2::new(30.0, 0.0));
    // The same footprint twice: at least one detection is 1 - (1 - U)^2, not 2 U.
    assert_relative_eq!(
        p.detection_probability(&belief, &[here, here]),
        0.5 * (1.0 - (1.0 - u).powi(2)),
        epsilon = 1e-12
    );
    // Two disjoint footprints, one particle each: the probabilities add.
    assert_relative_eq!(
        p.detection_probability(&belief, &[here, there]),
        0.5 * u + 0.5 * u,
        epsilon = 1e-12
    );
    // Footprints overlapping by a strip: a particle in the strip counts once.
    let shifted = Pose::nadir(Vector2::new(5.0, 0.0));
    let strip = Belief {
        north: &[3.0],
        east: &[0.0],
        weights: &[1.0],
    };
    let (u1, u2) = (
        DETECTION.probability(109f64.sqrt(), 0.05),
        DETECTION.probability(104f64.sqrt(), 0.05),
    );
    assert_relative_eq!(
        p.detection_probability(&strip, &[here, shifted]),
        1.0 - (1.0 - u1) * (1.0 - u2),
        epsilon = 1e-12
    );
}

#[test]
fn the_process_mean_moves_particles_along_the_plan() {
    // Particles drift 4 m north per frame: a particle at the origin is under the camera at
    // (8, 0) in frame 2 of the plan, not in frame 1 (f = 100 mm: +-3.75 m footprint).
    let drift = Gaussian2::isotropic(Vector2::new(4.0, 0.0), 0.0).unwrap();
    let p = Planner::new(&config(), &camera(0.1), DETECTION, H, &drift).unwrap();
    let belief = Belief {
        north: &[0.0],
        east: &[0.0],
        weights: &[1.0],
    };
    let over = Pose::nadir(Vector2::new(8.0, 0.0));
    let u = DETECTION.probability(H, 0.1);
    assert_eq!(p.detection_probability(&belief, &[over]), 0.0);
    assert_relative_eq!(
        p.detection_probability(&belief, &[Pose::nadir(Vector2::zeros()), over]),
        u,
        epsilon = 1e-12
    );
}

#[test]
fn with_one_frame_the_plan_is_the_best_candidate() {
    // No refinement and no look-ahead: the executed pose is the candidate of largest P_det.
    let mut cfg = config();
    cfg.search.horizon = 1;
    cfg.search.refine_rounds = 0;
    cfg.search.lookahead_weight = 0.0;
    for (focal, centre, seed) in [
        (0.05, Vector2::new(25.0, -10.0), 1),
        (0.09, Vector2::new(-8.0, 14.0), 2),
        (0.025, Vector2::new(40.0, 40.0), 3),
    ] {
        let mut p = planner(cfg, focal);
        let particles = cloud(300, centre, 12.0, seed);
        let situation = searching_from_origin(particles.belief(), f64::INFINITY, None);
        let candidates = p.candidates(&situation, &mut rng());
        let best = candidates
            .iter()
            .map(|c| p.detection_probability(&situation.belief, &[*c]))
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(best > 0.05, "the cloud is within reach: {best}");
        let out = p.plan(&situation, &mut rng());
        let chosen = p.detection_probability(&situation.belief, &[out.pose]);
        assert_relative_eq!(chosen, best, epsilon = 1e-9);
        assert_relative_eq!(out.p_det, best, epsilon = 1e-9);
    }
}

#[test]
fn refinement_and_horizon_never_lower_the_first_frame_objective_below_a_candidate() {
    // With refinement on, the executed plan's own P_det is at least the best H = 1 candidate's.
    let particles = cloud(300, Vector2::new(12.0, 5.0), 6.0, 4);
    let belief = particles.belief();
    let situation = Situation {
        tracking: true,
        ..searching_from_origin(belief, f64::INFINITY, None)
    };
    let mut cfg = config();
    cfg.search.lookahead_weight = 0.0;
    cfg.search.process_noise = ProcessNoise::Never;
    let mut p = planner(cfg, 0.05);
    let candidates = p.candidates(&situation, &mut rng());
    let best = candidates
        .iter()
        .map(|c| p.detection_probability(&belief, &[*c]))
        .fold(0.0, f64::max);
    let out = p.plan(&situation, &mut rng());
    assert!(out.p_det >= best - 1e-12, "{} < {best}", out.p_det);
}

#[test]
fn a_static_platform_keeps_its_position_and_a_fixed_gimbal_its_angles() {
    let particles = cloud(300, Vector2::new(30.0, 0.0), 10.0, 5);
    let situation = searching(
        Pose {
            c_ne_m: Vector2::new(1.0, 2.0),
            pan_rad: 0.1,
            tilt_rad: -0.2,
        },
        particles.belief(),
        f64::INFINITY,
        None,
    );
    let mut cfg = config();
    cfg.gain_position = 0.0;
    let out = planner(cfg, 0.08).plan(&situation, &mut rng());
    assert_eq!(out.pose.c_ne_m, situation.pose.c_ne_m);
    assert_eq!(out.displacement_m, 0.0);
    assert!(
        out.pose.tilt_rad > 0.2,
        "looks north at the cloud: {:?}",
        out.pose
    );
    let mut cfg = config();
    cfg.gain_gimbal = 0.0;
    let out = planner(cfg, 0.08).plan(&situation, &mut rng());
    assert_eq!((out.pose.pan_rad, out.pose.tilt_rad), (0.1, -0.2));
    assert!(out.displacement_m > 10.0, "flies towards the cloud");
}

#[test]
fn the_same_seed_gives_the_same_plan() {
    let particles = cloud(300, Vector2::new(-60.0, 80.0), 40.0, 6);
    let situation = searching_from_origin(particles.belief(), 250.0, Some(80));
    let mut a = planner(config(), 0.06);
    let mut b = planner(config(), 0.06);
    let first = a.plan(&situation, &mut rng());
    assert_eq!(first, b.plan(&situation, &mut rng()));
    // The scratch buffers carry nothing over: planning again gives the same pose.
    assert_eq!(first, a.plan(&situation, &mut rng()));
}

#[test]
fn nothing_in_reach_flies_towards_the_belief() {
    // The whole belief is 300 m away: every candidate has P_det = 0 and the look-ahead term
    // moves the UAV a full step towards it.
    let particles = cloud(300, Vector2::new(300.0, 0.0), 10.0, 7);
    let situation = searching_from_origin(particles.belief(), f64::INFINITY, None);
    let out = planner(config(), 0.05).plan(&situation, &mut rng());
    assert_relative_eq!(out.displacement_m, 20.1, epsilon = 1e-9);
    assert!(out.pose.c_ne_m.x > 19.0, "{:?}", out.pose);
}

#[test]
fn an_energy_price_keeps_the_uav_still_when_moving_gains_nothing() {
    // Inside the reserve, with a price, and a belief it can already see from where it is,
    // the planner stays; with the price off it may move.
    let particles = cloud(300, Vector2::new(0.0, 0.0), 1.0, 8);
    let situation = searching_from_origin(particles.belief(), 50.0, Some(90));
    let mut cfg = config();
    cfg.search.energy_reserve_m = 100.0;
    cfg.search.energy_price = 1.0;
    let out = planner(cfg, 0.05).plan(&situation, &mut rng());
    assert_eq!(out.displacement_m, 0.0);
    assert!(out.p_det > 0.9);
}

#[test]
fn steering_gradient_is_the_gradient_controller() {
    let mut cfg = config();
    cfg.kind = ControllerKind::Gradient;
    let mut steering = Steering::new(&cfg, &camera(0.05), DETECTION, H, &still()).unwrap();
    let controller = Controller::new(cfg, &camera(0.05), H).unwrap();
    let particles = cloud(10, Vector2::new(30.0, 0.0), 10.0, 9);
    let pose = Pose::nadir(Vector2::new(-5.0, 3.0));
    let target = Vector2::new(40.0, -20.0);
    let situation = searching(pose, particles.belief(), 15.0, None);
    assert_eq!(
        steering.step(&situation, &target, &mut rng()),
        controller.step(&pose, &target, 15.0, &mut rng())
    );
}

#[test]
fn bad_parameters_are_refused() {
    let mut cfg = config();
    cfg.search.horizon = 0;
    let Err(ControllerError(problems)) = Planner::new(&cfg, &camera(0.05), DETECTION, H, &still())
    else {
        panic!("horizon 0 accepted");
    };
    assert_eq!(problems, ["search.horizon = 0: must be in [1, 16]"]);
    let mut cfg = config();
    cfg.search.energy_price = f64::NAN;
    assert!(Planner::new(&cfg, &camera(0.05), DETECTION, H, &still()).is_err());
}

#[test]
fn non_finite_particles_are_ignored() {
    let belief = Belief {
        north: &[f64::NAN, 2.0, f64::INFINITY],
        east: &[0.0, 1.0, 0.0],
        weights: &[0.3, 0.4, 0.3],
    };
    let situation = searching_from_origin(belief, f64::INFINITY, None);
    let out = planner(config(), 0.05).plan(&situation, &mut rng());
    assert!(out.pose.c_ne_m.iter().all(|x| x.is_finite()));
    assert!(out.p_det.is_finite() && out.p_det > 0.0);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, rng_seed: proptest::test_runner::RngSeed::Fixed(42), ..ProptestConfig::default() })]

    #[test]
    fn every_executed_pose_is_feasible_and_within_the_step_and_energy(
        (cn, ce) in (-50.0..50.0f64, -50.0..50.0f64),
        (a0, b0) in (-1.5..1.5f64, -1.5..1.5f64),
        (bn, be, spread) in (-150.0..150.0f64, -150.0..150.0f64, 0.5..80.0f64),
        focal_m in 0.02..0.1f64,
        energy in prop_oneof![Just(f64::INFINITY), 0.0..40.0f64],
        step in prop_oneof![Just(None), (0.0..15.0f64).prop_map(Some)],
        rate in prop_oneof![Just(None), (0.0..0.4f64).prop_map(Some)],
        diagonal_margin in prop_oneof![Just(1.2), Just(0.0)],
        horizon in 1u32..4,
        tracking in any::<bool>(),
        price in prop_oneof![Just(0.0), 0.0..3.0f64],
        seed in 0u64..1000,
    ) {
        let mut cfg = config();
        cfg.max_step_m = step;
        cfg.max_gimbal_step_rad = rate;
        cfg.diagonal_margin = diagonal_margin;
        cfg.search.horizon = horizon;
        cfg.search.energy_price = price;
        cfg.search.energy_reserve_m = 1e9;
        let process = Gaussian2::from_rows(Vector2::new(0.5, -0.5), [[10.0, 1.0], [1.0, 10.0]]).unwrap();
        let mut p = Planner::new(&cfg, &camera(focal_m), DETECTION, H, &process).unwrap();
        let (a0, b0) = p.limits().project(a0, b0);
        let particles = cloud(300, Vector2::new(bn, be), spread, seed);
        let start = Pose { c_ne_m: Vector2::new(cn, ce), pan_rad: a0, tilt_rad: b0 };
        let situation = Situation {
            tracking,
            ..searching(start, particles.belief(), energy, Some(50))
        };
        let out = p.plan(&situation, &mut ChaCha8Rng::seed_from_u64(seed));
        prop_assert!(p.limits().feasible(out.pose.pan_rad, out.pose.tilt_rad), "infeasible {:?}", out.pose);
        let d = (out.pose.c_ne_m - start.c_ne_m).norm();
        prop_assert!((d - out.displacement_m).abs() <= 1e-9);
        prop_assert!(d <= energy + 1e-9, "{d} > energy {energy}");
        prop_assert!(d <= 20.1 + 1e-9);
        if let Some(s) = step { prop_assert!(d <= s + 1e-9, "{d} > step {s}"); }
        if let Some(r) = rate {
            prop_assert!((out.pose.pan_rad - a0).abs() <= r + 1e-9);
            prop_assert!((out.pose.tilt_rad - b0).abs() <= r + 1e-9);
        }
        prop_assert!((0.0..=1.0 + 1e-12).contains(&out.p_det));
    }
}
