//! The real-time loop: one cycle per HAL sample. It receives the sample,
//! answers it (`Cycle::update`), and only then takes in requests and the
//! reference, accounts the tick and pushes the status, so the HAL never
//! waits on anything but the answer. No sample: in lockstep spin, yield,
//! then sleep on the doorbell; in realtime sleep until the HAL rings (loops
//! on one CPU) or hand the CPU over. The clock of the HAL's samples decides
//! the thread's placement and scheduling (`Loop::follow_clock`).

use crate::{publish, roles, Ports};
use anyhow::Result;
use cell_controller::cycle::{Cycle, Tick, Update};
use cell_shared::alloc::HotCount;
use cell_shared::channels::{
    self, cmd_flags, tm_flags, ClockMode, ControllerRequestKind, ControllerRole, ControllerStatus,
    CurrentCommand, HalFeedback, Law, LoopState,
};
use cell_shared::config::{CellConfig, LockstepWait, Placement};
use cell_shared::doorbell::{Doorbell, Patience, Side, Step};
use cell_shared::ipc;
use cell_shared::rt::{self, LoopTimer, Role, RoleCpus, Sched, Shutdown};
use cell_shared::status::Outbox;
use std::sync::atomic::Ordering;

/// Lockstep: how long the loop waits for room in a full telemetry ring [ns].
const TELEMETRY_WAIT_NS: u64 = 1_000_000_000;
/// Idle polling looks at the clock and the status every this many polls.
const CHECK_EVERY: u32 = 16;
/// Between two looks at the HAL's silence the loop sleeps 1 ms at most: a
/// longer gap is a stall of this loop's own [ns].
const OWN_STALL_NS: u64 = 2_000_000;

/// Requests carried out, acknowledged in the status.
#[derive(Default)]
struct Acks {
    seq: u64,
    ok: u32,
    /// Taken in after an answer, acknowledged after the next cycle.
    pending: Option<(u64, u32)>,
}

/// Allocations on the loop thread, counted apart for iceoryx2's calls.
#[derive(Default)]
struct Allocs {
    /// Everything since the hot path started.
    hot: HotCount,
    /// Inside iceoryx2's calls.
    transport: u64,
    /// A candidate's one taking-up of the live state.
    set_up: u64,
}

impl Allocs {
    /// Runs an iceoryx2 call and counts what it allocated from the heap.
    /// iceoryx2 0.10 allocates one `Arc` per loaned sample
    /// (eclipse-iceoryx/iceoryx2#101), which the loop's pool serves, and some
    /// memory when it sets up a connection; counted apart, the status can
    /// hold the loop's own code to zero allocations.
    #[inline(always)]
    fn transport<R>(&mut self, f: impl FnOnce() -> R) -> R {
        let before = cell_shared::alloc::thread_allocations();
        let r = f();
        self.transport += cell_shared::alloc::thread_allocations() - before;
        r
    }

    fn own(&self) -> u64 {
        self.hot.now().0 - self.set_up - self.transport
    }

    fn pooled(&self) -> u64 {
        self.hot.now().1
    }
}

/// How long the loop has waited for a sample.
struct Idle {
    spins: u32,
    last_sample_ns: u64,
    /// When the HAL's silence was last looked at: a longer gap than
    /// `OWN_STALL_NS` since then means this loop was itself paused.
    last_check_ns: u64,
    /// Lockstep: when the wait began, to spin only while the HAL is likely running.
    patience: Patience,
}

impl Idle {
    fn new() -> Idle {
        let now = rt::now_ns();
        Idle {
            spins: 0,
            last_sample_ns: now,
            last_check_ns: now,
            patience: Patience::new(now),
        }
    }

    /// A tick received at `start_ns` was answered at `end_ns`; an idle
    /// lockstep HAL answers slowly on purpose: sleep, not spin.
    #[inline]
    fn answered(&mut self, start_ns: u64, end_ns: u64, resting: bool) {
        self.spins = 0;
        self.last_sample_ns = start_ns;
        if resting {
            self.patience.begin_resting(end_ns);
        } else {
            self.patience.begin(end_ns);
        }
    }
}

