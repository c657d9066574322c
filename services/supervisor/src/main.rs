//! cell-supervisor: jobs, the cell's state machine and the operator's commands.
//!
//! Story: parse args, load config, open channels and the RPC server, then every
//! millisecond: read health, record telemetry, stream references ahead of the
//! controller, advance the state machine, answer operator requests. Nothing here
//! is on the 20 kHz path; the controller never waits for this process (except in
//! lockstep, where the clock is virtual).

mod report;
mod serve;
mod shadow;

use anyhow::{Context, Result};
use cell_shared::channels::{
    self, ControllerRequest, ControllerRequestKind, ControllerStatus, HalRequest, HalRequestKind,
    HalStatus, LoopState, ReaderStatus, ReferenceBlock, SupervisorState, TelemetryBlock, REF_BLOCK,
    REF_IN_FLIGHT,
};
use cell_shared::config::{CellConfig, ClockMode, Law};
use cell_shared::doorbell::{Pulse, Side};
use cell_shared::ipc::{self, CellNode, Pub, RpcActive, RpcServer, Sub};
use cell_shared::kinematics::Delta;
use cell_shared::process::{self, ProcState, Process};
use cell_shared::rpc::{
    self, CellState, CellStatus, HalInfo, JobReport, Liveness, Processes, Request, Response,
    RunRequest,
};
use cell_shared::stopline::{Stop, StopLine};
use cell_supervisor::machine::{Gone, Health, Machine};
use cell_supervisor::plan::{self, Planned};
use cell_supervisor::readers::Readers;
use cell_supervisor::stats::JobRecorder;
use clap::Parser;
use iceoryx2::port::update_connections::UpdateConnections;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// A loop whose pulse and status both stopped this long ago is taken as
/// dead; a status older than `LATE_STATUS` with the pulse moving is late.
const ALIVE_WINDOW: Duration = Duration::from_millis(500);
const LATE_STATUS: Duration = Duration::from_millis(100);
/// How long a controller request may wait for its acknowledgement.
const ACK_TIMEOUT: Duration = Duration::from_secs(2);
const CYCLE: Duration = Duration::from_millis(1);
/// The longest cycle of an idle lockstep cell's supervisor: nothing to
/// stream or wait for, its loops tick at `cell.lockstep_idle_hz`, and an
/// operator's request rings it awake (`Side::Operator`).
const IDLE_CYCLE: Duration = Duration::from_millis(100);
/// The longest cycle while a lockstep job runs with nothing else under way.
/// Its reference is `REF_IN_FLIGHT` samples ahead and this supervisor's
/// telemetry buffer holds as many ticks, each about 80 ms of a job at 20x,
/// so a slower cycle keeps up; on two CPUs each wake-up of this process
/// preempts one of the loops and stalls the tick chain. An operator's
/// request rings it awake (`Side::Operator`).
const LOCKSTEP_JOB_CYCLE: Duration = Duration::from_millis(5);
/// Dead nodes (crashed clients) are cleaned up this often. A sweep reads
/// every node's details (a file each): at once a second it was about half
/// of an idle supervisor's CPU. A client that finds the RPC's slots taken
/// sweeps first itself (`RpcClient::connect`), so this is only tidying.
const CLEANUP_PERIOD: Duration = Duration::from_secs(10);
/// How long the HAL and controller have to show up after the supervisor starts.
const STARTUP_GRACE: Duration = Duration::from_secs(5);
const STATE_PERIOD: Duration = Duration::from_millis(50);
/// Finished job reports kept for `cellctl run --wait` and `cellctl job`.
const KEEP_REPORTS: usize = 32;

#[derive(Parser, Debug)]
#[command(
    name = "cell-supervisor",
    version,
    about = "Jobs, state machine and operator commands of the cell"
)]
struct Args {
    /// Cell config file (default: $CELL_CONFIG, ./config/cell.toml, then
    /// config/cell.toml above the binaries).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Do not enable the drives when the cell first comes up healthy.
    #[arg(long)]
    no_auto_enable: bool,
}

