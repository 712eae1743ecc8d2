//! Pinhole camera on a pan-tilt gimbal (`docs/models.md`, the paper's eq. obs_c).
//!
//! Camera frame: x = image u (right), y = image v (down), z = optical axis. At nadir
//! (pan = tilt = 0) the optical axis is NED down, u points east and v points south. Pan `alpha`
//! rotates about the NED north axis and tilt `beta` about the NED east axis:
//! `R_world_cam = R_y(beta) * R_x(alpha) * R_nadir`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics: `width_px x height_px` sensor of square pixels with pitch `pixel_pitch_m`,
/// focal length `focal_m`, principal point at the image centre. A configuration table may leave
/// fields out: they default to [`Camera::paper`] at 50 mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Camera {
    /// Image width in pixels (> 0).
    pub width_px: f64,
    /// Image height in pixels (> 0).
    pub height_px: f64,
    /// Pixel pitch in metres (> 0), e.g. 0.25e-3.
    pub pixel_pitch_m: f64,
    /// Focal length in metres (> 0), e.g. 0.05.
    pub focal_m: f64,
}

impl Default for Camera {
    /// The paper's camera at 50 mm.
    fn default() -> Self {
        Self::paper(0.05)
    }
}

impl Camera {
    /// The paper's camera: a 300 x 300 pixel sensor with 0.25 mm pixels, at focal length
    /// `focal_m` (the paper draws it in 20..100 mm).
    pub const fn paper(focal_m: f64) -> Self {
        Self {
            width_px: 300.0,
            height_px: 300.0,
            pixel_pitch_m: 0.25e-3,
            focal_m,
        }
    }

    /// Focal length in pixels, `f_m / px_m`.
    pub fn focal_px(&self) -> f64 {
        self.focal_m / self.pixel_pitch_m
    }

    /// Horizontal half-angle of view `theta = atan(W px / (2 f))`, radians.
    pub fn half_angle_rad(&self) -> f64 {
        (self.width_px * self.pixel_pitch_m / (2.0 * self.focal_m)).atan()
    }

    /// Half-angle of the image diagonal, `atan(sqrt(W^2 + H^2) px / (2 f))`, radians; for a
    /// square sensor of side `L` this is the paper code's `atan(L / (sqrt(2) f))`.
    pub fn half_diagonal_rad(&self) -> f64 {
        (self.width_px.hypot(self.height_px) * self.pixel_pitch_m / (2.0 * self.focal_m)).atan()
    }

    /// The angle from nadir of the highest rays of a level image (the top corners, as a
    /// roll-free yaw/pitch gimbal holds the camera: the image's u axis horizontal) when the
    /// optical axis is `axis_rad` from nadir, radians:
    /// `acos((cos d - t_v sin d) / sqrt(1 + t_u^2 + t_v^2))`, `t_u`, `t_v` the tangents of the
    /// horizontal and vertical half-angles. It does not depend on the pointing azimuth.
    pub fn level_top_corner_rad(&self, axis_rad: f64) -> f64 {
        let (t_u, t_v) = self.half_tangents();
        let n = (1.0 + t_u * t_u + t_v * t_v).sqrt();
        ((axis_rad.cos() - t_v * axis_rad.sin()) / n)
            .clamp(-1.0, 1.0)
            .acos()
    }

    /// The largest angle of the optical axis from nadir, in `[0, pi/2]`, at which a level
    /// image's top corners stay within `corner_rad` of nadir (the inverse of
    /// [`Camera::level_top_corner_rad`]).
    pub fn level_axis_max_rad(&self, corner_rad: f64) -> f64 {
        let (t_u, t_v) = self.half_tangents();
        let n = (1.0 + t_u * t_u + t_v * t_v).sqrt();
        // cos d - t_v sin d = sqrt(1 + t_v^2) cos(d + atan t_v).
        let c = n * corner_rad.cos() / (1.0 + t_v * t_v).sqrt();
        (c.clamp(-1.0, 1.0).acos() - t_v.atan()).clamp(0.0, std::f64::consts::FRAC_PI_2)
    }

