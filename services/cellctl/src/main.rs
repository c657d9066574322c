//! cellctl: the operator's command line for a running cell.
//!
//! Every command talks to the supervisor over the cell's RPC service in the
//! domain `CELL_DOMAIN` (default `cell`). With `--remote ENDPOINT --cell NAME`,
//! status, run, job, switch, enable, disable, abort and clock go to the cell
//! NAME on a zenoh network through its `cell-bridge` instead, with the same
//! output; `--remote ENDPOINT fleet` lists the cells there. Exit codes: 0
//! done, 1 the cell refused or the command failed, 2 bad usage, 3 no cell to
//! talk to.

mod monitor;
mod output;
mod replay;
mod shadow;

use cell_lab::{ablation, experiment, latency};

use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels;
use cell_shared::config::Law;
use cell_shared::ipc::{self, CallError, CellNode};
use cell_shared::process::Process;
use cell_shared::remote::{Remote, RemoteError};
use cell_shared::rpc::{self, JobReport, Request, Response, RunRequest};
use cell_shared::stopline::{self, Stop, StopError};
use clap::{Parser, Subcommand, ValueEnum};
use std::cell::RefCell;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(name = "cellctl", version, about = "Operate the microfactory cell")]
struct Cli {
    /// zenoh endpoint of a cell network (a cell-bridge, e.g.
    /// tcp/127.0.0.1:7447): operate a cell on another host.
    #[arg(long, global = true, value_name = "ENDPOINT")]
    remote: Option<String>,
    /// With --remote: the cell to operate (its domain name, as `fleet` lists it).
    #[arg(long, global = true, value_name = "NAME")]
    cell: Option<String>,
    /// With --remote: a zenoh config file for this client (TLS certificates).
    #[arg(long, global = true, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum ShadowCmd {
    /// Start a candidate and wait until it computes as the shadow.
    Start {
        /// Its law (default: the live one's).
        #[arg(long, value_parser = law_parser())]
        law: Option<Law>,
        /// Its binary, e.g. a rebuilt cell-controller (default: the cell's own).
        #[arg(long)]
        binary: Option<PathBuf>,
        /// Its config file, e.g. other gains (default: the cell's).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// End the shadow: the HAL forgets it, its process is stopped.
    Stop {
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// The cells on a zenoh network (with --remote): name, state, clock,
    /// controller, tick and fault of each.
    Fleet {
        #[arg(long)]
        json: bool,
    },
    /// A live screen of the cell at 10 Hz (state, job, contour error, loops,
    /// drives, readers, faults), with keys: s switch, a abort, d disable,
    /// e enable, q quit. Needs a terminal.
    Monitor,
    /// Processes, state, clock, controller, drives and loop timing.
    Status {
        #[arg(long)]
        json: bool,
    },
    /// Start a job: the default spiral, or a point-set file.
    Run {
        /// Control law for the job (default: the running one).
        #[arg(long, value_parser = law_parser())]
        controller: Option<Law>,
        /// Tangential feed [m/s].
        #[arg(long)]
        feed: Option<f64>,
        /// Point set: CSV x,y,z or whitespace-separated x y z.
        #[arg(long)]
        trajectory: Option<PathBuf>,
        /// Units of the point-set file.
        #[arg(long, value_enum, default_value_t = Units::M)]
        units: Units,
        /// Start ~1 mm off the path at full feed (convergence experiments).
        #[arg(long)]
        offset_start: bool,
        /// Return when the job is done and print its summary.
        #[arg(long)]
        wait: bool,
        /// With --wait: give up after this many seconds.
        #[arg(long, default_value_t = 900.0, value_parser = cell_shared::process::parse_seconds)]
        timeout: f64,
        #[arg(long)]
        json: bool,
    },
    /// Progress or summary of a job.
    Job {
        /// The job (default: the current or last one).
        job_id: Option<u64>,
        /// Return when the job is done.
        #[arg(long)]
        wait: bool,
        #[arg(long)]
        json: bool,
    },
    /// Switch the running controller's law; returns when it took effect.
    Switch {
        /// The law to switch to.
        #[arg(value_parser = law_parser())]
        controller: Law,
        #[arg(long)]
        json: bool,
    },
    /// A candidate controller process beside the live one: it takes up the
    /// live state and computes every tick on the same samples, its commands
    /// compared with the applied ones and never applied.
    Shadow {
        #[command(subcommand)]
        cmd: ShadowCmd,
    },
    /// Make the shadow the live controller between two ticks; the former
    /// live one becomes the shadow, a way back always warm.
    Handover {
        /// Hand back to the controller the last hand-over replaced.
        #[arg(long)]
        rollback: bool,
        #[arg(long)]
        json: bool,
    },
    /// Enable the drives (clears a fault once its cause is gone).
    Enable,
    /// Disable the drives (the holding brakes engage).
    Disable,
    /// Stop the running job; the controller holds position.
    Abort,
    /// Run the cell's clock as realtime (20 kHz on the wall clock) or
    /// lockstep (deterministic, as fast as the machine allows); between jobs.
    Clock {
        #[arg(value_enum)]
        clock: ClockArg,
    },
    /// Experiments on the running cell (lockstep).
    Experiment {
        #[command(subcommand)]
        which: Experiment,
    },
    /// Statistics and plots of a recording made by cell-logger.
    Report {
        file: PathBuf,
        /// Write PNG plots here.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// One CSV per channel of a recording, for spreadsheets and pandas.
    Export {
        file: PathBuf,
        #[arg(long, value_name = "DIR")]
        csv: PathBuf,
    },
    /// The cell's live channels.
    Services {
        #[arg(long)]
        json: bool,
    },
    /// Every channel's layout, generated from the payload types.
    Schema {
        #[arg(long)]
        json: bool,
    },
    /// This machine's realtime floor (like LinuxCNC's latency test): a bare
    /// two-process exchange at the cell's rate, with no cell code, and
    /// whether the shipped watchdog fits it. Run it with no cell running.
    Latency {
        /// Seconds per setup measured.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Every way of waiting (busy-poll, sleep-then-poll, yield; FIFO and
        /// not), not only the cell's.
        #[arg(long)]
        all: bool,
        /// Cell config: the rate, the placement and the watchdog (default:
        /// found as every command finds it).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Qualify the machine under load: the cell's setup beside each of
        /// the loads a to e (busy loops at nice 0 and 19, a two-job build,
        /// an I/O and memory churner), each started by this command in a
        /// session of its own and stopped after; a pass or fail verdict.
        #[arg(long)]
        load: bool,
        /// Only these loads, as letters (e.g. "abd"); with --load.
        #[arg(long, requires = "load", value_name = "LETTERS")]
        loads: Option<String>,
        /// Write a lateness histogram PNG per load to this directory.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// A load of `latency --load` (started by it).
    #[command(hide = true)]
    LatencyLoad { what: String, nice: i32 },
    /// Give this process's cgroup real-time time where the kernel's RT group
    /// scheduling gave it none (a systemd unit's `ExecStartPre=+` line, as
    /// root): without it SCHED_FIFO is refused there even to root.
    RtRuntime,
    /// Feed a recording's encoder samples and reference through the
    /// controller offline and compare every command with the recorded one.
    /// Exit status 2 when a command of the recording's own law differs.
    Replay {
        file: PathBuf,
        /// Replay another law than the recording's (open loop).
        #[arg(long, value_parser = law_parser())]
        controller: Option<Law>,
        /// Cell config to replay with (gains, geometry); default: the one
        /// the recording keeps.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The answering process of `latency` (started by it).
    #[command(hide = true)]
    LatencyAnswer {
        #[arg(long)]
        domain: String,
        #[arg(long)]
        setup: String,
        #[arg(long)]
        period_ns: u64,
    },
}

#[derive(Subcommand, Debug)]
enum Experiment {
    /// IJC on the spiral, a hot swap to CC, and the time to settle into CC's band.
    Switch {
        /// Seconds into the contour at which to switch.
        #[arg(long, default_value_t = 1.0)]
        after: f64,
        #[arg(long)]
        json: bool,
    },
    /// The paper's comparison: IJC and CC from 1 mm off the path, at 4, 8 and 16 cm/s.
    Paper {
        /// Write PNG figures and CSV series here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Clock of the runs; `both` runs each on both and compares them.
        /// The cell's clock is switched as needed and put back afterwards.
        #[arg(long, value_enum, default_value_t = experiment::Clocks::Lockstep)]
        clock: experiment::Clocks,
        /// Name of the plant in the output (default: the stem of the
        /// config file the cell runs with, e.g. `robot`).
        #[arg(long)]
        plant_name: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// The paper's comparison at 8 cm/s on the realistic plant with each of
    /// its imperfections alone, all together and none, each variant in a
    /// private lockstep cell of its own (the running cell is not touched).
    Ablation {
        /// Where the variants' configs, the cells' logs and ablation.json go.
        #[arg(long)]
        out: PathBuf,
        /// The realistic plant to take apart.
        #[arg(long, default_value = "config/robot.toml")]
        plant: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ClockArg {
    Realtime,
    Lockstep,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Units {
    M,
    Mm,
}

/// A failure with its exit code.
struct Failure {
    code: u8,
    error: anyhow::Error,
}

impl From<anyhow::Error> for Failure {
    fn from(error: anyhow::Error) -> Self {
        let no_cell = error.chain().any(|e| {
            e.downcast_ref::<CallError>()
                .is_some_and(|e| matches!(e, CallError::NoCell(_)))
        });
        let no_remote_cell = error.chain().any(|e| {
            e.downcast_ref::<RemoteError>().is_some_and(|e| {
                matches!(
                    e,
                    RemoteError::NoCell { .. } | RemoteError::Unreachable { .. }
                )
            })
        });
        Failure {
            code: if no_cell || no_remote_cell { 3 } else { 1 },
            error,
        }
    }
}

fn main() -> ExitCode {
    // A closed stdout (`cellctl status | head -1`) ends the process quietly,
    // as it does for other command-line tools, instead of a panic on EPIPE.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = Cli::parse();
    let target = match Target::of(&cli) {
        Ok(t) => t,
        Err(f) => {
            eprintln!("cellctl: error: {:#}", f.error);
            return ExitCode::from(f.code);
        }
    };
    // The machine's own measurements and their loads go where they are told;
    // offline work on files may use every CPU.
    let offline = matches!(
        cli.cmd,
        Cmd::Latency { .. }
            | Cmd::LatencyLoad { .. }
            | Cmd::LatencyAnswer { .. }
            | Cmd::Report { .. }
            | Cmd::Export { .. }
            | Cmd::Replay { .. }
            | Cmd::Schema { .. }
            | Cmd::RtRuntime
    );
    if matches!(target, Target::Local) && !offline {
        cell_readers::taps::operator_off_the_loops();
    }
    match run(cli.cmd, &target) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("cellctl: error: {:#}", f.error);
            ExitCode::from(f.code)
        }
    }
}

/// Where the commands go: the cell of this machine's `CELL_DOMAIN`, or a
/// cell on a zenoh network.
enum Target {
    Local,
    Remote {
        endpoint: String,
        cell: Option<String>,
        zenoh_config: Option<PathBuf>,
    },
}

impl Target {
    fn of(cli: &Cli) -> Result<Target, Failure> {
        let usage = |m: String| Failure {
            code: 2,
            error: anyhow!(m),
        };
        let Some(endpoint) = cli.remote.clone() else {
            if cli.cell.is_some() || cli.zenoh_config.is_some() {
                return Err(usage(
                    "--cell and --zenoh-config go with --remote ENDPOINT".into(),
                ));
            }
            if matches!(cli.cmd, Cmd::Fleet { .. }) {
                return Err(usage(
                    "fleet lists the cells of a zenoh network: give --remote ENDPOINT (e.g. tcp/127.0.0.1:7447)".into(),
                ));
            }
            return Ok(Target::Local);
        };
        let remote_ok = matches!(
            cli.cmd,
            Cmd::Fleet { .. }
                | Cmd::Monitor
                | Cmd::Status { .. }
                | Cmd::Run { .. }
                | Cmd::Job { .. }
                | Cmd::Switch { .. }
                | Cmd::Enable
                | Cmd::Disable
                | Cmd::Abort
                | Cmd::Clock { .. }
        );
        if !remote_ok {
            return Err(usage(
                "over --remote: fleet, monitor, status, run, job, switch, enable, disable, abort and clock; \
                 run the others on the cell's host"
                    .into(),
            ));
        }
        if cli.cell.is_none() && !matches!(cli.cmd, Cmd::Fleet { .. }) {
            return Err(usage(format!(
                "--remote needs --cell NAME (`cellctl --remote {endpoint} fleet` lists the cells)"
            )));
        }
        if let Some(c) = &cli.cell {
            cell_shared::remote::check_cell_name(c).map_err(|e| usage(e.to_string()))?;
        }
        Ok(Target::Remote {
            endpoint,
            cell: cli.cell.clone(),
            zenoh_config: cli.zenoh_config.clone(),
        })
    }
}

/// A connection the operator commands go over.
enum Link {
    Local(Conn),
    Remote { remote: Remote, cell: String },
}

impl Link {
    fn open(target: &Target) -> Result<Link> {
        match target {
            Target::Local => Ok(Link::Local(node()?)),
            Target::Remote {
                endpoint,
                cell,
                zenoh_config,
            } => Ok(Link::Remote {
                remote: Remote::connect(endpoint, cell.as_deref(), zenoh_config.as_deref())?,
                cell: cell.clone().unwrap_or_default(),
            }),
        }
    }

    fn call(&self, req: &Request) -> Result<Response> {
        match self {
            Link::Local(conn) => call(conn, req),
            Link::Remote { remote, cell } => Ok(remote.call(cell, req, Duration::from_secs(15))?),
        }
    }
}

fn fleet(target: &Target, json: bool) -> Result<(), Failure> {
    let Target::Remote {
        endpoint,
        zenoh_config,
        ..
    } = target
    else {
        return Err(anyhow!("fleet needs --remote ENDPOINT").into());
    };
    let remote =
        Remote::connect(endpoint, None, zenoh_config.as_deref()).map_err(anyhow::Error::from)?;
    let cells = remote
        .fleet(Duration::from_secs(2))
        .map_err(anyhow::Error::from)?;
    output::fleet(endpoint, &cells, json)
}

fn run(cmd: Cmd, target: &Target) -> Result<(), Failure> {
    match cmd {
        Cmd::Schema { json } => output::schema(json),
        Cmd::RtRuntime => rt_runtime(),
        Cmd::Services { json } => services(json),
        Cmd::Fleet { json } => fleet(target, json),
        Cmd::Monitor => monitor(target),
        Cmd::Status { json } => {
            let link = Link::open(target)?;
            match link.call(&Request::Status) {
                Ok(Response::Status(s)) => output::status(&s, json),
                Ok(other) => unexpected(other),
                Err(e) if is_no_supervisor(&e) => match &link {
                    Link::Local(conn) => without_supervisor(conn, json),
                    Link::Remote { .. } => Err(e.into()),
                },
                Err(e) => Err(e.into()),
            }
        }
        Cmd::Run {
            controller,
            feed,
            trajectory,
            units,
            offset_start,
            wait,
            timeout,
            json,
        } => {
            if let Some(f) = feed {
                if !f.is_finite() || f <= 0.0 {
                    return Err(
                        anyhow!("--feed {f}: the feed must be a positive number of m/s").into(),
                    );
                }
            }
            let trajectory = match trajectory {
                Some(p) => Some(
                    std::fs::canonicalize(&p)
                        .with_context(|| format!("trajectory file {}", p.display()))?
                        .to_string_lossy()
                        .into_owned(),
                ),
                None => None,
            };
            let req = RunRequest {
                controller: controller.map(|l| l.name().to_string()),
                feed_m_s: feed,
                trajectory,
                units_mm: matches!(units, Units::Mm),
                offset_start,
            };
            let link = Link::open(target)?;
            let (job_id, samples, notes) = match link.call(&Request::Run(req))? {
                Response::Started {
                    job_id,
                    samples,
                    notes,
                } => (job_id, samples, notes),
                Response::Error(e) => return Err(anyhow!("{e}").into()),
                other => return unexpected(other),
            };
            for n in &notes {
                eprintln!("cellctl: note: {n}");
            }
            if !wait {
                if json {
                    println!(
                        "{}",
                        serde_json::json!({"job_id": job_id, "samples": samples, "notes": notes})
                    );
                } else {
                    println!("job {job_id} started ({samples} reference samples); `cellctl job {job_id}` shows progress");
                }
                return Ok(());
            }
            let report = wait_for(
                &link,
                job_id,
                Duration::from_secs_f64(timeout.max(0.0)),
                !json,
            )?;
            output::job(&report, json)
        }
        Cmd::Job {
            job_id,
            wait: true,
            json,
        } => {
            let link = Link::open(target)?;
            let job_id = job_or_last(&link, job_id)?;
            output::job(
                &wait_for(&link, job_id, Duration::from_secs(900), !json)?,
                json,
            )
        }
        Cmd::Job {
            job_id,
            wait: false,
            json,
        } => {
            let link = Link::open(target)?;
            let job_id = job_or_last(&link, job_id)?;
            match link.call(&Request::Job { job_id })? {
                Response::Job(r) => output::job(&r, json),
                Response::Error(e) => Err(anyhow!("{e}").into()),
                other => unexpected(other),
            }
        }
        Cmd::Shadow {
            cmd:
                ShadowCmd::Start {
                    law,
                    binary,
                    config,
                    json,
                },
        } => shadow::start(&Link::open(target)?, law, binary, config, json),
        Cmd::Shadow {
            cmd: ShadowCmd::Stop { json },
        } => shadow::stop(&Link::open(target)?, json),
        Cmd::Handover { rollback, json } => shadow::handover(&Link::open(target)?, rollback, json),
        Cmd::Switch { controller, json } => {
            let link = Link::open(target)?;
            let controller = controller.name().to_string();
            match link.call(&Request::Switch { controller })? {
                Response::Switched { controller, tick } => {
                    if json {
                        println!(
                            "{}",
                            serde_json::json!({"controller": controller, "tick": tick})
                        );
                    } else {
                        println!("switched to {controller} at tick {tick}");
                    }
                    Ok(())
                }
                Response::Error(e) => Err(anyhow!("{e}").into()),
                other => unexpected(other),
            }
        }
        Cmd::Experiment {
            which: Experiment::Switch { after, json },
        } => {
            let node = node()?;
            let rpc = |r: &Request| call(&node, r);
            experiment::switch(&node, &rpc, after, json)?;
            Ok(())
        }
        Cmd::Experiment {
            which:
                Experiment::Paper {
                    out,
                    clock,
                    plant_name,
                    json,
                },
        } => {
            let node = node()?;
            let rpc = |r: &Request| call(&node, r);
            experiment::paper(
                &node,
                &rpc,
                out.as_deref(),
                clock,
                plant_name.as_deref(),
                json,
            )?;
            Ok(())
        }
        Cmd::Experiment {
            which: Experiment::Ablation { out, plant, json },
        } => {
            ablation::ablation(&plant, &out, json)?;
            Ok(())
        }
        Cmd::Clock { clock } => simple(
            target,
            Request::Clock {
                clock: match clock {
                    ClockArg::Realtime => "realtime",
                    ClockArg::Lockstep => "lockstep",
                }
                .into(),
            },
        ),
        Cmd::Report { file, out, json } => {
            let steps = cell_lab::progress::Steps::new("report", 0, json);
            steps.doing(match &out {
                Some(d) => format!("{}: figures and plots into {}", file.display(), d.display()),
                None => format!("{}: figures", file.display()),
            });
            let v = cell_readers::report::report(&file, out.as_deref())?;
            drop(steps);
            output::report(&v, json)
        }
        Cmd::Export { file, csv } => {
            for p in cell_readers::export_csv(&file, &csv)? {
                println!("{}", p.display());
            }
            Ok(())
        }
        Cmd::Latency {
            seconds,
            all,
            config,
            load,
            loads,
            out,
            json,
        } => {
            let config = cell_shared::locate::find(config.as_deref(), true)?;
            if load {
                latency::qualify(&config, seconds, loads.as_deref(), out.as_deref(), json)?;
            } else {
                latency::run(&config, seconds, all, out.as_deref(), json)?;
            }
            Ok(())
        }
        Cmd::LatencyLoad { what, nice } => Ok(cell_lab::load::child_main(&what, nice)?),
        Cmd::Replay {
            file,
            controller,
            config,
            json,
        } => {
            let steps = cell_lab::progress::Steps::new("replay", 0, json);
            steps.doing(format!("{} through the controller", file.display()));
            let r = replay::run(&file, config.as_deref(), controller)?;
            drop(steps);
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&r).map_err(anyhow::Error::from)?
                );
            } else {
                replay::print(&r);
            }
            // A regression run: commands that differ from the recording's own
            // law's fail it, as `diff` does.
            if r.mismatches > 0 && !r.open_loop {
                return Err(Failure {
                    code: 2,
                    error: anyhow!(
                        "{} of {} commands differ from the recording (first at tick {})",
                        r.mismatches,
                        r.commands_compared,
                        r.first_mismatch_tick.unwrap_or(0)
                    ),
                });
            }
            Ok(())
        }
        Cmd::LatencyAnswer {
            domain,
            setup,
            period_ns,
        } => Ok(latency::answer(&domain, &setup, period_ns)?),
        Cmd::Enable => simple(target, Request::Enable),
        // The bridge sends them on over the cell's stop line.
        Cmd::Disable if matches!(target, Target::Remote { .. }) => simple(target, Request::Disable),
        Cmd::Abort if matches!(target, Target::Remote { .. }) => simple(target, Request::Abort),
        Cmd::Disable => stop(Stop::Disable),
        Cmd::Abort => stop(Stop::Abort),
    }
}

/// The process's node and its one RPC connection, made on first use and kept
/// (a `--wait` loop asks many times; each new client is a connection set-up).
struct Conn {
    // Declared first: dropped before the node it belongs to.
    client: RefCell<Option<ipc::RpcClient>>,
    node: CellNode,
}

impl std::ops::Deref for Conn {
    type Target = CellNode;
    fn deref(&self) -> &CellNode {
        &self.node
    }
}

/// The cell's processes that have a node in the domain, by what they are.
fn cell_processes(domain: &str) -> Result<Vec<Process>> {
    let nodes = ipc::live_nodes(domain)?;
    Ok(Process::CELL
        .into_iter()
        .filter(|p| nodes.iter().any(|n| n == p.name()))
        .collect())
}

/// A node of the domain, made only when a cell runs there: a command against
/// an empty domain leaves nothing behind.
fn node() -> Result<Conn> {
    let domain = ipc::domain()?;
    if cell_processes(&domain)?.is_empty() {
        return Err(CallError::NoCell(domain).into());
    }
    Ok(Conn {
        client: RefCell::new(None),
        node: ipc::node(&format!("cellctl-{}", std::process::id()), true)?,
    })
}

/// Connecting to a supervisor whose client slots are all taken is retried
/// this long: `cellctl` clients hold theirs only for a moment.
const BUSY_RETRY: Duration = Duration::from_secs(3);

fn connect(conn: &Conn) -> Result<ipc::RpcClient> {
    let t0 = Instant::now();
    loop {
        match ipc::RpcClient::connect(&conn.node) {
            Ok(c) => return Ok(c),
            Err(CallError::Busy(_)) if t0.elapsed() < BUSY_RETRY => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(CallError::NoCell(domain)) => {
                let up = cell_processes(&domain)?;
                if up.is_empty() {
                    return Err(CallError::NoCell(domain).into());
                }
                return Err(CallError::NoSupervisor {
                    domain,
                    up: Process::names(&up, " and "),
                }
                .into());
            }
            Err(e) => return Err(e.into()),
        }
    }
}

fn call(conn: &Conn, req: &Request) -> Result<Response> {
    let bytes = rpc::encode(req)?;
    let timeout = Duration::from_secs(10);
    let mut client = conn.client.borrow_mut();
    let answer = match client.as_ref() {
        Some(c) => c.call(&bytes, timeout)?,
        None => {
            let c = connect(conn)?;
            let answer = c.call(&bytes, timeout)?;
            *client = Some(c);
            answer
        }
    };
    Ok(rpc::decode(&answer)?)
}

fn is_no_supervisor(e: &anyhow::Error) -> bool {
    e.chain().any(|e| {
        e.downcast_ref::<CallError>()
            .is_some_and(|e| matches!(e, CallError::NoSupervisor { .. }))
    })
}

/// `cellctl status` of a cell whose supervisor is gone: which processes are
/// up, and the drives' state straight from the HAL. Fails (1): the full
/// status needs the supervisor.
fn without_supervisor(conn: &Conn, as_json: bool) -> Result<(), Failure> {
    let domain = ipc::domain().map_err(anyhow::Error::from)?;
    let up = cell_processes(&domain)?;
    let hal = newest::<channels::HalStatus>(conn, &channels::HAL_STATUS);
    let is_up = |p: Process| up.contains(&p);
    let message = format!(
        "the supervisor of domain '{domain}' is not running ({} up); scripts/up.sh starts what is missing",
        Process::names(&up, " and ")
    );
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "domain": domain,
                "processes": {
                    "hal": is_up(Process::Hal),
                    "controller": is_up(Process::Controller),
                    "supervisor": false,
                },
                "drives_enabled": hal.map(|h| h.drives_enabled != 0),
                "fault_text": hal.map(|h| channels::Fault::describe_code(h.fault)),
                "clock": hal.and_then(|h| channels::ClockMode::try_from(h.clock).ok()),
                "tick": hal.map(|h| h.tick),
                "error": message,
            }))
            .map_err(anyhow::Error::from)?
        );
    } else {
        let yes = |b: bool| if b { "up" } else { "DOWN" };
        println!("cell '{domain}': the supervisor is not running");
        println!(
            "  processes   hal {}  controller {}  supervisor DOWN",
            yes(is_up(Process::Hal)),
            yes(is_up(Process::Controller))
        );
        if let Some(h) = hal {
            println!(
                "  drives      {}   fault: {}   clock {}   tick {}",
                if h.drives_enabled != 0 {
                    "enabled"
                } else {
                    "disabled"
                },
                channels::Fault::describe_code(h.fault),
                channels::ClockMode::try_from(h.clock).map_or("unknown", channels::ClockMode::name),
                h.tick
            );
        }
        println!("  scripts/up.sh starts what is missing; cellctl disable works without it");
    }
    Err(Failure {
        code: 1,
        error: anyhow!(message),
    })
}