struct Ports {
    reference: Pub<ReferenceBlock>,
    /// The same blocks, kept for a shadow controller that comes late.
    history: Pub<ReferenceBlock>,
    hal_req: Pub<HalRequest>,
    ctl_req: Pub<ControllerRequest>,
    state: Pub<SupervisorState>,
    telemetry: Sub<TelemetryBlock>,
    ctl_status: Sub<ControllerStatus>,
    hal_status: Sub<HalStatus>,
    reader_status: Sub<ReaderStatus>,
    rpc: RpcServer,
}

/// A job being streamed.
struct Running {
    planned: Planned,
    recorder: JobRecorder,
    sent: usize,
    consumed_base: u64,
    /// The controller's refusal count when the job began: a refusal of this
    /// job's id after it is the controller's verdict on this job.
    rejected_base: u64,
    /// The HAL's hand-overs and rollbacks when the job began, and why each
    /// rollback since happened.
    swaps_base: (u64, u64),
    rollback_reasons: Vec<String>,
}

/// A job waiting for the controller to confirm the requested law.
struct Starting {
    planned: Planned,
    seq: u64,
    since: Instant,
}

/// A run request being planned in a worker thread.
struct Planning {
    job_id: u64,
    law: Option<Law>,
    worker: std::thread::JoinHandle<Result<Planned, String>>,
    since: Instant,
}

/// A plan not ready after this long is given up [s].
const PLAN_TIMEOUT: Duration = Duration::from_secs(10);

/// A clock change waiting for the HAL to carry it out.
struct PendingClock {
    seq: u64,
    clock: ClockMode,
    reply: RpcActive,
    since: Instant,
}

/// An enable sent to the HAL, answered once its status shows the outcome:
/// a `cellctl run` straight after the answer finds the drives on.
struct Enabling {
    seq: u64,
    since: Instant,
    reply: RpcActive,
}

struct PendingSwitch {
    seq: u64,
    law: Law,
    reply: RpcActive,
    since: Instant,
}

struct Supervisor {
    cfg: CellConfig,
    delta: Delta,
    ports: Ports,
    machine: Machine,
    hal: Option<(HalStatus, Instant)>,
    readers: Readers,
    ctl: Option<(ControllerStatus, Instant)>,
    /// The loops' pulse (the doorbell's ring counts).
    pulse: Pulse,
    domain: String,
    /// Statuses that came late (older than `LATE_STATUS` at arrival), HAL
    /// then controller.
    late_statuses: [u64; 2],
    last_x_m: Option<[f64; 3]>,
    running: Option<Running>,
    starting: Option<Starting>,
    switches: Vec<PendingSwitch>,
    clock_change: Option<PendingClock>,
    /// The tick of the last finished job's last sample: a controller status
    /// older than it may still count that job's samples as buffered.
    finished_at_tick: u64,
    /// The run request being planned, and where its answer goes.
    planning: Option<(Planning, RpcActive)>,
    reports: BTreeMap<u64, JobReport>,
    seq: u64,
    next_job: u64,
    auto_enable: bool,
    requests_rejected: u64,
    last_state_pub: Instant,
    started: Instant,
    /// An enable request the HAL has not acknowledged yet.
    enabling: Option<Enabling>,
    /// Keeps this process off the loops' CPUs while the clock is realtime.
    sched: cell_shared::rt::Follower,
    /// Abort and disable, outside the RPC's client limit.
    stop_line: Option<StopLine>,
    /// The config file the cell was started with (its plant).
    config_file: String,
    /// A shadow controller beside the live one, and hand-overs.
    shadow: shadow::Shadow,
    /// Telemetry held back while a hand-over may reorder it, with when it came.
    held_telemetry: Vec<(Box<TelemetryBlock>, Instant)>,
    /// The tick after the last telemetry sample taken in.
    next_telemetry_tick: Option<u64>,
}

