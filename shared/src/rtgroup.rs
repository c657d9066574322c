//! Real-time time for the cell's own cgroup.
//!
//! A kernel built with RT group scheduling (`cpu.rt_runtime_us` in the
//! cgroup v1 `cpu` hierarchy) gives a new cgroup no real-time time at all: a
//! process in one, such as a systemd service in `system.slice/<unit>`, is
//! refused SCHED_FIFO even as root (EPERM). Where the files are writable,
//! the cell gives its own cgroup, and each one above it, what the parent can
//! spare, from the top down; `cellctl rt-runtime` does the same for a unit
//! whose processes are not root (its `ExecStartPre=+` line).

use std::path::{Path, PathBuf};

const RUNTIME_FILE: &str = "cpu.rt_runtime_us";

/// The process's cgroup in the v1 `cpu` hierarchy: the hierarchy's mount
/// point and the cgroup's path below it, from `/proc/self/cgroup` and
/// `/proc/self/mountinfo`. `None` without a v1 `cpu` hierarchy.
pub fn cpu_cgroup(proc_cgroup: &str, mountinfo: &str) -> Option<(PathBuf, PathBuf)> {
    let rel = proc_cgroup.lines().find_map(|l| {
        let mut f = l.splitn(3, ':');
        let (_, controllers, path) = (f.next()?, f.next()?, f.next()?);
        controllers
            .split(',')
            .any(|c| c == "cpu")
            .then(|| path.to_string())
    })?;
    let (root, mount) = mountinfo.lines().find_map(|l| {
        let (mine, theirs) = l.split_once(" - ")?;
        let mut t = theirs.split_whitespace();
        let (fstype, _, opts) = (t.next()?, t.next()?, t.next()?);
        if fstype != "cgroup" || !opts.split(',').any(|o| o == "cpu") {
            return None;
        }
        let f: Vec<&str> = mine.split_whitespace().collect();
        Some((f.get(3)?.to_string(), f.get(4)?.to_string()))
    })?;
    // A mount of a sub-tree (a container's) shows the cgroups below its root.
    let below = Path::new(&rel).strip_prefix(&root).ok()?;
    Some((PathBuf::from(mount), below.to_path_buf()))
}

/// What to write at each level below the hierarchy's root, top down: each
/// level gets what its parent can spare (the parent's runtime less its
/// other children's), where it has less. `levels` holds each level's
/// runtime and the sum of its siblings'; `None` where a level cannot get
/// any (the parent's runtime is taken).
pub fn plan(root_us: i64, levels: &[(i64, i64)]) -> Option<Vec<Option<i64>>> {
    // -1 is "no limit" (a root's, where RT throttling is off).
    let mut parent = if root_us < 0 { 950_000 } else { root_us };
    let mut out = Vec::with_capacity(levels.len());
    for &(now, siblings) in levels {
        let spare = parent - siblings;
        if now < 0 {
            out.push(None);
            continue;
        }
        if now >= spare {
            out.push(None);
            parent = now;
        } else {
            out.push(Some(spare));
            parent = spare;
        }
        if parent <= 0 {
            return None;
        }
    }
    Some(out)
}

/// What `grant` found or did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Grant {
    /// No RT group scheduling here, or the process's cgroup is the root:
    /// nothing to give.
    NotNeeded,
    /// The cgroup already had real-time time.
    Had { dir: PathBuf, runtime_us: i64 },
    /// Given now.
    Given { dir: PathBuf, runtime_us: i64 },
}

impl Grant {
    /// One line for the process's log, or `None` when there was nothing to do.
    pub fn line(&self) -> Option<String> {
        match self {
            Grant::NotNeeded => None,
            Grant::Had { dir, runtime_us } => Some(format!(
                "cgroup {} has {runtime_us} us of real-time time a second",
                dir.display()
            )),
            Grant::Given { dir, runtime_us } => Some(format!(
                "cgroup {} given {runtime_us} us of real-time time a second ({RUNTIME_FILE}; \
                 RT group scheduling gives a new cgroup none)",
                dir.display()
            )),
        }
    }
}

fn read_us(dir: &Path) -> Result<i64, String> {
    let f = dir.join(RUNTIME_FILE);
    std::fs::read_to_string(&f)
        .map_err(|e| format!("reading {}: {e}", f.display()))?
        .trim()
        .parse()
        .map_err(|e| format!("reading {}: {e}", f.display()))
}

fn siblings_us(dir: &Path) -> Result<i64, String> {
    let (Some(parent), Some(me)) = (dir.parent(), dir.file_name()) else {
        return Ok(0);
    };
    let mut sum = 0;
    let entries =
        std::fs::read_dir(parent).map_err(|e| format!("listing {}: {e}", parent.display()))?;
    for e in entries.flatten() {
        if e.file_name() != me && e.path().join(RUNTIME_FILE).is_file() {
            sum += read_us(&e.path())?.max(0);
        }
    }
    Ok(sum)
}

