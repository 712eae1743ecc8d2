//! The hidden world of the SITL, with the same truth models as the Monte Carlo runner: the
//! target's biased random walk ([`radiovis::models::Gaussian2`], `p += q` per camera frame,
//! frame 0 included), RSSI every `T_RF` frames from the true 3D distance
//! ([`RadioModel::rssi_with_noise`]), and one detector output per frame: detected iff the
//! target is in the field of view of the camera as it is now (vehicle position + gimbal
//! attitude, [`CameraView`]) and `u < Upsilon` ([`DetectionModel`]). Random draws come from
//! [`FrameDraws`] of `(seed, world.test)`, the same per-frame draws as the Monte Carlo's world
//! of that test.

use std::io::Write;

use super::config::SitlConfig;
use crate::world::FrameDraws;
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use radiovis::mavlink::decode::RSSI_RANGE_DBM;
use radiovis::models::gimbal::gimbal_q_to_pan_tilt;
use radiovis::models::{Camera, CameraView, DetectionModel, RadioModel};

/// One row of ground truth per camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Exposure time, seconds of simulation time.
    pub sim_time_s: f64,
    /// Frame sequence number (0-based).
    pub frame_seq: u32,
    /// Target position after this frame's move, north/east metres.
    pub target_ne_m: [f64; 2],
    /// Camera (vehicle) position, NED metres.
    pub uav_ned_m: [f64; 3],
    /// Gimbal pitch relative to the horizon, radians (-pi/2 is nadir).
    pub gimbal_pitch_rad: f64,
    /// Gimbal yaw relative to north, radians.
    pub gimbal_yaw_rad: f64,
    /// The same attitude as the controller's pan (about north), radians.
    pub pan_rad: f64,
    /// The same attitude as the controller's tilt (about east), radians.
    pub tilt_rad: f64,
    /// The detector reported the target.
    pub detected: bool,
    /// The target was in the field of view.
    pub in_fov: bool,
    /// Detection probability (0 outside the field of view).
    pub upsilon: f64,
    /// RSSI of receiver 0 sent with this frame, dBm (None: not an RF frame).
    pub rssi_dbm: Option<f64>,
    /// Reported normalised image coordinates when detected.
    pub uv: Option<[f64; 2]>,
}

impl TruthRow {
    /// The CSV header.
    pub const CSV_HEADER: &'static str = "sim_time_s,frame_seq,target_n,target_e,uav_n,uav_e,\
uav_d,gimbal_pitch_rad,gimbal_yaw_rad,pan_rad,tilt_rad,detected,in_fov,upsilon,rssi_dbm,u,v";

    /// The row as CSV (no newline); empty cells for absent values.
    pub fn csv(&self) -> String {
        let opt = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_default();
        format!(
            "{:.6},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{},{},{:.6},{},{},{}",
            self.sim_time_s,
            self.frame_seq,
            self.target_ne_m[0],
            self.target_ne_m[1],
            self.uav_ned_m[0],
            self.uav_ned_m[1],
            self.uav_ned_m[2],
            self.gimbal_pitch_rad,
            self.gimbal_yaw_rad,
            self.pan_rad,
            self.tilt_rad,
            u8::from(self.detected),
            u8::from(self.in_fov),
            self.upsilon,
            opt(self.rssi_dbm),
            self.uv.map(|x| format!("{:.6}", x[0])).unwrap_or_default(),
            self.uv.map(|x| format!("{:.6}", x[1])).unwrap_or_default(),
        )
    }
}

/// What one camera frame produced.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTruth {
    /// Ground truth.
    pub row: TruthRow,
    /// Exposure time, microseconds of simulation time.
    pub time_usec: u64,
    /// The detection, normalised `(u, v)` in [0, 1].
    pub detection: Option<(f64, f64)>,
    /// RSSI per receiver (empty unless an RF frame), dBm, clipped to the wire range.
    pub rssi_dbm: Vec<f64>,
}

/// The target, the radio and the detector.
#[derive(Debug, Clone)]
pub struct Truth {
    draws: FrameDraws,
    target_ne_m: Vector2<f64>,
    radio: RadioModel,
    rf_period_frames: u32,
    camera: Camera,
    detection: DetectionModel,
    pixel_sigma_px: f64,
    next_seq: u32,
}

