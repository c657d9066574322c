//! Figure 1: the lockstep hand-off against a raw iceoryx2 ping-pong.
//!
//! - **The pair** ([`crate::pair`]): the HAL's tick logic, plant and lockstep
//!   wait and the controller's `Cycle` and loop over the cell's channels in
//!   two processes, one sample in flight, stamped per tick; hand-off = round
//!   trip minus the controller's receive-to-sent time.
//! - **The raw ping-pong** ([`crate::raw`]): the loop's payloads over bare
//!   services between the same two processes, in blocks interleaved with the
//!   pair's, so that the host's placement of the cores hits both alike; the
//!   figure is the median of the per-block ratios. Also in processes of its
//!   own, run after.
//! - **The real cell**: per-tick telemetry of the real binaries in a lockstep
//!   default job (the lockstep figure's tap job, [`TapJob`]).

use crate::cell::{self, TickTiming};
use crate::context::Ctx;
use crate::stats::{or_nan, ratio, round3, Distribution, Summary};
use crate::table::{us, Figure, Row};
use crate::{pair, raw};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// The per-block median ratio may be at most this.
pub const GOAL_MEDIAN_RATIO: f64 = 1.25;
/// ... and its p99 at most this many times the raw ping-pong's.
pub const GOAL_P99_RATIO: f64 = 1.5;

const METHOD: &str = "pair: the HAL's tick logic, plant and lockstep wait and the controller's Cycle and loop over the cell's channels in two processes, stamped per tick, hand-off = round trip minus the controller's receive-to-sent time; raw: busy-polling iceoryx2 ping-pong of HalFeedback/CurrentCommand on bare services between the same two processes, in blocks interleaved with the pair's, minus the peer's receive-to-sent time (raw_own_processes: the same in two processes of its own, run after); block_ratio: per block, the pair's median over the raw block's next to it; cell: per-tick telemetry of the real binaries in a lockstep default job";

/// What the lockstep cell's job under the telemetry tap saw.
#[derive(Debug, Clone, Default)]
pub struct TapJob {
    pub ticks: Vec<TickTiming>,
    /// Telemetry the tap lost (the blocks' own count).
    pub lost: u64,
    /// The HAL loop's means from `cellctl status` after the job.
    pub hal_compute_mean_ns: Option<f64>,
    pub hal_period_mean_ns: Option<f64>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Handoff {
    pub method: String,
    pub pair: Pair,
    pub raw: Raw,
    /// Recorded blocks over all runs, and ticks (round trips) per block.
    pub blocks: usize,
    pub block_ticks: usize,
    pub block_ratio: BlockRatio,
    pub raw_own_processes: RawOwnProcesses,
    /// The ping-pong with the cell's `rt::backoff` on the answering side (full runs only).
    pub raw_backoff: Option<RawBackoff>,
    pub cell: RealCell,
    /// The figure: blocks side by side, so the host's placement of the
    /// cores cancels; the pooled medians (`ratio_median`) mix placements in
    /// whatever shares the two sides happened to get.
    #[serde(deserialize_with = "or_nan")]
    pub ratio: f64,
    pub ratio_median: Option<f64>,
    pub ratio_p99: Option<f64>,
    /// Runs of the pair, each with fresh processes and shared memory.
    pub runs: usize,
    pub cell_out_leg_ratio_median: Option<f64>,
    pub goal_median_ratio: f64,
}

/// The pair, pooled over its runs.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Pair {
    pub handoff: Distribution,
    pub out_leg: Distribution,
    pub back_leg: Distribution,
    pub controller: Distribution,
    pub rtt: Distribution,
    pub plant_step: Distribution,
    pub ticks: usize,
}

/// The raw ping-pong interleaved with the pair.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Raw {
    pub handoff: Distribution,
    pub rtt: Distribution,
    pub out_leg: Distribution,
    pub back_leg: Distribution,
    pub rounds: usize,
    pub lost: usize,
    pub interleaved_with_pair: bool,
}

