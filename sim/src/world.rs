//! Paired worlds: everything random about a test that does not depend on the strategy —
//! initial conditions, the target's path, the camera, calibration errors, and the noise and
//! detection draws — is drawn from streams seeded by `(seed, test, stream)`. Every strategy
//! therefore flies in the same worlds (common random numbers).

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::experiment::ExperimentConfig;
use radiovis::models::Gaussian2;

/// Independent random streams of one test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Initial conditions, camera and calibration.
    Setup = 0,
    /// The target's path.
    Target = 1,
    /// RSSI noise per frame and receiver.
    RadioNoise = 2,
    /// Detection draws and pixel noise.
    Detector = 3,
    /// The particle filter.
    Filter = 4,
    /// The controller (the authors' random-axis fallback).
    Controller = 5,
}

/// The generator of `stream` for test `test` under master seed `seed`: ChaCha8 keyed by
/// `seed` and `test` (little-endian, in the first 16 key bytes), with `stream` as its stream
/// id.
pub fn stream_rng(seed: u64, test: u64, stream: Stream) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&test.to_le_bytes());
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(stream as u64);
    rng
}

/// The filter's and the controller's generators for test `test`: replica 0 is the Monte
/// Carlo's own ([`Stream::Filter`], [`Stream::Controller`]); replica `k > 0` uses stream ids
/// shifted by `16 k`, so the same world can be re-flown with independent estimator draws (to
/// see how much of an outcome is the world and how much the filter's luck).
pub fn estimator_rngs(seed: u64, test: u64, replica: u64) -> (ChaCha8Rng, ChaCha8Rng) {
    let shifted = |s: Stream| {
        let mut rng = stream_rng(seed, test, s);
        rng.set_stream(s as u64 + 16 * replica);
        rng
    };
    (shifted(Stream::Filter), shifted(Stream::Controller))
}

/// One test's world.
#[derive(Debug, Clone)]
pub struct World {
    /// Test index.
    pub test: u64,
    /// UAV start (camera at nadir), metres NED.
    pub uav_start_ne_m: Vector2<f64>,
    /// Target position before frame 0's move.
    pub target_start_ne_m: Vector2<f64>,
    /// Target position at each frame, after its move (frame 0 included).
    pub target_ne_m: Vec<Vector2<f64>>,
    /// Prior mean `mu_0`.
    pub prior_mean_ne_m: Vector2<f64>,
    /// Focal length, metres.
    pub focal_m: f64,
    /// Filter's calibrated `kappa_hat`, dBm.
    pub kappa_hat_dbm: f64,
    /// Filter's calibrated `n_hat`.
    pub exponent_hat: f64,
    /// Filter's calibrated `sigma_hat`, dB.
    pub sigma_hat_db: f64,
    /// Standard-normal RSSI noise, `frames x receivers`, row-major.
    pub radio_noise: Vec<f64>,
    /// Receivers per frame in `radio_noise`.
    pub receivers: usize,
    /// Uniform draw per frame: detected iff in the FoV and `u < Upsilon`.
    pub detect_u: Vec<f64>,
    /// Standard-normal pixel noise per frame.
    pub pixel_noise: Vec<Vector2<f64>>,
}

