//! Every reader says what it attached and lost (`cell/readers/status`):
//! `cellctl status` lists a logger with its losses while it records, the
//! same losses its recording holds, and forgets it once it is gone.

use cell_shared::rpc::ReaderInfo;
use cell_tests::{Cell, Status};
use std::time::Duration;

fn reader(s: &Status, pid: u32) -> Option<ReaderInfo> {
    s.readers.iter().find(|r| r.pid == pid).cloned()
}

#[test]
fn a_logger_is_listed_with_what_it_lost_and_forgotten_when_gone() {
    let cell = Cell::start("readers");
    let out = cell.dir.join("readers.mcap");
    let mut logger = cell.logger(&out, &[]);
    let pid = logger.id();
    let wait = Duration::from_secs(10);
    let s = cell.wait_until("the logger listed", wait, |s| {
        reader(s, pid).is_some_and(|r| r.attached == r.wanted)
    });
    let first = reader(&s, pid).expect("listed");
    assert_eq!(first.program, "cell-logger", "{s}");
    assert_eq!(first.name, out.display().to_string(), "{s}");
    assert_eq!((first.lost, first.telemetry_lost), (0, 0), "{s}");

    // A logger that cannot keep up (stopped through a job) loses telemetry
    // ticks, and says how many once it runs again.
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    let job = cell.job(&["run", "--wait", "--json"]);
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    assert_eq!(job.ticks_missing, 0, "the cell itself lost nothing: {job}");
    let s = cell.wait_until("the logger's loss told", wait, |s| {
        reader(s, pid).is_some_and(|r| r.telemetry_lost > 0 && r.samples > first.samples)
    });
    let told = reader(&s, pid).expect("listed");
    assert!(told.lost >= told.telemetry_lost, "{s}");

    // Its last word is the recording's own count.
    unsafe { libc::kill(pid as i32, libc::SIGINT) };
    assert!(logger.wait().expect("the logger exits").success());
    let last = reader(&cell.status(), pid).expect("the last word is kept for a while");
    let report = cell.json(&["report", out.to_str().expect("a UTF-8 path"), "--json"]);
    let recorded = report["channels"]
        .as_array()
        .and_then(|c| {
            c.iter()
                .find(|c| c["channel"] == "cell/controller/telemetry")
        })
        .and_then(|c| c["lost"].as_u64())
        .unwrap_or_else(|| panic!("no telemetry loss in the report: {report}"));
    assert_eq!(last.telemetry_lost, recorded, "{report}");
    assert!(last.telemetry_lost >= told.telemetry_lost);

    let s = cell.wait_until("the logger forgotten", wait, |s| reader(s, pid).is_none());
    assert!(s.readers.is_empty(), "{s}");
}
