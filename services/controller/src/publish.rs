//! The telemetry thread: packs the loop's samples into blocks and publishes
//! them, the status and the snapshots a shadow takes up. A shadow's ticks
//! (`tm_flags::SHADOW`) go to `SHADOW_TELEMETRY`, the live ones to
//! `TELEMETRY`, never mixed in one block. It owns the publishers, so a logger attaching (which
//! makes a publisher's next send set up a connection) costs this thread,
//! never the loop. It may stall (a logger attaching, the machine busy)
//! without the loop noticing; a stall of seconds fills the ring and samples
//! are counted lost.

use anyhow::Result;
use cell_shared::channels::{
    self, tm_flags, ClockMode, ControllerSnapshot, ControllerStatus, LoopState, TelemetryBlock,
    TelemetrySample, TELEMETRY_BLOCK,
};
use cell_shared::ipc::{self, Pub};
use cell_shared::rt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// The thread looks for new samples this often. Each wake-up takes a core
/// from the other work of the machine, so it comes rarely: 40 samples (two
/// blocks) in realtime, about 30 blocks in lockstep.
const POLL: std::time::Duration = std::time::Duration::from_millis(2);
/// Its longest sleep while nothing comes (an idle lockstep cell ticks at
/// `cell.lockstep_idle_hz`). The ring holds `cell_controller::TELEMETRY_RING`
/// samples, 160 ms of the fastest lockstep job: a job that starts during the
/// sleep fills a third of it.
const POLL_IDLE: std::time::Duration = std::time::Duration::from_millis(50);

/// The loop's end of the telemetry thread.
pub struct Telemetry {
    pub samples: rtrb::Producer<TelemetrySample>,
    pub snapshots: rtrb::Producer<ControllerSnapshot>,
    /// Samples the ring had no room for.
    pub lost: Arc<AtomicU64>,
}

/// What the thread reads from the loop.
pub struct Inbox {
    pub samples: rtrb::Consumer<TelemetrySample>,
    pub snapshots: rtrb::Consumer<ControllerSnapshot>,
    pub status: rtrb::Consumer<ControllerStatus>,
    pub lost: Arc<AtomicU64>,
}

/// Runs until the loop's rings are dropped and drained.
pub fn run(inbox: Inbox, follower: rt::Follower) {
    if let Err(e) = publish(inbox, follower) {
        tracing::error!("telemetry thread: {e:#}");
    }
}

fn publish(mut inbox: Inbox, mut follower: rt::Follower) -> Result<()> {
    let node = ipc::node("cell-controller-telemetry", false)?;
    let telemetry = Sinks {
        live: ipc::publisher(&node, &channels::TELEMETRY)?,
        shadow: ipc::publisher(&node, &channels::SHADOW_TELEMETRY)?,
    };
    let snapshots: Pub<ControllerSnapshot> = ipc::publisher(&node, &channels::SNAPSHOT)?;
    let status: Pub<ControllerStatus> = ipc::publisher(&node, &channels::CONTROLLER_STATUS)?;
    let mut blocks = Blocks::default();
    let mut sched_logged = None;
    let mut poll = rt::PollSleep::new(POLL, POLL_IDLE);
    loop {
        while let Ok(s) = inbox.snapshots.pop() {
            let _ = snapshots.send_copy(s);
        }
        let moved = blocks.send(&mut inbox, &telemetry, BLOCKS_PER_PASS);
        if let Some(s) = cell_shared::status::newest(&mut inbox.status) {
            if s.state == LoopState::Running.code() {
                let sched = (s.clock, s.loop_cpu, s.loop_nice, s.fifo, s.slice_us);
                if sched_logged != Some(sched) {
                    sched_logged = Some(sched);
                    // Said here: the loop thread does not log.
                    let applied = rt::Applied {
                        cpu: s.loop_cpu,
                        nice: s.loop_nice,
                        fifo: s.fifo,
                        slice_us: s.slice_us,
                    };
                    tracing::info!(
                        clock = ClockMode::try_from(s.clock).map_or("unknown", ClockMode::name),
                        "loop thread: {}",
                        applied.text()
                    );
                }
                if let Some(applied) = follower.follow(s.clock) {
                    tracing::info!("telemetry thread: {}", applied.text());
                }
            }
            let _ = status.send_copy(s);
        }
        let samples = &inbox.samples;
        if samples.is_abandoned() && samples.is_empty() && inbox.status.is_empty() {
            return Ok(());
        }
        if !moved || samples.slots() < TELEMETRY_BLOCK {
            poll.sleep(moved);
        }
    }
}

/// Blocks sent before the status gets its turn. A thread that gets too little
/// CPU to keep up with the telemetry would otherwise drain forever and never
/// publish a status, and the supervisor would take the controller for dead
/// (seen beside a browser rendering in software on two cores). 50 blocks are
/// 50 ms of telemetry.
const BLOCKS_PER_PASS: usize = 50;

/// Where blocks go: the live controller's ticks and a shadow's.
struct Sinks {
    live: Pub<TelemetryBlock>,
    shadow: Pub<TelemetryBlock>,
}

fn is_shadow(s: &TelemetrySample) -> bool {
    s.flags & tm_flags::SHADOW != 0
}

/// Packs samples into blocks.
#[derive(Default)]
struct Blocks {
    reported_lost: u64,
    remainder_waiting: bool,
}

impl Blocks {
    /// Sends what is waiting as blocks, at most `max_blocks`; returns whether
    /// any went out. Full blocks only, so that a subscriber's buffer of blocks
    /// holds as many ticks as it can; a remainder goes out once it has waited
    /// one poll (a live viewer sees it within two).
    fn send(&mut self, inbox: &mut Inbox, sinks: &Sinks, max_blocks: usize) -> bool {
        let tm = &mut inbox.samples;
        let mut moved = false;
        let flush = std::mem::replace(&mut self.remainder_waiting, false);
        let mut sent = 0;
        while sent < max_blocks && tm.slots() > 0 {
            // The run of samples of one role at the head, up to a block.
            let (n, shadow, role_ends) = {
                let Ok(chunk) = tm.read_chunk(tm.slots().min(TELEMETRY_BLOCK)) else {
                    break;
                };
                let (a, b) = chunk.as_slices();
                let shadow = is_shadow(&a[0]);
                let n = a
                    .iter()
                    .chain(b)
                    .take_while(|s| is_shadow(s) == shadow)
                    .count();
                (n, shadow, n < a.len() + b.len())
            };
            if n < TELEMETRY_BLOCK && !flush && !role_ends {
                break;
            }
            sent += 1;
            let publisher = if shadow { &sinks.shadow } else { &sinks.live };
            let Ok(chunk) = tm.read_chunk(n) else {
                break;
            };
            let Ok(mut sample) = ipc::loan_block(publisher, chunk.as_slices().into()) else {
                break;
            };
            chunk.commit_all();
            let b: &mut TelemetryBlock = sample.payload_mut();
            b.count = n as u32;
            b.tick = b.samples[0].tick;
            b.time_ns = b.samples[0].time_ns;
            let total_lost = inbox.lost.load(Ordering::Relaxed);
            b.lost = (total_lost - self.reported_lost).min(u32::MAX as u64) as u32;
            self.reported_lost = total_lost;
            let _ = sample.send();
            moved = true;
            if n < TELEMETRY_BLOCK && !role_ends {
                break;
            }
        }
        self.remainder_waiting = tm.slots() > 0;
        moved
    }
}
