//! cell-hal: the emulated drives, motors, encoders and robot, and the cell's clock.
//!
//! Story: parse args, load config, build the plant, open channels, start the
//! status thread, run the clock loop (realtime or lockstep) until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use cell_hal::hal::{Answer, Hal, CHECK_EVERY, REPUBLISH_AT_NS};
use cell_hal::pacer::{Pacer, TickStart};
use cell_hal::plant::Plant;
use cell_shared::alloc::HotCount;
use cell_shared::channels::CurrentCommand;
use cell_shared::channels::{self, HalFeedback, HalRequest, HalStatus, HandoverReason};
use cell_shared::config::{CellConfig, ClockMode, LockstepWait};
use cell_shared::doorbell::{Doorbell, Patience, Side};
use cell_shared::ipc::{self, Pub, Sub};
use cell_shared::process::{self, ProcState, Process};
use cell_shared::rt::{self, LoopTimer, Role, RoleCpus, Sched, Shutdown};
use cell_shared::status::Outbox;
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Lockstep: after a controller timeout, wait this long per tick for a new controller [ns].
const ORPHAN_WAIT_NS: u64 = 1_000_000;
/// Longest sleep of an idle lockstep cell's rest without a doorbell (with
/// one, the supervisor's ring ends it), so that requests are taken in
/// time [ns].
const REST_SLICE_NS: u64 = 10_000_000;
/// Ticks a lockstep HAL woken by the supervisor runs before it rests again:
/// the controller takes in what was sent after its answer to the first of
/// them, so that answer still says idle.
const AWAKE_TICKS: u32 = 4;
/// The status thread's look at the loop's statuses, and its longest sleep
/// while none come (an idle lockstep cell pushes one a tick, 10 a second).
const STATUS_POLL: Duration = Duration::from_millis(2);
const STATUS_POLL_IDLE: Duration = Duration::from_millis(100);

/// Serves the clock loop's small allocations from its pool: iceoryx2 0.10
/// allocates one `Arc` per loaned sample, one per tick.
#[global_allocator]
static ALLOCATOR: cell_shared::alloc::Counting = cell_shared::alloc::Counting;

#[derive(Parser, Debug)]
#[command(
    name = "cell-hal",
    version,
    about = "Emulated MCBL 3006 S drives, motors, encoders and delta robot; the cell's clock"
)]
struct Args {
    /// Cell config file (default: $CELL_CONFIG, ./config/cell.toml, then
    /// config/cell.toml above the binaries).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the deterministic lockstep clock (overrides config).
    #[arg(long, conflicts_with = "realtime")]
    lockstep: bool,
    /// Run the wall-clock paced clock (overrides config).
    #[arg(long)]
    realtime: bool,
}

struct Ports {
    feedback: Pub<channels::HalFeedback>,
    commands: Sub<CurrentCommand>,
    requests: Sub<HalRequest>,
}

