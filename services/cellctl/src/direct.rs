//! What cellctl does with no supervisor to ask: the status from the loops'
//! own channels, abort and disable over the stop line or straight to the
//! HAL and the controller.

use crate::link::{cell_processes, node, Conn};
use crate::Failure;
use anyhow::{anyhow, Result};
use cell_shared::channels;
use cell_shared::ipc;
use cell_shared::process::Process;
use cell_shared::stopline::{self, Stop, StopError};
use std::time::{Duration, Instant};

/// `cellctl status` of a cell whose supervisor is gone: which processes are
/// up, and the drives' state straight from the HAL. Fails (1): the full
/// status needs the supervisor.
pub(crate) fn without_supervisor(conn: &Conn, as_json: bool) -> Result<(), Failure> {
    let domain = ipc::domain().map_err(anyhow::Error::from)?;
    let up = cell_processes(&domain)?;
    let hal = newest::<channels::HalStatus>(conn, &channels::HAL_STATUS);
    let is_up = |p: Process| up.contains(&p);
    let message = format!(
        "the supervisor of domain '{domain}' is not running ({} up); scripts/up.sh starts what is missing",
        Process::names(&up, " and ")
    );
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "domain": domain,
                "processes": {
                    "hal": is_up(Process::Hal),
                    "controller": is_up(Process::Controller),
                    "supervisor": false,
                },
                "drives_enabled": hal.map(|h| h.drives_enabled != 0),
                "fault_text": hal.map(|h| channels::Fault::describe_code(h.fault)),
                "clock": hal.and_then(|h| channels::ClockMode::try_from(h.clock).ok()),
                "tick": hal.map(|h| h.tick),
                "error": message,
            }))
            .map_err(anyhow::Error::from)?
        );
    } else {
        let yes = |b: bool| if b { "up" } else { "DOWN" };
        println!("cell '{domain}': the supervisor is not running");
        println!(
            "  processes   hal {}  controller {}  supervisor DOWN",
            yes(is_up(Process::Hal)),
            yes(is_up(Process::Controller))
        );
        if let Some(h) = hal {
            println!(
                "  drives      {}   fault: {}   clock {}   tick {}",
                if h.drives_enabled != 0 {
                    "enabled"
                } else {
                    "disabled"
                },
                channels::Fault::describe_code(h.fault),
                channels::ClockMode::try_from(h.clock).map_or("unknown", channels::ClockMode::name),
                h.tick
            );
        }
        println!("  scripts/up.sh starts what is missing; cellctl disable works without it");
    }
    Err(Failure {
        code: 1,
        error: anyhow!(message),
    })
}

/// The newest sample on a status channel (they keep one for late subscribers).
pub(crate) fn newest<
    T: Copy + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + cell_shared::schema::Payload,
>(
    conn: &Conn,
    spec: &channels::Spec<T>,
) -> Option<T> {
    let sub = ipc::subscriber(&conn.node, spec, None).ok()?;
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_millis(100) {
        while let Ok(Some(s)) = sub.receive() {
            last = Some(*s);
        }
        if last.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    last
}

/// `cellctl abort|disable`: on the stop line, which no number of other
/// clients can block; without a supervisor, straight to the HAL (disable)
/// or the controller (abort).
pub(crate) fn stop(what: Stop) -> Result<(), Failure> {
    let domain = ipc::domain().map_err(anyhow::Error::from)?;
    match stopline::send(&domain, what, Duration::from_secs(5)) {
        Ok(Ok(msg)) => {
            println!("{msg}");
            Ok(())
        }
        Ok(Err(e)) => Err(anyhow!("{e}").into()),
        Err(StopError::NoSupervisor(_)) => direct_stop(&domain, what),
        Err(e) => Err(anyhow::Error::from(e).into()),
    }
}

pub(crate) fn direct_stop(domain: &str, what: Stop) -> Result<(), Failure> {
    let conn = node()?;
    let seq = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_micros() as u64);
    let t0 = Instant::now();
    let limit = Duration::from_secs(2);
    match what {
        Stop::Disable => {
            let p =
                ipc::publisher(&conn.node, &channels::HAL_REQUEST).map_err(anyhow::Error::from)?;
            let status = ipc::subscriber(&conn.node, &channels::HAL_STATUS, None)
                .map_err(anyhow::Error::from)?;
            while t0.elapsed() < limit {
                let _ = p.send_copy(channels::HalRequest {
                    seq,
                    kind: channels::HalRequestKind::Disable.code(),
                    ..Default::default()
                });
                std::thread::sleep(Duration::from_millis(20));
                while let Ok(Some(s)) = status.receive() {
                    if s.ack_seq >= seq && s.drives_enabled == 0 {
                        println!("drives disabled at the HAL (the supervisor of domain '{domain}' is not running)");
                        return Ok(());
                    }
                }
            }
            Err(anyhow!(
                "the HAL of domain '{domain}' did not confirm the disable within {limit:?}"
            )
            .into())
        }
        Stop::Abort => {
            let p = ipc::publisher(&conn.node, &channels::CONTROLLER_REQUEST)
                .map_err(anyhow::Error::from)?;
            let status = ipc::subscriber(&conn.node, &channels::CONTROLLER_STATUS, None)
                .map_err(anyhow::Error::from)?;
            while t0.elapsed() < limit {
                let _ = p.send_copy(channels::ControllerRequest {
                    seq,
                    kind: channels::ControllerRequestKind::Abort.code(),
                    ..Default::default()
                });
                std::thread::sleep(Duration::from_millis(20));
                while let Ok(Some(s)) = status.receive() {
                    if s.ack_seq >= seq {
                        println!("the controller dropped its reference and holds position (the supervisor of domain '{domain}' is not running)");
                        return Ok(());
                    }
                }
            }
            Err(anyhow!(
                "the controller of domain '{domain}' did not confirm the abort within {limit:?}"
            )
            .into())
        }
    }
}