    /// Tangents of the horizontal and vertical half-angles of view.
    fn half_tangents(&self) -> (f64, f64) {
        let k = self.pixel_pitch_m / (2.0 * self.focal_m);
        (self.width_px * k, self.height_px * k)
    }

    /// Whether image coordinates (pixels) lie on the sensor, `[0, W] x [0, H]`.
    pub fn contains_px(&self, u_px: f64, v_px: f64) -> bool {
        (0.0..=self.width_px).contains(&u_px) && (0.0..=self.height_px).contains(&v_px)
    }
}

/// Controllable platform state `s = (c_x, c_y, alpha, beta)` of the paper's eq. platform_state:
/// planar UAV position in NED metres and gimbal pan/tilt in radians. Altitude is fixed elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Planar position (north, east) of the camera focal point, metres.
    pub c_ne_m: Vector2<f64>,
    /// Pan `alpha` about NED north, radians.
    pub pan_rad: f64,
    /// Tilt `beta` about NED east, radians.
    pub tilt_rad: f64,
}

impl Pose {
    /// A pose at planar position `c_ne_m` with the camera at nadir.
    pub fn nadir(c_ne_m: Vector2<f64>) -> Self {
        Self {
            c_ne_m,
            pan_rad: 0.0,
            tilt_rad: 0.0,
        }
    }
}

/// Rotation from the camera frame to NED for pan `alpha` and tilt `beta`.
pub fn pan_tilt_rotation(pan_rad: f64, tilt_rad: f64) -> Matrix3<f64> {
    // Columns: camera x (u) = east, camera y (v) = south, camera z (axis) = down.
    let r_nadir = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r_x = Rotation3::from_axis_angle(&Vector3::x_axis(), pan_rad);
    let r_y = Rotation3::from_axis_angle(&Vector3::y_axis(), tilt_rad);
    r_y.matrix() * r_x.matrix() * r_nadir
}

/// Camera axes in a gimbal's body frame (x forward is the optical axis, y right, z down): image
/// u is the gimbal's y axis, image v its z axis, the optical axis its x axis (columns).
pub const R_GIMBAL_CAM: Matrix3<f64> = Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);

/// How the camera is turned to a pan/tilt pose. Both mounts put the optical axis at
/// [`pan_tilt_axis_ned`](super::gimbal::pan_tilt_axis_ned); they differ in the image's roll
/// about it, so in how the footprint is turned on the ground.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mount {
    /// The paper's pan-tilt camera, [`pan_tilt_rotation`] (the Monte Carlo's).
    #[default]
    PanTilt,
    /// A roll-free yaw/pitch gimbal: the attitude the service commands
    /// ([`pan_tilt_to_gimbal_q`](super::gimbal::pan_tilt_to_gimbal_q)), which ArduPilot's and
    /// PX4's mounts and the SITL's gimbal hold. The image's u axis stays horizontal, so the
    /// footprint turns with the pointing azimuth.
    YawPitch,
}

impl Mount {
    /// Rotation from the camera frame to NED at pan `pan_rad` and tilt `tilt_rad`. A yaw/pitch
    /// gimbal's yaw is taken as 0 at nadir, where it is undefined (the footprint is then the
    /// pan-tilt camera's).
    pub fn rotation(self, pan_rad: f64, tilt_rad: f64) -> Matrix3<f64> {
        match self {
            Self::PanTilt => pan_tilt_rotation(pan_rad, tilt_rad),
            Self::YawPitch => {
                let (q, _) = super::gimbal::pan_tilt_to_gimbal_q(pan_rad, tilt_rad, 0.0);
                q.to_rotation_matrix().matrix() * R_GIMBAL_CAM
            }
        }
    }
}

/// A camera placed in the world: intrinsics, focal point in NED and attitude. This is what the
/// likelihoods project with, so it can be built from pan/tilt (simulation, Monte Carlo) or from
/// the attitude a real gimbal reported at exposure time (service).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    camera: Camera,
    c_ned_m: Vector3<f64>,
    /// `R_world_cam^T`: rows are the camera axes expressed in NED.
    r_cam_world: Matrix3<f64>,
    focal_px: f64,
}

