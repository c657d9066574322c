//! The real binaries in a private domain: start, drive with `cellctl`, record
//! with `cell-logger`, tap telemetry, stop and clean up.

use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels::{self, TelemetryBlock};
use cell_shared::ipc;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub struct Cell {
    pub domain: String,
    pub dir: PathBuf,
    pub config: PathBuf,
    bins: PathBuf,
    children: Vec<(String, Child)>,
    /// Faults the cell came up with (re-enabled by `start`).
    pub start_faults: Vec<String>,
    /// Keep `dir` (logs, recordings) after stopping: set when start-up failed,
    /// or by `CELL_BENCH_KEEP=1`.
    keep: bool,
}

impl Cell {
    /// HAL (`clock`: `--lockstep` or `--realtime`), controller, supervisor; waits
    /// until the drives are on and ticks advance.
    pub fn start(bins: &Path, config: &Path, domain: &str, clock: &str) -> Result<Cell> {
        let dir = std::env::temp_dir().join(format!("cell-bench-{domain}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        cell_shared::ipc::remove_domain(domain);
        let mut cell = Cell {
            domain: domain.into(),
            dir,
            config: config.canonicalize().context("config file")?,
            bins: bins.to_path_buf(),
            children: Vec::new(),
            start_faults: Vec::new(),
            keep: std::env::var_os("CELL_BENCH_KEEP").is_some_and(|v| v == "1"),
        };
        cell.spawn("cell-hal", &[clock])?;
        cell.spawn("cell-controller", &[])?;
        cell.spawn("cell-supervisor", &[])?;
        cell.wait_up(Duration::from_secs(30))?;
        Ok(cell)
    }

    pub fn spawn(&mut self, name: &str, args: &[&str]) -> Result<u32> {
        let child = self.launch(name, args, name)?;
        let pid = child.id();
        self.children.push((name.into(), child));
        Ok(pid)
    }

    /// Starts `name` in the cell's domain, output to `<log>.log`; not one of
    /// the cell's children, so the caller stops it.
    fn launch(&self, name: &str, args: &[&str], log: &str) -> Result<Child> {
        let log = File::create(self.dir.join(format!("{log}.log")))?;
        let mut cmd = Command::new(self.bins.join(name));
        if name != "cell-logger" {
            cmd.arg("--config").arg(&self.config);
        }
        cmd.args(args)
            .env("CELL_DOMAIN", &self.domain)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {}", self.bins.join(name).display()))
    }

    pub fn pid(&self, name: &str) -> Option<u32> {
        self.children
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, c)| c.id())
    }

    pub fn pids(&self) -> Vec<(String, u32)> {
        self.children
            .iter()
            .map(|(n, c)| (n.clone(), c.id()))
            .collect()
    }

