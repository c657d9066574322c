//! Real-time helpers for the processes that pace or run the loop.
//!
//! Everything that may be refused by the system (mlockall, SCHED_FIFO, CPU
//! affinity, nice) reports what happened instead of failing: the caller says
//! it once and carries on, since a cell without those privileges still runs,
//! only with more jitter. Pacing uses absolute deadlines on CLOCK_MONOTONIC.

mod place;
mod timing;

pub use place::*;
pub use timing::*;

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

/// Hands the CPU to another runnable thread, if any, and returns. The loops
/// wait this way: on a CPU they share it gives the other loop its turn at
/// once, on a CPU of their own it is a spin.
#[inline]
pub fn relax() {
    // SAFETY: sched_yield has no preconditions.
    unsafe { libc::sched_yield() };
}

/// The sleep of a helper thread that polls: halving down to `base` while
/// there is work, doubling up to `max` while there is none, so that an idle
/// cell that sends a little now and then wakes it about twice for each, and
/// a busy one soon as often as `base`.
#[derive(Debug, Clone, Copy)]
pub struct PollSleep {
    base: std::time::Duration,
    max: std::time::Duration,
    now: std::time::Duration,
}

impl PollSleep {
    pub const fn new(base: std::time::Duration, max: std::time::Duration) -> PollSleep {
        PollSleep {
            base,
            max,
            now: base,
        }
    }

    /// Sleeps after a poll that found work (`worked`) or none.
    pub fn sleep(&mut self, worked: bool) {
        std::thread::sleep(self.next(worked));
    }

    /// The sleep after a poll that found work (`worked`) or none.
    pub fn next(&mut self, worked: bool) -> std::time::Duration {
        self.now = if worked {
            (self.now / 2).max(self.base)
        } else {
            (self.now * 2).min(self.max)
        };
        self.now
    }
}

/// What the real-time set-up achieved, to be logged once.
#[derive(Debug, Default, Clone)]
pub struct RtReport {
    pub lines: Vec<String>,
}

