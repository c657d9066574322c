//! A private cell: the real binaries (`cell-hal`, `cell-controller`,
//! `cell-supervisor`, and whatever else a caller spawns) in an iceoryx2
//! domain of their own, driven with the real `cellctl`. The end-to-end
//! tests, the bench and the lab's ablation all start their cells here, so
//! "up" means one thing (`is_up`, what `scripts/up.sh` waits for too) and
//! the status is read typed (`CellStatus`).
//!
//! Cells that spin are serialised across processes with a file lock
//! (`lock`): two spinning cells on two cores make each other's timing
//! meaningless.

use anyhow::{bail, Context, Result};
use cell_shared::config::{ClockMode, Law};
use cell_shared::process::Process;
use cell_shared::rpc::{CellState, CellStatus};
use serde_json::Value;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// How long `start` waits for a cell to be up.
const UP_WITHIN: Duration = Duration::from_secs(30);

/// The loop processes of a cell, in start order.
const LOOPS: [Process; 3] = [Process::Hal, Process::Controller, Process::Supervisor];

/// Up: the supervisor answers and has heard from both loops, the HAL
/// ticks, the cell is not in fault and the drives are on. `scripts/up.sh`
/// waits for the same, and for the tick to advance, as `Cell::wait_up` does.
pub fn is_up(s: &CellStatus) -> bool {
    s.processes.hal
        && s.processes.controller
        && s.processes.supervisor
        && s.tick > 0
        && s.state != CellState::Fault
        && s.hal.drives_enabled
}

/// Holds the machine-wide lock for cells that spin (tests and bench alike).
pub struct CellLock(#[allow(dead_code)] File);

/// Takes the machine-wide cell lock, waiting for its holder to let go.
pub fn lock() -> std::io::Result<CellLock> {
    let f = File::create(std::env::temp_dir().join("microfactory-cell-tests.lock"))?;
    // SAFETY: flock on a valid descriptor; blocks until the holder releases it.
    unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX) };
    Ok(CellLock(f))
}

/// How a cell is to be started (`Cell::builder`).
#[derive(Debug, Clone)]
pub struct Builder {
    bins: PathBuf,
    domain: String,
    dir: PathBuf,
    config: Option<PathBuf>,
    clock: ClockMode,
    law: Law,
    keep: bool,
    enable_after_start_fault: bool,
    prepared: bool,
}

impl Builder {
    /// Its logs and files go to `dir` (made anew; default
    /// `$TMPDIR/cell-<domain>`).
    pub fn dir(mut self, dir: PathBuf) -> Self {
        self.dir = dir;
        self
    }

    /// The config file every process gets with `--config`.
    pub fn config(mut self, path: &Path) -> Self {
        self.config = Some(path.to_path_buf());
        self
    }

    pub fn clock(mut self, clock: ClockMode) -> Self {
        self.clock = clock;
        self
    }

    /// The law the controller starts with.
    pub fn law(mut self, law: Law) -> Self {
        self.law = law;
        self
    }

    /// Keep the directory (logs, recordings) after the cell stops.
    pub fn keep_logs(mut self, keep: bool) -> Self {
        self.keep = keep;
        self
    }

    /// A cell that comes up in fault is enabled again (at most every 2 s)
    /// while `wait_up` waits, each fault's reason kept in `start_faults`:
    /// for figures on a machine whose floor brushes the watchdog. Without
    /// it, a start in fault is an error.
    pub fn enable_after_start_fault(mut self, yes: bool) -> Self {
        self.enable_after_start_fault = yes;
        self
    }

    /// Starts the HAL, the controller and the supervisor and waits until
    /// the cell is up (`is_up`).
    pub fn start(mut self) -> Result<Cell> {
        if !self.prepared {
            self.prepare()?;
        }
        let mut cell = self.spawn_loops()?;
        if let Err(e) = cell.wait_up(UP_WITHIN) {
            cell.keep = true;
            return Err(e);
        }
        Ok(cell)
    }

