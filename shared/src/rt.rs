//! Real-time helpers for the processes that pace or run the loop.
//!
//! Everything that may be refused by the system (mlockall, SCHED_FIFO, CPU
//! affinity, nice) reports what happened instead of failing: the caller says
//! it once and carries on, since a cell without those privileges still runs,
//! only with more jitter. Pacing uses absolute deadlines on CLOCK_MONOTONIC.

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

/// A set of CPUs, fixed-size so that applying it never allocates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuSet {
    bits: [u64; 16],
}

impl CpuSet {
    pub const EMPTY: CpuSet = CpuSet { bits: [0; 16] };

    pub fn one(cpu: usize) -> CpuSet {
        CpuSet::EMPTY.with(cpu)
    }

    pub fn with(mut self, cpu: usize) -> CpuSet {
        if cpu < 1024 {
            self.bits[cpu / 64] |= 1 << (cpu % 64);
        }
        self
    }

    pub fn without(mut self, cpu: usize) -> CpuSet {
        if cpu < 1024 {
            self.bits[cpu / 64] &= !(1 << (cpu % 64));
        }
        self
    }

    pub fn contains(&self, cpu: usize) -> bool {
        cpu < 1024 && self.bits[cpu / 64] & (1 << (cpu % 64)) != 0
    }

    pub fn is_empty(&self) -> bool {
        self.bits.iter().all(|b| *b == 0)
    }

    pub fn cpus(&self) -> impl Iterator<Item = usize> + '_ {
        (0..1024).filter(|c| self.contains(*c))
    }

    /// The lowest CPU of the set, for a one-CPU set its CPU.
    pub fn first(&self) -> Option<usize> {
        self.cpus().next()
    }

    /// The CPUs this process may run on (taskset, cgroup cpusets).
    pub fn allowed() -> CpuSet {
        // SAFETY: a zeroed cpu_set_t is valid; the call fills it.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        let ok =
            unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) }
                == 0;
        let mut out = CpuSet::EMPTY;
        for cpu in 0..1024usize.min(libc::CPU_SETSIZE as usize) {
            // SAFETY: cpu < CPU_SETSIZE.
            if !ok || unsafe { libc::CPU_ISSET(cpu, &set) } {
                out = out.with(cpu);
            }
        }
        if !ok {
            // Unknown: every online CPU.
            // SAFETY: sysconf has no preconditions.
            let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
            out = CpuSet::EMPTY;
            for cpu in 0..n.min(1024) {
                out = out.with(cpu);
            }
        }
        out
    }

    /// Restricts the calling thread to this set; the errno on refusal.
    pub fn pin_this_thread(&self) -> Result<(), i32> {
        // SAFETY: a zeroed cpu_set_t is valid; CPU_SET stays within CPU_SETSIZE.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for (w, bits) in self.bits.iter().enumerate() {
            for b in 0..64 {
                let cpu = w * 64 + b;
                if bits & (1 << b) != 0 && cpu < libc::CPU_SETSIZE as usize {
                    unsafe { libc::CPU_SET(cpu, &mut set) };
                }
            }
        }
        // SAFETY: valid set of the right size, for the calling thread.
        if unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) } == 0
        {
            Ok(())
        } else {
            Err(errno())
        }
    }
}

impl std::fmt::Display for CpuSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let list: Vec<String> = self.cpus().map(|c| c.to_string()).collect();
        write!(f, "{}", list.join(","))
    }
}

/// The cell's threads, as far as placement and scheduling go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The HAL's clock loop.
    HalLoop,
    /// The controller's loop.
    ControllerLoop,
    /// Everything else: supervisor, logger, telemetry and status threads.
    Helper,
}

/// Where each role runs in realtime mode, from `[realtime]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RoleCpus {
    pub hal: CpuSet,
    pub controller: CpuSet,
    pub helpers: CpuSet,
    /// Every CPU the process was allowed when the layout was made.
    pub all: CpuSet,
}

