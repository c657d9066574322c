//! The loops' doorbell: a pair of futex words in shared memory that let a
//! loop waiting for its peer sleep in the kernel instead of burning the CPU
//! it shares with something else.
//!
//! Each side rings after it has sent (the HAL after a sample, the controller
//! after a command), in both clock modes. In lockstep a side that has spun
//! for a while without news sleeps on the peer's word until the peer rings:
//! on a quiet machine the answer comes within the spin and nobody sleeps
//! (`ring` is then one atomic increment and one load); on a busy one the
//! sleeper's CPU goes to the peer or to the other work at once. In realtime,
//! with the loops on one CPU, the controller sleeps on it between samples,
//! so the CPU is free for others between the loops' turns instead of spun
//! away (the kernel throttles SCHED_FIFO threads that never sleep).
//!
//! The ring counts are also the loops' pulse: only the loop threads advance
//! them, so the supervisor tells a running loop whose helper threads are late
//! from a stopped or dead one (`Pulse`).
//!
//! Two more words wake a resting lockstep cell at once instead of at its
//! next idle tick: the supervisor rings `Side::Supervisor` after it sent
//! the loops something (a request, a job's reference), which the resting
//! HAL sleeps on; an operator's tool rings `Side::Operator` after its
//! request, which the resting supervisor sleeps on. So an idle cell wakes a
//! few times a second and still answers at once.
//!
//! The words live in a file of the domain in /dev/shm, owner-only, created by
//! the HAL and opened by the controller, the supervisor and operator tools.

use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

/// Who rings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Hal = 0,
    Controller = 1,
    /// The supervisor, to a resting HAL: something for the loops is waiting.
    Supervisor = 2,
    /// An operator's tool, to a resting supervisor: a request is waiting.
    Operator = 3,
}

#[repr(C, align(64))]
struct Word {
    /// Rings so far.
    seq: AtomicU32,
    /// Nonzero while the other side sleeps on `seq`.
    sleepers: AtomicU32,
    /// The CPU the ringing side ran on when it last rang, plus one (0: not
    /// known yet).
    cpu: AtomicU32,
    /// The CPU this side's loop is pinned to, plus one (0: placed by the
    /// kernel).
    pinned: AtomicU32,
}

/// The CPU this thread runs on, plus one (0 if unknown). A load from the
/// kernel's restartable-sequences area in glibc, no system call.
#[inline]
fn this_cpu() -> u32 {
    // SAFETY: sched_getcpu has no preconditions.
    let c = unsafe { libc::sched_getcpu() };
    if c < 0 {
        0
    } else {
        c as u32 + 1
    }
}

#[repr(C)]
struct Bells {
    hal: Word,
    controller: Word,
    supervisor: Word,
    operator: Word,
}

const SIZE: usize = std::mem::size_of::<Bells>();

/// A mapping of the domain's doorbell.
pub struct Doorbell {
    bells: *mut Bells,
}

// SAFETY: the mapping is only accessed through atomics.
unsafe impl Send for Doorbell {}

fn path(domain: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(format!("/dev/shm/{}loops.bell", crate::ipc::prefix(domain)))
}

impl Doorbell {
    /// The HAL's end: creates (or takes over) the domain's doorbell.
    pub fn create(domain: &str) -> std::io::Result<Doorbell> {
        Self::map(domain, true)
    }

    /// The controller's end: the HAL's doorbell, if it has made one.
    pub fn open(domain: &str) -> std::io::Result<Doorbell> {
        Self::map(domain, false)
    }

    /// Removes the domain's doorbell file, if any: a controller that starts
    /// later then finds none.
    pub fn remove(domain: &str) {
        let _ = std::fs::remove_file(path(domain));
    }

