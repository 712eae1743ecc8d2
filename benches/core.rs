//! Benchmarks of the pure core: one particle-filter step as the paper's loop runs it, one
//! controller frame, and one search-planner step.
//!
//! Run with short times on a shared machine, e.g.
//! `cargo bench --bench core -- --warm-up-time 1 --measurement-time 3`.
//! Throughput is reported as particle updates per second (`Elements(N)`); criterion runs
//! single-threaded, so the numbers are per core.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use nalgebra::{Matrix2, Vector2};
use radiovis::controller::{
    ConstraintMode, Controller, ControllerConfig, ControllerKind, Gradient,
};
use radiovis::estimator::{
    FilterConfig, ParticleFilter, RfLikelihood, VisualLikelihood, VisualMode, VisualObservation,
};
use radiovis::models::{
    axis_ground_point, Camera, CameraView, DetectionModel, Gaussian2, PathLoss, Pose,
};
use radiovis::planner::{Belief, Planner, ProcessNoise, SearchConfig, Situation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// UAV altitude, metres.
const ALTITUDE_M: f64 = 10.0;
/// Particle counts of the filter benchmarks.
const SIZES: [usize; 4] = [300, 10_000, 100_000, 1_000_000];

const PATH_LOSS: PathLoss = PathLoss::PAPER;
const DETECTION: DetectionModel = DetectionModel::PAPER;
const SIGMA_DB: f64 = 3.5;

/// The paper's camera at f = 50 mm (300 x 300 px, 0.25 mm pitch).
fn camera() -> Camera {
    Camera::paper(0.05)
}

/// The paper's process model: `N(0, [[10, 1], [1, 10]])` m^2 per frame.
fn process() -> Gaussian2 {
    Gaussian2::new(Vector2::zeros(), Matrix2::new(10.0, 1.0, 1.0, 10.0)).unwrap()
}

/// UAV at the origin, pan 0.2, tilt -0.3: the footprint is off the nadir point, and a part of
/// the prior lies in it.
fn pose() -> Pose {
    Pose {
        c_ne_m: Vector2::zeros(),
        pan_rad: 0.2,
        tilt_rad: -0.3,
    }
}

/// One frame's observation as the paper's loop fuses it: one RSSI sample (from a target a few
/// metres off the footprint centre) and a binary miss.
struct Scene {
    likelihood: (Option<RfLikelihood>, Option<VisualLikelihood>),
    footprint_centre: Vector2<f64>,
}

fn scene() -> Scene {
    let view = CameraView::from_pose(camera(), &pose(), ALTITUDE_M);
    let g = axis_ground_point(&pose(), ALTITUDE_M).expect("axis reaches the ground");
    let c = view.position_ned_m();
    let target = g + Vector2::new(4.0, -3.0);
    let d_sq = (target.x - c.x).powi(2) + (target.y - c.y).powi(2) + c.z * c.z;
    // The noise-free RSSI plus a fixed one-sigma noise draw.
    let z = PATH_LOSS.rssi_dbm_from_sq(d_sq) + SIGMA_DB;
    let rf = RfLikelihood::new(c, PATH_LOSS, SIGMA_DB, &[z]);
    let visual =
        VisualLikelihood::new(view, DETECTION, VisualObservation::Miss, VisualMode::Binary);
    Scene {
        likelihood: (Some(rf), Some(visual)),
        footprint_centre: g,
    }
}

/// A filter with `n` particles from the prior `N(g, 30^2 I)` around the footprint centre `g`,
/// the paper's process model and weight floor; and the generator that drives it.
fn filter(n: usize, centre: Vector2<f64>) -> (ParticleFilter, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
    let prior = Gaussian2::isotropic(centre, 30.0).unwrap();
    let config = FilterConfig {
        particles: n,
        resample_threshold: 0.5,
        weight_floor: Some(1e-300),
    };
    let f = ParticleFilter::new(config, prior, process(), &mut rng).unwrap();
    (f, rng)
}

/// A filter that every timed iteration starts from the same prior draw: the particles and
/// weights are restored in place (no allocation, untimed) before each run, as a long-lived
/// filter reuses its buffers from frame to frame.
struct State {
    filter: ParticleFilter,
    rng: ChaCha8Rng,
    north: Vec<f64>,
    east: Vec<f64>,
    weights: Vec<f64>,
}

impl State {
    fn new(n: usize, centre: Vector2<f64>) -> Self {
        let (filter, rng) = filter(n, centre);
        let (north, east) = filter.particles();
        Self {
            north: north.to_vec(),
            east: east.to_vec(),
            weights: filter.weights().to_vec(),
            filter,
            rng,
        }
    }

    /// Total time of `iters` runs of `routine`, each from the restored state.
    fn time(
        &mut self,
        iters: u64,
        mut routine: impl FnMut(&mut ParticleFilter, &mut ChaCha8Rng),
    ) -> Duration {
        let mut total = Duration::ZERO;
        for _ in 0..iters {
            self.filter
                .set_particles(&self.north, &self.east, &self.weights);
            let start = Instant::now();
            routine(&mut self.filter, &mut self.rng);
            total += start.elapsed();
        }
        total
    }
}

fn bench_filter(c: &mut Criterion) {
    let scene = scene();
    let lik = &scene.likelihood;
    // Share of the prior inside the field of view, for the record.
    {
        let (f, _) = filter(100_000, scene.footprint_centre);
        let (north, east) = f.particles();
        let view = CameraView::from_pose(camera(), &pose(), ALTITUDE_M);
        let inside = north
            .iter()
            .zip(east)
            .filter(|(n, e)| view.sees_ground(&Vector2::new(**n, **e)))
            .count();
        eprintln!(
            "prior N(g, 30^2 I): {:.2} % of the particles in the field of view",
            100.0 * inside as f64 / north.len() as f64
        );
    }

    // RF + V update (FoV test), weight floor, normalisation, forced systematic resampling.
    bench_restored(c, "filter/update_rfv_resample", &scene, |f, rng| {
        black_box(f.update(black_box(lik), rng));
        f.resample(rng);
    });

    // Prediction alone (process model draws).
    let mut group = c.benchmark_group("filter/predict");
    for n in SIZES {
        group.throughput(Throughput::Elements(n as u64));
        let (mut f, mut rng) = filter(n, scene.footprint_centre);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                f.predict(&mut rng);
                black_box(f.particles().0[0]);
            });
        });
    }
    group.finish();

    // A full frame: predict, update, resample if needed, estimate.
    bench_restored(c, "filter/step", &scene, |f, rng| {
        black_box(f.step(black_box(lik), rng));
    });
}