impl CameraView {
    /// A view from focal point `c_ned_m` with rotation `r_world_cam` (camera -> NED).
    pub fn new(camera: Camera, c_ned_m: Vector3<f64>, r_world_cam: Matrix3<f64>) -> Self {
        Self {
            camera,
            c_ned_m,
            r_cam_world: r_world_cam.transpose(),
            focal_px: camera.focal_px(),
        }
    }

    /// The view of `pose` flown at `altitude_m` above the ground (focal point at z = -h).
    pub fn from_pose(camera: Camera, pose: &Pose, altitude_m: f64) -> Self {
        Self::from_pose_on(Mount::PanTilt, camera, pose, altitude_m)
    }

    /// The view of `pose` flown at `altitude_m` with the camera on `mount`.
    pub fn from_pose_on(mount: Mount, camera: Camera, pose: &Pose, altitude_m: f64) -> Self {
        let c = Vector3::new(pose.c_ne_m.x, pose.c_ne_m.y, -altitude_m);
        Self::new(camera, c, mount.rotation(pose.pan_rad, pose.tilt_rad))
    }

    /// The view of a gimbal whose body frame (x forward, y right, z down) has attitude
    /// `q_ned_gimbal` relative to NED: the optical axis is the gimbal's x axis, image u its y
    /// axis and image v its z axis. Pitch -90 deg (yaw 0) is nadir with u east, v south.
    pub fn from_gimbal_attitude(
        camera: Camera,
        c_ned_m: Vector3<f64>,
        q_ned_gimbal: &UnitQuaternion<f64>,
    ) -> Self {
        Self::new(
            camera,
            c_ned_m,
            q_ned_gimbal.to_rotation_matrix().matrix() * R_GIMBAL_CAM,
        )
    }

    /// The camera intrinsics.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Focal point in NED, metres.
    pub fn position_ned_m(&self) -> Vector3<f64> {
        self.c_ned_m
    }

    /// Pinhole projection of a NED point to pixels `(u, v)`; `None` if it is not in front of the
    /// camera (depth <= 0). The result may lie outside the sensor.
    #[inline]
    pub fn project(&self, p_ned_m: &Vector3<f64>) -> Option<Vector2<f64>> {
        let p_cam = self.r_cam_world * (p_ned_m - self.c_ned_m);
        if p_cam.z <= 0.0 {
            return None;
        }
        let half_w = 0.5 * self.camera.width_px;
        let half_h = 0.5 * self.camera.height_px;
        Some(Vector2::new(
            self.focal_px * p_cam.x / p_cam.z + half_w,
            self.focal_px * p_cam.y / p_cam.z + half_h,
        ))
    }

    /// Projection of the ground point (north, east, 0), pixels; see [`CameraView::project`].
    #[inline]
    pub fn project_ground(&self, p_ne_m: &Vector2<f64>) -> Option<Vector2<f64>> {
        self.project(&Vector3::new(p_ne_m.x, p_ne_m.y, 0.0))
    }

    /// Whether the ground point (north, east, 0) is in the field of view: in front of the camera
    /// and projected onto `[0, W] x [0, H]`.
    #[inline]
    pub fn sees_ground(&self, p_ne_m: &Vector2<f64>) -> bool {
        self.project_ground(p_ne_m)
            .is_some_and(|px| self.camera.contains_px(px.x, px.y))
    }

    /// The ground point (north, east) seen at pixel `(u, v)`: the inverse of
    /// [`CameraView::project_ground`]. `None` when the pixel's ray does not reach the ground
    /// ahead of the camera.
    pub fn ground_of_pixel(&self, u_px: f64, v_px: f64) -> Option<Vector2<f64>> {
        let ray_cam = Vector3::new(
            (u_px - 0.5 * self.camera.width_px) / self.focal_px,
            (v_px - 0.5 * self.camera.height_px) / self.focal_px,
            1.0,
        );
        let ray = self.r_cam_world.transpose() * ray_cam;
        // Down is +z: the ground (z = 0) lies -c_z ahead along z.
        if ray.z <= 1e-12 || self.c_ned_m.z >= 0.0 {
            return None;
        }
        let k = -self.c_ned_m.z / ray.z;
        Some((self.c_ned_m + k * ray).xy())
    }

