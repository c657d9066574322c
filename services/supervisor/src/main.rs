//! cell-supervisor: jobs, the cell's state machine and the operator's commands.
//!
//! Story: parse args, load config, open channels and the RPC server, then every
//! millisecond: read health, record telemetry, stream references ahead of the
//! controller, advance the state machine, answer operator requests. Nothing here
//! is on the 20 kHz path; the controller never waits for this process (except in
//! lockstep, where the clock is virtual).

mod shadow;

use anyhow::{Context, Result};
use cell_shared::channels::{
    self, ControllerRequest, ControllerRequestKind, ControllerStatus, HalRequest, HalRequestKind,
    HalStatus, LoopState, ReaderStatus, ReferenceBlock, SupervisorState, TelemetryBlock, REF_BLOCK,
    REF_IN_FLIGHT,
};
use cell_shared::config::{CellConfig, ClockMode, Law};
use cell_shared::doorbell::{Pulse, Side};
use cell_shared::ipc::{self, Pub, RpcActive, RpcServer, Sub};
use cell_shared::kinematics::Delta;
use cell_shared::process::Process;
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
use std::path::PathBuf;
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
/// Dead nodes (crashed clients) are cleaned up this often.
const CLEANUP_PERIOD: Duration = Duration::from_secs(1);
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
    enabling: Option<(u64, Instant)>,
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
    // The RPC server first: a second supervisor is refused it before it
    // publishes anything.
    let rpc = ipc::rpc_server(&node)?;
    let ports = Ports {
        rpc,
        reference: ipc::publisher(&node, &channels::REFERENCE)?,
        history: ipc::publisher(&node, &channels::REFERENCE_HISTORY)?,
        hal_req: ipc::publisher(&node, &channels::HAL_REQUEST)?,
        ctl_req: ipc::publisher(&node, &channels::CONTROLLER_REQUEST)?,
        state: ipc::publisher(&node, &channels::SUPERVISOR_STATE)?,
        telemetry: ipc::subscriber(&node, &channels::TELEMETRY, None)?,
        ctl_status: ipc::subscriber(&node, &channels::CONTROLLER_STATUS, None)?,
        hal_status: ipc::subscriber(&node, &channels::HAL_STATUS, None)?,
        reader_status: ipc::subscriber(&node, &channels::READER_STATUS, None)?,
    };
    tracing::info!(domain = %ipc::domain()?, "cell-supervisor up; {session}");
    let mut sup = Supervisor {
        delta: Delta::new(&cfg.geometry),
        // Absolute, so that a tool in another directory finds the same file
        // (`cell_shared::locate`).
        config_file: std::fs::canonicalize(&config)
            .unwrap_or_else(|_| config.clone())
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
        auto_enable: !args.no_auto_enable,
        requests_rejected: 0,
        last_state_pub: Instant::now(),
        started: Instant::now(),
        enabling: None,
        sched,
        stop_line: Some(StopLine::bind(&ipc::domain()?).context("binding the stop line")?),
        shadow: shadow::Shadow::default(),
        held_telemetry: Vec::new(),
        next_telemetry_tick: None,
    };
    let mut last_cleanup = Instant::now();
    while !shutdown.requested() {
        // Read before the cycle looks for requests: one sent during it ends
        // the rest at once.
        let seen = sup.pulse.bell().map(|b| b.rings(Side::Operator));
        sup.cycle();
        if last_cleanup.elapsed() > CLEANUP_PERIOD {
            // Frees the RPC client slots of crashed operator tools.
            last_cleanup = Instant::now();
            let _ = node.try_cleanup_dead_nodes();
        }
        match (sup.at_rest(), sup.pulse.bell(), seen) {
            (true, Some(b), Some(seen)) => b.sleep(Side::Operator, seen, IDLE_CYCLE),
            (true, ..) => std::thread::sleep(IDLE_CYCLE),
            (false, ..) => std::thread::sleep(CYCLE),
        }
    }
    tracing::info!("cell-supervisor stopped");
    Ok(())
}

