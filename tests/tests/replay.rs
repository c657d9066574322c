//! `cellctl replay`: a recorded lockstep job with a hot swap in it, fed back
//! through the controller's own `Cycle` offline, gives every command bit for
//! bit; another law is replayed open loop; files that are no recording, are
//! cut short or lack a channel are refused by name.

use cell_tests::{bin_dir, Cell, Job, Reaped};
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn logger(cell: &Cell, out: &Path, channels: Option<&str>) -> Reaped {
    match channels {
        Some(ch) => cell.logger(out, &["--channels", ch]),
        None => cell.logger(out, &[]),
    }
}

/// A logger started outside the repository with no `--config`: it finds the
/// running cell's config by itself and keeps it in the recording.
fn logger_elsewhere(cell: &Cell, out: &Path) -> Reaped {
    let mut child = Command::new(bin_dir().join("cell-logger"))
        .arg("--out")
        .arg(out)
        .current_dir("/")
        .env_remove("CELL_CONFIG")
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = cell_tests::stderr_lines(&mut child);
    let mut seen = Vec::new();
    while let Ok(line) = rx.recv_timeout(Duration::from_secs(20)) {
        if line.starts_with("cell-logger: all channels attached") {
            return Reaped::new(child);
        }
        seen.push(line);
    }
    panic!("the logger did not attach:\n{}", seen.join("\n"));
}

fn stop(mut logger: Reaped) {
    // SAFETY: signalling our own child.
    unsafe { libc::kill(logger.id() as i32, libc::SIGINT) };
    assert!(logger.wait().unwrap().success());
}

/// `cellctl replay` with no cell: it needs none.
fn replay(cell: &Cell, args: &[&str]) -> Output {
    Command::new(bin_dir().join("cellctl"))
        .arg("replay")
        .args(args)
        .arg("--config")
        .arg(&cell.config)
        .env("CELL_DOMAIN", "replay-needs-no-cell")
        .stdin(Stdio::null())
        .output()
        .expect("cellctl runs")
}

/// `cellctl replay` of the recording alone: another directory, no config.
fn replay_alone(args: &[&str]) -> Output {
    Command::new(bin_dir().join("cellctl"))
        .arg("replay")
        .args(args)
        .current_dir("/")
        .env_remove("CELL_CONFIG")
        .env("CELL_DOMAIN", "replay-needs-no-cell")
        .stdin(Stdio::null())
        .output()
        .expect("cellctl runs")
}

fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "not JSON ({e}): {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// Records a CC job switched to IJC a quarter of the way in and back to CC
/// halfway, and returns its id and summary once the recording is closed.
fn record_a_switched_cc_job(cell: &Cell, file: &Path) -> (u64, Job) {
    let rec = logger_elsewhere(cell, file);
    // Half the default feed: the job outlasts the two switches however fast
    // the cell runs beside the `cellctl` calls.
    let started = cell.json(&["run", "--controller", "cc", "--feed", "0.04", "--json"]);
    let job = started["job_id"].as_u64().unwrap();
    // Switch on the contour (in the approach both laws command the same):
    // to IJC a quarter of the way in, back to CC halfway.
    let id = job.to_string();
    for (law, at) in [("ijc", 0.25), ("cc", 0.5)] {
        wait_for_progress(cell, &id, at);
        assert_eq!(cell.json(&["switch", law, "--json"])["controller"], law);
    }
    let summary = cell.job(&["job", &job.to_string(), "--wait", "--json"]);
    assert_eq!(summary.ticks_missing, 0, "{summary}");
    // Named after every law it ran, in order, not the last one.
    assert_eq!(summary.controller, "cc+ijc", "{summary}");
    let switches = summary.switch_ticks.len();
    assert!(switches >= 2, "{summary}");
    // A stretch of holding after the job, so the recording ends outside it.
    std::thread::sleep(Duration::from_millis(50));
    stop(rec);
    (job, summary)
}

