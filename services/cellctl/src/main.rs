//! cellctl: the operator's command line for a running cell.
//!
//! Every command talks to the supervisor over the cell's RPC service in the
//! domain `CELL_DOMAIN` (default `cell`). With `--remote ENDPOINT --cell NAME`,
//! status, run, job, switch, enable, disable, abort and clock go to the cell
//! NAME on a zenoh network through its `cell-bridge` instead, with the same
//! output; `--remote ENDPOINT fleet` lists the cells there. Exit codes: 0
//! done, 1 the cell refused or the command failed, 2 bad usage, 3 no cell to
//! talk to.

mod cli;
mod direct;
mod jobs;
mod link;
mod monitor;
mod output;
mod replay;
mod shadow;

use cli::{Cli, Cmd, Experiment, ShadowCmd};
use link::{call, is_no_supervisor, node, Link, Target};

use cell_lab::{ablation, experiment, latency};

use anyhow::{anyhow, Result};
use cell_shared::channels;
use cell_shared::ipc::{self, CallError, CellNode};
use cell_shared::remote::{Remote, RemoteError};
use cell_shared::rpc::{Request, Response};
use cell_shared::stopline::{self, Stop};
use clap::Parser;
use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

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
        Cmd::Status { json } => status(target, json),
        Cmd::Run(args) => jobs::run(&Link::open(target)?, args),
        Cmd::Job { job_id, wait, json } => jobs::job(&Link::open(target)?, job_id, wait, json),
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
        Cmd::Switch { controller, json } => jobs::switch(&Link::open(target)?, controller, json),
        Cmd::Experiment { which } => experiment(which),
        Cmd::Clock { clock } => simple(
            target,
            Request::Clock {
                clock: clock.name().into(),
            },
        ),
        Cmd::Report { file, out, json } => report(&file, out.as_deref(), json),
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
            let out = out.as_deref();
            match load {
                true => latency::qualify(&config, seconds, loads.as_deref(), out, json)?,
                false => latency::run(&config, seconds, all, out, json)?,
            }
            Ok(())
        }
        Cmd::LatencyLoad { what, nice } => Ok(cell_lab::load::child_main(&what, nice)?),
        Cmd::Replay {
            file,
            controller,
            config,
            json,
        } => replay::command(&file, config.as_deref(), controller, json),
        Cmd::LatencyAnswer {
            domain,
            setup,
            period_ns,
        } => Ok(latency::answer(&domain, &setup, period_ns)?),
        Cmd::Enable => simple(target, Request::Enable),
        // The bridge sends them on over the cell's stop line.
        Cmd::Disable if matches!(target, Target::Remote { .. }) => simple(target, Request::Disable),
        Cmd::Abort if matches!(target, Target::Remote { .. }) => simple(target, Request::Abort),
        Cmd::Disable => direct::stop(Stop::Disable),
        Cmd::Abort => direct::stop(Stop::Abort),
    }
}

/// `cellctl status`: the supervisor's answer, or without a supervisor what
/// the loops publish themselves.
fn status(target: &Target, json: bool) -> Result<(), Failure> {
    let link = Link::open(target)?;
    match link.call(&Request::Status) {
        Ok(Response::Status(s)) => output::status(&s, json),
        Ok(other) => unexpected(other),
        Err(e) if is_no_supervisor(&e) => match &link {
            Link::Local(conn) => direct::without_supervisor(conn, json),
            Link::Remote { .. } => Err(e.into()),
        },
        Err(e) => Err(e.into()),
    }
}

/// `cellctl experiment ...`: the lab's runs against the local cell.
fn experiment(which: Experiment) -> Result<(), Failure> {
    match which {
        Experiment::Switch { after, json } => {
            let node = node()?;
            let rpc = |r: &Request| call(&node, r);
            experiment::switch(&node, &rpc, after, json)?;
        }
        Experiment::Paper {
            out,
            clock,
            plant_name,
            json,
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
        }
        Experiment::Ablation { out, plant, json } => ablation::ablation(&plant, &out, json)?,
    }
    Ok(())
}

/// `cellctl report FILE`: a recording's figures, and its plots with `--out`.
fn report(file: &Path, out: Option<&Path>, json: bool) -> Result<(), Failure> {
    let steps = cell_lab::progress::Steps::new("report", 0, json);
    steps.doing(match out {
        Some(d) => format!("{}: figures and plots into {}", file.display(), d.display()),
        None => format!("{}: figures", file.display()),
    });
    let v = cell_readers::report::report(file, out)?;
    drop(steps);
    output::report(&v, json)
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
