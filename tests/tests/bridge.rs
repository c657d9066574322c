//! Cells on a zenoh network: `cell-bridge`, `cellctl --remote`, `cell-logger
//! --remote`. Every endpoint is on loopback (127.0.0.1).

use cell_shared::remote::Remote;
use cell_shared::rpc::CellState;
use cell_tests::{bin_dir, bridge_edits, free_port, Cell, Options, Reaped};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn bridged(port: u16, connect: Option<u16>, allow_control: bool) -> Options {
    Options {
        config_edits: bridge_edits(port, connect, allow_control),
        ..Options::default()
    }
}

fn text(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn fleet(endpoint: &str) -> serde_json::Value {
    let out = Command::new(bin_dir().join("cellctl"))
        .args(["--remote", endpoint, "fleet", "--json"])
        .env_remove("CELL_DOMAIN")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn two_cells_with_a_bridge_each_are_one_fleet() {
    let (pa, pb) = (free_port(), free_port());
    let mut a = Cell::start_with("fleeta", bridged(pa, None, false));
    a.bridge(&endpoint(pa));
    let mut b = Cell::start_beside(&a, "fleetb", bridged(pb, Some(pa), false));
    b.bridge(&endpoint(pb));
    // Either bridge's endpoint shows both cells once the two routers meet.
    for port in [pa, pb] {
        let t0 = Instant::now();
        let v = loop {
            let v = fleet(&endpoint(port));
            if v["cells"].as_array().map_or(0, Vec::len) >= 2
                || t0.elapsed() > Duration::from_secs(10)
            {
                break v;
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let names: Vec<&str> = v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        let mut want = vec![a.domain.as_str(), b.domain.as_str()];
        want.sort();
        assert_eq!(names, want, "{v}");
        for c in v["cells"].as_array().unwrap() {
            for key in ["name", "state", "clock", "controller", "tick", "fault"] {
                assert!(c.get(key).is_some(), "{key} missing: {c}");
            }
            assert_eq!(c["state"], "idle", "{c}");
            assert_eq!(c["clock"], "lockstep", "{c}");
            assert_eq!(c["fault"], serde_json::Value::Null, "{c}");
        }
    }
    // Without --remote, fleet says what it needs.
    let out = a.cellctl(&["fleet"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("--remote"), "{}", text(&out));
}

#[test]
fn the_network_may_watch_and_stop_but_not_move_without_allow_control() {
    let port = free_port();
    let mut cell = Cell::start_with("brro", bridged(port, None, false));
    let e = endpoint(port);
    cell.bridge(&e);
    // Status: the same document as the local one.
    let out = cell.remote(&e, &["status", "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let remote: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let local = cell.status();
    let keys = |v: &serde_json::Value| {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(keys(&remote), keys(local.json()));
    assert_eq!(remote["domain"], local["domain"]);
    assert_eq!(remote["state"], "idle");
    // Moving is refused, with how to allow it; nothing starts.
    for args in [
        vec!["run"],
        vec!["switch", "cc"],
        vec!["enable"],
        vec!["clock", "realtime"],
    ] {
        let out = cell.remote(&e, &args);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {}", text(&out));
        assert!(
            text(&out).contains("allow_control = true"),
            "{args:?}: {}",
            text(&out)
        );
    }
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{s}");
    assert_eq!(s.job_id, 0, "{s}");
    assert_eq!(s.law_name(), "ijc", "{s}");
    // Stopping is always allowed, with the local command's answers.
    let local = cell.cellctl(&["abort"]);
    let out = cell.remote(&e, &["abort"]);
    assert_eq!(out.status.code(), local.status.code(), "{}", text(&out));
    assert!(text(&out).contains("no job is running"), "{}", text(&out));
    let out = cell.remote(&e, &["disable"]);
    assert!(out.status.success(), "{}", text(&out));
    let s = cell.status();
    assert!(!s.hal.drives_enabled, "{s}");
    // A malformed query gets an error reply; the bridge keeps answering.
    let client = Remote::connect(&e, None, None).unwrap();
    let key = cell_shared::remote::key(&cell.domain, "rpc");
    for garbage in [vec![], vec![0xff; 7], b"{\"Run\":1}".to_vec()] {
        let replies = client
            .query(&key, Some(garbage.clone()), Duration::from_secs(5))
            .unwrap();
        assert_eq!(replies.len(), 1, "{garbage:?}: {replies:?}");
        let err = replies[0].as_ref().expect_err("an error reply");
        assert!(err.contains("malformed") || err.contains("empty"), "{err}");
    }
    let out = cell.remote(&e, &["status", "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    // An unknown cell on the network: exit 3, and the way to list them.
    let out = Command::new(bin_dir().join("cellctl"))
        .args(["--remote", &e, "--cell", "nosuchcell", "status"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    assert!(text(&out).contains("fleet"), "{}", text(&out));
}

/// `cell-logger --remote`, returned once every channel is attached.
fn remote_logger(e: &str, cell: &str, out: &std::path::Path) -> Reaped {
    let mut child = Command::new(bin_dir().join("cell-logger"))
        .args(["--remote", e, "--cell", cell, "--no-scene", "--out"])
        .arg(out)
        .env_remove("CELL_DOMAIN")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = cell_tests::stderr_lines(&mut child);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        if let Ok(line) = rx.recv_timeout(Duration::from_millis(100)) {
            if line.starts_with("cell-logger: all channels attached") {
                return Reaped::new(child);
            }
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    panic!("the remote logger did not attach");
}

#[test]
fn a_remote_recording_of_a_remote_job_has_every_tick_and_replays() {
    let port = free_port();
    let mut cell = Cell::start_with("brrec", bridged(port, None, true));
    let e = endpoint(port);
    cell.bridge(&e);
    let file = cell.dir.join("remote.mcap");
    let logger = remote_logger(&e, &cell.domain, &file);
    // The job is started and followed over the network.
    let out = cell.remote(&e, &["run", "--controller", "cc", "--wait", "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let job: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(job["controller"], "cc", "{job}");
    assert_eq!(job["ticks_missing"], 0, "{job}");
    // The same summary as the local command prints.
    let local = cell.json(&["job", &job["job_id"].to_string(), "--json"]);
    assert_eq!(local, job);
    let child = logger.into_inner();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let summary = String::from_utf8_lossy(&out.stdout);
    let telemetry = summary
        .lines()
        .find(|l| l.starts_with("cell/controller/telemetry"))
        .unwrap_or_else(|| panic!("{summary}"));
    assert!(telemetry.contains(" lost=0 "), "{summary}");
    // Every tick of the job is in the file: the controller replays it
    // command for command.
    let out = Command::new(bin_dir().join("cellctl"))
        .args(["replay", file.to_str().unwrap(), "--json", "--config"])
        .arg(&cell.config)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["mismatches"], 0, "{r}");
    assert!(
        r["commands_compared"].as_u64().unwrap() >= job["samples"].as_u64().unwrap(),
        "{r}\n{job}"
    );
}

#[test]
fn killing_a_bridge_mid_job_leaves_the_job_and_the_cell_untouched() {
    let port = free_port();
    let mut cell = Cell::start_with("brkill", bridged(port, None, true));
    let e = endpoint(port);
    cell.bridge(&e);
    let started = cell.remote(&e, &["run", "--feed", "0.02", "--json"]);
    assert!(started.status.success(), "{}", text(&started));
    let job: serde_json::Value = serde_json::from_slice(&started.stdout).unwrap();
    let t0 = Instant::now();
    while cell.status().state != CellState::Run {
        assert!(t0.elapsed() < Duration::from_secs(20), "the job never ran");
        std::thread::sleep(Duration::from_millis(5));
    }
    cell.kill("cell-bridge", libc::SIGKILL);
    let s = cell.status();
    assert_eq!(
        s.state,
        CellState::Run,
        "the job did not outlive the bridge: {s}"
    );
    let with_kill = cell.job(&["job", &job["job_id"].to_string(), "--wait", "--json"]);
    assert_eq!(with_kill.ticks_missing, 0, "{with_kill}");
    // The same job again, no bridge anywhere: bit for bit the same.
    let alone = cell.job(&["run", "--feed", "0.02", "--wait", "--json"]);
    assert_eq!(
        with_kill.telemetry_digest, alone.telemetry_digest,
        "{with_kill}\n{alone}"
    );
    let s = cell.status();
    assert_eq!(s.state, CellState::Done, "{s}");
    assert_eq!(s.reason, "", "{s}");
    // The remote side says the cell is gone, with exit 3.
    let out = cell.remote(&e, &["status"]);
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
}