fn main() -> ExitCode {
    cell_shared::process::init_logging();
    Process::Hal.exit(run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    let session = cell_shared::group::lead_own_session();
    let config = cell_shared::locate::find(args.config.as_deref(), false)?;
    let cfg = CellConfig::load(&config)?;
    let clock = match (args.lockstep, args.realtime) {
        (true, _) => ClockMode::Lockstep,
        (_, true) => ClockMode::Realtime,
        _ => cfg.cell.clock,
    };
    let plant = Plant::new(&cfg).context("building the plant")?;
    let mut hal = Hal::new(&cfg, plant, clock);
    let shutdown = Shutdown::install();

    let node = ipc::node(Process::Hal.name(), false)?;
    let ports = Ports {
        feedback: ipc::publisher(&node, &channels::FEEDBACK)?,
        commands: ipc::subscriber(&node, &channels::COMMAND, None)?,
        requests: ipc::subscriber(&node, &channels::HAL_REQUEST, None)?,
    };
    let bell = doorbell()?;
    // Before any thread pins itself: the CPUs this process may use.
    let layout = RoleCpus::new(cfg.realtime.placement, cfg.realtime.loop_cpu);
    let (mut status, status_thread) = Status::start(&cfg, &layout)?;
    tracing::info!("cell-hal {session}");
    prepare_process(&cfg, &layout);
    hal.set_clock(clock);
    let clocks = Clocks {
        cfg: &cfg,
        layout: &layout,
        ports: &ports,
        bell: bell.as_ref(),
        stop: &shutdown,
    };
    let result = clocks.run(&mut hal, &mut status);
    hal.plant.set_enabled(false);
    status.push(&hal, true);
    drop(status);
    let _ = status_thread.join();
    tracing::info!(tick = hal.tick(), "cell-hal stopped, drives disabled");
    result
}

/// Memory kept off the loop CPU at exit, locked in now, the loops' FIFO
/// group and the clock loop's allocation pool: all before the first tick.
fn prepare_process(cfg: &CellConfig, layout: &RoleCpus) {
    match cell_shared::keeper::spawn(layout.helpers) {
        Ok(pid) => tracing::info!("memory torn down off the loop CPU at exit (keeper pid {pid})"),
        Err(e) => tracing::warn!(
            "{e}: a SIGKILL may hold the loop CPU while this process's memory is unmapped"
        ),
    }
    for line in rt::prepare(cfg.realtime.lock_memory).lines {
        tracing::info!("{line}");
    }
    cell_shared::rtgroup::for_fifo(cfg.realtime.fifo_priority);
    if !cell_shared::alloc::reserve_pool() {
        tracing::warn!(
            "no allocation pool for the clock loop: iceoryx2's loans come from the heap"
        );
    }
}

/// What the clock loops run with, whichever clock runs.
struct Clocks<'a> {
    cfg: &'a CellConfig,
    layout: &'a RoleCpus,
    ports: &'a Ports,
    bell: Option<&'a Doorbell>,
    stop: &'a Shutdown,
}

impl Clocks<'_> {
    /// Runs the clock the HAL is set to, then the one asked for next,
    /// until shutdown.
    fn run(&self, hal: &mut Hal, status: &mut Status) -> Result<()> {
        let (cfg, ports, bell, stop) = (self.cfg, self.ports, self.bell, self.stop);
        loop {
            let mode = hal.clock();
            self.schedule(hal, mode);
            tracing::info!(
                clock = mode.name(),
                domain = %ipc::domain()?,
                "cell-hal running at {} Hz; clock loop: {}",
                cfg.cell.tick_hz,
                hal.sched.text()
            );
            status.allocs.enter();
            let next = match mode {
                ClockMode::Realtime => run_realtime(cfg, hal, ports, status, bell, stop),
                ClockMode::Lockstep => run_lockstep(cfg, hal, ports, status, bell, stop),
            };
            status.allocs.leave();
            match next {
                Some(mode) => {
                    hal.set_clock(mode);
                    status.timer.restart();
                }
                None => return Ok(()),
            }
        }
    }

    /// The clock loop's CPU and priority for `mode`, and the doorbell told
    /// where it runs.
    fn schedule(&self, hal: &mut Hal, mode: ClockMode) {
        let sched = match mode {
            ClockMode::Realtime => Sched::realtime(&self.cfg.realtime, self.layout, Role::HalLoop),
            ClockMode::Lockstep => {
                let ours = [std::process::id(), hal.owners.live(), hal.owners.shadow()];
                let here = Sched::current_cpu().filter(|_| !Sched::foreign_realtime_threads(&ours));
                Sched::lockstep_loop(self.layout, here, None)
            }
        };
        hal.sched = sched.apply();
        if let Some(b) = self.bell {
            let pinned = (mode == ClockMode::Lockstep && hal.sched.cpu >= 0)
                .then_some(hal.sched.cpu as usize);
            b.set_pinned(Side::Hal, pinned);
        }
    }
}

