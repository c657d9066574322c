//! What a realtime cell asked of the kernel and did not get, in words an
//! operator can act on: what it costs under load and how to grant it.

use crate::config::Realtime;
use crate::group;
use crate::process::Process;

/// Where the deployment files live, relative to the repository.
pub const LIMITS_FILE: &str = "config/limits.d/cell.conf";
pub const UNIT_FILE: &str = "config/systemd/cell.service";

/// One line per gap: `procs` names each process with its loop's
/// scheduling code (`rt::try_fifo`'s; 0 for a process without a loop) and
/// its session group code (`group::code`), or `None` when it has not said.
pub fn gaps(rt: &Realtime, procs: &[(Process, Option<(i32, i32)>)]) -> Vec<String> {
    let mut out = Vec::new();
    let refused_fifo: Vec<&str> = procs
        .iter()
        .filter(|(_, s)| s.is_some_and(|(fifo, _)| fifo < 0))
        .map(|(p, _)| p.name())
        .collect();
    if rt.fifo_priority > 0 && !refused_fifo.is_empty() {
        out.push(format!(
            "{}: SCHED_FIFO {} refused, the loops run as SCHED_OTHER and get only a fair share of \
             their CPU against other programs, so a busy machine costs real time (slipped ticks); \
             grant it with the systemd unit {UNIT_FILE} (LimitRTPRIO) or the line of {LIMITS_FILE} \
             (rtprio, {} or more: the controller's loop runs one above the HAL's), then start the \
             cell again; in a cgroup of its own on a kernel with RT group scheduling, the cgroup \
             needs real-time time too (`cellctl rt-runtime` as root in it, the unit's \
             ExecStartPre line)",
            refused_fifo.join(", "),
            rt.fifo_priority,
            crate::rt::answering_priority(rt.fifo_priority)
        ));
    }
    for (name, s) in procs {
        let Some((_, g)) = s else { continue };
        if group::refused(*g) {
            out.push(format!(
                "{name}: {}; under load its status and helper threads get a plain session's share \
                 (status late, not a fault); grant it with the nice line of {LIMITS_FILE} or \
                 CAP_SYS_NICE",
                group::text(*g)
            ));
        } else if *g == group::SHARED_SESSION {
            out.push(format!(
                "{name}: shares its caller's session (a shell's foreground job), so its scheduling \
                 group is left alone; start the cell with scripts/up.sh, setsid or the systemd unit"
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt() -> Realtime {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cell.toml");
        crate::config::CellConfig::load(std::path::Path::new(path))
            .unwrap()
            .realtime
    }

    #[test]
    fn a_refused_fifo_and_group_are_said_with_the_fix() {
        let g = gaps(
            &rt(),
            &[
                (
                    Process::Hal,
                    Some((-libc::EPERM, group::REFUSED + libc::EPERM)),
                ),
                (Process::Controller, Some((-libc::EPERM, -20))),
                (Process::Supervisor, Some((0, -20))),
            ],
        );
        assert_eq!(g.len(), 2, "{g:?}");
        assert!(
            g[0].starts_with("cell-hal, cell-controller: SCHED_FIFO"),
            "{g:?}"
        );
        assert!(g[0].contains(UNIT_FILE) && g[0].contains(LIMITS_FILE));
        assert!(g[0].contains("cellctl rt-runtime"), "{g:?}");
        assert!(
            g[1].starts_with("cell-hal: session group nice refused"),
            "{g:?}"
        );
    }

    #[test]
    fn nothing_to_say_when_all_was_granted() {
        let g = gaps(
            &rt(),
            &[(Process::Hal, Some((50, -20))), (Process::Controller, None)],
        );
        assert!(g.is_empty(), "{g:?}");
    }
}
