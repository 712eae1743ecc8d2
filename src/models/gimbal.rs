//! Pan/tilt and gimbal attitude quaternions: the geometry between the controller's pan-tilt
//! camera and a two-axis pitch/yaw gimbal (`docs/mavlink.md`, "Gimbal attitude").
//!
//! Pan `alpha` rotates about NED north and tilt `beta` about NED east ([`super::camera`]), so
//! the optical axis in NED is `(cos a sin b, -sin a, cos a cos b)`. A gimbal's body frame is
//! x forward (the optical axis), y right, z down, and its attitude is a quaternion relative to
//! NED (earth frame, yaw relative to north) or relative to the vehicle heading. A two-axis
//! pitch/yaw gimbal cannot reproduce the pan/tilt image roll, only the optical axis; the
//! estimator projects with the attitude the gimbal reports
//! ([`CameraView::from_gimbal_attitude`](super::CameraView::from_gimbal_attitude)), so only the
//! axis has to match. Near nadir the yaw of a pitch/yaw gimbal is undefined (gimbal lock): the
//! previous yaw is kept within [`NADIR_EPS`] of it.

use nalgebra::{UnitQuaternion, Vector3};

/// Horizontal component of the unit optical axis below which it counts as nadir.
pub const NADIR_EPS: f64 = 1e-6;

/// Unit optical axis in NED of pan `pan_rad` and tilt `tilt_rad`.
pub fn pan_tilt_axis_ned(pan_rad: f64, tilt_rad: f64) -> Vector3<f64> {
    let (sa, ca) = pan_rad.sin_cos();
    let (sb, cb) = tilt_rad.sin_cos();
    Vector3::new(ca * sb, -sa, ca * cb)
}

/// Roll-free earth-frame gimbal attitude (`q = R_z(yaw) R_y(pitch)`) whose x axis is the
/// optical axis of pan/tilt: pitch `= -asin(axis_down)` (nadir = -90 deg), yaw
/// `= atan2(axis_east, axis_north)`, or `prev_yaw_rad` when the axis is within [`NADIR_EPS`] of
/// nadir. Returns the quaternion and the yaw it used, radians.
pub fn pan_tilt_to_gimbal_q(
    pan_rad: f64,
    tilt_rad: f64,
    prev_yaw_rad: f64,
) -> (UnitQuaternion<f64>, f64) {
    let (yaw_rad, pitch_rad) = axis_yaw_pitch(&pan_tilt_axis_ned(pan_rad, tilt_rad), prev_yaw_rad);
    (
        UnitQuaternion::from_euler_angles(0.0, pitch_rad, yaw_rad),
        yaw_rad,
    )
}

/// Yaw (from north) and pitch (nadir = -pi/2) of a roll-free pitch/yaw gimbal whose x axis is
/// the unit optical axis `axis_ned`, radians: pitch `= -asin(axis_down)`, yaw
/// `= atan2(axis_east, axis_north)`, or `prev_yaw_rad` within [`NADIR_EPS`] of nadir.
pub fn axis_yaw_pitch(axis_ned: &Vector3<f64>, prev_yaw_rad: f64) -> (f64, f64) {
    let horizontal = axis_ned.x.hypot(axis_ned.y);
    let yaw_rad = if horizontal < NADIR_EPS && axis_ned.z > 0.0 {
        prev_yaw_rad
    } else {
        axis_ned.y.atan2(axis_ned.x)
    };
    (yaw_rad, -axis_ned.z.clamp(-1.0, 1.0).asin())
}

/// Pan/tilt (radians) whose optical axis is the x axis of the earth-frame gimbal attitude
/// `q_ned_gimbal`: pan `= asin(-axis_east)`, tilt `= atan2(axis_north, axis_down)`. Any roll of
/// the gimbal is ignored (it does not move the axis).
pub fn gimbal_q_to_pan_tilt(q_ned_gimbal: &UnitQuaternion<f64>) -> (f64, f64) {
    let axis = q_ned_gimbal * Vector3::x();
    let pan_rad = (-axis.y).clamp(-1.0, 1.0).asin();
    let tilt_rad = axis.x.atan2(axis.z);
    (pan_rad, tilt_rad)
}

