//! Figure 4: the realtime cell against the machine's floor.
//!
//! - **Baselines**: the bare two-process exchange (`cell_lab::exchange`) in
//!   every way of waiting, FIFO and not, half before the cell's windows and
//!   half after, so that a drift of the machine hits both sides. The best one
//!   is the floor; the one the cell's config uses is reported beside it.
//! - **The cell**: realtime, jobs back to back, in windows that alternate
//!   without and with a `cell-logger` attached (so slow changes of the host
//!   hit both alike). Every count comes from `cellctl status --json` at the
//!   window's edges: the same counters a user reads.
//! - **A stalled logger**: SIGSTOPped for a few seconds in one window.
//! - **The watchdog**: the controller SIGSTOPped, then SIGKILLed; the time
//!   from the signal to the drives off, from the HAL's own record of the trip
//!   (`watchdog_trip_wall_ns`, CLOCK_MONOTONIC like the bench's clock).

use crate::cell::{self, BenchCell, Cell};
use crate::context::Ctx;
use crate::stats::{or_nan, ratio};
use crate::table::{js, pct, Figure, Row};
use anyhow::{bail, Context, Result};
use cell_lab::exchange::{self, Setup, Stats};
use cell_shared::config::CellConfig;
use cell_shared::config::ClockMode;
use cell_shared::rpc::CellStatus;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What one window of the running cell counted (differences of the
/// status counters: NaN when the status lacked one).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Window {
    pub logger: bool,
    pub seconds: f64,
    #[serde(deserialize_with = "or_nan")]
    pub ticks: f64,
    #[serde(deserialize_with = "or_nan")]
    pub late_ticks: f64,
    #[serde(deserialize_with = "or_nan")]
    pub missed_commands: f64,
    #[serde(deserialize_with = "or_nan")]
    pub held_ticks: f64,
    #[serde(deserialize_with = "or_nan")]
    pub slips: f64,
    #[serde(deserialize_with = "or_nan")]
    pub slipped_ticks: f64,
    #[serde(deserialize_with = "or_nan")]
    pub controller_overruns: f64,
    /// Runs of held ticks by length (`channels::miss_runs::BUCKETS`).
    pub miss_runs: [f64; cell_shared::channels::miss_runs::COUNT],
    pub jobs_done: u64,
    pub jobs_failed: Vec<String>,
    /// The attached logger's own account: telemetry ticks lost, and ticks
    /// the controller never ran.
    pub logger_lost: Option<u64>,
    pub logger_skipped: Option<u64>,
    /// Contour error of the window's jobs [m]: mean of the means (NaN
    /// when no job completed).
    #[serde(deserialize_with = "or_nan")]
    pub job_mean_contour_error_m: f64,
}

impl Window {
    pub fn rate(&self, n: f64) -> f64 {
        n / self.ticks
    }

    pub(crate) fn add(&mut self, o: &Window) {
        let jobs = self.jobs_done + o.jobs_done;
        if jobs > 0 {
            self.job_mean_contour_error_m = (self.job_mean_contour_error_m * self.jobs_done as f64
                + o.job_mean_contour_error_m * o.jobs_done as f64)
                / jobs as f64;
        }
        self.seconds += o.seconds;
        self.ticks += o.ticks;
        self.late_ticks += o.late_ticks;
        self.missed_commands += o.missed_commands;
        self.held_ticks += o.held_ticks;
        self.slips += o.slips;
        self.slipped_ticks += o.slipped_ticks;
        self.controller_overruns += o.controller_overruns;
        for i in 0..6 {
            self.miss_runs[i] += o.miss_runs[i];
        }
        self.jobs_done = jobs;
        self.jobs_failed.extend(o.jobs_failed.iter().cloned());
        self.logger_lost = match (self.logger_lost, o.logger_lost) {
            (None, x) | (x, None) => x,
            (Some(a), Some(b)) => Some(a + b),
        };
        self.logger_skipped = match (self.logger_skipped, o.logger_skipped) {
            (None, x) | (x, None) => x,
            (Some(a), Some(b)) => Some(a + b),
        };
    }
}