pub(crate) struct Loop<'a> {
    cfg: &'a CellConfig,
    ports: &'a Ports,
    telemetry: publish::Telemetry,
    status: Outbox<ControllerStatus>,
    timer: LoopTimer,
    state: LoopState,
    /// The clock of the newest sample; `None` before the first.
    clock: Option<ClockMode>,
    acks: Acks,
    allocs: Allocs,
    lockstep_waits: u64,
    pid: u32,
    layout: RoleCpus,
    /// The clock the loop thread's scheduling was set up for (and whether
    /// as a candidate), and what that achieved.
    sched: Option<((ClockMode, bool), rt::Applied)>,
    /// Ticks whose samples this loop never acted on.
    skipped_ticks: u64,
    /// Lockstep: the telemetry thread did not make room within
    /// `TELEMETRY_WAIT_NS`; samples are dropped (counted) until it does.
    telemetry_stalled: bool,
    /// Lockstep: the HAL's doorbell, to sleep on instead of spinning when
    /// the HAL is descheduled.
    bell: Option<Doorbell>,
    bell_tried: bool,
    /// Live, shadow, candidate or refused, from the HAL's samples.
    roles: roles::Roles,
}

/// When a tick's cycle ran, under which clock [ns, CLOCK_MONOTONIC].
struct Timing {
    clock: ClockMode,
    /// The sample taken in.
    start: u64,
    /// Its command sent.
    end: u64,
}

impl<'a> Loop<'a> {
    pub(crate) fn new(
        cfg: &'a CellConfig,
        ports: &'a Ports,
        telemetry: publish::Telemetry,
        status: Outbox<ControllerStatus>,
        layout: RoleCpus,
        roles: roles::Roles,
    ) -> Self {
        Loop {
            cfg,
            ports,
            telemetry,
            status,
            timer: LoopTimer::default(),
            state: LoopState::WaitingForHal,
            clock: None,
            acks: Acks {
                ok: 1,
                ..Acks::default()
            },
            allocs: Allocs::default(),
            lockstep_waits: 0,
            pid: std::process::id(),
            layout,
            sched: None,
            skipped_ticks: 0,
            telemetry_stalled: false,
            bell: None,
            bell_tried: false,
            roles,
        }
    }

    pub(crate) fn run(&mut self, cycle: &mut Cycle, stop: &Shutdown) -> Result<()> {
        let mut idle = Idle::new();
        if !cell_shared::alloc::reserve_pool() {
            tracing::warn!(
                "no allocation pool for the loop thread: iceoryx2's loans come from the heap"
            );
        }
        self.allocs.hot.enter();
        // --- hot path start: one iteration per HAL sample; no allocation, lock, log or blocking call ---
        while !stop.requested() {
            // Decided before looking: a ring after this wakes a sleep in `idle`.
            let step = self.plan_wait(&mut idle);
            let Some((fb, clock)) = self.receive() else {
                self.idle(cycle, &mut idle, step);
                if self.state == LoopState::HalLost && self.roles.ends_with_the_hal() {
                    tracing::info!("the HAL stopped sending samples: this candidate ends with it");
                    break;
                }
                continue;
            };
            let start = rt::now_ns();
            self.take_in(clock, fb.shadow_pid != 0);
            match self.take_role(&fb, cycle, stop) {
                roles::Act::Answer => {}
                roles::Act::Wait => {
                    // The HAL is there, only not this process's to answer yet.
                    idle.last_sample_ns = start;
                    // Requests before the take-up are the live state's past.
                    let ports = self.ports;
                    while let Ok(Some(_)) = self.allocs.transport(|| ports.requests.receive()) {}
                    self.push_status(cycle, false);
                    continue;
                }
                roles::Act::Quit(e) => return Err(e),
            }
            // Only iceoryx2's receive allocates in there.
            self.allocs
                .transport(|| self.roles.take_applied(&fb, cycle, stop));
            if clock == ClockMode::Lockstep {
                self.wait_for_reference(cycle, stop);
            }
            // Compute time is receive to answer sent: what the HAL waits for.
            let (mut end, mut resting) = (start, false);
            let update = cycle.update(&fb, |c| {
                self.send(*c);
                end = rt::now_ns();
                resting = c.flags & cmd_flags::IDLE != 0;
            });
            let Update::Tick(tick) = update else {
                // A copy answered again, or a sample from before a reset.
                continue;
            };
            idle.answered(start, end, resting);
            // Requests and the reference for the next ticks are taken in
            // while the HAL steps its plant, not between its sample and this
            // answer: a switch or an abort acts from the next cycle on.
            self.acknowledge();
            self.handle_requests(cycle);
            self.fill_references(cycle);
            self.account(&fb, tick, Timing { clock, start, end }, stop);
            self.push_status_at(cycle, end, false);
        }
        // --- hot path end ---
        Ok(())
    }

