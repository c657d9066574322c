//! Generation time of a 10 s job at 20 kHz (the goal: at most 100 ms in release).
//!
//! The path is a spiral inside the 20 mm cube, 64 points per turn, long
//! enough that home-to-start approach, ramps and 8 cm/s feed come to about
//! 200 000 samples. `build_job` is the whole pipeline: enhancement,
//! constant-speed resampling, the local fit for velocity and acceleration, and
//! inverse kinematics, Jacobian and bias acceleration for every sample. The
//! stages and the validation pass are measured separately for reference.

use cell_shared::config::CellConfig;
use cell_shared::kinematics::Delta;
use cell_supervisor::job::{build_job, JobOptions};
use cell_supervisor::trajectory::{
    enhance, passes_for, resample_constant_speed, spiral, SampledPath,
};
use cell_supervisor::validate::check_samples;
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

const FEED_M_S: f64 = 0.08;
/// Turns that make the whole job (approach from home included) about 10 s.
const TURNS: f64 = 11.2;

fn setup() -> (CellConfig, Delta, Vector3<f64>, Vec<Vector3<f64>>) {
    let cfg = CellConfig::parse(
        include_str!("../../../config/cell.toml"),
        Path::new("cell.toml"),
    )
    .expect("config");
    let delta = Delta::new(&cfg.geometry);
    let home = Vector3::from(cfg.geometry.home_m);
    let path = spiral(
        Vector3::new(0.0, 0.0, -0.055),
        0.010,
        0.020,
        TURNS,
        (TURNS * 64.0) as usize + 1,
    );
    (cfg, delta, home, path)
}

fn bench(c: &mut Criterion) {
    let (cfg, delta, home, path) = setup();
    let job = build_job(&delta, &cfg, home, &path, FEED_M_S, JobOptions::default()).expect("job");
    eprintln!(
        "10 s job: {} samples ({:.2} s), {} enhancement passes, {} fine points, {} constant-speed samples",
        job.samples.len(),
        job.duration_s(),
        job.enhance_passes,
        job.fine_points,
        job.contour.len()
    );
    let step_m = FEED_M_S * cfg.period_s();
    let passes = passes_for(&path, step_m);
    let fine = enhance(&path, passes);
    let grid = resample_constant_speed(&fine, step_m);

    let mut g = c.benchmark_group("trajectory");
    g.sample_size(20).measurement_time(Duration::from_secs(10));
    g.bench_function("build_job_10s_20khz", |b| {
        b.iter(|| {
            build_job(
                &delta,
                &cfg,
                home,
                black_box(&path),
                FEED_M_S,
                JobOptions::default(),
            )
            .expect("job")
        })
    });
    g.bench_function("enhance", |b| b.iter(|| enhance(black_box(&path), passes)));
    g.bench_function("resample", |b| {
        b.iter(|| resample_constant_speed(black_box(&fine), step_m))
    });
    g.bench_function("fit", |b| {
        b.iter(|| SampledPath::from_samples(black_box(grid.clone()), step_m))
    });
    g.bench_function("validate_10s_job", |b| {
        b.iter(|| check_samples(&cfg, &delta, black_box(&job.samples)).expect("valid"))
    });
    g.finish();
}

// No plots: the workspace's plotters draws text with ab_glyph, which has no
// font registered here, and the figures come from criterion's estimates.
criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = bench
}
criterion_main!(benches);
