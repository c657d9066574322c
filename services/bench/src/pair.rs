//! The lockstep hand-off with the cell's own code paths, instrumented.
//!
//! In the running cell two samples are in flight (the HAL publishes sample
//! k + 1 before the answer to k is in), so a sample often waits in the
//! controller's queue and no round trip shows (see docs/performance.md).
//! This pair runs the same pieces with one sample in flight, in two processes
//! of this binary, in a private domain:
//!
//! - HAL side (a thread of this process): the real `cell_hal::hal::Hal` tick
//!   logic and `Plant`, the cell's `FEEDBACK`/`COMMAND`/`HAL_REQUEST`
//!   channels opened with `cell_shared::ipc`, the lockstep wait (the answer
//!   first; requests and the clock every `CHECK_EVERY` polls, the HAL's
//!   `REPUBLISH_AT_NS`) with `rt::backoff`. One change: the plant step runs
//!   after the answer arrived instead of while waiting, and is timed on its
//!   own, so the round trip is visible.
//! - controller side (child): the real `Cycle` on the default job, the cell's
//!   `FEEDBACK`/`COMMAND`/`REFERENCE`/`CONTROLLER_REQUEST` channels, the
//!   controller loop's lockstep receive (first sample), the answer sent
//!   before the tick's record (`Cycle::answer`, then `Cycle::record`), the
//!   request poll and reference fill after the answer, and `rt::backoff`
//!   wait. The reference blocks come from memory (the supervisor is not part
//!   of the hand-off); the empty reference channel is still polled.
//!
//! Per tick: out = sample handed to the transport to the controller holding
//! it (copied out, released); ctl = controller holding it to its command
//! sent; back = command sent to the HAL holding it (copied out, released);
//! hand-off = out + back (the round trip without the controller's work).
//!
//! The baseline runs in the same two processes, interleaved: blocks of `BLOCK`
//! pair ticks alternate with blocks of `BLOCK` raw ping-pong round trips
//! (`raw::Ping` / `raw::Pong`, bare iceoryx2 services of the same payloads,
//! no cell code). On these VMs the host moves the two vCPUs between faster
//! and slower placements every few tenths of a second (the ping-pong's median
//! jumps between about 0.4, 1.4 and 3.5 us); blocks of a few milliseconds put
//! both sides of the figure on the same placements.

use crate::compute;
// `STOP` ends the controller side and `SWITCH` sends it to a raw block, on
// the cell's FEEDBACK as on the raw ping-pong's channel.
use crate::raw::{self, PingPong, Served, STOP, SWITCH};
use crate::stats::Summary;
use anyhow::{anyhow, bail, Context, Result};
use cell_controller::cycle::Cycle;
use cell_hal::hal::{Hal, CHECK_EVERY, REPUBLISH_AT_NS};
use cell_hal::plant::Plant;
use cell_shared::channels::{
    self, ControllerRequest, CurrentCommand, HalFeedback, HalRequest, HalRequestKind,
    ReferenceBlock,
};
use cell_shared::config::{CellConfig, ClockMode, Law};
use cell_shared::ipc::{self, Pub, Sub};
use cell_shared::rt;
use std::io::Write;
use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

/// Pair ticks, and raw round trips, per block.
pub const BLOCK: usize = 500;
/// Blocks of each kind run before the recorded ones.
const WARMUP_BLOCKS: usize = 4;

/// Per-tick figures of the pair [ns], and the raw ping-pong interleaved with it.
#[derive(Debug, Default)]
pub struct PairRun {
    pub handoff: Vec<u64>,
    pub out: Vec<u64>,
    pub back: Vec<u64>,
    pub ctl: Vec<u64>,
    pub rtt: Vec<u64>,
    /// The plant step the real HAL overlaps with the controller's turn.
    pub plant_step: Vec<u64>,
    /// Wall time of the pair's ticks, without the raw blocks.
    pub wall_s: f64,
    /// The raw ping-pong blocks, between the pair's.
    pub raw: PingPong,
    /// Per block: the pair's hand-off median over the raw blocks' next to it.
    pub block_ratio: Vec<f64>,
}