/// Per block, the pair's median over the raw block's next to it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct BlockRatio {
    #[serde(deserialize_with = "or_nan")]
    pub median: f64,
    #[serde(deserialize_with = "or_nan")]
    pub mean: f64,
    #[serde(deserialize_with = "or_nan")]
    pub max: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RawOwnProcesses {
    pub handoff: Distribution,
    pub rtt: Distribution,
    pub out_leg: Distribution,
    pub back_leg: Distribution,
    pub rounds: usize,
    pub lost: usize,
    pub cpu_share: PingPongCpu,
}

/// Shares of one core of the two sides.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct PingPongCpu {
    #[serde(deserialize_with = "or_nan")]
    pub ping: f64,
    #[serde(deserialize_with = "or_nan")]
    pub pong: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RawBackoff {
    pub handoff: Distribution,
    pub rtt: Distribution,
    pub out_leg: Distribution,
}

/// The real cell's lockstep job, from per-tick telemetry ([`cell::handoff`]).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RealCell {
    pub lockstep_tick: Distribution,
    /// With two samples in flight this includes the wait in the controller's queue.
    pub out_leg: Distribution,
    pub tick_minus_controller: Distribution,
    pub back_leg_plant_and_hal_turnaround: Distribution,
    pub controller_compute: Distribution,
    pub ticks: usize,
    pub wall_share_in_ticks_over_20us: f64,
    pub wall_share_in_ticks_over_1ms: f64,
    pub ticks_over_20us: usize,
    pub telemetry_lost: u64,
    pub hal_compute_mean_ns: Option<f64>,
    pub hal_period_mean_ns: Option<f64>,
}

impl Handoff {
    pub fn goal_met(&self) -> bool {
        self.ratio <= GOAL_MEDIAN_RATIO
    }
}

/// Share of the summed tick time spent in ticks longer than `ns`.
fn share_over(ticks: &[u64], ns: u64) -> f64 {
    let total: u64 = ticks.iter().sum();
    let slow: u64 = ticks.iter().filter(|&&t| t > ns).sum();
    if total == 0 {
        0.0
    } else {
        slow as f64 / total as f64
    }
}

fn real_cell(tap: &TapJob) -> RealCell {
    let hd = cell::handoff(&tap.ticks);
    RealCell {
        lockstep_tick: Distribution::of_ns(&hd.tick),
        out_leg: Distribution::of_ns(&hd.out),
        tick_minus_controller: Distribution::of_ns(&hd.handoff),
        back_leg_plant_and_hal_turnaround: Distribution::of_ns(&hd.back),
        controller_compute: Distribution::of_ns(&hd.compute),
        ticks: hd.handoff.len(),
        wall_share_in_ticks_over_20us: share_over(&hd.tick, 20_000),
        wall_share_in_ticks_over_1ms: share_over(&hd.tick, 1_000_000),
        ticks_over_20us: hd.tick.iter().filter(|&&t| t > 20_000).count(),
        telemetry_lost: tap.lost,
        hal_compute_mean_ns: tap.hal_compute_mean_ns,
        hal_period_mean_ns: tap.hal_period_mean_ns,
    }
}

/// The pair interleaved with the raw ping-pong (8 runs of 50 blocks,
/// `--quick` 3 of 20), then the raw ping-pong in processes of its own; the
/// real cell's rows from `tap`, the lockstep figure's tap job.
pub fn measure(ctx: &Ctx, tap: &TapJob) -> Result<Handoff> {
    // Blocks of a few milliseconds, in the same two processes: the host moves
    // the VM's cores between faster and slower placements every few tenths
    // of a second, and blocks put both on the same placements (pair.rs).
    // Each run has its own processes and shared memory, and runs differ by
    // more than blocks within a run do: several runs.
    let (pair_runs, pair_blocks, own_rounds) = if ctx.quick {
        (3, 20, 30_000)
    } else {
        (8, 50, 200_000)
    };
    let pr = pair_runs_interleaved(ctx, pair_runs, pair_blocks)?;
    let (pp, pp_backoff) = own_processes(ctx, own_rounds)?;
    Ok(summarise(
        pr,
        &pp,
        pp_backoff.as_ref(),
        real_cell(tap),
        pair_runs,
    ))
}

