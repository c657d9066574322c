//! Lockstep results do not depend on timing: the same job gives the same
//! summary and the same telemetry (its digest) first or later in a cell, on a
//! quiet machine and with CPU-bound processes beside the cell.

use cell_tests::{physics, Cell, Job};
use std::process::{Child, Command, Stdio};

/// Busy loops beside the cell, stopped when dropped.
struct Hogs(Vec<Child>);

impl Hogs {
    fn start(n: usize) -> Hogs {
        Hogs(
            (0..n)
                .map(|_| {
                    Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .stdin(Stdio::null())
                        .spawn()
                        .expect("a busy loop")
                })
                .collect(),
        )
    }
}

impl Drop for Hogs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn run(cell: &Cell, law: &[&str]) -> Job {
    let mut a = vec!["run", "--wait", "--json", "--timeout", "600"];
    a.extend_from_slice(law);
    cell.job(&a)
}

const JOBS: [&[&str]; 2] = [
    &["--controller", "ijc"],
    &["--controller", "cc", "--offset-start"],
];

#[test]
fn lockstep_jobs_are_bit_identical_with_busy_processes_beside_the_cell() {
    let mut firsts = Vec::new();
    {
        let cell = Cell::start("detload");
        for law in JOBS {
            let first = run(&cell, law);
            assert_eq!(first.ticks_missing, 0, "{first}");
            assert_eq!(first.telemetry_digest.len(), 16);
            let first = physics(&first);
            let loaded = {
                let _hogs = Hogs::start(2);
                physics(&run(&cell, law))
            };
            let one = {
                let _hogs = Hogs::start(1);
                physics(&run(&cell, law))
            };
            let quiet = physics(&run(&cell, law));
            assert_eq!(first, loaded, "with two busy loops beside the cell");
            assert_eq!(first, one, "with one busy loop beside the cell");
            assert_eq!(first, quiet, "again on a quiet machine");
            firsts.push(first);
        }
    }
    // A fresh cell started and run under load: its first jobs match the
    // quiet cell's.
    let _hogs = Hogs::start(2);
    let cell = Cell::start("detload2");
    for (law, quiet) in JOBS.iter().zip(&firsts) {
        assert_eq!(&physics(&run(&cell, law)), quiet, "a fresh cell under load");
    }
}

/// A supervisor that stops mid-job (SIGSTOP, longer than its stream lead) does
/// not change a lockstep job: the loops wait for the stream, and the contour
/// error reads the same stretch of path ahead however far the stream is.
#[test]
fn a_lockstep_job_is_the_same_with_its_supervisor_stalled_mid_job() {
    let job = ["--feed", "0.01", "--controller", "cc", "--offset-start"];
    let cell = Cell::start("detstall");
    let mut args = vec!["run", "--wait", "--json", "--timeout", "600"];
    args.extend_from_slice(&job);
    let quiet = cell.job(&args);
    let mut args = vec!["run", "--json"];
    args.extend_from_slice(&job);
    let id = cell.json(&args)["job_id"].as_u64().unwrap().to_string();
    let supervisor = cell.pid("cell-supervisor").unwrap() as i32;
    let stall = std::time::Duration::from_millis(400);
    for _ in 0..3 {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(supervisor, libc::SIGSTOP) };
        std::thread::sleep(stall);
        unsafe { libc::kill(supervisor, libc::SIGCONT) };
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let stalled = cell.job(&["job", &id, "--wait", "--json"]);
    assert!(
        stalled.wall_s >= 3.0 * stall.as_secs_f64(),
        "the job ended before the stalls: {stalled}"
    );
    assert_eq!(physics(&quiet), physics(&stalled), "{quiet}\n{stalled}");
}