impl Truth {
    /// The world of `cfg` before frame 0.
    pub fn new(cfg: &SitlConfig) -> Self {
        let receivers = usize::from(cfg.receiver.receivers);
        Self {
            draws: FrameDraws::new(cfg.seed, cfg.world.test, cfg.target_step(), receivers),
            target_ne_m: Vector2::from(cfg.world.target_start_ne_m),
            radio: cfg.radio_model(),
            rf_period_frames: cfg.receiver.rf_period_frames,
            camera: cfg.camera,
            detection: cfg.detection,
            pixel_sigma_px: cfg.detector.pixel_sigma_px,
            next_seq: 0,
        }
    }

    /// The target's current position, north/east metres.
    pub fn target_ne_m(&self) -> Vector2<f64> {
        self.target_ne_m
    }

    /// Move the target by `offset` (north/east metres), e.g. to place the world relative to a
    /// real vehicle.
    pub fn translate(&mut self, offset: Vector2<f64>) {
        self.target_ne_m += offset;
    }

    /// The next frame's sequence number.
    pub fn next_seq(&self) -> u32 {
        self.next_seq
    }

    /// One camera frame exposed at `time_usec` from a camera at `c_ned_m` on a roll-free
    /// gimbal with earth-frame `pitch_rad` (relative to the horizon, -pi/2 = nadir) and
    /// `yaw_rad` (relative to north); the gimbal body x axis is the optical axis. The target
    /// moves, RSSI is drawn on RF frames, the detector runs.
    pub fn frame(
        &mut self,
        time_usec: u64,
        c_ned_m: Vector3<f64>,
        pitch_rad: f64,
        yaw_rad: f64,
    ) -> FrameTruth {
        let q_earth = UnitQuaternion::from_euler_angles(0.0, pitch_rad, yaw_rad);
        let seq = self.next_seq;
        self.next_seq = self.next_seq.wrapping_add(1);
        // Target first (frame 0 included), as in the Monte Carlo loop.
        let draw = self.draws.next_frame();
        self.target_ne_m += draw.target_step_m;
        let target = self.target_ne_m;

        // Radio: one standard-normal draw per receiver every frame; used on RF frames.
        let d_m = (Vector3::new(target.x, target.y, 0.0) - c_ned_m).norm();
        let rssi_dbm: Vec<f64> = if seq % self.rf_period_frames == 0 {
            draw.radio_noise
                .iter()
                .map(|&n| {
                    self.radio
                        .rssi_with_noise(d_m, n)
                        .clamp(RSSI_RANGE_DBM.0, RSSI_RANGE_DBM.1)
                })
                .collect()
        } else {
            Vec::new()
        };

        // Camera: Bernoulli(Upsilon) inside the field of view of the current view.
        let (u, n_px) = (draw.detect_u, draw.pixel_noise);
        let view = CameraView::from_gimbal_attitude(self.camera, c_ned_m, &q_earth);
        let px = view.project_ground(&target);
        let in_fov = px.is_some_and(|p| self.camera.contains_px(p.x, p.y));
        let upsilon = if in_fov {
            self.detection
                .probability(view.distance_to_ground_m(&target), self.camera.focal_m)
        } else {
            0.0
        };
        let detection = match px {
            Some(p) if in_fov && u < upsilon => {
                let noisy = p + self.pixel_sigma_px * n_px;
                Some((
                    noisy.x.clamp(0.0, self.camera.width_px) / self.camera.width_px,
                    noisy.y.clamp(0.0, self.camera.height_px) / self.camera.height_px,
                ))
            }
            _ => None,
        };

        let (pan, tilt) = gimbal_q_to_pan_tilt(&q_earth);
        let row = TruthRow {
            sim_time_s: time_usec as f64 * 1e-6,
            frame_seq: seq,
            target_ne_m: [target.x, target.y],
            uav_ned_m: [c_ned_m.x, c_ned_m.y, c_ned_m.z],
            gimbal_pitch_rad: pitch_rad,
            gimbal_yaw_rad: yaw_rad,
            pan_rad: pan,
            tilt_rad: tilt,
            detected: detection.is_some(),
            in_fov,
            upsilon,
            rssi_dbm: rssi_dbm.first().copied(),
            uv: detection.map(|(u, v)| [u, v]),
        };
        FrameTruth {
            row,
            time_usec,
            detection,
            rssi_dbm,
        }
    }
}