/// With a logger over without, per count (infinite, written as `null`, when
/// only the window with a logger counted any).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LoggerRatios {
    #[serde(deserialize_with = "or_nan")]
    pub missed_commands: f64,
    #[serde(deserialize_with = "or_nan")]
    pub late_ticks: f64,
    #[serde(deserialize_with = "or_nan")]
    pub controller_overruns: f64,
    #[serde(deserialize_with = "or_nan")]
    pub held_ticks: f64,
}

/// Signal to drives off [ms], per try.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DrivesOff {
    pub sigstop_ms: Vec<f64>,
    pub sigkill_ms: Vec<f64>,
    pub watchdog_timeout_ms: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Realtime {
    pub window_s: f64,
    pub baselines: Vec<Stats>,
    pub best_baseline: String,
    pub cell_setup: String,
    pub windows: Vec<Window>,
    pub cell: Window,
    pub cell_logger: Window,
    pub logger_ratios: LoggerRatios,
    /// The no-logger windows' largest over smallest missed-command count:
    /// how much the figure moves by itself.
    #[serde(deserialize_with = "or_nan")]
    pub cell_noise: f64,
    pub stalled_logger: Window,
    pub drives_off: DrivesOff,
    pub cell_start_faults: Vec<String>,
    /// The busy machine: the cell and the bare exchanges under loads.
    #[serde(default)]
    pub busy: Vec<super::busy::BusyRow>,
}

impl Realtime {
    pub fn best(&self) -> Option<&Stats> {
        self.baselines
            .iter()
            .find(|s| s.setup_name == self.best_baseline)
    }
    pub fn cells_own(&self) -> Option<&Stats> {
        self.baselines
            .iter()
            .find(|s| s.setup_name == self.cell_setup)
    }
    pub fn jobs(&self) -> (u64, usize) {
        let all = [&self.cell, &self.cell_logger, &self.stalled_logger];
        (
            all.iter().map(|w| w.jobs_done).sum(),
            all.iter().map(|w| w.jobs_failed.len()).sum(),
        )
    }
}

/// `a / b` for counts, 1 when both are 0.
fn count_ratio(a: f64, b: f64) -> f64 {
    if a == 0.0 && b == 0.0 {
        1.0
    } else {
        a / b
    }
}

/// One bare exchange of `setup`: the answering process is this binary again
/// (`cell-bench peer exchange`), the pacer a thread of ours.
pub fn baseline(domain: &str, setup: Setup, seconds: f64, period_ns: u64) -> Result<Stats> {
    exchange::measure(domain, setup, seconds, period_ns, &["peer", "exchange"])
}

/// Every setup's bare exchange for `seconds` each (and the cell's own).
fn baselines(
    domain: &dyn Fn(&str) -> String,
    cfg: &CellConfig,
    seconds: f64,
    part: &str,
) -> Result<Vec<Stats>> {
    let mut setups = Setup::all();
    let own = Setup::of_config(&cfg.realtime);
    if !setups.contains(&own) {
        setups.push(own);
    }
    let mut out = Vec::new();
    for (i, s) in setups.iter().enumerate() {
        crate::say(&format!(
            "realtime: bare exchange, {} for {seconds} s ({part})",
            s.name()
        ));
        out.push(baseline(
            &domain(&format!("x{part}{i}")),
            *s,
            seconds,
            cfg.period_ns(),
        )?);
    }
    Ok(out)
}

/// The HAL's and controller's counters between two `cellctl status --json`.
fn counted(s0: &CellStatus, s1: &CellStatus, seconds: f64, logger: bool) -> Window {
    let d = |f: fn(&CellStatus) -> u64| f(s1).saturating_sub(f(s0)) as f64;
    let mut runs = [0.0; cell_shared::channels::miss_runs::COUNT];
    for (i, r) in runs.iter_mut().enumerate() {
        *r = s1.hal.miss_runs[i].saturating_sub(s0.hal.miss_runs[i]) as f64;
    }
    Window {
        logger,
        seconds,
        ticks: d(|s| s.hal_loop.cycles),
        late_ticks: d(|s| s.hal.late_ticks),
        missed_commands: d(|s| s.hal.missed_commands),
        held_ticks: d(|s| s.hal.held_ticks),
        slips: d(|s| s.hal.slips),
        slipped_ticks: d(|s| s.hal.slipped_ticks),
        controller_overruns: d(|s| s.loop_total.overruns),
        miss_runs: runs,
        ..Default::default()
    }
}