/// The clock loop's timing and its status snapshots for the status thread.
struct Status {
    outbox: Outbox<HalStatus>,
    timer: LoopTimer,
    /// The clock loop's allocations inside `run_realtime` and `run_lockstep`.
    allocs: HotCount,
    pid: u32,
    /// The status thread, woken when a resting cell's status changed.
    thread: std::thread::Thread,
}

impl Status {
    /// The status snapshots' outbox and the thread that publishes them.
    fn start(cfg: &CellConfig, layout: &RoleCpus) -> Result<(Status, std::thread::JoinHandle<()>)> {
        let (outbox, rx) = cell_shared::status::outbox(64, cell_shared::status::PERIOD_NS);
        let follower = rt::Follower::new(&cfg.realtime, layout);
        let thread = std::thread::Builder::new()
            .name("hal-status".into())
            .spawn(move || publish_status(rx, follower))
            .context("starting the status thread")?;
        let status = Status {
            outbox,
            timer: LoopTimer::default(),
            allocs: HotCount::default(),
            pid: std::process::id(),
            thread: thread.thread().clone(),
        };
        Ok((status, thread))
    }

    #[inline]
    fn push(&mut self, hal: &Hal, force: bool) {
        self.push_at(hal, rt::now_ns(), force);
    }

    /// `push` with the time the loop has just read: a clock read costs
    /// about 30 ns on these VMs, a few percent of a lockstep tick.
    #[inline]
    fn push_at(&mut self, hal: &Hal, now: u64, force: bool) {
        if force || self.outbox.due(now) {
            let mut s = hal.status(
                now,
                self.pid,
                self.timer.total.to_payload(),
                self.timer.recent().to_payload(),
            );
            (s.heap_allocations, s.pooled_allocations) = self.allocs.now();
            self.outbox.push(now, s);
        }
    }
}

/// The status thread owns the status publisher, so a subscriber attaching to it
/// costs this thread the connection set-up, never the clock loop. In realtime
/// it keeps off the loops' CPUs.
fn publish_status(mut rx: rtrb::Consumer<HalStatus>, mut follower: rt::Follower) {
    let mut run = || -> Result<()> {
        let node = ipc::node("cell-hal-status", false)?;
        let publisher = ipc::publisher(&node, &channels::HAL_STATUS)?;
        let mut poll = rt::PollSleep::new(STATUS_POLL, STATUS_POLL_IDLE);
        loop {
            let newest = cell_shared::status::newest(&mut rx);
            let worked = newest.is_some();
            if let Some(s) = newest {
                if let Some(applied) = follower.follow(s.clock) {
                    tracing::info!("status thread: {}", applied.text());
                }
                let _ = publisher.send_copy(s);
            }
            if rx.is_abandoned() && rx.is_empty() {
                return Ok(());
            }
            // Unparked by a resting loop whose status changed.
            std::thread::park_timeout(poll.next(worked));
        }
    };
    if let Err(e) = run() {
        tracing::error!("status thread: {e:#}");
    }
}

/// Drains the command and request channels; the live controller's newest
/// command wins.
#[inline]
fn drain(hal: &mut Hal, ports: &Ports) {
    while let Ok(Some(c)) = ports.commands.receive() {
        hal.offer(&c);
    }
    while let Ok(Some(r)) = ports.requests.receive() {
        hal.on_request(&r);
    }
}

/// Lockstep: requests only; commands come through `take_answer`.
#[inline]
fn drain_requests(hal: &mut Hal, ports: &Ports) {
    while let Ok(Some(r)) = ports.requests.receive() {
        hal.on_request(&r);
    }
}

#[inline]
fn publish(hal: &Hal, ports: &Ports) -> HalFeedback {
    let fb = hal.feedback(rt::now_ns());
    send(&fb, ports);
    fb
}