/// Gives the calling process's cgroup real-time time where it has none.
/// Errors name the file that could not be read or written.
pub fn grant() -> Result<Grant, String> {
    let read = |p: &str| std::fs::read_to_string(p).map_err(|e| format!("reading {p}: {e}"));
    let Some((mount, rel)) =
        cpu_cgroup(&read("/proc/self/cgroup")?, &read("/proc/self/mountinfo")?)
    else {
        return Ok(Grant::NotNeeded);
    };
    if rel.as_os_str().is_empty() || !mount.join(RUNTIME_FILE).is_file() {
        return Ok(Grant::NotNeeded);
    }
    // Top down: a parent's runtime must be raised before its child's.
    let mut dirs: Vec<PathBuf> = rel
        .ancestors()
        .filter(|p| !p.as_os_str().is_empty())
        .map(|p| mount.join(p))
        .collect();
    dirs.reverse();
    let leaf = dirs.last().cloned().unwrap_or_else(|| mount.clone());
    let have = read_us(&leaf)?;
    if have > 0 {
        return Ok(Grant::Had {
            dir: leaf,
            runtime_us: have,
        });
    }
    let mut levels = Vec::with_capacity(dirs.len());
    for d in &dirs {
        levels.push((read_us(d)?, siblings_us(d)?));
    }
    let Some(steps) = plan(read_us(&mount)?, &levels) else {
        return Err(format!(
            "no real-time time to spare above {} (its parents' {RUNTIME_FILE} is taken by other cgroups)",
            leaf.display()
        ));
    };
    let mut given = have;
    for (d, step) in dirs.iter().zip(steps) {
        if let Some(us) = step {
            let f = d.join(RUNTIME_FILE);
            std::fs::write(&f, us.to_string())
                .map_err(|e| format!("writing {us} to {}: {e}", f.display()))?;
            given = us;
        }
    }
    Ok(Grant::Given {
        dir: leaf,
        runtime_us: given,
    })
}

/// At a loop process's start: where its loops will ask for SCHED_FIFO,
/// gives its cgroup real-time time, and logs what it found or did.
pub fn for_fifo(fifo_priority: i32) {
    if fifo_priority <= 0 {
        return;
    }
    match grant() {
        Ok(g) => {
            if let Some(line) = g.line() {
                tracing::info!("{line}");
            }
        }
        Err(e) => tracing::warn!(
            "{e}: SCHED_FIFO will be refused in this cgroup (as root: `cellctl rt-runtime` in it)"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MOUNTINFO: &str = "\
25 1 0:23 / /sys/fs/cgroup rw,relatime - tmpfs tmpfs rw,mode=755
26 25 0:24 / /sys/fs/cgroup/cpu rw,relatime - cgroup cgroup rw,cpu
27 25 0:25 / /sys/fs/cgroup/cpuacct rw,relatime - cgroup cgroup rw,cpuacct
33 25 0:31 / /sys/fs/cgroup/unified rw,relatime - cgroup2 cgroup2 rw
";

    #[test]
    fn the_cpu_hierarchy_and_the_cgroup_in_it_are_found() {
        let cg = "2:cpuacct:/\n1:cpu:/system.slice/cell.service\n0::/\n";
        assert_eq!(
            cpu_cgroup(cg, MOUNTINFO),
            Some((
                PathBuf::from("/sys/fs/cgroup/cpu"),
                PathBuf::from("system.slice/cell.service")
            ))
        );
        let both = "4:cpu,cpuacct:/user.slice\n";
        let mi = "30 25 0:28 / /sys/fs/cgroup/cpu,cpuacct rw - cgroup cgroup rw,cpu,cpuacct\n";
        assert_eq!(
            cpu_cgroup(both, mi),
            Some((
                PathBuf::from("/sys/fs/cgroup/cpu,cpuacct"),
                PathBuf::from("user.slice")
            ))
        );
        // cgroup v2 alone: no rt_runtime_us to give.
        assert_eq!(cpu_cgroup("0::/system.slice/x.service\n", MOUNTINFO), None);
        assert_eq!(
            cpu_cgroup("1:cpu:/\n", MOUNTINFO),
            Some((PathBuf::from("/sys/fs/cgroup/cpu"), PathBuf::new()))
        );
    }

    #[test]
    fn each_level_gets_what_its_parent_spares_top_down() {
        // system.slice and its unit, both at 0, beside a sibling holding 50 ms.
        assert_eq!(
            plan(950_000, &[(0, 50_000), (0, 0)]),
            Some(vec![Some(900_000), Some(900_000)])
        );
        // A parent with less than its own parent spares is raised; the unit
        // gets it less its siblings'.
        assert_eq!(
            plan(950_000, &[(400_000, 0), (0, 100_000)]),
            Some(vec![Some(950_000), Some(850_000)])
        );
        // One with as much keeps it.
        assert_eq!(
            plan(950_000, &[(950_000, 0), (0, 0)]),
            Some(vec![None, Some(950_000)])
        );
        // Everything taken by the siblings: nothing to give.
        assert_eq!(plan(950_000, &[(0, 950_000), (0, 0)]), None);
    }
}
