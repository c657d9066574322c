//! cell-controller: the 20 kHz loop, IJC or CC, hot-swappable.
//!
//! Story: parse args, load config, open channels, start the telemetry thread,
//! then run one cycle per HAL sample until SIGINT/SIGTERM. The real-time thread
//! only receives, computes and sends; telemetry and status leave through
//! lock-free rings to a second thread that owns those publishers, so a logger
//! attaching (which makes the publisher's next send set up a connection) never
//! costs the loop a cycle.

use anyhow::{Context, Result};
use cell_controller::cycle::Cycle;
use cell_shared::channels::{
    self, ctl_req, ctl_state, ControllerRequest, ControllerStatus, CurrentCommand, HalFeedback,
    ReferenceBlock, TelemetryBlock, TelemetrySample, TELEMETRY_BLOCK,
};
use cell_shared::config::{CellConfig, ClockMode, Law};
use cell_shared::ipc::{self, Pub, Sub};
use cell_shared::rt::{self, Layout, LoopTimer, Role, Sched, Shutdown};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Telemetry samples buffered between the loop and the telemetry thread (3.3 s at 20 kHz).
const TELEMETRY_RING: usize = 1 << 16;
/// Lockstep: how long the loop waits for room in a full telemetry ring [ns].
const TELEMETRY_WAIT_NS: u64 = 1_000_000_000;
/// Status snapshots go out this often [ns] (wall clock).
const STATUS_PERIOD_NS: u64 = 5_000_000;
/// The telemetry thread looks for new samples this often. Each wake-up takes
/// a core from one of the spinning loops (both cores are theirs), so it comes
/// rarely: 40 samples (two blocks) in realtime, about 30 blocks in lockstep.
const TELEMETRY_POLL: std::time::Duration = std::time::Duration::from_millis(2);
/// Idle polling looks at the clock and the status every this many polls.
const CHECK_EVERY: u32 = 16;

// Counts allocations per thread: the loop reports its own in the status, and
// the end-to-end tests hold it to zero.
#[global_allocator]
static ALLOCATOR: cell_shared::alloc::Counting = cell_shared::alloc::Counting;

#[derive(Parser, Debug)]
#[command(
    name = "cell-controller",
    version,
    about = "The cell's 20 kHz control loop (IJC and CC, hot-swappable)"
)]
struct Args {
    /// Cell config file.
    #[arg(long, default_value_os_t = CellConfig::default_path())]
    config: PathBuf,
    /// Control law at start (overrides config): ijc or cc.
    #[arg(long)]
    controller: Option<Law>,
}

struct Ports {
    feedback: Sub<HalFeedback>,
    command: Pub<CurrentCommand>,
    reference: Sub<ReferenceBlock>,
    requests: Sub<ControllerRequest>,
}