#[inline]
fn send(fb: &HalFeedback, ports: &Ports) {
    ipc::send(&ports.feedback, *fb);
}

/// Realtime: one tick per period on the wall clock. Returns the clock mode
/// asked for next, or `None` on shutdown.
fn run_realtime(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    bell: Option<&Doorbell>,
    stop: &Shutdown,
) -> Option<ClockMode> {
    let period = cfg.period_ns();
    let spin = cfg.realtime.spin_ns;
    let mut pacer = Pacer::new(period, cfg.realtime.slip_after_ticks, rt::now_ns() + period);
    let shadow_timeout_ticks = cfg.handover.shadow_timeout_ms * 1_000_000 / period;
    // --- hot path start: one iteration per tick, no allocation, no lock, no log ---
    while !stop.requested() {
        // While the watchdog counts a silent controller the HAL does not
        // sleep: alone on its CPU, an idle vCPU here wakes up to tens of ms
        // late (the hypervisor takes it), and the drives' timeout is counted
        // on these ticks. Only a FIFO HAL, below the controller's priority:
        // it cannot keep a late controller off the CPU.
        let awake = hal.watchdog_counting() && hal.sched.fifo > 0;
        let spin_now = if awake { period } else { spin };
        if wait_for_deadline(pacer.deadline_ns(), spin_now, period, hal, ports, bell)
            == Wait::Unanswered
        {
            pacer.give_up_catching_up(rt::now_ns());
        }
        let start = rt::now_ns();
        let t = pacer.start(start);
        drain(hal, ports);
        hal.latch(t);
        hal.watch_shadow(shadow_timeout_ticks);
        publish(hal, ports);
        // Wakes a controller asleep until the sample; it runs as soon as
        // this loop sleeps or hands the CPU over.
        ring(bell);
        hal.step();
        let end = rt::now_ns();
        status.timer.cycle(start, end, t.lateness_ns);
        status.push_at(hal, end, false);
        if let Some(mode) = hal.take_clock_request() {
            return Some(mode);
        }
    }
    // --- hot path end ---
    None
}

/// Waits for the tick's deadline, taking commands as they come. Sleeps
/// while the deadline is further than `spin_ns` away: that is when the
/// controller answers, on the CPU the loops share, and when other programs
/// get that CPU. Closer to the deadline it hands the CPU over
/// (`rt::relax`), at least once even when the deadline has passed already,
/// unless the controller is asleep waiting for the next sample: then it has
/// answered the newest one, and a hand-over would only give the CPU to
/// another program for a whole time slice. A HAL that came in behind its
/// deadline is catching up: it goes on only once the controller has
/// answered the sample before (or had `catch_up_wait_ns` for it), so a burst
/// of owed ticks never publishes over a sample the controller did not see.
#[inline]
fn wait_for_deadline(
    deadline_ns: u64,
    spin_ns: u64,
    catch_up_wait_ns: u64,
    hal: &mut Hal,
    ports: &Ports,
    bell: Option<&Doorbell>,
) -> Wait {
    let behind = rt::now_ns() >= deadline_ns;
    loop {
        let now = rt::now_ns();
        if deadline_ns.saturating_sub(now) > spin_ns {
            rt::sleep_until(deadline_ns - spin_ns, 0);
        } else if hal.answered(hal.tick().saturating_sub(1))
            && bell.is_some_and(|b| b.awaited(Side::Hal))
        {
            std::hint::spin_loop();
        } else {
            rt::relax();
        }
        drain(hal, ports);
        let now = rt::now_ns();
        if now >= deadline_ns {
            if !behind || caught_up(hal) {
                return Wait::OnTime;
            }
            if now - deadline_ns > catch_up_wait_ns {
                return Wait::Unanswered;
            }
        }
    }
}

