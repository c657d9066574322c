//! What every process of the cell does the same way at start and at exit.

use std::process::ExitCode;

/// The cell's programs, each named once: `name()` is the binary's name, the
/// prefix of its iceoryx2 node names and what messages call it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Process {
    Hal,
    Controller,
    Supervisor,
    Logger,
    View,
    Bridge,
    Cellctl,
}

impl Process {
    /// The three processes a cell is made of (what `scripts/up.sh` starts).
    pub const CELL: [Process; 3] = [Process::Hal, Process::Controller, Process::Supervisor];

    pub const fn name(self) -> &'static str {
        match self {
            Process::Hal => "cell-hal",
            Process::Controller => "cell-controller",
            Process::Supervisor => "cell-supervisor",
            Process::Logger => "cell-logger",
            Process::View => "cell-view",
            Process::Bridge => "cell-bridge",
            Process::Cellctl => "cellctl",
        }
    }

    /// Every program, in the order of their codes.
    pub const ALL: [Process; 7] = [
        Process::Hal,
        Process::Controller,
        Process::Supervisor,
        Process::Logger,
        Process::View,
        Process::Bridge,
        Process::Cellctl,
    ];

    /// The program's number on the wire (`ReaderStatus::program`).
    pub const fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Process> {
        Self::ALL.get(code as usize).copied()
    }

    /// The names of `list`, joined by `sep`: "cell-hal and cell-controller".
    pub fn names(list: &[Process], sep: &str) -> String {
        let names: Vec<&str> = list.iter().map(|p| p.name()).collect();
        names.join(sep)
    }

    /// Exits with this process's name on the error (`exit`).
    pub fn exit(self, result: anyhow::Result<()>) -> ExitCode {
        exit(self.name(), result)
    }
}

impl std::fmt::Display for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What `/proc` says of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcState {
    /// It runs, or sleeps, or waits on the disk.
    Running,
    /// Stopped by a signal (SIGSTOP) or a debugger: it may go on.
    Stopped,
    /// It no longer runs: no such pid, or a zombie waiting to be reaped.
    Gone,
}

/// What became of `pid`, from its `/proc/<pid>/stat`, without allocating:
/// a loop thread may ask it while it waits for that process. A zombie is
/// gone, though `kill(pid, 0)` would still find it.
pub fn proc_state(pid: u32) -> ProcState {
    let mut path = [0u8; 32];
    let mut n = 0;
    for part in [&b"/proc/"[..], digits(pid, &mut [0u8; 10]), b"/stat"] {
        path[n..n + part.len()].copy_from_slice(part);
        n += part.len();
    }
    // SAFETY: `path` is NUL-terminated (zeroed past `n`); the descriptor is
    // ours alone and closed before returning; `read` writes within `buf`.
    let mut buf = [0u8; 256];
    let len = unsafe {
        let fd = libc::open(path.as_ptr().cast(), libc::O_RDONLY | libc::O_CLOEXEC);
        if fd < 0 {
            return ProcState::Gone;
        }
        let len = libc::read(fd, buf.as_mut_ptr().cast(), buf.len());
        libc::close(fd);
        len
    };
    let stat = &buf[..usize::try_from(len).unwrap_or(0)];
    // The state is the field after the parenthesised command name, which
    // may itself hold ')' or spaces.
    let state = stat
        .iter()
        .rposition(|&b| b == b')')
        .and_then(|at| stat.get(at + 2));
    match state {
        Some(b'T' | b't') => ProcState::Stopped,
        Some(b'Z' | b'X') | None => ProcState::Gone,
        Some(_) => ProcState::Running,
    }
}

/// The fields of a `/proc/.../stat` line after the command name, which may
/// itself hold spaces and ')': field n of stat(5) is `[n - 3]`, the state
/// `[0]`. For tools and tests; a loop thread uses `proc_state`.
pub fn stat_fields(stat: &str) -> Option<Vec<&str>> {
    let (_, rest) = stat.rsplit_once(')')?;
    Some(rest.split_whitespace().collect())
}

/// The fields of `/proc/<pid>/stat` (or `/proc/<pid>/task/<tid>/stat` with
/// `tid`), as `stat_fields` splits them; `None` once it is gone.
pub fn read_stat(pid: u32, tid: Option<u32>) -> Option<Vec<String>> {
    let path = match tid {
        Some(t) => format!("/proc/{pid}/task/{t}/stat"),
        None => format!("/proc/{pid}/stat"),
    };
    let stat = std::fs::read_to_string(path).ok()?;
    Some(
        stat_fields(&stat)?
            .into_iter()
            .map(str::to_string)
            .collect(),
    )
}

