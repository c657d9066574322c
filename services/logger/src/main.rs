//! cell-logger: attach to a running cell at any time and record its channels to MCAP.
//!
//! `cell-logger [--channels a,b,...] [--out FILE.mcap] [--duration S] [--wait S]`
//! `cell-logger --remote ENDPOINT --cell NAME ...` records the cell NAME on a
//! zenoh network through its `cell-bridge`, into the same file format.
//!
//! Stops on SIGINT/SIGTERM or after `--duration`, and always finishes the file.
//! Prints one line per channel (samples, bytes, lost) on stdout at the end; the
//! live progress line goes to stderr only when stderr is a terminal. Each
//! channel's attach is a line on stderr, and `cell-logger: all channels
//! attached (N)` follows the last: from then on everything is recorded. Exit codes:
//! 0 recorded, 1 failed, 3 no cell in the domain.

use anyhow::Result;
use cell_logger::recorder::{self, ChunkCompression, RecordOptions, Source};
use cell_readers::{scene, taps};
use cell_shared::{ipc, rt};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "cell-logger",
    version,
    about = "Record the cell's live channels to an MCAP file"
)]
struct Args {
    /// Channels to record, full names or suffixes (`telemetry`, `hal/status`);
    /// default: every channel except the two 20 kHz loop channels.
    #[arg(long, value_delimiter = ',')]
    channels: Vec<String>,
    /// Output file; default `<domain>-<UTC date>-<time>.mcap` here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stop after this many seconds of recording.
    #[arg(long, value_parser = cell_shared::process::parse_seconds)]
    duration: Option<f64>,
    /// Seconds to wait for the cell's channels to appear before giving up.
    #[arg(long, default_value_t = 5.0, value_parser = cell_shared::process::parse_seconds)]
    wait: f64,
    /// Chunk compression: none (least CPU next to the loops), lz4 (files about
    /// a quarter smaller during jobs) or zstd (level 1, smallest, most CPU).
    #[arg(long, value_enum, default_value_t = ChunkCompression::default())]
    compression: ChunkCompression,
    /// Write the payloads' raw bytes (encoding `cell-ctypes`, for the Python
    /// ctypes clients) instead of protobuf, which Foxglove decodes as it is.
    #[arg(long)]
    raw: bool,
    /// Leave out the 3-D scene (`cell/view/scene` and `cell/view/path`, drawn from the telemetry).
    #[arg(long)]
    no_scene: bool,
    /// Cell config whose geometry draws the scene, kept in the recording
    /// for replay (default: $CELL_CONFIG, the running cell's, or
    /// config/cell.toml here or above the binaries).
    #[arg(long)]
    config: Option<PathBuf>,
    /// zenoh endpoint of a cell network (a cell-bridge): record a cell on
    /// another host.
    #[arg(long, value_name = "ENDPOINT", requires = "cell")]
    remote: Option<String>,
    /// With --remote: the cell to record (its domain name).
    #[arg(long, value_name = "NAME", requires = "remote")]
    cell: Option<String>,
    /// With --remote: a zenoh config file for this client (TLS certificates).
    #[arg(long, value_name = "FILE", requires = "remote")]
    zenoh_config: Option<PathBuf>,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cell-logger: error: {e:#}");
            let no_cell = format!("{e}").starts_with("no cell in domain")
                || e.chain().any(|c| {
                    c.downcast_ref::<cell_shared::remote::RemoteError>()
                        .is_some_and(|r| {
                            matches!(r, cell_shared::remote::RemoteError::Unreachable { .. })
                        })
                });
            if no_cell {
                ExitCode::from(3)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn seconds(what: &str, s: f64) -> Result<Duration> {
    anyhow::ensure!(
        s.is_finite() && s >= 0.0,
        "{what} must be a number of seconds >= 0, not {s}"
    );
    Ok(Duration::from_secs_f64(s))
}

fn run(args: Args) -> Result<()> {
    let channels = taps::select(&args.channels)?;
    let (domain, source) = match (&args.remote, &args.cell) {
        (Some(endpoint), Some(cell)) => {
            cell_shared::remote::check_cell_name(cell)?;
            let remote = cell_shared::remote::Remote::connect(
                endpoint,
                Some(cell),
                args.zenoh_config.as_deref(),
            )?;
            (cell.clone(), Source::Remote(std::sync::Arc::new(remote)))
        }
        _ => (ipc::domain()?, Source::Local),
    };
    let local = matches!(source, Source::Local);
    let config = scene::config(args.config.as_deref(), local, "cell-logger")?;
    let scene = match &config {
        Some(c) if !args.no_scene => Some(c.geometry.clone()),
        _ => None,
    };
    let opts = RecordOptions {
        out: args.out.unwrap_or_else(|| recorder::default_out(&domain)),
        domain,
        channels,
        duration: args
            .duration
            .map(|d| seconds("--duration", d))
            .transpose()?,
        wait_for_cell: seconds("--wait", args.wait)?,
        progress: recorder::stderr_is_terminal(),
        compression: args.compression,
        raw: args.raw,
        scene,
        config,
        source,
    };
    if matches!(opts.source, Source::Local) {
        taps::keep_out_of_the_loops_way(&opts.domain);
    }
    // iceoryx2's own signal handling is off on the logger's node: one flag, seen
    // by the writer, finishes the file whatever the receiver is doing.
    let shutdown = rt::Shutdown::install();
    let summary = recorder::record(&opts, &|| shutdown.requested())?;
    for line in summary.lines() {
        println!("{line}");
    }
    if summary.dropped_in_memory > 0 {
        eprintln!(
            "cell-logger: warning: the disk fell {} MiB behind; {} samples were dropped (counted as lost)",
            recorder::QUEUE_LIMIT >> 20,
            summary.dropped_in_memory
        );
    }
    Ok(())
}