    /// How the loop waits if no sample is in.
    #[inline]
    fn plan_wait(&self, idle: &mut Idle) -> Step {
        match self.clock {
            Some(ClockMode::Lockstep) => idle.patience.plan(self.lockstep_bell(), Side::Hal),
            // Asleep on the HAL's CPU until it rings, also after the HAL
            // went silent: above the HAL's priority, a spin there would
            // keep it off.
            Some(ClockMode::Realtime) => self
                .realtime_bell()
                .map_or(Step::Backoff, |b| Step::Sleep(b.rings(Side::Hal))),
            _ => Step::Backoff,
        }
    }

    /// Whether this process answers `fb` (the live controller, a shadow, a
    /// candidate taking up), with the allocations it cost counted.
    #[inline]
    fn take_role(&mut self, fb: &HalFeedback, cycle: &mut Cycle, stop: &Shutdown) -> roles::Act {
        let ports = self.ports;
        let allocated = cell_shared::alloc::thread_allocations();
        let act = self.roles.take(
            fb,
            cycle,
            &mut self.telemetry,
            self.pid,
            &ports.reference,
            stop,
        );
        let allocated = cell_shared::alloc::thread_allocations() - allocated;
        if self.roles.just_took_up() {
            // Set-up, once: the state taken up and the ring rebuilt.
            self.allocs.set_up += allocated;
        } else {
            // Only iceoryx2's receives allocate in there (the history a
            // candidate keeps).
            self.allocs.transport += allocated;
        }
        act
    }

    /// The next sample to act on, with its clock. In lockstep the HAL runs at
    /// most one sample ahead of the answers: the oldest now, the next one (or
    /// a republish, answered as a duplicate) in turn. In realtime the newest
    /// wins. A sample with an unknown clock is no HAL's: skipped.
    #[inline]
    fn receive(&mut self) -> Option<(HalFeedback, ClockMode)> {
        let ports = self.ports;
        let oldest_first = self.clock == Some(ClockMode::Lockstep);
        let mut newest = None;
        while let Ok(Some(s)) = self.allocs.transport(|| ports.feedback.receive()) {
            newest = Some(*s);
            if oldest_first {
                break;
            }
        }
        let fb = newest?;
        ClockMode::try_from(fb.clock).ok().map(|c| (fb, c))
    }

    /// No sample: realtime and running, sleep until the HAL rings (loops on
    /// one CPU) or hand the CPU over; lockstep, spin, yield, then sleep on
    /// the doorbell; otherwise back off. The HAL's silence and the status
    /// are looked at after a sleep and every `CHECK_EVERY` polls.
    #[inline]
    fn idle(&mut self, cycle: &Cycle, idle: &mut Idle, step: Step) {
        idle.spins = idle.spins.wrapping_add(1);
        let slept = match (self.clock, step) {
            (Some(ClockMode::Realtime), Step::Sleep(_) | Step::Rest(_))
            | (Some(ClockMode::Lockstep), _) => {
                step.take(self.bell.as_ref(), Side::Hal, idle.spins)
            }
            (Some(ClockMode::Realtime), _) if self.state == LoopState::Running => {
                rt::relax();
                false
            }
            _ => {
                rt::backoff(idle.spins);
                false
            }
        };
        if !slept && !idle.spins.is_multiple_of(CHECK_EVERY) {
            return;
        }
        // In lockstep a busy machine may stall the HAL for a while: only its
        // own lockstep timeout says it is gone.
        let hal_timeout_ns = match self.clock {
            Some(ClockMode::Lockstep) => self.cfg.drive.lockstep_timeout_ms * 1_000_000,
            _ => self.cfg.controller.hal_timeout_ms * 1_000_000,
        };
        let now = rt::now_ns();
        let gap = now.saturating_sub(idle.last_check_ns);
        idle.last_check_ns = now;
        if gap > OWN_STALL_NS {
            // This loop did not run either (the hypervisor paused the CPU
            // both loops share): its own stall is not the HAL's silence.
            idle.last_sample_ns = idle.last_sample_ns.saturating_add(gap).min(now);
        }
        if self.state == LoopState::Running && now - idle.last_sample_ns > hal_timeout_ns {
            // Stop commanding: with no HAL there is nothing to command.
            self.state = LoopState::HalLost;
        }
        self.push_status(cycle, false);
    }

