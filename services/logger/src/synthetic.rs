//! A synthetic cell: publishes every recordable channel at the real cell's
//! rates, for the logger's tests and benchmark (no HAL, controller or plant).
//!
//! Rates as in the contract: telemetry blocks of 20 ticks at 1 kHz (= 20 kHz
//! ticks, consecutive), controller and HAL status at 200 Hz, supervisor state at
//! 20 Hz, reference blocks of 64 samples at 312.5 Hz (20 kHz samples), and an
//! operator request every 500 ms. The telemetry is a circular contour with a
//! decaying then steady contour error and jittered loop timing, so that it
//! compresses like real data and `report` has something to find.

use anyhow::{anyhow, Result};
use cell_readers::taps::logger_node;
use cell_shared::channels::{
    self, tm_flags, ControllerRequestKind, ControllerStatus, HalRequest, HalRequestKind, HalStatus,
    Law, LoopState, ReferenceBlock,
};
use cell_shared::channels::{ControllerRequest, SupervisorState, TelemetryBlock, TELEMETRY_BLOCK};
use cell_shared::ipc::{self, CellNode, Pub};
use cell_shared::rt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Cell tick period [ns] (20 kHz).
pub const TICK_NS: u64 = 50_000;
/// One tick in this many is flagged as an overrun.
pub const OVERRUN_EVERY: u64 = 10_000;

#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub domain: String,
    /// Stop after this many telemetry blocks (counted from the first one sent).
    pub blocks: Option<u64>,
    /// Stop after this long.
    pub seconds: Option<f64>,
    /// Telemetry blocks after which the law switches from IJC to CC.
    pub switch_at_block: Option<u64>,
    /// Publish on a channel only once it has a subscriber, so a test can expect
    /// every sample (a late subscriber would miss the first ones).
    pub wait_for_subscribers: bool,
    /// The reference and request channels appear only after this long.
    pub late_channels: Duration,
}

/// What was published, per channel (telemetry in blocks and ticks).
#[derive(Debug, Clone, Default)]
pub struct Published {
    pub telemetry_blocks: u64,
    pub telemetry_ticks: u64,
    pub controller_status: u64,
    pub hal_status: u64,
    pub supervisor_state: u64,
    pub reference_blocks: u64,
    pub hal_requests: u64,
    pub controller_requests: u64,
    pub overruns: u64,
}

impl Published {
    /// Messages by channel name.
    pub fn by_channel(&self) -> Vec<(&'static str, u64)> {
        vec![
            (channels::TELEMETRY.name, self.telemetry_blocks),
            (channels::CONTROLLER_STATUS.name, self.controller_status),
            (channels::HAL_STATUS.name, self.hal_status),
            (channels::SUPERVISOR_STATE.name, self.supervisor_state),
            (channels::REFERENCE.name, self.reference_blocks),
            (channels::HAL_REQUEST.name, self.hal_requests),
            (channels::CONTROLLER_REQUEST.name, self.controller_requests),
        ]
    }
}

/// Small deterministic noise in [-1, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn has_subscriber<
    T: cell_shared::schema::Payload + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
>(
    node: &CellNode,
    spec: &channels::Spec<T>,
) -> bool {
    ipc::port_counts(node, spec).is_some_and(|(_, subs)| subs > 0)
}

struct Gate {
    ready: bool,
}
impl Gate {
    fn open(&mut self, wait: bool, check: impl FnOnce() -> bool) -> bool {
        if !self.ready {
            self.ready = !wait || check();
        }
        self.ready
    }
}

