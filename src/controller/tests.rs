use super::*;
use crate::models::axis_ground_point;
use approx::assert_relative_eq;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const H: f64 = 10.0;

fn camera(focal_m: f64) -> Camera {
    Camera::paper(focal_m)
}

/// The paper's gradient controller (20.1 m per frame, margins 1.5 / 1.2), projected.
fn config(gain_position: f64, gain_gimbal: f64) -> ControllerConfig {
    ControllerConfig {
        kind: ControllerKind::Gradient,
        gain_position,
        gain_gimbal,
        ..ControllerConfig::default()
    }
}

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(5)
}

/// One step of `ctl` from a nadir pose at the origin towards `target`, without an energy limit.
fn from_origin(ctl: &Controller, target: &Vector2<f64>) -> ControlOutput {
    ctl.step(
        &Pose::nadir(Vector2::zeros()),
        target,
        f64::INFINITY,
        &mut rng(),
    )
}

#[test]
fn normalized_steps_are_gain_metres_long() {
    // 201 steps of 0.1 m straight at a far target: 20.1 m along the bearing.
    let ctl = Controller::new(config(0.1, 0.0), &camera(0.05), H).unwrap();
    let target = Vector2::new(300.0, 400.0);
    let out = from_origin(&ctl, &target);
    assert_relative_eq!(out.displacement_m, 20.1, epsilon = 1e-9);
    assert_relative_eq!(
        out.pose.c_ne_m,
        Vector2::new(0.6, 0.8) * 20.1,
        epsilon = 1e-9
    );
    assert_eq!(out.iterations, 201);
}

#[test]
fn raw_gradient_is_geometric_by_hand() {
    // c_{k+1} - p = (1 - G) (c_k - p): after 201 iterations c = p (1 - 0.9^201).
    let mut cfg = config(0.1, 0.0);
    cfg.gradient = Gradient::Raw;
    let ctl = Controller::new(cfg, &camera(0.05), H).unwrap();
    let target = Vector2::new(10.0, -4.0);
    let out = from_origin(&ctl, &target);
    assert_relative_eq!(
        out.pose.c_ne_m,
        target * (1.0 - 0.9f64.powi(201)),
        epsilon = 1e-9
    );
}

#[test]
fn near_target_ends_within_one_step() {
    let ctl = Controller::new(config(0.1, 0.0), &camera(0.05), H).unwrap();
    let target = Vector2::new(3.0, -2.0);
    let out = from_origin(&ctl, &target);
    assert!((out.pose.c_ne_m - target).norm() <= 0.1 + 1e-9);
}

#[test]
fn energy_bounds_the_frame_displacement_exactly() {
    let ctl = Controller::new(config(0.1, 0.0), &camera(0.05), H).unwrap();
    let target = Vector2::new(100.0, 0.0);
    let start = Pose::nadir(Vector2::new(1.0, 1.0));
    let out = ctl.step(&start, &target, 3.25, &mut rng());
    assert_relative_eq!(out.displacement_m, 3.25, epsilon = 1e-12);
    let bearing = (target - start.c_ne_m).normalize();
    assert_relative_eq!(
        out.pose.c_ne_m,
        start.c_ne_m + 3.25 * bearing,
        epsilon = 1e-12
    );
    let none = ctl.step(&start, &target, 0.0, &mut rng());
    assert_eq!(none.pose.c_ne_m, start.c_ne_m);
    let mut cfg = config(0.1, 0.0);
    cfg.max_step_m = Some(2.0);
    let limited = Controller::new(cfg, &camera(0.05), H).unwrap();
    assert_relative_eq!(
        limited
            .step(&start, &target, 3.25, &mut rng())
            .displacement_m,
        2.0,
        epsilon = 1e-12
    );
}

#[test]
fn gimbal_alone_points_the_axis_at_a_reachable_target() {
    // Static platform: tilting by atan(5 / 10) puts the axis on a target 5 m north.
    let ctl = Controller::new(config(0.0, 5e-4), &camera(0.05), H).unwrap();
    let target = Vector2::new(5.0, -3.0);
    let out = from_origin(&ctl, &target);
    assert_eq!(out.displacement_m, 0.0);
    let g = axis_ground_point(&out.pose, H).unwrap();
    assert!((g - target).norm() < 0.2, "g = {g}");
    assert!(ctl.limits().feasible(out.pose.pan_rad, out.pose.tilt_rad));
}