fn main() -> ExitCode {
    cell_shared::process::init_logging();
    Process::Supervisor.exit(run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    let session = cell_shared::group::lead_own_session();
    let config = cell_shared::locate::find(args.config.as_deref(), false)?;
    let cfg = CellConfig::load(&config)?;
    let layout = cell_shared::rt::RoleCpus::new(cfg.realtime.placement, cfg.realtime.loop_cpu);
    let sched = cell_shared::rt::Follower::new(&cfg.realtime, &layout);
    // Our own SIGINT/SIGTERM flag: iceoryx2's `node.wait` also ends on a
    // signal that only interrupted the sleep (SIGSTOP then SIGCONT), and a
    // supervisor that was merely stopped must carry on.
    let shutdown = cell_shared::rt::Shutdown::install();
    let node = ipc::node(Process::Supervisor.name(), false)?;
    let ports = Ports::open(&node)?;
    tracing::info!(domain = %ipc::domain()?, "cell-supervisor up; {session}");
    let mut sup = Supervisor::new(cfg, &config, ports, sched, !args.no_auto_enable)?;
    sup.run_until(&shutdown, &node);
    tracing::info!("cell-supervisor stopped");
    Ok(())
}

impl Ports {
    fn open(node: &CellNode) -> Result<Ports> {
        // The RPC server first: a second supervisor is refused it before it
        // publishes anything.
        let rpc = ipc::rpc_server(node)?;
        Ok(Ports {
            rpc,
            reference: ipc::publisher(node, &channels::REFERENCE)?,
            history: ipc::publisher(node, &channels::REFERENCE_HISTORY)?,
            hal_req: ipc::publisher(node, &channels::HAL_REQUEST)?,
            ctl_req: ipc::publisher(node, &channels::CONTROLLER_REQUEST)?,
            state: ipc::publisher(node, &channels::SUPERVISOR_STATE)?,
            telemetry: ipc::subscriber(node, &channels::TELEMETRY, None)?,
            ctl_status: ipc::subscriber(node, &channels::CONTROLLER_STATUS, None)?,
            hal_status: ipc::subscriber(node, &channels::HAL_STATUS, None)?,
            reader_status: ipc::subscriber(node, &channels::READER_STATUS, None)?,
        })
    }
}

impl Supervisor {
    fn new(
        cfg: CellConfig,
        config: &Path,
        ports: Ports,
        sched: cell_shared::rt::Follower,
        auto_enable: bool,
    ) -> Result<Supervisor> {
        Ok(Supervisor {
            delta: Delta::new(&cfg.geometry),
            // Absolute, so that a tool in another directory finds the same file
            // (`cell_shared::locate`).
            config_file: std::fs::canonicalize(config)
                .unwrap_or_else(|_| config.to_owned())
                .display()
                .to_string(),
            cfg,
            ports,
            machine: Machine::default(),
            hal: None,
            readers: Readers::default(),
            ctl: None,
            pulse: Pulse::new(),
            domain: ipc::domain()?,
            late_statuses: [0; 2],
            last_x_m: None,
            running: None,
            starting: None,
            switches: Vec::new(),
            clock_change: None,
            finished_at_tick: 0,
            planning: None,
            reports: BTreeMap::new(),
            seq: seed_seq(),
            next_job: 1,
            auto_enable,
            requests_rejected: 0,
            last_state_pub: Instant::now(),
            started: Instant::now(),
            enabling: None,
            sched,
            stop_line: Some(StopLine::bind(&ipc::domain()?).context("binding the stop line")?),
            shadow: shadow::Shadow::default(),
            held_telemetry: Vec::new(),
            next_telemetry_tick: None,
        })
    }

    /// Cycles until a shutdown is asked for: every `CYCLE` while busy, at
    /// rest up to `IDLE_CYCLE` or until an operator's request rings.
    fn run_until(&mut self, shutdown: &cell_shared::rt::Shutdown, node: &CellNode) {
        let mut last_cleanup = Instant::now();
        while !shutdown.requested() {
            // Read before the cycle looks for requests: one sent during it ends
            // the rest at once.
            let seen = self.pulse.bell().map(|b| b.rings(Side::Operator));
            self.cycle();
            if last_cleanup.elapsed() > CLEANUP_PERIOD {
                // Frees the RPC client slots of crashed operator tools.
                last_cleanup = Instant::now();
                let _ = node.try_cleanup_dead_nodes();
            }
            let (longest, rung) = self.next_cycle();
            match (rung, self.pulse.bell(), seen) {
                (true, Some(b), Some(seen)) => b.sleep(Side::Operator, seen, longest),
                _ => std::thread::sleep(longest),
            }
        }
    }
}

/// What became of a loop process that is not alive, from its last pid.
fn gone(pid: Option<u32>) -> Gone {
    let Some(pid) = pid.filter(|p| *p != 0) else {
        return Gone::Silent;
    };
    match process::proc_state(pid) {
        ProcState::Gone => Gone::Exited(pid),
        ProcState::Stopped => Gone::Stopped(pid),
        ProcState::Running => Gone::Hung(pid),
    }
}

/// Request sequence numbers start from the clock so that a restarted supervisor
/// never reuses one the controller already acknowledged.
fn seed_seq() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_micros() as u64)
}