    fn map(domain: &str, create: bool) -> std::io::Result<Doorbell> {
        use std::os::unix::fs::OpenOptionsExt;
        use std::os::unix::io::AsRawFd;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(create)
            .mode(0o600)
            .open(path(domain))?;
        if create {
            file.set_len(SIZE as u64)?;
        } else if file.metadata()?.len() < SIZE as u64 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "the doorbell file is too short",
            ));
        }
        // SAFETY: a shared mapping of a file at least SIZE long; the file
        // descriptor may close afterwards, the mapping stays.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                SIZE,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Doorbell {
            bells: p as *mut Bells,
        })
    }

    fn word(&self, side: Side) -> &Word {
        // SAFETY: the mapping lives as long as self and is only used atomically.
        let bells = unsafe { &*self.bells };
        match side {
            Side::Hal => &bells.hal,
            Side::Controller => &bells.controller,
            Side::Supervisor => &bells.supervisor,
            Side::Operator => &bells.operator,
        }
    }

    /// How many times `side` has rung: read before the last look at the
    /// channel, then passed to `sleep`.
    #[inline]
    pub fn rings(&self, side: Side) -> u32 {
        self.word(side).seq.load(Ordering::Acquire)
    }

    /// `side` has sent: wakes the peer if it sleeps. Allocation-free; a
    /// syscall only when someone sleeps.
    #[inline]
    pub fn ring(&self, side: Side) {
        let w = self.word(side);
        w.cpu.store(this_cpu(), Ordering::Relaxed);
        w.seq.fetch_add(1, Ordering::AcqRel);
        if w.sleepers.load(Ordering::Acquire) != 0 {
            // SAFETY: FUTEX_WAKE on a valid, shared, aligned u32.
            unsafe {
                libc::syscall(
                    libc::SYS_futex,
                    w.seq.as_ptr(),
                    libc::FUTEX_WAKE,
                    i32::MAX,
                    std::ptr::null::<libc::timespec>(),
                );
            }
        }
    }

    /// Whether a thread sleeps until `side` rings (the controller between
    /// samples): the ringing side then need not hand it the CPU.
    #[inline]
    pub fn awaited(&self, side: Side) -> bool {
        self.word(side).sleepers.load(Ordering::Relaxed) != 0
    }

    /// Says which CPU this side's loop is pinned to (`None`: placed by the
    /// kernel).
    pub fn set_pinned(&self, side: Side, cpu: Option<usize>) {
        let v = cpu.map_or(0, |c| c as u32 + 1);
        self.word(side).pinned.store(v, Ordering::Release);
    }

    /// The CPU `side`'s loop is pinned to, if it is.
    #[inline]
    pub fn pinned(&self, side: Side) -> Option<usize> {
        let c = self.word(side).pinned.load(Ordering::Acquire);
        (c != 0).then(|| c as usize - 1)
    }

    /// `side` last rang from the CPU this thread runs on: while it waits
    /// for the CPU there, spinning only keeps it off.
    #[inline]
    pub fn shares_cpu_with(&self, side: Side) -> bool {
        let peer = self.word(side).cpu.load(Ordering::Relaxed);
        peer != 0 && peer == this_cpu()
    }

    /// Sleeps until `side` rings past `seen` (a value of `rings` read before
    /// the caller last found nothing), or `timeout` passes.
    #[inline]
    pub fn sleep(&self, side: Side, seen: u32, timeout: Duration) {
        let w = self.word(side);
        w.sleepers.fetch_add(1, Ordering::AcqRel);
        if w.seq.load(Ordering::Acquire) == seen {
            let ts = libc::timespec {
                tv_sec: timeout.as_secs() as libc::time_t,
                tv_nsec: timeout.subsec_nanos() as libc::c_long,
            };
            // SAFETY: FUTEX_WAIT on a valid, shared, aligned u32 with a
            // relative timeout; it returns at once if the word moved.
            unsafe {
                libc::syscall(
                    libc::SYS_futex,
                    w.seq.as_ptr(),
                    libc::FUTEX_WAIT,
                    seen,
                    &ts as *const libc::timespec,
                );
            }
        }
        w.sleepers.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Rings `side` on `domain`'s doorbell once, if the HAL has made one (an
/// operator's tool after its request); nothing without one.
pub fn ring_once(domain: &str, side: Side) {
    if let Ok(b) = Doorbell::open(domain) {
        b.ring(side);
    }
}

impl Drop for Doorbell {
    fn drop(&mut self) {
        // SAFETY: unmapping what `map` mapped.
        unsafe { libc::munmap(self.bells as *mut libc::c_void, SIZE) };
    }
}

/// The loops' pulse as another process sees it: when each loop last rang.
/// Only the loop threads ring, so a pulse that keeps moving is a running
/// loop whatever its status thread does, and a pulse that stops is a loop
/// that stopped (killed, SIGSTOP, a HAL waiting for a lockstep controller
/// that is gone).
pub struct Pulse {
    bell: Option<Doorbell>,
    /// Ring counts at the last look, HAL then controller.
    seen: [u32; 2],
    /// When each count last moved [ns, CLOCK_MONOTONIC], 0 never.
    moved_ns: [u64; 2],
    opened_ns: u64,
}

/// A pulse silent this long on both sides maps the doorbell again: a HAL
/// started anew may have made a new file.
const REOPEN_NS: u64 = 1_000_000_000;

impl Default for Pulse {
    fn default() -> Self {
        Pulse::new()
    }
}

impl Pulse {
    pub fn new() -> Pulse {
        Pulse {
            bell: None,
            seen: [0; 2],
            moved_ns: [0; 2],
            opened_ns: 0,
        }
    }

    /// Looks at the ring counts of `domain`'s loops at `now_ns`.
    pub fn look(&mut self, domain: &str, now_ns: u64) {
        let stale = |t: u64| now_ns.saturating_sub(t) > REOPEN_NS;
        if self.bell.is_none()
            || (stale(self.moved_ns[0]) && stale(self.moved_ns[1]) && stale(self.opened_ns))
        {
            self.bell = Doorbell::open(domain).ok();
            self.opened_ns = now_ns;
        }
        let Some(b) = &self.bell else {
            return;
        };
        for (i, side) in [Side::Hal, Side::Controller].into_iter().enumerate() {
            let n = b.rings(side);
            if n != self.seen[i] {
                self.seen[i] = n;
                self.moved_ns[i] = now_ns;
            }
        }
    }

    /// The doorbell of the last look, if the HAL has made one.
    pub fn bell(&self) -> Option<&Doorbell> {
        self.bell.as_ref()
    }

    /// How long `side`'s loop has not rung at `now_ns` [ns]; `None` when it
    /// was never seen to ring.
    pub fn silent_ns(&self, side: Side, now_ns: u64) -> Option<u64> {
        let t = self.moved_ns[side as usize];
        (t != 0).then(|| now_ns.saturating_sub(t))
    }
}

/// How a lockstep loop waits for its peer.
///
/// - The peer last rang from another CPU: it is most likely running, and
///   its answer comes within a quiet hand-off (1 to 3 µs). Spin for up to
///   `SPIN_NS`, then sleep on the doorbell.
/// - The peer last rang from this loop's own CPU: it cannot answer while
///   this loop spins there. Yield to it (`YIELDS` times: with nothing else
///   on the CPU that hands it over at once, and while both are runnable an
///   idle CPU can pull one of them away), then sleep.
#[derive(Debug, Clone, Copy)]
pub struct Patience {
    started_ns: u64,
    /// Whether the peer is on this loop's CPU.
    shared: bool,
    /// Look at where the peer is in the next plan. Looking reads the word
    /// the peer writes each tick, so it happens every `RECHECK` waits and
    /// after a sleep (the machine changed), not every wait.
    recheck: bool,
    waits: u32,
    /// Looks in this wait.
    polls: u32,
    /// The peer is in no hurry (`begin_resting`): sleep at once, and long.
    resting: bool,
}

/// A peer on another CPU that has not answered within this long is most
/// likely not running: sleep instead of spinning [ns]. Long enough that a
/// quiet machine's rare slow hand-offs (another thread of the cell taking the
/// CPU for a moment) end in the spin: waking a sleeper on an idle virtual CPU
/// costs tens of microseconds.
pub const SPIN_NS: u64 = 200_000;

/// How long a loop yields to a peer on its own CPU before it sleeps [ns].
pub const YIELD_NS: u64 = 50_000;

/// Polls between clock reads while spinning.
const CLOCK_EVERY: u32 = 16;

/// Waits between looks at which CPU the peer is on.
pub const RECHECK: u32 = 16;

impl Patience {
    pub fn new(now_ns: u64) -> Patience {
        Patience {
            started_ns: now_ns,
            shared: false,
            recheck: true,
            waits: 0,
            polls: 0,
            resting: false,
        }
    }

    /// A new wait begins at `now_ns`.
    #[inline]
    pub fn begin(&mut self, now_ns: u64) {
        self.started_ns = now_ns;
        self.polls = 0;
        self.resting = false;
        self.waits = self.waits.wrapping_add(1);
        if self.waits.is_multiple_of(RECHECK) {
            self.recheck = true;
        }
    }

    /// A new wait begins at `now_ns` for a peer that is in no hurry (an idle
    /// lockstep cell): it sleeps at once instead of spinning first.
    #[inline]
    pub fn begin_resting(&mut self, now_ns: u64) {
        self.begin(now_ns);
        self.resting = true;
    }
}

/// How long one sleep on the doorbell lasts at most, so that a waiting loop
/// still looks after its timeouts and status.
pub const SLEEP: Duration = Duration::from_millis(1);

/// How long one sleep lasts at most while the peer is in no hurry (an idle
/// lockstep cell ticks at `cell.lockstep_idle_hz`): it is woken by the ring,
/// and every wake-up of an idle cell costs the machine.
pub const REST: Duration = Duration::from_millis(100);

/// What a lockstep wait does after its next look at the channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    Spin,
    Yield,
    /// Sleep unless the peer has rung past this count, read before the look.
    Sleep(u32),
    /// The same for a peer in no hurry: up to `REST` at a time.
    Rest(u32),
    /// No doorbell: `rt::backoff`.
    Backoff,
}

