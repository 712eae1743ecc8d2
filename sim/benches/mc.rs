//! The whole paper profile (`config/experiments/paper.toml`, every scenario x strategy row) at
//! 150 paired tests per row, through the parallel Monte Carlo runner.
//!
//! Slow (seconds per sample): `cargo bench -p radiovis-sim --bench mc`.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use radiovis_sim::experiment::ExperimentConfig;

fn bench_paper_profile(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/experiments/paper.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("paper.toml loads");
    cfg.tests = 150;
    let mut group = c.benchmark_group("mc");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(30));
    group.bench_function("paper_profile_150_tests", |b| {
        b.iter(|| black_box(radiovis_sim::mc::run(black_box(&cfg), || {})));
    });
    group.finish();
}

criterion_group!(benches, bench_paper_profile);
criterion_main!(benches);
