//! Figure 3: how fast the real cell simulates in lockstep, with and without a
//! `cell-logger` attached. Real binaries in a private domain, the default job
//! run with `cellctl run --wait --json`; the figure is the job summary's
//! `speed_x` (simulated time over the wall time of the job's ticks), the
//! median of each block's jobs. The cell's last job runs under a telemetry tap
//! and gives the hand-off figure its real-cell rows ([`TapJob`]).

use super::handoff::{self, Handoff, TapJob};
use crate::cell::{self, BenchCell, Cell, TelemetryTap};
use crate::context::Ctx;
use crate::stats::{ratio, round3, Summary};
use crate::table::{Figure, Row};
use anyhow::Result;
use cell_shared::config::ClockMode;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The cell with a logger attached must simulate at least this fast.
pub const GOAL_X: f64 = 10.0;
/// ... and at least this share of its speed without one.
pub const GOAL_RATIO: f64 = 0.85;
/// The cell without a logger, on a quiet machine, at least this fast.
pub const GOAL_QUIET_X: f64 = 25.0;

/// How long a logger runs before the first job it is measured in: past its
/// start-up, as a logger attached to a running cell is.
const LOGGER_SETTLE: Duration = Duration::from_secs(1);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Lockstep {
    /// Medians of each block's `speed_x` [x real time].
    pub speed_x_with_logger: f64,
    pub speed_x_without_logger: f64,
    pub logger_ratio: Option<f64>,
    pub speed_x_with_logger_lz4: f64,
    pub logger_lz4_ratio: Option<f64>,
    pub speed_x_with_fresh_logger: f64,
    pub fresh_logger_ratio: Option<f64>,
    pub logger_settle_s: f64,
    pub end_to_end_x_with_logger: f64,
    pub end_to_end_x_without_logger: f64,
    pub with_telemetry_tap: JobRun,
    pub runs_without_logger: Vec<JobRun>,
    pub runs_with_logger: Vec<JobRun>,
    pub runs_with_logger_lz4: Vec<JobRun>,
    pub runs_with_fresh_logger: Vec<JobRun>,
    pub mcap_bytes: u64,
    pub lz4_mcap_bytes: u64,
    pub cell_start_faults: Vec<String>,
    /// The last uncompressed logger's summary lines.
    pub logger_summary: Vec<String>,
    pub goal_x: f64,
    /// The cell's tick period [ns]: with the hand-off's tick median, the
    /// speed a job would run at if every tick took the median.
    #[serde(default)]
    pub period_ns: u64,
}

/// The lockstep figure and the hand-off, measured together: the hand-off's
/// real-cell rows come from the lockstep cell's tap job.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct WithHandoff {
    pub handoff: Handoff,
    pub lockstep: Lockstep,
}

/// [`measure`], then [`handoff::measure`] with its tap job.
pub fn measure_with_handoff(ctx: &Ctx) -> Result<WithHandoff> {
    let (lockstep, tap) = measure(ctx)?;
    let handoff = handoff::measure(ctx, &tap)?;
    Ok(WithHandoff { handoff, lockstep })
}

/// One default job.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct JobRun {
    /// Simulated [s].
    pub duration_s: f64,
    /// `cellctl run --wait` from start to exit [s].
    pub wall_s: f64,
    /// The job's ticks alone (the summary's `speed_x`): the cell's simulation speed.
    pub speed_x: Option<f64>,
    /// The summary's wall time of the job's ticks [s].
    pub run_wall_s: Option<f64>,
    /// `duration_s / wall_s`: planning and round trips too.
    pub end_to_end_x: f64,
    pub ticks_missing: Option<u64>,
    pub underruns: Option<u64>,
    /// Share of one core per process of the cell.
    pub cpu_share: BTreeMap<String, f64>,
}

impl Lockstep {
    pub fn goal_met(&self) -> bool {
        self.speed_x_with_logger >= GOAL_X && self.logger_ratio.is_some_and(|r| r >= GOAL_RATIO)
    }
}

pub(crate) fn job_speed(cell: &Cell, what: &str, args: &[&str]) -> Result<JobRun> {
    let pids = cell.pids();
    let c0 = cell::cpu_of(&pids);
    let (s, wall) = cell.run_job(args)?;
    let c1 = cell::cpu_of(&pids);
    let dur = s["duration_s"].as_f64().unwrap_or(0.0);
    let run = s["speed_x"].as_f64();
    crate::say(&format!(
        "lockstep: {what}: {dur:.3} s simulated at {:.2}x while running; \
         {wall:.3} s wall per job = {:.2}x end to end",
        run.unwrap_or(f64::NAN),
        dur / wall
    ));
    Ok(JobRun {
        duration_s: dur,
        wall_s: round3(wall),
        speed_x: run,
        run_wall_s: s["wall_s"].as_f64(),
        end_to_end_x: dur / wall,
        ticks_missing: s["ticks_missing"].as_u64(),
        underruns: s["underruns"].as_u64(),
        cpu_share: cell::cpu_share(&c0, &c1, wall),
    })
}