    /// The field of view on the ground: the ground points of the four image corners (in order
    /// around the image), or `None` if a corner's ray misses the ground.
    pub fn footprint(&self) -> Option<[Vector2<f64>; 4]> {
        let (w, h) = (self.camera.width_px, self.camera.height_px);
        Some([
            self.ground_of_pixel(0.0, 0.0)?,
            self.ground_of_pixel(w, 0.0)?,
            self.ground_of_pixel(w, h)?,
            self.ground_of_pixel(0.0, h)?,
        ])
    }

    /// 3D distance from the focal point to the ground point (north, east, 0), metres.
    #[inline]
    pub fn distance_to_ground_m(&self, p_ne_m: &Vector2<f64>) -> f64 {
        (Vector3::new(p_ne_m.x, p_ne_m.y, 0.0) - self.c_ned_m).norm()
    }
}

/// Ground point of the optical axis for pose `s` at altitude `h`:
/// `g = c + h [tan(beta), -tan(alpha) / cos(beta)]` (north, east), metres. `None` when the
/// axis does not reach the ground (`cos(alpha) cos(beta) <= 0`).
pub fn axis_ground_point(pose: &Pose, altitude_m: f64) -> Option<Vector2<f64>> {
    (pose.pan_rad.cos() * pose.tilt_rad.cos() > 0.0)
        .then(|| axis_ground_point_formula(pose, altitude_m))
}

/// The closed form `c + h [tan(beta), -tan(alpha) / cos(beta)]` evaluated for any angles, as
/// the authors' controller does (past +-pi/2 it is the point where the axis line, extended
/// backwards, meets the ground). Metres.
pub fn axis_ground_point_formula(pose: &Pose, altitude_m: f64) -> Vector2<f64> {
    let (a, b) = (pose.pan_rad, pose.tilt_rad);
    pose.c_ne_m + altitude_m * Vector2::new(b.tan(), -a.tan() / b.cos())
}

/// The pan/tilt whose optical axis from planar position `c_ne_m` at altitude `h` meets the
/// ground at `g_ne_m`: the inverse of [`axis_ground_point`],
/// `tan(beta) = (g_n - c_n) / h`, `tan(alpha) = (c_e - g_e) cos(beta) / h`. Radians; any
/// ground point has one (the angles approach +-pi/2 as it recedes to the horizon).
pub fn aim_at(c_ne_m: &Vector2<f64>, g_ne_m: &Vector2<f64>, altitude_m: f64) -> (f64, f64) {
    let tilt = ((g_ne_m.x - c_ne_m.x) / altitude_m).atan();
    let pan = ((c_ne_m.y - g_ne_m.y) * tilt.cos() / altitude_m).atan();
    (pan, tilt)
}