/// utime + stime of a process, all its threads [s], and its state letter;
/// `None` once it is gone.
pub fn cpu_time_s(pid: u32) -> Option<(f64, char)> {
    let f = read_stat(pid, None)?;
    let state = f.first()?.chars().next()?;
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((ticks as f64 / clock_ticks_per_s(), state))
}

/// The unit of `/proc`'s CPU times (`_SC_CLK_TCK`) [1/s].
pub fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    unsafe { libc::sysconf(libc::_SC_CLK_TCK) as f64 }
}

/// The decimal digits of `v`, written into the end of `out`.
fn digits(mut v: u32, out: &mut [u8; 10]) -> &[u8] {
    let mut at = out.len();
    loop {
        at -= 1;
        out[at] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            return &out[at..];
        }
    }
}

/// Logs to stderr, level from `RUST_LOG` (default info).
pub fn init_logging() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// Maps a process's result to its exit code, printing the error chain once.
pub fn exit(name: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The longest duration a command takes on its command line [s]: 10 days.
pub const MAX_SECONDS: f64 = 864_000.0;

/// Parses a command-line duration in seconds: a finite number from 0 to
/// `MAX_SECONDS`, refused with the range otherwise (`nan`, `inf`, `-1`,
/// `1e30`), before anything starts. For clap's `value_parser`.
pub fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("'{s}' is not a number of seconds"))?;
    if v.is_finite() && (0.0..=MAX_SECONDS).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{s} s is out of range: give a number of seconds from 0 to {MAX_SECONDS} (10 days)"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_out_of_range_are_refused_with_the_range() {
        assert_eq!(parse_seconds("2.5"), Ok(2.5));
        assert_eq!(parse_seconds("0"), Ok(0.0));
        for bad in ["nan", "inf", "-1", "1e30", "18446744073709551615", "x"] {
            let e = parse_seconds(bad).unwrap_err();
            assert!(e.contains(bad), "{e}");
        }
        assert!(parse_seconds("1e30").unwrap_err().contains("864000"));
    }

    #[test]
    fn stat_fields_split_after_a_name_with_spaces_and_parentheses() {
        let line = "42 (a b) c) S 1 42 42 0 -1 4194560 7 0 0 0 3 2";
        let f = stat_fields(line).unwrap();
        assert_eq!(f[0], "S");
        assert_eq!(f[1], "1", "ppid, field 4");
        assert_eq!(f[7], "7", "minflt, field 10");
        assert_eq!(stat_fields("no name"), None);
        let me = read_stat(std::process::id(), None).unwrap();
        assert_eq!(me[1], std::os::unix::process::parent_id().to_string());
        // SAFETY: gettid has no preconditions.
        let tid = unsafe { libc::gettid() } as u32;
        let this_thread = read_stat(std::process::id(), Some(tid)).unwrap();
        assert_eq!(this_thread[0], "R", "{this_thread:?}");
        let (cpu_s, state) = cpu_time_s(std::process::id()).unwrap();
        assert!(cpu_s >= 0.0 && "RSD".contains(state), "{state}");
        assert_eq!(read_stat(u32::MAX, None), None);
    }

    #[test]
    fn proc_state_tells_running_stopped_and_gone_apart() {
        assert_eq!(proc_state(std::process::id()), ProcState::Running);
        let mut child = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .unwrap();
        let pid = child.id();
        assert_eq!(proc_state(pid), ProcState::Running);
        // SAFETY: plain signals to our own child.
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        let stopped = (0..200).any(|_| {
            std::thread::sleep(std::time::Duration::from_millis(5));
            proc_state(pid) == ProcState::Stopped
        });
        assert!(stopped, "{:?}", proc_state(pid));
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        // Killed and not yet reaped: a zombie, which is gone.
        let zombie = (0..200).any(|_| {
            std::thread::sleep(std::time::Duration::from_millis(5));
            proc_state(pid) == ProcState::Gone
        });
        assert!(zombie, "{:?}", proc_state(pid));
        child.wait().unwrap();
        assert_eq!(proc_state(pid), ProcState::Gone);
        assert_eq!(proc_state(u32::MAX), ProcState::Gone);
        assert_eq!(digits(0, &mut [0; 10]), b"0");
        assert_eq!(digits(4_294_967_295, &mut [0; 10]), b"4294967295");
    }

    #[test]
    fn program_codes_round_trip() {
        for p in Process::ALL {
            assert_eq!(Process::from_code(p.code()), Some(p));
        }
        assert_eq!(Process::from_code(7), None);
    }
}