/// How a wait for a deadline ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wait {
    /// At the deadline, or catching up with the controller's answer in.
    OnTime,
    /// Catching up, and the controller did not answer within a period: it
    /// does not share the CPU at the loops' priority (yet), so a HAL that
    /// went on catching up would keep it off that CPU. The ticks still owed
    /// slip.
    Unanswered,
}

/// Behind its deadlines, the HAL runs the ticks it owes back to back, each
/// only after the controller has answered the sample before it (or had
/// `catch_up_wait_ns` to do so): the controller sees every sample, as the
/// emulated drives would have given it, and emulated time catches up with
/// the wall clock instead of slipping.
#[inline]
fn caught_up(hal: &Hal) -> bool {
    hal.tick() == 0 || hal.answered(hal.tick() - 1) || !hal.plant.enabled()
}

/// The domain's doorbell, made anew. Without one (no /dev/shm) the
/// controller spins and yields in both clocks.
fn doorbell() -> Result<Option<Doorbell>> {
    let domain = ipc::domain()?;
    match Doorbell::create(&domain) {
        Ok(b) => Ok(Some(b)),
        Err(e) => {
            tracing::warn!("no doorbell for the loops ({e}); their waits spin and yield");
            Ok(None)
        }
    }
}

/// Tells a controller that sleeps on the doorbell that a sample went out.
#[inline]
fn ring(bell: Option<&Doorbell>) {
    if let Some(b) = bell {
        b.ring(Side::Hal);
    }
}

/// The tick period of an idle lockstep cell, `None` for as fast as it goes.
fn idle_period_ns(idle_hz: f64) -> Option<u64> {
    (idle_hz > 0.0).then(|| (1e9 / idle_hz).round() as u64)
}

/// An idle lockstep cell's pause before its next tick, until `until_ns`:
/// asleep on the supervisor's ring (without a doorbell, in slices), and
/// over at once when the supervisor rang (a request or a job for the
/// loops), a stop or a clock change is asked for. True when it rang.
fn rest_until(
    until_ns: u64,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    bell: Option<&Doorbell>,
    stop: &Shutdown,
) -> bool {
    loop {
        let seen = bell.map(|b| b.rings(Side::Supervisor));
        drain_requests(hal, ports);
        status.push(hal, false);
        let now = rt::now_ns();
        if now >= until_ns || stop.requested() || hal.clock_request_pending() {
            return false;
        }
        let left = Duration::from_nanos(until_ns - now);
        match (bell, seen) {
            (Some(b), Some(seen)) => {
                b.sleep(Side::Supervisor, seen, left);
                // What it rang for is taken in at the tick boundary next.
                if b.rings(Side::Supervisor) != seen {
                    return true;
                }
            }
            _ => std::thread::sleep(left.min(Duration::from_nanos(REST_SLICE_NS))),
        }
    }
}

/// How often a lockstep wait for the shadow asks `/proc` whether it still
/// runs: a live shadow answers within microseconds.
const SHADOW_LOOK_NS: u64 = 1_000_000;

/// Lockstep: a shadow computes on every sample, so tick k waits for its
/// answer to k - 1 too, up to `handover.shadow_timeout_ms`; a shadow silent
/// longer, or found gone, is dropped. Its answer changes nothing of the
/// live one's.
fn wait_for_shadow(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    k: u64,
    stop: &Shutdown,
) {
    if k == 0 || hal.owners.shadow_answered(k - 1) {
        return;
    }
    let t0 = rt::now_ns();
    let limit_ns = cfg.handover.shadow_timeout_ms * 1_000_000;
    let mut looked_ns = t0;
    let mut spins = 0u32;
    while !hal.owners.shadow_answered(k - 1) && !stop.requested() {
        match ports.commands.receive() {
            Ok(Some(c)) => {
                hal.offer_while_shadow_awaited(&c);
                continue;
            }
            _ => {
                spins += 1;
                rt::backoff(spins);
            }
        }
        if spins.is_multiple_of(CHECK_EVERY) {
            // A long wait must not look like a dead HAL to the supervisor.
            status.push(hal, false);
        }
        let now = rt::now_ns();
        if now - t0 > limit_ns {
            hal.owners.drop_shadow(HandoverReason::Silent);
        } else if now - looked_ns > SHADOW_LOOK_NS {
            // A shadow that died answers nothing: let go of it now instead
            // of holding the cell for the whole timeout. A stopped one may
            // go on, and keeps its timeout.
            looked_ns = now;
            if process::proc_state(hal.owners.shadow()) == ProcState::Gone {
                hal.owners.drop_shadow(HandoverReason::Exited);
            }
        }
    }
}