/// Median over the runs that have the figure.
pub(crate) fn median_of(runs: &[JobRun], x: impl Fn(&JobRun) -> Option<f64>) -> f64 {
    let mut v: Vec<f64> = runs.iter().filter_map(x).collect();
    Summary::of(&mut v).median
}

/// The lockstep cell: rounds of jobs without a logger and with one (3 rounds
/// of blocks of 3 jobs after a warm-up job, `--quick` 1 of 1), then the
/// hand-off's tap job.
pub fn measure(ctx: &Ctx) -> Result<(Lockstep, TapJob)> {
    let (rounds, per_block) = if ctx.quick { (1, 1) } else { (3, 3) };
    let domain = ctx.domain("ls");
    crate::say(&format!("lockstep: starting the cell in domain {domain}"));
    let mut c = cell::start(&ctx.bins, &ctx.config_path, &domain, ClockMode::Lockstep)?;
    let start_faults = c.start_faults.clone();
    let files = McapFiles::in_dir(&c.dir);
    if !ctx.quick {
        // Warm-up: the first job pays for page faults and cold caches.
        let _ = job_speed(&c, "warm-up job", &[])?;
    }
    let jobs = job_rounds(&mut c, &files, rounds, per_block)?;
    let (mcap_bytes, lz4_mcap_bytes) = files.bytes();
    let (tapped, tap) = tap_job(c, &domain)?;
    let lockstep = summarise(ctx, jobs, tapped, start_faults, mcap_bytes, lz4_mcap_bytes);
    Ok((lockstep, tap))
}

/// Where the loggers of [`job_rounds`] write.
struct McapFiles {
    plain: PathBuf,
    lz4: PathBuf,
    fresh: PathBuf,
}

impl McapFiles {
    fn in_dir(dir: &Path) -> McapFiles {
        McapFiles {
            plain: dir.join("bench.mcap"),
            lz4: dir.join("bench-lz4.mcap"),
            fresh: dir.join("bench-fresh.mcap"),
        }
    }

    /// Sizes of the uncompressed and the lz4 logger's files.
    fn bytes(&self) -> (u64, u64) {
        let file_bytes = |f: &Path| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
        (file_bytes(&self.plain), file_bytes(&self.lz4))
    }
}

/// The jobs of [`job_rounds`], by logger.
#[derive(Default)]
struct Jobs {
    plain: Vec<JobRun>,
    logged: Vec<JobRun>,
    logged_lz4: Vec<JobRun>,
    fresh: Vec<JobRun>,
    /// The last uncompressed logger's summary.
    logger_lines: String,
}

/// Rounds of: jobs without a logger; a logger attached (LOGGER_SETTLE
/// before) for a block of jobs; the same with lz4; one job right after a
/// fresh logger's attach, whose start-up (mapping the channels, first
/// buffers) then lands in the job.
fn job_rounds(c: &mut Cell, files: &McapFiles, rounds: usize, per_block: usize) -> Result<Jobs> {
    let mut j = Jobs::default();
    let block = |c: &Cell, runs: &mut Vec<JobRun>, what: &str| -> Result<()> {
        for _ in 0..per_block {
            runs.push(job_speed(c, what, &[])?);
        }
        Ok(())
    };
    for _ in 0..rounds {
        block(c, &mut j.plain, "default job, no logger")?;
        c.attach_logger(&files.plain, &[])?;
        std::thread::sleep(LOGGER_SETTLE);
        block(c, &mut j.logged, "default job, cell-logger attached")?;
        j.logger_lines = c.detach_logger();
        // What the default (no compression) saves, side by side.
        c.attach_logger(&files.lz4, &["--compression", "lz4"])?;
        std::thread::sleep(LOGGER_SETTLE);
        block(
            c,
            &mut j.logged_lz4,
            "default job, cell-logger --compression lz4",
        )?;
        c.detach_logger();
        c.attach_logger(&files.fresh, &[])?;
        j.fresh
            .push(job_speed(c, "default job, cell-logger just attached", &[])?);
        c.detach_logger();
    }
    Ok(j)
}