impl RoleCpus {
    /// The layout for `placement` on the CPUs this process may use. The loop
    /// CPU is `loop_cpu`, or the last allowed one for -1; a CPU that is not
    /// allowed falls back to the last one. Helpers get every other CPU, or
    /// all of them on a machine with no CPU to spare.
    pub fn new(placement: crate::config::Placement, loop_cpu: i32) -> RoleCpus {
        use crate::config::Placement;
        let allowed = CpuSet::allowed();
        let last = allowed.cpus().last().unwrap_or(0);
        let hal_cpu = usize::try_from(loop_cpu)
            .ok()
            .filter(|c| allowed.contains(*c))
            .unwrap_or(last);
        let spare = |taken: CpuSet| {
            let rest = taken.cpus().fold(allowed, |s, c| s.without(c));
            if rest.is_empty() {
                allowed
            } else {
                rest
            }
        };
        match placement {
            Placement::None => RoleCpus {
                hal: allowed,
                controller: allowed,
                helpers: allowed,
                all: allowed,
            },
            Placement::Shared => {
                let one = CpuSet::one(hal_cpu);
                RoleCpus {
                    hal: one,
                    controller: one,
                    helpers: spare(one),
                    all: allowed,
                }
            }
            Placement::Separate => {
                let below = allowed
                    .cpus()
                    .filter(|c| *c != hal_cpu)
                    .filter(|c| *c < hal_cpu)
                    .last()
                    .or_else(|| allowed.cpus().find(|c| *c != hal_cpu))
                    .unwrap_or(hal_cpu);
                let both = CpuSet::one(hal_cpu).with(below);
                RoleCpus {
                    hal: CpuSet::one(hal_cpu),
                    controller: CpuSet::one(below),
                    helpers: spare(both),
                    all: allowed,
                }
            }
        }
    }

    pub fn cpus(&self, role: Role) -> CpuSet {
        match role {
            Role::HalLoop => self.hal,
            Role::ControllerLoop => self.controller,
            Role::Helper => self.helpers,
        }
    }
}

/// The SCHED_FIFO priority of a loop that answers another on the CPU they
/// share and sleeps between its turns: one above the other's, so that its
/// ring hands the answering loop the CPU at once. 0 (SCHED_OTHER) stays 0.
pub fn answering_priority(fifo_priority: i32) -> i32 {
    if fifo_priority > 0 {
        (fifo_priority + 1).min(99)
    } else {
        0
    }
}

/// How a thread is scheduled: its CPUs, nice value and SCHED_FIFO priority.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sched {
    pub cpus: CpuSet,
    pub nice: i32,
    /// 0 for SCHED_OTHER.
    pub fifo_priority: i32,
    /// Under SCHED_OTHER: the EEVDF slice to ask for, 0 for the kernel's
    /// default [ns]. A short slice lets a thread that wakes preempt a
    /// CPU-bound one at once instead of at the end of that one's slice.
    pub slice_ns: u64,
}

/// What `Sched::apply` achieved: codes, so that a loop can apply it without
/// allocating and a helper thread can say it in words (`Applied::text`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Applied {
    /// The lowest CPU pinned to, -1 when not pinned to one CPU, minus the
    /// errno - 1000 when refused.
    pub cpu: i32,
    /// The nice value set, or the errno + 1000 when refused.
    pub nice: i32,
    /// As `try_fifo`: the priority, 0 for SCHED_OTHER, minus the errno.
    pub fifo: i32,
    /// Under SCHED_OTHER: the slice granted [us], 0 for the kernel's
    /// default, minus the errno when refused (see `set_slice`).
    pub slice_us: i32,
}

impl Sched {
    /// The realtime scheduling of `role` under `[realtime]`.
    ///
    /// On a CPU they share, the controller's loop runs one SCHED_FIFO
    /// priority above the HAL's: the HAL's ring then hands it the CPU at
    /// once, and a HAL whose timer fires late finds the answer in instead of
    /// publishing over a sample the woken controller never read. The
    /// controller sleeps on the doorbell between samples, so it never keeps
    /// the HAL off the CPU for longer than one answer.
    pub fn realtime(rt: &crate::config::Realtime, layout: &RoleCpus, role: Role) -> Sched {
        let looped = role != Role::Helper;
        let above_hal =
            role == Role::ControllerLoop && rt.placement == crate::config::Placement::Shared;
        let fifo_priority = match role {
            Role::Helper => 0,
            _ if above_hal => answering_priority(rt.fifo_priority),
            _ => rt.fifo_priority,
        };
        Sched {
            cpus: layout.cpus(role),
            nice: if looped { rt.loop_nice } else { rt.helper_nice },
            fifo_priority,
            slice_ns: if looped { rt.slice_ns } else { 0 },
        }
    }

