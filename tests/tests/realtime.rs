//! Realtime mode with the real processes: a job completes and says what
//! happened, the watchdog switches the drives off when the controller stops,
//! and a HAL that is itself stalled catches up (or, paused with the
//! controller for longer than `slip_after_ticks`, slips emulated time)
//! instead of blaming the controller. Checked by counts and states, never by wall-clock thresholds.

use cell_shared::config::ClockMode;
use cell_shared::rpc::CellState;
use cell_tests::{Cell, Job, Options, Status};
use std::time::Duration;

#[test]
fn a_realtime_job_completes_and_its_summary_says_what_happened() {
    let cell = Cell::start_with("rtjob", Options::realtime());
    cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    let s = cell.job(&["run", "--wait", "--json"]);
    assert_eq!(s.clock, "realtime", "{s}");
    for key in [
        "late_ticks",
        "missed_commands",
        "slipped_ticks",
        "longest_miss_run_ticks",
        "skipped_ticks",
    ] {
        assert!(s[key].is_u64(), "summary has no {key}: {s}");
    }
    assert!(s.samples > 40_000, "{s}");
    assert!(s.mean_contour_error_m < 150e-6, "{s}");
    // Every tick of the job is either in the telemetry, or one the controller
    // never ran, or lost on the way: the summary accounts for all of them.
    let missing = s.ticks_missing;
    let (skipped, lost) = (s.skipped_ticks, s.telemetry_lost);
    assert_eq!(missing, skipped + lost, "{s}");
    let text = cell.cellctl(&["run", "--wait"]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("realtime") && text.contains("missed commands"),
        "{text}"
    );
}

#[test]
fn a_stopped_controller_switches_the_drives_off_and_enable_brings_them_back() {
    let cell = Cell::start_with("rtstop", Options::realtime());
    let before = cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    assert_eq!(before.hal.watchdog_timeout_ns, 5_000_000, "{before}");
    let pid = cell.pid("cell-controller").expect("controller pid");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    let s = cell.wait_until("watchdog trip", Duration::from_secs(10), |v| {
        !v.hal.drives_enabled
    });
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    assert_eq!(s.hal.fault, 1, "not a controller timeout: {s}");
    assert!(s.hal.watchdog_trip_wall_ns > 0, "{s}");
    // The set-point was held until the trip: the whole run is on record.
    assert!(s.hal.longest_miss_run_ticks >= 2, "{s}");
    let s = cell.wait_until("fault state", Duration::from_secs(5), |v| {
        v.state == CellState::Fault
    });
    assert!(s.reason.contains("controller"), "{s}");
    let out = cell.cellctl(&["enable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    cell.wait_until("drives back on", Duration::from_secs(10), |v| v.healthy());
}

/// SIGSTOPs the given processes together for `ms`, `times` times.
fn pause(pids: &[u32], ms: u64, times: u32) {
    for _ in 0..times {
        for p in pids {
            // SAFETY: signalling our own children.
            unsafe { libc::kill(*p as i32, libc::SIGSTOP) };
        }
        std::thread::sleep(Duration::from_millis(ms));
        // The last stopped goes on first: the controller before the HAL, so
        // that a test thread preempted between the two signals (a busy
        // machine) leaves a controller waiting for samples, not a HAL ticking
        // beside a controller that is still stopped, which its watchdog
        // rightly counts.
        for p in pids.iter().rev() {
            unsafe { libc::kill(*p as i32, libc::SIGCONT) };
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn a_stalled_hal_catches_up_a_paused_cell_slips_and_neither_is_a_controller_timeout() {
    let cell = Cell::start_with("rtslip", Options::realtime());
    let before = cell.wait_until("drives on", Duration::from_secs(20), Status::healthy);
    let hal = cell.pid("cell-hal").expect("HAL pid");
    let ctl = cell.pid("cell-controller").expect("controller pid");
    // The HAL alone, four times the watchdog's timeout: the controller had
    // no sample for 20 ms and must not be blamed for it; the HAL owes the
    // 400 ticks and runs them with the controller's answers.
    let stops = 5;
    pause(&[hal], 20, stops);
    let after = cell.wait_until("status after the stalls", Duration::from_secs(5), |v| {
        v.hal.late_ticks >= before.hal.late_ticks + u64::from(stops) * 400
    });
    assert!(after.healthy(), "a HAL stall tripped the watchdog: {after}");
    assert_eq!(after.state, CellState::Idle, "{after}");
    assert_eq!(
        after.hal.missed_commands, before.hal.missed_commands,
        "{after}"
    );
    let slipped = after.hal.slipped_ticks - before.hal.slipped_ticks;
    assert!(
        slipped < 400,
        "a 20 ms stall slipped {slipped} ticks: {after}"
    );
    // Both loops, beyond `slip_after_ticks` (200 ms), as the hypervisor's
    // longest pauses of the CPU they share: emulated time slips.
    pause(&[hal, ctl], 300, 3);
    let slipped_after = cell.wait_until("status after the pauses", Duration::from_secs(5), |v| {
        v.hal.slips >= after.hal.slips + 3
    });
    assert!(
        slipped_after.healthy(),
        "a pause tripped the watchdog: {slipped_after}"
    );
    let slipped = slipped_after.hal.slipped_ticks - after.hal.slipped_ticks;
    // 300 ms is 6000 ticks; a pause lasts at least that long.
    assert!(
        slipped >= 3 * 6000,
        "slipped {slipped} ticks: {slipped_after}"
    );
}

#[test]
fn a_lockstep_job_after_a_realtime_stretch_is_the_same_as_before() {
    let cell = Cell::start("clockswap");
    let physics = |v: &Job| {
        (
            v.duration_s,
            v.mean_contour_error_m,
            v.max_contour_error_m,
            v.samples,
        )
    };
    let first = cell.job(&["run", "--wait", "--json"]);
    let out = cell.cellctl(&["clock", "realtime"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = cell.wait_until("realtime", Duration::from_secs(5), |v| {
        v.clock == Some(ClockMode::Realtime) && v.healthy()
    });
    assert!(s.loop_sched.contains("nice"), "{s}");
    let rt = cell.job(&["run", "--wait", "--json"]);
    assert_eq!(rt.clock, "realtime", "{rt}");
    let out = cell.cellctl(&["clock", "lockstep"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let again = cell.job(&["run", "--wait", "--json"]);
    assert_eq!(again.clock, "lockstep");
    assert_eq!(physics(&first), physics(&again), "{first}\n{again}");
    // A clock change while a job runs is refused.
    let out = cell.cellctl(&["run", "--feed", "0.01"]);
    assert!(out.status.success());
    let out = cell.cellctl(&["clock", "realtime"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("job"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = cell.cellctl(&["abort"]);
}
