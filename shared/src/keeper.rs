//! Where a killed loop process's memory is torn down.
//!
//! The kernel unmaps a process's address space in whichever of its tasks
//! lets go of it last. For a loop process that is often its loop thread,
//! still at SCHED_FIFO on the CPU the loops share: the teardown then holds
//! that CPU above the other loop for as long as it takes. On these VMs
//! unmapping costs about 0.5 us a resident page, so a controller's 20 MB
//! held the HAL off its CPU for 5 to 12 ms after a SIGKILL, which a HAL
//! that cannot run does not count as the controller's silence: the drives
//! went off up to 17 ms after the kill, against a 5 ms watchdog.
//!
//! `spawn` starts a small process that shares the address space (CLONE_VM)
//! and nothing else of note: it closes its copy of the descriptors, blocks
//! every signal it may, runs at SCHED_OTHER on the helpers' CPUs and
//! sleeps. The kernel kills it when the thread that started it exits
//! (PR_SET_PDEATHSIG), which is after that thread has let go of the memory,
//! so the teardown runs in the keeper, at the helpers' priority and place.
//! It leads a process group of its own, so a SIGKILL to the cell
//! process's group does not end both at once.

use crate::rt::CpuSet;

const STACK_BYTES: usize = 64 * 1024;

/// What the keeper needs, on the heap for as long as the process lives.
struct Args {
    parent: libc::pid_t,
    cpus: CpuSet,
}

/// Starts the keeper; its pid, or why not. Call once, from the thread that
/// lives as long as the process (the main thread), before it takes a
/// real-time policy.
pub fn spawn(cpus: CpuSet) -> Result<u32, String> {
    // The keeper reads its arguments and runs on its stack for the
    // process's whole life: both are leaked on purpose.
    let args = Box::leak(Box::new(Args {
        parent: std::process::id() as libc::pid_t,
        cpus,
    }));
    // SAFETY: an anonymous private mapping; checked for failure below.
    let stack = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            STACK_BYTES,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_STACK,
            -1,
            0,
        )
    };
    if stack == libc::MAP_FAILED {
        return Err(format!(
            "no stack for the teardown keeper: {}",
            std::io::Error::last_os_error()
        ));
    }
    // SAFETY: the stack grows down from the end of a mapping of
    // STACK_BYTES; `keep` only makes plain system calls and never returns
    // into Rust code of the parent; `args` lives for the process.
    let pid = unsafe {
        libc::clone(
            keep,
            (stack as *mut u8).add(STACK_BYTES) as *mut libc::c_void,
            libc::CLONE_VM | libc::SIGCHLD,
            args as *mut Args as *mut libc::c_void,
        )
    };
    if pid < 0 {
        return Err(format!(
            "no teardown keeper: clone refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    Ok(pid as u32)
}

/// The keeper's whole life. It shares the parent's memory and, without
/// CLONE_SETTLS, its thread-local storage: it touches neither the
/// allocator nor anything thread-local, only the stack and system calls.
extern "C" fn keep(arg: *mut libc::c_void) -> libc::c_int {
    // SAFETY: `arg` is the leaked `Args` of `spawn`; plain system calls.
    unsafe {
        let args = &*(arg as *const Args);
        // A signal handler of the parent (copied, not shared) would write
        // the parent's memory: none may run here. SIGKILL still ends it.
        let mut all: libc::sigset_t = std::mem::zeroed();
        libc::sigfillset(&mut all);
        libc::pthread_sigmask(libc::SIG_SETMASK, &all, std::ptr::null_mut());
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL, 0, 0, 0);
        // The parent died before the line above: nothing would kill us.
        if libc::getppid() != args.parent {
            libc::_exit(0);
        }
        libc::prctl(libc::PR_SET_NAME, c"cell-teardown".as_ptr(), 0, 0, 0);
        // A group of its own: a SIGKILL to the parent's group would
        // otherwise end it at the same moment as the loop thread.
        libc::setpgid(0, 0);
        // Its copy of the descriptors would keep the parent's files, pipes
        // and locks open after the parent's death.
        if libc::syscall(libc::SYS_close_range, 0u32, u32::MAX, 0u32) != 0 {
            for fd in 0..4096 {
                libc::close(fd);
            }
        }
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
        let _ = args.cpus.pin_this_thread();
        loop {
            libc::pause();
        }
    }
}
