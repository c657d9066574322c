//! Figure 2: the controller's cycle time. `Cycle::step` (the whole tick) and
//! `Cycle::answer` (what a lockstep tick waits for) per step under IJC and
//! CC, replayed on a closed-loop recording of the default job
//! ([`crate::compute`]); the empty cycle and the clock read as the floor.

use crate::compute::{self, Replay, Scenario};
use crate::context::Ctx;
use crate::stats::{ratio, round1, Distribution, Summary};
use crate::table::{us, Figure, Row};
use cell_shared::config::Law;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// CC's p99 step must fit this [ns].
pub const GOAL_CC_P99_NS: f64 = 2000.0;

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Compute {
    pub ijc: LawTiming,
    pub cc: LawTiming,
    /// A cycle that only converts the encoder counts and answers.
    pub empty: Steps,
    /// The HAL's plant step, from the recording (past its first ticks).
    pub plant_step: Steps,
    /// Reading CLOCK_MONOTONIC twice: what every timed step includes.
    pub clock_read: Distribution,
    pub cc_p99_ns: f64,
    pub cc_mean_ns: f64,
    pub cc_over_ijc_p99: Option<f64>,
    /// CC's p99 step over the control period.
    pub cc_p99_budget_share: f64,
    /// Timed steps per law.
    pub samples: usize,
}

/// One law's timing.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LawTiming {
    pub per_step: Distribution,
    pub per_answer: Distribution,
    /// Mean step over untimed stretches (no clock read per step), as criterion times it.
    pub mean_batched_ns: f64,
    pub job_ticks: usize,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Steps {
    pub per_step: Distribution,
}

impl Compute {
    pub fn goal_met(&self) -> bool {
        self.cc.per_step.p99_ns <= GOAL_CC_P99_NS
    }
}

/// `samples` timed steps per law (default 100 000, `--quick` 30 000).
pub fn measure(ctx: &Ctx, samples: Option<usize>) -> anyhow::Result<Compute> {
    let n = samples.unwrap_or(if ctx.quick { 30_000 } else { 100_000 });
    crate::say(&format!(
        "compute: recording the default job in closed loop (IJC, CC), then {n} timed cycles each"
    ));
    let (mut laws, mut steps_of) = (Vec::new(), Vec::new());
    let (mut empty, mut plant_step) = (Steps::default(), Steps::default());
    for &law in Law::ALL {
        let sc = Scenario::record(&ctx.cfg, law)?;
        let mut rp = Replay::new(&sc);
        let _ = rp.timed(5_000);
        let t = Summary::of_u64(&rp.timed(n));
        // Throughput over stretches (no per-step clock read), like criterion.
        let mut rp2 = Replay::new(&sc);
        let (mut steps, mut d) = (0u64, Duration::ZERO);
        while steps < n as u64 {
            let (m, dt) = rp2.run(n as u64 - steps);
            steps += m;
            d += dt;
        }
        let mean_batch = d.as_nanos() as f64 / steps as f64;
        let mut rp3 = Replay::new(&sc);
        let _ = rp3.timed_answer(5_000);
        let answer = Summary::of_u64(&rp3.timed_answer(n));
        laws.push(LawTiming {
            per_step: t.distribution(),
            per_answer: answer.distribution(),
            mean_batched_ns: round1(mean_batch),
            job_ticks: sc.feedback.len(),
        });
        if law == Law::Ijc {
            empty.per_step = Distribution::of_ns(&compute::timed_empty(&sc, n));
            // The first ticks fault pages in; the HAL's steady state is what counts.
            let skip = sc.plant_step_ns.len().min(5_000);
            plant_step.per_step = Distribution::of_ns(&sc.plant_step_ns[skip..]);
        }
        steps_of.push(t);
    }
    let clock_read = Distribution::of_ns(&compute::clock_overhead(n));
    // The ratios from the summaries, before the distributions' rounding.
    let (ijc_t, cc_t) = (steps_of[0], steps_of[1]);
    let (ijc, cc) = (laws.remove(0), laws.remove(0));
    Ok(Compute {
        cc_p99_ns: round1(cc_t.p99),
        cc_mean_ns: round1(cc_t.mean),
        cc_over_ijc_p99: ratio(cc_t.p99, ijc_t.p99),
        cc_p99_budget_share: cc_t.p99 / ctx.cfg.period_ns() as f64,
        samples: n,
        ijc,
        cc,
        empty,
        plant_step,
        clock_read,
    })
}

impl Figure for Compute {
    fn rows(&self) -> Vec<Row> {
        let (cc, ijc) = (&self.cc, &self.ijc);
        vec![
            Row::new(
                "2 CC cycle p99 (baseline IJC)",
                us(cc.per_step.p99_ns),
                us(ijc.per_step.p99_ns),
            )
            .ratio(self.cc_over_ijc_p99)
            .goal("CC <= 2 us", self.goal_met()),
            Row::new(
                "  cycle mean (per-step clock read incl.)",
                us(cc.per_step.mean_ns),
                us(ijc.per_step.mean_ns),
            )
            .ratio(ratio(cc.per_step.mean_ns, ijc.per_step.mean_ns)),
            Row::new(
                "  answer alone median (what lockstep waits for)",
                us(cc.per_answer.median_ns),
                us(ijc.per_answer.median_ns),
            )
            .ratio(ratio(cc.per_answer.median_ns, ijc.per_answer.median_ns)),
            Row::new(
                "  cycle mean, batched (no clock read)",
                us(cc.mean_batched_ns),
                us(ijc.mean_batched_ns),
            ),
            Row::new(
                "  empty cycle p99 / clock read p99",
                us(self.empty.per_step.p99_ns),
                us(self.clock_read.p99_ns),
            ),
            Row::new(
                "  HAL plant step median / p99 (lockstep)",
                us(self.plant_step.per_step.median_ns),
                us(self.plant_step.per_step.p99_ns),
            ),
        ]
    }
}