impl PairRun {
    /// Appends another run's ticks and blocks (runs of one figure).
    pub fn extend(&mut self, other: PairRun) {
        self.handoff.extend(other.handoff);
        self.out.extend(other.out);
        self.back.extend(other.back);
        self.ctl.extend(other.ctl);
        self.rtt.extend(other.rtt);
        self.plant_step.extend(other.plant_step);
        self.wall_s += other.wall_s;
        self.raw.extend(other.raw);
        self.block_ratio.extend(other.block_ratio);
    }
}

/// Runs `blocks` recorded blocks of `BLOCK` pair ticks, each followed by
/// `BLOCK` raw round trips, after `WARMUP_BLOCKS` unrecorded ones.
pub fn run(cfg: &CellConfig, config_path: &Path, domain: &str, blocks: usize) -> Result<PairRun> {
    let dir = std::env::temp_dir().join(format!("cell-bench-pair-{domain}"));
    std::fs::create_dir_all(&dir)?;
    let rec = dir.join("controller.bin");
    let child = spawn_controller(config_path, domain, &rec)?;
    let cfg2 = cfg.clone();
    let d = domain.to_string();
    let total = blocks + WARMUP_BLOCKS;
    let hal_side = std::thread::Builder::new()
        .name("bench-pair-hal".into())
        .spawn(move || hal_side(&cfg2, &d, total))?;
    let hal = hal_side
        .join()
        .map_err(|_| anyhow!("the HAL side panicked"))?;
    let peer = reap(child);
    cell_shared::ipc::remove_domain(domain);
    let (hal, raws, wall_s) = hal.with_context(|| format!("the hand-off pair failed; {peer}"))?;
    let bytes =
        std::fs::read(&rec).with_context(|| format!("the controller side's record ({peer})"));
    let _ = std::fs::remove_dir_all(&dir);
    let ctl = controller_record(&bytes?);
    let r = matched(&hal, raws, &ctl, wall_s);
    let ticks = blocks * BLOCK;
    if r.handoff.len() < ticks / 2 || r.raw.handoff.len() < ticks / 2 {
        bail!(
            "the pair matched only {} of {ticks} ticks and {} raw round trips",
            r.handoff.len(),
            r.raw.handoff.len()
        );
    }
    Ok(r)
}

/// The controller side, a child process of this binary writing its record to `rec`.
fn spawn_controller(config_path: &Path, domain: &str, rec: &Path) -> Result<Child> {
    let exe = std::env::current_exe()?;
    std::process::Command::new(exe)
        .args(["peer", "controller", "--domain", domain, "--config"])
        .arg(config_path)
        .arg("--out")
        .arg(rec)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .spawn()
        .context("starting the controller side")
}

/// Waits up to 5 s for the controller side to exit, else kills it; how it ended.
fn reap(mut child: Child) -> String {
    let t0 = Instant::now();
    let mut exit = None;
    while exit.is_none() && t0.elapsed() < Duration::from_secs(5) {
        exit = child.try_wait().ok().flatten();
        std::thread::sleep(Duration::from_millis(10));
    }
    if exit.is_none() {
        let _ = child.kill();
        let _ = child.wait();
    }
    match exit {
        Some(s) if s.success() => "the controller side exited cleanly".to_string(),
        Some(s) => format!("the controller side ended with {s}"),
        None => "the controller side did not exit and was killed".to_string(),
    }
}

/// Per tick: the controller's receipt and send [ns], from [`write_record`]'s file.
type ControllerRecord = std::collections::HashMap<u64, (u64, u64)>;