/// Jobs back to back on `c` until `stop`, or `limit` of them;
/// (done, failures, sum of means).
fn jobs_until(c: &Cell, stop: &AtomicBool, limit: Option<u64>) -> (u64, Vec<String>, f64) {
    let (mut ok, mut failed, mut sum) = (0u64, Vec::new(), 0.0);
    while !stop.load(Ordering::Relaxed) && limit.is_none_or(|n| ok + (failed.len() as u64) < n) {
        match c.run_job(&[]) {
            Ok((v, _)) => {
                ok += 1;
                sum += v["mean_contour_error_m"].as_f64().unwrap_or(f64::NAN);
            }
            Err(e) => {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                failed.push(format!("{e:#}"));
                // A fault: re-enable and carry on, counted.
                let _ = c.cellctl(&["enable"]);
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
    (ok, failed, sum)
}

/// `n` jobs back to back on `c`, counted as a window.
pub(crate) fn jobs_window(c: &mut Cell, n: u64) -> Result<Window> {
    let s0 = c.status()?;
    let t0 = Instant::now();
    let (ok, failed, sum) = jobs_until(c, &AtomicBool::new(false), Some(n));
    let wall = t0.elapsed().as_secs_f64();
    let s1 = c.status()?;
    let mut w = counted(&s0, &s1, wall, false);
    w.jobs_done = ok;
    w.jobs_failed = failed;
    w.job_mean_contour_error_m = if ok > 0 { sum / ok as f64 } else { f64::NAN };
    Ok(w)
}

/// One window of `seconds`: jobs back to back, a logger attached throughout
/// when `logger`, stopped for `stall_s` in the middle when given.
pub(crate) fn window(
    c: &mut Cell,
    seconds: f64,
    logger: bool,
    stall_s: Option<f64>,
    mcap: &Path,
) -> Result<Window> {
    if logger {
        c.attach_logger(mcap, &[])?;
    }
    let s0 = c.status()?;
    let t0 = Instant::now();
    let stop = AtomicBool::new(false);
    let (ok, failed, sum) = std::thread::scope(|sc| -> Result<(u64, Vec<String>, f64)> {
        let cref: &Cell = c;
        let jobs = sc.spawn(|| jobs_until(cref, &stop, None));
        if let Some(stall) = stall_s {
            let pid = cref.pid("cell-logger").context("logger pid")?;
            std::thread::sleep(Duration::from_secs_f64(((seconds - stall) / 2.0).max(0.5)));
            // SAFETY: signalling our own child.
            unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
            std::thread::sleep(Duration::from_secs_f64(stall));
            unsafe { libc::kill(pid as i32, libc::SIGCONT) };
        }
        let left = seconds - t0.elapsed().as_secs_f64();
        if left > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(left));
        }
        stop.store(true, Ordering::Relaxed);
        let _ = cref.cellctl(&["abort"]);
        jobs.join()
            .map_err(|_| anyhow::anyhow!("job thread panicked"))
    })?;
    let wall = t0.elapsed().as_secs_f64();
    let s1 = c.status()?;
    let mut w = counted(&s0, &s1, wall, logger);
    w.jobs_done = ok;
    w.jobs_failed = failed;
    w.job_mean_contour_error_m = if ok > 0 { sum / ok as f64 } else { f64::NAN };
    if logger {
        let lines = c.detach_logger();
        let telemetry = lines
            .lines()
            .find(|l| l.starts_with(cell_shared::channels::TELEMETRY.name));
        let field = |name: &str| {
            telemetry.and_then(|l| {
                l.split_whitespace()
                    .find_map(|w| w.strip_prefix(name))
                    .and_then(|v| v.parse().ok())
            })
        };
        w.logger_lost = field("lost=");
        w.logger_skipped = Some(field("skipped=").unwrap_or(0));
    }
    Ok(w)
}

/// SIGSTOP (then SIGCONT) or SIGKILL the controller and time the drives off.
fn drives_off_after(c: &mut Cell, sig: i32) -> Result<f64> {
    let pid = c.pid("cell-controller").context("controller pid")?;
    let t = cell_shared::rt::now_ns();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, sig) };
    std::thread::sleep(Duration::from_millis(300));
    let s = c.status()?;
    if sig == libc::SIGSTOP {
        unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    }
    let trip = s.hal.watchdog_trip_wall_ns;
    if trip == 0 || s.hal.drives_enabled {
        bail!("the drives were still on 300 ms after the controller got signal {sig}: {s:?}");
    }
    Ok(trip.saturating_sub(t) as f64 * 1e-6)
}