/// `runs` runs of the pair, each of `blocks` blocks interleaved with the raw ping-pong.
fn pair_runs_interleaved(ctx: &Ctx, runs: usize, blocks: usize) -> Result<pair::PairRun> {
    let mut pr = pair::PairRun::default();
    for r in 0..runs {
        crate::say(&format!(
            "handoff {}/{runs}: HAL/controller pair (real Hal, Plant, Cycle and channels) and raw iceoryx2 ping-pong, {blocks} blocks of {} ticks each, interleaved",
            r + 1,
            pair::BLOCK
        ));
        pr.extend(pair::run(
            &ctx.cfg,
            &ctx.config_path,
            &ctx.domain(&format!("pr{r}")),
            blocks,
        )?);
    }
    Ok(pr)
}

/// The raw ping-pong in processes of its own, busy polling, and (full runs
/// only) with the cell's `rt::backoff` on the answering side.
fn own_processes(ctx: &Ctx, rounds: usize) -> Result<(raw::PingPong, Option<raw::PingPong>)> {
    crate::say(&format!(
        "handoff: raw iceoryx2 ping-pong in processes of its own, {rounds} round trips (busy poll)"
    ));
    let ping_pong = |domain: &str, poll: &str| {
        raw::ping_pong(
            &ctx.domain(domain),
            rounds,
            2_000,
            Duration::from_secs(20),
            poll,
        )
    };
    let pp = ping_pong("pp", "spin")?;
    let pp_backoff = if ctx.quick {
        None
    } else {
        crate::say(
            "handoff: raw ping-pong with the cell's rt::backoff polling on the answering side",
        );
        Some(ping_pong("pb", "backoff")?)
    };
    Ok((pp, pp_backoff))
}

fn summarise(
    mut pr: pair::PairRun,
    pp: &raw::PingPong,
    pp_backoff: Option<&raw::PingPong>,
    cell: RealCell,
    runs: usize,
) -> Handoff {
    let pair_h = Summary::of_u64(&pr.handoff);
    let raw_h = Summary::of_u64(&pr.raw.handoff);
    let raw_out = Summary::of_u64(&pr.raw.out);
    let block_ratio = Summary::of(&mut pr.block_ratio);
    Handoff {
        method: METHOD.into(),
        pair: Pair::of(&pr, &pair_h),
        raw: Raw::of(&pr.raw, &raw_h, &raw_out),
        blocks: pr.block_ratio.len(),
        block_ticks: pair::BLOCK,
        block_ratio: BlockRatio {
            median: round3(block_ratio.median),
            mean: round3(block_ratio.mean),
            max: round3(block_ratio.max),
        },
        raw_own_processes: RawOwnProcesses::of(pp),
        raw_backoff: pp_backoff.map(|b| RawBackoff {
            handoff: Distribution::of_ns(&b.handoff),
            rtt: Distribution::of_ns(&b.rtt),
            out_leg: Distribution::of_ns(&b.out),
        }),
        ratio: round3(block_ratio.median),
        ratio_median: ratio(pair_h.median, raw_h.median),
        ratio_p99: ratio(pair_h.p99, raw_h.p99),
        runs,
        cell_out_leg_ratio_median: ratio(cell.out_leg.median_ns, raw_out.median),
        goal_median_ratio: GOAL_MEDIAN_RATIO,
        cell,
    }
}

impl Pair {
    fn of(pr: &pair::PairRun, handoff: &Summary) -> Pair {
        Pair {
            handoff: handoff.distribution(),
            out_leg: Distribution::of_ns(&pr.out),
            back_leg: Distribution::of_ns(&pr.back),
            controller: Distribution::of_ns(&pr.ctl),
            rtt: Distribution::of_ns(&pr.rtt),
            plant_step: Distribution::of_ns(&pr.plant_step),
            ticks: pr.handoff.len(),
        }
    }
}