#[test]
fn gimbal_saturates_on_a_far_target() {
    let ctl = Controller::new(config(0.0, 5e-4), &camera(0.05), H).unwrap();
    let lim = *ctl.limits();
    let out = from_origin(&ctl, &Vector2::new(200.0, 0.0));
    // theta = atan(0.75): the box is pi/2 - 1.5 theta = 0.6057 rad; the diagonal,
    // pi/2 - 1.2 atan(0.075 / (sqrt(2) 0.05)) = 0.5930 rad, is tighter and binds.
    assert_relative_eq!(
        lim.pan_tilt_max_rad,
        FRAC_PI_2 - 1.5 * 0.75f64.atan(),
        epsilon = 1e-12
    );
    let diag = FRAC_PI_2 - 1.2 * (0.075 / (2f64.sqrt() * 0.05)).atan();
    assert_relative_eq!(lim.diagonal_max_rad, diag, epsilon = 1e-12);
    assert_relative_eq!(out.pose.tilt_rad, diag, epsilon = 1e-12);
    assert_eq!(out.pose.pan_rad, 0.0);
}

#[test]
fn paper_clamp_pins_wide_lenses_to_the_upper_bound() {
    // f = 20 mm: 1.5 theta > pi/2, so numpy.clip(x, lo, hi) with lo > hi returns hi.
    let mut cfg = config(0.1, 5e-4);
    cfg.constraints = ConstraintMode::Paper;
    let ctl = Controller::new(cfg, &camera(0.02), H).unwrap();
    let hi = ctl.limits().pan_tilt_max_rad;
    assert!(hi < 0.0);
    let out = from_origin(&ctl, &Vector2::new(30.0, 20.0));
    assert_eq!((out.pose.pan_rad, out.pose.tilt_rad), (hi, hi));
    // Projection mode pins the empty box to nadir instead.
    let proj = Controller::new(config(0.1, 5e-4), &camera(0.02), H).unwrap();
    let out = from_origin(&proj, &Vector2::new(30.0, 20.0));
    assert_eq!((out.pose.pan_rad, out.pose.tilt_rad), (0.0, 0.0));
}

#[test]
fn paper_diagonal_rule_shrinks_five_times_then_moves_one_axis() {
    // Start on the diagonal limit with the target further out: every shrunk proposal still
    // violates the rule, so after 5 shrinks one axis moves and the other is zeroed.
    let mut cfg = config(0.0, 5e-4);
    cfg.constraints = ConstraintMode::Paper;
    cfg.pan_tilt_margin = 0.0;
    cfg.tau_max = 0;
    let ctl = Controller::new(cfg, &camera(0.05), H).unwrap();
    let t = ctl.limits().diagonal_max_rad.tan() / 2f64.sqrt();
    let start = Pose {
        c_ne_m: Vector2::zeros(),
        pan_rad: -t.atan(),
        tilt_rad: t.atan(),
    };
    assert!(
        (GimbalLimits::diagonal_angle_rad(start.pan_rad, start.tilt_rad)
            - ctl.limits().diagonal_max_rad)
            .abs()
            < 1e-12,
        "the start is on the diagonal limit"
    );
    let mut zero_pan = 0;
    for seed in 0..200 {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let out = ctl.step(&start, &Vector2::new(500.0, 500.0), f64::INFINITY, &mut r);
        assert_eq!(out.iterations, 6, "one iteration plus five shrinks");
        let (a, b) = (out.pose.pan_rad, out.pose.tilt_rad);
        assert!(a == 0.0 || b == 0.0, "one axis zeroed: {a} {b}");
        if a == 0.0 {
            zero_pan += 1;
        }
    }
    // p = 1/2 each: 200 draws, 5 sigma = 35.
    assert!((zero_pan - 100i32).abs() < 36, "{zero_pan}");
}

#[test]
fn projection_retracts_onto_the_diagonal() {
    let lim = GimbalLimits::new(&camera(0.05), 0.0, 1.2);
    let (a, b) = lim.project(1.2, -1.2);
    assert_relative_eq!(
        GimbalLimits::diagonal_angle_rad(a, b),
        lim.diagonal_max_rad,
        epsilon = 1e-12
    );
    assert_relative_eq!(a, -b, epsilon = 1e-12);
    assert!(lim.feasible(a, b));
}

fn arb_pose() -> impl Strategy<Value = (f64, f64, f64, f64)> {
    (
        -100.0..100.0f64,
        -100.0..100.0f64,
        -1.0..1.0f64,
        -1.0..1.0f64,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(42), ..ProptestConfig::default() })]

    #[test]
    fn pan_tilt_stay_within_limits_and_energy_is_never_exceeded(
        (cn, ce, a0, b0) in arb_pose(),
        (tn, te) in (-300.0..300.0f64, -300.0..300.0f64),
        focal_m in 0.02..0.1f64,
        energy in prop_oneof![Just(f64::INFINITY), 0.0..30.0f64],
        raw in any::<bool>(),
        gain_position in 0.0..2.0f64,
        gain_gimbal in 0.0..0.05f64,
        rate in prop_oneof![Just(None), (0.0..0.3f64).prop_map(Some)],
        step in prop_oneof![Just(None), (0.0..10.0f64).prop_map(Some)],
    ) {
        let mut cfg = config(gain_position, gain_gimbal);
        if raw { cfg.gradient = Gradient::Raw; }
        cfg.max_gimbal_step_rad = rate;
        cfg.max_step_m = step;
        let ctl = Controller::new(cfg, &camera(focal_m), H).unwrap();
        let (a0, b0) = ctl.limits().project(a0, b0);
        let start = Pose { c_ne_m: Vector2::new(cn, ce), pan_rad: a0, tilt_rad: b0 };
        let out = ctl.step(&start, &Vector2::new(tn, te), energy, &mut rng());
        prop_assert!(ctl.limits().feasible(out.pose.pan_rad, out.pose.tilt_rad),
            "infeasible {:?}", out.pose);
        prop_assert!(out.displacement_m <= energy + 1e-9);
        if let Some(s) = step { prop_assert!(out.displacement_m <= s + 1e-9); }
        if let Some(r) = rate {
            prop_assert!((out.pose.pan_rad - a0).abs() <= r + 1e-9);
            prop_assert!((out.pose.tilt_rad - b0).abs() <= r + 1e-9);
        }
        prop_assert!(out.pose.c_ne_m.iter().all(|x| x.is_finite()));
    }
}

