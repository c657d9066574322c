//! cell-hal: the emulated drives, motors, encoders and robot, and the cell's clock.
//!
//! Story: parse args, load config, build the plant, open channels, start the
//! status thread, run the clock loop (realtime or lockstep) until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use cell_hal::hal::{Hal, CHECK_EVERY, REPUBLISH_AT_NS};
use cell_hal::plant::Plant;
use cell_shared::channels::CurrentCommand;
use cell_shared::channels::{self, HalFeedback, HalRequest, HalStatus};
use cell_shared::config::{CellConfig, ClockMode};
use cell_shared::ipc::{self, Pub, Sub};
use cell_shared::rt::{self, LoopTimer, Shutdown};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;

/// Status snapshots go out this often [ns] (wall clock).
const STATUS_PERIOD_NS: u64 = 5_000_000;
/// Realtime: further behind than this and the clock re-anchors instead of catching up [ns].
const MAX_CATCH_UP_NS: u64 = 100_000_000;
/// Lockstep: after a controller timeout, wait this long per tick for a new controller [ns].
const ORPHAN_WAIT_NS: u64 = 1_000_000;

#[derive(Parser, Debug)]
#[command(
    name = "cell-hal",
    version,
    about = "Emulated MCBL 3006 S drives, motors, encoders and delta robot; the cell's clock"
)]
struct Args {
    /// Cell config file.
    #[arg(long, default_value_os_t = CellConfig::default_path())]
    config: PathBuf,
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
    cell_shared::process::exit("cell-hal", run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    let cfg = CellConfig::load(&args.config)?;
    let clock = match (args.lockstep, args.realtime) {
        (true, _) => ClockMode::Lockstep,
        (_, true) => ClockMode::Realtime,
        _ => cfg.cell.clock,
    };
    let plant = Plant::new(&cfg).context("building the plant")?;
    let mut hal = Hal::new(&cfg, plant, clock);
    let shutdown = Shutdown::install();

    let node = ipc::node("cell-hal", false)?;
    let ports = Ports {
        feedback: ipc::publisher(&node, &channels::FEEDBACK)?,
        commands: ipc::subscriber(&node, &channels::COMMAND, None)?,
        requests: ipc::subscriber(&node, &channels::HAL_REQUEST, None)?,
    };
    let (status_tx, status_rx) = rtrb::RingBuffer::<HalStatus>::new(64);
    let status_thread = std::thread::Builder::new()
        .name("hal-status".into())
        .spawn(move || publish_status(status_rx))
        .context("starting the status thread")?;

    // Lockstep spins on the controller's answer: no pinned CPU, no FIFO.
    let (rt_cpu, fifo) = match clock {
        ClockMode::Realtime => (cfg.realtime.hal_cpu, cfg.realtime.fifo_priority),
        ClockMode::Lockstep => (-1, 0),
    };
    for line in rt::prepare(cfg.realtime.lock_memory, fifo, rt_cpu).lines {
        tracing::info!("{line}");
    }
    tracing::info!(clock = clock.name(), domain = %ipc::domain()?, "cell-hal running at {} Hz", cfg.cell.tick_hz);

    let mut status = StatusPump {
        tx: status_tx,
        last_ns: 0,
        pid: std::process::id(),
    };
    let result = match clock {
        ClockMode::Realtime => run_realtime(&cfg, &mut hal, &ports, &mut status, &shutdown),
        ClockMode::Lockstep => run_lockstep(&cfg, &mut hal, &ports, &mut status, &shutdown),
    };
    hal.plant.set_enabled(false);
    status.push(&hal, &LoopTimer::default(), true);
    drop(status);
    let _ = status_thread.join();
    tracing::info!(tick = hal.tick(), "cell-hal stopped, drives disabled");
    result
}

/// Moves status snapshots from the clock loop to the status thread.
struct StatusPump {
    tx: rtrb::Producer<HalStatus>,
    last_ns: u64,
    pid: u32,
}

impl StatusPump {
    #[inline]
    fn push(&mut self, hal: &Hal, timer: &LoopTimer, force: bool) {
        let now = rt::now_ns();
        if force || now.saturating_sub(self.last_ns) >= STATUS_PERIOD_NS {
            self.last_ns = now;
            let s = hal.status(
                now,
                self.pid,
                timer.total.to_payload(),
                timer.recent().to_payload(),
            );
            let _ = self.tx.push(s);
        }
    }
}

/// The status thread owns the status publisher, so a subscriber attaching to it
/// costs this thread the connection set-up, never the clock loop.
fn publish_status(mut rx: rtrb::Consumer<HalStatus>) {
    let mut run = || -> Result<()> {
        let node = ipc::node("cell-hal-status", false)?;
        let publisher = ipc::publisher(&node, &channels::HAL_STATUS)?;
        loop {
            let mut newest = None;
            while let Ok(s) = rx.pop() {
                newest = Some(s);
            }
            if let Some(s) = newest {
                let _ = publisher.send_copy(s);
            }
            if rx.is_abandoned() && rx.is_empty() {
                return Ok(());
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    };
    if let Err(e) = run() {
        tracing::error!("status thread: {e:#}");
    }
}

/// Drains the command and request channels; the newest command wins.
#[inline]
fn drain(hal: &mut Hal, ports: &Ports) {
    while let Ok(Some(c)) = ports.commands.receive() {
        hal.on_command(&c);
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

fn run_realtime(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut StatusPump,
    stop: &Shutdown,
) -> Result<()> {
    let period = cfg.period_ns();
    let spin = cfg.realtime.spin_ns;
    let mut timer = LoopTimer::default();
    let mut deadline = rt::now_ns() + 1_000_000;
    let mut last_start = 0u64;
    // --- hot path start: one iteration per tick, no allocation, no lock, no log ---
    while !stop.requested() {
        rt::sleep_until(deadline, spin);
        let start = rt::now_ns();
        drain(hal, ports);
        hal.latch();
        publish(hal, ports);
        let lateness = start.saturating_sub(deadline);
        if lateness > period / 4 {
            hal.counters.late_ticks += 1;
        }
        hal.step();
        let end = rt::now_ns();
        let since = if last_start == 0 {
            0.0
        } else {
            (start - last_start) as f64
        };
        timer.add(end, since, (end - start) as f64, lateness as f64);
        last_start = start;
        status.push(hal, &timer, false);
        deadline += period;
        if end > deadline + MAX_CATCH_UP_NS {
            deadline = end + period;
        }
    }
    // --- hot path end ---
    Ok(())
}

fn run_lockstep(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut StatusPump,
    stop: &Shutdown,
) -> Result<()> {
    let timeout_ns = cfg.drive.lockstep_timeout_ms * 1_000_000;
    let mut timer = LoopTimer::default();
    let mut orphaned = false;
    let mut last_start = 0u64;
    // Sample k goes out as soon as tick k - 1 is integrated, before the answer
    // to k - 1 is in: with a transport delay of at least one tick it does not
    // depend on that answer. So the controller works on k while this loop waits
    // for, latches and integrates the answer to k - 1: two samples in flight,
    // the same samples and commands as one at a time.
    let mut fb = publish(hal, ports);
    while !stop.requested() {
        let k = hal.tick();
        let waited = rt::now_ns();
        let mut republished = 0;
        let epoch = hal.epoch();
        // Wait for the answer to k - 1, which drives tick k: the clock is the
        // slowest participant.
        let limit = if orphaned { ORPHAN_WAIT_NS } else { timeout_ns };
        let mut spins = 0u32;
        loop {
            if k == 0 {
                // Tick 0 is driven by no answer.
                break;
            }
            // The answer first, and nothing else before acting on it: this is
            // the hand-off's critical path (see README "Performance").
            if hal.take_answer(k - 1, || {
                ports.commands.receive().ok().flatten().map(|c| *c)
            }) {
                orphaned = false;
                break;
            }
            spins += 1;
            if !spins.is_multiple_of(CHECK_EVERY) {
                rt::backoff(spins);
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
                fb.wall_ns = now;
                send(&fb, ports);
                republished += 1;
            }
            if now - waited > limit {
                if !orphaned {
                    hal.controller_timeout();
                    orphaned = true;
                }
                break;
            }
            if stop.requested() {
                break;
            }
            // A long wait must not look like a dead HAL to the supervisor.
            status.push(hal, &timer, false);
            rt::backoff(spins);
        }
        let start = rt::now_ns();
        if hal.epoch() != epoch {
            // The answer reset the plant: sample k as it is now replaces the
            // one sent before the reset, which the controller then skips.
            publish(hal, ports);
        }
        // Requests (enable, disable) take effect at a tick boundary.
        drain_requests(hal, ports);
        hal.latch();
        hal.step();
        fb = publish(hal, ports);
        let end = rt::now_ns();
        let since = if last_start == 0 {
            0.0
        } else {
            (start - last_start) as f64
        };
        timer.add(end, since, (end - start) as f64, 0.0);
        last_start = start;
        status.push(hal, &timer, false);
    }
    Ok(())
}
