//! Machine facts, the machine-wide cell lock, CPU time of processes.

use crate::stats::or_nan;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub use cell_harness::CellLock;

/// The lock the end-to-end tests take around every cell (`cell_harness::lock`):
/// held while a benchmark runs, so a benchmark never shares the machine with
/// a test cell. Returns it and how long it took to get.
pub fn lock() -> std::io::Result<(CellLock, Duration)> {
    let t0 = Instant::now();
    let l = cell_harness::lock()?;
    Ok((l, t0.elapsed()))
}

/// utime + stime of a process, all threads [s]; `None` once it is gone.
pub fn proc_cpu_s(pid: u32) -> Option<f64> {
    cell_shared::process::cpu_time_s(pid).map(|(s, _)| s)
}

/// CPU time of this thread [s].
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid timespec pointer; the clock always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// (busy, total) jiffies of all CPUs from /proc/stat.
fn cpu_jiffies() -> Option<(u64, u64)> {
    let s = std::fs::read_to_string("/proc/stat").ok()?;
    let line = s.lines().next()?;
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    let total: u64 = v.iter().take(8).sum();
    let idle = v.get(3)? + v.get(4).copied().unwrap_or(0);
    Some((total - idle, total))
}

/// Share of the machine's CPUs busy over `d` (0..1), before we start anything.
pub fn busy_share(d: Duration) -> f64 {
    let a = cpu_jiffies();
    std::thread::sleep(d);
    match (a, cpu_jiffies()) {
        (Some((b0, t0)), Some((b1, t1))) if t1 > t0 => (b1 - b0) as f64 / (t1 - t0) as f64,
        _ => f64::NAN,
    }
}

/// Processes other than ours using the most CPU over `d`: (pid, name, share of one core).
pub fn top_processes(d: Duration, min_share: f64) -> Vec<(u32, String, f64)> {
    let me = std::process::id();
    let snapshot = || -> Vec<(u32, String, f64)> {
        let Ok(rd) = std::fs::read_dir("/proc") else {
            return Vec::new();
        };
        rd.flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .filter(|&p| p != me)
            .filter_map(|p| {
                let name = std::fs::read_to_string(format!("/proc/{p}/comm")).ok()?;
                Some((p, name.trim().to_string(), proc_cpu_s(p)?))
            })
            .collect()
    };
    let a = snapshot();
    std::thread::sleep(d);
    let b = snapshot();
    let mut out: Vec<(u32, String, f64)> = b
        .into_iter()
        .filter_map(|(p, n, c1)| {
            let (_, _, c0) = a.iter().find(|(q, _, _)| *q == p)?;
            let share = (c1 - c0) / d.as_secs_f64();
            (share >= min_share).then_some((p, n, share))
        })
        .collect();
    out.sort_by(|x, y| y.2.total_cmp(&x.2));
    out
}

pub fn loadavg() -> [f64; 3] {
    let s = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let v: Vec<f64> = s
        .split_whitespace()
        .take(3)
        .filter_map(|x| x.parse().ok())
        .collect();
    [
        v.first().copied().unwrap_or(f64::NAN),
        v.get(1).copied().unwrap_or(f64::NAN),
        v.get(2).copied().unwrap_or(f64::NAN),
    ]
}

pub fn nproc() -> usize {
    std::thread::available_parallelism().map_or(0, |n| n.get())
}

pub fn kernel() -> String {
    std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .unwrap_or_default()
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

/// What the machine looked like when the run started.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Machine {
    pub nproc: usize,
    pub kernel: String,
    pub cpu: String,
    pub loadavg: [f64; 3],
    /// Share of all CPUs busy just before the run (0..1).
    #[serde(deserialize_with = "or_nan")]
    pub busy_share_before: f64,
    pub other_busy_processes: Vec<BusyProcess>,
    /// How long the run waited for the machine to be quiet first [s].
    #[serde(default)]
    pub waited_for_quiet_s: f64,
    /// When the run started, UTC (`2026-12-16T19:19:05Z`).
    #[serde(default)]
    pub started_utc: String,
}

