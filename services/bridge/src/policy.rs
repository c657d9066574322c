//! What the network may ask of a cell.
//!
//! Every endpoint of the bridge grants one privilege (`Grant`), and a
//! request is answered only where its endpoint grants what it needs:
//! watching (status, job reports), stopping (abort, disable) or control
//! (run, switch, enable, clock). `bridge.listen` grants stop, or control
//! with `allow_control = true`; each `[[bridge.access]]` rule grants its own
//! `may`. Only someone at the cell can change either.

use cell_shared::config::Privilege;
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
        Request::ShadowStart(_) => "shadow start",
        Request::ShadowStop => "shadow stop",
        Request::Handover { .. } => "handover",
    }
}

/// What `req` needs of its endpoint.
pub fn needs(req: &Request) -> Privilege {
    match req {
        Request::Status | Request::Job { .. } => Privilege::Watch,
        Request::Abort | Request::Disable => Privilege::Stop,
        Request::Run(_)
        | Request::Switch { .. }
        | Request::Enable
        | Request::Clock { .. }
        | Request::ShadowStart(_)
        | Request::ShadowStop
        | Request::Handover { .. } => Privilege::Control,
    }
}

/// Commands only someone at the cell may give: starting a program on its
/// host is not the network's to ask.
fn local_only(req: &Request) -> bool {
    matches!(req, Request::ShadowStart(_))
}

/// Whether `req` may change the cell's state (anything but reading it).
pub fn changes_state(req: &Request) -> bool {
    needs(req) > Privilege::Watch
}

/// What one endpoint of the bridge lets its clients do, and the config rule
/// that says so.
#[derive(Debug, Clone)]
pub struct Grant {
    pub may: Privilege,
    /// `None` for `bridge.listen`, else the index of its `[[bridge.access]]` rule.
    pub rule: Option<usize>,
    pub endpoint: String,
}

impl Grant {
    /// The config key that grants `may` here.
    pub fn rule_name(&self) -> String {
        match self.rule {
            None => "bridge.listen".into(),
            Some(i) => format!("bridge.access[{i}]"),
        }
    }
}

/// `Err(refusal)` when `grant`'s endpoint may not ask `req` of this cell;
/// the refusal names the rule and what would allow it.
pub fn check(req: &Request, grant: &Grant, config: &str) -> Result<(), String> {
    if local_only(req) {
        return Err(format!(
            "`{}` is refused over the network: it starts a program on the cell's host; \
             run it there",
            name(req)
        ));
    }
    let needed = needs(req);
    if grant.may >= needed {
        return Ok(());
    }
    let what = |p: Privilege| match p {
        Privilege::Watch => "status, job reports and telemetry",
        Privilege::Stop => "status, telemetry, abort and disable",
        Privilege::Control => "everything, run, switch, enable and clock included",
    };
    Err(match grant.rule {
        None => format!(
            "`{}` is refused over the network: commands that move the robot (run, switch, enable, clock) \
             need `allow_control = true` in the [bridge] section of the cell's config ({config}), \
             then a restart of cell-bridge; status, job, abort and disable are always allowed on bridge.listen",
            name(req)
        ),
        Some(_) => format!(
            "`{}` is refused on {}: rule {} of the cell's config ({config}) grants may = \"{}\" there \
             ({}), and `{}` needs may = \"{}\"",
            name(req),
            grant.endpoint,
            grant.rule_name(),
            grant.may.name(),
            what(grant.may),
            name(req),
            needed.name(),
        ),
    })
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

    fn listen(allow_control: bool) -> Grant {
        Grant {
            may: if allow_control {
                Privilege::Control
            } else {
                Privilege::Stop
            },
            rule: None,
            endpoint: "local".into(),
        }
    }

    #[test]
    fn a_watch_rule_refuses_stopping_by_its_name() {
        let watch = Grant {
            may: Privilege::Watch,
            rule: Some(1),
            endpoint: "unixsock-stream//run/cell/watch.sock".into(),
        };
        assert!(check(&Request::Status, &watch, "c.toml").is_ok());
        assert!(check(&Request::Job { job_id: 3 }, &watch, "c.toml").is_ok());
        for req in [Request::Abort, Request::Disable, Request::Enable, run()] {
            let e = check(&req, &watch, "c.toml").unwrap_err();
            assert!(
                e.contains("bridge.access[1]")
                    && e.contains("may = \"watch\"")
                    && e.contains("/run/cell/watch.sock")
                    && e.contains(name(&req)),
                "{e}"
            );
        }
        let stop = Grant {
            may: Privilege::Stop,
            ..watch
        };
        assert!(check(&Request::Disable, &stop, "c.toml").is_ok());
        let e = check(&Request::Enable, &stop, "c.toml").unwrap_err();
        assert!(e.contains("needs may = \"control\""), "{e}");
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
            let e = check(&req, &listen(false), "config/cell.toml").unwrap_err();
            assert!(e.contains("allow_control = true"), "{e}");
            assert!(e.contains(name(&req)), "{e}");
            assert!(check(&req, &listen(true), "x").is_ok());
        }
        for req in [
            Request::Status,
            Request::Job { job_id: 1 },
            Request::Abort,
            Request::Disable,
        ] {
            assert!(check(&req, &listen(false), "x").is_ok(), "{req:?}");
        }
        assert!(!changes_state(&Request::Status) && !changes_state(&Request::Job { job_id: 1 }));
        assert!(changes_state(&Request::Abort) && changes_state(&run()));
    }
}
