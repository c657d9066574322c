//! A realtime cell on a busy machine: CPU-bound programs in sessions of
//! their own (as programs started from another terminal are) beside it. The
//! cell finishes its jobs without a fault, its operators are answered, and a
//! loop that really stops still switches the drives off and is named.
//! Checked by counts and states.

use cell_shared::rpc::CellState;
use cell_tests::{Busy, Cell, Job, Options, Status};
use std::time::{Duration, Instant};

/// The share of answers a bare two-process exchange with the cell's setup
/// misses on this machine as it is now (`cellctl latency`); the caller holds
/// the cell lock, so no cell runs beside it.
fn bare_missed_share() -> f64 {
    let out = std::process::Command::new(cell_tests::bin_dir().join("cellctl"))
        .args(["latency", "--seconds", "4", "--json"])
        .env("CELL_DOMAIN", format!("rtbusyfloor{}", std::process::id()))
        .output()
        .expect("cellctl latency runs");
    assert!(
        out.status.success(),
        "cellctl latency: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("latency JSON");
    let own = &v["setups"][0];
    let share = own["missed"].as_f64().unwrap() / own["ticks"].as_f64().unwrap();
    println!(
        "bare exchange under the same load: {:.3} % missed",
        share * 100.0
    );
    share
}

#[test]
fn a_realtime_cell_beside_two_busy_programs_finishes_its_jobs_without_a_fault() {
    // Built before the load starts; the cell itself starts under it.
    cell_tests::bin_dir();
    // The load and the floor under it, then the cell, all under one lock:
    // no other test's cell or load beside them.
    let lock = cell_tests::lock();
    let _load = Busy::loops(2, 0);
    let floor = bare_missed_share();
    let cell = Cell::start_holding(lock, "rtbusy", Options::realtime());
    let s = cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    let granted = s.privileges.is_empty();
    let ticks_before = s.hal.held_ticks;
    for job in 1..=3 {
        let t0 = Instant::now();
        let out = cell.cellctl(&["run", "--wait", "--json"]);
        assert!(
            out.status.success(),
            "job {job} beside two busy programs failed: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            cell.logs()
        );
        let j: Job = serde_json::from_slice(&out.stdout)
            .and_then(Job::from_json)
            .unwrap_or_else(|e| {
                panic!(
                    "job {job}: not a job summary ({e}): {}",
                    String::from_utf8_lossy(&out.stdout)
                )
            });
        println!(
            "job {job}: speed {} slipped {} missed {} longest miss run {} in {:?}",
            j.speed_x,
            j.slipped_ticks,
            j.missed_commands,
            j.longest_miss_run_ticks,
            t0.elapsed()
        );
        // The drives' watchdog (5 ms, 100 ticks) never came near.
        assert!(j.longest_miss_run_ticks < 100, "{j}");
        if granted {
            // With SCHED_FIFO the busy programs cannot take the loops'
            // CPU: misses stay at what a bare exchange under the same load
            // misses (four times that and 0.5 % of the ticks: the cell's
            // loops do more than the bare exchange's, and a few seconds are
            // noisy), never the several per cent of starved loops; and the
            // job keeps real time: a HAL that lost its CPU
            // for a moment catches up, and only stalls of 5 ms and more
            // (the hypervisor's pauses here) let time slip.
            let ticks = j.samples as f64;
            let missed = j.missed_commands as f64;
            assert!(j.speed_x >= 0.98, "{j}");
            assert!(
                missed / ticks <= 4.0 * floor + 5e-3,
                "missed {missed} of {ticks} ticks, the bare exchange {:.3} %: {j}",
                floor * 100.0
            );
        }
    }
    let s = cell.status();
    assert!(s.healthy(), "{s}");
    assert!(s.hal.held_ticks >= ticks_before);
    // An operator is answered while the load runs.
    let t0 = Instant::now();
    let out = cell.cellctl(&["status"]);
    assert!(out.status.success());
    println!("status answered in {:?}", t0.elapsed());
}

#[test]
fn a_stopped_controller_beside_busy_programs_switches_the_drives_off_and_is_named() {
    cell_tests::bin_dir();
    let lock = cell_tests::lock();
    let _load = Busy::loops(2, 0);
    let cell = Cell::start_holding(lock, "rtbusystop", Options::realtime());
    cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    let pid = cell.pid("cell-controller").expect("controller pid");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    let s = cell.wait_until("drives off", Duration::from_secs(10), |v| {
        !v.hal.drives_enabled
    });
    assert_eq!(s.hal.fault, 1, "not the watchdog: {s}");
    let s = cell.wait_until(
        "the stopped controller named",
        Duration::from_secs(5),
        |v| {
            v.state == CellState::Fault
                && v.reason.contains(&format!("pid {pid}"))
                && v.reason.contains("stopped")
        },
    );
    println!("reason: {:?}", s.reason);
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    // Back, it is alive again, but the cell stays in fault with its drives
    // off until the operator enables.
    let s = cell.wait_until("controller back", Duration::from_secs(5), |v| {
        v.processes.controller
    });
    assert_eq!(s.state, CellState::Fault, "{s}");
    assert!(!s.hal.drives_enabled, "{s}");
    let out = cell.cellctl(&["enable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    cell.wait_until("healthy again", Duration::from_secs(10), Status::healthy);
}

#[test]
fn a_stalled_hal_leaves_a_faulted_cell_with_its_drives_off() {
    let cell = Cell::start_with("rthalstall", Options::realtime());
    cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    let pid = cell.pid("cell-hal").expect("HAL pid");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    // The controller misses the samples first (50 ms); the supervisor then
    // names the stalled HAL beside that.
    let s = cell.wait_until("the stalled HAL named", Duration::from_secs(5), |v| {
        v.state == CellState::Fault
            && v.reason.contains("HAL not running")
            && v.reason.contains(&format!("pid {pid}"))
    });
    println!("reason: {:?}", s.reason);
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    // Running again, the HAL takes in the fault's disable before it moves
    // anything: the drives stay off until the operator enables.
    cell.wait_until("HAL back, drives off", Duration::from_secs(5), |v| {
        v.processes.hal && !v.hal.drives_enabled
    });
    std::thread::sleep(Duration::from_millis(300));
    let s = cell.status();
    assert_eq!(s.state, CellState::Fault, "{s}");
    assert!(!s.hal.drives_enabled, "{s}");
    assert!(
        s.hal.current_a.iter().all(|c| c.abs() < 1e-3),
        "current flows in a faulted cell: {s}"
    );
    let out = cell.cellctl(&["enable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    cell.wait_until("healthy again", Duration::from_secs(10), Status::healthy);
}

/// `scripts/up.sh --realtime`, then `scripts/down.sh`, as the user nobody in
/// domain `domain`, each through `prefix` (a command that runs the rest, such
/// as `prlimit ... --`); up.sh's output, after both have succeeded.
fn up_and_down_as_nobody(domain: &str, prefix: &[&str]) -> String {
    use std::os::unix::fs::PermissionsExt;
    let bin = cell_tests::bin_dir();
    let dir = std::env::temp_dir().join(format!("cell-test-{domain}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let run = |script: &str, args: &[&str]| {
        let (first, rest) = prefix.split_first().unwrap_or((&"setpriv", &[]));
        let mut c = std::process::Command::new(first);
        c.args(rest);
        if !prefix.is_empty() {
            c.arg("setpriv");
        }
        c.args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .arg(cell_tests::repo().join(script))
            .args(args)
            .env("HOME", &dir)
            .env("CELL_DOMAIN", domain)
            .env("CELL_RUN_DIR", &dir)
            .env("CELL_BIN_DIR", &bin)
            .output()
            .unwrap()
    };
    let up = run("scripts/up.sh", &["--realtime"]);
    let text = String::from_utf8_lossy(&up.stdout).to_string();
    let down = run("scripts/down.sh", &[]);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        up.status.success(),
        "up.sh as nobody failed: {text}\n{}",
        String::from_utf8_lossy(&up.stderr)
    );
    assert!(
        down.status.success(),
        "{}",
        String::from_utf8_lossy(&down.stderr)
    );
    text
}

#[test]
fn an_unprivileged_user_is_told_what_the_cell_could_not_get_and_how_to_grant_it() {
    use std::process::Command;
    if unsafe { libc::getuid() } != 0 || Command::new("setpriv").arg("--help").output().is_err() {
        println!("skipped: needs root and setpriv to run as another user");
        return;
    }
    let _lock = cell_tests::lock();
    let text = up_and_down_as_nobody("nobodyrt", &[]);
    // Said once by up.sh's status, with what it costs and the fix.
    let line = text
        .lines()
        .find(|l| l.contains("privileges") && l.contains("SCHED_FIFO 50 refused"))
        .unwrap_or_else(|| panic!("no privileges line for the refused FIFO: {text}"));
    assert!(
        line.contains("real time") && line.contains("limits.d/cell.conf"),
        "{line}"
    );
    assert!(
        text.contains("session group nice refused"),
        "no line for the refused group nice: {text}"
    );
}

#[test]
fn an_ordinary_user_with_the_limits_conf_lines_gets_what_the_cell_needs_by_itself() {
    use std::process::Command;
    let have = |p: &str| Command::new(p).arg("--help").output().is_ok();
    if unsafe { libc::getuid() } != 0 || !have("setpriv") || !have("prlimit") {
        println!("skipped: needs root, setpriv and prlimit to run as another user with limits");
        return;
    }
    // Raising a hard limit takes CAP_SYS_RESOURCE, which some VMs' root lacks.
    let raise = Command::new("prlimit")
        .args(["--rtprio=51", "--nice=40", "--", "true"])
        .output()
        .unwrap();
    if !raise.status.success() {
        println!(
            "skipped: the limits cannot be raised here ({})",
            String::from_utf8_lossy(&raise.stderr).trim()
        );
        return;
    }
    let _lock = cell_tests::lock();
    // What config/limits.d/cell.conf grants: rtprio 51, nice -20 (RLIMIT_NICE 40).
    let text = up_and_down_as_nobody("limitsrt", &["prlimit", "--rtprio=51", "--nice=40", "--"]);
    assert!(
        !text.contains("refused"),
        "the limits' user was refused something: {text}"
    );
    assert!(
        text.contains("SCHED_FIFO priority 50") && text.contains("SCHED_FIFO priority 51"),
        "the loops did not get SCHED_FIFO 50 and 51: {text}"
    );
}

/// A cgroup of the cpu hierarchy made for a test, two levels deep as a
/// systemd unit's is (`<test>/<unit>`), removed with everything in it at the end.
struct TestCgroup {
    top: std::path::PathBuf,
    unit: std::path::PathBuf,
}

impl TestCgroup {
    /// `None` (the test is skipped) without root or RT group scheduling.
    fn new(name: &str) -> Option<TestCgroup> {
        if unsafe { libc::getuid() } != 0 {
            return None;
        }
        let read = |p: &str| std::fs::read_to_string(p).ok();
        let (mount, _) = cell_shared::rtgroup::cpu_cgroup(
            &read("/proc/self/cgroup")?,
            &read("/proc/self/mountinfo")?,
        )?;
        if !mount.join("cpu.rt_runtime_us").is_file() {
            return None;
        }
        let top = mount.join(format!("{name}-{}", std::process::id()));
        let unit = top.join("unit.service");
        std::fs::create_dir_all(&unit).ok()?;
        Some(TestCgroup { top, unit })
    }

    fn runtime_us(&self) -> i64 {
        std::fs::read_to_string(self.unit.join("cpu.rt_runtime_us"))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    }

    /// `sh -c` moved into the unit's cgroup first, then `cmd`.
    fn run(&self, cmd: &str) -> std::process::Command {
        let mut c = std::process::Command::new("sh");
        c.arg("-c").arg(format!(
            "echo $$ > '{}/cgroup.procs' && exec {cmd}",
            self.unit.display()
        ));
        c
    }
}

impl Drop for TestCgroup {
    fn drop(&mut self) {
        // A cgroup goes only when empty, and a parent's time not below its child's.
        for _ in 0..100 {
            let procs = std::fs::read_to_string(self.unit.join("cgroup.procs")).unwrap_or_default();
            if procs.trim().is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = std::fs::write(self.unit.join("cpu.rt_runtime_us"), "0");
        let _ = std::fs::write(self.top.join("cpu.rt_runtime_us"), "0");
        let _ = std::fs::remove_dir(&self.unit);
        let _ = std::fs::remove_dir(&self.top);
    }
}

#[test]
fn a_cell_in_a_cgroup_of_its_own_gives_it_real_time_and_gets_sched_fifo() {
    let Some(cg) = TestCgroup::new("cell-test-rt") else {
        println!("skipped: needs root and RT group scheduling (cpu.rt_runtime_us)");
        return;
    };
    let _lock = cell_tests::lock();
    // The kernel's part: a new cgroup has no real-time time, even for root.
    let refused = cg.run("chrt -f 1 true").output().unwrap();
    assert!(
        !refused.status.success(),
        "SCHED_FIFO was granted in a cgroup with cpu.rt_runtime_us {}",
        cg.runtime_us()
    );
    let bin = cell_tests::bin_dir();
    let dir = std::env::temp_dir().join(format!("cell-test-cgroup-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let env = |c: &mut std::process::Command| {
        c.env("CELL_DOMAIN", format!("cgrt{}", std::process::id()))
            .env("CELL_RUN_DIR", &dir)
            .env("CELL_BIN_DIR", &bin);
    };
    let repo = cell_tests::repo();
    let mut up = cg.run(&format!(
        "'{}' --realtime",
        repo.join("scripts/up.sh").display()
    ));
    env(&mut up);
    let up = up.output().unwrap();
    let text = String::from_utf8_lossy(&up.stdout).to_string();
    let given = cg.runtime_us();
    let mut down = std::process::Command::new(repo.join("scripts/down.sh"));
    env(&mut down);
    let down = down.output().unwrap();
    let logs: String = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| std::fs::read_to_string(e.path()).ok())
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        up.status.success(),
        "up.sh in its own cgroup failed: {text}\n{}",
        String::from_utf8_lossy(&up.stderr)
    );
    assert!(
        down.status.success(),
        "{}",
        String::from_utf8_lossy(&down.stderr)
    );
    assert!(given > 0, "the cell left its cgroup without real-time time");
    assert!(
        !text.contains("SCHED_FIFO 50 refused"),
        "the loops were refused SCHED_FIFO in the cell's cgroup: {text}"
    );
    assert!(
        logs.contains("real-time time a second"),
        "no log line says what the cell gave its cgroup"
    );
}

#[test]
fn cellctl_rt_runtime_gives_a_units_cgroup_real_time_for_its_processes() {
    let Some(cg) = TestCgroup::new("cell-test-rtcmd") else {
        println!("skipped: needs root and RT group scheduling (cpu.rt_runtime_us)");
        return;
    };
    // Each grant takes all the real-time time the parent can spare: one at a time.
    let _lock = cell_tests::lock();
    let cellctl = cell_tests::bin_dir().join("cellctl");
    let out = cg
        .run(&format!("'{}' rt-runtime", cellctl.display()))
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        said.contains("given") && said.contains("unit.service"),
        "{said}"
    );
    assert!(cg.runtime_us() > 0);
    // A second time it only says what the cgroup has.
    let again = cg
        .run(&format!("'{}' rt-runtime", cellctl.display()))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&again.stdout).contains("has"));
    let fifo = cg.run("chrt -f 1 true").output().unwrap();
    assert!(
        fifo.status.success(),
        "SCHED_FIFO still refused after rt-runtime: {}",
        String::from_utf8_lossy(&fifo.stderr)
    );
}
