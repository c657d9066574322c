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

#[derive(Default)]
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

/// One gate per channel: open once the channel may be published on.
#[derive(Default)]
struct Gates {
    telemetry: Gate,
    controller_status: Gate,
    hal_status: Gate,
    supervisor_state: Gate,
    reference: Gate,
    hal_request: Gate,
    controller_request: Gate,
}

/// The synthetic cell's publishers.
struct Ports {
    node: CellNode,
    telemetry: Pub<TelemetryBlock>,
    ctl: Pub<ControllerStatus>,
    hal: Pub<HalStatus>,
    sup: Pub<SupervisorState>,
    /// Opened after `SynthOptions::late_channels`.
    late: Option<LatePorts>,
}

struct LatePorts {
    reference: Pub<ReferenceBlock>,
    hal_req: Pub<HalRequest>,
    ctl_req: Pub<ControllerRequest>,
}

fn ipc_error(e: ipc::IpcError) -> anyhow::Error {
    anyhow!("{e}")
}

impl Ports {
    fn open(domain: &str) -> Result<Ports> {
        let node = logger_node(domain, "synthetic-cell")?;
        Ok(Ports {
            telemetry: ipc::publisher(&node, &channels::TELEMETRY).map_err(ipc_error)?,
            ctl: ipc::publisher(&node, &channels::CONTROLLER_STATUS).map_err(ipc_error)?,
            hal: ipc::publisher(&node, &channels::HAL_STATUS).map_err(ipc_error)?,
            sup: ipc::publisher(&node, &channels::SUPERVISOR_STATE).map_err(ipc_error)?,
            late: None,
            node,
        })
    }

    /// Opens the late channels once `elapsed_ns` since the start reaches `after`.
    fn open_late(&mut self, elapsed_ns: u64, after: Duration) -> Result<()> {
        if self.late.is_none() && elapsed_ns >= after.as_nanos() as u64 {
            self.late = Some(LatePorts {
                reference: ipc::publisher(&self.node, &channels::REFERENCE).map_err(ipc_error)?,
                hal_req: ipc::publisher(&self.node, &channels::HAL_REQUEST).map_err(ipc_error)?,
                ctl_req: ipc::publisher(&self.node, &channels::CONTROLLER_REQUEST)
                    .map_err(ipc_error)?,
            });
        }
        Ok(())
    }

    fn has_subscriber<
        T: cell_shared::schema::Payload + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
    >(
        &self,
        spec: &channels::Spec<T>,
    ) -> bool {
        ipc::port_counts(&self.node, spec).is_some_and(|(_, subs)| subs > 0)
    }
}

/// The synthetic cell from one millisecond to the next. Its buffers are
/// made once, so a millisecond allocates nothing.
struct Cell {
    p: Published,
    gates: Gates,
    wait: bool,
    noise: Lcg,
    pid: u32,
    start: u64,
    tick: u64,
    ref_index: u64,
    seq: u64,
    /// Milliseconds since start.
    k: u64,
    block: TelemetryBlock,
    rblock: ReferenceBlock,
}

/// Publishes until `stop`, the block count or the time is reached; returns the counts.
pub fn publish(opts: &SynthOptions, stop: &AtomicBool) -> Result<Published> {
    let mut ports = Ports::open(&opts.domain)?;
    let mut cell = Cell::new(opts.wait_for_subscribers);
    loop {
        if cell.done(opts, stop) {
            return Ok(cell.p);
        }
        rt::sleep_until(cell.start + cell.k * 1_000_000, 0);
        let wall = rt::now_ns();
        ports.open_late(wall - cell.start, opts.late_channels)?;
        cell.millisecond(&ports, opts, wall)?;
        cell.next_millisecond();
    }
}

impl Cell {
    fn new(wait: bool) -> Cell {
        Cell {
            p: Published::default(),
            gates: Gates::default(),
            wait,
            noise: Lcg(0x5eed),
            pid: std::process::id(),
            start: rt::now_ns(),
            tick: 1_000, // a cell that has been running a while
            ref_index: 0,
            seq: 100,
            k: 0,
            block: TelemetryBlock::default(),
            rblock: ReferenceBlock::default(),
        }
    }

    /// Stopped, or the block count or the time reached.
    fn done(&self, opts: &SynthOptions, stop: &AtomicBool) -> bool {
        stop.load(Ordering::Relaxed)
            || opts.blocks.is_some_and(|n| self.p.telemetry_blocks >= n)
            || opts
                .seconds
                .is_some_and(|s| (rt::now_ns() - self.start) as f64 * 1e-9 >= s)
    }

    /// One millisecond: a telemetry block, the statuses and the state at
    /// their rates, then on the late channels the references due and a
    /// request every 500 ms.
    fn millisecond(&mut self, ports: &Ports, opts: &SynthOptions, wall: u64) -> Result<()> {
        let law_now = if opts
            .switch_at_block
            .is_some_and(|s| self.p.telemetry_blocks >= s)
        {
            Law::Cc.code()
        } else {
            Law::Ijc.code()
        };
        self.send_telemetry(ports, law_now)?;
        self.send_statuses(ports, law_now, wall)?;
        if let Some(late) = &ports.late {
            self.send_references(ports, late)?;
            self.send_request(ports, late)?;
        }
        Ok(())
    }

