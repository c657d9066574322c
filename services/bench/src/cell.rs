//! The real binaries in a private domain: start, drive with `cellctl`, record
//! with `cell-logger`, tap telemetry, stop and clean up.

use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels::{self, TelemetryBlock};
use cell_shared::config::ClockMode;
use cell_shared::ipc;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub use cell_harness::Cell;

/// HAL on `clock`, controller, supervisor in `domain`, up as the harness
/// means it (`cell_harness::is_up`). A cell that comes up in fault is
/// enabled again and the fault counted in `start_faults`: a figure on a
/// machine whose floor brushes the watchdog still measures. Logs are kept
/// with `CELL_BENCH_KEEP=1`.
pub fn start(bins: &Path, config: &Path, domain: &str, clock: ClockMode) -> Result<Cell> {
    Cell::builder(bins, domain)
        .dir(std::env::temp_dir().join(format!("cell-bench-{domain}")))
        .config(config)
        .clock(clock)
        .keep_logs(std::env::var_os("CELL_BENCH_KEEP").is_some_and(|v| v == "1"))
        .enable_after_start_fault(true)
        .start()
}

/// A config file `dir/name` that takes `base` and sets `tables` (TOML) over
/// it, for a figure's cell that differs from the shipped one in a few keys.
pub fn overlay_config(base: &Path, dir: &Path, name: &str, tables: &str) -> Result<PathBuf> {
    let base = base
        .canonicalize()
        .with_context(|| format!("config {}", base.display()))?;
    std::fs::create_dir_all(dir)?;
    let path = dir.join(name);
    std::fs::write(
        &path,
        format!(
            "base = {:?}

{tables}",
            base.display().to_string()
        ),
    )?;
    Ok(path)
}

/// What the bench does with a cell beyond the harness: jobs, loggers.
pub trait BenchCell {
    /// Runs one job to its summary; returns the summary and the wall time
    /// of the `cellctl run --wait --json` call [s].
    fn run_job(&self, args: &[&str]) -> Result<(Value, f64)>;
    /// Subscribers of the controller's telemetry channel right now.
    fn telemetry_subscribers(&self) -> Option<usize>;
    /// Starts `cell-logger --out <out> <args>` and waits until it has subscribed.
    fn attach_logger(&mut self, out: &Path, args: &[&str]) -> Result<u32>;
    /// Starts a `cell-logger` the caller owns (see `stop_logger`) and waits
    /// until it has subscribed to the telemetry.
    fn launch_logger(&self, out: &Path, args: &[&str], log: &str) -> Result<Child>;
    /// SIGINT the logger (it finishes its file) and returns its summary lines.
    fn detach_logger(&mut self) -> String;
}

impl BenchCell for Cell {
    fn run_job(&self, args: &[&str]) -> Result<(Value, f64)> {
        let mut a = vec!["run", "--wait", "--json"];
        a.extend_from_slice(args);
        let t0 = Instant::now();
        let v = self.json(&a)?;
        let wall = t0.elapsed().as_secs_f64();
        if v.get("duration_s").is_none() {
            bail!("the job did not finish: {v}");
        }
        Ok((v, wall))
    }

    fn telemetry_subscribers(&self) -> Option<usize> {
        let node = crate::raw::node(&self.domain, "bench-probe").ok()?;
        ipc::port_counts(&node, &channels::TELEMETRY).map(|(_, s)| s)
    }

    fn attach_logger(&mut self, out: &Path, args: &[&str]) -> Result<u32> {
        let child = self.launch_logger(out, args, "cell-logger")?;
        let pid = child.id();
        // Let it open the other channels too.
        std::thread::sleep(Duration::from_millis(300));
        self.adopt("cell-logger", child);
        Ok(pid)
    }