/// The newest sample on a status channel (they keep one for late subscribers).
fn newest<
    T: Copy + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + cell_shared::schema::Payload,
>(
    conn: &Conn,
    spec: &channels::Spec<T>,
) -> Option<T> {
    let sub = ipc::subscriber(&conn.node, spec, None).ok()?;
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_millis(100) {
        while let Ok(Some(s)) = sub.receive() {
            last = Some(*s);
        }
        if last.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    last
}

/// `cellctl abort|disable`: on the stop line, which no number of other
/// clients can block; without a supervisor, straight to the HAL (disable)
/// or the controller (abort).
fn stop(what: Stop) -> Result<(), Failure> {
    let domain = ipc::domain().map_err(anyhow::Error::from)?;
    match stopline::send(&domain, what, Duration::from_secs(5)) {
        Ok(Ok(msg)) => {
            println!("{msg}");
            Ok(())
        }
        Ok(Err(e)) => Err(anyhow!("{e}").into()),
        Err(StopError::NoSupervisor(_)) => direct_stop(&domain, what),
        Err(e) => Err(anyhow::Error::from(e).into()),
    }
}

fn direct_stop(domain: &str, what: Stop) -> Result<(), Failure> {
    let conn = node()?;
    let seq = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_micros() as u64);
    let t0 = Instant::now();
    let limit = Duration::from_secs(2);
    match what {
        Stop::Disable => {
            let p =
                ipc::publisher(&conn.node, &channels::HAL_REQUEST).map_err(anyhow::Error::from)?;
            let status = ipc::subscriber(&conn.node, &channels::HAL_STATUS, None)
                .map_err(anyhow::Error::from)?;
            while t0.elapsed() < limit {
                let _ = p.send_copy(channels::HalRequest {
                    seq,
                    kind: channels::HalRequestKind::Disable.code(),
                    ..Default::default()
                });
                std::thread::sleep(Duration::from_millis(20));
                while let Ok(Some(s)) = status.receive() {
                    if s.ack_seq >= seq && s.drives_enabled == 0 {
                        println!("drives disabled at the HAL (the supervisor of domain '{domain}' is not running)");
                        return Ok(());
                    }
                }
            }
            Err(anyhow!(
                "the HAL of domain '{domain}' did not confirm the disable within {limit:?}"
            )
            .into())
        }
        Stop::Abort => {
            let p = ipc::publisher(&conn.node, &channels::CONTROLLER_REQUEST)
                .map_err(anyhow::Error::from)?;
            let status = ipc::subscriber(&conn.node, &channels::CONTROLLER_STATUS, None)
                .map_err(anyhow::Error::from)?;
            while t0.elapsed() < limit {
                let _ = p.send_copy(channels::ControllerRequest {
                    seq,
                    kind: channels::ControllerRequestKind::Abort.code(),
                    ..Default::default()
                });
                std::thread::sleep(Duration::from_millis(20));
                while let Ok(Some(s)) = status.receive() {
                    if s.ack_seq >= seq {
                        println!("the controller dropped its reference and holds position (the supervisor of domain '{domain}' is not running)");
                        return Ok(());
                    }
                }
            }
            Err(anyhow!(
                "the controller of domain '{domain}' did not confirm the abort within {limit:?}"
            )
            .into())
        }
    }
}