/// Another process using CPU when the run started.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BusyProcess {
    pub pid: u32,
    pub name: String,
    /// Share of one core.
    pub core_share: f64,
}

/// The machine's facts and how busy it is over `sample`, now.
pub fn machine(sample: Duration) -> Machine {
    let started_utc = utc_now();
    let busy = busy_share(sample);
    let others = top_processes(sample, 0.05);
    Machine {
        nproc: nproc(),
        kernel: kernel(),
        cpu: cpu_model(),
        loadavg: loadavg(),
        busy_share_before: (busy * 1000.0).round() / 1000.0,
        other_busy_processes: others
            .into_iter()
            .map(|(pid, name, s)| BusyProcess {
                pid,
                name,
                core_share: (s * 100.0).round() / 100.0,
            })
            .collect(),
        waited_for_quiet_s: 0.0,
        started_utc,
    }
}

/// The current time, UTC, as `YYYY-MM-DDThh:mm:ssZ`.
pub fn utc_now() -> String {
    let s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    utc(s)
}

/// `secs` since the Unix epoch as `YYYY-MM-DDThh:mm:ssZ` (proleptic
/// Gregorian calendar, days to civil date after H. Hinnant).
fn utc(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// CPU time of this process and of its reaped children (cellctl calls, peers,
/// cells once stopped) [s].
pub fn own_cpu_s() -> f64 {
    let Some(f) = cell_shared::process::read_stat(std::process::id(), None) else {
        return f64::NAN;
    };
    // stat(5) fields 14..17 (utime, stime, cutime, cstime) are 11..14 after the name.
    let t: u64 = (11..15)
        .filter_map(|i| f.get(i).and_then(|x| x.parse::<u64>().ok()))
        .sum();
    t as f64 / cell_shared::process::clock_ticks_per_s()
}

/// What else the machine did while a figure was measured: the machine's busy
/// CPU time minus ours (this process and its reaped children), in cores.
/// Call `stop` after the figure's processes have been reaped.
pub struct Load {
    busy0: u64,
    ours0: f64,
    t0: Instant,
}

impl Load {
    pub fn start() -> Load {
        Load {
            busy0: cpu_jiffies().map_or(0, |(b, _)| b),
            ours0: own_cpu_s(),
            t0: Instant::now(),
        }
    }

    /// The figure's share of the machine, once its processes are reaped.
    pub fn stop(&self) -> LoadShare {
        let wall = self.t0.elapsed().as_secs_f64();
        let busy = cpu_jiffies()
            .map_or(0, |(b, _)| b)
            .saturating_sub(self.busy0) as f64
            / cell_shared::process::clock_ticks_per_s();
        let ours = own_cpu_s() - self.ours0;
        let r = |x: f64| (x * 100.0).round() / 100.0;
        LoadShare {
            wall_s: r(wall),
            machine_busy_cores: r(busy / wall),
            ours_cores: r(ours / wall),
            foreign_cores: r(((busy - ours) / wall).max(0.0)),
        }
    }
}

/// CPU use during one figure [cores, to 0.01].
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct LoadShare {
    pub wall_s: f64,
    pub machine_busy_cores: f64,
    #[serde(deserialize_with = "or_nan")]
    pub ours_cores: f64,
    /// Busy cores not counting ours: other work on the machine.
    #[serde(deserialize_with = "or_nan")]
    pub foreign_cores: f64,
}

/// Waits up to `max` until the machine is quiet (busy share under `share`
/// over one second); returns the seconds waited and the last busy share.
pub fn wait_quiet(max: Duration, share: f64) -> (f64, f64) {
    let t0 = Instant::now();
    loop {
        let b = busy_share(Duration::from_secs(1));
        if b < share || t0.elapsed() >= max {
            return (t0.elapsed().as_secs_f64(), b);
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_dates() {
        assert_eq!(super::utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(super::utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(super::utc(1_798_053_545), "2026-12-23T19:19:05Z");
    }
}