    fn launch_logger(&self, out: &Path, args: &[&str], log: &str) -> Result<Child> {
        let before = self.telemetry_subscribers().unwrap_or(0);
        let mut all = vec!["--out", out.to_str().context("logger path")?];
        all.extend_from_slice(args);
        let mut child = self.launch("cell-logger", &all, log)?;
        let t0 = Instant::now();
        while self.telemetry_subscribers().unwrap_or(0) <= before {
            if t0.elapsed() > Duration::from_secs(10) {
                let _ = child.kill();
                let _ = child.wait();
                bail!(
                    "the logger did not subscribe within 10 s: {}",
                    self.log(log)
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(child)
    }

    fn detach_logger(&mut self) -> String {
        self.signal("cell-logger", libc::SIGINT);
        self.log("cell-logger")
    }
}

/// SIGINT a logger from `launch_logger` and reaps it (killed after 10 s).
pub fn stop_logger(child: &mut Child) -> Result<()> {
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let t0 = Instant::now();
    while child.try_wait()?.is_none() {
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            let _ = child.wait();
            bail!("the logger did not finish within 10 s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// One tick of telemetry, the fields the hand-off needs [ns].
#[derive(Debug, Clone, Copy)]
pub struct TickTiming {
    pub tick: u64,
    pub flags: u32,
    pub period_ns: u32,
    pub compute_ns: u32,
    pub lateness_ns: u32,
}

/// A thread that subscribes to the controller's telemetry and keeps the
/// per-tick timing fields; `stop` returns what it saw.
pub struct TelemetryTap {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Result<(Vec<TickTiming>, u64)>>,
}

impl TelemetryTap {
    pub fn start(domain: &str) -> Result<TelemetryTap> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (d, s) = (domain.to_string(), stop.clone());
        let handle = std::thread::Builder::new().name("bench-tap".into()).spawn(
            move || -> Result<(Vec<TickTiming>, u64)> {
                let node = crate::raw::node(&d, "bench-tap")?;
                let sub = ipc::subscriber::<TelemetryBlock>(&node, &channels::TELEMETRY, None)?;
                let _ = ready_tx.send(());
                let mut out = Vec::with_capacity(1 << 18);
                let mut lost = 0u64;
                while !s.load(Ordering::Relaxed) {
                    while let Ok(Some(b)) = sub.receive() {
                        lost += b.lost as u64;
                        for t in &b.samples[..(b.count as usize).min(b.samples.len())] {
                            out.push(TickTiming {
                                tick: t.tick,
                                flags: t.flags,
                                period_ns: t.period_ns,
                                compute_ns: t.compute_ns,
                                lateness_ns: t.lateness_ns,
                            });
                        }
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                Ok((out, lost))
            },
        )?;
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .map_err(|_| anyhow!("the telemetry tap did not start"))?;
        Ok(TelemetryTap { stop, handle })
    }

    pub fn stop(self) -> Result<(Vec<TickTiming>, u64)> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle
            .join()
            .map_err(|_| anyhow!("the telemetry tap panicked"))?
    }
}

/// Per-tick decomposition of the lockstep cycle from consecutive telemetry
/// samples a (tick k) and b (tick k+1), job ticks only [ns]:
/// - `handoff`: controller done sending command k to controller holding
///   feedback k+1 = b.period - a.compute (HAL receipt, HAL turnaround, and
///   both transports; the controller's own work excluded);
/// - `out`: HAL publishing feedback k+1 to the controller holding it (b.lateness);
/// - `back`: `handoff - out`: command k's transport, the HAL's turnaround;
/// - `tick`: the whole lockstep tick, b.period;
/// - `compute`: the controller's receive-to-sent time, a.compute.
#[derive(Debug, Default)]
pub struct Handoff {
    pub handoff: Vec<u64>,
    pub out: Vec<u64>,
    pub back: Vec<u64>,
    pub tick: Vec<u64>,
    pub compute: Vec<u64>,
}

pub fn handoff(samples: &[TickTiming]) -> Handoff {
    let mut h = Handoff::default();
    for w in samples.windows(2) {
        let (a, b) = (w[0], w[1]);
        let job = channels::tm_flags::JOB;
        if b.tick != a.tick + 1 || a.flags & job == 0 || b.flags & job == 0 || b.period_ns == 0 {
            continue;
        }
        let hand = (b.period_ns as u64).saturating_sub(a.compute_ns as u64);
        h.handoff.push(hand);
        h.out.push(b.lateness_ns as u64);
        h.back.push(hand.saturating_sub(b.lateness_ns as u64));
        h.tick.push(b.period_ns as u64);
        h.compute.push(a.compute_ns as u64);
    }
    h
}

/// CPU seconds of each child so far.
pub fn cpu_of(pids: &[(String, u32)]) -> Vec<(String, f64)> {
    pids.iter()
        .map(|(n, p)| (n.clone(), crate::sys::proc_cpu_s(*p).unwrap_or(f64::NAN)))
        .collect()
}

/// Share of one core per process between two `cpu_of` snapshots, to 0.001.
pub fn cpu_share(a: &[(String, f64)], b: &[(String, f64)], wall_s: f64) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    for (n, c1) in b {
        if let Some((_, c0)) = a.iter().find(|(x, _)| x == n) {
            let s = (c1 - c0) / wall_s;
            if s.is_finite() {
                m.insert(n.clone(), (s * 1000.0).round() / 1000.0);
            }
        }
    }
    m
}