    /// Sends a command and rings the doorbell: for a lockstep HAL asleep on
    /// it, and as the loop's pulse in either clock.
    #[inline]
    fn send(&mut self, mut command: CurrentCommand) {
        let ports = self.ports;
        command.pid = self.pid;
        self.allocs.transport(|| ipc::send(&ports.command, command));
        if let Some(b) = &self.bell {
            b.ring(Side::Controller);
        }
    }

    /// The doorbell to sleep on in lockstep, under `lockstep_wait = "doorbell"`.
    #[inline]
    fn lockstep_bell(&self) -> Option<&Doorbell> {
        self.bell
            .as_ref()
            .filter(|_| self.cfg.cell.lockstep_wait == LockstepWait::Doorbell)
    }

    /// The doorbell to sleep on between realtime samples: only with the
    /// loops on one CPU, where the HAL's ring makes this loop runnable on
    /// the CPU the HAL is about to leave. A wake-up across CPUs costs tens of
    /// microseconds here: a loop on a CPU of its own spins instead.
    #[inline]
    fn realtime_bell(&self) -> Option<&Doorbell> {
        self.bell
            .as_ref()
            .filter(|_| self.cfg.realtime.placement == Placement::Shared)
    }

    /// A sample came: the loop runs, under the sample's clock (`shadowed`:
    /// the sample names a shadow).
    #[inline]
    fn take_in(&mut self, clock: ClockMode, shadowed: bool) {
        self.state = LoopState::Running;
        if !self.bell_tried {
            // Once: the HAL made its doorbell before its first sample. The
            // file and the mapping are set-up of the transport, counted so.
            // Opened before the scheduling is chosen, which depends on it.
            self.bell_tried = true;
            self.bell = self
                .allocs
                .transport(|| ipc::domain().ok().and_then(|d| Doorbell::open(&d).ok()));
        }
        self.follow_clock(clock, shadowed);
        self.clock = Some(clock);
    }

    /// Lockstep has no deadline: inside a job, wait for the stream rather
    /// than turning a slow supervisor into a nondeterministic underrun, or a
    /// contour error measured against less of the path; after
    /// `lockstep_reference_wait_ms` the stream is taken as gone.
    #[inline]
    fn wait_for_reference(&mut self, cycle: &mut Cycle, stop: &Shutdown) {
        if !cycle.starved() {
            return;
        }
        // Blocks that came in since the last answer first.
        self.fill_references(cycle);
        if !cycle.starved() {
            return;
        }
        self.lockstep_waits += 1;
        let wait_ns = self.cfg.controller.lockstep_reference_wait_ms * 1_000_000;
        let t0 = rt::now_ns();
        let mut n = 0;
        while cycle.starved() && rt::now_ns() - t0 < wait_ns && !stop.requested() {
            n += 1;
            rt::backoff(n);
            self.fill_references(cycle);
        }
        if cycle.starved() {
            // Waited the full time: the stream is gone, hold for good.
            cycle.abandon();
        }
    }