fn main() -> ExitCode {
    cell_shared::process::init_logging();
    cell_shared::process::exit("cell-controller", run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    let cfg = CellConfig::load(&args.config)?;
    let law = args.controller.unwrap_or(cfg.controller.law);
    let mut cycle = Cycle::new(&cfg, law).context("the configured home pose")?;
    let shutdown = Shutdown::install();

    let node = ipc::node("cell-controller", false)?;
    let ports = Ports {
        feedback: ipc::subscriber(&node, &channels::FEEDBACK, None)?,
        command: ipc::publisher(&node, &channels::COMMAND)?,
        reference: ipc::subscriber(&node, &channels::REFERENCE, None)?,
        requests: ipc::subscriber(&node, &channels::CONTROLLER_REQUEST, None)?,
    };
    let lost = Arc::new(AtomicU64::new(0));
    let (tm_tx, tm_rx) = rtrb::RingBuffer::<TelemetrySample>::new(TELEMETRY_RING);
    let (st_tx, st_rx) = rtrb::RingBuffer::<ControllerStatus>::new(64);
    let lost_reader = lost.clone();
    // Before any thread pins itself: the CPUs this process may use.
    let layout = Layout::new(cfg.realtime.placement, cfg.realtime.loop_cpu);
    let follower = rt::Follower::new(&cfg.realtime, &layout);
    let telemetry = std::thread::Builder::new()
        .name("ctl-telemetry".into())
        .spawn(move || publish_telemetry(tm_rx, st_rx, lost_reader, follower))
        .context("starting the telemetry thread")?;

    // Placement and scheduling come later, once the HAL's samples say which
    // clock runs (see Loop::follow_clock).
    for line in rt::prepare(cfg.realtime.lock_memory).lines {
        tracing::info!("{line}");
    }
    tracing::info!(controller = law.name(), domain = %ipc::domain()?, "cell-controller waiting for the HAL");

    let mut lp = Loop {
        cfg: &cfg,
        ports: &ports,
        tm: tm_tx,
        st: st_tx,
        lost,
        timer: LoopTimer::default(),
        state: ctl_state::WAITING_FOR_HAL,
        clock: 0,
        ack_seq: 0,
        ack_ok: 1,
        pending_ack: None,
        lockstep_waits: 0,
        last_status_ns: 0,
        tick: 0,
        time_ns: 0,
        pid: std::process::id(),
        last_command: CurrentCommand::default(),
        layout,
        sched: None,
        skipped_ticks: 0,
        allocs_at_start: 0,
        transport_allocs: 0,
        telemetry_stalled: false,
    };
    lp.run(&mut cycle, &shutdown);
    lp.push_status(&cycle, true);
    drop(lp);
    let _ = telemetry.join();
    tracing::info!("cell-controller stopped");
    Ok(())
}

struct Loop<'a> {
    cfg: &'a CellConfig,
    ports: &'a Ports,
    tm: rtrb::Producer<TelemetrySample>,
    st: rtrb::Producer<ControllerStatus>,
    lost: Arc<AtomicU64>,
    timer: LoopTimer,
    state: u32,
    clock: u32,
    ack_seq: u64,
    ack_ok: u32,
    /// Requests handled, acknowledged after the next cycle.
    pending_ack: Option<(u64, u32)>,
    lockstep_waits: u64,
    last_status_ns: u64,
    tick: u64,
    time_ns: u64,
    pid: u32,
    last_command: CurrentCommand,
    layout: Layout,
    /// The clock the loop thread's scheduling was set up for, and what that
    /// achieved; `None` until the first sample.
    sched: Option<(u32, rt::Applied)>,
    /// Ticks whose samples this loop never acted on.
    skipped_ticks: u64,
    /// This thread's allocation count when the hot path started.
    allocs_at_start: u64,
    /// Allocations made inside iceoryx2 calls since then.
    transport_allocs: u64,
    /// Lockstep: the telemetry thread did not make room within
    /// `TELEMETRY_WAIT_NS`; samples are dropped (counted) until it does.
    telemetry_stalled: bool,
}

/// Runs an iceoryx2 call and adds what it allocated to `count`. iceoryx2 0.10
/// allocates one `Arc` per loaned sample (eclipse-iceoryx/iceoryx2#101) and
/// some memory when it sets up a connection; counting these apart lets the
/// status hold the loop's own code to zero allocations.
#[inline(always)]
fn transport<R>(count: &mut u64, f: impl FnOnce() -> R) -> R {
    let before = cell_shared::alloc::thread_allocations();
    let r = f();
    *count += cell_shared::alloc::thread_allocations() - before;
    r
}

#[inline]
fn send_command(ports: &Ports, c: CurrentCommand) {
    ipc::send(&ports.command, c);
}

