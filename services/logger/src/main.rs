//! cell-logger: attach to a running cell at any time and record its channels to MCAP.
//!
//! `cell-logger [--channels a,b,...] [--out FILE.mcap] [--duration S] [--wait S]`
//!
//! Stops on SIGINT/SIGTERM or after `--duration`, and always finishes the file.
//! Prints one line per channel (samples, bytes, lost) on stdout at the end; the
//! live progress line goes to stderr only when stderr is a terminal. Each
//! channel's attach is a line on stderr, and `cell-logger: all channels
//! attached (N)` follows the last: from then on everything is recorded. Exit codes:
//! 0 recorded, 1 failed, 3 no cell in the domain.

use anyhow::Result;
use cell_logger::recorder::{self, ChunkCompression, RecordOptions};
use cell_logger::taps;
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
    #[arg(long)]
    duration: Option<f64>,
    /// Seconds to wait for the cell's channels to appear before giving up.
    #[arg(long, default_value_t = 5.0)]
    wait: f64,
    /// Chunk compression: none (least CPU next to the loops), lz4 (files about
    /// a quarter smaller during jobs) or zstd (level 1, smallest, most CPU).
    #[arg(long, value_enum, default_value_t = ChunkCompression::default())]
    compression: ChunkCompression,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cell-logger: error: {e:#}");
            if format!("{e}").starts_with("no cell in domain") {
                ExitCode::from(3)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// The logger's nice value where it shares a CPU with a realtime cell's loops
/// (they are all loop CPUs, or the loops are not pinned): below every thread
/// of the cell.
const NICE_ON_LOOP_CPUS: i32 = 15;
/// Off the loops' CPUs it can take nothing from them, and sits beside the
/// cell's other helpers (config `realtime.helper_nice`, 10 as shipped). At 15
/// there, one busy process beside the cell starved it into losing telemetry.
const NICE_OFF_LOOP_CPUS: i32 = 10;

/// Before any thread starts (they inherit it): off the CPUs a realtime
/// cell's loops run on, at a low nice value and I/O priority, so that
/// recording costs the loop nothing. Beside a lockstep cell, whose threads
/// run at nice 0 everywhere and as fast as they can, it takes its fair share
/// (a lockstep result does not depend on the loop's speed). Refusals are not
/// fatal: the logger still records, the loop may then see it.
fn keep_out_of_the_loops_way(domain: &str) {
    let loops = taps::logger_node(domain, "cell-logger-probe")
        .map(|node| taps::loops(&node, Duration::from_millis(50)))
        .ok();
    if loops.is_some_and(|l| l.lockstep) {
        return;
    }
    let pinned = loops.map_or(rt::CpuSet::EMPTY, |l| l.cpus);
    let allowed = rt::CpuSet::allowed();
    let spare = pinned.cpus().fold(allowed, |s, c| s.without(c));
    let (cpus, nice) = if spare.is_empty() || pinned.is_empty() {
        (allowed, NICE_ON_LOOP_CPUS)
    } else {
        (spare, NICE_OFF_LOOP_CPUS)
    };
    let _ = cpus.pin_this_thread();
    let _ = rt::set_nice(nice);
    let _ = rt::io_low();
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
    let domain = ipc::domain()?;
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
    };
    keep_out_of_the_loops_way(&opts.domain);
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