/// Waits until job `id` has covered the fraction `at` of its contour,
/// failing if it ends first.
fn wait_for_progress(cell: &Cell, id: &str, at: f64) {
    loop {
        let p = cell.json(&["job", id, "--json"]);
        assert!(
            p["state"] == "approach" || p["state"] == "run",
            "the job ended before the switch: {p}"
        );
        if p["progress"].as_f64().unwrap() >= at * p["total"].as_f64().unwrap() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The recording alone replays every command of the job exactly; returns the
/// replay's report.
fn assert_replays_bit_for_bit(path: &str, job: u64, summary: &Job) -> serde_json::Value {
    let out = replay_alone(&[path, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = json(&out);
    assert_eq!(r["mismatches"], 0, "{r}");
    assert_eq!(r["first_mismatch_tick"], serde_json::Value::Null, "{r}");
    assert_eq!(r["max_abs_diff_a"], 0.0, "{r}");
    assert_eq!(r["open_loop"], false, "{r}");
    assert_eq!(r["lost_at_tick"], serde_json::Value::Null, "{r}");
    assert!(r["jobs"].as_array().unwrap().contains(&job.into()), "{r}");
    let job_ticks = (summary.duration_s * 20_000.0) as u64;
    assert!(
        r["commands_compared"].as_u64().unwrap() > job_ticks,
        "{r} against a job of {job_ticks} ticks"
    );
    assert_eq!(r["ticks"], r["commands_compared"], "{r}");
    r
}

/// The recording's first law without its switches: the IJC stretch differs,
/// and a regression run fails with exit status 2.
fn assert_unswitched_replay_differs_from_the_switch(cell: &Cell, path: &str, summary: &Job) {
    let out = replay(cell, &[path, "--controller", "cc", "--json"]);
    assert_eq!(out.status.code(), Some(2));
    let unswitched = json(&out);
    assert_eq!(unswitched["open_loop"], false, "{unswitched}");
    let first = unswitched["first_mismatch_tick"].as_u64().unwrap();
    let switched_at = summary.switch_ticks[0];
    assert!(first >= switched_at, "{unswitched} {summary}");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("differ from the recording"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The other law, open loop on the same samples: said so, and it differs.
fn assert_other_law_replays_open_loop(cell: &Cell, path: &str) {
    let out = replay(cell, &[path, "--controller", "ijc", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let o = json(&out);
    assert_eq!(o["open_loop"], true, "{o}");
    assert_eq!(o["controller"], "ijc", "{o}");
    assert!(o["mismatches"].as_u64().unwrap() > 0, "{o}");
    assert!(o["max_abs_diff_a"].as_f64().unwrap() > 0.0, "{o}");
    let text = replay(cell, &[path, "--controller", "ijc"]);
    assert!(
        String::from_utf8_lossy(&text.stdout).contains("open loop"),
        "{}",
        String::from_utf8_lossy(&text.stdout)
    );
}

/// A recording cut short: replayed to its last whole chunk, or refused by
/// name; never a panic, never a silent full-length answer.
fn assert_cut_recording_is_short_or_refused(cell: &Cell, file: &Path, whole: &serde_json::Value) {
    let bytes = std::fs::read(file).unwrap();
    let cut = cell.dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = replay(cell, &[cut.to_str().unwrap(), "--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    if out.status.success() {
        let c = json(&out);
        assert!(err.contains("cut short"), "{err}");
        assert_eq!(c["mismatches"], 0, "{c}");
        assert!(c["ticks"].as_u64() < whole["ticks"].as_u64(), "{c}");
    } else {
        assert!(err.contains("cut.mcap"), "{err}");
    }
}

fn assert_junk_and_missing_files_are_refused_by_name(cell: &Cell) {
    let junk = cell.dir.join("junk.mcap");
    std::fs::write(&junk, b"this is not an MCAP file, just text\n").unwrap();
    let out = replay(cell, &[junk.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("junk.mcap") && err.contains("not a cell recording"),
        "{err}"
    );
    let missing = replay(cell, &[cell.dir.join("nowhere.mcap").to_str().unwrap()]);
    assert_eq!(missing.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nowhere.mcap"));
}

#[test]
fn a_recorded_cc_job_with_a_switch_replays_bit_for_bit() {
    let cell = Cell::start("replay");
    let file = cell.dir.join("job.mcap");
    let (job, summary) = record_a_switched_cc_job(&cell, &file);
    let path = file.to_str().unwrap();
    let whole = assert_replays_bit_for_bit(path, job, &summary);
    assert_unswitched_replay_differs_from_the_switch(&cell, path, &summary);
    assert_other_law_replays_open_loop(&cell, path);
    assert_cut_recording_is_short_or_refused(&cell, &file, &whole);
    assert_junk_and_missing_files_are_refused_by_name(&cell);
}

#[test]
fn a_recording_without_the_channels_replay_needs_is_refused_by_name() {
    let cell = Cell::start("replaych");
    let only_status = cell.dir.join("status.mcap");
    let rec = logger(&cell, &only_status, Some("hal/status"));
    cell.job(&["run", "--wait", "--json"]);
    stop(rec);
    let out = replay(&cell, &[only_status.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("cell/controller/telemetry"), "{err}");

    let no_reference = cell.dir.join("telemetry.mcap");
    let rec = logger(&cell, &no_reference, Some("telemetry"));
    cell.job(&["run", "--wait", "--json"]);
    stop(rec);
    let out = replay(&cell, &[no_reference.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("cell/supervisor/reference"), "{err}");
}

/// A realtime recording in which the controller skipped ticks (it was
/// stopped for 2 ms at a time, so the newest sample won): replay follows the
/// recorded ticks and still matches every command.
#[test]
fn a_realtime_recording_with_skipped_ticks_replays_bit_for_bit() {
    let cell = Cell::start_with(
        "replayrt",
        cell_tests::Options {
            clock: "--realtime",
            controller: "cc",
            ..Default::default()
        },
    );
    // Replay starts where the controller's state is known: a tick with the
    // drives off. So the recording starts with them off.
    let ok = |args: &[&str]| {
        let out = cell.cellctl(args);
        assert!(
            out.status.success(),
            "cellctl {args:?}: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            cell.logs()
        );
    };
    ok(&["disable"]);
    let file = cell.dir.join("rt.mcap");
    let rec = logger(&cell, &file, None);
    ok(&["enable"]);
    let started = cell.json(&["run", "--json"]);
    let controller = cell.pid("cell-controller").unwrap() as i32;
    for _ in 0..5 {
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: signalling our own child; CONT follows at once.
        unsafe { libc::kill(controller, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(2));
        unsafe { libc::kill(controller, libc::SIGCONT) };
    }
    let id = started["job_id"].to_string();
    // On a loaded machine a stop can outlast the drives' 5 ms watchdog (the
    // CONT comes late): the job then ends in a fault, and its recording must
    // replay all the same.
    let waited = cell.cellctl(&["job", &id, "--wait", "--json"]);
    if waited.status.success() {
        let v = json(&waited);
        let summary = Job::from_json(v.clone())
            .unwrap_or_else(|e| panic!("job {id}: not a job summary ({e}): {v}"));
        assert!(summary.skipped_ticks > 0, "{summary}");
        assert_eq!(summary.telemetry_lost, 0, "{summary}");
    } else {
        let err = String::from_utf8_lossy(&waited.stderr);
        assert!(err.contains("controller timeout"), "{err}");
    }
    stop(rec);
    let out = replay(&cell, &[file.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = json(&out);
    assert_eq!(r["sync"], "drives off", "{r}");
    assert_eq!(r["mismatches"], 0, "{r}");
    assert_eq!(r["lost_at_tick"], serde_json::Value::Null, "{r}");
    assert!(r["skipped_ticks"].as_u64().unwrap() > 0, "{r}");
    assert!(
        r["jobs"].as_array().unwrap().contains(&started["job_id"]),
        "{r}"
    );
}