/// The group `name`: `routine` at each of [`SIZES`], every run from the same restored prior
/// around the scene's footprint centre ([`State`]).
fn bench_restored(
    c: &mut Criterion,
    name: &str,
    scene: &Scene,
    mut routine: impl FnMut(&mut ParticleFilter, &mut ChaCha8Rng),
) {
    let mut group = c.benchmark_group(name);
    for n in SIZES {
        group.throughput(Throughput::Elements(n as u64));
        let mut state = State::new(n, scene.footprint_centre);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter_custom(|iters| state.time(iters, &mut routine));
        });
    }
    group.finish();
}

/// The paper's controller: normalized gradient, G_c = 0.1, G_psi = 5e-4, tau_max = 200,
/// margins 1.5 / 1.2.
fn controller_config(constraints: ConstraintMode) -> ControllerConfig {
    ControllerConfig {
        kind: ControllerKind::Gradient,
        search: SearchConfig::default(),
        gradient: Gradient::Normalized,
        gain_position: 0.1,
        gain_gimbal: 5e-4,
        tau_max: 200,
        constraints,
        pan_tilt_margin: 1.5,
        diagonal_margin: 1.2,
        max_step_m: None,
        max_gimbal_step_rad: None,
    }
}

fn bench_controller(c: &mut Criterion) {
    let mut group = c.benchmark_group("controller/step");
    let start = pose();
    // An estimate some 40 m away, as early in an episode.
    let target = Vector2::new(-30.0, 25.0);
    for (name, mode) in [
        ("paper", ConstraintMode::Paper),
        ("projection", ConstraintMode::Projection),
    ] {
        let ctl = Controller::new(controller_config(mode), &camera(), ALTITUDE_M).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        group.bench_function(name, |b| {
            b.iter(|| {
                black_box(ctl.step(
                    black_box(&start),
                    black_box(&target),
                    f64::INFINITY,
                    &mut rng,
                ))
            });
        });
    }
    group.finish();
}

/// One planning step of the search planner with its default candidates and `H = 3`, at
/// N = 300 particles: a belief spread like the prior early in a search (`N(g, 30^2 I)`), one
/// concentrated after RSSI fixes (`N(g, 5^2 I)`), and the same while tracking (`H = 1`, with
/// `process_noise = "tracking"`: each particle spread into its four sigma points).
fn bench_planner(c: &mut Criterion) {
    let mut group = c.benchmark_group("planner/step");
    let g = scene().footprint_centre;
    let mut cfg = controller_config(ConstraintMode::Projection);
    cfg.kind = ControllerKind::Search;
    let process = process();
    for (name, n, sigma, tracking) in [
        ("spread-30m", 300, 30.0, false),
        ("concentrated-5m", 300, 5.0, false),
        ("tracking-5m", 300, 5.0, true),
        // The service's default particle count.
        ("spread-30m-n2000", 2000, 30.0, false),
        ("concentrated-5m-n2000", 2000, 5.0, false),
    ] {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
        let prior = Gaussian2::isotropic(g + Vector2::new(25.0, 10.0), sigma).unwrap();
        let (north, east): (Vec<f64>, Vec<f64>) = (0..n)
            .map(|_| {
                let p = prior.sample(&mut rng);
                (p.x, p.y)
            })
            .unzip();
        let weights = vec![1.0 / n as f64; n];
        let mut cfg = cfg;
        if tracking {
            cfg.search.process_noise = ProcessNoise::Tracking;
        }
        let mut planner = Planner::new(&cfg, &camera(), DETECTION, ALTITUDE_M, &process).unwrap();
        let situation = Situation {
            pose: pose(),
            belief: Belief {
                north: &north,
                east: &east,
                weights: &weights,
            },
            residual_energy_m: f64::INFINITY,
            frames_left: Some(90),
            tracking,
        };
        group.bench_function(name, |b| {
            b.iter(|| black_box(planner.plan(black_box(&situation), &mut rng)))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_filter, bench_controller, bench_planner);
criterion_main!(benches);