fn watchdog(c: &mut Cell, tries: usize) -> Result<DrivesOff> {
    let mut d = DrivesOff::default();
    for _ in 0..tries {
        crate::say("realtime: controller SIGSTOPped, drives off after ...");
        d.sigstop_ms.push(drives_off_after(c, libc::SIGSTOP)?);
        std::thread::sleep(Duration::from_millis(300));
        let _ = c.cellctl(&["enable"]);
        std::thread::sleep(Duration::from_millis(500));
    }
    crate::say("realtime: controller SIGKILLed, drives off after ...");
    d.sigkill_ms.push(drives_off_after(c, libc::SIGKILL)?);
    c.forget("cell-controller");
    c.spawn("cell-controller", &[])?;
    Ok(d)
}

/// `measure`'s `seconds` when none is given (`--quick` 4).
pub fn default_seconds(quick: bool) -> f64 {
    if quick {
        4.0
    } else {
        60.0
    }
}

/// 3 pairs of windows, without and then with a logger, of `seconds / 3`
/// each (`--quick`: 1 pair of `seconds` each), then the stalled logger and
/// the watchdog; 10 s of bare exchange per setup (`--quick` 2 s), half
/// before the cell and half after.
pub fn measure(ctx: &Ctx, seconds: f64) -> Result<Realtime> {
    let pairs = if ctx.quick { 1 } else { 3 };
    let window = if ctx.quick { seconds } else { seconds / 3.0 };
    let baseline = if ctx.quick { 2.0 } else { 10.0 };
    run(
        &ctx.bins,
        &ctx.config_path,
        &ctx.cfg,
        &|what| ctx.domain(what),
        window,
        pairs,
        baseline,
    )
}

/// Only the bare exchanges, `seconds` each.
pub fn measure_baselines(ctx: &Ctx, seconds: f64) -> Result<Baselines> {
    let b = baselines(&|what| ctx.domain(what), &ctx.cfg, seconds, "only")?;
    Ok(Baselines(b.to_vec()))
}

fn run(
    bins: &Path,
    config: &Path,
    cfg: &CellConfig,
    domain: &dyn Fn(&str) -> String,
    window_s: f64,
    pairs: usize,
    baseline_s: f64,
) -> Result<Realtime> {
    let mut base = baselines(domain, cfg, baseline_s / 2.0, "before")?;
    let cell_run = cell_windows(bins, config, cfg, &domain("rt"), window_s, pairs)?;
    let after = baselines(domain, cfg, baseline_s / 2.0, "after")?;
    for (b, a) in base.iter_mut().zip(&after) {
        b.merge(a);
    }
    let busy = super::busy::measure(
        bins,
        config,
        cfg,
        domain,
        // 20 jobs per load, fewer in a short run: a default job takes about 3.5 s.
        ((window_s * pairs as f64 / 3.0) as u64).clamp(1, 20),
        baseline_s / 2.0,
    )?;
    Ok(summarise(cfg, window_s, base, cell_run, busy))
}

/// What the realtime cell itself gave, between the bare exchanges.
struct CellRun {
    windows: Vec<Window>,
    stalled: Window,
    drives_off: DrivesOff,
    start_faults: Vec<String>,
}

