//! `cellctl monitor` as a person uses it: in a terminal (tmux) beside a
//! lockstep cell, read off the screen, driven by keys.

use cell_shared::rpc::CellState;
use cell_tests::{bin_dir, Cell};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A tmux server of this test's own (`-L`), so no other session is touched.
struct Tmux {
    socket: String,
    session: String,
}

impl Tmux {
    fn cmd(&self, args: &[&str]) -> Output {
        Command::new("tmux")
            .args(["-L", &self.socket])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("tmux runs (Debian's tmux package)")
    }

    /// A new session running `cellctl <args>` in `cell`'s domain (then a
    /// pause, so the screen stays to be read), `cols` x `rows`.
    fn start(&self, cell: &Cell, args: &str, cols: u16, rows: u16) {
        let command = format!(
            "env CELL_DOMAIN={} {} {args}",
            cell.domain,
            bin_dir().join("cellctl").display()
        );
        let (x, y) = (cols.to_string(), rows.to_string());
        let out = self.cmd(&[
            "new-session",
            "-d",
            "-s",
            &self.session,
            "-x",
            &x,
            "-y",
            &y,
            &command,
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    fn screen(&self) -> String {
        let out = self.cmd(&["capture-pane", "-p", "-t", &self.session]);
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Waits until the screen shows every one of `needles`.
    fn wait_for(&self, needles: &[&str], timeout: Duration) -> String {
        let t0 = Instant::now();
        loop {
            let s = self.screen();
            if needles.iter().all(|n| s.contains(n)) {
                return s;
            }
            assert!(
                t0.elapsed() < timeout,
                "the screen did not show {needles:?} within {timeout:?}:\n{s}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn keys(&self, keys: &str) {
        assert!(self
            .cmd(&["send-keys", "-t", &self.session, keys])
            .status
            .success());
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd(&["kill-server"]);
    }
}

#[test]
fn the_monitor_shows_the_cell_and_answers_its_keys() {
    let cell = Cell::start("monitor");
    let started = cell.json(&["run", "--feed", "0.005", "--json"]);
    let job = started["job_id"].as_u64().unwrap();
    let tmux = Tmux {
        socket: format!("cell-monitor-{}", std::process::id()),
        session: "monitor".into(),
    };
    tmux.start(&cell, "monitor", 140, 45);

    let screen = tmux.wait_for(
        &[
            "state run",
            "clock lockstep",
            "law ijc",
            &format!("job {job} run"),
            "contour error now",
            "on the contour: mean",
            "per second: ticks",
        ],
        Duration::from_secs(20),
    );
    println!("{screen}");

    tmux.keys("s");
    let screen = tmux.wait_for(
        &["switched to cc at tick", "law cc"],
        Duration::from_secs(10),
    );
    let s = cell.status();
    assert_eq!(s.law_name(), "cc", "{s}");
    println!("{screen}");

    tmux.keys("a");
    tmux.wait_for(&["abort the job? y to confirm"], Duration::from_secs(5));
    tmux.keys("y");
    tmux.wait_for(&["job aborted"], Duration::from_secs(10));
    let s = cell.status();
    assert_ne!(s.state, CellState::Run, "{s}");
    let report = cell.cellctl(&["job", &job.to_string()]);
    let err = String::from_utf8_lossy(&report.stderr);
    assert!(err.contains("aborted by operator"), "{err}");

    tmux.keys("q");
    let t0 = Instant::now();
    while tmux
        .cmd(&["has-session", "-t", &tmux.session])
        .status
        .success()
    {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "q did not end the monitor"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn without_a_terminal_the_monitor_points_to_status_json() {
    let cell = Cell::start("monitornotty");
    let out = cell.cellctl(&["monitor"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("needs a terminal") && err.contains("status --json"),
        "{err}"
    );
}

#[test]
fn run_wait_on_a_terminal_shows_its_progress() {
    let cell = Cell::start("progress");
    let tmux = Tmux {
        socket: format!("cell-progress-{}", std::process::id()),
        session: "progress".into(),
    };
    tmux.start(&cell, "run --feed 0.01 --wait; sleep 30", 120, 30);
    let bar = tmux.wait_for(&["job 1 run", "elapsed", "to go"], Duration::from_secs(20));
    println!("{bar}");
    // The bar gives way to the summary.
    let done = tmux.wait_for(&["contour error"], Duration::from_secs(60));
    assert!(!done.contains("to go"), "{done}");

    // A long command of the lab says what it is doing, then its result.
    drop(tmux);
    let tmux = Tmux {
        socket: format!("cell-lab-{}", std::process::id()),
        session: "lab".into(),
    };
    tmux.start(&cell, "experiment switch; sleep 30", 120, 30);
    tmux.wait_for(
        &["experiment switch IJC on the spiral, then the switch to CC"],
        Duration::from_secs(20),
    );
    let done = tmux.wait_for(&["switch IJC -> CC at tick"], Duration::from_secs(120));
    assert!(!done.contains("then the switch to CC"), "{done}");
}
