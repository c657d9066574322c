//! Figure 4: the realtime cell against the machine's floor.
//!
//! - **Baselines**: the bare two-process exchange (`cell_shared::exchange`) in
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

use crate::cell::Cell;
use anyhow::{bail, Context, Result};
use cell_shared::config::CellConfig;
use cell_shared::exchange::{self, Setup, Stats};
use serde::Serialize;
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What one window of the running cell counted.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Window {
    pub logger: bool,
    pub seconds: f64,
    pub ticks: f64,
    pub late_ticks: f64,
    pub missed_commands: f64,
    pub held_ticks: f64,
    pub slips: f64,
    pub slipped_ticks: f64,
    pub controller_overruns: f64,
    /// Runs of held ticks by length (`channels::miss_runs::BUCKETS`).
    pub miss_runs: [f64; 6],
    pub jobs_done: u64,
    pub jobs_failed: Vec<String>,
    /// The attached logger's own account: telemetry ticks lost, and ticks
    /// the controller never ran.
    pub logger_lost: Option<u64>,
    pub logger_skipped: Option<u64>,
    /// Contour error of the window's jobs [m]: mean of the means.
    pub job_mean_contour_error_m: f64,
}

impl Window {
    pub fn rate(&self, n: f64) -> f64 {
        n / self.ticks
    }

    fn add(&mut self, o: &Window) {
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

/// With a logger over without, per count.
#[derive(Debug, Clone, Serialize)]
pub struct LoggerRatios {
    pub missed_commands: f64,
    pub late_ticks: f64,
    pub controller_overruns: f64,
    pub held_ticks: f64,
}

/// Signal to drives off [ms], per try.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DrivesOff {
    pub sigstop_ms: Vec<f64>,
    pub sigkill_ms: Vec<f64>,
    pub watchdog_timeout_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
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
    pub cell_noise: f64,
    pub stalled_logger: Window,
    pub drives_off: DrivesOff,
    pub cell_start_faults: Vec<String>,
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
    let exe = std::env::current_exe().context("own executable")?;
    let mut child = Command::new(exe)
        .args([
            "peer",
            "exchange",
            "--domain",
            domain,
            "--setup",
            &setup.to_arg(),
            "--period-ns",
            &period_ns.to_string(),
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting the exchange's answering process")?;
    let d = domain.to_string();
    let pacer = std::thread::Builder::new()
        .name("bench-pacer".into())
        .spawn(move || exchange::pace(&d, setup, seconds, period_ns))
        .context("starting the pacer thread")?;
    let r = pacer.join().map_err(|_| anyhow::anyhow!("pacer panicked"));
    let t0 = Instant::now();
    while child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    cell_shared::ipc::remove_domain(domain);
    Ok(r??)
}

/// Every setup's bare exchange for `seconds` each (and the cell's own).
pub fn baselines(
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

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_f64().unwrap_or(f64::NAN)
}

/// The HAL's and controller's counters between two `cellctl status --json`.
fn counted(s0: &Value, s1: &Value, seconds: f64, logger: bool) -> Window {
    let d = |p: &[&str]| num(s1, p) - num(s0, p);
    let mut runs = [0.0; 6];
    for (i, r) in runs.iter_mut().enumerate() {
        *r = s1["hal"]["miss_runs"][i].as_f64().unwrap_or(0.0)
            - s0["hal"]["miss_runs"][i].as_f64().unwrap_or(0.0);
    }
    Window {
        logger,
        seconds,
        ticks: d(&["hal_loop", "cycles"]),
        late_ticks: d(&["hal", "late_ticks"]),
        missed_commands: d(&["hal", "missed_commands"]),
        held_ticks: d(&["hal", "held_ticks"]),
        slips: d(&["hal", "slips"]),
        slipped_ticks: d(&["hal", "slipped_ticks"]),
        controller_overruns: d(&["loop", "overruns"]),
        miss_runs: runs,
        ..Default::default()
    }
}

/// Jobs back to back on `c` until `stop`; (done, failures, sum of means).
fn jobs_until(c: &Cell, stop: &AtomicBool) -> (u64, Vec<String>, f64) {
    let (mut ok, mut failed, mut sum) = (0u64, Vec::new(), 0.0);
    while !stop.load(Ordering::Relaxed) {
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

/// One window of `seconds`: jobs back to back, a logger attached throughout
/// when `logger`, stopped for `stall_s` in the middle when given.
fn window(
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
        let jobs = sc.spawn(|| jobs_until(cref, &stop));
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
    let trip = s["hal"]["watchdog_trip_wall_ns"].as_u64().unwrap_or(0);
    if trip == 0 || s["hal"]["drives_enabled"] != false {
        bail!("the drives were still on 300 ms after the controller got signal {sig}: {s}");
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

pub fn measure(
    bins: &Path,
    config: &Path,
    cfg: &CellConfig,
    domain: &dyn Fn(&str) -> String,
    window_s: f64,
    pairs: usize,
    baseline_s: f64,
) -> Result<Realtime> {
    let mut base = baselines(domain, cfg, baseline_s / 2.0, "before")?;
    let name = domain("rt");
    crate::say(&format!("realtime: starting the cell in domain {name}"));
    let mut c = Cell::start(bins, config, &name, "--realtime")?;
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
    drop(c);
    let after = baselines(domain, cfg, baseline_s / 2.0, "after")?;
    for (b, a) in base.iter_mut().zip(&after) {
        b.merge(a);
    }
    let mut cell = Window::default();
    let mut cell_logger = Window {
        logger: true,
        ..Default::default()
    };
    for w in &windows {
        if w.logger {
            cell_logger.add(w);
        } else {
            cell.add(w);
        }
    }
    let plain: Vec<f64> = windows
        .iter()
        .filter(|w| !w.logger)
        .map(|w| w.missed_commands)
        .collect();
    let noise = count_ratio(
        plain.iter().cloned().fold(0.0, f64::max),
        plain.iter().cloned().fold(f64::INFINITY, f64::min),
    );
    let timeout = cfg.drive.watchdog_timeout_ns;
    let best = base
        .iter()
        .min_by_key(|s| (s.trips(timeout), s.missed))
        .map(|s| s.setup_name.clone())
        .unwrap_or_default();
    Ok(Realtime {
        window_s,
        best_baseline: best,
        cell_setup: Setup::of_config(&cfg.realtime).name(),
        logger_ratios: LoggerRatios {
            missed_commands: count_ratio(
                cell_logger.rate(cell_logger.missed_commands),
                cell.rate(cell.missed_commands),
            ),
            late_ticks: count_ratio(
                cell_logger.rate(cell_logger.late_ticks),
                cell.rate(cell.late_ticks),
            ),
            controller_overruns: count_ratio(
                cell_logger.rate(cell_logger.controller_overruns),
                cell.rate(cell.controller_overruns),
            ),
            held_ticks: count_ratio(
                cell_logger.rate(cell_logger.held_ticks),
                cell.rate(cell.held_ticks),
            ),
        },
        baselines: base,
        windows,
        cell,
        cell_logger,
        cell_noise: noise,
        stalled_logger: stalled,
        drives_off,
        cell_start_faults: start_faults,
    })
}