/// The realtime cell in domain `name`: `pairs` pairs of windows without and
/// with a logger, the stalled logger, then the watchdog; stops the cell.
fn cell_windows(
    bins: &Path,
    config: &Path,
    cfg: &CellConfig,
    name: &str,
    window_s: f64,
    pairs: usize,
) -> Result<CellRun> {
    crate::say(&format!("realtime: starting the cell in domain {name}"));
    let mut c = cell::start(bins, config, name, ClockMode::Realtime)?;
    let start_faults = c.start_faults.clone();
    std::thread::sleep(Duration::from_millis(500));
    let mcap = c.dir.join("rt.mcap");
    let mut windows = Vec::new();
    for i in 0..pairs {
        for logger in [false, true] {
            crate::say(&format!(
                "realtime: window {} of {}: jobs{} for {window_s} s",
                2 * i + usize::from(logger) + 1,
                2 * pairs,
                if logger { " + cell-logger" } else { "" }
            ));
            windows.push(window(&mut c, window_s, logger, None, &mcap)?);
        }
    }
    let stall = 3.0;
    crate::say(&format!(
        "realtime: jobs + cell-logger stopped for {stall} s (SIGSTOP/SIGCONT)"
    ));
    let stalled = window(&mut c, window_s.max(stall + 2.0), true, Some(stall), &mcap)?;
    let mut drives_off = watchdog(&mut c, 3)?;
    drives_off.watchdog_timeout_ms = cfg.drive.watchdog_timeout_ns as f64 * 1e-6;
    Ok(CellRun {
        windows,
        stalled,
        drives_off,
        start_faults,
    })
}

fn summarise(
    cfg: &CellConfig,
    window_s: f64,
    baselines: Vec<Stats>,
    run: CellRun,
    busy: Vec<super::busy::BusyRow>,
) -> Realtime {
    let (cell, cell_logger) = pooled(&run.windows);
    let timeout = cfg.drive.watchdog_timeout_ns;
    let best = baselines
        .iter()
        .min_by_key(|s| (s.trips(timeout), s.missed))
        .map(|s| s.setup_name.clone())
        .unwrap_or_default();
    Realtime {
        window_s,
        best_baseline: best,
        cell_setup: Setup::of_config(&cfg.realtime).name(),
        logger_ratios: LoggerRatios::of(&cell_logger, &cell),
        baselines,
        cell_noise: noise(&run.windows),
        windows: run.windows,
        cell,
        cell_logger,
        stalled_logger: run.stalled,
        drives_off: run.drives_off,
        cell_start_faults: run.start_faults,
        busy,
    }
}

/// The windows pooled: those without a logger, and those with one.
fn pooled(windows: &[Window]) -> (Window, Window) {
    let mut cell = Window::default();
    let mut cell_logger = Window {
        logger: true,
        ..Default::default()
    };
    for w in windows {
        if w.logger {
            cell_logger.add(w);
        } else {
            cell.add(w);
        }
    }
    (cell, cell_logger)
}

/// The most missed commands over the fewest, among the windows without a logger.
fn noise(windows: &[Window]) -> f64 {
    let plain: Vec<f64> = windows
        .iter()
        .filter(|w| !w.logger)
        .map(|w| w.missed_commands)
        .collect();
    count_ratio(
        plain.iter().cloned().fold(0.0, f64::max),
        plain.iter().cloned().fold(f64::INFINITY, f64::min),
    )
}

impl LoggerRatios {
    fn of(with: &Window, without: &Window) -> LoggerRatios {
        let r = |w: fn(&Window) -> f64| count_ratio(with.rate(w(with)), without.rate(w(without)));
        LoggerRatios {
            missed_commands: r(|w| w.missed_commands),
            late_ticks: r(|w| w.late_ticks),
            controller_overruns: r(|w| w.controller_overruns),
            held_ticks: r(|w| w.held_ticks),
        }
    }
}

/// The cell's rates may be at most this many times the best bare exchange's.
pub const GOAL_RATIO: f64 = 1.5;
/// With a logger attached, at most this many times those without.
pub const GOAL_LOGGER_RATIO: f64 = 1.2;
/// The drives must be off this soon after the controller stops [ms].
pub const GOAL_DRIVES_OFF_MS: f64 = 10.0;
/// A rate difference this small is within a count or two per window.
const NOISE_RATE: f64 = 1e-4;

/// The realtime figure's headline numbers and whether they meet the goals.
#[derive(Debug, Clone)]
pub struct Verdict {
    pub cell_missed_rate: f64,
    pub cell_late_rate: f64,
    pub bare_missed_rate: f64,
    pub bare_late_rate: f64,
    pub missed_ratio: f64,
    pub late_ratio: f64,
    pub jobs_done: u64,
    pub jobs_failed: usize,
    /// The slowest drives-off over every SIGSTOP and SIGKILL [ms].
    pub drives_off_max_ms: f64,
    pub missed_ok: bool,
    pub late_ok: bool,
    /// Every [`LoggerCount`] met.
    pub logger_ok: bool,
    /// At least 19 of 20 jobs done, and one at least.
    pub jobs_ok: bool,
    pub drives_off_ok: bool,
}