impl Loop<'_> {
    fn run(&mut self, cycle: &mut Cycle, stop: &Shutdown) {
        let realtime_hal_timeout_ns = self.cfg.controller.hal_timeout_ms * 1_000_000;
        // In lockstep a busy machine may stall the HAL for a while: only its own
        // lockstep timeout says it is gone.
        let lockstep_hal_timeout_ns = self.cfg.drive.lockstep_timeout_ms * 1_000_000;
        let ref_wait_ns = self.cfg.controller.lockstep_reference_wait_ms * 1_000_000;
        let mut last_fb_ns = rt::now_ns();
        let mut last_start = 0u64;
        let mut last_tick: Option<u64> = None;
        let mut spins = 0u32;
        self.allocs_at_start = cell_shared::alloc::thread_allocations();
        // --- hot path start: one iteration per HAL sample; no allocation, lock, log or blocking call ---
        while !stop.requested() {
            let mut newest = None;
            let ports = self.ports;
            let lockstep = self.clock == channels::clock::LOCKSTEP;
            while let Ok(Some(s)) =
                transport(&mut self.transport_allocs, || ports.feedback.receive())
            {
                newest = Some(*s);
                if lockstep {
                    // The HAL runs at most one sample ahead of the answers:
                    // act on the oldest now, the next one (or a republish,
                    // answered as a duplicate) in turn. In realtime the
                    // newest sample wins.
                    break;
                }
            }
            let Some(fb) = newest else {
                // Realtime and running: hand the CPU over while waiting (to the
                // HAL, when the loops share one). Otherwise spin, yield, then
                // sleep. The clock and the status are looked at only every
                // CHECK_EVERY polls.
                spins = spins.wrapping_add(1);
                if self.clock == channels::clock::REALTIME && self.state == ctl_state::RUNNING {
                    rt::relax();
                } else {
                    rt::backoff(spins);
                }
                if !spins.is_multiple_of(CHECK_EVERY) {
                    continue;
                }
                let now = rt::now_ns();
                let hal_timeout_ns = if lockstep {
                    lockstep_hal_timeout_ns
                } else {
                    realtime_hal_timeout_ns
                };
                if self.state == ctl_state::RUNNING && now - last_fb_ns > hal_timeout_ns {
                    // Stop commanding: with no HAL there is nothing to command.
                    self.state = ctl_state::HAL_LOST;
                }
                self.push_status(cycle, false);
                continue;
            };
            if cycle.superseded(&fb) {
                continue;
            }
            if last_tick == Some(fb.tick) && cycle.epoch() == Some(fb.epoch) {
                // The HAL sent this sample again (lockstep start-up): answer it
                // again, compute nothing, consume no reference.
                let c = self.last_command;
                transport(&mut self.transport_allocs, || send_command(ports, c));
                continue;
            }
            spins = 0;
            let start = rt::now_ns();
            last_fb_ns = start;
            self.state = ctl_state::RUNNING;
            self.follow_clock(fb.clock);
            self.clock = fb.clock;
            let gap = match last_tick {
                Some(t) if fb.tick > t + 1 && fb.epoch == cycle_epoch(cycle) => fb.tick - t - 1,
                _ => 0,
            };
            self.skipped_ticks += gap;
            let skipped = gap > 0;
            last_tick = Some(fb.tick);

            if fb.clock == channels::clock::LOCKSTEP && cycle.starved() {
                // Blocks that came in since the last answer first.
                self.fill_references(cycle);
                if cycle.starved() {
                    // Lockstep has no deadline: wait for the stream rather than
                    // turning a slow supervisor into a nondeterministic underrun.
                    self.lockstep_waits += 1;
                    let t0 = rt::now_ns();
                    let mut n = 0;
                    while cycle.starved() && rt::now_ns() - t0 < ref_wait_ns && !stop.requested() {
                        n += 1;
                        rt::backoff(n);
                        self.fill_references(cycle);
                    }
                    if cycle.starved() {
                        // Waited the full time: the stream is gone, hold for good.
                        cycle.abandon();
                    }
                }
            }

            let command = cycle.answer(&fb);
            transport(&mut self.transport_allocs, || send_command(ports, command));
            self.last_command = command;
            // Compute time is receive to answer sent: what the HAL waits for.
            let end = rt::now_ns();
            // The tick's record, requests and the reference for the next ticks
            // are taken in while the HAL steps its plant, not between its sample
            // and this answer: a switch or an abort acts from the next cycle on.
            let (mut telemetry, underrun) = cycle.record();
            self.acknowledge();
            self.handle_requests(cycle);
            self.fill_references(cycle);

            let compute = end - start;
            let since = if last_start == 0 {
                0
            } else {
                start - last_start
            };
            let lateness = start.saturating_sub(fb.wall_ns);
            last_start = start;
            self.timer
                .add(end, since as f64, compute as f64, lateness as f64);
            // Lockstep has no deadline, so nothing can overrun it; compute time is still reported.
            let realtime = fb.clock == channels::clock::REALTIME;
            if realtime && (compute > self.cfg.controller.overrun_ns || skipped) {
                self.timer.overrun();
                telemetry.flags |= channels::tm_flags::OVERRUN;
            }
            if underrun {
                self.timer.underrun();
            }
            telemetry.period_ns = since.min(u32::MAX as u64) as u32;
            telemetry.compute_ns = compute.min(u32::MAX as u64) as u32;
            telemetry.lateness_ns = lateness.min(u32::MAX as u64) as u32;
            telemetry.hal_miss_run = fb.miss_run;
            telemetry.hal_missed_commands = fb.missed_commands;
            telemetry.hal_late_ticks = fb.late_ticks;
            telemetry.hal_slipped_ticks = fb.slipped_ticks;
            telemetry.skipped_ticks = self.skipped_ticks;
            if lockstep {
                self.wait_for_telemetry_room(stop);
            }
            if self.tm.push(telemetry).is_err() {
                self.lost.fetch_add(1, Ordering::Relaxed);
            }
            self.tick = fb.tick;
            self.time_ns = fb.time_ns;
            self.push_status(cycle, false);
        }
        // --- hot path end ---
    }

    /// Sets the loop thread up for `clock` when it changed: in realtime on
    /// the loop CPU at `loop_nice` (SCHED_FIFO if configured), in lockstep
    /// anywhere at nice 0 (its loop spins on the HAL and must not starve the
    /// cell). Allocation-free; the telemetry thread logs the outcome.
    #[inline]
    fn follow_clock(&mut self, clock: u32) {
        if self.sched.is_some_and(|(c, _)| c == clock) {
            return;
        }
        let sched = if clock == channels::clock::REALTIME {
            Sched::realtime(&self.cfg.realtime, &self.layout, Role::ControllerLoop)
        } else {
            Sched::lockstep(&self.layout)
        };
        self.sched = Some((clock, sched.apply()));
    }

    /// Lockstep has no deadline: a full telemetry ring waits for the telemetry
    /// thread (it may be short of a core while both loops spin) rather than
    /// losing a sample, the command for this tick already sent. A thread that
    /// makes no room within `TELEMETRY_WAIT_NS` is given up on until it does.
    #[inline]
    fn wait_for_telemetry_room(&mut self, stop: &Shutdown) {
        if !self.tm.is_full() {
            self.telemetry_stalled = false;
            return;
        }
        if self.telemetry_stalled {
            return;
        }
        let t0 = rt::now_ns();
        let mut n = 0;
        while self.tm.is_full() && !stop.requested() {
            if rt::now_ns() - t0 > TELEMETRY_WAIT_NS {
                self.telemetry_stalled = true;
                return;
            }
            n += 1;
            rt::backoff(n);
        }
    }

    /// Requests take effect here, at a cycle boundary, after the answer: from
    /// the next cycle on.
    #[inline]
    fn handle_requests(&mut self, cycle: &mut Cycle) {
        let ports = self.ports;
        while let Ok(Some(r)) = transport(&mut self.transport_allocs, || ports.requests.receive()) {
            let mut ok = 1;
            match r.kind {
                ctl_req::SWITCH => match Law::from_code(r.law) {
                    Some(law) => cycle.switch(law),
                    None => ok = 0,
                },
                ctl_req::ABORT => cycle.abort(),
                ctl_req::RESYNC => cycle.resync(),
                _ => ok = 0,
            }
            self.pending_ack = Some((r.seq, ok));
        }
    }

    /// Acknowledges the requests taken in after the previous answer, now
    /// that a cycle has run under them (a switch's ack carries the tick it
    /// took effect at), without waiting for the status period.
    #[inline]
    fn acknowledge(&mut self) {
        if let Some((seq, ok)) = self.pending_ack.take() {
            self.ack_seq = seq;
            self.ack_ok = ok;
            self.last_status_ns = 0;
        }
    }

    /// Moves streamed blocks into the ring while it has room; the rest waits in
    /// the channel (the supervisor never sends more than the ring can take).
    #[inline]
    fn fill_references(&mut self, cycle: &mut Cycle) {
        while cycle.refs.has_room(channels::REF_BLOCK) {
            let ports = self.ports;
            match transport(&mut self.transport_allocs, || ports.reference.receive()) {
                Ok(Some(b)) => {
                    let _ = cycle.refs.push(&b);
                }
                _ => break,
            }
        }
    }

    #[inline]
    fn push_status(&mut self, cycle: &Cycle, force: bool) {
        let now = rt::now_ns();
        if !force && now.saturating_sub(self.last_status_ns) < STATUS_PERIOD_NS {
            return;
        }
        self.last_status_ns = now;
        let s = ControllerStatus {
            tick: self.tick,
            time_ns: self.time_ns,
            wall_ns: now,
            pid: self.pid,
            law: cycle.law().code(),
            state: self.state,
            clock: self.clock,
            ack_seq: self.ack_seq,
            ack_ok: self.ack_ok,
            fifo: self.sched.map_or(0, |(_, a)| a.fifo),
            loop_cpu: self.sched.map_or(-1, |(_, a)| a.cpu),
            loop_nice: self.sched.map_or(0, |(_, a)| a.nice),
            switch_tick: cycle.switch_tick,
            job_id: cycle.job_id(),
            ref_consumed: cycle.refs.consumed(),
            ref_buffered: cycle.refs.buffered(),
            ref_rejected: cycle.refs.rejected,
            refused_job_id: cycle.refs.refused.0,
            refusal: cycle.refs.refused.1,
            _pad_refusal: 0,
            given_up_job_id: cycle.given_up_job_id,
            job_done: cycle.job_done as u32,
            epoch: cycle_epoch(cycle),
            telemetry_lost: self.lost.load(Ordering::Relaxed),
            lockstep_waits: self.lockstep_waits,
            loop_allocations: cell_shared::alloc::thread_allocations()
                - self.allocs_at_start
                - self.transport_allocs,
            transport_allocations: self.transport_allocs,
            total: self.timer.total.to_payload(),
            last_s: self.timer.recent().to_payload(),
        };
        let _ = self.st.push(s);
    }
}

