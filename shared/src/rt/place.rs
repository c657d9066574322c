//! Where and how a thread runs: the CPUs of each role, scheduling class,
//! priority, nice and slice, each refusal reported rather than failed.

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
    let Some(f) = crate::process::stat_fields(stat) else {
        return false;
    };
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
