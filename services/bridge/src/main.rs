//! cell-bridge: the cell's non-real-time face on a zenoh network.
//!
//! `cell-bridge [--config FILE]`
//!
//! Joins the cell in `CELL_DOMAIN` like the logger (subscriber only, at any
//! time, off a realtime cell's loop CPUs) and serves it under
//! `cells/<domain>/` (see `cell_shared::remote`): status, state, faults, every
//! telemetry block and the other recordable channels, and the operator RPC
//! as a queryable. It is a zenoh router on the endpoints of `[bridge]`, so
//! bridges that `connect` to each other make one fleet. The 20 kHz loop
//! never sees it. Stops on SIGINT/SIGTERM and prints what it relayed. Exit
//! codes: 0 stopped, 1 failed.

mod endpoints;
mod operator;
mod policy;
mod relay;

use anyhow::Result;
use cell_readers::taps;
use cell_shared::config::CellConfig;
use cell_shared::remote;
use cell_shared::{ipc, rt};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use zenoh::{Session, Wait};

#[derive(Parser, Debug)]
#[command(
    name = "cell-bridge",
    version,
    about = "Serve a running cell on a zenoh network: status, telemetry, operator commands"
)]
struct Args {
    /// Cell config with the `[bridge]` section (default: $CELL_CONFIG, the
    /// running cell's, ./config/cell.toml, then the installation's).
    #[arg(long)]
    config: Option<PathBuf>,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cell-bridge: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<()> {
    let path = cell_shared::locate::find(args.config.as_deref(), true)?;
    let config = CellConfig::load(&path)?;
    let domain = ipc::domain()?;
    remote::check_cell_name(&domain)?;
    taps::keep_out_of_the_loops_way(&domain);
    let shutdown = rt::Shutdown::install();
    // Sockets are made owner-only; `endpoints` opens those a rule shares.
    // SAFETY: umask has no preconditions.
    unsafe { libc::umask(0o077) };
    let endpoints = endpoints::open(&path, &config.bridge, &domain)?;
    for e in &endpoints {
        if !e.grant.endpoint.is_empty() {
            eprintln!(
                "cell-bridge: serving domain '{domain}' as cells/{domain}/ on {} ({}: {})",
                e.grant.endpoint,
                e.grant.rule_name(),
                e.grant.may.name()
            );
        }
    }
    let counters = relay::Counters::new(relay::channels());
    let listening: Vec<&str> = endpoints
        .iter()
        .map(|e| e.grant.endpoint.as_str())
        .filter(|e| !e.is_empty())
        .collect();
    let listening = listening.join(" ");
    let opts = operator::Options {
        domain: domain.clone(),
        config: path.display().to_string(),
        status_period: Duration::from_secs_f64(1.0 / config.bridge.status_hz),
    };
    let stop = || shutdown.requested();
    let (relayed, answered) = std::thread::scope(|s| {
        let relay = s.spawn(|| {
            let sessions: Vec<&Session> = endpoints.iter().map(|e| &e.session).collect();
            let r = relay::run(&sessions, &domain, &listening, &counters, &stop);
            // A failed relay stops the bridge: a half bridge would look whole.
            shutdown.request();
            r
        });
        let served: Vec<_> = endpoints
            .iter()
            .map(|e| (&e.session, e.grant.clone()))
            .collect();
        let answered = operator::run(&served, &opts, &counters, &stop);
        shutdown.request();
        (relay.join(), answered)
    });
    relayed.map_err(|_| anyhow::anyhow!("the relay thread panicked"))??;
    let answered = answered?;
    for (i, c) in counters.channels.iter().enumerate() {
        use std::sync::atomic::Ordering::Relaxed;
        println!(
            "{:<36} published={} lost={}",
            c.name,
            counters.published[i].load(Relaxed),
            counters.lost[i].load(Relaxed)
        );
    }
    println!(
        "requests={} refused={} malformed={} status_published={}",
        answered.requests, answered.refused, answered.malformed, answered.status_published
    );
    for e in endpoints {
        let _ = e.session.close().wait();
    }
    Ok(())
}
