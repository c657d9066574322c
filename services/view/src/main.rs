//! cell-view: a running cell, live in Foxglove or Lichtblick.
//!
//! `cell-view [--listen 127.0.0.1:8765] [--rate HZ] [--config FILE]`
//!
//! A Foxglove WebSocket server (the Foxglove SDK's, protocol
//! `foxglove.websocket.v1`) that attaches to the cell in `CELL_DOMAIN` like the
//! logger: subscriber only, at any time, off a realtime cell's loop CPUs. It
//! serves the telemetry decimated to `--rate` ticks a second (every tick's
//! fields, as protobuf), the controller and HAL status, the supervisor state
//! and the 3-D scene at 50 Hz. Open `ws://ADDRESS` in the app ("Open
//! connection"). Stops on SIGINT/SIGTERM and prints what it served. Exit
//! codes: 0 stopped, 1 failed.

mod serve;

use anyhow::{ensure, Context, Result};
use cell_readers::{scene, taps};
use cell_shared::{ipc, rt};
use clap::Parser;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "cell-view",
    version,
    about = "Serve a running cell to Foxglove or Lichtblick over WebSocket"
)]
struct Args {
    /// Address to listen on. The protocol has no authentication: anyone who
    /// reaches the port sees the cell, so keep it on loopback (the default)
    /// unless the network around it is trusted.
    #[arg(long, default_value = "127.0.0.1:8765")]
    listen: SocketAddr,
    /// Telemetry ticks served per second of cell time (at most the 20 kHz of
    /// the loop).
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Cell config whose geometry draws the scene (default: $CELL_CONFIG, the
    /// running cell's, or config/cell.toml here or above the binaries).
    #[arg(long)]
    config: Option<PathBuf>,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cell-view: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<()> {
    ensure!(
        args.rate.is_finite() && args.rate > 0.0 && args.rate <= 20_000.0,
        "--rate must be a number of ticks per second in (0, 20000], not {}",
        args.rate
    );
    let domain = ipc::domain()?;
    let geometry = scene::config(args.config.as_deref(), true, "cell-view")?.map(|c| c.geometry);
    taps::keep_out_of_the_loops_way(&domain);
    let shutdown = rt::Shutdown::install();
    let server = serve::Server::start(args.listen, &domain, args.rate, geometry.as_ref())
        .with_context(|| format!("serving on {}", args.listen))?;
    eprintln!(
        "cell-view: serving domain '{domain}' on ws://{} (telemetry at {} Hz)",
        server.address(),
        args.rate
    );
    let served = server.run(&domain, &|| shutdown.requested())?;
    println!("{served}");
    Ok(())
}