/// Locks memory and minimises timer slack. Scheduling and placement are
/// `Sched::apply`'s. Call before the loop starts; never fails.
pub fn prepare(lock_memory: bool) -> RtReport {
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
            // On fault: a page is locked when first touched, not all at
            // once. The shared-memory pools iceoryx2 maps for the worst case
            // (every subscriber's buffer full) are hundreds of MB that the
            // loop never touches; populating them would cost seconds at
            // start, and unlocking them at exit stalls the CPU the process
            // dies on for tens of ms.
            if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | libc::MCL_ONFAULT) == 0 {
                r.lines
                    .push("memory locked as it is touched (mlockall, on fault)".into());
            } else {
                r.lines.push(format!(
                    "mlockall refused: {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
    }
    prefault_stack();
    r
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

/// Writes every slot of a ring once now without publishing any, so that the
/// loop's first pass through it does not page-fault: the kernel would
/// otherwise find and zero a fresh page on the hot path every few samples
/// (the controller's telemetry ring is about 7 500 pages). Run it before
/// the loop starts; only free slots are written, samples in the ring stay.
pub fn prefault_ring<T>(ring: &mut rtrb::Producer<T>) {
    let Ok(mut chunk) = ring.write_chunk_uninit(ring.slots()) else {
        return;
    };
    let (a, b) = chunk.as_mut_slices();
    for slot in a.iter_mut().chain(b.iter_mut()) {
        *slot = std::mem::MaybeUninit::zeroed();
    }
    std::hint::black_box(chunk.as_mut_slices());
    // Dropped uncommitted: the consumer sees no sample.
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_prefaulted_ring_publishes_nothing_and_keeps_its_room() {
        let (mut tx, mut rx) = rtrb::RingBuffer::<[u64; 64]>::new(1000);
        prefault_ring(&mut tx);
        assert_eq!(tx.slots(), 1000);
        assert!(rx.pop().is_err());
        tx.push([7; 64]).unwrap();
        assert_eq!(rx.pop().unwrap(), [7; 64]);
        assert!(rx.pop().is_err());
    }

    #[test]
    fn a_poll_sleep_halves_with_work_and_doubles_without() {
        let ms = std::time::Duration::from_millis;
        let mut p = PollSleep::new(ms(2), ms(100));
        let idle: Vec<_> = (0..7).map(|_| p.next(false).as_millis()).collect();
        assert_eq!(idle, [4, 8, 16, 32, 64, 100, 100]);
        // One item now and then: about two wake-ups for each.
        assert_eq!((p.next(true), p.next(false)), (ms(50), ms(100)));
        // Steady work: down to the base within a few polls.
        let busy: Vec<_> = (0..7).map(|_| p.next(true).as_millis()).collect();
        assert_eq!(busy, [50, 25, 12, 6, 3, 2, 2]);
    }

    #[test]
    fn sleep_until_reaches_the_deadline() {
        let d = now_ns() + 2_000_000;
        sleep_until(d, 20_000);
        assert!(now_ns() >= d);
    }

    #[test]
    fn layouts_keep_helpers_off_the_loop_cpus() {
        use crate::config::Placement;
        let all = CpuSet::allowed();
        let n = all.cpus().count();
        let last = all.cpus().last().unwrap();
        let shared = RoleCpus::new(Placement::Shared, -1);
        assert_eq!(shared.hal, CpuSet::one(last));
        assert_eq!(shared.controller, shared.hal);
        if n > 1 {
            assert!(!shared.helpers.contains(last));
            let sep = RoleCpus::new(Placement::Separate, -1);
            assert_ne!(sep.hal, sep.controller);
            if n > 2 {
                assert!(!sep.helpers.contains(sep.controller.first().unwrap()));
            }
        } else {
            assert_eq!(shared.helpers, all);
        }
        // A CPU the process may not use falls back to the last one.
        assert_eq!(
            RoleCpus::new(Placement::Shared, 1023).hal,
            CpuSet::one(last)
        );
        assert_eq!(RoleCpus::new(Placement::None, -1).hal, all);
    }

    #[test]
    fn on_a_shared_cpu_the_controller_loop_runs_above_the_hal() {
        use crate::config::{CellConfig, Placement};
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
        let mut rt = CellConfig::load(&dir.join("cell.toml")).unwrap().realtime;
        let prio = |rt: &crate::config::Realtime, role| {
            let layout = RoleCpus::new(rt.placement, rt.loop_cpu);
            Sched::realtime(rt, &layout, role).fifo_priority
        };
        rt.placement = Placement::Shared;
        rt.fifo_priority = 50;
        assert_eq!(prio(&rt, Role::HalLoop), 50);
        assert_eq!(prio(&rt, Role::ControllerLoop), 51);
        assert_eq!(prio(&rt, Role::Helper), 0);
        // A CPU each: neither keeps the other off, so no order between them.
        rt.placement = Placement::Separate;
        rt.fifo_priority = 50;
        assert_eq!(prio(&rt, Role::ControllerLoop), 50);
        // SCHED_OTHER stays SCHED_OTHER.
        rt.placement = Placement::Shared;
        rt.fifo_priority = 0;
        assert_eq!(prio(&rt, Role::ControllerLoop), 0);
    }

    #[test]
    fn lockstep_loops_take_cpus_apart_where_there_are_two() {
        let two = RoleCpus {
            hal: CpuSet::one(1),
            controller: CpuSet::one(1),
            helpers: CpuSet::one(0),
            all: CpuSet::one(0).with(1),
        };
        assert_eq!(
            Sched::lockstep_loop(&two, Some(0), None).cpus,
            CpuSet::one(0)
        );
        assert_eq!(
            Sched::lockstep_loop(&two, None, Some(0)).cpus,
            CpuSet::one(1)
        );
        // Not known where the HAL is, or not a CPU of ours: anywhere.
        assert_eq!(Sched::lockstep_loop(&two, None, None).cpus, two.all);
        assert_eq!(Sched::lockstep_loop(&two, None, Some(7)).cpus, two.all);
        let one = RoleCpus {
            all: CpuSet::one(3),
            ..two
        };
        assert_eq!(Sched::lockstep_loop(&one, Some(3), None).cpus, one.all);
        assert_eq!(Sched::lockstep_loop(&one, None, Some(3)).cpus, one.all);
        let s = Sched::lockstep_loop(&two, Some(1), None);
        assert_eq!((s.nice, s.fifo_priority, s.slice_ns), (0, 0, 0));
    }

    #[test]
    fn cpu_sets_add_and_remove() {
        let s = CpuSet::one(3).with(70).without(3);
        assert!(!s.contains(3) && s.contains(70));
        assert_eq!(s.first(), Some(70));
        assert_eq!(s.to_string(), "70");
        assert!(CpuSet::EMPTY.is_empty());
    }

    #[test]
    fn a_cycle_s_period_runs_from_the_last_start() {
        let mut t = LoopTimer::default();
        assert_eq!(t.cycle(1_000, 2_000, 0), 0);
        assert_eq!(t.cycle(51_000, 52_500, 10), 50_000);
        assert_eq!(t.total.compute.max, 1_500.0);
        t.restart();
        assert_eq!(t.cycle(900_000, 901_000, 0), 0);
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
