//! Harness for end-to-end tests: start the real binaries in their own iceoryx2
//! domain, in lockstep, talk to them with the real `cellctl`.
//!
//! Cells are serialised across test processes with a file lock: two spinning
//! cells on two cores would make each other's timing meaningless.

use cell_shared::config::{ClockMode, Law};
use cell_shared::rpc::{CellState, CellStatus, JobSummary};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repository")
        .to_path_buf()
}

/// The release binaries, built once per test process (a no-op when up to date).
pub fn bin_dir() -> PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            if let Some(d) = std::env::var_os("CELL_BIN_DIR") {
                return PathBuf::from(d);
            }
            let status = Command::new(env!("CARGO"))
                .args(["build", "--release", "--quiet", "--bins"])
                .current_dir(repo())
                .status()
                .expect("cargo runs");
            assert!(status.success(), "building the release binaries failed");
            repo().join("target/release")
        })
        .clone()
}

pub use cell_harness::CellLock;

/// Takes the machine-wide lock for cells under test (`cell_harness::lock`).
pub fn lock() -> CellLock {
    cell_harness::lock().expect("the machine-wide cell lock")
}

/// A child process that is killed if it still runs when dropped: a test that
/// fails must not leave a logger or viewer behind.
pub struct Reaped(Option<Child>);

impl Reaped {
    pub fn new(child: Child) -> Reaped {
        Reaped(Some(child))
    }

    /// The child, no longer killed on drop.
    pub fn into_inner(mut self) -> Child {
        self.0.take().expect("taken only here")
    }
}

impl std::ops::Deref for Reaped {
    type Target = Child;
    fn deref(&self) -> &Child {
        self.0.as_ref().expect("taken only by into_inner")
    }
}