/// One count with a logger attached against the windows without.
#[derive(Debug, Clone)]
pub struct LoggerCount {
    pub name: &'static str,
    /// Rates per tick with and without a logger.
    pub with: f64,
    pub without: f64,
    pub ratio: f64,
}

impl LoggerCount {
    pub fn met(&self) -> bool {
        self.ratio <= GOAL_LOGGER_RATIO || self.with - self.without <= NOISE_RATE
    }
}

impl Realtime {
    /// The counts the logger is judged on.
    pub fn logger_counts(&self) -> [LoggerCount; 3] {
        let (c, l, r) = (&self.cell, &self.cell_logger, &self.logger_ratios);
        [
            LoggerCount {
                name: "missed commands",
                with: l.rate(l.missed_commands),
                without: c.rate(c.missed_commands),
                ratio: r.missed_commands,
            },
            LoggerCount {
                name: "late ticks",
                with: l.rate(l.late_ticks),
                without: c.rate(c.late_ticks),
                ratio: r.late_ticks,
            },
            LoggerCount {
                name: "controller overruns",
                with: l.rate(l.controller_overruns),
                without: c.rate(c.controller_overruns),
                ratio: r.controller_overruns,
            },
        ]
    }

    pub fn verdict(&self) -> Verdict {
        let cell = &self.cell;
        let (cm, cl) = (cell.rate(cell.missed_commands), cell.rate(cell.late_ticks));
        let best = self.best();
        let bare = |n: fn(&Stats) -> u64| best.map_or(f64::NAN, |b| b.rate(n(b)));
        let (bm, bl) = (bare(|b| b.missed), bare(|b| b.late_ticks));
        let within = |a: f64, b: f64| a <= GOAL_RATIO * b || a - b <= NOISE_RATE;
        let (done, failed) = self.jobs();
        let offs: Vec<f64> = self
            .drives_off
            .sigstop_ms
            .iter()
            .chain(&self.drives_off.sigkill_ms)
            .copied()
            .collect();
        let off_max = offs.iter().cloned().fold(f64::NAN, f64::max);
        Verdict {
            cell_missed_rate: cm,
            cell_late_rate: cl,
            bare_missed_rate: bm,
            bare_late_rate: bl,
            missed_ratio: ratio(cm, bm).unwrap_or(f64::NAN),
            late_ratio: ratio(cl, bl).unwrap_or(f64::NAN),
            jobs_done: done,
            jobs_failed: failed,
            drives_off_max_ms: off_max,
            missed_ok: within(cm, bm),
            late_ok: within(cl, bl),
            logger_ok: self.logger_counts().iter().all(LoggerCount::met),
            jobs_ok: done as f64 >= 19.0 / 20.0 * (done as f64 + failed as f64) && done > 0,
            drives_off_ok: !offs.is_empty() && off_max <= GOAL_DRIVES_OFF_MS,
        }
    }
}