/// Publishes until `stop`, the block count or the time is reached; returns the counts.
pub fn publish(opts: &SynthOptions, stop: &AtomicBool) -> Result<Published> {
    let node = logger_node(&opts.domain, "synthetic-cell")?;
    let e = |e: ipc::IpcError| anyhow!("{e}");
    let telemetry: Pub<TelemetryBlock> = ipc::publisher(&node, &channels::TELEMETRY).map_err(e)?;
    let ctl: Pub<ControllerStatus> =
        ipc::publisher(&node, &channels::CONTROLLER_STATUS).map_err(e)?;
    let hal: Pub<HalStatus> = ipc::publisher(&node, &channels::HAL_STATUS).map_err(e)?;
    let sup: Pub<SupervisorState> =
        ipc::publisher(&node, &channels::SUPERVISOR_STATE).map_err(e)?;
    let mut late: Option<(Pub<ReferenceBlock>, Pub<HalRequest>, Pub<ControllerRequest>)> = None;
    let mut gates: Vec<Gate> = (0..7).map(|_| Gate { ready: false }).collect();
    let wait = opts.wait_for_subscribers;

    let mut p = Published::default();
    let mut noise = Lcg(0x5eed);
    let pid = std::process::id();
    let start = rt::now_ns();
    let mut tick = 1_000u64; // a cell that has been running a while
    let mut ref_index = 0u64;
    let mut seq = 100u64;
    let mut k = 0u64; // milliseconds since start
    let mut block = TelemetryBlock::default();
    let mut rblock = ReferenceBlock::default();
    loop {
        if stop.load(Ordering::Relaxed)
            || opts.blocks.is_some_and(|n| p.telemetry_blocks >= n)
            || opts
                .seconds
                .is_some_and(|s| (rt::now_ns() - start) as f64 * 1e-9 >= s)
        {
            return Ok(p);
        }
        rt::sleep_until(start + k * 1_000_000, 0);
        let wall = rt::now_ns();
        if late.is_none() && wall - start >= opts.late_channels.as_nanos() as u64 {
            late = Some((
                ipc::publisher(&node, &channels::REFERENCE).map_err(e)?,
                ipc::publisher(&node, &channels::HAL_REQUEST).map_err(e)?,
                ipc::publisher(&node, &channels::CONTROLLER_REQUEST).map_err(e)?,
            ));
        }
        let law_now = if opts
            .switch_at_block
            .is_some_and(|s| p.telemetry_blocks >= s)
        {
            Law::Cc.code()
        } else {
            Law::Ijc.code()
        };

        if gates[0].open(wait, || has_subscriber(&node, &channels::TELEMETRY)) {
            p.overruns += telemetry_block(&mut block, tick, law_now, &mut noise);
            telemetry
                .send_copy(block)
                .map_err(|e| anyhow!("send telemetry: {e:?}"))?;
            tick += TELEMETRY_BLOCK as u64;
            p.telemetry_blocks += 1;
            p.telemetry_ticks += TELEMETRY_BLOCK as u64;
        }
        let now_tick = tick;
        if k.is_multiple_of(5)
            && gates[1].open(wait, || has_subscriber(&node, &channels::CONTROLLER_STATUS))
        {
            let s = ControllerStatus {
                tick: now_tick,
                time_ns: now_tick * TICK_NS,
                wall_ns: wall,
                pid,
                law: law_now,
                state: LoopState::Running.code(),
                ..Default::default()
            };
            ctl.send_copy(s)
                .map_err(|e| anyhow!("send status: {e:?}"))?;
            p.controller_status += 1;
        }
        if k.is_multiple_of(5)
            && gates[2].open(wait, || has_subscriber(&node, &channels::HAL_STATUS))
        {
            let s = HalStatus {
                tick: now_tick,
                time_ns: now_tick * TICK_NS,
                wall_ns: wall,
                pid,
                drives_enabled: 1,
                current_a: [noise.next(), noise.next(), noise.next()],
                ..Default::default()
            };
            hal.send_copy(s)
                .map_err(|e| anyhow!("send status: {e:?}"))?;
            p.hal_status += 1;
        }
        if k.is_multiple_of(50)
            && gates[3].open(wait, || has_subscriber(&node, &channels::SUPERVISOR_STATE))
        {
            let s = SupervisorState {
                tick: now_tick,
                time_ns: now_tick * TICK_NS,
                wall_ns: wall,
                pid,
                state: 2,
                job_id: 1,
                ..Default::default()
            };
            sup.send_copy(s).map_err(|e| anyhow!("send state: {e:?}"))?;
            p.supervisor_state += 1;
        }
        if let Some((reference, hal_req, ctl_req)) = &late {
            // Reference: 64 samples per block at 20 kHz, i.e. a block every 3.2 ms.
            while (ref_index + 64) * TICK_NS <= k * 1_000_000
                && gates[4].open(wait, || has_subscriber(&node, &channels::REFERENCE))
            {
                reference_block(&mut rblock, ref_index);
                reference
                    .send_copy(rblock)
                    .map_err(|e| anyhow!("send reference: {e:?}"))?;
                ref_index += 64;
                p.reference_blocks += 1;
            }
            if k.is_multiple_of(500) && k > 0 {
                seq += 1;
                if (k / 500).is_multiple_of(2) {
                    if gates[5].open(wait, || has_subscriber(&node, &channels::HAL_REQUEST)) {
                        hal_req
                            .send_copy(HalRequest {
                                seq,
                                kind: HalRequestKind::Enable.code(),
                                ..Default::default()
                            })
                            .map_err(|e| anyhow!("send request: {e:?}"))?;
                        p.hal_requests += 1;
                    }
                } else if gates[6].open(wait, || {
                    has_subscriber(&node, &channels::CONTROLLER_REQUEST)
                }) {
                    ctl_req
                        .send_copy(ControllerRequest {
                            seq,
                            kind: ControllerRequestKind::Resync.code(),
                            ..Default::default()
                        })
                        .map_err(|e| anyhow!("send request: {e:?}"))?;
                    p.controller_requests += 1;
                }
            }
        }
        k += 1;
        // Behind by more than 50 ms (the machine is busy): skip ahead instead of
        // bursting, as a paced cell would.
        let behind = rt::now_ns().saturating_sub(start + k * 1_000_000);
        if behind > 50_000_000 {
            k += behind / 1_000_000;
        }
    }
}