fn controller_record(bytes: &[u8]) -> ControllerRecord {
    let mut ctl = ControllerRecord::with_capacity(bytes.len() / 24);
    for c in bytes.chunks_exact(24) {
        let v = |i: usize| u64::from_le_bytes(c[i * 8..i * 8 + 8].try_into().unwrap());
        ctl.insert(v(0), (v(1), v(2)));
    }
    ctl
}

/// The HAL side's ticks matched with the controller's, block by block past
/// the warm-up, each block's ratio against the raw block after it.
fn matched(hal: &HalRecord, raws: Vec<PingPong>, ctl: &ControllerRecord, wall_s: f64) -> PairRun {
    let mut r = PairRun {
        wall_s,
        ..Default::default()
    };
    let median = |v: &[u64]| Summary::of_u64(v).median;
    for (block, raw) in hal.chunks(BLOCK).zip(raws).skip(WARMUP_BLOCKS) {
        let n = r.handoff.len();
        for &(k, t_pub, t_seen, step) in block {
            let Some(&(t_rx, t_tx)) = ctl.get(&k) else {
                continue;
            };
            if t_rx < t_pub || t_tx < t_rx || t_seen < t_tx {
                continue;
            }
            r.out.push(t_rx - t_pub);
            r.back.push(t_seen - t_tx);
            r.ctl.push(t_tx - t_rx);
            r.handoff.push((t_rx - t_pub) + (t_seen - t_tx));
            r.rtt.push(t_seen - t_pub);
            r.plant_step.push(step);
        }
        if r.handoff.len() > n && !raw.handoff.is_empty() {
            r.block_ratio
                .push(median(&r.handoff[n..]) / median(&raw.handoff));
        }
        r.raw.extend(raw);
    }
    r
}

/// Per tick: (tick, sample stamp, answer seen, plant step) [ns].
type HalRecord = Vec<(u64, u64, u64, u64)>;

/// The HAL side's ports and tick logic.
struct HalSide {
    hal: Hal,
    feedback: Pub<HalFeedback>,
    commands: Sub<CurrentCommand>,
    requests: Sub<HalRequest>,
}

impl HalSide {
    /// One lockstep tick as the HAL's wait does it: the answer first;
    /// requests and the clock every `CHECK_EVERY` polls, the sample again at
    /// `REPUBLISH_AT_NS`; requests again at the tick boundary. Then the plant
    /// step, timed on its own.
    fn tick(&mut self, out: &mut HalRecord) -> Result<()> {
        let HalSide {
            hal,
            feedback,
            commands,
            requests,
        } = self;
        let drain_requests = |hal: &mut Hal| {
            while let Ok(Some(r)) = requests.receive() {
                hal.on_request(&r);
            }
        };
        hal.latch(cell_hal::pacer::TickStart::default());
        let k = hal.tick();
        // Stamped as the sample goes to the transport, as the raw ping does.
        let mut fb = hal.feedback(0);
        let t_pub = rt::now_ns();
        fb.wall_ns = t_pub;
        ipc::send(feedback, fb);
        let mut sent = t_pub;
        let mut republished = 0;
        let mut spins = 0u32;
        // The answer's receipt (copied out, released), before the HAL acts on it.
        let mut t_seen = 0;
        let mut next = || {
            let c = commands.receive().ok().flatten().map(|c| *c);
            if c.is_some() {
                t_seen = rt::now_ns();
            }
            c
        };
        while hal.take_answer(k, &mut next) == cell_hal::hal::Answer::Waiting {
            spins += 1;
            if !spins.is_multiple_of(CHECK_EVERY) {
                rt::backoff(spins);
                continue;
            }
            drain_requests(hal);
            let now = rt::now_ns();
            if REPUBLISH_AT_NS
                .get(republished)
                .is_some_and(|&at| now - t_pub > at)
            {
                fb.wall_ns = now;
                ipc::send(feedback, fb);
                sent = now;
                republished += 1;
            }
            if now - t_pub > 10_000_000_000 {
                bail!("the controller side did not answer tick {k} within 10 s");
            }
            rt::backoff(spins);
        }
        let answered = rt::now_ns();
        drain_requests(hal);
        hal.step();
        let stepped = rt::now_ns();
        // A republished sample carries a later stamp: the round trip starts there.
        out.push((k, sent, t_seen, stepped - answered));
        Ok(())
    }