/// Lockstep: tick k only after the answer to k - 1. Returns the clock mode
/// asked for next, or `None` on shutdown. A wait that outlasts a quiet
/// hand-off sleeps on the doorbell (`cell_shared::doorbell`).
fn run_lockstep(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    bell: Option<&Doorbell>,
    stop: &Shutdown,
) -> Option<ClockMode> {
    // Sample k goes out as soon as tick k - 1 is integrated, before the answer
    // to k - 1 is in: with a transport delay of at least one tick it does not
    // depend on that answer. So the controller works on k while this loop waits
    // for, latches and integrates the answer to k - 1: two samples in flight,
    // the same samples and commands as one at a time.
    let mut ls = Lockstep::new(cfg, bell, publish(hal, ports));
    ring(bell);
    // --- hot path start: one iteration per tick, no allocation, no lock, no log ---
    while !stop.requested() {
        let k = hal.tick();
        let epoch = hal.epoch();
        ls.await_answer(k, hal, ports, status, stop);
        if !ls.orphaned {
            wait_for_shadow(cfg, hal, ports, status, k, stop);
        }
        ls.rest_while_idle(hal, ports, status, stop);
        let start = rt::now_ns();
        ls.last_start = start;
        if hal.epoch() != epoch {
            // The answer reset the plant: sample k as it is now replaces the
            // one sent before the reset, which the controller then skips.
            publish(hal, ports);
        }
        // Requests (enable, disable) take effect at a tick boundary.
        drain_requests(hal, ports);
        hal.latch(TickStart::default());
        hal.step();
        ls.fb = publish(hal, ports);
        ring(bell);
        let end = rt::now_ns();
        ls.last_end = end;
        status.timer.cycle(start, end, 0);
        status.push_at(hal, end, false);
        if let Some(mode) = hal.take_clock_request() {
            return Some(mode);
        }
    }
    // --- hot path end ---
    None
}

/// What the lockstep loop carries from one tick to the next.
struct Lockstep<'a> {
    /// The wait for a live controller's answer before it counts as gone [ns].
    timeout_ns: u64,
    /// The tick period of an idle cell, `None` for as fast as it goes.
    idle_period_ns: Option<u64>,
    /// Rung always (it is the loop's pulse).
    bell: Option<&'a Doorbell>,
    /// The same, slept on only when configured.
    sleep_bell: Option<&'a Doorbell>,
    patience: Patience,
    /// The controller timed out and none has answered since.
    orphaned: bool,
    /// When the last tick started [ns].
    last_start: u64,
    /// When the last tick's sample went out [ns]: where the wait for its
    /// answer begins, within a few bookkeeping steps.
    last_end: u64,
    /// Ticks left without a rest after the supervisor's ring.
    awake: u32,
    /// The sample out last, sent again to a controller that missed it.
    fb: HalFeedback,
}

