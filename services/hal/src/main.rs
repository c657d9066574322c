//! cell-hal: the emulated drives, motors, encoders and robot, and the cell's clock.
//!
//! Story: parse args, load config, build the plant, open channels, start the
//! status thread, run the clock loop (`realtime`, `lockstep`) until SIGINT/SIGTERM.

mod lockstep;
mod realtime;

use anyhow::{Context, Result};
use cell_hal::hal::Hal;
use cell_hal::plant::Plant;
use cell_shared::alloc::HotCount;
use cell_shared::channels::CurrentCommand;
use cell_shared::channels::{self, HalFeedback, HalRequest, HalStatus};
use cell_shared::config::{CellConfig, ClockMode};
use cell_shared::doorbell::{Doorbell, Side};
use cell_shared::ipc::{self, Pub, Sub};
use cell_shared::process::Process;
use cell_shared::rt::{self, LoopTimer, Role, RoleCpus, Sched, Shutdown};
use cell_shared::status::Outbox;
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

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
        loop {
            let mode = hal.clock();
            self.schedule(hal, mode);
            tracing::info!(
                clock = mode.name(),
                domain = %ipc::domain()?,
                "cell-hal running at {} Hz; clock loop: {}",
                self.cfg.cell.tick_hz,
                hal.sched.text()
            );
            status.allocs.enter();
            let next = match mode {
                ClockMode::Realtime => realtime::run_realtime(self, hal, status),
                ClockMode::Lockstep => lockstep::run_lockstep(self, hal, status),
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
