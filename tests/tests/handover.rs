//! A candidate controller process beside the live one: shadow, hand-over,
//! rollback (lockstep, real processes). The candidate is the cell's own
//! cell-controller started by `cellctl shadow start`, as an operator does.

use cell_shared::rpc::CellState;
use cell_tests::{bin_dir, Cell, Job, Options, Status};
use std::process::{Command, Stdio};
use std::time::Duration;

/// A short default job.
const FEED: &str = "0.02";

fn run_quiet(cell: &Cell) -> Job {
    cell.job(&["run", "--feed", FEED, "--wait", "--json"])
}

/// Starts a job and waits until it moves.
fn start_job(cell: &Cell) -> u64 {
    start_job_at(cell, FEED)
}

fn start_job_at(cell: &Cell, feed: &str) -> u64 {
    let v = cell.json(&["run", "--feed", feed, "--json"]);
    let id = v["job_id"].as_u64().expect("job_id");
    cell.wait_until("the job runs", Duration::from_secs(20), |s| {
        s.state == CellState::Run
    });
    id
}

fn finish(cell: &Cell, id: u64) -> Job {
    cell.job(&["job", &id.to_string(), "--wait", "--json"])
}

fn shadow_start(cell: &Cell, args: &[&str]) -> serde_json::Value {
    let mut a = vec!["shadow", "start", "--json"];
    a.extend_from_slice(args);
    let v = cell.json(&a);
    assert_eq!(v["state"], "shadow", "{v}");
    assert!(v["ticks"].as_u64().unwrap() > 0, "{v}");
    v
}

fn handover(cell: &Cell, args: &[&str]) -> serde_json::Value {
    let mut a = vec!["handover", "--json"];
    a.extend_from_slice(args);
    cell.json(&a)
}

/// The job as it would be without hand-overs: what must not change.
fn same_physics(a: &Job, b: &Job) {
    assert_eq!(
        a.telemetry_digest, b.telemetry_digest,
        "the hand-over changed the job's telemetry:\n{a}\n{b}"
    );
    assert_eq!(b.ticks_missing, 0, "{b}");
    assert_eq!(b.underruns, 0, "{b}");
    assert_eq!(a.max_contour_error_m, b.max_contour_error_m);
}

#[test]
fn a_same_law_hand_over_mid_job_is_bit_identical_and_the_old_one_can_die() {
    let mut cell = Cell::start("hosame");
    let quiet = run_quiet(&cell);

    let id = start_job(&cell);
    let s = shadow_start(&cell, &[]);
    let shadow_pid = s["pid"].as_u64().unwrap() as u32;
    let st = cell.status();
    let shadow = st.shadow.as_ref().expect("a shadow in the status");
    assert_eq!(
        (shadow.pid, shadow.law.as_str()),
        (shadow_pid, "ijc"),
        "{st}"
    );
    assert_eq!(shadow.missed, 0, "{st}");
    assert_eq!(shadow.diff_max_a, [0.0; 3], "same law, same state: {st}");
    let h = handover(&cell, &[]);
    let tick = h["tick"].as_u64().unwrap();
    assert_eq!(h["live_pid"].as_u64(), Some(u64::from(shadow_pid)), "{h}");
    assert_eq!(h["reason"], "operator", "{h}");
    // The former live controller is the shadow now, and may die.
    let old = cell.pid("cell-controller").unwrap();
    assert_eq!(h["shadow_pid"].as_u64(), Some(u64::from(old)), "{h}");
    cell.kill("cell-controller", libc::SIGKILL);
    let done = finish(&cell, id);
    same_physics(&quiet, &done);
    assert_eq!((done.handovers, done.rollbacks), (1, 0), "{done}");
    let s = cell.wait_until("the dead shadow dropped", Duration::from_secs(10), |s| {
        s.shadow.is_none()
    });
    // Found gone while a tick waited for it, not merely silent for its timeout.
    assert!(s.handover.shadow_end.ends_with(": exited"), "{s}");
    assert!(s.healthy(), "{s}");
    assert!(tick > 0 && s.handover.live_pid == shadow_pid, "{s}");
    // The new live controller runs the next job as the old one did.
    let again = run_quiet(&cell);
    assert_eq!(again.telemetry_digest, quiet.telemetry_digest, "{again}");
    assert_eq!(s.loop_allocations, 0, "{s}");
}