impl Patience {
    /// The step after the next look, decided before it (see [`Patience`]).
    /// Only a sleep reads the peer's rings, so that a spinning loop leaves
    /// the peer's word alone and its ring costs no cache-line transfer.
    #[inline]
    pub fn plan(&mut self, bell: Option<&Doorbell>, peer: Side) -> Step {
        let Some(b) = bell else {
            return Step::Backoff;
        };
        if self.resting {
            return Step::Rest(b.rings(peer));
        }
        if self.recheck {
            self.shared = b.shares_cpu_with(peer);
            self.recheck = false;
        }
        self.polls = self.polls.wrapping_add(1);
        if !self.shared && !self.polls.is_multiple_of(CLOCK_EVERY) {
            // A quiet hand-off is over within a few polls: no clock read
            // between them.
            return Step::Spin;
        }
        let waited_ns = crate::rt::now_ns().saturating_sub(self.started_ns);
        if self.shared {
            if waited_ns < YIELD_NS {
                return Step::Yield;
            }
        } else if waited_ns < SPIN_NS {
            return Step::Spin;
        }
        self.recheck = true;
        Step::Sleep(b.rings(peer))
    }
}

impl Step {
    /// Takes the step, after a look that found nothing: `spins` looks so
    /// far in this wait. Returns true when it slept.
    #[inline]
    pub fn take(self, bell: Option<&Doorbell>, peer: Side, spins: u32) -> bool {
        match (self, bell) {
            (Step::Spin, _) => std::hint::spin_loop(),
            (Step::Yield, _) => crate::rt::relax(),
            (Step::Sleep(seen), Some(b)) => {
                b.sleep(peer, seen, SLEEP);
                return true;
            }
            (Step::Rest(seen), Some(b)) => {
                b.sleep(peer, seen, REST);
                return true;
            }
            _ => crate::rt::backoff(spins),
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn a_ring_wakes_a_sleeper_and_a_missed_one_does_not_block() {
        let domain = format!("belltest{}", std::process::id());
        let hal = Doorbell::create(&domain).unwrap();
        let ctl = Doorbell::open(&domain).unwrap();
        // Rung before the sleep: the sleep returns at once.
        let seen = ctl.rings(Side::Hal);
        hal.ring(Side::Hal);
        let t0 = Instant::now();
        ctl.sleep(Side::Hal, seen, Duration::from_secs(5));
        assert!(t0.elapsed() < Duration::from_secs(1));
        // Rung while asleep: woken.
        let seen = ctl.rings(Side::Hal);
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            hal.ring(Side::Hal);
            hal
        });
        let t0 = Instant::now();
        ctl.sleep(Side::Hal, seen, Duration::from_secs(5));
        assert!(t0.elapsed() < Duration::from_secs(2));
        drop(t.join().unwrap());
        let _ = std::fs::remove_file(path(&domain));
    }
}
