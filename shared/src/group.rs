//! The process's scheduling group.
//!
//! With the kernel's autogroup scheduling (on by default on desktop kernels)
//! every session is one group, each group weighs as much as another whatever
//! the nice values inside it, and a group's weight is split over the CPUs by
//! the load of its threads there. A busy program started from another
//! terminal is another session: against it, the cell's helper threads (status,
//! telemetry, the supervisor) get almost nothing when they share a group with
//! the loops. So each cell process leads a session of its own and, where
//! permitted (root, CAP_SYS_NICE, or an `RLIMIT_NICE` from limits.conf), sets
//! its group's nice (`/proc/self/autogroup`) while the clock is realtime. A
//! process that cannot lead its own session (a shell's foreground job)
//! leaves its session's group alone: that group holds the user's shell too.
//!
//! Under systemd the unit's cgroup weighs the service (`CPUWeight`), not
//! the autogroup; the write then does nothing harmful and the status says
//! which applies.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static OWN_SESSION: AtomicBool = AtomicBool::new(false);
static GROUP_NICE: AtomicI32 = AtomicI32::new(NOT_SET);

/// Group nice codes (`group_code`): a nice value in -20..=19 when set.
pub const NOT_SET: i32 = 100;
/// The process shares its session with its caller: the group is left alone.
pub const SHARED_SESSION: i32 = 101;
/// The kernel has autogroup scheduling off: nice values order threads
/// machine-wide, and the group needs nothing.
pub const AUTOGROUP_OFF: i32 = 102;
/// Codes from here on are 1000 + the errno of a refused write.
pub const REFUSED: i32 = 1000;

/// Whether the kernel schedules by autogroup (`None`: unknown, no file).
pub fn autogroup_enabled() -> Option<bool> {
    let s = std::fs::read_to_string("/proc/sys/kernel/sched_autogroup_enabled").ok()?;
    Some(s.trim() != "0")
}

/// Makes the process lead a session of its own, unless it leads one
/// already or is a process-group leader (a shell's foreground job), and
/// says which in words. Call once, first thing in `main`.
pub fn lead_own_session() -> String {
    // SAFETY: getsid, getpid and setsid have no preconditions.
    let (sid, pid) = unsafe { (libc::getsid(0), libc::getpid()) };
    if sid == pid {
        OWN_SESSION.store(true, Ordering::Relaxed);
        return "leads its own session".into();
    }
    if unsafe { libc::setsid() } >= 0 {
        OWN_SESSION.store(true, Ordering::Relaxed);
        "started a session of its own (its own scheduling group)".into()
    } else {
        GROUP_NICE.store(SHARED_SESSION, Ordering::Relaxed);
        format!(
            "shares session {sid} with its caller ({}): its scheduling group is left as it is",
            std::io::Error::last_os_error()
        )
    }
}

/// Sets the group's nice for the clock: `nice` in realtime, 0 in lockstep
/// (a lockstep cell takes what it is given). Records the outcome for
/// `code`. Only for a process that leads its own session.
pub fn follow(realtime: bool, nice: i32) -> i32 {
    if !OWN_SESSION.load(Ordering::Relaxed) {
        return code();
    }
    if autogroup_enabled() == Some(false) {
        GROUP_NICE.store(AUTOGROUP_OFF, Ordering::Relaxed);
        return AUTOGROUP_OFF;
    }
    let want = if realtime { nice } else { 0 };
    let c = match std::fs::write("/proc/self/autogroup", format!("{want}\n")) {
        Ok(()) => want,
        Err(e) => REFUSED + e.raw_os_error().unwrap_or(libc::EPERM),
    };
    GROUP_NICE.store(c, Ordering::Relaxed);
    c
}

/// The last outcome of `follow` (or `lead_own_session`), as a code.
pub fn code() -> i32 {
    GROUP_NICE.load(Ordering::Relaxed)
}

/// A group code in words.
pub fn text(code: i32) -> String {
    match code {
        n if (-20..=19).contains(&n) => format!("session group nice {n}"),
        NOT_SET => "session group not set".into(),
        SHARED_SESSION => "session shared with its caller (group left alone)".into(),
        AUTOGROUP_OFF => "autogroup off (nice values count machine-wide)".into(),
        e if e >= REFUSED => format!(
            "session group nice refused ({})",
            std::io::Error::from_raw_os_error(e - REFUSED)
        ),
        other => format!("session group code {other}"),
    }
}

/// Whether a code says the group's nice was wanted and refused.
pub fn refused(code: i32) -> bool {
    code >= REFUSED
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_read_in_words() {
        assert_eq!(text(-20), "session group nice -20");
        assert!(text(REFUSED + libc::EPERM).contains("refused"));
        assert!(refused(REFUSED + libc::EACCES));
        assert!(!refused(-20) && !refused(SHARED_SESSION));
        assert!(text(SHARED_SESSION).contains("caller"));
    }
}
