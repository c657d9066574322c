//! Hostile input, second round: rogue references, a locked-out operator, a
//! stopped supervisor, a FIFO as a point set, tampered or foreign iceoryx2
//! files, and the messages a user sees. Every test starts the real binaries,
//! with a rogue process where one is needed.

use cell_shared::rpc::CellState;
use cell_tests::{bin_dir, repo, Cell, Options, Status};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// How far the platform moved between two statuses [m].
fn moved(a: &Status, b: &Status) -> f64 {
    let known = |s: &Status| {
        s.platform_m
            .unwrap_or_else(|| panic!("no position yet: {s}"))
    };
    let (a, b) = (known(a), known(b));
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// A RESET-flagged sample far from the robot is refused like any other, in
/// both clocks: nothing moves, nothing starts.
#[test]
fn a_reset_flag_exempts_no_reference_from_the_limits() {
    for (name, clock) in [("resetrt", "--realtime"), ("resetls", "--lockstep")] {
        let cell = Cell::start_with(
            name,
            Options {
                clock,
                ..Options::default()
            },
        );
        let before = cell.wait_until("drives on", Duration::from_secs(20), |v| {
            v.hal.drives_enabled && v.processes.controller
        });
        cell.rogue(&["reference-reset-far"]);
        let after = cell.wait_until("the refusal", Duration::from_secs(5), |v| {
            v.reference_rejected > before.reference_rejected
        });
        std::thread::sleep(Duration::from_millis(600));
        let later = cell.status();
        assert!(
            moved(&before, &later) < 50e-6,
            "{clock}: the platform moved {} m: {before}\n{later}",
            moved(&before, &later)
        );
        assert!(later.hal.drives_enabled, "{later}");
        assert_eq!(after.job_id, before.job_id, "a rogue job started: {after}");
        // The cell still runs real jobs.
        let out = cell.cellctl(&["run", "--wait", "--json"]);
        assert!(
            out.status.success(),
            "{clock}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// A refused block with a huge job id leaves nothing behind: the next job
/// runs; and a job the controller refuses fails with the reason, never hangs.
#[test]
fn a_refused_rogue_job_does_not_wedge_later_jobs() {
    let cell = Cell::start("wedge");
    cell.rogue(&["reference-far-huge-id"]);
    cell.wait_until("the refusal", Duration::from_secs(5), |v| {
        v.reference_rejected >= 1
    });
    for _ in 0..2 {
        let out = cell.cellctl(&["run", "--wait", "--json", "--timeout", "60"]);
        assert!(
            out.status.success(),
            "a job after the rogue one failed: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            cell.logs()
        );
    }
    let s = cell.status();
    assert!(s.job_id < 1000, "job ids jumped: {s}");
}

/// Abort and disable work with every RPC client slot held by idle clients;
/// an ordinary command then says why it cannot get through.
#[test]
fn the_operator_can_always_stop_the_robot() {
    let cell = Cell::start("lockout");
    let mut holder = Command::new(bin_dir().join("cell-rogue"))
        .args(["rpc-hold", "64", "30"])
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(holder.stdout.as_mut().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.contains("held 32 clients"), "{line}");
    let out = cell.cellctl(&["run", "--feed", "0.005"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("client slots taken"), "{err}");
    assert!(err.contains("abort"), "{err}");
    for (cmd, needle) in [("abort", "no job is running"), ("disable", "")] {
        let out = cell.cellctl(&[cmd]);
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!text.contains("client"), "{cmd} was blocked: {text}");
        if needle.is_empty() {
            assert!(out.status.success(), "{cmd}: {text}");
        } else {
            assert!(text.contains(needle), "{cmd}: {text}");
        }
    }
    let _ = holder.kill();
    let _ = holder.wait();
    // The dead holder's slots come back.
    let t0 = Instant::now();
    while !cell.cellctl(&["status"]).status.success() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "slots not reclaimed"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let s = cell.status();
    assert!(!s.hal.drives_enabled, "{s}");
}

/// Stopped and continued, the supervisor carries on; stopped long enough
/// for the controller to give the job up, it learns so and fails the job.
#[test]
fn a_stopped_supervisor_lives_and_agrees_with_the_controller() {
    let cell = Cell::start_with(
        "supstop",
        Options {
            config_edits: vec![(
                "lockstep_reference_wait_ms = 1000".into(),
                "lockstep_reference_wait_ms = 300".into(),
            )],
            ..Options::default()
        },
    );
    let pid = cell.pid("cell-supervisor").unwrap() as i32;
    for _ in 0..10 {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(pid, libc::SIGSTOP) };
        std::thread::sleep(Duration::from_millis(100));
        unsafe { libc::kill(pid, libc::SIGCONT) };
        std::thread::sleep(Duration::from_millis(100));
    }
    let s = cell.wait_until("supervisor answers", Duration::from_secs(5), |v| {
        v.processes.supervisor
    });
    assert_eq!(s.state, CellState::Idle, "{s}");
    // A long, slow job: stop the supervisor while it streams.
    let waiter = Command::new(bin_dir().join("cellctl"))
        .args(["run", "--feed", "0.002", "--wait", "--json"])
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let running = cell.wait_until("the job runs", Duration::from_secs(20), |v| {
        v.state == CellState::Run
    });
    // Stopped until the controller itself gives the job up, as its own
    // status says: how long the reference in flight lasts depends on how
    // fast the lockstep cell runs, never on a fixed stop.
    let node = cell_shared::ipc::node_in(&cell.domain, "hostile-test", false).unwrap();
    let statuses =
        cell_shared::ipc::subscriber(&node, &cell_shared::channels::CONTROLLER_STATUS, None)
            .unwrap();
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let t0 = Instant::now();
    let mut given_up = false;
    while !given_up && t0.elapsed() < Duration::from_secs(60) {
        while let Ok(Some(s)) = statuses.receive() {
            given_up |= s.given_up_job_id == running.job_id;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert!(
        given_up,
        "the controller never gave job {} up with its supervisor stopped for 60 s",
        running.job_id
    );
    let out = waiter.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("gave the job up"), "{err}");
    let s = cell.wait_until("idle again", Duration::from_secs(5), |v| {
        v.state != CellState::Run && v.state != CellState::Approach
    });
    assert!(s.processes.supervisor, "{s}");
}

/// A FIFO as a point set is refused at once; the supervisor keeps answering.
#[test]
fn a_fifo_as_trajectory_is_refused_and_the_supervisor_answers() {
    let cell = Cell::start("fifo");
    let fifo = cell.dir.join("points.fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let t0 = Instant::now();
    let out = cell.cellctl(&["run", "--trajectory", fifo.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a regular file"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert!(cell.cellctl(&["status"]).status.success());
}

/// Every file of the domain is owner-only, the management file included;
/// a tampered one is refused by name.
#[test]
fn domain_files_are_owner_only_and_tampering_is_named() {
    use std::os::unix::fs::PermissionsExt;
    let cell = Cell::start("perms");
    let prefix = format!("{}_{}_", cell.domain, unsafe { libc::getuid() });
    let mut mgmt = None;
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) {
            let mode = e.metadata().unwrap().permissions().mode() & 0o777;
            assert_eq!(mode & 0o077, 0, "{name} is {mode:o}");
            if name.ends_with(".global_mgmt") {
                mgmt = Some(e.path());
            }
        }
    }
    let mgmt = mgmt.expect("the management file");
    // Overwritten (as another user could have, were it open): named, refused.
    let saved = std::fs::read(&mgmt).unwrap();
    std::fs::write(&mgmt, b"garbage garbage garbage").unwrap();
    let out = cell.cellctl(&["status"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0));
    assert!(
        err.contains("tampered") && err.contains(".global_mgmt"),
        "{err}"
    );
    std::fs::write(&mgmt, saved).unwrap();
    assert!(cell.cellctl(&["status"]).status.success());
}

/// Another user gets an iceoryx2 root of their own: with root's
/// /tmp/iceoryx2 closed to them, they still get a plain answer.
#[test]
fn another_user_has_a_root_of_their_own() {
    if unsafe { libc::getuid() } != 0 || Command::new("setpriv").arg("--help").output().is_err() {
        println!("skipped: needs root and setpriv to run as another user");
        return;
    }
    let _ = std::fs::create_dir_all("/tmp/iceoryx2");
    let nobody_root = "/tmp/iceoryx2-65534";
    let _ = std::fs::remove_dir_all(nobody_root);
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(bin_dir().join("cellctl"))
        .arg("status")
        .env("CELL_DOMAIN", "othersuser")
        .current_dir("/tmp")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("no cell is running"), "{err}");
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let m = std::fs::metadata(nobody_root).unwrap();
    assert_eq!((m.uid(), m.permissions().mode() & 0o777), (65534, 0o700));
    let _ = std::fs::remove_dir_all(nobody_root);
}

/// Messages: a dead supervisor is named as such, a closed stdout is a quiet
/// exit, and an empty domain is left empty.
#[test]
fn messages_say_what_happened() {
    let mut cell = Cell::start("msgs");
    // `cellctl status | head -1`.
    let mut child = Command::new(bin_dir().join("cellctl"))
        .arg("status")
        .env("CELL_DOMAIN", &cell.domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");

    cell.kill("cell-supervisor", libc::SIGKILL);
    let out = cell.cellctl(&["status"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{text}{err}");
    assert!(
        text.contains("supervisor is not running") && text.contains("hal up"),
        "{text}"
    );
    // Disable works without a supervisor.
    let out = cell.cellctl(&["disable"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let empty = format!("empty{}", std::process::id());
    let prefix = format!("{empty}_{}_", unsafe { libc::getuid() });
    let out = Command::new(bin_dir().join("cellctl"))
        .arg("status")
        .env("CELL_DOMAIN", &empty)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "cellctl left {left:?}");
}

/// up.sh says how the drives are after restarting a supervisor.
#[test]
fn up_sh_tells_the_truth_about_the_drives_after_a_restart() {
    let _lock = cell_tests::lock();
    let domain = format!("upsh{}", std::process::id() % 100_000);
    let run = std::env::temp_dir().join(format!("cell-test-{domain}"));
    let _ = std::fs::remove_dir_all(&run);
    let up = |args: &[&str]| {
        Command::new(repo().join("scripts/up.sh"))
            .args(args)
            .env("CELL_DOMAIN", &domain)
            .env("CELL_RUN_DIR", &run)
            .env("CELL_BIN_DIR", bin_dir())
            .output()
            .unwrap()
    };
    let out = up(&["--lockstep"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pid: i32 = std::fs::read_to_string(run.join("supervisor.pid"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    unsafe { libc::kill(pid, libc::SIGKILL) };
    std::thread::sleep(Duration::from_millis(300));
    let out = up(&["--lockstep"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let _ = Command::new(repo().join("scripts/down.sh"))
        .env("CELL_DOMAIN", &domain)
        .env("CELL_RUN_DIR", &run)
        .output();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("the drives are on, as they were"), "{text}");
}

/// Out-of-range durations and files that never end are refused by name
/// before anything starts: no panic, no silent default.
#[test]
fn absurd_durations_and_endless_files_are_refused_by_name() {
    let run = |bin: &str, args: &[&str]| {
        let out = Command::new(bin_dir().join(bin))
            .args(args)
            .env("CELL_DOMAIN", "nocellhere")
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    for v in ["1e30", "inf", "nan", "-1", "18446744073709551615"] {
        let (code, err) = run("cellctl", &["run", "--wait", &format!("--timeout={v}")]);
        assert_eq!(code, Some(2), "--timeout={v}: {err}");
        assert!(
            err.contains("864000") || err.contains("not a number"),
            "{err}"
        );
        let (code, err) = run("cell-logger", &[&format!("--duration={v}")]);
        assert_eq!(code, Some(2), "--duration={v}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let (code, err) = run("cell-hal", &["--config", "/dev/zero"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("/dev/zero") && err.contains("not a regular file"),
        "{err}"
    );
    let (code, err) = run("cellctl", &["report", "/dev/zero"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("not a regular file"), "{err}");
}

/// Another user's file in a domain locks no one out unless it stands where
/// the cell opens its own, and `down.sh` says what it could not remove.
#[test]
fn another_users_stray_file_in_the_domain_locks_no_one_out() {
    use std::os::unix::fs::MetadataExt;
    let cell = Cell::start("squat");
    // SAFETY: getuid has no preconditions.
    let me = unsafe { libc::getuid() };
    let as_nobody = |args: &[&str]| {
        Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .args(args)
            .output()
            .unwrap()
    };
    let stray = format!("/dev/shm/{}_{me}_x", cell.domain);
    assert!(as_nobody(&["touch", &stray]).status.success());
    assert_eq!(std::fs::metadata(&stray).unwrap().uid(), 65534);
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{s}");
    let job = cell.job(&["run", "--feed", "0.05", "--wait", "--json"]);
    assert_eq!(job.ticks_missing, 0, "{job}");
    let out = cell.cellctl(&["switch", "cc"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rec = cell.dir.join("squat.mcap");
    drop(cell.logger(&rec, &["--channels", "supervisor/state"]));

    // Where the cell opens a file by name, another user's is refused by name.
    let forged = format!("/dev/shm/{}_{me}_{}_1.dynamic", cell.domain, "0".repeat(40));
    assert!(as_nobody(&["touch", &forged]).status.success());
    let out = cell.cellctl(&["status"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("belongs to another user") && err.contains(&forged),
        "{err}"
    );
    std::fs::remove_file(&forged).unwrap();
    std::fs::remove_file(&stray).unwrap();
    assert!(cell.cellctl(&["status"]).status.success());

    // A non-root operator's down.sh over a file of root's.
    let dir = std::env::temp_dir().join(format!("cell-squat-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::set_permissions(&dir, std::os::unix::fs::PermissionsExt::from_mode(0o777)).unwrap();
    let rooted = "/dev/shm/squatnobody_65534_x".to_string();
    std::fs::write(&rooted, b"").unwrap();
    let down = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(repo().join("scripts/down.sh"))
        .env("HOME", &dir)
        .env("CELL_DOMAIN", "squatnobody")
        .env("CELL_RUN_DIR", &dir)
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&rooted);
    let _ = std::fs::remove_dir_all(&dir);
    let err = String::from_utf8_lossy(&down.stderr);
    assert!(down.status.success(), "{err}");
    assert!(
        err.contains(&format!(
            "could not remove {rooted}: it belongs to root (uid {me})"
        )),
        "{err}"
    );
}
