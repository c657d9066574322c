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

mod operator;
mod policy;
mod relay;

use anyhow::{Context, Result};
use cell_readers::taps;
use cell_shared::config::{BridgeSection, CellConfig};
use cell_shared::remote::{self, RouterSetup};
use cell_shared::{ipc, rt};
use clap::Parser;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;
use zenoh::Wait;

#[derive(Parser, Debug)]
#[command(
    name = "cell-bridge",
    version,
    about = "Serve a running cell on a zenoh network: status, telemetry, operator commands"
)]
struct Args {
    /// Cell config with the `[bridge]` section (default: $CELL_CONFIG or
    /// config/cell.toml).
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

/// A `tls_*` path of `[bridge]`, relative to the config file's directory.
fn beside(config: &Path, file: &str) -> PathBuf {
    let p = PathBuf::from(file);
    if p.is_absolute() {
        p
    } else {
        config.parent().unwrap_or(Path::new(".")).join(p)
    }
}

fn tls_files(config: &Path, b: &BridgeSection) -> Result<Option<[PathBuf; 3]>> {
    if !b.has_tls() {
        return Ok(None);
    }
    let files = [&b.tls_root_ca, &b.tls_certificate, &b.tls_private_key].map(|f| beside(config, f));
    for f in &files {
        anyhow::ensure!(
            f.is_file(),
            "bridge TLS file {} does not exist",
            f.display()
        );
    }
    Ok(Some(files))
}

fn run(args: Args) -> Result<()> {
    let path = args.config.unwrap_or_else(CellConfig::default_path);
    let config = CellConfig::load(&path)?;
    let domain = ipc::domain()?;
    remote::check_cell_name(&domain)?;
    let b = &config.bridge;
    let tls = tls_files(&path, b)?;
    taps::keep_out_of_the_loops_way(&domain);
    let shutdown = rt::Shutdown::install();
    if b.listen.iter().any(|e| e == remote::LOCAL) {
        remote::ensure_socket_dir()?;
    }
    let listen = b
        .listen
        .iter()
        .map(|e| remote::endpoint(e, Some(&domain)))
        .collect::<Result<Vec<_>, _>>()?;
    if b.loopback_tcp && listen.iter().any(|e| e.starts_with("tcp/")) {
        eprintln!(
            "cell-bridge: warning: bridge.loopback_tcp: every user of this host can reach {} (watch, abort, disable{})",
            listen.iter().filter(|e| e.starts_with("tcp/")).cloned().collect::<Vec<_>>().join(", "),
            if b.allow_control { ", control" } else { "" }
        );
    }
    let zconfig = remote::router_config(&RouterSetup {
        listen: &listen,
        connect: &b.connect,
        tls: tls
            .as_ref()
            .map(|[ca, c, k]| (ca.as_path(), c.as_path(), k.as_path())),
    })?;
    let session = zenoh::open(zconfig)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("opening the zenoh router on {}", listen.join(", ")))?;
    eprintln!(
        "cell-bridge: serving domain '{domain}' as cells/{domain}/ on {} (control {})",
        listen.join(", "),
        if b.allow_control {
            "allowed"
        } else {
            "refused"
        }
    );
    let counters = relay::Counters::new(relay::channels());
    let opts = operator::Options {
        domain: domain.clone(),
        allow_control: b.allow_control,
        config: path.display().to_string(),
        status_period: Duration::from_secs_f64(1.0 / b.status_hz),
    };
    let stop = || shutdown.requested();
    let (relayed, answered) = std::thread::scope(|s| {
        let relay = s.spawn(|| {
            let r = relay::run(&session, &domain, &counters, &stop);
            // A failed relay stops the bridge: a half bridge would look whole.
            shutdown.request();
            r
        });
        let answered = operator::run(&session, &opts, &counters, &stop);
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
    let _ = session.close().wait();
    Ok(())
}