#[test]
fn a_hand_over_to_cc_and_back_is_as_smooth_as_a_hot_swap() {
    let cell = Cell::start("hocc");
    let id = start_job(&cell);
    shadow_start(&cell, &["--law", "cc"]);
    let s = cell.status();
    let diff = s.shadow.as_ref().unwrap().diff_max_a;
    assert!(diff.iter().any(|d| *d > 0.0), "CC beside IJC differs: {s}");
    handover(&cell, &[]);
    let s = cell.status();
    assert_eq!(s.law_name(), "cc", "{s}");
    // The former live controller computes as the shadow, as the HAL counts.
    cell.wait_until(
        "the former controller shadows",
        Duration::from_secs(10),
        |s| s.shadow.as_ref().is_some_and(|i| i.ticks > 0),
    );
    let back = handover(&cell, &["--rollback"]);
    assert_eq!(back["reason"], "rollback", "{back}");
    let done = finish(&cell, id);
    assert_eq!((done.handovers, done.rollbacks), (1, 1), "{done}");
    assert_eq!(
        done.rollback_reasons,
        vec!["rollback".to_string()],
        "{done}"
    );
    assert_eq!(done.controller, "ijc+cc", "{done}");
    // Each law change steps the current by at most the CC term's bound,
    // as an in-process hot swap does.
    assert_eq!(done.switch_ticks.len(), 2, "{done}");
    assert_eq!(done.switch_bound_violations, 0, "{done}");
    assert_eq!(done.ticks_missing, 0, "{done}");
    let s = cell.status();
    assert!(s.healthy(), "{s}");
    assert_eq!(s.law_name(), "ijc", "{s}");
}

#[test]
fn a_candidate_past_a_bound_is_rolled_back_automatically() {
    let cell = Cell::start("horoll");
    // The candidate's gains: a thousandth of the paper's, its disturbance
    // observer all but off: the platform sags away from the path, across
    // it (contour error) or, on the approach, along it (tracking error).
    let mut cfg = std::fs::read_to_string(cell.dir.join("cell.toml")).unwrap();
    for (from, to) in [
        ("kp = 1000.0 ", "kp = 1.0 "),
        ("kv = 100.0 ", "kv = 1.0 "),
        ("dob_cutoff_rad_s = 1200.0 ", "dob_cutoff_rad_s = 1.0 "),
    ] {
        assert!(cfg.contains(from), "no '{from}' in the config");
        cfg = cfg.replace(from, to);
    }
    let weak = cell.dir.join("weak.toml");
    std::fs::write(&weak, cfg).unwrap();

    // A slow job: on a loaded machine the candidate may take a while to
    // start, and the hand-over must land inside the job.
    let id = start_job_at(&cell, "0.01");
    shadow_start(&cell, &["--config", weak.to_str().unwrap()]);
    handover(&cell, &[]);
    let s = cell.wait_until("rolled back", Duration::from_secs(20), |s| {
        s.handover.rollbacks == 1
    });
    let why = s.handover.reason.clone();
    assert!(why == "contour-error" || why == "tracking-error", "{s}");
    assert!(s.handover.trigger_tick > 0, "{s}");
    // The controller handed back takes the job up where the candidate
    // left it and finishes it.
    let done = finish(&cell, id);
    assert_eq!((done.handovers, done.rollbacks), (1, 1), "{done}");
    assert_eq!(done.rollback_reasons, vec![why], "{done}");
    assert_eq!(done.ticks_missing, 0, "{done}");
    assert!(cell.status().healthy());
}