    fn send_telemetry(&mut self, ports: &Ports, law_now: u32) -> Result<()> {
        if self
            .gates
            .telemetry
            .open(self.wait, || ports.has_subscriber(&channels::TELEMETRY))
        {
            self.p.overruns +=
                telemetry_block(&mut self.block, self.tick, law_now, &mut self.noise);
            ports
                .telemetry
                .send_copy(self.block)
                .map_err(|e| anyhow!("send telemetry: {e:?}"))?;
            self.tick += TELEMETRY_BLOCK as u64;
            self.p.telemetry_blocks += 1;
            self.p.telemetry_ticks += TELEMETRY_BLOCK as u64;
        }
        Ok(())
    }

    /// Controller and HAL status every 5 ms, supervisor state every 50 ms.
    fn send_statuses(&mut self, ports: &Ports, law_now: u32, wall: u64) -> Result<()> {
        let (k, now_tick, pid, wait) = (self.k, self.tick, self.pid, self.wait);
        let g = &mut self.gates;
        if k.is_multiple_of(5)
            && g.controller_status
                .open(wait, || ports.has_subscriber(&channels::CONTROLLER_STATUS))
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
            ports
                .ctl
                .send_copy(s)
                .map_err(|e| anyhow!("send status: {e:?}"))?;
            self.p.controller_status += 1;
        }
        if k.is_multiple_of(5)
            && g.hal_status
                .open(wait, || ports.has_subscriber(&channels::HAL_STATUS))
        {
            let noise = &mut self.noise;
            let s = HalStatus {
                tick: now_tick,
                time_ns: now_tick * TICK_NS,
                wall_ns: wall,
                pid,
                drives_enabled: 1,
                current_a: [noise.next(), noise.next(), noise.next()],
                ..Default::default()
            };
            ports
                .hal
                .send_copy(s)
                .map_err(|e| anyhow!("send status: {e:?}"))?;
            self.p.hal_status += 1;
        }
        if k.is_multiple_of(50)
            && g.supervisor_state
                .open(wait, || ports.has_subscriber(&channels::SUPERVISOR_STATE))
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
            ports
                .sup
                .send_copy(s)
                .map_err(|e| anyhow!("send state: {e:?}"))?;
            self.p.supervisor_state += 1;
        }
        Ok(())
    }

    /// Reference: 64 samples per block at 20 kHz, i.e. a block every 3.2 ms.
    fn send_references(&mut self, ports: &Ports, late: &LatePorts) -> Result<()> {
        while (self.ref_index + 64) * TICK_NS <= self.k * 1_000_000
            && self
                .gates
                .reference
                .open(self.wait, || ports.has_subscriber(&channels::REFERENCE))
        {
            reference_block(&mut self.rblock, self.ref_index);
            late.reference
                .send_copy(self.rblock)
                .map_err(|e| anyhow!("send reference: {e:?}"))?;
            self.ref_index += 64;
            self.p.reference_blocks += 1;
        }
        Ok(())
    }

    /// Every 500 ms a request, to the HAL and the controller in turn.
    fn send_request(&mut self, ports: &Ports, late: &LatePorts) -> Result<()> {
        let k = self.k;
        if !(k.is_multiple_of(500) && k > 0) {
            return Ok(());
        }
        self.seq += 1;
        let seq = self.seq;
        if (k / 500).is_multiple_of(2) {
            if self
                .gates
                .hal_request
                .open(self.wait, || ports.has_subscriber(&channels::HAL_REQUEST))
            {
                late.hal_req
                    .send_copy(HalRequest {
                        seq,
                        kind: HalRequestKind::Enable.code(),
                        ..Default::default()
                    })
                    .map_err(|e| anyhow!("send request: {e:?}"))?;
                self.p.hal_requests += 1;
            }
        } else if self.gates.controller_request.open(self.wait, || {
            ports.has_subscriber(&channels::CONTROLLER_REQUEST)
        }) {
            late.ctl_req
                .send_copy(ControllerRequest {
                    seq,
                    kind: ControllerRequestKind::Resync.code(),
                    ..Default::default()
                })
                .map_err(|e| anyhow!("send request: {e:?}"))?;
            self.p.controller_requests += 1;
        }
        Ok(())
    }

    /// On to the next millisecond. Behind by more than 50 ms (the machine is
    /// busy): skip ahead instead of bursting, as a paced cell would.
    fn next_millisecond(&mut self) {
        self.k += 1;
        let behind = rt::now_ns().saturating_sub(self.start + self.k * 1_000_000);
        if behind > 50_000_000 {
            self.k += behind / 1_000_000;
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
