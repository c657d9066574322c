//! The cell end to end: real binaries, real iceoryx2 channels, lockstep clock.

use cell_shared::channels::TelemetrySample;
use cell_shared::rpc::CellState;
use cell_tests::{physics, Cell};

#[test]
fn ijc_spiral_runs_deterministically_within_bound() {
    let cell = Cell::start("ijc");
    let controller = cell.pid("cell-controller").expect("controller");
    let faults_before = loop_thread_faults(controller);
    let a = cell.job(&["run", "--wait", "--json", "--controller", "ijc"]);
    let first_job_faults = loop_thread_faults(controller) - faults_before;
    let b = cell.job(&["run", "--wait", "--json", "--controller", "ijc"]);
    assert_eq!(
        physics(&a),
        physics(&b),
        "two lockstep runs of the same job differ"
    );
    // Lockstep runs as fast as the machine allows, which a test cannot
    // bound: beside a realtime cell and two busy programs on two cores a
    // job ran at 0.38x (the bench measures speed). The summary's figures
    // must agree with each other.
    let (wall, speed) = (a.wall_s, a.speed_x);
    assert!(wall > 0.0 && speed > 0.0, "{a}");
    let duration = a.duration_s;
    assert!((speed * wall - duration).abs() < 1e-9 * duration, "{a}");
    for key in [
        "controller",
        "feed_m_s",
        "samples",
        "mean_contour_error_m",
        "max_contour_error_m",
        "convergence_s",
        "overruns",
        "underruns",
    ] {
        assert!(a.json().get(key).is_some(), "summary lacks {key}: {a}");
    }
    assert_eq!(a.controller, "ijc");
    assert_eq!(a.feed_m_s, 0.08);
    assert_eq!(a.underruns, 0, "{a}");
    assert_eq!(a.ticks_missing, 0, "tick continuity: {a}");
    assert!(a.samples > 20_000, "{a}");
    // Bound: the encoder step alone is 0.01 deg * 25 mm = 4.4 um per arm, and the
    // friction steps at velocity reversals cost IJC tens of um (see docs/experiments.md).
    let (mean, max) = (a.mean_contour_error_m, a.max_contour_error_m);
    assert!(mean > 0.0 && mean < 150e-6, "mean contour error {mean} m");
    assert!(max >= mean && max < 400e-6, "max contour error {max} m");
    // The telemetry ring is written through before the loop starts: in the
    // cell's first job the loop thread's page faults are those of mapping
    // the reference it reads (about 2 800), not one per page of the ring
    // besides (about 7 500 more).
    let ring_bytes = cell_controller::TELEMETRY_RING * std::mem::size_of::<TelemetrySample>();
    let ring_pages = ring_bytes as u64 / 4096;
    assert!(
        first_job_faults < ring_pages,
        "the controller's loop thread took {first_job_faults} page faults in the first job \
         (the telemetry ring alone has {ring_pages} pages)"
    );
}

/// Minor page faults of a process's main thread, its loop thread, so far.
fn loop_thread_faults(pid: u32) -> u64 {
    let f = cell_shared::process::read_stat(pid, Some(pid)).expect("the controller's stat");
    f[7].parse().expect("minflt")
}

#[test]
fn status_reports_the_documented_keys() {
    let cell = Cell::start("status");
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{s}");
    assert_eq!(s["clock"], "lockstep");
    assert_eq!(s["controller"], "ijc");
    assert!(s.hal.drives_enabled, "{s}");
    assert_eq!(s.hal.fault, 0);
    // Lockstep loops spin and must not be FIFO (they would starve the cell)
    // nor reniced; on two CPUs the controller's is on the one apart from the
    // HAL's, unless a realtime cell beside it may hold that CPU.
    let sched = &s.loop_sched;
    assert!(sched.ends_with("nice 0, SCHED_OTHER"), "{s}");
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cpus == 2 && !cell_shared::rt::Sched::foreign_realtime_threads(&[]) {
        assert!(sched.starts_with("CPU "), "{s}");
    }
    assert_eq!(s.loop_allocations, 0, "{s}");
    for key in [
        "period_mean_ns",
        "period_max_ns",
        "compute_mean_ns",
        "compute_max_ns",
        "overruns",
        "underruns",
    ] {
        assert!(s["loop"][key].is_number(), "loop.{key} missing: {s}");
    }
    let t1 = s.tick;
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(cell.status().tick > t1, "ticks do not advance");

    let services = cell.json(&["services", "--json"]);
    let names: Vec<_> = services["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap().to_string())
        .collect();
    for n in [
        "cell/hal/feedback",
        "cell/controller/command",
        "cell/controller/telemetry",
        "cell/supervisor/rpc",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} not live: {names:?}");
    }
    let fb = services["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "cell/hal/feedback")
        .unwrap();
    assert_eq!(fb["type_name"], "cell::HalFeedback");
    assert_eq!(fb["publishers"], 1);
    assert!(fb["subscribers"].as_u64().unwrap() >= 1);
}

#[test]
fn a_second_job_while_one_runs_is_refused() {
    let cell = Cell::start("busy");
    let started = cell.json(&["run", "--json"]);
    let id = started["job_id"].as_u64().unwrap();
    let again = cell.cellctl(&["run"]);
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("running"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let done = cell.json(&["job", &id.to_string(), "--json"]);
    assert_eq!(done["job_id"], id);
    // Without an id, `job` means the current or last job.
    let waited = cell.job(&["job", "--wait", "--json"]);
    assert_eq!(waited.job_id, id);
    assert!(waited.samples > 0, "not a summary: {waited}");
}

#[test]
fn commands_without_a_cell_fail_plainly() {
    let _lock = cell_tests::lock();
    let out = std::process::Command::new(cell_tests::bin_dir().join("cellctl"))
        .args(["status"])
        .env("CELL_DOMAIN", "nobody-here")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no cell is running") && err.contains("nobody-here"),
        "{err}"
    );
    // cellctl's own node leaves the domain's iceoryx2 management file behind.
    let down = std::process::Command::new(cell_tests::repo().join("scripts/down.sh"))
        .arg("--quiet")
        .env("CELL_DOMAIN", "nobody-here")
        .status()
        .unwrap();
    assert!(down.success());
}

#[test]
fn bad_config_fails_at_start_naming_the_key() {
    let _lock = cell_tests::lock();
    let dir = std::env::temp_dir().join("cell-bad-config");
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read_to_string(cell_tests::repo().join("config/cell.toml")).unwrap();
    for (from, to, key) in [
        ("plate_kg = 0.008", "plate_kg = -0.008", "masses.plate_kg"),
        ("tick_hz = 20000.0", "tick_hz = 0.0", "cell.tick_hz"),
        ("forearm_m = 0.055", "", "forearm_m"),
        ("kp = 1000.0", "kp = \"stiff\"", "kp"),
    ] {
        let path = dir.join("cell.toml");
        std::fs::write(&path, good.replace(from, to)).unwrap();
        for bin in ["cell-hal", "cell-controller", "cell-supervisor"] {
            let out = std::process::Command::new(cell_tests::bin_dir().join(bin))
                .arg("--config")
                .arg(&path)
                .env("CELL_DOMAIN", "badcfg")
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{bin} accepted {to}");
            assert!(
                err.contains(key) && err.contains("cell.toml"),
                "{bin}: {err}"
            );
        }
    }
    let missing = std::process::Command::new(cell_tests::bin_dir().join("cell-hal"))
        .args(["--config", "/nonexistent/cell.toml"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/cell.toml"));
}