    /// Sends `sig` to a child; SIGTERM/SIGINT also reap it (up to 10 s).
    pub fn signal(&mut self, name: &str, sig: i32) {
        for (n, c) in &mut self.children {
            if n == name {
                // SAFETY: signalling our own child.
                unsafe { libc::kill(c.id() as i32, sig) };
                if sig == libc::SIGTERM || sig == libc::SIGINT {
                    let t0 = Instant::now();
                    while c.try_wait().ok().flatten().is_none()
                        && t0.elapsed() < Duration::from_secs(10)
                    {
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
        }
        if sig == libc::SIGTERM || sig == libc::SIGINT {
            self.children.retain(|(n, _)| n != name);
        }
    }

    /// Reaps a child that was killed from outside and forgets it.
    pub fn forget(&mut self, name: &str) {
        for (n, c) in &mut self.children {
            if n == name {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
        self.children.retain(|(n, _)| n != name);
    }

    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }

    pub fn cellctl(&self, args: &[&str]) -> Result<Output> {
        Command::new(self.bins.join("cellctl"))
            .args(args)
            .env("CELL_DOMAIN", &self.domain)
            .stdin(Stdio::null())
            .output()
            .context("running cellctl")
    }

    pub fn json(&self, args: &[&str]) -> Result<Value> {
        let out = self.cellctl(args)?;
        let v: Result<Value, _> = serde_json::from_slice(&out.stdout);
        match (out.status.success(), v) {
            (true, Ok(v)) => Ok(v),
            (ok, v) => bail!(
                "cellctl {} {}: {}{}",
                args.join(" "),
                if ok { "printed no JSON" } else { "failed" },
                String::from_utf8_lossy(&out.stderr).trim(),
                v.map(|v| format!(" {v}")).unwrap_or_default()
            ),
        }
    }

    pub fn status(&self) -> Result<Value> {
        self.json(&["status", "--json"])
    }

    /// Waits for drives on, controller up and ticks advancing. A cell that
    /// comes up in fault is re-enabled (at most every 2 s) and counted in
    /// `start_faults`, with the reason.
    fn wait_up(&mut self, timeout: Duration) -> Result<()> {
        let t0 = Instant::now();
        let mut last_enable = Instant::now() - Duration::from_secs(10);
        loop {
            if let Ok(v) = self.status() {
                if v["hal"]["drives_enabled"] == true
                    && v["processes"]["controller"] == true
                    && v["tick"].as_u64() > Some(0)
                {
                    return Ok(());
                }
                if v["state"] == "fault" && last_enable.elapsed() > Duration::from_secs(2) {
                    self.start_faults
                        .push(v["reason"].as_str().unwrap_or("").to_string());
                    let _ = self.cellctl(&["enable"]);
                    last_enable = Instant::now();
                }
            }
            if t0.elapsed() > timeout {
                self.keep = true;
                bail!(
                    "cell in domain {} did not come up within {timeout:?}; logs in {}",
                    self.domain,
                    self.dir.display()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Runs one job to its summary; returns the summary and the wall time of
    /// the `cellctl run --wait --json` call [s].
    pub fn run_job(&self, args: &[&str]) -> Result<(Value, f64)> {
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

    /// Subscribers of the controller's telemetry channel right now.
    pub fn telemetry_subscribers(&self) -> Option<usize> {
        let node = crate::raw::node(&self.domain, "bench-probe").ok()?;
        ipc::port_counts(&node, &channels::TELEMETRY).map(|(_, s)| s)
    }

    /// Starts `cell-logger --out <out> <args>` and waits until it has subscribed.
    pub fn attach_logger(&mut self, out: &Path, args: &[&str]) -> Result<u32> {
        let child = self.launch_logger(out, args, "cell-logger")?;
        // Let it open the other channels too.
        std::thread::sleep(Duration::from_millis(300));
        let pid = child.id();
        self.children.push(("cell-logger".into(), child));
        Ok(pid)
    }

    /// Starts a `cell-logger` the caller owns (see `stop_logger`) and waits
    /// until it has subscribed to the telemetry.
    pub fn launch_logger(&self, out: &Path, args: &[&str], log: &str) -> Result<Child> {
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

    /// SIGINT the logger (it finishes its file) and returns its summary lines.
    pub fn detach_logger(&mut self) -> String {
        self.signal("cell-logger", libc::SIGINT);
        self.log("cell-logger")
    }

    pub fn stop(&mut self) {
        // Supervisor first, so it does not report the others' exit as a fault.
        for name in [
            "cell-logger",
            "cell-supervisor",
            "cell-controller",
            "cell-hal",
        ] {
            for (n, c) in &mut self.children {
                if n == name {
                    // SAFETY: signalling our own children.
                    unsafe { libc::kill(c.id() as i32, libc::SIGCONT) };
                    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
                }
            }
        }
        let t0 = Instant::now();
        for (_, c) in &mut self.children {
            while c.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        self.children.clear();
        cell_shared::ipc::remove_domain(&self.domain);
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

impl Drop for Cell {
    fn drop(&mut self) {
        self.stop();
    }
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