    /// The domain cleared and the directory made anew, empty; files the cell
    /// needs (an edited config) are written to it after this and before
    /// `start`. Returns the directory.
    pub fn prepare(&mut self) -> Result<&Path> {
        let _ = std::fs::remove_dir_all(&self.dir);
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("making {}", self.dir.display()))?;
        cell_shared::ipc::remove_domain(&self.domain);
        self.prepared = true;
        Ok(&self.dir)
    }

    fn spawn_loops(&self) -> Result<Cell> {
        let config = self
            .config
            .clone()
            .context("a private cell needs a config file (Builder::config)")?;
        let mut cell = Cell {
            domain: self.domain.clone(),
            dir: self.dir.clone(),
            config: config
                .canonicalize()
                .with_context(|| format!("config file {}", config.display()))?,
            bins: self.bins.clone(),
            children: Vec::new(),
            start_faults: Vec::new(),
            keep: self.keep,
            enable_after_start_fault: self.enable_after_start_fault,
        };
        let clock = format!("--{}", self.clock.name());
        cell.spawn(Process::Hal.name(), &[&clock])?;
        cell.spawn(
            Process::Controller.name(),
            &["--controller", self.law.name()],
        )?;
        cell.spawn(Process::Supervisor.name(), &[])?;
        Ok(cell)
    }
}

/// A running private cell; stopped, its domain cleared and (unless kept)
/// its directory removed when dropped.
pub struct Cell {
    pub domain: String,
    pub dir: PathBuf,
    pub config: PathBuf,
    bins: PathBuf,
    children: Vec<(String, Child)>,
    /// Faults the cell came up with and was enabled again after.
    pub start_faults: Vec<String>,
    keep: bool,
    enable_after_start_fault: bool,
}

impl Cell {
    /// A cell of the binaries in `bins`, in iceoryx2 domain `domain`, on the
    /// lockstep clock with IJC unless told otherwise.
    pub fn builder(bins: &Path, domain: &str) -> Builder {
        Builder {
            bins: bins.to_path_buf(),
            domain: domain.to_string(),
            dir: std::env::temp_dir().join(format!("cell-{domain}")),
            config: None,
            clock: ClockMode::Lockstep,
            law: Law::Ijc,
            keep: false,
            enable_after_start_fault: false,
            prepared: false,
        }
    }

    /// Starts `name` (a binary of the cell) in the cell's domain with the
    /// cell's config, its output in `<dir>/<name>.log`.
    pub fn spawn(&mut self, name: &str, args: &[&str]) -> Result<u32> {
        let child = self.launch(name, args, name)?;
        let pid = child.id();
        self.children.push((name.into(), child));
        Ok(pid)
    }

    /// Makes a child started with `launch` one of the cell's, stopped with it.
    pub fn adopt(&mut self, name: &str, child: Child) {
        self.children.push((name.into(), child));
    }

    /// Starts `name` like `spawn`, output to `<dir>/<log>.log`, as a child
    /// the caller owns and stops.
    pub fn launch(&self, name: &str, args: &[&str], log: &str) -> Result<Child> {
        let log = File::create(self.dir.join(format!("{log}.log")))?;
        self.command(name)
            .arg("--config")
            .arg(&self.config)
            .args(args)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {}", self.bins.join(name).display()))
    }