    /// The tick's timing, counters and telemetry.
    #[inline]
    fn account(&mut self, fb: &HalFeedback, tick: Tick, t: Timing, stop: &Shutdown) {
        let Timing { clock, start, end } = t;
        let Tick {
            mut telemetry,
            underrun,
            skipped,
            ..
        } = tick;
        self.skipped_ticks += skipped;
        let lateness = start.saturating_sub(fb.wall_ns);
        let period = self.timer.cycle(start, end, lateness);
        let compute = end - start;
        // Lockstep has no deadline, so nothing can overrun it; compute time is still reported.
        if clock == ClockMode::Realtime && (compute > self.cfg.controller.overrun_ns || skipped > 0)
        {
            self.timer.overrun();
            telemetry.flags |= channels::tm_flags::OVERRUN;
        }
        if underrun {
            self.timer.underrun();
        }
        let to_u32 = |x: u64| x.min(u32::MAX as u64) as u32;
        telemetry.period_ns = to_u32(period);
        telemetry.compute_ns = to_u32(compute);
        telemetry.lateness_ns = to_u32(lateness);
        telemetry.hal_miss_run = fb.miss_run;
        telemetry.hal_missed_commands = fb.missed_commands;
        telemetry.hal_late_ticks = fb.late_ticks;
        telemetry.hal_slipped_ticks = fb.slipped_ticks;
        telemetry.skipped_ticks = self.skipped_ticks;
        match self.roles.role() {
            ControllerRole::Shadow => telemetry.flags |= tm_flags::SHADOW,
            // Refused beside a live controller: its ticks are nobody's.
            ControllerRole::Unowned if fb.live_pid != 0 => return,
            _ => {}
        }
        if clock == ClockMode::Lockstep {
            self.wait_for_telemetry_room(stop);
        }
        if self.telemetry.samples.push(telemetry).is_err() {
            self.telemetry.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Sets the loop thread up for `clock` when it changed: in realtime on
    /// the loop CPU at `loop_nice` (SCHED_FIFO if configured), in lockstep
    /// at nice 0 on a CPU apart from the HAL's (`Sched::lockstep_loop`).
    /// Allocation-free; the telemetry thread logs the outcome.
    #[inline]
    fn follow_clock(&mut self, clock: ClockMode, shadowed: bool) {
        // A candidate takes up the live state (megabytes copied) off the
        // loops' CPU, at nice 0: only a shadow shares their CPU and priority
        // in realtime. In lockstep, live and shadow beside each other are
        // three loops on the HAL's ticks: both controllers placed by the
        // kernel ran jobs 2.5 times as fast as the live one pinned.
        let role = self.roles.role();
        let candidate = role == ControllerRole::Candidate;
        let free = candidate || (clock == ClockMode::Lockstep && shadowed);
        if self.sched.is_some_and(|(c, _)| c == (clock, free)) {
            return;
        }
        let sched = match clock {
            ClockMode::Realtime if candidate => Sched::lockstep(&self.layout),
            ClockMode::Realtime => {
                let s = Sched::realtime(&self.cfg.realtime, &self.layout, Role::ControllerLoop);
                // Without the doorbell this loop yields between samples
                // instead of sleeping: above the HAL's priority a yield would
                // not hand the HAL its CPU.
                match self.realtime_bell() {
                    Some(_) => s,
                    None => Sched {
                        fifo_priority: self.cfg.realtime.fifo_priority,
                        ..s
                    },
                }
            }
            ClockMode::Lockstep if free => Sched::lockstep(&self.layout),
            ClockMode::Lockstep => {
                let hal = self.bell.as_ref().and_then(|b| b.pinned(Side::Hal));
                Sched::lockstep_loop(&self.layout, None, hal)
            }
        };
        self.sched = Some(((clock, free), sched.apply()));
    }

    /// Lockstep has no deadline: a full telemetry ring waits for the telemetry
    /// thread (it may be short of a core while both loops spin) rather than
    /// losing a sample, the command for this tick already sent. A thread that
    /// makes no room within `TELEMETRY_WAIT_NS` is given up on until it does.
    #[inline]
    fn wait_for_telemetry_room(&mut self, stop: &Shutdown) {
        let ring = &self.telemetry.samples;
        if !ring.is_full() {
            self.telemetry_stalled = false;
            return;
        }
        if self.telemetry_stalled {
            return;
        }
        let t0 = rt::now_ns();
        let mut n = 0;
        while ring.is_full() && !stop.requested() {
            if rt::now_ns() - t0 > TELEMETRY_WAIT_NS {
                self.telemetry_stalled = true;
                return;
            }
            n += 1;
            rt::backoff(n);
        }
    }

    /// Requests take effect here, at a cycle boundary, after the answer: from
    /// the next cycle on. One of an unknown kind, or a switch to an unknown
    /// law, is refused in its acknowledgement.
    #[inline]
    fn handle_requests(&mut self, cycle: &mut Cycle) {
        let ports = self.ports;
        while let Ok(Some(r)) = self.allocs.transport(|| ports.requests.receive()) {
            let ok = match ControllerRequestKind::try_from(r.kind) {
                // A shadow keeps the law it is tried with.
                Ok(ControllerRequestKind::Switch)
                    if matches!(
                        self.roles.role(),
                        ControllerRole::Shadow | ControllerRole::Candidate
                    ) =>
                {
                    continue
                }
                Ok(ControllerRequestKind::Switch) => match Law::try_from(r.law) {
                    Ok(law) => {
                        cycle.switch(law);
                        true
                    }
                    Err(_) => false,
                },
                Ok(ControllerRequestKind::Abort) => {
                    cycle.abort();
                    true
                }
                Ok(ControllerRequestKind::Resync) => {
                    cycle.resync();
                    true
                }
                Err(_) => false,
            };
            self.acks.pending = Some((r.seq, u32::from(ok)));
        }
    }

    /// Acknowledges the requests taken in after the previous answer, now
    /// that a cycle has run under them (a switch's ack carries the tick it
    /// took effect at), without waiting for the status period.
    #[inline]
    fn acknowledge(&mut self) {
        if let Some((seq, ok)) = self.acks.pending.take() {
            self.acks.seq = seq;
            self.acks.ok = ok;
            self.status.hurry();
        }
    }

    /// Moves streamed blocks into the ring while it has room; the rest waits in
    /// the channel (the supervisor never sends more than the ring can take).
    #[inline]
    fn fill_references(&mut self, cycle: &mut Cycle) {
        let ports = self.ports;
        if !self.roles.take_backlog(cycle) {
            return;
        }
        while cycle.has_room_for_block() {
            match self.allocs.transport(|| ports.reference.receive()) {
                Ok(Some(b)) => {
                    let _ = cycle.take_block(&b);
                }
                _ => break,
            }
        }
    }

    #[inline]
    pub(crate) fn push_status(&mut self, cycle: &Cycle, force: bool) {
        self.push_status_at(cycle, rt::now_ns(), force);
    }

    /// `push_status` with the time the loop has just read: a clock read costs
    /// about 30 ns on these VMs, a few percent of a lockstep tick.
    fn push_status_at(&mut self, cycle: &Cycle, now: u64, force: bool) {
        if !force && !self.status.due(now) {
            return;
        }
        let stream = cycle.stream();
        let (tick, time_ns) = cycle.last_answered().unwrap_or((0, 0));
        let applied = self.sched.map(|(_, a)| a).unwrap_or_default();
        let s = ControllerStatus {
            tick,
            time_ns,
            wall_ns: now,
            pid: self.pid,
            law: cycle.law().code(),
            state: self.state.code(),
            clock: self.clock.map_or(u32::MAX, ClockMode::code),
            ack_seq: self.acks.seq,
            ack_ok: self.acks.ok,
            fifo: applied.fifo,
            slice_us: applied.slice_us,
            group_nice: cell_shared::group::code(),
            loop_cpu: applied.cpu,
            loop_nice: applied.nice,
            switch_tick: cycle.switch_tick(),
            job_id: cycle.job_id(),
            ref_consumed: stream.consumed,
            ref_buffered: stream.buffered,
            ref_rejected: stream.rejected,
            refused_job_id: stream.refused_job_id,
            refusal: stream.refusal,
            _pad_refusal: 0,
            given_up_job_id: stream.given_up_job_id,
            job_done: u32::from(stream.job_done),
            epoch: cycle_epoch(cycle),
            telemetry_lost: self.telemetry.lost.load(Ordering::Relaxed),
            lockstep_waits: self.lockstep_waits,
            loop_allocations: self.allocs.own(),
            transport_allocations: self.allocs.transport,
            pooled_allocations: self.allocs.pooled(),
            role: self.roles.role().code(),
            live_pid: self.roles.live_pid(),
            total: self.timer.total.to_payload(),
            last_s: self.timer.recent().to_payload(),
        };
        self.status.push(now, s);
    }
}

fn cycle_epoch(cycle: &Cycle) -> u32 {
    cycle.epoch().unwrap_or(0)
}