impl Supervisor {
    fn cycle(&mut self) {
        self.read_status();
        self.tend_shadow();
        let health = self.health();
        // At start the others may not have published yet: that is not a fault.
        let starting_up =
            (self.hal.is_none() || self.ctl.is_none()) && self.started.elapsed() < STARTUP_GRACE;
        // After an enable, the HAL's latched fault stays in its status until it
        // has carried the request out.
        self.answer_enable();
        if !starting_up && self.enabling.is_none() && self.machine.update(&health) {
            tracing::warn!(reason = %self.machine.reason, "cell fault");
            // A cell in fault has its drives off: a HAL that was stalled
            // takes this in when it runs again, before it moves anything.
            self.hal_request(HalRequestKind::Disable);
            self.fail_job(&format!("fault: {}", self.machine.reason));
        }
        if self.auto_enable && health.problem().is_none() {
            if !health.drives_enabled {
                self.hal_request(HalRequestKind::Enable);
                tracing::info!("cell healthy: drives enabled");
            }
            self.auto_enable = false;
        }
        self.record_telemetry();
        self.heed_the_controller();
        self.start_when_acknowledged();
        self.stream();
        self.answer_switches();
        self.answer_clock_change();
        self.finish_planning();
        self.serve_stop_line();
        self.serve();
        self.publish_state();
    }

    fn read_status(&mut self) {
        let now = Instant::now();
        let wall = cell_shared::rt::now_ns();
        self.pulse.look(&self.domain, wall);
        // Resting, this supervisor itself looks only every `IDLE_CYCLE`.
        let slack = if self.at_rest() {
            IDLE_CYCLE
        } else {
            Duration::ZERO
        };
        let late_ns = (LATE_STATUS + slack).as_nanos() as u64;
        let late = |sent_ns: u64| wall.saturating_sub(sent_ns) > late_ns;
        while let Ok(Some(s)) = self.ports.hal_status.receive() {
            if late(s.wall_ns) {
                self.late_statuses[0] += 1;
            }
            self.hal = Some((*s, now));
        }
        if let Some((h, _)) = &self.hal {
            if let Some(applied) = self.sched.follow(h.clock) {
                tracing::info!("supervisor: {}", applied.text());
            }
        }
        while let Ok(Some(s)) = self.ports.ctl_status.receive() {
            if late(s.wall_ns) {
                self.late_statuses[1] += 1;
            }
            self.take_controller_status(*s, now);
        }
        while let Ok(Some(s)) = self.ports.reader_status.receive() {
            self.readers.take(*s);
        }
        self.readers.forget_silent(wall);
    }

