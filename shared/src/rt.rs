//! Real-time helpers for the processes that pace or run the loop.
//!
//! Everything that may be refused by the system (mlockall, SCHED_FIFO, CPU
//! affinity) reports what happened instead of failing: the caller says it once
//! and carries on, as the brief asks. Pacing uses absolute deadlines on
//! CLOCK_MONOTONIC: sleep until `spin_ns` before the deadline, spin the rest, so
//! lateness never accumulates into drift.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

/// SIGINT/SIGTERM set a flag the loops poll; iceoryx2's own handling is disabled
/// in the real-time processes so that a signal never interrupts a cycle.
pub struct Shutdown;

impl Shutdown {
    pub fn install() -> Shutdown {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
            libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        }
        Shutdown
    }
    #[inline]
    pub fn requested(&self) -> bool {
        STOP.load(Ordering::Relaxed)
    }
    pub fn request(&self) {
        STOP.store(true, Ordering::Relaxed);
    }
}

/// CLOCK_MONOTONIC [ns]; comparable across the cell's processes.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `spin_ns` before `deadline_ns` (absolute), then spins to it.
#[inline]
pub fn sleep_until(deadline_ns: u64, spin_ns: u64) {
    let wake = deadline_ns.saturating_sub(spin_ns);
    if now_ns() < wake {
        let ts = libc::timespec {
            tv_sec: (wake / 1_000_000_000) as libc::time_t,
            tv_nsec: (wake % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: absolute sleep on a valid timespec; EINTR just ends it early.
        unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
    }
    while now_ns() < deadline_ns {
        std::hint::spin_loop();
    }
}

/// One wait step of a polling loop: spin briefly, then yield, then sleep. In
/// lockstep the two loop processes wait on each other, and the supervisor and
/// logger must still get a core: yielding hands them the waiting core. Only a
/// peer silent for 10 ms or more (gone, stopped) gets the 50 us sleeps: a
/// sleep that starts while the peer is merely preempted turns a 30 us delay
/// into a 100 us one, and in lockstep such delays cascade (perf showed about
/// 1000 sleeps a second per loop process with the sleep at 2000 polls).
#[inline]
pub fn backoff(spins: u32) {
    if spins < 200 {
        std::hint::spin_loop();
    } else if spins < 20_000 {
        std::thread::yield_now();
    } else {
        std::thread::sleep(std::time::Duration::from_micros(50));
    }
}

/// What the real-time set-up achieved, to be logged once.
#[derive(Debug, Default, Clone)]
pub struct RtReport {
    pub lines: Vec<String>,
}

/// Locks memory, minimises timer slack, and applies SCHED_FIFO and affinity when
/// asked and permitted. Call before the loop starts; never fails.
pub fn prepare(lock_memory: bool, fifo_priority: i32, cpu: i32) -> RtReport {
    let mut r = RtReport::default();
    // SAFETY: plain syscalls with valid arguments.
    unsafe {
        if libc::prctl(libc::PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0 {
            r.lines.push("timer slack 1 ns".into());
        } else {
            r.lines.push(format!(
                "timer slack not set: {}",
                std::io::Error::last_os_error()
            ));
        }
        if lock_memory {
            if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0 {
                r.lines.push("memory locked (mlockall)".into());
            } else {
                r.lines.push(format!(
                    "mlockall refused: {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
        if cpu >= 0 {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu as usize, &mut set);
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                r.lines.push(format!("pinned to CPU {cpu}"));
            } else {
                r.lines.push(format!(
                    "CPU affinity {cpu} refused: {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
    }
    if fifo_priority > 0 {
        r.lines.push(set_fifo(fifo_priority));
    }
    prefault_stack();
    r
}

/// Puts the calling thread under SCHED_FIFO and says what happened. Only for
/// loops that sleep most of their period: a FIFO thread that spins starves the
/// rest of the cell.
pub fn set_fifo(priority: i32) -> String {
    sched_text(try_fifo(priority))
}

/// `set_fifo` without the text, so a hot loop can call it without allocating.
/// Returns the scheduling code `sched_text` reads: the priority when
/// SCHED_FIFO was granted, minus the errno when it was refused.
pub fn try_fifo(priority: i32) -> i32 {
    let p = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: plain syscall on the calling thread with a valid parameter.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
        priority
    } else {
        -std::io::Error::last_os_error()
            .raw_os_error()
            .unwrap_or(1)
            .max(1)
    }
}

/// A scheduling code in words: 0 SCHED_OTHER (not asked), the priority under
/// SCHED_FIFO, or minus the errno of a refusal (see `try_fifo`).
pub fn sched_text(code: i32) -> String {
    match code {
        0 => "SCHED_OTHER".into(),
        p if p > 0 => format!("SCHED_FIFO priority {p}"),
        e => format!(
            "SCHED_FIFO refused ({}), running as SCHED_OTHER",
            std::io::Error::from_raw_os_error(-e)
        ),
    }
}

/// Touches stack pages now so the loop never page-faults on them.
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        // SAFETY: in-bounds volatile write keeps the compiler from removing it.
        unsafe { std::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
    }
    std::hint::black_box(&buf);
}

/// Running statistics of one timing figure, O(1) and allocation-free.
#[derive(Debug, Clone, Copy, Default)]
pub struct Running {
    pub n: u64,
    pub sum: f64,
    pub max: f64,
}

impl Running {
    #[inline]
    pub fn add(&mut self, x: f64) {
        self.n += 1;
        self.sum += x;
        if x > self.max {
            self.max = x;
        }
    }
    pub fn mean(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum / self.n as f64
        }
    }
}

/// Period, compute and lateness over a window, with overruns and underruns.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopWindow {
    pub period: Running,
    pub compute: Running,
    pub lateness: Running,
    pub overruns: u64,
    pub underruns: u64,
}

impl LoopWindow {
    #[inline]
    pub fn add(&mut self, period_ns: f64, compute_ns: f64, lateness_ns: f64) {
        if period_ns > 0.0 {
            self.period.add(period_ns);
        }
        self.compute.add(compute_ns);
        self.lateness.add(lateness_ns);
    }

    pub fn to_payload(&self) -> crate::channels::LoopStats {
        crate::channels::LoopStats {
            cycles: self.compute.n,
            period_mean_ns: self.period.mean(),
            period_max_ns: self.period.max,
            compute_mean_ns: self.compute.mean(),
            compute_max_ns: self.compute.max,
            lateness_mean_ns: self.lateness.mean(),
            lateness_max_ns: self.lateness.max,
            overruns: self.overruns,
            underruns: self.underruns,
        }
    }
}

/// Total and last-second windows of a loop.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopTimer {
    pub total: LoopWindow,
    pub current: LoopWindow,
    pub last_s: LoopWindow,
    window_start_ns: u64,
}

impl LoopTimer {
    #[inline]
    pub fn add(&mut self, now_ns: u64, period_ns: f64, compute_ns: f64, lateness_ns: f64) {
        self.total.add(period_ns, compute_ns, lateness_ns);
        self.current.add(period_ns, compute_ns, lateness_ns);
        if now_ns.saturating_sub(self.window_start_ns) >= 1_000_000_000 {
            self.last_s = self.current;
            self.current = LoopWindow::default();
            self.window_start_ns = now_ns;
        }
    }
    #[inline]
    pub fn overrun(&mut self) {
        self.total.overruns += 1;
        self.current.overruns += 1;
    }
    #[inline]
    pub fn underrun(&mut self) {
        self.total.underruns += 1;
        self.current.underruns += 1;
    }
    /// The last full second, or the running one before the first second ends.
    pub fn recent(&self) -> &LoopWindow {
        if self.last_s.compute.n > 0 {
            &self.last_s
        } else {
            &self.current
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleep_until_reaches_the_deadline() {
        let d = now_ns() + 2_000_000;
        sleep_until(d, 20_000);
        assert!(now_ns() >= d);
    }

    #[test]
    fn windows_roll_over() {
        let mut t = LoopTimer::default();
        t.add(0, 50_000.0, 1_000.0, 10.0);
        t.add(500_000_000, 50_000.0, 3_000.0, 10.0);
        t.add(1_000_000_001, 50_000.0, 2_000.0, 10.0);
        assert_eq!(t.total.compute.n, 3);
        assert_eq!(t.last_s.compute.max, 3_000.0);
        assert_eq!(t.current.compute.n, 0);
    }
}