fn simple(target: &Target, req: Request) -> Result<(), Failure> {
    let link = Link::open(target)?;
    match link.call(&req)? {
        Response::Done(msg) => {
            println!("{msg}");
            Ok(())
        }
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => unexpected(other),
    }
}

fn unexpected(r: Response) -> Result<(), Failure> {
    Err(anyhow!("unexpected answer from the supervisor: {r:?}").into())
}

/// Polls a job until it ends. `progress`: a progress bar on stderr, when
/// that is a terminal (nothing is added to a pipe or to `--json`).
/// `job_id`, or the cell's current or last job.
fn job_or_last(link: &Link, job_id: Option<u64>) -> Result<u64> {
    if let Some(id) = job_id {
        return Ok(id);
    }
    match link.call(&Request::Status)? {
        Response::Status(s) if s.job_id > 0 => Ok(s.job_id),
        Response::Status(_) => bail!("no job has run on this cell yet (`cellctl run` starts one)"),
        Response::Error(e) => bail!("{e}"),
        other => bail!("unexpected answer from the supervisor: {other:?}"),
    }
}

/// Parses a law by name; `--help` lists the laws.
fn law_parser() -> impl clap::builder::TypedValueParser<Value = Law> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Law::ALL.iter().map(|l| l.name()))
        .try_map(|s| s.parse::<Law>())
}