impl std::ops::DerefMut for Reaped {
    fn deref_mut(&mut self) -> &mut Child {
        self.0.as_mut().expect("taken only by into_inner")
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            if c.try_wait().ok().flatten().is_none() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

/// A private cell under test (`cell_harness::Cell`, which it derefs to for
/// `domain`, `dir`, `config`, `pid`, `log` and `logs`), with helpers that
/// panic with the logs instead of returning errors.
pub struct Cell {
    inner: cell_harness::Cell,
    /// `None` for a cell started beside another, whose lock covers both.
    _lock: Option<CellLock>,
}

impl std::ops::Deref for Cell {
    type Target = cell_harness::Cell;
    fn deref(&self) -> &cell_harness::Cell {
        &self.inner
    }
}

impl std::ops::DerefMut for Cell {
    fn deref_mut(&mut self) -> &mut cell_harness::Cell {
        &mut self.inner
    }
}

#[derive(Clone, Debug)]
pub struct Options {
    pub clock: &'static str,
    pub controller: &'static str,
    /// Replacements applied to config/cell.toml, as (from, to).
    pub config_edits: Vec<(String, String)>,
    /// The shipped plant the cell runs: "cell" (ideal) or "robot" (with
    /// its imperfections, over the edited cell.toml as its base).
    pub plant: &'static str,
}

impl Options {
    /// The default cell on the realtime clock.
    pub fn realtime() -> Options {
        Options {
            clock: "--realtime",
            ..Options::default()
        }
    }
}

impl Default for Options {
    fn default() -> Self {
        Options {
            clock: "--lockstep",
            controller: "ijc",
            config_edits: Vec::new(),
            plant: "cell",
        }
    }
}

impl Cell {
    pub fn start(name: &str) -> Cell {
        Self::start_with(name, Options::default())
    }

    pub fn start_with(name: &str, opts: Options) -> Cell {
        Self::start_locked(name, opts, Some(lock()))
    }

    /// A cell under a lock the test took itself, to start a load (`Busy`)
    /// or measure the machine before the cell and not beside another test's.
    pub fn start_holding(lock: CellLock, name: &str, opts: Options) -> Cell {
        Self::start_locked(name, opts, Some(lock))
    }

    /// A second cell beside `first`, for a test that needs two at once: the
    /// first's lock covers both.
    pub fn start_beside(_first: &Cell, name: &str, opts: Options) -> Cell {
        Self::start_locked(name, opts, None)
    }

    /// Up as `cell_harness::is_up` says. A realtime cell that comes up in
    /// fault (a machine loaded beyond what the watchdog rides through) is
    /// enabled again, as the bench does; a lockstep one fails the test.
    fn start_locked(name: &str, opts: Options, lock: Option<CellLock>) -> Cell {
        let domain = format!("t{}{}", std::process::id() % 100_000, name)
            .chars()
            .take(32)
            .collect::<String>();
        let clock: ClockMode = opts
            .clock
            .trim_start_matches("--")
            .parse()
            .expect("a clock");
        let law: Law = opts.controller.parse().expect("a law");
        let mut builder = cell_harness::Cell::builder(&bin_dir(), &domain)
            .dir(std::env::temp_dir().join(format!("cell-test-{domain}")))
            .clock(clock)
            .law(law)
            .enable_after_start_fault(clock == ClockMode::Realtime);
        let dir = builder
            .prepare()
            .expect("the test's directory")
            .to_path_buf();
        let mut text = std::fs::read_to_string(repo().join("config/cell.toml")).expect("config");
        for (from, to) in &opts.config_edits {
            assert!(text.contains(from.as_str()), "config has no '{from}'");
            text = text.replace(from.as_str(), to);
        }
        std::fs::write(dir.join("cell.toml"), text).expect("write config");
        let config = dir.join(format!("{}.toml", opts.plant));
        if opts.plant != "cell" {
            let file = repo().join(format!("config/{}.toml", opts.plant));
            std::fs::copy(&file, &config).expect("copy the plant's config");
        }
        let inner = builder
            .config(&config)
            .start()
            .unwrap_or_else(|e| panic!("{e:#}"));
        Cell { inner, _lock: lock }
    }

    pub fn spawn(&mut self, name: &str, args: &[&str]) {
        self.inner
            .spawn(name, args)
            .unwrap_or_else(|e| panic!("cannot start {name}: {e:#}"));
    }

    /// The pid of one of the cell's processes, while it runs.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.inner.pid(name)
    }

    /// Sends a signal to one process (SIGKILL for crash tests); after
    /// SIGKILL, SIGTERM or SIGINT it is reaped and forgotten.
    pub fn kill(&mut self, name: &str, signal: i32) {
        self.inner.signal(name, signal);
    }

    /// Starts `cell-logger --out <out> <args>` in this cell's domain and
    /// returns once it says every channel is attached, so that all published
    /// from then on is in the file. The caller owns the child.
    pub fn logger(&self, out: &Path, args: &[&str]) -> Reaped {
        let mut child = Command::new(bin_dir().join("cell-logger"))
            .arg("--out")
            .arg(out)
            .arg("--config")
            .arg(&self.config)
            .args(args)
            .env("CELL_DOMAIN", &self.domain)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("cell-logger starts");
        let rx = stderr_lines(&mut child);
        let mut seen = Vec::new();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20) {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(line) if line.starts_with("cell-logger: all channels attached") => {
                    // Later lines are read and dropped.
                    return Reaped::new(child);
                }
                Ok(line) => seen.push(line),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(_) => break,
            }
        }
        let _ = child.kill();
        let _ = child.wait();
        panic!(
            "cell-logger did not attach every channel within 20 s:\n{}",
            seen.join("\n")
        );
    }

    pub fn cellctl(&self, args: &[&str]) -> Output {
        self.inner.cellctl(args).expect("cellctl runs")
    }

    /// Runs cellctl and asserts it succeeded, with its stderr and the logs.
    fn succeeded(&self, args: &[&str]) -> Output {
        let out = self.cellctl(args);
        assert!(
            out.status.success(),
            "cellctl {args:?} failed: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            self.logs()
        );
        out
    }

    /// Runs cellctl, asserts success, parses its stdout as JSON.
    pub fn json(&self, args: &[&str]) -> serde_json::Value {
        let out = self.succeeded(args);
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
            panic!(
                "cellctl {args:?}: not JSON ({e}): {}",
                String::from_utf8_lossy(&out.stdout)
            )
        })
    }

    /// `cellctl status --json`, typed and by key (`Status`).
    pub fn status(&self) -> Status {
        let v = self.json(&["status", "--json"]);
        Status::from_json(v.clone())
            .unwrap_or_else(|e| panic!("cellctl status --json is not a CellStatus ({e}): {v}"))
    }

    /// `cellctl <args>` that prints a job summary (`run --wait --json`,
    /// `job --wait --json`), typed and by key (`Job`).
    pub fn job(&self, args: &[&str]) -> Job {
        let out = self.succeeded(args);
        serde_json::from_slice(&out.stdout)
            .and_then(Job::from_json)
            .unwrap_or_else(|e| {
                panic!(
                    "cellctl {args:?}: not a job summary ({e}): {}",
                    String::from_utf8_lossy(&out.stdout)
                )
            })
    }

    /// Polls `cellctl status --json` until `ok`, or panics after `timeout`
    /// with the last status and the logs.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&Status) -> bool,
    ) -> Status {
        self.wait_timed(what, timeout, ok).0
    }

    /// `wait_until`, and how long it took.
    pub fn wait_timed(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&Status) -> bool,
    ) -> (Status, Duration) {
        let read = |c: &cell_harness::Cell| -> anyhow::Result<Status> {
            let v = c.json(&["status", "--json"])?;
            Ok(Status::from_json(v)?)
        };
        self.inner
            .poll(what, timeout, read, ok)
            .unwrap_or_else(|e| panic!("{e:#}:\n{}", self.logs()))
    }

    /// Runs `cell-rogue <args>` (tests/rogue.rs) in this cell's domain,
    /// asserts it succeeded, and returns what it printed.
    pub fn rogue(&self, args: &[&str]) -> String {
        let out = Command::new(bin_dir().join("cell-rogue"))
            .args(args)
            .env("CELL_DOMAIN", &self.domain)
            .env("RUST_BACKTRACE", "0")
            .output()
            .expect("cell-rogue runs");
        assert!(
            out.status.success(),
            "rogue {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// `cellctl --remote ENDPOINT --cell <this cell> <args>`, from outside the
    /// cell's domain.
    pub fn remote(&self, endpoint: &str, args: &[&str]) -> Output {
        Command::new(bin_dir().join("cellctl"))
            .args(["--remote", endpoint, "--cell", &self.domain])
            .args(args)
            .env_remove("CELL_DOMAIN")
            .stdin(Stdio::null())
            .output()
            .expect("cellctl runs")
    }

    /// Starts this cell's `cell-bridge` (its config's `[bridge]`) and waits
    /// until it answers at `endpoint`.
    pub fn bridge(&mut self, endpoint: &str) {
        self.spawn("cell-bridge", &[]);
        let t0 = Instant::now();
        loop {
            let out = self.remote(endpoint, &["status", "--json"]);
            if out.status.success() {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "cell-bridge did not answer at {endpoint}: {}\n{}",
                String::from_utf8_lossy(&out.stderr),
                self.log("cell-bridge")
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A JSON reply of `cellctl ... --json` as the tests read it: typed (it
/// derefs to `T`: `s.hal.drives_enabled`, `job.underruns`), and by key for
/// the JSON as a client sees it (`s["clock"]`, `job["wall_s"]`); printed as that
/// JSON, in `{}` and `{:?}` alike.
#[derive(Clone)]
pub struct Reply<T> {
    typed: T,
    json: serde_json::Value,
}

/// `cellctl status --json`.
pub type Status = Reply<CellStatus>;

/// The summary `cellctl run --wait --json` and `cellctl job --wait --json`
/// print.
pub type Job = Reply<JobSummary>;

/// A type a `Reply` is read as. Spelled out per type because this crate
/// does not depend on serde itself, so cannot name `DeserializeOwned`.
pub trait Typed: Sized {
    fn from_value(json: serde_json::Value) -> Result<Self, serde_json::Error>;
}

impl Typed for CellStatus {
    fn from_value(json: serde_json::Value) -> Result<Self, serde_json::Error> {
        serde_json::from_value(json)
    }
}

impl Typed for JobSummary {
    fn from_value(json: serde_json::Value) -> Result<Self, serde_json::Error> {
        serde_json::from_value(json)
    }
}

impl<T: Typed> Reply<T> {
    pub fn from_json(json: serde_json::Value) -> Result<Reply<T>, serde_json::Error> {
        Ok(Reply {
            typed: T::from_value(json.clone())?,
            json,
        })
    }
}

impl<T> Reply<T> {
    pub fn json(&self) -> &serde_json::Value {
        &self.json
    }
}

impl Reply<CellStatus> {
    /// Drives on, both loops heard from, no fault latched, not in fault.
    pub fn healthy(&self) -> bool {
        self.hal.drives_enabled
            && self.processes.controller
            && self.hal.fault == 0
            && self.state != CellState::Fault
    }
}

impl<T> std::ops::Deref for Reply<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.typed
    }
}

impl<T> std::ops::Index<&str> for Reply<T> {
    type Output = serde_json::Value;
    fn index(&self, key: &str) -> &serde_json::Value {
        &self.json[key]
    }
}

impl<T> std::fmt::Display for Reply<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Display::fmt(&self.json, f)
    }
}

impl<T> std::fmt::Debug for Reply<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Display::fmt(&self.json, f)
    }
}