/// Writes truth rows as CSV, remembering the first error (the run goes on without the file).
pub struct TruthCsv {
    out: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
    error: Option<std::io::Error>,
}

impl TruthCsv {
    /// Create (truncate) `path`, creating its directory, and write the header.
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(out, "{}", TruthRow::CSV_HEADER)?;
        Ok(Self {
            out,
            path: path.to_path_buf(),
            error: None,
        })
    }

    /// Append one row.
    pub fn write(&mut self, row: &TruthRow) {
        if self.error.is_none() {
            if let Err(e) = writeln!(self.out, "{}", row.csv()) {
                tracing::warn!(path = %self.path.display(), error = %e, "truth CSV write failed");
                self.error = Some(e);
            }
        }
    }

    /// Flush; the first error of the whole run, if any.
    pub fn finish(mut self) -> std::io::Result<()> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const NADIR: f64 = -std::f64::consts::FRAC_PI_2;

    #[test]
    fn target_walk_rf_period_and_fov() {
        let mut cfg = SitlConfig::default();
        cfg.world.target_start_ne_m = [0.0, 0.0];
        cfg.world.target_drift_m = [0.0, 0.0];
        cfg.world.target_step_cov_m2 = [[0.0, 0.0], [0.0, 0.0]];
        cfg.detector.pixel_sigma_px = 0.0;
        cfg.radio.sigma_db = 0.0;
        let mut t = Truth::new(&cfg);
        // Directly above the target at 10 m, nadir: in view at the image centre; Upsilon(10 m)
        // with f = 50 mm is 0.928.
        let c = Vector3::new(0.0, 0.0, -10.0);
        let mut hits = 0;
        for k in 0..40u32 {
            let f = t.frame(u64::from(k) * 500_000, c, NADIR, 0.0);
            assert_eq!(f.row.frame_seq, k);
            assert!(f.row.in_fov);
            assert_relative_eq!(f.row.upsilon, 0.928_340_475_393_585_6, epsilon = 1e-9);
            assert_eq!(f.rssi_dbm.is_empty(), k % 10 != 0, "frame {k}");
            if let Some(r) = f.rssi_dbm.first() {
                assert_relative_eq!(*r, -55.0, epsilon = 1e-9); // -35 - 20 log10(10)
            }
            if let Some((u, v)) = f.detection {
                hits += 1;
                assert_relative_eq!(u, 0.5, epsilon = 1e-9);
                assert_relative_eq!(v, 0.5, epsilon = 1e-9);
            }
        }
        assert!((30..=40).contains(&hits), "{hits} of 40 detected");
        // 8 m east is outside the 7.5 m half footprint: never detected.
        let away = Vector3::new(0.0, -8.0, -10.0);
        for k in 40..60u32 {
            let f = t.frame(u64::from(k) * 500_000, away, NADIR, 0.0);
            assert!(!f.row.in_fov && !f.row.detected && f.row.upsilon == 0.0);
        }
    }

    #[test]
    fn same_seed_same_world() {
        let mut cfg = SitlConfig::default();
        cfg.world.target_drift_m = [1.0, 1.0];
        let (mut a, mut b) = (Truth::new(&cfg), Truth::new(&cfg));
        let c = Vector3::new(15.0, 15.0, -10.0);
        for k in 0..20 {
            assert_eq!(
                a.frame(k * 500_000, c, NADIR, 0.0),
                b.frame(k * 500_000, c, NADIR, 0.0)
            );
        }
        // The walk drifts by mu_q = (1, 1) per frame.
        let p = a.target_ne_m();
        assert!((p - Vector2::new(35.0, 35.0)).norm() < 5.0, "{p}");
    }
}
