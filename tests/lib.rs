//! Harness for end-to-end tests: start the real binaries in their own iceoryx2
//! domain, in lockstep, talk to them with the real `cellctl`.
//!
//! Cells are serialised across test processes with a file lock: two spinning
//! cells on two cores would make each other's timing meaningless.

use std::fs::File;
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

/// Holds the machine-wide lock for cells under test.
pub struct CellLock(#[allow(dead_code)] File);

pub fn lock() -> CellLock {
    let f =
        File::create(std::env::temp_dir().join("microfactory-cell-tests.lock")).expect("lock file");
    // SAFETY: flock on a valid descriptor; blocks until the other test's cell is gone.
    unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX) };
    CellLock(f)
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

pub struct Cell {
    pub domain: String,
    pub dir: PathBuf,
    pub config: PathBuf,
    children: Vec<(String, Child)>,
    /// `None` for a cell started beside another, whose lock covers both.
    _lock: Option<CellLock>,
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

    /// A second cell beside `first`, for a test that needs two at once: the
    /// first's lock covers both.
    pub fn start_beside(_first: &Cell, name: &str, opts: Options) -> Cell {
        Self::start_locked(name, opts, None)
    }

    fn start_locked(name: &str, opts: Options, lock: Option<CellLock>) -> Cell {
        let bin = bin_dir();
        let domain = format!("t{}{}", std::process::id() % 100_000, name)
            .chars()
            .take(32)
            .collect::<String>();
        let dir = std::env::temp_dir().join(format!("cell-test-{domain}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("test dir");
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
        let mut cell = Cell {
            domain,
            dir,
            config,
            children: Vec::new(),
            _lock: lock,
        };
        cell.down_resources();
        cell.spawn("cell-hal", &[opts.clock]);
        cell.spawn("cell-controller", &["--controller", opts.controller]);
        cell.spawn("cell-supervisor", &[]);
        let _ = bin;
        cell.wait_up();
        cell
    }

    pub fn spawn(&mut self, name: &str, args: &[&str]) {
        let log = File::create(self.dir.join(format!("{name}.log"))).expect("log");
        let child = Command::new(bin_dir().join(name))
            .arg("--config")
            .arg(&self.config)
            .args(args)
            .env("CELL_DOMAIN", &self.domain)
            .env("RUST_LOG", "info")
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        self.children.push((name.to_string(), child));
    }

    /// Kills one process with a signal (SIGKILL for crash tests).
    pub fn kill(&mut self, name: &str, signal: i32) {
        for (n, c) in &mut self.children {
            if n == name {
                // SAFETY: sending a signal to our own child.
                unsafe { libc::kill(c.id() as i32, signal) };
                if signal == libc::SIGKILL || signal == libc::SIGTERM {
                    let _ = c.wait();
                }
            }
        }
        if signal == libc::SIGKILL || signal == libc::SIGTERM {
            self.children.retain(|(n, _)| n != name);
        }
    }

    /// The pid of a running child.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.children
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, c)| c.id())
    }

    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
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
        Command::new(bin_dir().join("cellctl"))
            .args(args)
            .env("CELL_DOMAIN", &self.domain)
            .stdin(Stdio::null())
            .output()
            .expect("cellctl runs")
    }

    /// Runs cellctl, asserts success, parses its stdout as JSON.
    pub fn json(&self, args: &[&str]) -> serde_json::Value {
        let out = self.cellctl(args);
        assert!(
            out.status.success(),
            "cellctl {args:?} failed: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            self.logs()
        );
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
            panic!(
                "cellctl {args:?}: not JSON ({e}): {}",
                String::from_utf8_lossy(&out.stdout)
            )
        })
    }

    pub fn logs(&self) -> String {
        ["cell-hal", "cell-controller", "cell-supervisor"]
            .iter()
            .map(|n| format!("--- {n} ---\n{}", self.log(n)))
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Waits until the supervisor sees a healthy cell with the drives on.
    pub fn wait_up(&self) {
        let t0 = Instant::now();
        loop {
            let out = self.cellctl(&["status", "--json"]);
            if out.status.success() {
                let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
                // The tests that use a realtime cell handle the drives themselves.
                let drives = v["hal"]["drives_enabled"] == true || v["clock"] == "realtime";
                if drives && v["processes"]["controller"] == true && v["tick"].as_u64() > Some(0) {
                    return;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "cell did not come up:\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn status(&self) -> serde_json::Value {
        self.json(&["status", "--json"])
    }

    /// Polls `cellctl status --json` until `ok`, or panics after `timeout`
    /// with the last status and the logs.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        self.wait_timed(what, timeout, ok).0
    }

    /// `wait_until`, and how long it took.
    pub fn wait_timed(
        &self,
        what: &str,
        timeout: Duration,
        ok: impl Fn(&serde_json::Value) -> bool,
    ) -> (serde_json::Value, Duration) {
        let t0 = Instant::now();
        loop {
            let out = self.cellctl(&["status", "--json"]);
            if out.status.success() {
                let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
                if ok(&v) {
                    return (v, t0.elapsed());
                }
            }
            assert!(
                t0.elapsed() < timeout,
                "{what} did not happen within {timeout:?}; last status {}:\n{}",
                String::from_utf8_lossy(&out.stdout),
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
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

    fn down_resources(&self) {
        let _ = Command::new(repo().join("scripts/down.sh"))
            .arg("--quiet")
            .env("CELL_DOMAIN", &self.domain)
            .env("CELL_RUN_DIR", &self.dir)
            .status();
    }
}

/// What of a job summary must not depend on the machine: everything but
/// the job id and the wall-clock figures.
pub fn physics(v: &serde_json::Value) -> serde_json::Value {
    let mut v = v.clone();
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
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            // SAFETY: signalling our own children.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        let t0 = Instant::now();
        for (_, c) in &mut self.children {
            while c.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        self.down_resources();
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