/// Fills `block` with the 20 ticks from `tick` on: a circular contour with a
/// decaying then steady error and jittered timing. Returns the overruns flagged.
fn telemetry_block(block: &mut TelemetryBlock, tick: u64, law_now: u32, noise: &mut Lcg) -> u64 {
    let mut overruns = 0;
    block.tick = tick;
    block.time_ns = tick * TICK_NS;
    block.count = TELEMETRY_BLOCK as u32;
    block.lost = 0;
    for (i, s) in block.samples.iter_mut().enumerate() {
        let t = (tick + i as u64) as f64 * TICK_NS as f64 * 1e-9;
        let a = t * std::f64::consts::PI; // one turn in 2 s
        let r = 0.02;
        s.tick = tick + i as u64;
        s.time_ns = s.tick * TICK_NS;
        s.job_id = 1;
        s.ref_index = s.tick;
        s.law = law_now;
        s.segment = channels::Segment::Feed.code();
        s.flags = tm_flags::JOB | tm_flags::CONTOUR;
        if s.tick.is_multiple_of(OVERRUN_EVERY) {
            s.flags |= tm_flags::OVERRUN;
            overruns += 1;
        }
        s.x_ref_m = [r * a.cos(), r * a.sin(), -0.25];
        // A contour error that decays from 100 um to a 5 um ripple.
        let e = 100e-6 * (-t / 0.05).exp()
            + 5e-6 * (1.0 + 0.3 * (40.0 * a).sin())
            + 0.2e-6 * noise.next();
        s.contour_error_m = e.abs();
        s.x_m = [
            (r + e) * a.cos(),
            (r + e) * a.sin(),
            -0.25 + 0.5e-6 * noise.next(),
        ];
        for j in 0..3 {
            let ph = j as f64 * 2.1;
            s.q_rad[j] = 0.4 + 0.1 * (a + ph).sin();
            s.q_ref_rad[j] = s.q_rad[j] + 1e-5 * noise.next();
            s.iq_a[j] = 1.5 * (a + ph).cos() + 0.05 * noise.next();
            s.iq_meas_a[j] = s.iq_a[j] + 0.02 * noise.next();
        }
        s.period_ns = (TICK_NS as f64 + 800.0 * noise.next()) as u32;
        s.compute_ns = (9_000.0 + 1_500.0 * noise.next()) as u32;
        s.lateness_ns = (3_000.0 + 1_000.0 * noise.next()) as u32;
        if s.flags & tm_flags::OVERRUN != 0 {
            s.period_ns = 120_000;
        }
    }
    overruns
}

/// Fills `rblock` with the 64 reference samples from index `first` on.
fn reference_block(rblock: &mut ReferenceBlock, first: u64) {
    rblock.tick = first;
    rblock.time_ns = first * TICK_NS;
    rblock.job_id = 1;
    rblock.count = 64;
    for (i, s) in rblock.samples.iter_mut().enumerate() {
        let t = (first + i as u64) as f64 * TICK_NS as f64 * 1e-9;
        s.index = first + i as u64;
        s.time_ns = s.index * TICK_NS;
        s.x_m = [
            0.02 * (t * std::f64::consts::PI).cos(),
            0.02 * (t * std::f64::consts::PI).sin(),
            -0.25,
        ];
        s.flags = channels::ref_flags::CONTOUR;
        s.segment = channels::Segment::Feed.code();
    }
}