/// Partial derivatives `(dg/dalpha, dg/dbeta)` of [`axis_ground_point`] (`dg/dc` is the
/// identity): `dg/dalpha = h [0, -sec^2(alpha) / cos(beta)]`,
/// `dg/dbeta = h [sec^2(beta), -tan(alpha) tan(beta) / cos(beta)]`. Metres per radian.
pub fn axis_ground_point_jacobian(pose: &Pose, altitude_m: f64) -> (Vector2<f64>, Vector2<f64>) {
    let (a, b) = (pose.pan_rad, pose.tilt_rad);
    let (cos_a, cos_b) = (a.cos(), b.cos());
    let d_alpha = Vector2::new(0.0, -altitude_m / (cos_a * cos_a * cos_b));
    let d_beta = Vector2::new(
        altitude_m / (cos_b * cos_b),
        -altitude_m * a.tan() * b.tan() / cos_b,
    );
    (d_alpha, d_beta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn cam() -> Camera {
        // 300 x 300 px, 0.25 mm pitch, 50 mm: f_px = 200, theta = atan(0.75).
        Camera {
            width_px: 300.0,
            height_px: 300.0,
            pixel_pitch_m: 0.25e-3,
            focal_m: 0.05,
        }
    }

    #[test]
    fn intrinsics_by_hand() {
        let c = cam();
        assert_relative_eq!(c.focal_px(), 200.0, epsilon = 1e-12);
        assert_relative_eq!(c.half_angle_rad(), 0.75f64.atan(), epsilon = 1e-15);
        // L = 75 mm: atan(0.075 / (sqrt(2) 0.05)).
        assert_relative_eq!(
            c.half_diagonal_rad(),
            (0.075 / (2f64.sqrt() * 0.05)).atan(),
            epsilon = 1e-15
        );
    }

    #[test]
    fn footprint_by_hand_and_ground_of_pixel_inverts_projection() {
        // Nadir at 10 m: corners 7.5 m out on both axes (u east, v south).
        let v = CameraView::from_pose(cam(), &Pose::nadir(Vector2::new(3.0, 4.0)), 10.0);
        let f = v.footprint().unwrap();
        for (p, want) in f
            .iter()
            .zip([(10.5, -3.5), (10.5, 11.5), (-4.5, 11.5), (-4.5, -3.5)])
        {
            assert_relative_eq!(p.x, want.0, epsilon = 1e-9);
            assert_relative_eq!(p.y, want.1, epsilon = 1e-9);
        }
        // Tilted views: pixel -> ground -> pixel is the identity.
        let pose = Pose {
            c_ne_m: Vector2::new(-2.0, 5.0),
            pan_rad: 0.3,
            tilt_rad: -0.4,
        };
        let v = CameraView::from_pose(cam(), &pose, 10.0);
        for (u, w) in [(0.0, 0.0), (150.0, 150.0), (300.0, 17.0), (42.0, 300.0)] {
            let g = v.ground_of_pixel(u, w).unwrap();
            let px = v.project_ground(&g).unwrap();
            assert_relative_eq!(px.x, u, epsilon = 1e-9);
            assert_relative_eq!(px.y, w, epsilon = 1e-9);
        }
        // A ray above the horizon misses the ground.
        let level = CameraView::from_pose(
            cam(),
            &Pose {
                c_ne_m: Vector2::zeros(),
                pan_rad: 0.0,
                tilt_rad: 1.5,
            },
            10.0,
        );
        assert!(level.footprint().is_none());
    }

    #[test]
    fn nadir_projection_by_hand() {
        // UAV at (0, 0, -10), nadir: the footprint half-width is h tan(theta) = 7.5 m.
        let v = CameraView::from_pose(cam(), &Pose::nadir(Vector2::zeros()), 10.0);
        let centre = v.project_ground(&Vector2::zeros()).unwrap();
        assert_relative_eq!(centre, Vector2::new(150.0, 150.0), epsilon = 1e-9);
        // 1 m east -> u grows by f_px / h = 20 px; 1 m north -> v shrinks by 20 px.
        let east = v.project_ground(&Vector2::new(0.0, 1.0)).unwrap();
        assert_relative_eq!(east, Vector2::new(170.0, 150.0), epsilon = 1e-9);
        let north = v.project_ground(&Vector2::new(1.0, 0.0)).unwrap();
        assert_relative_eq!(north, Vector2::new(150.0, 130.0), epsilon = 1e-9);
        // Footprint corners are exactly on the sensor's corners: inside (closed interval).
        for (n, e, u, vv) in [
            (7.5, 7.5, 300.0, 0.0),
            (7.5, -7.5, 0.0, 0.0),
            (-7.5, -7.5, 0.0, 300.0),
            (-7.5, 7.5, 300.0, 300.0),
        ] {
            let p = Vector2::new(n, e);
            let px = v.project_ground(&p).unwrap();
            assert_relative_eq!(px, Vector2::new(u, vv), epsilon = 1e-9);
            assert!(v.sees_ground(&(p * (1.0 - 1e-9))), "corner {p:?} inside");
            assert!(
                !v.sees_ground(&(p * (1.0 + 1e-6))),
                "past corner {p:?} outside"
            );
        }
        assert!(!v.sees_ground(&Vector2::new(0.0, 7.6)));
    }

    #[test]
    fn point_behind_camera_is_not_seen() {
        // Tilt 60 deg: the optical axis points north-down; a ground point far south, and any
        // point above the camera, are behind the image plane.
        let pose = Pose {
            c_ne_m: Vector2::zeros(),
            pan_rad: 0.0,
            tilt_rad: 60f64.to_radians(),
        };
        let v = CameraView::from_pose(cam(), &pose, 10.0);
        assert!(v.project(&Vector3::new(0.0, 0.0, -20.0)).is_none());
        assert!(v.project_ground(&Vector2::new(-100.0, 0.0)).is_none());
        assert!(!v.sees_ground(&Vector2::new(-100.0, 0.0)));
        // The axis ground point is at 10 tan(60 deg) north and projects to the image centre.
        let g = axis_ground_point(&pose, 10.0).unwrap();
        assert_relative_eq!(g, Vector2::new(10.0 * 3f64.sqrt(), 0.0), epsilon = 1e-9);
        assert_relative_eq!(
            v.project_ground(&g).unwrap(),
            Vector2::new(150.0, 150.0),
            epsilon = 1e-9
        );
    }

    #[test]
    fn pan_moves_the_axis_west() {
        // Pan +alpha about north turns the down axis towards -east: g_e = -h tan(alpha).
        let pose = Pose {
            c_ne_m: Vector2::new(5.0, 7.0),
            pan_rad: 0.3,
            tilt_rad: 0.0,
        };
        let g = axis_ground_point(&pose, 10.0).unwrap();
        assert_relative_eq!(
            g,
            Vector2::new(5.0, 7.0 - 10.0 * 0.3f64.tan()),
            epsilon = 1e-12
        );
    }

    #[test]
    fn axis_ground_point_is_the_image_centre_everywhere() {
        // g(s) from the closed form agrees with the rotation used for projection.
        for i in -7..=7 {
            for j in -7..=7 {
                let pose = Pose {
                    c_ne_m: Vector2::new(1.0, -2.0),
                    pan_rad: i as f64 * 0.2,
                    tilt_rad: j as f64 * 0.2,
                };
                let g = axis_ground_point(&pose, 10.0).unwrap();
                let v = CameraView::from_pose(cam(), &pose, 10.0);
                let px = v.project_ground(&g).unwrap();
                assert_relative_eq!(px, Vector2::new(150.0, 150.0), epsilon = 1e-6);
            }
        }
    }

    #[test]
    fn aim_at_inverts_the_axis_ground_point() {
        let c = Vector2::new(3.0, -4.0);
        for g in [
            Vector2::new(3.0, -4.0),
            Vector2::new(20.0, 5.0),
            Vector2::new(-35.0, -60.0),
            Vector2::new(0.5, 80.0),
        ] {
            let (pan, tilt) = aim_at(&c, &g, 10.0);
            let pose = Pose {
                c_ne_m: c,
                pan_rad: pan,
                tilt_rad: tilt,
            };
            assert_relative_eq!(axis_ground_point(&pose, 10.0).unwrap(), g, epsilon = 1e-9);
        }
        // Straight below: nadir.
        assert_eq!(aim_at(&c, &c, 10.0), (0.0, 0.0));
    }

    #[test]
    fn jacobian_matches_finite_differences_over_the_range() {
        let h = 10.0;
        let step = 1e-6;
        let n = 40;
        let lim = std::f64::consts::FRAC_PI_2 - 0.1;
        for i in 0..=n {
            for j in 0..=n {
                let a = -lim + 2.0 * lim * i as f64 / n as f64;
                let b = -lim + 2.0 * lim * j as f64 / n as f64;
                let pose = Pose {
                    c_ne_m: Vector2::new(3.0, 4.0),
                    pan_rad: a,
                    tilt_rad: b,
                };
                let (da, db) = axis_ground_point_jacobian(&pose, h);
                let at = |a: f64, b: f64| {
                    axis_ground_point(
                        &Pose {
                            pan_rad: a,
                            tilt_rad: b,
                            ..pose
                        },
                        h,
                    )
                    .unwrap()
                };
                let fd_a = (at(a + step, b) - at(a - step, b)) / (2.0 * step);
                let fd_b = (at(a, b + step) - at(a, b - step)) / (2.0 * step);
                let scale = 1.0 + da.norm().max(db.norm());
                assert_relative_eq!(da, fd_a, epsilon = 1e-5 * scale);
                assert_relative_eq!(db, fd_b, epsilon = 1e-5 * scale);
            }
        }
    }

    #[test]
    fn a_yaw_pitch_mount_points_the_axis_as_pan_tilt_with_the_image_u_axis_level() {
        let (camera, h) = (cam(), 40.0);
        let c = Vector2::new(3.0, -7.0);
        for (pan, tilt) in [(0.3, 0.0), (0.0, 0.5), (-0.4, 0.6), (0.7, -0.2)] {
            let pose = Pose {
                c_ne_m: c,
                pan_rad: pan,
                tilt_rad: tilt,
            };
            let r = Mount::YawPitch.rotation(pan, tilt);
            let axis = Mount::PanTilt.rotation(pan, tilt).column(2).into_owned();
            assert_relative_eq!(r.column(2).into_owned(), axis, epsilon = 1e-12);
            // Roll-free: image u stays horizontal (it is the gimbal's y axis).
            assert!(r[(2, 0)].abs() < 1e-12, "u axis {:?}", r.column(0));
            // It is the view of the attitude the service commands for this pan/tilt.
            let (q, _) = crate::models::gimbal::pan_tilt_to_gimbal_q(pan, tilt, 0.0);
            let commanded =
                CameraView::from_gimbal_attitude(camera, Vector3::new(c.x, c.y, -h), &q);
            let planned = CameraView::from_pose_on(Mount::YawPitch, camera, &pose, h);
            let g = Vector2::new(c.x + 4.0, c.y - 9.0);
            assert_eq!(commanded.project_ground(&g), planned.project_ground(&g));
            // Off the two axes the pan-tilt camera's image is rolled against it, so the two see
            // different ground (pure pan or tilt: the same square, turned by 0 or 90 deg).
            let pan_tilt = CameraView::from_pose(camera, &pose, h);
            let differ = (-60..=60)
                .flat_map(|i| (-60..=60).map(move |j| c + Vector2::new(i as f64, j as f64)))
                .filter(|g| pan_tilt.sees_ground(g) != planned.sees_ground(g))
                .count();
            assert_eq!(
                differ > 0,
                pan * tilt != 0.0,
                "pan {pan} tilt {tilt}: {differ}"
            );
        }
        // At nadir both mounts give the same view.
        assert_relative_eq!(
            Mount::YawPitch.rotation(0.0, 0.0),
            Mount::PanTilt.rotation(0.0, 0.0),
            epsilon = 1e-12
        );
    }

    #[test]
    fn gimbal_attitude_at_pitch_minus_90_is_nadir() {
        let q = UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0);
        let c = Vector3::new(0.0, 0.0, -10.0);
        let from_q = CameraView::from_gimbal_attitude(cam(), c, &q);
        let from_pose = CameraView::from_pose(cam(), &Pose::nadir(Vector2::zeros()), 10.0);
        for p in [Vector2::new(1.0, 2.0), Vector2::new(-3.0, 0.5)] {
            assert_relative_eq!(
                from_q.project_ground(&p).unwrap(),
                from_pose.project_ground(&p).unwrap(),
                epsilon = 1e-9
            );
        }
    }
}