    /// A loop is alive while its pulse or its status moves: the pulse is
    /// the loop thread's own, the status a helper thread's, which a busy
    /// machine may make late without anything being wrong with the loop.
    fn health(&self) -> Health {
        let now = cell_shared::rt::now_ns();
        let window = ALIVE_WINDOW.as_nanos() as u64;
        let beating = |side| self.pulse.silent_ns(side, now).is_some_and(|s| s < window);
        let alive = |t: &Instant, side| t.elapsed() < ALIVE_WINDOW || beating(side);
        let hal = self
            .hal
            .as_ref()
            .filter(|(_, t)| alive(t, Side::Hal))
            .map(|(s, _)| s);
        let ctl = self
            .ctl
            .as_ref()
            .filter(|(_, t)| alive(t, Side::Controller))
            .map(|(s, _)| s);
        Health {
            hal_alive: hal.is_some(),
            controller_alive: ctl.is_some(),
            hal_gone: match hal {
                Some(_) => Gone::Silent,
                None => gone(self.hal.as_ref().map(|(s, _)| s.pid)),
            },
            controller_gone: match ctl {
                Some(_) => Gone::Silent,
                None => gone(self.ctl.as_ref().map(|(s, _)| s.pid)),
            },
            hal_fault: hal.map_or(0, |h| h.fault),
            drives_enabled: hal.is_some_and(|h| h.drives_enabled != 0),
            controller_state: ctl.and_then(|c| LoopState::try_from(c.state).ok()),
        }
    }

    /// The HAL's clock, once its status has said which.
    fn clock(&self) -> Option<ClockMode> {
        self.hal
            .as_ref()
            .and_then(|(h, _)| ClockMode::try_from(h.clock).ok())
    }