    /// Lockstep: every CPU, nice 0, SCHED_OTHER (its loops wait on each
    /// other and must not starve anything).
    pub fn lockstep(layout: &RoleCpus) -> Sched {
        Sched {
            cpus: layout.all,
            nice: 0,
            fifo_priority: 0,
            slice_ns: 0,
        }
    }

    /// A lockstep loop: nice 0, SCHED_OTHER, and where the process may use
    /// two CPUs or more, on one CPU apart from its peer's: the HAL stays on
    /// the CPU it runs on (`here`), the controller takes every other one
    /// (`peer`: the HAL's). Left to the kernel, a busy program beside the
    /// cell ends with a CPU to itself and both loops on the other: their
    /// yields to each other halve each one's load, which the balancer reads
    /// as balanced, and the loops take turns instead of running together
    /// (docs/performance.md: lockstep beside busy processes). Cells started
    /// side by side stay where the kernel spread them.
    pub fn lockstep_loop(layout: &RoleCpus, here: Option<usize>, peer: Option<usize>) -> Sched {
        let all = layout.all;
        let cpus = match (here, peer) {
            (Some(c), _) if all.contains(c) && all.cpus().nth(1).is_some() => CpuSet::one(c),
            (None, Some(p)) if all.contains(p) && !all.without(p).is_empty() => all.without(p),
            _ => all,
        };
        Sched {
            cpus,
            ..Sched::lockstep(layout)
        }
    }

    /// Whether a process other than `ours` has a SCHED_FIFO or SCHED_RR
    /// thread (kernel threads aside): a realtime cell on this machine. Its
    /// loops may hold a CPU all but whole, and a lockstep loop pinned there
    /// would crawl; the kernel moves an unpinned one away. Reads /proc.
    pub fn foreign_realtime_threads(ours: &[u32]) -> bool {
        let Ok(procs) = std::fs::read_dir("/proc") else {
            return false;
        };
        let pids = procs
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .filter(|p| !ours.contains(p));
        for pid in pids {
            let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
                continue;
            };
            for t in tasks.flatten() {
                let Ok(stat) = std::fs::read_to_string(t.path().join("stat")) else {
                    continue;
                };
                if is_user_realtime(&stat) {
                    return true;
                }
            }
        }
        false
    }

    /// The CPU the calling thread runs on now.
    pub fn current_cpu() -> Option<usize> {
        // SAFETY: sched_getcpu has no preconditions.
        usize::try_from(unsafe { libc::sched_getcpu() }).ok()
    }

    /// Applies this to the calling thread. Allocation-free; refusals are
    /// reported in the result, never fatal.
    pub fn apply(&self) -> Applied {
        let single = self.cpus.cpus().nth(1).is_none();
        let cpu = match self.cpus.pin_this_thread() {
            Ok(()) if single => self.cpus.first().map_or(-1, |c| c as i32),
            Ok(()) => -1,
            Err(e) => -1000 - e,
        };
        let nice = match set_nice(self.nice) {
            Ok(()) => self.nice,
            Err(e) => 1000 + e,
        };
        let fifo = if self.fifo_priority > 0 {
            try_fifo(self.fifo_priority)
        } else {
            set_other()
        };
        // A thread that did not get SCHED_FIFO still asks for the short
        // slice: that needs no privilege.
        let slice_us = if fifo > 0 {
            0
        } else {
            let granted = if nice < 1000 { nice } else { current_nice() };
            set_slice(granted, self.slice_ns)
        };
        Applied {
            cpu,
            nice,
            fifo,
            slice_us,
        }
    }
}

/// A thread's `/proc/.../stat` line says SCHED_FIFO or SCHED_RR, and not a
/// kernel thread (`PF_KTHREAD`).
fn is_user_realtime(stat: &str) -> bool {
    const PF_KTHREAD: u64 = 0x0020_0000;
    // Fields after the command, which may hold spaces: state is field 3.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return false;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let field = |n: usize| f.get(n - 3).and_then(|v| v.parse::<u64>().ok());
    let kernel = field(9).is_some_and(|flags| flags & PF_KTHREAD != 0);
    !kernel && matches!(field(41), Some(1 | 2))
}

