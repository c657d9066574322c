//! The crash matrix and rogue peers, with the real processes. Lockstep where
//! the result must not depend on the machine, realtime where the watchdog is
//! the point. Detection times are printed for the record (run with --nocapture).

use cell_shared::process::read_stat;
use cell_shared::rpc::CellState;
use cell_tests::{Cell, Options, Status};
use std::time::Duration;

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// Tries of the realtime kill test (see the comment inside it).
const ATTEMPTS: u32 = 5;

#[test]
fn controller_killed_in_realtime_switches_the_drives_off_at_the_watchdog_timeout() {
    let mut cell = Cell::start_with(
        "rtkill",
        Options {
            clock: "--realtime",
            ..Options::default()
        },
    );
    // A trip before the kill (a machine loaded far beyond what the watchdog
    // rides through) voids the attempt: enable, look for a healthy cell,
    // kill; or try again.
    let healthy =
        |s: &Status| s.state == CellState::Idle && s.hal.drives_enabled && s.processes.controller;
    cell.wait_timed("controller up", Duration::from_secs(20), |v| {
        v.processes.controller
    });
    for attempt in 1..=ATTEMPTS {
        let _ = cell.cellctl(&["enable"]);
        let (_, _) = cell.wait_timed("healthy", Duration::from_secs(5), |v| {
            healthy(v) || v.state == CellState::Fault
        });
        if !healthy(&cell.status()) {
            println!("attempt {attempt}: the cell was not healthy before the kill; again");
            continue;
        }
        cell.kill("cell-controller", libc::SIGKILL);
        let (s, t) = cell.wait_timed("fault", Duration::from_secs(5), |v| {
            v.state == CellState::Fault
        });
        let hal = &s.hal;
        assert!(!hal.drives_enabled, "{s}");
        let (fault_tick, last) = (hal.fault_tick, hal.last_command_tick);
        let timeout_ns = hal.watchdog_timeout_ns;
        if hal.fault == 1 && fault_tick > last {
            // The drives held the last set-point for the whole timeout (ride
            // through), then went off; the HAL's own record of both moments
            // says so. (How soon after the timeout: `cell-bench realtime`.)
            let ticks = fault_tick - last;
            let span_ns = hal.watchdog_trip_wall_ns - hal.last_command_wall_ns;
            println!("realtime: drives off {ticks} ticks, {span_ns} ns after the last command; supervisor fault after {t:?}");
            assert!(span_ns + 50_000 >= timeout_ns, "tripped early: {s}");
            assert!(
                hal.longest_miss_run_ticks + 1 >= timeout_ns / 50_000,
                "did not ride through: {s}"
            );
            assert!(s.reason.contains("controller"), "{s}");
            return;
        }
        println!("attempt {attempt}: the watchdog tripped before the kill (fault tick {fault_tick}, last command {last}); again");
        cell.spawn("cell-controller", &["--controller", "ijc"]);
        cell.wait_timed("controller back", Duration::from_secs(10), |v| {
            v.processes.controller
        });
    }
    panic!(
        "no clean attempt in {ATTEMPTS}: the machine is too loaded for a realtime cell:\n{}",
        cell.logs()
    );
}

/// The `cell-teardown` child of `pid`, if it has one.
fn keeper_of(pid: u32) -> Option<u32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let k: u32 = e.file_name().to_str()?.parse().ok()?;
        let comm = std::fs::read_to_string(format!("/proc/{k}/comm")).ok()?;
        let f = read_stat(k, None)?;
        (comm.trim() == "cell-teardown" && f[1] == pid.to_string()).then_some(k)
    })
}

/// Gone, or dead and waiting to be reaped.
fn gone(pid: u32) -> bool {
    read_stat(pid, None).is_none_or(|f| f[0] == "Z" || f[0] == "X")
}

