//! What the network may ask of a cell.
//!
//! Reading (status, job reports) and stopping (abort, disable) are always
//! allowed: a remote operator who sees a problem can always stop the robot.
//! What makes it move, or changes how it runs, needs `[bridge]
//! allow_control = true` in the cell's own config, which only someone at the
//! cell can set.

use cell_shared::rpc::Request;

/// The command's name as `cellctl` spells it.
pub fn name(req: &Request) -> &'static str {
    match req {
        Request::Status => "status",
        Request::Run(_) => "run",
        Request::Job { .. } => "job",
        Request::Switch { .. } => "switch",
        Request::Enable => "enable",
        Request::Disable => "disable",
        Request::Abort => "abort",
        Request::Clock { .. } => "clock",
    }
}

/// Whether `req` moves the robot or changes how the cell runs.
pub fn is_control(req: &Request) -> bool {
    matches!(
        req,
        Request::Run(_) | Request::Switch { .. } | Request::Enable | Request::Clock { .. }
    )
}

/// Whether `req` may change the cell's state (anything but reading it).
pub fn changes_state(req: &Request) -> bool {
    !matches!(req, Request::Status | Request::Job { .. })
}

/// `Err(refusal)` when the network may not ask `req` of this cell.
pub fn check(req: &Request, allow_control: bool, config: &str) -> Result<(), String> {
    if allow_control || !is_control(req) {
        return Ok(());
    }
    Err(format!(
        "`{}` is refused over the network: commands that move the robot (run, switch, enable, clock) \
         need `allow_control = true` in the [bridge] section of the cell's config ({config}), \
         then a restart of cell-bridge; status, job, abort and disable are always allowed",
        name(req)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::rpc::RunRequest;

    fn run() -> Request {
        Request::Run(RunRequest {
            controller: None,
            feed_m_s: None,
            trajectory: None,
            units_mm: false,
            offset_start: false,
        })
    }

    #[test]
    fn moving_needs_allow_control_and_stopping_never_does() {
        for req in [
            run(),
            Request::Switch {
                controller: "cc".into(),
            },
            Request::Enable,
            Request::Clock {
                clock: "realtime".into(),
            },
        ] {
            let e = check(&req, false, "config/cell.toml").unwrap_err();
            assert!(e.contains("allow_control = true"), "{e}");
            assert!(e.contains(name(&req)), "{e}");
            assert!(check(&req, true, "x").is_ok());
        }
        for req in [
            Request::Status,
            Request::Job { job_id: 1 },
            Request::Abort,
            Request::Disable,
        ] {
            assert!(check(&req, false, "x").is_ok(), "{req:?}");
        }
        assert!(!changes_state(&Request::Status) && !changes_state(&Request::Job { job_id: 1 }));
        assert!(changes_state(&Request::Abort) && changes_state(&run()));
    }
}