    /// A sample with `fault` set and no tick: `SWITCH` or `STOP` for the controller side.
    fn signal(&self, fault: u32) {
        ipc::send(
            &self.feedback,
            HalFeedback {
                fault,
                tick: u64::MAX,
                ..Default::default()
            },
        );
    }
}

/// The HAL side and the raw ping-pong's initiating side, block after block.
fn hal_side(
    cfg: &CellConfig,
    domain: &str,
    blocks: usize,
) -> Result<(HalRecord, Vec<PingPong>, f64)> {
    let node = crate::raw::node(domain, "bench-pair-hal")?;
    let plant = Plant::new(cfg).map_err(|e| anyhow!("building the plant: {e}"))?;
    let mut side = HalSide {
        hal: Hal::new(cfg, plant, ClockMode::Lockstep),
        feedback: ipc::publisher(&node, &channels::FEEDBACK)?,
        commands: ipc::subscriber(&node, &channels::COMMAND, None)?,
        requests: ipc::subscriber(&node, &channels::HAL_REQUEST, None)?,
    };
    side.hal.on_request(&HalRequest {
        seq: 1,
        kind: HalRequestKind::Enable.code(),
        ..Default::default()
    });
    let mut ping = raw::Ping::open(&node)?;
    // As the HAL in lockstep: no pinned CPU, no FIFO.
    let _ = rt::prepare(cfg.realtime.lock_memory);
    // The controller side starts in a raw block, which the handshake reaches.
    ping.handshake()?;
    ping.release(SWITCH);
    let mut out: HalRecord = Vec::with_capacity(blocks * BLOCK);
    let mut raws = Vec::with_capacity(blocks);
    let mut wall_s = 0.0;
    for _ in 0..blocks {
        let t_block = Instant::now();
        for _ in 0..BLOCK {
            side.tick(&mut out)?;
        }
        wall_s += t_block.elapsed().as_secs_f64();
        side.signal(SWITCH);
        let mut r = PingPong::default();
        // One round more: the first answer of a block gives no figure.
        ping.rounds(BLOCK + 1, 0, Duration::from_secs(10), &mut r);
        if r.lost > 0 {
            bail!("the controller side stopped answering the raw ping-pong");
        }
        ping.release(SWITCH);
        raws.push(r);
    }
    for _ in 0..5 {
        side.signal(STOP);
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok((out, raws, wall_s))
}

/// The controller side's ports, `Cycle` and job.
struct Controller {
    cfg: CellConfig,
    node: raw::RawNode,
    feedback: Sub<HalFeedback>,
    command: Pub<CurrentCommand>,
    reference: Sub<ReferenceBlock>,
    requests: Sub<ControllerRequest>,
    law: Law,
    cycle: Cycle,
    blocks: Vec<ReferenceBlock>,
}

impl Controller {
    fn open(domain: &str, config: &Path) -> Result<Controller> {
        let cfg = CellConfig::load(config)?;
        let node = crate::raw::node(domain, "bench-pair-ctl")?;
        let feedback = ipc::subscriber(&node, &channels::FEEDBACK, None)?;
        let command = ipc::publisher(&node, &channels::COMMAND)?;
        let reference = ipc::subscriber(&node, &channels::REFERENCE, None)?;
        let requests = ipc::subscriber(&node, &channels::CONTROLLER_REQUEST, None)?;
        let law: Law = cfg.controller.law;
        let cycle = Cycle::new(&cfg, law)?;
        let blocks = compute::blocks(&compute::default_job(&cfg)?, 1);
        Ok(Controller {
            cfg,
            node,
            feedback,
            command,
            reference,
            requests,
            law,
            cycle,
            blocks,
        })
    }
}

/// The controller's reference fill: the channel (empty here), then the job.
fn fill(
    cycle: &mut Cycle,
    next_block: &mut usize,
    reference: &Sub<ReferenceBlock>,
    blocks: &[ReferenceBlock],
) {
    while cycle.has_room_for_block() {
        if let Ok(Some(b)) = reference.receive() {
            let _ = cycle.take_block(&b);
        } else if *next_block < blocks.len() {
            let _ = cycle.take_block(&blocks[*next_block]);
            *next_block += 1;
        } else {
            break;
        }
    }
}

/// The controller side (runs in the child process).
pub fn controller_side(domain: &str, config: &Path, out: &Path) -> Result<()> {
    let Controller {
        cfg,
        node,
        feedback,
        command,
        reference,
        requests,
        law,
        mut cycle,
        blocks,
    } = Controller::open(domain, config)?;
    let mut next_block = 0usize;
    // As the controller in lockstep: FIFO only comes with a realtime HAL.
    let _ = rt::prepare(cfg.realtime.lock_memory);
    let mut rec: Vec<(u64, u64, u64)> = Vec::with_capacity(1 << 18);
    let mut last_tick: Option<u64> = None;
    let mut last_command = CurrentCommand::default();
    let mut spins = 0u32;
    let mut last_fb = Instant::now();
    fill(&mut cycle, &mut next_block, &reference, &blocks);
    let mut pong = raw::Pong::open(&node, "spin")?;
    // The handshake and the HAL side's go come in a raw block.
    if pong.serve()? == Served::Stopped {
        return Ok(());
    }
    loop {
        let mut newest = None;
        // As the controller in lockstep: act on the first sample.
        if let Ok(Some(s)) = feedback.receive() {
            newest = Some(*s);
        }
        let Some(fb) = newest else {
            spins += 1;
            rt::backoff(spins);
            if spins.is_multiple_of(1024) && last_fb.elapsed() > Duration::from_secs(20) {
                bail!("no feedback for 20 s; the bench went away");
            }
            continue;
        };
        if fb.fault == STOP {
            break;
        }
        if fb.fault == SWITCH {
            if pong.serve()? == Served::Stopped {
                break;
            }
            last_fb = Instant::now();
            continue;
        }
        if last_tick == Some(fb.tick) {
            ipc::send(&command, last_command);
            continue;
        }
        spins = 0;
        let t_rx = rt::now_ns();
        last_fb = Instant::now();
        last_tick = Some(fb.tick);
        let mut c = cycle.answer(&fb);
        // The HAL applies only the answers of the controller it adopted.
        c.pid = std::process::id();
        ipc::send(&command, c);
        last_command = c;
        let t_tx = rt::now_ns();
        std::hint::black_box(cycle.record());
        rec.push((fb.tick, t_rx, t_tx));
        // As the controller: requests and reference after the answer.
        while let Ok(Some(_)) = requests.receive() {}
        if cycle.stream().job_done && cycle.stream().buffered == 0 {
            // Job over: start it again (the RESET sample resets the plant).
            cycle = Cycle::new(&cfg, law)?;
            next_block = 0;
        }
        fill(&mut cycle, &mut next_block, &reference, &blocks);
    }
    write_record(out, &rec)
}

/// Per tick: tick, receipt and send [ns], little-endian, for [`controller_record`].
fn write_record(out: &Path, rec: &[(u64, u64, u64)]) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(out)?);
    for (k, a, b) in rec {
        f.write_all(&k.to_le_bytes())?;
        f.write_all(&a.to_le_bytes())?;
        f.write_all(&b.to_le_bytes())?;
    }
    f.flush()?;
    Ok(())
}