#[test]
fn a_candidate_killed_or_stopped_in_shadow_changes_nothing() {
    let cell = Cell::start("hokill");
    let quiet = run_quiet(&cell);
    let id = start_job(&cell);
    let v = shadow_start(&cell, &[]);
    let pid = v["pid"].as_u64().unwrap() as i32;
    // SAFETY: a plain signal to the candidate the supervisor started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let done = finish(&cell, id);
    same_physics(&quiet, &done);
    let s = cell.wait_until("the candidate's end seen", Duration::from_secs(10), |s| {
        s.shadow.is_none() && !s.handover.shadow_end.is_empty()
    });
    assert!(s.healthy(), "{s}");

    // One that stops (SIGSTOP) is dropped after its timeout; `shadow stop`
    // ends another one.
    let id = start_job(&cell);
    let v = shadow_start(&cell, &[]);
    let pid = v["pid"].as_u64().unwrap() as i32;
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let s = cell.wait_until("the stopped shadow dropped", Duration::from_secs(20), |s| {
        s.shadow.is_none()
    });
    assert!(s.handover.shadow_end.contains("silent"), "{s}");
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let done = finish(&cell, id);
    same_physics(&quiet, &done);
    shadow_start(&cell, &[]);
    let out = cell.cellctl(&["shadow", "stop"]);
    assert!(out.status.success(), "{out:?}");
    let s = cell.wait_until("no shadow", Duration::from_secs(10), |s| s.shadow.is_none());
    assert!(s.healthy(), "{s}");
    let out = cell.cellctl(&["handover"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no shadow"));
}

/// Beside the live controller and its shadow, a third controller is
/// refused its command port by name; a second one started by hand, not
/// named the shadow, is refused by the HAL and gives up naming the live one.
#[test]
fn controllers_neither_live_nor_shadow_are_refused_by_name() {
    let cell = Cell::start("horogue");
    let live = cell.pid("cell-controller").unwrap();
    let quiet = run_quiet(&cell);
    let id = start_job(&cell);
    let out = second_controller(&cell);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("cell-controller (pid {live}) drives the robot")),
        "{err}"
    );
    let s = cell.status();
    assert!(s.handover.foreign_commands > 0, "{s}");
    let v = shadow_start(&cell, &[]);
    let out = second_controller(&cell);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("admits 2 publishers"), "{err}");
    assert!(err.contains(&format!("pid {live}")), "{err}");
    assert!(err.contains(&format!("pid {}", v["pid"])), "{err}");
    let done = finish(&cell, id);
    same_physics(&quiet, &done);
    let s: Status = cell.status();
    assert!(s.healthy(), "{s}");
}

fn second_controller(cell: &Cell) -> std::process::Output {
    Command::new(bin_dir().join("cell-controller"))
        .args(["--config", cell.dir.join("cell.toml").to_str().unwrap()])
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

#[test]
fn hand_over_is_refused_without_a_ready_shadow_and_rollback_without_a_hand_over() {
    let cell = Cell::start_with("horef", Options::default());
    let out = cell.cellctl(&["handover", "--rollback"]);
    assert_eq!(out.status.code(), Some(1));
    shadow_start(&cell, &[]);
    let out = cell.cellctl(&["handover", "--rollback"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to roll back"));
    let out = cell.cellctl(&["shadow", "start"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("a shadow runs already"));
    let out = cell.cellctl(&["shadow", "start", "--binary", "/etc/hostname"]);
    assert_eq!(out.status.code(), Some(1));
    // Between jobs a hand-over moves nothing either.
    let before = cell.status();
    let h = handover(&cell, &[]);
    assert_eq!(h["reason"], "operator", "{h}");
    let after = cell.status();
    assert!(after.healthy(), "{after}");
    let moved: f64 = (0..3)
        .map(|i| (before.platform_m.unwrap()[i] - after.platform_m.unwrap()[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(moved < 1e-5, "moved {moved} m");
}