/// The angle from nadir of the highest of the image's four corner rays, for a camera on
/// `mount` at pan/tilt `(a, b)`.
fn highest_corner_rad(mount: Mount, cam: &Camera, a: f64, b: f64) -> f64 {
    let r = mount.rotation(a, b);
    let (u, v) = (
        0.5 * cam.width_px / cam.focal_px(),
        0.5 * cam.height_px / cam.focal_px(),
    );
    [(-u, -v), (u, -v), (-u, v), (u, v)]
        .iter()
        .map(|&(x, y)| {
            let ray = r * nalgebra::Vector3::new(x, y, 1.0);
            (ray.z / ray.norm()).acos()
        })
        .fold(0.0, f64::max)
}

/// The highest corner over the boundary of `limits` (72 directions projected from far out).
fn highest_on_boundary(mount: Mount, cam: &Camera, limits: &GimbalLimits) -> f64 {
    (0..72)
        .map(|k| {
            let phi = std::f64::consts::TAU * k as f64 / 72.0;
            let (a, b) = limits.project(1.5 * phi.cos(), 1.5 * phi.sin());
            assert!(limits.feasible(a, b));
            highest_corner_rad(mount, cam, a, b)
        })
        .fold(0.0, f64::max)
}

/// The paper's rule bounds `delta + gamma_d` (the diagonal ray through `(tan alpha, tan beta)`
/// plus the half-diagonal) by `pi/2 - (m_d - 1) gamma_d`. A yaw/pitch gimbal's limits hold
/// its level image's highest rays to exactly that, and to no less where the diagonal binds
/// before the box (50-100 mm); the box is the pan-tilt camera's.
#[test]
fn a_yaw_pitch_gimbal_holds_its_highest_rays_to_the_rule_s_clearance() {
    let (m_psi, m_d) = (1.5, 1.2);
    for focal in [0.02, 0.03, 0.05, 0.08, 0.1] {
        let cam = camera(focal);
        let pan_tilt = GimbalLimits::for_mount(Mount::PanTilt, &cam, m_psi, m_d);
        assert_eq!(pan_tilt, GimbalLimits::new(&cam, m_psi, m_d));
        let yaw_pitch = GimbalLimits::for_mount(Mount::YawPitch, &cam, m_psi, m_d);
        assert_eq!(yaw_pitch.pan_tilt_max_rad, pan_tilt.pan_tilt_max_rad);
        assert!(yaw_pitch.diagonal_max_rad >= pan_tilt.diagonal_max_rad);
        let clearance = FRAC_PI_2 - (m_d - 1.0) * cam.half_diagonal_rad();
        let highest = highest_on_boundary(Mount::YawPitch, &cam, &yaw_pitch);
        assert!(
            highest <= clearance + 1e-9,
            "f {focal}: {highest} > {clearance}"
        );
        if focal >= 0.05 {
            assert_relative_eq!(highest, clearance, epsilon = 1e-6);
        }
    }
    // Without the rule (m_d = 0) neither mount has a diagonal limit.
    let free = GimbalLimits::for_mount(Mount::YawPitch, &camera(0.05), m_psi, 0.0);
    assert_relative_eq!(free.diagonal_max_rad, FRAC_PI_2, epsilon = 1e-7);
}

#[test]
fn the_level_image_s_top_corners_are_its_highest_rays_at_any_azimuth() {
    let cam = camera(0.05);
    for (a, b) in [(0.3, 0.0), (0.0, -0.5), (0.4, 0.4), (-0.6, 0.2)] {
        let axis = (f64::cos(a) * f64::cos(b)).acos();
        assert_relative_eq!(
            cam.level_top_corner_rad(axis),
            highest_corner_rad(Mount::YawPitch, &cam, a, b),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            cam.level_axis_max_rad(cam.level_top_corner_rad(axis)),
            axis,
            epsilon = 1e-9
        );
    }
}