    /// A command for one of the cell's binaries, in the cell's domain.
    pub fn command(&self, name: &str) -> Command {
        let mut c = Command::new(self.bins.join(name));
        c.env("CELL_DOMAIN", &self.domain);
        c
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

    /// Sends `sig` to a child. After SIGTERM, SIGINT or SIGKILL the child is
    /// reaped (killed after 10 s) and forgotten.
    pub fn signal(&mut self, name: &str, sig: i32) {
        let ends = [libc::SIGTERM, libc::SIGINT, libc::SIGKILL].contains(&sig);
        for (n, c) in &mut self.children {
            if n == name {
                // SAFETY: signalling our own child.
                unsafe { libc::kill(c.id() as i32, sig) };
                if ends {
                    reap(c, Duration::from_secs(10));
                }
            }
        }
        if ends {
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

    /// What `name` wrote to its log.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }

    /// The three loop processes' logs, headed by their names.
    pub fn logs(&self) -> String {
        LOOPS
            .iter()
            .map(|p| format!("--- {} ---\n{}", p.name(), self.log(p.name())))
            .collect::<Vec<_>>()
            .join("\n")
    }

    pub fn cellctl(&self, args: &[&str]) -> Result<Output> {
        self.command(Process::Cellctl.name())
            .args(args)
            .stdin(Stdio::null())
            .output()
            .context("running cellctl")
    }

    /// `cellctl <args>`, which must succeed and print JSON.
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

    /// `cellctl status --json`, typed.
    pub fn status(&self) -> Result<CellStatus> {
        let v = self.json(&["status", "--json"])?;
        serde_json::from_value(v).context("cellctl status --json is not a CellStatus")
    }

    /// Polls the status until `ok`; an error after `timeout` names `what`,
    /// the last status and the logs' place.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&CellStatus) -> bool,
    ) -> Result<CellStatus> {
        self.poll(what, timeout, Self::status, ok).map(|(s, _)| s)
    }

    /// Reads with `read` every 20 ms until `ok` holds for what it read, and
    /// says how long that took. A read that fails is tried again; an error
    /// after `timeout` names `what`, the last value read (or why it could
    /// not be read) and the logs' place.
    pub fn poll<T: std::fmt::Debug>(
        &self,
        what: &str,
        timeout: Duration,
        read: impl Fn(&Self) -> Result<T>,
        ok: impl Fn(&T) -> bool,
    ) -> Result<(T, Duration)> {
        let t0 = Instant::now();
        loop {
            let last = match read(self) {
                Ok(v) if ok(&v) => return Ok((v, t0.elapsed())),
                last => last,
            };
            if t0.elapsed() > timeout {
                bail!(
                    "{what} did not happen within {timeout:?} in the cell of domain {}; last status {}; logs in {}",
                    self.domain,
                    match last {
                        Ok(v) => format!("{v:?}"),
                        Err(e) => format!("unreadable: {e:#}"),
                    },
                    self.dir.display()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits until the cell is up (`is_up`) in two statuses with the tick
    /// advancing between them. A loop process that exits fails at once; a
    /// cell in fault fails, or is enabled again where the builder said so.
    pub fn wait_up(&mut self, limit: Duration) -> Result<()> {
        let t0 = Instant::now();
        let mut last_enable: Option<Instant> = None;
        let mut up_at: Option<u64> = None;
        loop {
            self.check_loops_alive()?;
            if let Ok(s) = self.status() {
                if is_up(&s) {
                    match up_at {
                        Some(tick) if s.tick > tick => return Ok(()),
                        Some(_) => {}
                        None => up_at = Some(s.tick),
                    }
                } else if s.state == CellState::Fault {
                    if !self.enable_after_start_fault {
                        bail!(
                            "the cell in domain {} came up in fault: {}; logs in {}",
                            self.domain,
                            s.reason,
                            self.dir.display()
                        );
                    }
                    if last_enable.is_none_or(|t| t.elapsed() > Duration::from_secs(2)) {
                        self.start_faults.push(s.reason.clone());
                        let _ = self.cellctl(&["enable"]);
                        last_enable = Some(Instant::now());
                    }
                }
            }
            if t0.elapsed() > limit {
                bail!(
                    "the cell in domain {} did not come up within {limit:?}; logs in {}:\n{}",
                    self.domain,
                    self.dir.display(),
                    self.logs()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn check_loops_alive(&mut self) -> Result<()> {
        for (name, c) in &mut self.children {
            if !LOOPS.iter().any(|p| p.name() == name) {
                continue;
            }
            if let Some(status) = c.try_wait()? {
                let log = std::fs::read_to_string(self.dir.join(format!("{name}.log")))
                    .unwrap_or_default();
                bail!(
                    "{name} of the cell in domain {} exited at start ({status}); its log says:\n{log}",
                    self.domain
                );
            }
        }
        Ok(())
    }

    /// Stops every child (the supervisor before the loops, so it reports
    /// no fault), clears the domain, removes the directory unless kept.
    pub fn stop(&mut self) {
        // Readers first, then the loops in the reverse of their start order.
        let order = |n: &str| {
            LOOPS
                .iter()
                .position(|p| p.name() == n)
                .map_or(0, |i| LOOPS.len() - i)
        };
        self.children.sort_by_key(|(n, _)| order(n));
        for (_, c) in &mut self.children {
            // SAFETY: signalling our own children; a stopped one must wake to exit.
            unsafe { libc::kill(c.id() as i32, libc::SIGCONT) };
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        let t0 = Instant::now();
        for (_, c) in &mut self.children {
            reap(c, Duration::from_secs(5).saturating_sub(t0.elapsed()));
        }
        self.children.clear();
        cell_shared::ipc::remove_domain(&self.domain);
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    /// Keep the directory after the cell stops (a test or figure failed).
    pub fn keep(&mut self) {
        self.keep = true;
    }
}

impl Drop for Cell {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Waits up to `limit` for a signalled child to exit, then kills it.
fn reap(c: &mut Child, limit: Duration) {
    let t0 = Instant::now();
    while c.try_wait().ok().flatten().is_none() && t0.elapsed() < limit {
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = c.kill();
    let _ = c.wait();
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::rpc::{LoopInfo, Processes};

    fn status() -> CellStatus {
        let v = serde_json::json!({
            "state": "idle", "reason": "", "clock": "lockstep", "controller": "ijc",
            "tick": 5, "domain": "d",
            "processes": {"hal": true, "controller": true, "supervisor": true},
            "hal": {
                "alive": true, "drives_enabled": true, "fault": 0, "fault_text": "",
                "late_commands": 0, "missed_commands": 0, "rejected_commands": 0,
                "clamped_commands": 0, "late_ticks": 0, "fault_tick": 0,
                "last_command_tick": 4, "current_a": [0.0, 0.0, 0.0],
                "i2t_fraction": [0.0, 0.0, 0.0], "slips": 0, "slipped_ticks": 0,
                "held_ticks": 0, "longest_miss_run_ticks": 0, "watchdog_timeout_ns": 5000000,
                "miss_runs": [0, 0, 0, 0, 0, 0], "lateness_hist": [0, 0, 0, 0, 0, 0, 0, 0, 0],
                "watchdog_trip_wall_ns": 0,
                "last_command_wall_ns": 0, "heap_allocations": 0, "pooled_allocations": 0
            },
            "loop": serde_json::to_value(LoopInfo::default()).unwrap(),
            "loop_last_s": serde_json::to_value(LoopInfo::default()).unwrap(),
            "hal_loop": serde_json::to_value(LoopInfo::default()).unwrap(),
            "job_id": 0, "platform_m": [0.0, 0.0, 0.0], "reference_rejected": 0,
            "requests_rejected": 0, "telemetry_lost": 0, "loop_allocations": 0,
            "transport_allocations": 0, "pooled_allocations": 0, "loop_sched": ""
        });
        serde_json::from_value(v).unwrap()
    }

    #[test]
    fn up_needs_every_process_ticks_drives_and_no_fault() {
        assert!(is_up(&status()));
        let mut s = status();
        s.processes = Processes {
            controller: false,
            ..s.processes
        };
        assert!(!is_up(&s));
        let mut s = status();
        s.hal.drives_enabled = false;
        assert!(!is_up(&s));
        let mut s = status();
        s.state = CellState::Fault;
        assert!(!is_up(&s));
        let mut s = status();
        s.tick = 0;
        assert!(!is_up(&s));
    }
}