impl Raw {
    fn of(raw: &raw::PingPong, handoff: &Summary, out: &Summary) -> Raw {
        Raw {
            handoff: handoff.distribution(),
            rtt: Distribution::of_ns(&raw.rtt),
            out_leg: out.distribution(),
            back_leg: Distribution::of_ns(&raw.back),
            rounds: raw.handoff.len(),
            lost: raw.lost,
            interleaved_with_pair: true,
        }
    }
}

impl RawOwnProcesses {
    fn of(pp: &raw::PingPong) -> RawOwnProcesses {
        RawOwnProcesses {
            handoff: Distribution::of_ns(&pp.handoff),
            rtt: Distribution::of_ns(&pp.rtt),
            out_leg: Distribution::of_ns(&pp.out),
            back_leg: Distribution::of_ns(&pp.back),
            rounds: pp.handoff.len(),
            lost: pp.lost,
            cpu_share: PingPongCpu {
                ping: pp.own_cpu_s / pp.wall_s,
                pong: pp.peer_cpu_s / pp.wall_s,
            },
        }
    }
}

impl Figure for Handoff {
    fn rows(&self) -> Vec<Row> {
        let (p, r, c) = (&self.pair, &self.raw, &self.cell);
        let mut rows = vec![
            Row::new(
                "1 hand-off median (per-block ratio, raw)",
                us(p.handoff.median_ns),
                us(r.handoff.median_ns),
            )
            .ratio(Some(self.ratio))
            .goal("<= 1.25x", self.goal_met()),
            Row::new(
                format!(
                    "  pooled medians ({} runs, {} blocks)",
                    self.runs, self.blocks
                ),
                "",
                "",
            )
            .ratio(self.ratio_median),
            Row::new("  hand-off p99", us(p.handoff.p99_ns), us(r.handoff.p99_ns))
                .ratio(self.ratio_p99)
                .goal(
                    format!("<= {GOAL_P99_RATIO}x"),
                    self.ratio_p99.is_some_and(|r| r <= GOAL_P99_RATIO),
                ),
            Row::new(
                "  raw ping-pong, processes of its own",
                "",
                us(self.raw_own_processes.handoff.median_ns),
            ),
        ];
        if let Some(b) = &self.raw_backoff {
            rows.push(Row::new(
                "  raw ping-pong, answering with rt::backoff",
                "",
                us(b.handoff.median_ns),
            ));
        }
        rows.extend([
            Row::new(
                "  out leg median (HAL -> controller)",
                us(p.out_leg.median_ns),
                us(r.out_leg.median_ns),
            )
            .ratio(ratio(p.out_leg.median_ns, r.out_leg.median_ns)),
            Row::new(
                "  back leg median (controller -> HAL)",
                us(p.back_leg.median_ns),
                us(r.back_leg.median_ns),
            )
            .ratio(ratio(p.back_leg.median_ns, r.back_leg.median_ns)),
            Row::new(
                "  real cell: out leg median (telemetry)",
                us(c.out_leg.median_ns),
                us(r.out_leg.median_ns),
            )
            .ratio(self.cell_out_leg_ratio_median),
            Row::new(
                "  real cell: lockstep tick median",
                us(c.lockstep_tick.median_ns),
                "",
            ),
            Row::new(
                "  pair: plant step / controller median",
                us(p.plant_step.median_ns),
                us(p.controller.median_ns),
            ),
        ]);
        rows
    }

    fn notes(&self) -> Vec<String> {
        let c = &self.cell;
        vec![
            format!(
                "hand-off: {} pair ticks, {} raw rounds; real cell {} lockstep ticks (telemetry lost {}), HAL compute (latch + publish + plant) mean {} per tick",
                self.pair.ticks,
                self.raw.rounds,
                c.ticks,
                c.telemetry_lost,
                us(c.hal_compute_mean_ns.unwrap_or(f64::NAN)),
            ),
            format!(
                "real lockstep cell: {} of {} ticks took over 20 us and hold {:.0} % of the job's tick time ({:.0} % in ticks over 1 ms)",
                c.ticks_over_20us,
                c.ticks,
                c.wall_share_in_ticks_over_20us * 100.0,
                c.wall_share_in_ticks_over_1ms * 100.0
            ),
        ]
    }
}
