//! The loads a cell's PC runs beside it, generated on demand: busy programs,
//! a build, an I/O and memory churner. `cellctl latency --load` and
//! `cell-bench realtime` measure the realtime floor under each; every load
//! runs in sessions of its own, as a program started from another terminal
//! does, and is ended (its whole process group) when dropped.
//!
//! The programs are the calling binary itself, run with a hidden
//! subcommand that calls `child_main` (as `exchange::answer` is run).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One kind of load (the letters of the qualification: a to e).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    /// a: one busy loop at nice 0.
    Busy,
    /// b: two busy loops at nice 0.
    TwoBusy,
    /// c: one busy loop at nice 19.
    BusyNice19,
    /// d: a release build of a crate of the workspace, two jobs.
    Build,
    /// e: files written and fsynced, and a few GB of memory touched.
    Churn,
}

impl Kind {
    pub const ALL: [Kind; 5] = [
        Kind::Busy,
        Kind::TwoBusy,
        Kind::BusyNice19,
        Kind::Build,
        Kind::Churn,
    ];

    pub fn letter(&self) -> char {
        match self {
            Kind::Busy => 'a',
            Kind::TwoBusy => 'b',
            Kind::BusyNice19 => 'c',
            Kind::Build => 'd',
            Kind::Churn => 'e',
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Kind::Busy => "one busy loop, nice 0",
            Kind::TwoBusy => "two busy loops, nice 0",
            Kind::BusyNice19 => "one busy loop, nice 19",
            Kind::Build => "cargo build --release -j2 of cell-shared",
            Kind::Churn => "fsync-ed file writes and 3 GB of memory touched",
        }
    }

    pub fn from_letter(c: char) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.letter() == c)
    }
}

/// A running load.
pub struct Load {
    pub kind: Kind,
    children: Vec<Child>,
    scratch: Option<PathBuf>,
}

/// The workspace this binary was built from, if it is still there: load d
/// builds one of its crates.
fn workspace() -> Option<PathBuf> {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .skip(1)
        .find(|d| {
            std::fs::read_to_string(d.join("Cargo.toml")).is_ok_and(|t| t.contains("[workspace]"))
        })
        .map(PathBuf::from)
}

fn own_session(cmd: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    // SAFETY: setsid is async-signal-safe and touches no memory.
    unsafe {
        cmd.pre_exec(|| {
            libc::setsid();
            Ok(())
        })
    };
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
}

impl Load {
    /// Starts `kind`, with `exe SUBCOMMAND ARGS` as the program that
    /// `child_main` runs (the caller's hidden subcommand).
    pub fn start(kind: Kind, exe: &std::path::Path, subcommand: &str) -> anyhow::Result<Load> {
        let spawn = |what: &str, nice: i32| -> anyhow::Result<Child> {
            own_session(Command::new(exe).args([subcommand, what, &nice.to_string()]))
                .spawn()
                .map_err(|e| anyhow::anyhow!("starting load '{what}' ({}): {e}", exe.display()))
        };
        let mut load = Load {
            kind,
            children: Vec::new(),
            scratch: None,
        };
        match kind {
            Kind::Busy => load.children.push(spawn("spin", 0)?),
            Kind::TwoBusy => {
                load.children.push(spawn("spin", 0)?);
                load.children.push(spawn("spin", 0)?);
            }
            Kind::BusyNice19 => load.children.push(spawn("spin", 19)?),
            Kind::Churn => load.children.push(spawn("churn", 0)?),
            Kind::Build => {
                let ws = workspace().ok_or_else(|| {
                    anyhow::anyhow!(
                        "load d builds a crate of the workspace, and none is above {} any more",
                        env!("CARGO_MANIFEST_DIR")
                    )
                })?;
                let target = std::env::temp_dir().join(format!("cell-load-{}", std::process::id()));
                let child = own_session(
                    Command::new("cargo")
                        .args([
                            "build",
                            "--release",
                            "-j2",
                            "-p",
                            "cell-shared",
                            "--target-dir",
                        ])
                        .arg(&target)
                        .current_dir(ws),
                )
                .spawn()
                .map_err(|e| anyhow::anyhow!("load d: starting cargo: {e}"))?;
                load.children.push(child);
                load.scratch = Some(target);
            }
        }
        Ok(load)
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for c in &mut self.children {
            // The whole session's process group: cargo's rustc children too.
            // SAFETY: signalling a process group we made.
            unsafe { libc::kill(-(c.id() as i32), libc::SIGKILL) };
            let _ = c.kill();
            let _ = c.wait();
        }
        if let Some(dir) = &self.scratch {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

/// The body of a load's program: `what` is "spin" or "churn", at `nice`.
/// Runs until killed.
pub fn child_main(what: &str, nice: i32) -> anyhow::Result<()> {
    // SAFETY: plain syscall on this process.
    unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
    match what {
        "spin" => loop {
            std::hint::spin_loop();
        },
        "churn" => churn(),
        other => anyhow::bail!("unknown load '{other}' (spin or churn)"),
    }
}

/// Writes and fsyncs 64 MB files in one thread and touches every page of
/// 3 GB in another, for ever.
fn churn() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("cell-churn-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let writer = std::thread::spawn(move || -> std::io::Result<()> {
        use std::io::Write;
        let block = vec![0x5au8; 1 << 20];
        let mut n = 0u64;
        loop {
            let path = dir.join(format!("f{}", n % 4));
            let mut f = std::fs::File::create(&path)?;
            for _ in 0..64 {
                f.write_all(&block)?;
            }
            f.sync_all()?;
            n += 1;
        }
    });
    const GB3: usize = 3 << 30;
    let mut mem = vec![0u8; GB3];
    let mut pass = 0u8;
    let t0 = Instant::now();
    loop {
        pass = pass.wrapping_add(1);
        for i in (0..mem.len()).step_by(4096) {
            mem[i] = pass;
        }
        std::hint::black_box(&mem);
        if writer.is_finished() {
            return match writer.join() {
                Ok(Err(e)) => Err(e.into()),
                _ => Err(anyhow::anyhow!("the churn's writer stopped")),
            };
        }
        if t0.elapsed() > Duration::from_secs(24 * 3600) {
            return Ok(());
        }
    }
}

/// The hypervisor's steal time, as a share of all CPU time between two
/// readings of `/proc/stat` (`steal_now`).
pub fn steal_share(before: (u64, u64), after: (u64, u64)) -> f64 {
    let total = after.1.saturating_sub(before.1);
    if total == 0 {
        0.0
    } else {
        after.0.saturating_sub(before.0) as f64 / total as f64
    }
}

/// (steal, total) CPU time so far, all CPUs, in clock ticks.
pub fn steal_now() -> (u64, u64) {
    let Ok(s) = std::fs::read_to_string("/proc/stat") else {
        return (0, 0);
    };
    let Some(line) = s.lines().next() else {
        return (0, 0);
    };
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    (v.get(7).copied().unwrap_or(0), v.iter().take(8).sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn load_d_finds_the_workspace_it_builds_in() {
        let ws = workspace().expect("the workspace above the lab crate");
        assert!(ws.join("shared/Cargo.toml").is_file(), "{}", ws.display());
    }

    #[test]
    fn letters_name_each_load_once() {
        for k in Kind::ALL {
            assert_eq!(Kind::from_letter(k.letter()), Some(k));
        }
        assert_eq!(Kind::from_letter('z'), None);
        assert!((steal_share((0, 0), (4, 100)) - 0.04).abs() < 1e-12);
        let (s, t) = steal_now();
        assert!(t > 0 && s <= t);
    }
}