/// Each loop process leaves its memory's teardown to a keeper: SCHED_OTHER,
/// no descriptors, a group of its own. A SIGKILLed controller's loop
/// thread then never unmaps it at SCHED_FIFO on the CPU the HAL needs, and
/// the keeper goes with its process. (The drives-off time after a SIGKILL
/// it buys: `cell-bench realtime`.)
#[test]
fn a_killed_loop_process_leaves_its_teardown_to_a_keeper_that_goes_with_it() {
    let mut cell = Cell::start("keeper");
    for name in ["cell-hal", "cell-controller"] {
        let pid = cell.pid(name).expect(name);
        let keeper = keeper_of(pid)
            .unwrap_or_else(|| panic!("{name} (pid {pid}) has no cell-teardown child"));
        let f = read_stat(keeper, None).expect("the keeper's stat");
        assert_eq!(f[38], "0", "{name}'s keeper is not SCHED_OTHER: {f:?}");
        assert_eq!(
            f[2],
            keeper.to_string(),
            "{name}'s keeper shares a group: {f:?}"
        );
        let fds = std::fs::read_dir(format!("/proc/{keeper}/fd"))
            .expect("the keeper's descriptors")
            .count();
        assert_eq!(fds, 0, "{name}'s keeper holds descriptors");
    }
    let pid = cell.pid("cell-controller").expect("controller");
    let keeper = keeper_of(pid).expect("the controller's keeper");
    cell.kill("cell-controller", libc::SIGKILL);
    let t = std::time::Instant::now();
    while !gone(keeper) {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "the keeper {keeper} outlived its controller by 5 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(!gone(cell.pid("cell-hal").expect("hal")), "{}", cell.logs());
}

/// Starts a slow job and returns once the robot moves on the contour: a
/// fast cell would finish the default job before any fixed sleep ends.
fn start_moving(cell: &Cell) {
    cell.json(&["run", "--feed", "0.02", "--json"]);
    cell.wait_timed("the job on the contour", Duration::from_secs(20), |v| {
        v.state == CellState::Run
    });
}

#[test]
fn controller_killed_mid_motion_recovers_without_a_jump() {
    let mut cell = Cell::start("kill");
    start_moving(&cell);
    cell.kill("cell-controller", libc::SIGKILL);
    let (s, t) = cell.wait_timed("fault", Duration::from_secs(10), |v| {
        v.state == CellState::Fault && !v.hal.drives_enabled
    });
    println!("lockstep: fault seen {t:?} after the kill: {:?}", s.reason);
    assert!(s.reason.contains("controller"), "{s}");
    // No switch and no job while in fault.
    let out = cell.cellctl(&["switch", "cc"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("fault"));
    assert!(!cell.cellctl(&["run"]).status.success());

    cell.spawn("cell-controller", &["--controller", "ijc"]);
    let (s, _) = cell.wait_timed("controller back", Duration::from_secs(10), |v| {
        v.processes.controller
    });
    assert!(
        !s.hal.drives_enabled,
        "drives must stay off until enabled: {s}"
    );
    std::thread::sleep(Duration::from_millis(300));
    let before = cell.status().platform_m.expect("a position");
    let out = cell.cellctl(&["enable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Answered once the HAL has the drives on: a run straight after it is taken.
    let now = cell.status();
    assert!(
        now.hal.drives_enabled && now.state == CellState::Idle,
        "enable answered before the drives were on: {now}"
    );
    let (s, _) = cell.wait_timed("idle", Duration::from_secs(5), |v| {
        v.state == CellState::Idle && v.hal.drives_enabled
    });
    std::thread::sleep(Duration::from_millis(500));
    let after = cell.status().platform_m.expect("a position");
    let jump = dist(&before, &after);
    println!("lockstep: position change over enable {:.2} um", jump * 1e6);
    assert!(jump < 10e-6, "the robot moved {jump} m when enabled: {s}");
    let done = cell.job(&["run", "--wait", "--json"]);
    assert_eq!(done.underruns, 0);
}

#[test]
fn supervisor_killed_the_controller_holds_and_a_new_supervisor_comes_up_idle() {
    let mut cell = Cell::start("supkill");
    start_moving(&cell);
    cell.kill("cell-supervisor", libc::SIGKILL);
    // The buffered reference runs out, the lockstep wait expires, the controller holds.
    std::thread::sleep(Duration::from_secs(6));
    cell.spawn("cell-supervisor", &["--no-auto-enable"]);
    // The controller's status is kept for late subscribers (history 1), its
    // telemetry is not: the position is known from the first block on.
    // Both loops' statuses, not only the controller's: under load the HAL's
    // may reach the new supervisor a moment later. Until the first block the
    // position is unknown (null).
    let (s, _) = cell.wait_timed("supervisor back", Duration::from_secs(10), |v| {
        v.processes.controller && v.processes.hal && v.platform_m.is_some()
    });
    assert_eq!(s.state, CellState::Idle, "{s}");
    assert!(s.hal.drives_enabled, "{s}");
    let a = s.platform_m.expect("a position");
    std::thread::sleep(Duration::from_millis(500));
    let s2 = cell.status();
    let drift = dist(&a, &s2.platform_m.expect("a position"));
    println!("lockstep: holding drift over 0.5 s {:.3} um", drift * 1e6);
    assert!(drift < 10e-6, "held position drifted {drift} m");
    assert!(s2.tick > s.tick, "loop stopped");
    cell.job(&["run", "--wait", "--json"]);
    // A new supervisor's reference publisher is set up inside iceoryx2 (counted
    // apart); the loop's own code still allocates nothing.
    let s = cell.status();
    assert_eq!(s.loop_allocations, 0, "{s}");
}

#[test]
fn hal_killed_the_controller_reports_and_the_cell_faults() {
    let mut cell = Cell::start("halkill");
    cell.kill("cell-hal", libc::SIGKILL);
    let (s, t) = cell.wait_timed("fault", Duration::from_secs(10), |v| {
        v.state == CellState::Fault
    });
    println!("lockstep: HAL death seen after {t:?}: {:?}", s.reason);
    assert!(s.reason.to_lowercase().contains("hal"), "{s}");
}

#[test]
fn rogue_publishers_are_rejected_and_counted() {
    let cell = Cell::start("rogue");
    cell.rogue(&["reference-nan"]);
    cell.rogue(&["reference-far"]);
    // Every block is delivered (the rogue checks), but the count reaches the
    // status only through the controller's 200 Hz status: wait for it.
    let (s, _) = cell.wait_timed(
        "40 rejected reference blocks",
        Duration::from_secs(5),
        |v| v.reference_rejected >= 40,
    );
    assert_eq!(s.state, CellState::Idle, "{s}");
    assert_eq!(s.job_id, 0, "a rogue reference started a job: {s}");

    let answer = cell.rogue(&["rpc-garbage"]);
    assert!(answer.contains("rejected") || !answer.is_empty());
    let s = cell.status();
    assert!(s.requests_rejected >= 1, "{s}");

    // A rogue command publisher is refused its port (tests/tests/impostors.rs);
    // the HAL's checks of what the one controller sends are unit tests of
    // cell_hal::hal.
}

#[test]
fn bad_command_lines_fail_with_a_message() {
    let cell = Cell::start("badcli");
    for (args, needle, code) in [
        (vec!["frobnicate"], "unrecognized subcommand", 2),
        (vec!["run", "--feed", "fast"], "invalid value", 2),
        (vec!["run", "--feed", "0"], "feed", 1),
        (vec!["job"], "no job has run on this cell yet", 1),
        (vec!["run", "--controller", "pid"], "ijc, cc", 2),
        (vec!["switch", "pid"], "ijc, cc", 2),
        (vec!["job", "999"], "no job 999", 1),
        (vec!["abort"], "no job", 1),
    ] {
        let out = cell.cellctl(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{s}");
}

#[test]
fn logger_killed_or_stopped_does_not_touch_the_loop_and_a_new_one_reattaches() {
    let cell = Cell::start("logkill");
    let first = cell.dir.join("first.mcap");
    let mut l = cell.logger(&first, &[]);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(l.id() as i32, libc::SIGSTOP) };
    let job = cell.job(&["run", "--wait", "--json"]);
    assert_eq!(job.underruns, 0, "{job}");
    assert_eq!(job.ticks_missing, 0, "{job}");
    unsafe { libc::kill(l.id() as i32, libc::SIGKILL) };
    let _ = l.wait();
    let s = cell.status();
    assert_eq!(s.state, CellState::Done, "{s}");
    assert_eq!(s.telemetry_lost, 0, "{s}");

    let second = cell.dir.join("second.mcap");
    let mut l = cell.logger(&second, &[]);
    cell.job(&["run", "--wait", "--json"]);
    unsafe { libc::kill(l.id() as i32, libc::SIGINT) };
    assert!(l.wait().unwrap().success());
    let report = cell.cellctl(&["report", second.to_str().unwrap(), "--json"]);
    assert!(
        report.status.success(),
        "{}",
        String::from_utf8_lossy(&report.stderr)
    );
    let text = String::from_utf8_lossy(&report.stdout);
    assert!(text.contains("cell/controller/telemetry"), "{text}");
}