fn cycle_epoch(cycle: &Cycle) -> u32 {
    cycle.epoch().unwrap_or(0)
}

/// The telemetry thread: packs samples into blocks and publishes them and the
/// status. It may stall (a logger attaching, the machine busy) without the loop
/// noticing; if it stalls for seconds the ring fills and samples are counted lost.
fn publish_telemetry(
    mut tm: rtrb::Consumer<TelemetrySample>,
    mut st: rtrb::Consumer<ControllerStatus>,
    lost: Arc<AtomicU64>,
    mut follower: rt::Follower,
) {
    let mut run = || -> Result<()> {
        let node = ipc::node("cell-controller-telemetry", false)?;
        let telemetry: Pub<TelemetryBlock> = ipc::publisher(&node, &channels::TELEMETRY)?;
        let status: Pub<ControllerStatus> = ipc::publisher(&node, &channels::CONTROLLER_STATUS)?;
        let mut reported_lost = 0u64;
        let mut sched_logged = None;
        let mut remainder_waiting = false;
        loop {
            let mut moved = false;
            // Full blocks only, so that a subscriber's buffer of blocks holds
            // as many ticks as it can; a remainder goes out once it has
            // waited one poll (a live viewer sees it within two).
            let flush = std::mem::replace(&mut remainder_waiting, false);
            while tm.slots() >= TELEMETRY_BLOCK || (flush && tm.slots() > 0) {
                let n = tm.slots().min(TELEMETRY_BLOCK);
                let Ok(mut sample) = telemetry.loan() else {
                    break;
                };
                let b: &mut TelemetryBlock = sample.payload_mut();
                for i in 0..n {
                    match tm.pop() {
                        Ok(s) => b.samples[i] = s,
                        Err(_) => break,
                    }
                }
                b.count = n as u32;
                b.tick = b.samples[0].tick;
                b.time_ns = b.samples[0].time_ns;
                let total_lost = lost.load(Ordering::Relaxed);
                b.lost = (total_lost - reported_lost).min(u32::MAX as u64) as u32;
                reported_lost = total_lost;
                let _ = sample.send();
                moved = true;
                if n < TELEMETRY_BLOCK {
                    break;
                }
            }
            remainder_waiting = tm.slots() > 0;
            let mut newest = None;
            while let Ok(s) = st.pop() {
                newest = Some(s);
            }
            if let Some(s) = newest {
                let sched = (s.clock, s.loop_cpu, s.loop_nice, s.fifo);
                if s.state == ctl_state::RUNNING && sched_logged != Some(sched) {
                    sched_logged = Some(sched);
                    // Said here: the loop thread does not log.
                    let applied = rt::Applied {
                        cpu: s.loop_cpu,
                        nice: s.loop_nice,
                        fifo: s.fifo,
                    };
                    tracing::info!(
                        clock = ClockMode::from_code(s.clock),
                        "loop thread: {}",
                        applied.text()
                    );
                }
                if s.state == ctl_state::RUNNING {
                    if let Some(applied) = follower.follow(s.clock) {
                        tracing::info!("telemetry thread: {}", applied.text());
                    }
                }
                let _ = status.send_copy(s);
            }
            if tm.is_abandoned() && tm.is_empty() && st.is_empty() {
                return Ok(());
            }
            if !moved || tm.slots() < TELEMETRY_BLOCK {
                std::thread::sleep(TELEMETRY_POLL);
            }
        }
    };
    if let Err(e) = run() {
        tracing::error!("telemetry thread: {e:#}");
    }
}
