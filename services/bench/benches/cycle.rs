//! Criterion: `Cycle::step` for IJC and CC on the default job, and the empty
//! cycle as the floor. Each law's closed-loop run of the default job is
//! recorded once (real HAL tick logic and plant) and replayed through fresh
//! cycles; ring refills happen between timed stretches (see
//! `cell_bench::compute`). The p99 is `cell-bench compute`'s: criterion gives
//! means and medians of batches, not per-step tails.

use cell_bench::compute::{empty_cycle, Replay, Scenario};
use cell_shared::config::{CellConfig, Law};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

fn config() -> CellConfig {
    CellConfig::parse(
        include_str!("../../../config/cell.toml"),
        Path::new("config/cell.toml"),
    )
    .expect("config")
}

fn bench(c: &mut Criterion) {
    let cfg = config();
    let mut g = c.benchmark_group("cycle");
    g.measurement_time(Duration::from_secs(5));
    for &law in Law::ALL {
        let sc = Scenario::record(&cfg, law).expect("recording the default job");
        let mut rp = Replay::new(&sc);
        g.bench_function(law.name(), |b| {
            b.iter_custom(|iters| {
                let (mut done, mut t) = (0u64, Duration::ZERO);
                while done < iters {
                    let (n, d) = rp.run(iters - done);
                    done += n;
                    t += d;
                }
                t
            })
        });
        if law == Law::Ijc {
            let k =
                std::f64::consts::TAU / cfg.encoder.counts_per_rev as f64 * cfg.motor.gear_ratio;
            let mut i = 0usize;
            g.bench_function("empty", |b| {
                b.iter(|| {
                    i = (i + 1) % sc.feedback.len();
                    empty_cycle(black_box(&sc.feedback[i]), k)
                })
            });
        }
    }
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