    fn clock_name(&self) -> &'static str {
        self.clock().map_or("unknown", ClockMode::name)
    }

    /// The live controller's telemetry, in tick order. Around a hand-over
    /// two processes publish it, and the former live one's last block may
    /// come after the new one's first: a block after a gap waits up to
    /// `shadow::REORDER_HOLD` for the blocks before it.
    fn record_telemetry(&mut self) {
        while let Ok(Some(b)) = self.ports.telemetry.receive() {
            if !self.shadow_reordering() && self.held_telemetry.is_empty() {
                self.take_telemetry(&b);
            } else {
                self.held_telemetry.push((Box::new(*b), Instant::now()));
            }
        }
        self.held_telemetry.sort_by_key(|(b, _)| b.tick);
        while let Some((b, at)) = self.held_telemetry.first() {
            let gap = self.next_telemetry_tick.is_some_and(|t| b.tick > t);
            if gap && at.elapsed() < shadow::REORDER_HOLD {
                break;
            }
            let (b, _) = self.held_telemetry.remove(0);
            self.take_telemetry(&b);
        }
    }

    fn take_telemetry(&mut self, b: &TelemetryBlock) {
        let n = (b.count as usize).min(b.samples.len());
        if let Some(last) = b.samples[..n].last() {
            self.last_x_m = Some(last.x_m);
            self.next_telemetry_tick = Some(last.tick + 1);
        }
        let Some(run) = self.running.as_mut() else {
            return;
        };
        let mut finished = false;
        for s in &b.samples[..n] {
            if run.recorder.add(s) {
                finished = true;
                self.finished_at_tick = s.tick;
            }
        }
        if run.recorder.segment != channels::Segment::Approach.code() && run.recorder.seen > 0 {
            self.machine.job_moving();
        }
        if finished {
            self.finish_job();
        }
    }

    /// The controller's verdict on the running job: it refused its reference,
    /// or gave it up when its reference stopped coming. Either ends the job
    /// here too, with the reason, instead of streaming into a job the
    /// controller no longer runs.
    fn heed_the_controller(&mut self) {
        let (Some(run), Some((ctl, _))) = (self.running.as_ref(), self.ctl.as_ref()) else {
            return;
        };
        let id = run.planned.job_id;
        let why = if ctl.refused_job_id == id && ctl.ref_rejected > run.rejected_base {
            format!(
                "the controller refused the job's reference: {}",
                channels::Refusal::describe_code(ctl.refusal)
            )
        } else if ctl.given_up_job_id == id {
            "the controller gave the job up: its reference stopped coming for longer than it \
             waits (was the supervisor stopped?)"
                .to_string()
        } else {
            return;
        };
        tracing::warn!(job = id, "{why}");
        self.fail_job(&why);
        self.machine.job_aborted();
    }

    fn finish_job(&mut self) {
        let Some(run) = self.running.take() else {
            return;
        };
        let p = &run.planned;
        let law = run.recorder.controller();
        let mut summary = run
            .recorder
            .summary(&law, p.feed_m_s, &p.name, self.clock_name());
        let swaps = self.shadow_swaps();
        summary.handovers = swaps.0.saturating_sub(run.swaps_base.0);
        summary.rollbacks = swaps.1.saturating_sub(run.swaps_base.1);
        summary.rollback_reasons = run.rollback_reasons;
        tracing::info!(
            job = run.recorder.job_id,
            mean_um = summary.mean_contour_error_m * 1e6,
            max_um = summary.max_contour_error_m * 1e6,
            "job done"
        );
        self.machine.job_finished();
        self.keep(JobReport {
            job_id: run.recorder.job_id,
            state: self.machine.state,
            finished: true,
            progress: run.recorder.progress,
            total: run.recorder.total,
            summary: Some(summary),
            error: None,
        });
    }

    fn fail_job(&mut self, why: &str) {
        if let Some(s) = self.starting.take() {
            self.keep(failed(
                s.planned.job_id,
                0,
                s.planned.samples.len() as u64,
                self.machine.state,
                why,
            ));
        }
        if let Some(run) = self.running.take() {
            self.controller_request(ControllerRequestKind::Abort, 0);
            let r = failed(
                run.recorder.job_id,
                run.recorder.progress,
                run.recorder.total,
                self.machine.state,
                why,
            );
            self.keep(r);
        }
    }

    fn keep(&mut self, r: JobReport) {
        self.reports.insert(r.job_id, r);
        while self.reports.len() > KEEP_REPORTS {
            self.reports.pop_first();
        }
    }

    fn start_when_acknowledged(&mut self) {
        let Some(st) = self.starting.as_ref() else {
            return;
        };
        let acked = self.ctl.as_ref().is_some_and(|(c, _)| c.ack_seq >= st.seq);
        if acked {
            let st = self.starting.take().unwrap_or_else(|| unreachable!());
            self.begin(st.planned);
        } else if st.since.elapsed() > ACK_TIMEOUT {
            let st = self.starting.take().unwrap_or_else(|| unreachable!());
            self.keep(failed(
                st.planned.job_id,
                0,
                st.planned.samples.len() as u64,
                self.machine.state,
                "controller did not confirm the switch",
            ));
        }
    }

    fn begin(&mut self, planned: Planned) {
        let consumed_base = self.ctl.as_ref().map_or(0, |(c, _)| c.ref_consumed);
        let rejected_base = self.ctl.as_ref().map_or(0, |(c, _)| c.ref_rejected);
        let recorder = JobRecorder::new(planned.job_id, planned.samples.len() as u64);
        self.machine.job_started();
        self.running = Some(Running {
            planned,
            recorder,
            sent: 0,
            consumed_base,
            rejected_base,
            swaps_base: self.shadow_swaps(),
            rollback_reasons: Vec::new(),
        });
        self.stream();
    }

    /// Sends reference blocks while the controller has room for them, each
    /// also into the history a shadow rebuilds the live ring from.
    fn stream(&mut self) {
        // A shadow that subscribed since gets the history now.
        let _ = self.ports.history.update_connections();
        let Some(run) = self.running.as_mut() else {
            return;
        };
        let consumed = self
            .ctl
            .as_ref()
            .map_or(0, |(c, _)| c.ref_consumed)
            .saturating_sub(run.consumed_base);
        let samples = &run.planned.samples;
        let sent_before = run.sent;
        while run.sent < samples.len() {
            let in_flight = run.sent as u64 - consumed.min(run.sent as u64);
            let n = REF_BLOCK.min(samples.len() - run.sent);
            if in_flight + n as u64 > REF_IN_FLIGHT as u64 {
                break;
            }
            let part = &samples[run.sent..run.sent + n];
            let header = |b: &mut ReferenceBlock| {
                b.job_id = run.planned.job_id;
                b.count = n as u32;
                b.tick = part[0].index;
                b.time_ns = part[0].time_ns;
            };
            let Ok(mut sample) = ipc::loan_block(&self.ports.reference, [part, &[]]) else {
                break;
            };
            header(sample.payload_mut());
            if let Ok(mut kept) = ipc::loan_block(&self.ports.history, [part, &[]]) {
                header(kept.payload_mut());
                let _ = kept.send();
            }
            if sample.send().is_err() {
                break;
            }
            run.sent += n;
        }
        let started = sent_before == 0 && run.sent > 0;
        if started {
            self.wake_loops();
        }
    }

    /// A lockstep cell with nothing under way: no job, no start, no plan,
    /// no switch, clock change or enable waiting for its answer.
    fn at_rest(&self) -> bool {
        self.running.is_none() && self.only_streaming()
    }

    /// A lockstep cell with nothing under way but a running job, if any.
    fn only_streaming(&self) -> bool {
        self.clock() == Some(ClockMode::Lockstep)
            && self.starting.is_none()
            && self.planning.is_none()
            && self.switches.is_empty()
            && self.clock_change.is_none()
            && self.enabling.is_none()
            && !self.shadow.handover_pending()
    }

    /// How long the next cycle may wait, and whether an operator's ring
    /// ends the wait.
    fn next_cycle(&self) -> (Duration, bool) {
        if self.at_rest() {
            (IDLE_CYCLE, true)
        } else if self.only_streaming() {
            (LOCKSTEP_JOB_CYCLE, true)
        } else {
            (CYCLE, false)
        }
    }

    fn hal_request(&mut self, kind: HalRequestKind) -> u64 {
        self.send_hal_request(kind, 0)
    }

    fn hal_request_clock(&mut self, clock: ClockMode) -> u64 {
        self.send_hal_request(HalRequestKind::SetClock, clock.code())
    }

    fn send_hal_request(&mut self, kind: HalRequestKind, clock: u32) -> u64 {
        self.send_hal(HalRequest {
            kind: kind.code(),
            clock,
            ..HalRequest::default()
        })
    }

    /// Sends `req` with the next sequence number, which it returns.
    fn send_hal(&mut self, req: HalRequest) -> u64 {
        self.seq += 1;
        let _ = self.ports.hal_req.send_copy(HalRequest {
            seq: self.seq,
            ..req
        });
        self.wake_loops();
        self.seq
    }

    fn controller_request(&mut self, kind: ControllerRequestKind, law: u32) -> u64 {
        self.seq += 1;
        let _ = self.ports.ctl_req.send_copy(ControllerRequest {
            tick: 0,
            time_ns: 0,
            seq: self.seq,
            kind: kind.code(),
            law,
        });
        self.wake_loops();
        self.seq
    }

    /// Ends a resting lockstep HAL's pause: the loops take up what was just
    /// sent at their next tick, not at the next idle one.
    fn wake_loops(&self) {
        if let Some(b) = self.pulse.bell() {
            b.ring(Side::Supervisor);
        }
    }
}

fn failed(job_id: u64, progress: u64, total: u64, state: CellState, why: &str) -> JobReport {
    JobReport {
        job_id,
        state,
        finished: true,
        progress,
        total,
        summary: None,
        error: Some(why.to_string()),
    }
}
