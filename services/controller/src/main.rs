//! cell-controller: the 20 kHz loop, IJC or CC, hot-swappable.
//!
//! Story: parse args, load config, open channels, start the telemetry thread,
//! then run one cycle per HAL sample (`run_loop`) until SIGINT/SIGTERM. The real-time thread
//! only receives, computes and sends; telemetry and status leave through
//! lock-free rings to a second thread that owns those publishers (`publish`),
//! so a logger attaching (which makes the publisher's next send set up a
//! connection) never costs the loop a cycle.
//!
//! Started with `--shadow` it is a candidate: it waits until the HAL names
//! it the shadow, takes up the live controller's state (`snapshot`), then
//! computes every tick beside it, its commands compared and never applied,
//! until a hand-over makes it live (`roles`).

mod publish;
mod roles;
mod run_loop;

use anyhow::{Context, Result};
use cell_controller::cycle::Cycle;
use cell_shared::channels::{
    self, ControllerRequest, ControllerSnapshot, CurrentCommand, HalFeedback, Law, ReferenceBlock,
    TelemetrySample,
};
use cell_shared::config::CellConfig;
use cell_shared::ipc::{self, CellNode, Pub, Sub};
use cell_shared::process::Process;
use cell_shared::rt::{self, RoleCpus, Shutdown};
use clap::builder::TypedValueParser;
use clap::Parser;
use run_loop::Loop;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;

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
    /// Cell config file (default: $CELL_CONFIG, ./config/cell.toml, then
    /// config/cell.toml above the binaries).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Control law at start (overrides config).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(Law::ALL.iter().map(|l| l.name()))
        .try_map(|s| s.parse::<Law>()))]
    controller: Option<Law>,
    /// Start as a candidate: wait to be named the shadow (`cellctl shadow
    /// start` does so), take up the live controller's state, compute beside it.
    #[arg(long)]
    shadow: bool,
}

fn main() -> ExitCode {
    cell_shared::process::init_logging();
    Process::Controller.exit(run(Args::parse()))
}

fn run(args: Args) -> Result<()> {
    let session = cell_shared::group::lead_own_session();
    let config = cell_shared::locate::find(args.config.as_deref(), false)?;
    let cfg = CellConfig::load(&config)?;
    let law = args.controller.unwrap_or(cfg.controller.law);
    let mut cycle = Cycle::new(&cfg, law).context("the configured home pose")?;
    let shutdown = Shutdown::install();

    let node = ipc::node(Process::Controller.name(), false)?;
    let ports = Ports::open(&node, args.shadow)?;
    let roles = match args.shadow {
        true => roles::Roles::candidate(&node, &cfg, args.controller.is_some())?,
        false => roles::Roles::live(&node)?,
    };
    // Before any thread pins itself: the CPUs this process may use.
    let layout = RoleCpus::new(cfg.realtime.placement, cfg.realtime.loop_cpu);
    let lost = Arc::new(AtomicU64::new(0));
    let (mut samples, samples_rx) =
        rtrb::RingBuffer::<TelemetrySample>::new(cell_controller::TELEMETRY_RING);
    rt::prefault_ring(&mut samples);
    let (status, status_rx) = cell_shared::status::outbox(64, cell_shared::status::PERIOD_NS);
    let (snapshots, snapshots_rx) = rtrb::RingBuffer::<ControllerSnapshot>::new(4);
    let inbox = publish::Inbox {
        samples: samples_rx,
        snapshots: snapshots_rx,
        status: status_rx,
        lost: lost.clone(),
    };
    let follower = rt::Follower::new(&cfg.realtime, &layout);
    let telemetry_thread = std::thread::Builder::new()
        .name("ctl-telemetry".into())
        .spawn(move || publish::run(inbox, follower))
        .context("starting the telemetry thread")?;

    // Placement and scheduling come later, once the HAL's samples say which
    // clock runs (see Loop::follow_clock).
    tracing::info!("cell-controller {session}");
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
    tracing::info!(controller = law.name(), domain = %ipc::domain()?, "cell-controller waiting for the HAL");

    let telemetry = publish::Telemetry {
        samples,
        snapshots,
        lost,
    };
    let mut lp = Loop::new(&cfg, &ports, telemetry, status, layout, roles);
    let result = lp.run(&mut cycle, &shutdown);
    lp.push_status(&cycle, true);
    drop(lp);
    let _ = telemetry_thread.join();
    tracing::info!("cell-controller stopped");
    result
}

struct Ports {
    feedback: Sub<HalFeedback>,
    command: Pub<CurrentCommand>,
    reference: Sub<ReferenceBlock>,
    requests: Sub<ControllerRequest>,
}

impl Ports {
    /// A candidate reads the reference from the stream's history, which
    /// also holds what the live controller took in before it came.
    fn open(node: &CellNode, candidate: bool) -> Result<Ports> {
        // The command port first: a controller beyond live and shadow is
        // refused it before it attaches to anything else.
        let command = ipc::publisher(node, &channels::COMMAND)?;
        let reference = match candidate {
            true => &channels::REFERENCE_HISTORY,
            false => &channels::REFERENCE,
        };
        Ok(Ports {
            feedback: ipc::subscriber(node, &channels::FEEDBACK, None)?,
            command,
            reference: ipc::subscriber(node, reference, None)?,
            requests: ipc::subscriber(node, &channels::CONTROLLER_REQUEST, None)?,
        })
    }
}
