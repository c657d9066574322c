//! The channel table says who publishes and who subscribes on each channel;
//! a running cell (with a logger attached) must agree: every publisher is the
//! named process (in the named thread), every subscriber one of those named.

use cell_shared::channels::{
    self, ControllerRequest, ControllerSnapshot, ControllerStatus, CurrentCommand, HalFeedback,
    HalRequest, HalStatus, ReaderStatus, ReferenceBlock, Spec, SupervisorState, TelemetryBlock,
};
use cell_shared::ipc::{self, CellNode};
use cell_shared::schema::Payload;
use cell_tests::Cell;
use iceoryx2::prelude::ZeroCopySend;
use std::time::{Duration, Instant};

/// The process (and thread) behind a node name of the cell.
fn process_of(node: &str) -> (String, Option<&'static str>) {
    for (prefix, process, thread) in [
        ("cell-hal-status", "cell-hal", Some("status")),
        (
            "cell-controller-telemetry",
            "cell-controller",
            Some("telemetry"),
        ),
        ("cell-logger-beacon", "cell-logger", None),
        ("cell-hal", "cell-hal", None),
        ("cell-controller", "cell-controller", None),
        ("cell-supervisor", "cell-supervisor", None),
        ("cell-logger", "cell-logger", None),
        ("cellctl", "cellctl", None),
    ] {
        let with_pid = node
            .strip_prefix(prefix)
            .and_then(|rest| rest.strip_prefix('-'))
            .is_some_and(|pid| pid.chars().all(|c| c.is_ascii_digit()));
        if node == prefix || with_pid {
            return (process.to_string(), thread);
        }
    }
    (node.to_string(), None)
}

fn check<T: Payload + std::fmt::Debug + ZeroCopySend>(
    node: &CellNode,
    domain: &str,
    spec: &Spec<T>,
) -> Vec<String> {
    let mut wrong = Vec::new();
    let Some((pubs, subs)) = ipc::port_owners(node, domain, spec) else {
        return vec![format!("{}: not live", spec.name)];
    };
    if pubs.is_empty() {
        wrong.push(format!("{}: no publisher", spec.name));
    }
    for p in &pubs {
        let (process, thread) = process_of(p);
        if !spec.publisher.admits(&process, thread) {
            wrong.push(format!(
                "{}: published by {process} ({thread:?} thread), the table says {}",
                spec.name, spec.publisher
            ));
        }
    }
    for s in subs.iter().filter(|s| *s != "contract-test") {
        let (process, _) = process_of(s);
        if !spec.subscribers.iter().any(|p| p.name() == process) {
            wrong.push(format!(
                "{}: subscribed by {process}, not in the table's {:?}",
                spec.name, spec.subscribers
            ));
        }
    }
    wrong
}

/// Everything wrong with the live ports of every channel in the table, in
/// table order.
fn channel_problems(node: &CellNode, domain: &str) -> Vec<String> {
    [
        check::<HalFeedback>(node, domain, &channels::FEEDBACK),
        check::<CurrentCommand>(node, domain, &channels::COMMAND),
        check::<ReferenceBlock>(node, domain, &channels::REFERENCE),
        check::<TelemetryBlock>(node, domain, &channels::TELEMETRY),
        check::<TelemetryBlock>(node, domain, &channels::SHADOW_TELEMETRY),
        check::<ControllerSnapshot>(node, domain, &channels::SNAPSHOT),
        check::<ReferenceBlock>(node, domain, &channels::REFERENCE_HISTORY),
        check::<ControllerStatus>(node, domain, &channels::CONTROLLER_STATUS),
        check::<HalStatus>(node, domain, &channels::HAL_STATUS),
        check::<HalRequest>(node, domain, &channels::HAL_REQUEST),
        check::<ControllerRequest>(node, domain, &channels::CONTROLLER_REQUEST),
        check::<SupervisorState>(node, domain, &channels::SUPERVISOR_STATE),
        check::<ReaderStatus>(node, domain, &channels::READER_STATUS),
    ]
    .concat()
}

/// Polls until every channel agrees with the table or five seconds pass, and
/// returns what was still wrong at the end.
fn problems_once_settled(cell: &Cell) -> Vec<String> {
    let node = ipc::node_in(&cell.domain, "contract-test", false).unwrap();
    let t0 = Instant::now();
    loop {
        let wrong = channel_problems(&node, &cell.domain);
        // The logger opens its channels within a second of starting.
        if wrong.is_empty() || t0.elapsed() > Duration::from_secs(5) {
            return wrong;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn every_channel_is_opened_by_the_processes_the_table_names() {
    let cell = Cell::start("contract");
    let mut logger = cell.logger(&cell.dir.join("c.mcap"), &[]);
    // A job, so that the reference and request channels carry traffic too.
    cell.job(&["run", "--wait", "--json"]);
    let wrong = problems_once_settled(&cell);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(logger.id() as i32, libc::SIGINT) };
    let _ = logger.wait();
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    assert_eq!(
        channels::all().len(),
        13,
        "a new channel needs a line above"
    );
}