/// The scheduling of a helper thread that follows the cell's clock: off the
/// loops' CPUs at `helper_nice` in realtime, anywhere at nice 0 in lockstep.
#[derive(Debug, Clone, Copy)]
///
/// It also sets the process's session group for the clock
/// (`crate::group::follow`): one follower per process does.
pub struct Follower {
    realtime: Sched,
    lockstep: Sched,
    session_nice: i32,
    clock: Option<u32>,
}

impl Follower {
    pub fn new(rt: &crate::config::Realtime, layout: &RoleCpus) -> Follower {
        Follower {
            realtime: Sched::realtime(rt, layout, Role::Helper),
            lockstep: Sched::lockstep(layout),
            session_nice: rt.session_nice,
            clock: None,
        }
    }

    /// Applies the scheduling for `clock` (`channels::clock::*`) to the
    /// calling thread when it differs from the last one applied.
    pub fn follow(&mut self, clock: u32) -> Option<Applied> {
        if self.clock == Some(clock) {
            return None;
        }
        self.clock = Some(clock);
        let realtime = clock == crate::wire::ClockMode::Realtime.code();
        crate::group::follow(realtime, self.session_nice);
        Some(if realtime {
            self.realtime.apply()
        } else {
            self.lockstep.apply()
        })
    }
}

impl Default for Applied {
    /// Nothing applied: not pinned, nice 0, SCHED_OTHER.
    fn default() -> Self {
        Applied {
            cpu: -1,
            nice: 0,
            fifo: 0,
            slice_us: 0,
        }
    }
}

impl Applied {
    pub fn text(&self) -> String {
        let cpu = match self.cpu {
            -1 => "not pinned to one CPU".to_string(),
            c if c >= 0 => format!("CPU {c}"),
            e => format!(
                "CPU pinning refused ({})",
                std::io::Error::from_raw_os_error(-e - 1000)
            ),
        };
        let nice = if self.nice >= 1000 {
            format!(
                "nice refused ({})",
                std::io::Error::from_raw_os_error(self.nice - 1000)
            )
        } else {
            format!("nice {}", self.nice)
        };
        let slice = match self.slice_us {
            0 => String::new(),
            us if us > 0 => format!(", slice {us} us"),
            e => format!(
                ", short slice refused ({})",
                std::io::Error::from_raw_os_error(-e)
            ),
        };
        format!("{cpu}, {nice}, {}{slice}", sched_text(self.fifo))
    }

    /// The loops asked for SCHED_FIFO and did not get it.
    pub fn fifo_refused(&self) -> bool {
        self.fifo < 0
    }
}

fn errno() -> i32 {
    std::io::Error::last_os_error()
        .raw_os_error()
        .unwrap_or(1)
        .max(1)
}

/// Sets the calling thread's nice value (Linux: per thread).
pub fn set_nice(nice: i32) -> Result<(), i32> {
    // SAFETY: plain syscalls; gettid has no preconditions.
    let tid = unsafe { libc::syscall(libc::SYS_gettid) } as libc::id_t;
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) } == 0 {
        Ok(())
    } else {
        Err(errno())
    }
}

/// Puts the calling process's I/O at the lowest best-effort priority (the
/// logger: its writes give way to everyone else's, but are never starved as
/// in the idle class, which would make a recording fall behind and drop).
/// The errno on refusal.
pub fn io_low() -> Result<(), i32> {
    const IOPRIO_WHO_PROCESS: libc::c_long = 1;
    const IOPRIO_CLASS_BE: libc::c_long = 2;
    const IOPRIO_CLASS_SHIFT: libc::c_long = 13;
    const LOWEST: libc::c_long = 7;
    // SAFETY: ioprio_set on this process with a valid priority value.
    let r = unsafe {
        libc::syscall(
            libc::SYS_ioprio_set,
            IOPRIO_WHO_PROCESS,
            0 as libc::c_long,
            (IOPRIO_CLASS_BE << IOPRIO_CLASS_SHIFT) | LOWEST,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(errno())
    }
}

/// The calling thread's nice value.
fn current_nice() -> i32 {
    // SAFETY: plain syscalls; gettid has no preconditions.
    let tid = unsafe { libc::syscall(libc::SYS_gettid) } as libc::id_t;
    unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) }
}

