//! Figure 10, the loop threads' allocations: what one `Arc` per loaned
//! sample (iceoryx2 0.10) costs a loop thread when its pool serves it
//! (`cell_shared::alloc::reserve_pool`) against the system allocator, the
//! baseline, on threads side by side in one run: each timed alloc and free
//! of the `Arc` a loan makes, with the heap allocations each thread made.
//! The pool's promise is its tail: bounded time, no lock, no system call.

use crate::context::Ctx;
use crate::stats::{Distribution, Summary};
use crate::table::{Figure, Row};
use anyhow::{anyhow, Result};
use cell_shared::rt::now_ns;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// What iceoryx2 0.10 allocates per loan: an `Arc` of a small header.
type Loan = [u64; 8];

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Alloc {
    /// Alloc + free pairs timed on each thread.
    pub pairs: usize,
    pub pooled: Side,
    pub heap: Side,
}

/// One thread's figures.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Side {
    /// One alloc and free of the `Arc` [ns, clock reads included].
    pub pair: Distribution,
    /// Heap allocations the thread made while timed.
    pub heap_allocations: u64,
    /// Blocks it took from its pool while timed.
    pub pooled_allocations: u64,
}

/// `pairs` timed alloc + free pairs on a new thread, with a pool or without.
fn side(pairs: usize, pool: bool) -> Result<Side> {
    std::thread::spawn(move || -> Result<Side> {
        if pool && !cell_shared::alloc::reserve_pool() {
            return Err(anyhow!("no pool for the bench thread"));
        }
        // Samples first: the timed loop itself must not allocate.
        let mut ns = vec![0f64; pairs];
        let heap = cell_shared::alloc::thread_allocations();
        let pooled = cell_shared::alloc::thread_pooled();
        for (i, slot) in ns.iter_mut().enumerate() {
            let t0 = now_ns();
            let a = Arc::new([i as u64; 8] as Loan);
            std::hint::black_box(&a);
            drop(a);
            *slot = (now_ns() - t0) as f64;
        }
        // Counted before the summary, whose sort allocates.
        let heap_allocations = cell_shared::alloc::thread_allocations() - heap;
        let pooled_allocations = cell_shared::alloc::thread_pooled() - pooled;
        Ok(Side {
            pair: Summary::of(&mut ns).distribution(),
            heap_allocations,
            pooled_allocations,
        })
    })
    .join()
    .map_err(|_| anyhow!("the bench thread panicked"))?
}

/// A million pairs each (`--quick` 100 000), pool and heap interleaved in
/// four rounds so that both see the same machine.
pub fn measure(ctx: &Ctx) -> Result<Alloc> {
    let pairs = if ctx.quick { 100_000 } else { 1_000_000 };
    crate::say(&format!(
        "alloc: {pairs} allocations and frees of a loan's Arc, from a pool and from the heap"
    ));
    let rounds = 4;
    let (mut pooled, mut heap) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        pooled.push(side(pairs / rounds, true)?);
        heap.push(side(pairs / rounds, false)?);
    }
    Ok(Alloc {
        pairs,
        pooled: worst(&pooled),
        heap: worst(&heap),
    })
}

/// The rounds' figures: the median and p99 of the worst round, the largest
/// maximum, the counts summed.
fn worst(rounds: &[Side]) -> Side {
    let by_p99 = rounds
        .iter()
        .max_by(|a, b| a.pair.p99_ns.total_cmp(&b.pair.p99_ns))
        .cloned()
        .unwrap_or_default();
    Side {
        pair: Distribution {
            n: rounds.iter().map(|r| r.pair.n).sum(),
            max_ns: rounds.iter().map(|r| r.pair.max_ns).fold(0.0, f64::max),
            ..by_p99.pair
        },
        heap_allocations: rounds.iter().map(|r| r.heap_allocations).sum(),
        pooled_allocations: rounds.iter().map(|r| r.pooled_allocations).sum(),
    }
}

impl Figure for Alloc {
    fn rows(&self) -> Vec<Row> {
        let (p, h) = (&self.pooled, &self.heap);
        let ratio = |a: f64, b: f64| (b > 0.0).then(|| a / b);
        vec![
            Row::new(
                "10 loop thread: heap allocations per loan (base: the system allocator)",
                format!("{:.3}", p.heap_allocations as f64 / self.pairs as f64),
                format!("{:.3}", h.heap_allocations as f64 / self.pairs as f64),
            )
            .goal("0", p.heap_allocations == 0),
            Row::new(
                "… a loan's Arc, alloc + free, median / p99",
                format!("{:.0} / {:.0} ns", p.pair.median_ns, p.pair.p99_ns),
                format!("{:.0} / {:.0} ns", h.pair.median_ns, h.pair.p99_ns),
            )
            .ratio(ratio(p.pair.p99_ns, h.pair.p99_ns)),
            Row::new(
                "… the same, max",
                format!("{:.1} us", p.pair.max_ns / 1e3),
                format!("{:.1} us", h.pair.max_ns / 1e3),
            )
            .ratio(ratio(p.pair.max_ns, h.pair.max_ns)),
        ]
    }

    fn notes(&self) -> Vec<String> {
        vec![format!(
            "alloc: {} pairs on each side in 4 rounds; pool: {} blocks taken, {} heap allocations; heap: {} heap allocations (clock reads included in each pair)",
            self.pairs,
            self.pooled.pooled_allocations,
            self.pooled.heap_allocations,
            self.heap.heap_allocations
        )]
    }
}