/// The hand-off's real-cell rows: per-tick timing from the controller's own
/// telemetry over one job, then the HAL loop's means; stops the cell.
fn tap_job(c: Cell, domain: &str) -> Result<(JobRun, TapJob)> {
    let tap = TelemetryTap::start(domain)?;
    let tapped = job_speed(&c, "default job, telemetry tap (hand-off)", &[])?;
    std::thread::sleep(Duration::from_millis(200));
    let (ticks, tap_lost) = tap.stop()?;
    let status = c.status().ok();
    drop(c);
    let tap = TapJob {
        ticks,
        lost: tap_lost,
        hal_compute_mean_ns: status.as_ref().map(|s| s.hal_loop.compute_mean_ns),
        hal_period_mean_ns: status.as_ref().map(|s| s.hal_loop.period_mean_ns),
    };
    Ok((tapped, tap))
}

fn summarise(
    ctx: &Ctx,
    jobs: Jobs,
    tapped: JobRun,
    start_faults: Vec<String>,
    mcap_bytes: u64,
    lz4_mcap_bytes: u64,
) -> Lockstep {
    let speed = |r: &JobRun| r.speed_x;
    let end_to_end = |r: &JobRun| Some(r.end_to_end_x);
    let (sp, sl) = (
        median_of(&jobs.plain, speed),
        median_of(&jobs.logged, speed),
    );
    let (sz, sf) = (
        median_of(&jobs.logged_lz4, speed),
        median_of(&jobs.fresh, speed),
    );
    let (ep, el) = (
        median_of(&jobs.plain, end_to_end),
        median_of(&jobs.logged, end_to_end),
    );
    Lockstep {
        speed_x_with_logger: sl,
        speed_x_without_logger: sp,
        logger_ratio: ratio(sl, sp),
        speed_x_with_logger_lz4: sz,
        logger_lz4_ratio: ratio(sz, sp),
        speed_x_with_fresh_logger: sf,
        fresh_logger_ratio: ratio(sf, sp),
        logger_settle_s: LOGGER_SETTLE.as_secs_f64(),
        end_to_end_x_with_logger: el,
        end_to_end_x_without_logger: ep,
        with_telemetry_tap: tapped,
        runs_without_logger: jobs.plain,
        runs_with_logger: jobs.logged,
        runs_with_logger_lz4: jobs.logged_lz4,
        runs_with_fresh_logger: jobs.fresh,
        mcap_bytes,
        lz4_mcap_bytes,
        cell_start_faults: start_faults,
        logger_summary: jobs
            .logger_lines
            .lines()
            .filter(|l| !l.contains("INFO"))
            .map(String::from)
            .collect(),
        goal_x: GOAL_X,
        period_ns: ctx.cfg.period_ns(),
    }
}

impl Lockstep {
    /// The quiet speed without a logger against the speed every tick at the
    /// real cell's median tick (`tick_median_ns`) would give: what the
    /// tail of slow ticks costs.
    pub fn quiet_row(&self, tick_median_ns: f64) -> Row {
        let limit = self.period_ns as f64 / tick_median_ns;
        let x = |v: f64| {
            if v.is_finite() {
                format!("{v:.2}x")
            } else {
                "-".into()
            }
        };
        Row::new(
            "3 lockstep speed (base: every tick median)",
            x(self.speed_x_without_logger),
            x(limit),
        )
        .ratio(ratio(self.speed_x_without_logger, limit))
        .goal(
            format!(">= {GOAL_QUIET_X:.0}x"),
            self.speed_x_without_logger >= GOAL_QUIET_X,
        )
    }
}

impl Figure for Lockstep {
    fn rows(&self) -> Vec<Row> {
        let x = |v: f64| format!("{v:.2}x");
        let none = x(self.speed_x_without_logger);
        vec![
            Row::new(
                "3 lockstep speed, logger attached (base: none)",
                x(self.speed_x_with_logger),
                none.clone(),
            )
            .ratio(self.logger_ratio)
            .goal(">= 0.85x and 10x", self.goal_met()),
            Row::new(
                "  logger --compression lz4 (base: none)",
                x(self.speed_x_with_logger_lz4),
                none.clone(),
            )
            .ratio(self.logger_lz4_ratio),
            Row::new(
                "  logger started just before the job",
                x(self.speed_x_with_fresh_logger),
                none,
            )
            .ratio(self.fresh_logger_ratio),
            Row::new(
                "  end to end per job (planning, round trips)",
                x(self.end_to_end_x_with_logger),
                x(self.end_to_end_x_without_logger),
            )
            .ratio(ratio(
                self.end_to_end_x_with_logger,
                self.end_to_end_x_without_logger,
            )),
        ]
    }
}
