//! Second instances and impostor publishers: the loop channels admit the
//! publishers the channel table names, and whoever comes beyond them is
//! refused with the running process named, while the cell's job goes on
//! untouched. A controller beside the live one gets a command port, and
//! the HAL refuses its commands (`handover.rs` has the shadow's case).

use cell_shared::rpc::CellState;
use cell_tests::{bin_dir, Cell};
use std::process::{Command, Output};
use std::time::Duration;

/// Starts one of the cell's binaries, or the rogue, in the cell's domain and
/// waits for it to end (at most `limit`).
fn second(cell: &Cell, bin: &str, args: &[&str], limit: Duration) -> Output {
    let path = if bin == "cell-rogue" {
        std::path::PathBuf::from(env!("CARGO_BIN_EXE_cell-rogue"))
    } else {
        bin_dir().join(bin)
    };
    let mut cmd = Command::new(path);
    if bin != "cell-rogue" {
        cmd.arg("--config").arg(&cell.config);
    }
    let mut child = cmd
        .args(args)
        .env("CELL_DOMAIN", &cell.domain)
        .env("RUST_BACKTRACE", "0")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            // Still running: it was let in. Stopped, it fails the test.
            // SAFETY: signalling our own child.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn refused(out: &Output, what: &str, needles: &[String]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && out.status.code().is_some(),
        "{what} was not refused: {:?}\n{err}",
        out.status
    );
    assert!(!err.contains("panicked"), "{what}: {err}");
    for n in needles {
        assert!(err.contains(n.as_str()), "{what}: no '{n}' in:\n{err}");
    }
    println!("{what}: {}", err.lines().last().unwrap_or_default());
}

#[test]
fn second_loop_processes_and_impostor_publishers_are_refused_by_name() {
    let cell = Cell::start("second");
    let pid = |name: &str| cell.pid(name).unwrap();
    let quiet = cell.job(&["run", "--feed", "0.002", "--wait", "--json"]);
    let idle = cell.status();

    // A job runs while each intruder tries to join. A second controller
    // gets a command port and tries for a few seconds before it gives up:
    // it runs beside the others.
    let job = cell.json(&["run", "--feed", "0.002", "--json"]);
    let id = job["job_id"].as_u64().unwrap().to_string();
    let limit = Duration::from_secs(10);
    let controller = std::thread::scope(|scope| {
        let c = scope.spawn(|| second(&cell, "cell-controller", &[], limit));
        others(&cell, limit);
        c.join().unwrap()
    });
    refused(
        &controller,
        "a second cell-controller",
        &[
            format!(
                "cell-controller (pid {}) drives the robot",
                pid("cell-controller")
            ),
            "neither its live controller nor its shadow".into(),
        ],
    );
    // An impostor's commands (non-finite ones) reach the HAL, which
    // applies only the live controller's: counted and named, never screened.
    let out = second(&cell, "cell-rogue", &["command-nan"], limit);
    assert!(out.status.success(), "{out:?}");
    let s = cell.status();
    assert!(s.handover.foreign_commands >= 200, "{s}");
    assert_ne!(s.handover.foreign_pid, pid("cell-controller"), "{s}");
    let during = cell.status();
    assert!(
        during.state == CellState::Run || during.state == CellState::Approach,
        "the job ended before the intruders: {during}"
    );
    let done = cell.job(&["job", &id, "--wait", "--json"]);
    assert_eq!(
        done.telemetry_digest, quiet.telemetry_digest,
        "the intruders changed the job: {done}\n{quiet}"
    );
    let s = cell.status();
    assert_eq!(s.state, CellState::Done, "{s}");
    assert_eq!(s.reason, "", "{s}");
    assert!(s.hal.drives_enabled, "{s}");
    assert_eq!(s.hal.rejected_commands, idle.hal.rejected_commands);
    let services = cell.json(&["services", "--json"]);
    for name in ["cell/hal/feedback", "cell/controller/command"] {
        let row = services["services"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["name"] == name)
            .unwrap_or_else(|| panic!("no {name}: {services}"));
        assert_eq!(row["publishers"], 1, "{row}");
    }
}

/// The intruders other than a second controller, one after the other.
fn others(cell: &Cell, limit: Duration) {
    let pid = |name: &str| cell.pid(name).unwrap();
    let out = second(cell, "cell-hal", &["--lockstep"], limit);
    refused(
        &out,
        "a second cell-hal",
        &[
            "cell/hal/feedback admits 1 publisher".into(),
            format!("cell-hal (pid {})", pid("cell-hal")),
        ],
    );
    let out = second(cell, "cell-supervisor", &[], limit);
    refused(
        &out,
        "a second cell-supervisor",
        &[
            "cell/supervisor/rpc admits 1 server".into(),
            format!("cell-supervisor (pid {})", pid("cell-supervisor")),
        ],
    );
    let out = second(cell, "cell-rogue", &["feedback-copy"], limit);
    refused(
        &out,
        "an impostor HAL",
        &[format!("cell-hal (pid {})", pid("cell-hal"))],
    );
}

#[test]
fn a_feedback_service_made_with_room_for_two_is_refused() {
    // The forger's domain: no cell runs there until the HAL below tries.
    let cell = Cell::start("forged");
    let domain = format!("{}f", cell.domain);
    let mut forger = Command::new(env!("CARGO_BIN_EXE_cell-rogue"))
        .args(["forge-feedback", "20"])
        .env("CELL_DOMAIN", &domain)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(forger.stdout.as_mut().unwrap()),
        &mut line,
    )
    .unwrap();
    assert!(line.starts_with("forged"), "{line}");
    let out = Command::new(bin_dir().join("cell-hal"))
        .arg("--config")
        .arg(&cell.config)
        .arg("--lockstep")
        .env("CELL_DOMAIN", &domain)
        .output()
        .unwrap();
    let _ = forger.kill();
    let _ = forger.wait();
    cell_shared::ipc::remove_domain(&domain);
    refused(
        &out,
        "a HAL in a forged domain",
        &["cell/hal/feedback was created by another program with room for 2 publishers".into()],
    );
}

#[test]
fn readers_beyond_the_subscriber_limit_are_told_the_slots_are_taken() {
    let cell = Cell::start("slots");
    // cell/supervisor/hal_request has 4 subscriber slots; the HAL holds one.
    let mut held = Vec::new();
    for i in 0..3 {
        held.push(cell.logger(
            &cell.dir.join(format!("held{i}.mcap")),
            &["--channels", "hal_request"],
        ));
    }
    let out = Command::new(bin_dir().join("cell-logger"))
        .args(["--channels", "hal_request", "--duration", "2", "--out"])
        .arg(cell.dir.join("late.mcap"))
        .arg("--config")
        .arg(&cell.config)
        .env("CELL_DOMAIN", &cell.domain)
        .output()
        .unwrap();
    refused(
        &out,
        "a fourth logger",
        &[
            "the cell runs, but all 4 subscriber slots of cell/supervisor/hal_request are taken"
                .into(),
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("no cell in domain"), "{err}");
    drop(held);
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{s}");
}