/// Earth-frame attitude of a gimbal whose status `q_rel` is relative to the vehicle heading
/// (GIMBAL_DEVICE_ATTITUDE_STATUS without YAW_IN_EARTH_FRAME / YAW_LOCK; roll and pitch are
/// still relative to the horizon): `R_z(vehicle_yaw) * q_rel`.
pub fn vehicle_relative_to_earth(
    q_rel: &UnitQuaternion<f64>,
    vehicle_yaw_rad: f64,
) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), vehicle_yaw_rad) * q_rel
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::models::{axis_ground_point, Camera, CameraView, Pose};
    use approx::assert_relative_eq;
    use nalgebra::Vector2;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn grid() -> impl Iterator<Item = (f64, f64)> {
        let steps: Vec<f64> = (-8..=8)
            .map(|i| f64::from(i) * 10f64.to_radians())
            .collect();
        let s2 = steps.clone();
        steps
            .into_iter()
            .flat_map(move |a| s2.clone().into_iter().map(move |b| (a, b)))
    }

    #[test]
    fn axis_matches_pan_tilt_rotation() {
        for (a, b) in grid() {
            let r = crate::models::camera::pan_tilt_rotation(a, b);
            assert_relative_eq!(r * Vector3::z(), pan_tilt_axis_ned(a, b), epsilon = 1e-12);
        }
    }

    #[test]
    fn round_trip_over_grid() {
        for (a, b) in grid() {
            let (q, yaw) = pan_tilt_to_gimbal_q(a, b, 0.3);
            let axis = q * Vector3::x();
            assert_relative_eq!(axis, pan_tilt_axis_ned(a, b), epsilon = 1e-12);
            let (roll, _pitch, yaw_q) = q.euler_angles();
            assert_relative_eq!(roll, 0.0, epsilon = 1e-12);
            if a == 0.0 && b == 0.0 {
                assert_eq!(yaw, 0.3);
            } else {
                assert_relative_eq!(yaw_q, yaw, epsilon = 1e-12);
            }
            let (a2, b2) = gimbal_q_to_pan_tilt(&q);
            assert_relative_eq!(a2, a, epsilon = 1e-9);
            assert_relative_eq!(b2, b, epsilon = 1e-9);
        }
    }

    #[test]
    fn nadir_is_pitch_minus_90_and_keeps_yaw() {
        for prev in [0.0, 1.0, -2.5] {
            let (q, yaw) = pan_tilt_to_gimbal_q(0.0, 0.0, prev);
            assert_eq!(yaw, prev);
            let (_, pitch, _) = q.euler_angles();
            // Euler extraction is ill-conditioned at -90 deg (error ~ sqrt(eps)).
            assert_relative_eq!(pitch, -FRAC_PI_2, epsilon = 1e-7);
            assert_relative_eq!(q * Vector3::x(), Vector3::z(), epsilon = 1e-12);
        }
        // Within NADIR_EPS: still the previous yaw.
        let (_, yaw) = pan_tilt_to_gimbal_q(1e-8, -1e-8, 0.7);
        assert_eq!(yaw, 0.7);
        // Tilt forward (north) gives yaw 0, pan right... pan +alpha moves the axis west.
        let (_, yaw) = pan_tilt_to_gimbal_q(0.0, 0.2, 1.0);
        assert_relative_eq!(yaw, 0.0);
        let (_, yaw) = pan_tilt_to_gimbal_q(0.2, 0.0, 1.0);
        assert_relative_eq!(yaw, -FRAC_PI_2);
        let (_, yaw) = pan_tilt_to_gimbal_q(0.0, -0.2, 1.0);
        assert_relative_eq!(yaw.abs(), PI);
    }

    #[test]
    fn pan_tilt_from_rolled_gimbal_ignores_roll() {
        let q = UnitQuaternion::from_euler_angles(0.4, -1.0, 0.5);
        let (q_free, _) = {
            let (a, b) = gimbal_q_to_pan_tilt(&q);
            pan_tilt_to_gimbal_q(a, b, 0.0)
        };
        assert_relative_eq!(q * Vector3::x(), q_free * Vector3::x(), epsilon = 1e-12);
    }

    #[test]
    fn vehicle_relative_adds_heading() {
        let q_rel = UnitQuaternion::from_euler_angles(0.0, -0.5, 0.25);
        let q = vehicle_relative_to_earth(&q_rel, 1.0);
        let (roll, pitch, yaw) = q.euler_angles();
        assert_relative_eq!(roll, 0.0, epsilon = 1e-12);
        assert_relative_eq!(pitch, -0.5, epsilon = 1e-12);
        assert_relative_eq!(yaw, 1.25, epsilon = 1e-12);
    }

    #[test]
    fn commanded_ground_point_is_at_image_centre() {
        let camera = Camera {
            width_px: 300.0,
            height_px: 300.0,
            pixel_pitch_m: 0.25e-3,
            focal_m: 0.05,
        };
        let h = 10.0;
        let c = Vector2::new(3.0, -4.0);
        for (a, b) in grid().filter(|(a, b)| a.abs() < 1.2 && b.abs() < 1.2) {
            let pose = Pose {
                c_ne_m: c,
                pan_rad: a,
                tilt_rad: b,
            };
            let g = axis_ground_point(&pose, h).expect("axis reaches the ground");
            let (q, _) = pan_tilt_to_gimbal_q(a, b, 0.0);
            let view = CameraView::from_gimbal_attitude(camera, Vector3::new(c.x, c.y, -h), &q);
            let px = view.project_ground(&g).expect("in front of the camera");
            assert_relative_eq!(px, Vector2::new(150.0, 150.0), epsilon = 1e-6);
            // The pan/tilt view agrees on the centre (only the image roll differs).
            let pt = CameraView::from_pose(camera, &pose, h)
                .project_ground(&g)
                .unwrap();
            assert_relative_eq!(pt, Vector2::new(150.0, 150.0), epsilon = 1e-6);
        }
        // At nadir with yaw 0 the two views agree everywhere (u east, v south).
        let (q, _) = pan_tilt_to_gimbal_q(0.0, 0.0, 0.0);
        let gv = CameraView::from_gimbal_attitude(camera, Vector3::new(c.x, c.y, -h), &q);
        let pv = CameraView::from_pose(camera, &Pose::nadir(c), h);
        let p = Vector2::new(5.0, -1.0);
        assert_relative_eq!(
            gv.project_ground(&p).unwrap(),
            pv.project_ground(&p).unwrap(),
            epsilon = 1e-9
        );
    }
}