impl<'a> Lockstep<'a> {
    fn new(cfg: &CellConfig, bell: Option<&'a Doorbell>, fb: HalFeedback) -> Lockstep<'a> {
        let now = rt::now_ns();
        Lockstep {
            timeout_ns: cfg.drive.lockstep_timeout_ms * 1_000_000,
            idle_period_ns: idle_period_ns(cfg.cell.lockstep_idle_hz),
            bell,
            sleep_bell: bell.filter(|_| cfg.cell.lockstep_wait == LockstepWait::Doorbell),
            patience: Patience::new(now),
            orphaned: false,
            last_start: now,
            last_end: now,
            awake: 0,
            fb,
        }
    }

    /// Waits for the answer to k - 1, which drives tick k: the clock is the
    /// slowest participant. Tick 0 is driven by no answer.
    #[inline]
    fn await_answer(
        &mut self,
        k: u64,
        hal: &mut Hal,
        ports: &Ports,
        status: &mut Status,
        stop: &Shutdown,
    ) {
        let waited = self.last_end;
        let mut republished = 0;
        let mut spins = 0u32;
        if self.idle_period_ns.is_some() && hal.controller_idle() {
            self.patience.begin_resting(waited);
        } else {
            self.patience.begin(waited);
        }
        if k == 0 {
            return;
        }
        loop {
            // Decided before looking: a ring after this wakes the sleep below.
            let step = self.patience.plan(self.sleep_bell, Side::Controller);
            // The answer first, and nothing else before acting on it: this is
            // the hand-off's critical path.
            let answer = hal.take_answer(k - 1, || {
                ports.commands.receive().ok().flatten().map(|c| *c)
            });
            if answer != Answer::Waiting {
                self.orphaned = false;
                return;
            }
            spins += 1;
            let slept = step.take(self.sleep_bell, Side::Controller, spins);
            if !slept && !spins.is_multiple_of(CHECK_EVERY) {
                continue;
            }
            drain_requests(hal, ports);
            let now = rt::now_ns();
            if REPUBLISH_AT_NS
                .get(republished)
                .is_some_and(|&at| now - waited > at)
            {
                // A controller that subscribed after the sample went out never saw
                // it; it answers a sample it has already answered again.
                self.fb.wall_ns = now;
                send(&self.fb, ports);
                ring(self.bell);
                republished += 1;
            }
            if now - waited > self.wait_limit_ns(hal) {
                if !self.orphaned {
                    hal.controller_timeout();
                    self.orphaned = true;
                }
                return;
            }
            if stop.requested() {
                return;
            }
            // A long wait must not look like a dead HAL to the supervisor.
            status.push(hal, false);
        }
    }

    /// How long a silent controller may hold a tick up. Disabled drives
    /// command nothing, so a silent controller holds nothing up (a fault
    /// disabled them after it died): the plant coasts on at the orphan's
    /// pace, and a new controller finds samples to take up.
    #[inline]
    fn wait_limit_ns(&self, hal: &Hal) -> u64 {
        let limit = if self.orphaned {
            ORPHAN_WAIT_NS
        } else {
            self.timeout_ns
        };
        if hal.plant.enabled() {
            limit
        } else {
            limit.min(ORPHAN_WAIT_NS)
        }
    }

    /// An idle cell ticks at `cell.lockstep_idle_hz`, resting in between;
    /// a ring of the supervisor keeps it awake for `AWAKE_TICKS`.
    #[inline]
    fn rest_while_idle(
        &mut self,
        hal: &mut Hal,
        ports: &Ports,
        status: &mut Status,
        stop: &Shutdown,
    ) {
        if self.awake > 0 {
            self.awake -= 1;
            if self.awake == 0 {
                // What woke the cell (enable, disable) took effect at a tick
                // boundary since: the status says so at once, not at the
                // status thread's next look, which an idle cell makes rare.
                status.push(hal, true);
                status.thread.unpark();
            }
        }
        let idle = hal.controller_idle() && self.awake == 0;
        if let Some(period) = self.idle_period_ns.filter(|_| idle) {
            if rest_until(
                self.last_start + period,
                hal,
                ports,
                status,
                self.bell,
                stop,
            ) {
                self.awake = AWAKE_TICKS;
            }
        }
    }
}