/// `struct sched_attr` of sched_setattr(2), its first version.
#[repr(C)]
struct SchedAttr {
    size: u32,
    policy: u32,
    flags: u64,
    nice: i32,
    priority: u32,
    runtime: u64,
    deadline: u64,
    period: u64,
}

/// Asks for an EEVDF slice of `slice_ns` under SCHED_OTHER at `nice`
/// (sched_setattr's `sched_runtime`, Linux 6.12 and later, clamped by the
/// kernel to 0.1 to 100 ms). No privilege is needed. Returns the slice in
/// us, 0 when none was asked for, or minus the errno (an older kernel
/// takes the call but ignores the runtime: that shows only in the timing).
/// Allocation-free.
pub fn set_slice(nice: i32, slice_ns: u64) -> i32 {
    if slice_ns == 0 {
        return 0;
    }
    let attr = SchedAttr {
        size: std::mem::size_of::<SchedAttr>() as u32,
        policy: libc::SCHED_OTHER as u32,
        flags: 0,
        nice,
        priority: 0,
        runtime: slice_ns,
        deadline: 0,
        period: 0,
    };
    // SAFETY: sched_setattr on the calling thread (pid 0) with a valid,
    // correctly sized attribute block.
    let r = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, &attr as *const SchedAttr, 0) };
    if r == 0 {
        (slice_ns / 1000).min(i32::MAX as u64) as i32
    } else {
        -errno()
    }
}

/// Back to SCHED_OTHER; returns 0, or minus the errno.
fn set_other() -> i32 {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain syscall on the calling thread with a valid parameter.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &p) } == 0 {
        0
    } else {
        -errno()
    }
}

/// Puts the calling thread under SCHED_FIFO; returns the scheduling code
/// `sched_text` reads: the priority when SCHED_FIFO was granted, minus the
/// errno when it was refused. Allocation-free.
pub fn try_fifo(priority: i32) -> i32 {
    let p = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: plain syscall on the calling thread with a valid parameter.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
        priority
    } else {
        -errno()
    }
}

/// A scheduling code in words: 0 SCHED_OTHER, the priority under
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

/// Total and last-second windows of a loop, and when its last cycle started.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopTimer {
    pub total: LoopWindow,
    pub current: LoopWindow,
    pub last_s: LoopWindow,
    window_start_ns: u64,
    last_start_ns: Option<u64>,
}

impl LoopTimer {
    /// One cycle that ran from `start_ns` to `end_ns`, `lateness_ns` behind
    /// its due time; its period is the time since the previous cycle's
    /// start (none for the first). Returns that period [ns].
    #[inline]
    pub fn cycle(&mut self, start_ns: u64, end_ns: u64, lateness_ns: u64) -> u64 {
        let period = self
            .last_start_ns
            .map_or(0, |last| start_ns.saturating_sub(last));
        self.last_start_ns = Some(start_ns);
        self.add(
            end_ns,
            period as f64,
            end_ns.saturating_sub(start_ns) as f64,
            lateness_ns as f64,
        );
        period
    }

    /// Forgets the last start: the next cycle has no period (a loop that
    /// was not running in between, e.g. after a clock change).
    pub fn restart(&mut self) {
        self.last_start_ns = None;
    }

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
    fn realtime_threads_are_told_from_kernel_threads_and_ordinary_ones() {
        // pid (comm) state ppid ... flags(9) ... policy(41): fields 3 to 41.
        let stat = |comm: &str, flags: u64, policy: u32| {
            let mut f: Vec<String> = (3..=41).map(|_| "0".to_string()).collect();
            f[9 - 3] = flags.to_string();
            f[41 - 3] = policy.to_string();
            format!("42 ({comm}) {}", f.join(" "))
        };
        assert!(is_user_realtime(&stat("cell-hal", 0x40_0040, 1)));
        assert!(is_user_realtime(&stat("a (b) c", 0, 2)));
        assert!(!is_user_realtime(&stat("migration/0", 0x20_8040, 1)));
        assert!(!is_user_realtime(&stat("bash", 0x40_0000, 0)));
        assert!(!is_user_realtime("42 (short"));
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