fn wait_for(link: &Link, job_id: u64, timeout: Duration, progress: bool) -> Result<JobReport> {
    let bar = cell_lab::progress::Steps::new(&format!("job {job_id}"), 1, !progress);
    let t0 = Instant::now();
    loop {
        match link.call(&Request::Job { job_id })? {
            Response::Job(r) if r.finished => return Ok(r),
            Response::Job(r) => bar.at(r.progress, r.total, r.state.name()),
            Response::Error(e) => bail!("{e}"),
            other => bail!("unexpected answer from the supervisor: {other:?}"),
        }
        if t0.elapsed() > timeout {
            bail!(
                "job {job_id} not done after {:.0} s (it keeps running; `cellctl abort` stops it)",
                timeout.as_secs_f64()
            );
        }
        // A lockstep job can finish in a few hundred ms: a coarse poll would
        // be a visible share of its wall time. One call costs the supervisor
        // microseconds.
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// `cellctl rt-runtime`: what `rtgroup::grant` found or did, or why not.
fn rt_runtime() -> Result<(), Failure> {
    match cell_shared::rtgroup::grant() {
        Ok(g) => {
            println!(
                "{}",
                g.line().unwrap_or_else(|| {
                    "no RT group scheduling for this process's cgroup: nothing to give".into()
                })
            );
            Ok(())
        }
        Err(e) => Err(Failure {
            code: 1,
            error: anyhow!(e),
        }),
    }
}

fn services(json: bool) -> Result<(), Failure> {
    let domain = ipc::domain().map_err(anyhow::Error::from)?;
    let live = ipc::list_services(&domain).map_err(anyhow::Error::from)?;
    if live.is_empty() {
        return Err(Failure {
            code: 3,
            error: anyhow!("no cell is running in domain '{domain}' (no live services)"),
        });
    }
    let node = node()?;
    let counts = port_counts(&node);
    output::services(&domain, &live, &counts, json)
}

/// (name, publishers, subscribers) of every contract channel that exists.
fn port_counts(node: &CellNode) -> Vec<(&'static str, usize, usize)> {
    let mut out = Vec::new();
    macro_rules! count {
        ($($spec:expr),*) => {$(
            if let Some((p, s)) = ipc::port_counts(node, &$spec) {
                out.push(($spec.name, p, s));
            }
        )*};
    }
    count!(
        channels::FEEDBACK,
        channels::COMMAND,
        channels::REFERENCE,
        channels::TELEMETRY,
        channels::CONTROLLER_STATUS,
        channels::HAL_STATUS,
        channels::HAL_REQUEST,
        channels::CONTROLLER_REQUEST,
        channels::SUPERVISOR_STATE,
        channels::READER_STATUS
    );
    out
}

/// `cellctl monitor`: the live screen, on this machine's cell or through a
/// bridge (whose policy then decides the keys that move the robot).
fn monitor(target: &Target) -> Result<(), Failure> {
    let link = Link::open(target)?;
    let call = |req: &Request| link.call(req);
    let limits = |cfg: Option<cell_shared::config::CellConfig>| {
        cfg.map(|c| (c.drive.peak_current_a, c.drive.continuous_current_a))
    };
    match target {
        Target::Local => {
            let domain = ipc::domain().map_err(anyhow::Error::from)?;
            // Like every reader: off a realtime cell's loop CPUs.
            cell_readers::taps::keep_out_of_the_loops_way(&domain);
            let node = cell_readers::taps::logger_node(&domain, "cellctl-monitor")?;
            let telemetry =
                cell_readers::taps::open_tap(&node, channels::TELEMETRY.name).and_then(|t| t.ok());
            let stop = |what: Stop| -> Result<String> {
                stopline::send(&domain, what, Duration::from_secs(5))?.map_err(|e| anyhow!("{e}"))
            };
            let readers = || {
                port_counts(&node)
                    .into_iter()
                    .filter(|(n, _, _)| {
                        *n != channels::FEEDBACK.name && *n != channels::COMMAND.name
                    })
                    .map(|(n, _, subs)| (n.to_string(), subs))
                    .collect()
            };
            // The drives' limits from the file the cell runs with.
            let cfg = match link.call(&Request::Status) {
                Ok(Response::Status(s)) => {
                    cell_shared::config::CellConfig::load(std::path::Path::new(&s.config)).ok()
                }
                _ => None,
            };
            monitor::run(monitor::Sources {
                title: format!("cell in domain {domain}"),
                call: &call,
                stop: &stop,
                telemetry,
                readers: &readers,
                limits_a: limits(cfg),
            })?;
        }
        Target::Remote { endpoint, cell, .. } => {
            let cell = cell.clone().unwrap_or_default();
            let Link::Remote { remote, .. } = &link else {
                return Err(anyhow!("a remote target without a remote link").into());
            };
            let info = channels::TELEMETRY.info();
            let telemetry = cell_readers::taps::open_remote(remote, &cell, &info).ok();
            // The bridge sends them on over the cell's stop line.
            let stop = |what: Stop| {
                monitor::answer_text(link.call(&match what {
                    Stop::Abort => Request::Abort,
                    Stop::Disable => Request::Disable,
                }))
            };
            let readers = Vec::new;
            monitor::run(monitor::Sources {
                title: format!("cell {cell} through {endpoint}"),
                call: &call,
                stop: &stop,
                telemetry,
                readers: &readers,
                limits_a: None,
            })?;
        }
    }
    Ok(())
}