impl Figure for Realtime {
    fn rows(&self) -> Vec<Row> {
        let v = self.verdict();
        let (cell, stalled) = (&self.cell, &self.stalled_logger);
        let best = self.best();
        let best_n = |n: fn(&Stats) -> u64| best.map_or(f64::NAN, |b| n(b) as f64);
        let mut rows = vec![
            Row::new(
                "4 realtime cell: missed commands",
                pct(v.cell_missed_rate),
                pct(v.bare_missed_rate),
            )
            .ratio(Some(v.missed_ratio))
            .goal("<= 1.5x", v.missed_ok),
            Row::new(
                "  late ticks (> 1/4 period)",
                pct(v.cell_late_rate),
                pct(v.bare_late_rate),
            )
            .ratio(Some(v.late_ratio))
            .goal("<= 1.5x", v.late_ok),
            Row::new(
                "  runs of >= 20 missed in a row",
                format!("{}", cell.miss_runs[4] + cell.miss_runs[5]),
                format!("{}", best.map_or(0, |b| b.long_runs.len())),
            ),
            Row::new(
                "  HAL stalls (emulated time slipped)",
                format!("{} ({} ticks)", cell.slips, cell.slipped_ticks),
                format!(
                    "{} ({} ticks)",
                    best_n(|b| b.slips),
                    best_n(|b| b.slipped_ticks)
                ),
            ),
            Row::new(
                "  ticks held (all misses, ride-through)",
                pct(cell.rate(cell.held_ticks)),
                pct(best.map_or(f64::NAN, |b| b.rate(b.missed_all))),
            ),
        ];
        for (i, c) in self.logger_counts().iter().enumerate() {
            let name = if i == 0 {
                format!("4 with a logger attached: {}", c.name)
            } else {
                format!("  {}", c.name)
            };
            rows.push(
                Row::new(name, pct(c.with), pct(c.without))
                    .ratio(Some(c.ratio))
                    .goal("<= 1.2x", c.met()),
            );
        }
        rows.extend([
            Row::new(
                "  logger stopped 3 s: missed commands",
                pct(stalled.rate(stalled.missed_commands)),
                pct(cell.rate(cell.missed_commands)),
            )
            .ratio(ratio(
                stalled.rate(stalled.missed_commands),
                cell.rate(cell.missed_commands),
            )),
            Row::new(
                "4 realtime jobs completed",
                format!("{} of {}", v.jobs_done, v.jobs_done + v.jobs_failed as u64),
                "",
            )
            .goal(">= 19 of 20", v.jobs_ok),
            Row::new(
                "4 controller stopped/killed: drives off",
                format!("{:.2} ms", v.drives_off_max_ms),
                format!("{} ms", self.drives_off.watchdog_timeout_ms),
            )
            .goal("<= 10 ms", v.drives_off_ok),
        ]);
        rows.extend(super::busy::rows(&self.busy));
        rows
    }

    fn notes(&self) -> Vec<String> {
        let (cell, cl) = (&self.cell, &self.cell_logger);
        let best = self.best();
        let first_failure = [cell, cl, &self.stalled_logger]
            .iter()
            .find_map(|w| w.jobs_failed.first())
            .map_or("none", |s| s.as_str());
        let mut notes = vec![
            format!(
                "realtime: {} windows of {:.1} s, jobs back to back, without and with a logger in turn; cell {} ticks, + logger {} ticks; start-up faults {}; first job failure: {}",
                self.windows.len(),
                self.window_s,
                cell.ticks,
                cl.ticks,
                js(&self.cell_start_faults),
                first_failure
            ),
            format!(
                "realtime drives off after SIGSTOP {} ms, after SIGKILL {} ms (watchdog {} ms); logger's telemetry lost {} ticks, skipped (never run) {}",
                js(&self.drives_off.sigstop_ms),
                js(&self.drives_off.sigkill_ms),
                self.drives_off.watchdog_timeout_ms,
                js(&cl.logger_lost),
                js(&cl.logger_skipped)
            ),
            format!(
                "bare exchanges ({} s each; best: {}; the cell's: {}):",
                best.map_or(f64::NAN, |b| b.seconds),
                self.best_baseline,
                self.cell_setup
            ),
        ];
        notes.extend(baseline_lines(&self.baselines));
        notes.push(format!(
            "runs of missed commands (1, 2-3, 4-7, 8-19, 20-99, >=100 ticks): cell {}, best bare {}",
            js(&cell.miss_runs),
            js(&best.map(|b| b.miss_runs))
        ));
        notes.extend(super::busy::notes(&self.busy));
        notes
    }
}

/// One line per bare exchange.
pub fn baseline_lines(baselines: &[Stats]) -> Vec<String> {
    baselines
        .iter()
        .map(|b| {
            format!(
                "  {:<42} late {:>8}  missed {:>8}  all misses {:>8}  runs >= 20: {:>3}  longest {:>4} ticks  stalls {:>4}",
                b.setup_name,
                pct(b.rate(b.late_ticks)),
                pct(b.rate(b.missed)),
                pct(b.rate(b.missed_all)),
                b.long_runs.len(),
                b.longest_miss_run_ticks,
                b.slips
            )
        })
        .collect()
}

/// The bare exchanges alone (`cell-bench realtime --bare-only`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Baselines(pub Vec<Stats>);

impl Figure for Baselines {
    fn rows(&self) -> Vec<Row> {
        Vec::new()
    }

    fn notes(&self) -> Vec<String> {
        baseline_lines(&self.0)
    }
}