/// What of a job summary must not depend on the machine: everything but
/// the job id and the wall-clock figures.
pub fn physics(job: &Job) -> serde_json::Value {
    let mut v = job.json().clone();
    let o = v.as_object_mut().expect("a summary is an object");
    for key in ["job_id", "wall_s", "speed_x"] {
        o.remove(key);
    }
    v
}

/// The lines a child writes on its piped stderr, as they come. The pipe is
/// read to the end, so the child never blocks on it.
pub fn stderr_lines(child: &mut Child) -> std::sync::mpsc::Receiver<String> {
    let stderr = child.stderr.take().expect("stderr piped");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    rx
}

/// A loopback port nobody listens on now (the kernel's choice).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// Config edits for a bridge on `tcp/127.0.0.1:port` (loopback TCP
/// accepted), joining `connect`.
pub fn bridge_edits(port: u16, connect: Option<u16>, allow_control: bool) -> Vec<(String, String)> {
    let mut v = vec![
        (
            r#"listen = ["local"]"#.to_string(),
            format!(r#"listen = ["tcp/127.0.0.1:{port}"]"#),
        ),
        (
            "loopback_tcp = false".to_string(),
            "loopback_tcp = true".to_string(),
        ),
    ];
    if let Some(c) = connect {
        v.push((
            "connect = []".to_string(),
            format!(r#"connect = ["tcp/127.0.0.1:{c}"]"#),
        ));
    }
    if allow_control {
        v.push((
            "allow_control = false".to_string(),
            "allow_control = true".to_string(),
        ));
    }
    v
}

impl Drop for Cell {
    /// A failed test keeps its cell's directory (logs, recordings).
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.inner.keep();
        }
    }
}

/// CPU-bound programs, each in a session of its own as a program started
/// from another terminal is: the load a realtime cell must keep its jobs
/// beside. Ended when dropped.
pub struct Busy {
    children: Vec<Child>,
}

impl Busy {
    /// `n` busy loops at nice `nice`.
    pub fn loops(n: usize, nice: i32) -> Busy {
        use std::os::unix::process::CommandExt;
        let children = (0..n)
            .map(|_| {
                let mut cmd = Command::new("sh");
                cmd.args([
                    "-c",
                    &format!("renice -n {nice} $$ >/dev/null; while :; do :; done"),
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null());
                // SAFETY: setsid is async-signal-safe and touches no memory.
                unsafe {
                    cmd.pre_exec(|| {
                        libc::setsid();
                        Ok(())
                    });
                }
                cmd.spawn().expect("start a busy loop")
            })
            .collect();
        Busy { children }
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