/// What became of a loop process that is not alive, from its last pid.
fn gone(pid: Option<u32>) -> Gone {
    let Some(pid) = pid.filter(|p| *p != 0) else {
        return Gone::Silent;
    };
    // The state is the field after the parenthesised command name.
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => Gone::Exited(pid),
        Ok(stat) => match stat
            .rsplit_once(')')
            .and_then(|(_, r)| r.trim().chars().next())
        {
            Some('T' | 't') => Gone::Stopped(pid),
            Some('Z' | 'X') | None => Gone::Exited(pid),
            Some(_) => Gone::Hung(pid),
        },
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
        if let Some((seq, since)) = self.enabling {
            let done = self.hal.as_ref().is_some_and(|(h, _)| h.ack_seq >= seq);
            if done || since.elapsed() > ACK_TIMEOUT {
                self.enabling = None;
            }
        }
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
            let Ok(mut sample) = self.ports.reference.loan() else {
                break;
            };
            let b = sample.payload_mut();
            b.samples[..n].copy_from_slice(&samples[run.sent..run.sent + n]);
            b.job_id = run.planned.job_id;
            b.count = n as u32;
            b.tick = samples[run.sent].index;
            b.time_ns = samples[run.sent].time_ns;
            let _ = self.ports.history.send_copy(*b);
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

    fn answer_switches(&mut self) {
        let ctl = self.ctl.as_ref().map(|(c, _)| *c);
        let mut i = 0;
        while i < self.switches.len() {
            let p = &self.switches[i];
            let response = match ctl {
                Some(c) if c.ack_seq >= p.seq => Some(if c.ack_ok != 0 && c.law == p.law.code() {
                    Response::Switched {
                        controller: p.law.name().into(),
                        tick: c.switch_tick,
                    }
                } else if c.ack_seq > p.seq {
                    // The controller answers the newest request only: a later
                    // switch reached it first.
                    let by = self
                        .switches
                        .iter()
                        .find(|q| q.seq == c.ack_seq)
                        .map_or("a later request".to_string(), |q| {
                            format!("a switch to {} (request {})", q.law.name(), q.seq)
                        });
                    Response::Error(format!(
                        "the switch to {} (request {}) was superseded by {by} before it took effect; the law is {}",
                        p.law.name(),
                        p.seq,
                        Law::try_from(c.law).map_or("unknown", |l| l.name())
                    ))
                } else {
                    Response::Error(format!(
                        "the controller refused the switch to {}",
                        p.law.name()
                    ))
                }),
                _ if p.since.elapsed() > ACK_TIMEOUT => Some(Response::Error(
                    "the controller did not confirm the switch in time".into(),
                )),
                _ => None,
            };
            match response {
                Some(r) => {
                    let p = self.switches.swap_remove(i);
                    reply(&p.reply, &r);
                }
                None => i += 1,
            }
        }
    }

    fn answer_clock_change(&mut self) {
        let Some(p) = self.clock_change.as_ref() else {
            return;
        };
        let hal = self.hal.as_ref().map(|(h, _)| *h);
        let response = match hal {
            Some(h) if h.ack_seq >= p.seq && h.clock == p.clock.code() => {
                Response::Done(format!("clock is {} from tick {}", p.clock.name(), h.tick))
            }
            _ if p.since.elapsed() > ACK_TIMEOUT => {
                Response::Error("the HAL did not confirm the clock change in time".into())
            }
            _ => return,
        };
        if let Some(p) = self.clock_change.take() {
            reply(&p.reply, &response);
        }
    }

    fn change_clock(&mut self, name: &str) -> Result<(u64, ClockMode), String> {
        let clock: ClockMode = name.parse()?;
        if self.starting.is_some() || self.running.is_some() {
            return Err(
                "a job is running: the clock changes between jobs (`cellctl abort` stops it)"
                    .into(),
            );
        }
        if self.clock_change.is_some() {
            return Err("a clock change is already in progress".into());
        }
        if !self.health().hal_alive {
            return Err("the HAL is not running".into());
        }
        Ok((self.hal_request_clock(clock), clock))
    }

    fn serve(&mut self) {
        while let Ok(Some(req)) = self.ports.rpc.receive() {
            let decoded = rpc::decode::<Request>(req.payload());
            let response = match decoded {
                Err(e) => {
                    self.requests_rejected += 1;
                    Some(Response::Error(format!("request rejected: {e}")))
                }
                Ok(Request::Switch { controller }) => match self.switch(&controller) {
                    Ok((seq, law)) => {
                        self.switches.push(PendingSwitch {
                            seq,
                            law,
                            reply: req,
                            since: Instant::now(),
                        });
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::Run(r)) => match self.start_planning(r) {
                    Ok(p) => {
                        self.planning = Some((p, req));
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::ShadowStart(r)) => Some(match self.shadow_start(r) {
                    Ok(info) => Response::Shadow(info),
                    Err(e) => Response::Error(e),
                }),
                Ok(Request::ShadowStop) => Some(match self.shadow_stop() {
                    Ok(m) => Response::Done(m),
                    Err(e) => Response::Error(e),
                }),
                // The answer goes out once the HAL swapped (`answer_handover`).
                Ok(Request::Handover { rollback }) => match self.can_hand_over(rollback) {
                    Ok(()) => {
                        self.handover(rollback, req);
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::Clock { clock }) => match self.change_clock(&clock) {
                    Ok((seq, clock)) => {
                        self.clock_change = Some(PendingClock {
                            seq,
                            clock,
                            reply: req,
                            since: Instant::now(),
                        });
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(r) => Some(self.handle(r)),
            };
            if let Some(r) = response {
                reply(&req, &r);
            }
        }
    }

    fn handle(&mut self, req: Request) -> Response {
        match req {
            Request::Status => Response::Status(self.status()),
            Request::Run(_) => Response::Error("internal: handled elsewhere".into()),
            Request::Job { job_id } => match self.job_report(job_id) {
                Some(r) => Response::Job(r),
                None => Response::Error(format!("no job {job_id} in this supervisor's memory")),
            },
            Request::Enable => match self.machine.enable(&self.health()) {
                Ok(()) => {
                    let seq = self.hal_request(HalRequestKind::Enable);
                    self.enabling = Some((seq, Instant::now()));
                    self.controller_request(ControllerRequestKind::Resync, 0);
                    Response::Done(
                        "drives enabled; the controller holds the current position".into(),
                    )
                }
                Err(e) => Response::Error(e),
            },
            Request::Disable => Response::Done(self.disable()),
            Request::Abort => match self.abort() {
                Ok(m) => Response::Done(m),
                Err(e) => Response::Error(e),
            },
            Request::Switch { .. }
            | Request::Clock { .. }
            | Request::ShadowStart(_)
            | Request::ShadowStop
            | Request::Handover { .. } => Response::Error("internal: handled elsewhere".into()),
        }
    }

    fn disable(&mut self) -> String {
        self.fail_job("drives disabled by operator");
        self.machine.job_aborted();
        self.hal_request(HalRequestKind::Disable);
        "drives disabled".into()
    }

    fn abort(&mut self) -> Result<String, String> {
        if self.running.is_none() && self.starting.is_none() && self.planning.is_none() {
            return Err("no job is running".into());
        }
        if let Some((p, answer)) = self.planning.take() {
            reply(
                &answer,
                &Response::Error(format!(
                    "job {} aborted by operator while planned",
                    p.job_id
                )),
            );
        }
        self.fail_job("aborted by operator");
        self.machine.job_aborted();
        Ok("job aborted; the controller holds position".into())
    }

    /// Abort and disable from the stop line (`cellctl abort|disable`).
    fn serve_stop_line(&mut self) {
        let Some(line) = self.stop_line.take() else {
            return;
        };
        line.poll(|stop| match stop {
            Stop::Abort => self.abort(),
            Stop::Disable => Ok(self.disable()),
        });
        self.stop_line = Some(line);
    }

    fn switch(&mut self, name: &str) -> Result<(u64, Law), String> {
        let law: Law = name.parse()?;
        self.machine.can_switch(&self.health())?;
        Ok((
            self.controller_request(ControllerRequestKind::Switch, law.code()),
            law,
        ))
    }

    /// Checks a run request and plans it in a worker thread: a long point
    /// set (or a file that reads slowly) never holds up this loop, and the
    /// answer goes out when the plan is ready (`finish_planning`).
    fn start_planning(&mut self, r: RunRequest) -> Result<Planning, String> {
        self.check_can_run()?;
        let law: Option<Law> = r.controller.as_deref().map(str::parse).transpose()?;
        let ctl = self
            .ctl
            .as_ref()
            .map(|(c, _)| *c)
            .ok_or("controller not running")?;
        let lockstep = match self.clock() {
            Some(clock) => clock == ClockMode::Lockstep,
            None => return Err("the HAL has not said which clock it runs".into()),
        };
        let start_m = if lockstep {
            self.cfg.geometry.home_m
        } else {
            self.last_x_m
                .ok_or("no telemetry from the controller yet")?
        };
        let job_id = self.next_job.max(ctl.job_id.saturating_add(1));
        self.next_job = job_id.saturating_add(1);
        let (cfg, delta) = (self.cfg.clone(), self.delta.clone());
        let worker = std::thread::Builder::new()
            .name("planner".into())
            .spawn(move || {
                plan::plan(&cfg, &delta, job_id, &r, start_m, lockstep).map_err(|e| e.to_string())
            })
            .map_err(|e| format!("cannot start the planner: {e}"))?;
        Ok(Planning {
            job_id,
            law,
            worker,
            since: Instant::now(),
        })
    }

    /// Why a job cannot start now, if it cannot.
    fn check_can_run(&self) -> Result<(), String> {
        self.machine.can_run(&self.health())?;
        if self.starting.is_some() || self.running.is_some() {
            return Err("a job is starting or running".into());
        }
        if self.planning.is_some() {
            return Err("a job is being planned".into());
        }
        if self.clock_change.is_some() {
            return Err("the clock is changing; try again in a moment".into());
        }
        match self.ctl.as_ref() {
            // The telemetry saw the last job's last sample consumed; a status
            // from before then says nothing about the ring now.
            Some((c, _)) if c.ref_buffered != 0 && c.tick > self.finished_at_tick => {
                Err("the controller still holds reference samples of a previous job".into())
            }
            Some(_) => Ok(()),
            None => Err("controller not running".into()),
        }
    }

    /// Answers the run request being planned once its plan is ready (or has
    /// taken too long), and starts the job.
    fn finish_planning(&mut self) {
        let Some((p, _)) = self.planning.as_ref() else {
            return;
        };
        if !p.worker.is_finished() {
            if p.since.elapsed() > PLAN_TIMEOUT {
                let (_, answer) = self.planning.take().unwrap_or_else(|| unreachable!());
                // The worker ends by itself (every input is bounded); its plan
                // is dropped.
                reply(
                    &answer,
                    &Response::Error(format!(
                        "planning the job took longer than {} s; nothing was started",
                        PLAN_TIMEOUT.as_secs()
                    )),
                );
            }
            return;
        }
        let (p, answer) = self.planning.take().unwrap_or_else(|| unreachable!());
        let planned = match p.worker.join() {
            Ok(Ok(planned)) => planned,
            Ok(Err(e)) => return reply(&answer, &Response::Error(e)),
            Err(_) => {
                return reply(
                    &answer,
                    &Response::Error("the planner failed; nothing was started".into()),
                )
            }
        };
        // The cell may have changed while the plan was made.
        let response = match self.check_can_run() {
            Err(e) => Response::Error(format!("{e}; nothing was started")),
            Ok(()) => {
                tracing::info!(
                    job = p.job_id,
                    samples = planned.samples.len(),
                    name = %planned.name,
                    plan_ms = p.since.elapsed().as_secs_f64() * 1e3,
                    "job accepted"
                );
                let response = Response::Started {
                    job_id: p.job_id,
                    samples: planned.samples.len() as u64,
                    notes: planned.notes.clone(),
                };
                self.start(planned, p.law);
                response
            }
        };
        reply(&answer, &response);
    }

    /// Starts a planned job, switching the law first when it asks for another.
    fn start(&mut self, planned: Planned, law: Option<Law>) {
        let current = self.ctl.as_ref().map(|(c, _)| c.law);
        match law {
            Some(l) if Some(l.code()) != current => {
                let seq = self.controller_request(ControllerRequestKind::Switch, l.code());
                self.machine.job_started();
                self.starting = Some(Starting {
                    planned,
                    seq,
                    since: Instant::now(),
                });
            }
            _ => self.begin(planned),
        }
    }

    fn job_report(&self, job_id: u64) -> Option<JobReport> {
        if let Some(r) = self.reports.get(&job_id) {
            return Some(r.clone());
        }
        if let Some(run) = self.running.as_ref().filter(|r| r.planned.job_id == job_id) {
            return Some(JobReport {
                job_id,
                state: self.machine.state,
                finished: false,
                progress: run.recorder.progress,
                total: run.recorder.total,
                summary: None,
                error: None,
            });
        }
        self.starting
            .as_ref()
            .filter(|s| s.planned.job_id == job_id)
            .map(|s| JobReport {
                job_id,
                state: self.machine.state,
                finished: false,
                progress: 0,
                total: s.planned.samples.len() as u64,
                summary: None,
                error: None,
            })
    }

    /// A lockstep cell with nothing under way: no job, no start, no plan,
    /// no switch, clock change or enable waiting for its answer.
    fn at_rest(&self) -> bool {
        self.clock() == Some(ClockMode::Lockstep)
            && self.running.is_none()
            && self.starting.is_none()
            && self.planning.is_none()
            && self.switches.is_empty()
            && self.clock_change.is_none()
            && self.enabling.is_none()
    }

    fn status(&self) -> CellStatus {
        let h = self.health();
        let hal = self.hal.as_ref().map(|(s, _)| *s).unwrap_or_default();
        let ctl = self.ctl.as_ref().map(|(s, _)| *s).unwrap_or_default();
        CellStatus {
            state: self.machine.state,
            reason: self.machine.reason.clone(),
            clock: self.clock().filter(|_| h.hal_alive),
            controller: Law::try_from(ctl.law).ok().filter(|_| h.controller_alive),
            tick: hal.tick.max(ctl.tick),
            domain: ipc::domain().unwrap_or_default(),
            config: self.config_file.clone(),
            processes: Processes {
                hal: h.hal_alive,
                controller: h.controller_alive,
                supervisor: true,
            },
            hal: HalInfo {
                alive: h.hal_alive,
                drives_enabled: h.drives_enabled,
                fault: hal.fault,
                fault_text: channels::Fault::describe_code(hal.fault).into(),
                late_commands: hal.late_commands,
                missed_commands: hal.missed_commands,
                rejected_commands: hal.rejected_commands,
                clamped_commands: hal.clamped_commands,
                late_ticks: hal.late_ticks,
                fault_tick: hal.fault_tick,
                last_command_tick: hal.last_command_tick,
                current_a: hal.current_a,
                i2t_fraction: hal.i2t_fraction,
                slips: u64::from(hal.slips),
                slipped_ticks: hal.slipped_ticks,
                held_ticks: hal.held_ticks,
                longest_miss_run_ticks: hal.longest_miss_run_ticks,
                watchdog_timeout_ns: hal.watchdog_timeout_ns,
                miss_runs: hal.miss_runs,
                lateness_hist: hal.lateness_hist,
                watchdog_trip_wall_ns: hal.fault_wall_ns,
                last_command_wall_ns: hal.last_command_wall_ns,
            },
            loop_total: (&ctl.total).into(),
            loop_last_s: (&ctl.last_s).into(),
            hal_loop: (&hal.total).into(),
            job_id: self
                .running
                .as_ref()
                .map_or(ctl.job_id, |r| r.planned.job_id),
            platform_m: self.last_x_m,
            reference_rejected: ctl.ref_rejected,
            requests_rejected: self.requests_rejected,
            telemetry_lost: ctl.telemetry_lost,
            loop_allocations: ctl.loop_allocations,
            transport_allocations: ctl.transport_allocations,
            pooled_allocations: ctl.pooled_allocations,
            loop_sched: cell_shared::rt::Applied {
                cpu: ctl.loop_cpu,
                nice: ctl.loop_nice,
                fifo: ctl.fifo,
                slice_us: ctl.slice_us,
            }
            .text(),
            liveness: self.liveness(),
            privileges: self.privileges(),
            readers: self.readers.list(cell_shared::rt::now_ns()),
            shadow: self.shadow_info(),
            handover: self.handover_info(),
        }
    }

    fn liveness(&self) -> Liveness {
        let now = cell_shared::rt::now_ns();
        let ms = |ns: u64| ns as f64 * 1e-6;
        let age = |t: &Instant| t.elapsed().as_secs_f64() * 1e3;
        Liveness {
            hal_pulse_age_ms: self.pulse.silent_ns(Side::Hal, now).map(ms),
            controller_pulse_age_ms: self.pulse.silent_ns(Side::Controller, now).map(ms),
            hal_status_age_ms: self.hal.as_ref().map(|(_, t)| age(t)),
            controller_status_age_ms: self.ctl.as_ref().map(|(_, t)| age(t)),
            late_statuses: self.late_statuses.iter().sum(),
        }
    }

    /// What the realtime cell asked for and did not get (see
    /// `privileges::gaps`).
    fn privileges(&self) -> Vec<String> {
        if self.clock() != Some(ClockMode::Realtime) {
            return Vec::new();
        }
        let hal = self.hal.as_ref().map(|(s, _)| s);
        let ctl = self.ctl.as_ref().map(|(s, _)| s);
        cell_shared::privileges::gaps(
            &self.cfg.realtime,
            &[
                (Process::Hal, hal.map(|h| (h.fifo, h.group_nice))),
                (Process::Controller, ctl.map(|c| (c.fifo, c.group_nice))),
                (Process::Supervisor, Some((0, cell_shared::group::code()))),
            ],
        )
    }

    fn publish_state(&mut self) {
        if self.last_state_pub.elapsed() < STATE_PERIOD {
            return;
        }
        self.last_state_pub = Instant::now();
        let ctl = self.ctl.as_ref().map(|(s, _)| *s).unwrap_or_default();
        let (job_id, sent, total) = self.running.as_ref().map_or((ctl.job_id, 0, 0), |r| {
            (
                r.planned.job_id,
                r.sent as u64,
                r.planned.samples.len() as u64,
            )
        });
        let s = SupervisorState {
            tick: ctl.tick,
            time_ns: ctl.time_ns,
            wall_ns: cell_shared::rt::now_ns(),
            pid: std::process::id(),
            state: self.machine.state.code(),
            job_id,
            sent,
            total,
        };
        let _ = self.ports.state.send_copy(s);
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

fn reply(req: &RpcActive, r: &Response) {
    match rpc::encode(r) {
        Ok(bytes) => {
            if let Err(e) = ipc::respond(req, &bytes) {
                tracing::warn!("cannot answer an operator request: {e}");
                // Say so rather than leave the caller waiting for its timeout.
                let fallback = Response::Error(format!("the supervisor could not answer: {e}"));
                if let Ok(b) = rpc::encode(&fallback) {
                    let _ = ipc::respond(req, &b);
                }
            }
        }
        Err(e) => tracing::warn!("cannot encode a response: {e}"),
    }
}