impl World {
    /// Draw test `test` of `cfg`.
    pub fn generate(cfg: &ExperimentConfig, test: u64) -> Self {
        let frames = cfg.frames as usize;
        let w = &cfg.world;
        let mut setup = stream_rng(cfg.seed, test, Stream::Setup);
        let uniform_box =
            |rng: &mut ChaCha8Rng, b: [f64; 2]| Vector2::new(uniform(rng, b), uniform(rng, b));
        let uav_start_ne_m = uniform_box(&mut setup, w.uav_start_box_m);
        let target_start = uniform_box(&mut setup, w.target_start_box_m);
        let prior_mean_ne_m = uniform_box(&mut setup, w.prior_mean_box_m);
        let focal_m = uniform(&mut setup, cfg.camera.focal_m_range);
        let cal = cfg.radio.calibration_sigma;
        let normal = |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
        let truth = cfg.radio.truth();
        let kappa_hat_dbm = truth.path_loss.kappa_dbm + cal * normal(&mut setup);
        let exponent_hat = truth.path_loss.exponent + cal * normal(&mut setup);
        let sigma_hat_db = (truth.sigma_db + cal * normal(&mut setup)).abs();

        let step = Gaussian2::from_rows(Vector2::from(w.target_drift_m), w.target_step_cov_m2)
            .expect("validated covariance");
        let receivers = cfg.max_receivers();
        let mut draws = FrameDraws::new(cfg.seed, test, step, receivers);
        let mut p = target_start;
        let mut target_ne_m = Vec::with_capacity(frames);
        let mut radio_noise = Vec::with_capacity(frames * receivers);
        let mut detect_u = Vec::with_capacity(frames);
        let mut pixel_noise = Vec::with_capacity(frames);
        for _ in 0..frames {
            let d = draws.next_frame();
            p += d.target_step_m;
            target_ne_m.push(p);
            radio_noise.extend_from_slice(d.radio_noise);
            detect_u.push(d.detect_u);
            pixel_noise.push(d.pixel_noise);
        }
        Self {
            test,
            uav_start_ne_m,
            target_start_ne_m: target_start,
            target_ne_m,
            prior_mean_ne_m,
            focal_m,
            kappa_hat_dbm,
            exponent_hat,
            sigma_hat_db,
            radio_noise,
            receivers,
            detect_u,
            pixel_noise,
        }
    }

    /// RSSI noise draws of frame `t` (one per receiver).
    pub fn radio_noise_at(&self, t: usize) -> &[f64] {
        &self.radio_noise[t * self.receivers..(t + 1) * self.receivers]
    }
}

/// The per-frame draws of one test, in frame order: the target's step (stream Target), one
/// standard-normal RSSI noise per receiver (RadioNoise; drawn every frame, used on RF frames),
/// the detection uniform and two standard-normal pixel noises (Detector). The Monte Carlo's
/// [`World`] and the SITL's truth both draw through this, so a SITL run with `(seed, test)`
/// flies in the Monte Carlo's world `(seed, test)`.
#[derive(Debug, Clone)]
pub struct FrameDraws {
    step: Gaussian2,
    target: ChaCha8Rng,
    radio: ChaCha8Rng,
    detector: ChaCha8Rng,
    noise: Vec<f64>,
}

/// What one frame draws.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameDraw<'a> {
    /// The target's move `q ~ N(mu_q, Sigma_q)`, metres.
    pub target_step_m: Vector2<f64>,
    /// Standard-normal RSSI noise, one per receiver.
    pub radio_noise: &'a [f64],
    /// Uniform in [0, 1): detected iff in the field of view and `detect_u < Upsilon`.
    pub detect_u: f64,
    /// Standard-normal pixel noise `(u, v)`.
    pub pixel_noise: Vector2<f64>,
}

impl FrameDraws {
    /// The streams of test `test` under master seed `seed`, before frame 0.
    pub fn new(seed: u64, test: u64, step: Gaussian2, receivers: usize) -> Self {
        Self {
            step,
            target: stream_rng(seed, test, Stream::Target),
            radio: stream_rng(seed, test, Stream::RadioNoise),
            detector: stream_rng(seed, test, Stream::Detector),
            noise: vec![0.0; receivers],
        }
    }

    /// The next frame's draws.
    pub fn next_frame(&mut self) -> FrameDraw<'_> {
        let target_step_m = self.step.sample(&mut self.target);
        for n in &mut self.noise {
            *n = StandardNormal.sample(&mut self.radio);
        }
        let detect_u = self.detector.random::<f64>();
        let pixel_noise = Vector2::new(
            StandardNormal.sample(&mut self.detector),
            StandardNormal.sample(&mut self.detector),
        );
        FrameDraw {
            target_step_m,
            radio_noise: &self.noise,
            detect_u,
            pixel_noise,
        }
    }
}

fn uniform(rng: &mut ChaCha8Rng, b: [f64; 2]) -> f64 {
    b[0] + (b[1] - b[0]) * rng.random::<f64>()
}
