//! cell-bench: the cell's performance figures, each side by side with its
//! baseline in the same run (docs/performance.md).
//!
//!     cell-bench all [--quick] [--json] [--save FILE]   every figure: the table or one JSON object
//!     cell-bench compute | handoff | lockstep | contention | realtime | trajectory | logger | bridge | alloc
//!     cell-bench table FILE [--markdown]                the table of a saved run
//!
//! Figures that run processes take the machine-wide cell lock the end-to-end
//! tests take, so a benchmark never shares the machine with a test cell. The
//! benchmarks only measure and print; nothing here asserts on timing.

use anyhow::{bail, Context, Result};
use cell_bench::all::{self, All, Headline};
use cell_bench::context::{lock, Ctx};
use cell_bench::figures::{
    alloc, bridge, compute, contention, handoff, lockstep, logger, realtime, trajectory,
};
use cell_bench::table::{Figure, Table};
use cell_bench::{pair, raw, say, sys};
use clap::{Args, Parser, Subcommand};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Counts allocations per thread and serves the pool of the `alloc` figure.
#[global_allocator]
static ALLOCATOR: cell_shared::alloc::Counting = cell_shared::alloc::Counting;

#[derive(Parser, Debug)]
#[command(
    name = "cell-bench",
    version,
    about = "The cell's performance figures, each side by side with its baseline"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Debug, Clone)]
struct Common {
    /// Directory of the cell's release binaries (default: this binary's directory).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Cell config file (default: $CELL_CONFIG or config/cell.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Short runs: the whole `all` within about 45 s (figures are noisier).
    #[arg(long)]
    quick: bool,
}

impl Common {
    fn ctx(&self) -> Result<Ctx> {
        Ctx::new(self.bin_dir.clone(), self.config.clone(), self.quick)
    }

    /// One figure measured under the machine-wide cell lock, then shown.
    fn locked<F: Figure + Serialize>(&self, measure: impl FnOnce(&Ctx) -> Result<F>) -> Result<()> {
        let ctx = self.ctx()?;
        let _l = lock()?;
        let f = measure(&ctx)?;
        self.show(&f, &[&f])
    }

    /// One figure that starts no cell, measured and shown.
    fn unlocked<F: Figure + Serialize>(
        &self,
        measure: impl FnOnce(&Ctx) -> Result<F>,
    ) -> Result<()> {
        let f = measure(&self.ctx()?)?;
        self.show(&f, &[&f])
    }

    /// The figure's JSON with `--json`, else its rows as a table.
    fn show<T: Serialize>(&self, result: &T, figures: &[&dyn Figure]) -> Result<()> {
        if self.json {
            println!("{}", serde_json::to_string(result)?);
        } else {
            print!("{}", Table::of(figures).text());
        }
        Ok(())
    }
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Every figure; `--quick` for the short version.
    All {
        #[command(flatten)]
        common: Common,
        /// Realtime windows and logger-bench length [s] (default 60, --quick 4).
        #[arg(long)]
        seconds: Option<f64>,
        /// Criterion output to include in the table (cargo bench ran first).
        #[arg(long)]
        criterion: Option<PathBuf>,
        /// Wait up to this long [s] for the machine to be quiet (under 25 %
        /// busy) before starting; the table says how busy it was.
        #[arg(long, default_value_t = 0.0)]
        wait_quiet: f64,
        /// Also write every figure's details (all runs, distributions, CPU
        /// shares) to this file as pretty JSON (`cell-bench table` reads it).
        #[arg(long)]
        save: Option<PathBuf>,
    },
    /// The table of a run saved with `all --save`.
    Table {
        file: PathBuf,
        /// Markdown (as in docs/performance.md), headed by when and on what it ran.
        #[arg(long)]
        markdown: bool,
    },
    /// Controller cycle time, IJC and CC, per step (p99 from 100k samples).
    Compute {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        samples: Option<usize>,
    },
    /// Lockstep hand-off (the bench pair) against a raw iceoryx2 ping-pong
    /// interleaved with it; runs the lockstep figure too (its tap job gives the
    /// real cell's rows).
    Handoff {
        #[command(flatten)]
        common: Common,
    },
    /// A new controller process taking over a moving robot against the
    /// in-process hot swap: current step and contour-error excursion
    /// (lockstep), missed commands over 20 swaps, request to effect and
    /// automatic rollback latency (realtime).
    Handover {
        #[command(flatten)]
        common: Common,
    },
    /// Lockstep speed of the real cell with and without a logger (also runs
    /// the hand-off), and with 0, 1, 2 busy processes beside it under the
    /// doorbell and under spin-and-yield.
    Lockstep {
        #[command(flatten)]
        common: Common,
    },
    /// Only the lockstep speed with 0, 1, 2 busy processes beside the cell,
    /// doorbell against spin-and-yield (part of `lockstep`).
    Contention {
        #[command(flatten)]
        common: Common,
    },
    /// Late ticks and missed commands at 20 kHz: cell, cell + logger, stalled logger, bare exchange.
    Realtime {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        seconds: Option<f64>,
        /// Only the bare exchange (no cell).
        #[arg(long)]
        bare_only: bool,
    },
    /// CPU of an idle lockstep cell, resting against ticking as fast as it
    /// goes, beside an idle process; the default job after each.
    Idle {
        #[command(flatten)]
        common: Common,
        /// Length of each idle window [s].
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
    },
    /// The realtime loop's missed commands and late ticks with `cellctl
    /// monitor` open in a terminal (tmux) against without, alternating.
    Monitor {
        #[command(flatten)]
        common: Common,
        /// Length of each window [s].
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Window pairs (without, with).
        #[arg(long, default_value_t = 1)]
        pairs: usize,
    },
    /// Generation time of the default job and of a 10 s job.
    Trajectory {
        #[command(flatten)]
        common: Common,
    },
    /// A loop thread's allocation of a loan's Arc (iceoryx2 0.10) from its pool against the system allocator
    Alloc {
        #[command(flatten)]
        common: Common,
    },
    /// logger-bench (recording a synthetic 20 kHz cell) and its bare subscriber.
    Logger {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Telemetry through cell-bridge and zenoh on loopback against a direct
    /// iceoryx2 reader: loss, one-way latency, the bridge's CPU, and the
    /// realtime counters with and without it (lockstep and realtime).
    Bridge {
        #[command(flatten)]
        common: Common,
        /// Seconds per window (default 60, --quick 4).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Waits up to SECONDS for the machine to be under 25 % busy; prints how long it waited.
    WaitQuiet {
        #[arg(long, default_value_t = 300.0)]
        seconds: f64,
    },
    /// Internal: a load of the busy-machine rows (`cell_lab::load`).
    #[command(hide = true)]
    LoadChild { what: String, nice: i32 },
    /// Internal: the peer process of the raw exchanges.
    #[command(hide = true)]
    Peer {
        /// pong (ping-pong), controller (the hand-off pair) or exchange
        /// (the answering side of a bare realtime exchange).
        mode: String,
        #[arg(long)]
        domain: String,
        #[arg(long, default_value = "spin")]
        poll: String,
        #[arg(long, default_value_t = 50_000)]
        period_ns: u64,
        /// exchange: the setup (`cell_lab::exchange::Setup::to_arg`).
        #[arg(long)]
        setup: Option<String>,
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("cell-bench: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::All {
            common,
            seconds,
            criterion,
            wait_quiet,
            save,
        } => {
            let opts = all::Options {
                seconds,
                criterion,
                wait_quiet_s: wait_quiet,
            };
            every_figure(&common, &opts, save.as_deref())
        }
        Cmd::Table { file, markdown } => {
            let all = read_details(&file)?;
            if markdown {
                print!("{}", all.markdown());
            } else {
                print!("{}", all.table().text());
            }
            Ok(())
        }
        Cmd::Bridge { common, seconds } => common.locked(|ctx| {
            bridge::measure(ctx, seconds.unwrap_or(if ctx.quick { 4.0 } else { 60.0 }))
        }),
        Cmd::Compute { common, samples } => common.locked(|ctx| compute::measure(ctx, samples)),
        Cmd::Handoff { common } => {
            let ctx = common.ctx()?;
            let _l = lock()?;
            let r = lockstep::measure_with_handoff(&ctx)?;
            common.show(&r, &[&r.handoff, &r.lockstep])
        }
        Cmd::Monitor {
            common,
            seconds,
            pairs,
        } => common.locked(|ctx| cell_bench::figures::monitor::measure(ctx, seconds, pairs.max(1))),
        Cmd::Handover { common } => common.locked(cell_bench::figures::handover::measure),
        Cmd::Idle { common, seconds } => {
            common.locked(|ctx| cell_bench::figures::idle::measure(ctx, seconds))
        }
        Cmd::Contention { common } => common.locked(contention::measure),
        Cmd::Lockstep { common } => LockstepRun::show(&common),
        Cmd::Realtime {
            common,
            seconds,
            bare_only,
        } => {
            let s = |ctx: &Ctx| seconds.unwrap_or(realtime::default_seconds(ctx.quick));
            if bare_only {
                common.locked(|ctx| realtime::measure_baselines(ctx, s(ctx)))
            } else {
                common.locked(|ctx| realtime::measure(ctx, s(ctx)))
            }
        }
        // In this process alone: no cell, so no lock.
        Cmd::Trajectory { common } => common.unlocked(trajectory::measure),
        Cmd::Alloc { common } => common.unlocked(alloc::measure),
        Cmd::Logger { common, seconds } => common.locked(|ctx| {
            logger::measure(ctx, seconds.unwrap_or(logger::default_seconds(ctx.quick)))
        }),
        Cmd::WaitQuiet { seconds } => {
            let (w, b) = sys::wait_quiet(Duration::from_secs_f64(seconds), 0.25);
            say(&format!(
                "waited {w:.0} s for a quiet machine; {:.0} % busy now",
                b * 100.0
            ));
            Ok(())
        }
        Cmd::LoadChild { what, nice } => cell_lab::load::child_main(&what, nice),
        Cmd::Peer {
            mode,
            domain,
            poll,
            period_ns,
            setup,
            config,
            out,
        } => match mode.as_str() {
            "controller" => pair::controller_side(
                &domain,
                &config.context("--config")?,
                &out.context("--out")?,
            ),
            "pong" => raw::pong(&domain, &poll),
            "exchange" => {
                let setup = cell_lab::exchange::Setup::parse(&setup.context("--setup")?)
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                Ok(cell_lab::exchange::answer(&domain, setup, period_ns)?)
            }
            other => bail!("unknown peer mode {other}"),
        },
    }
}

/// `cell-bench all`: every figure, saved in full where asked, then the
/// table or the headline JSON.
fn every_figure(common: &Common, opts: &all::Options, save: Option<&Path>) -> Result<()> {
    let ctx = common.ctx()?;
    let all = All::measure(&ctx, opts)?;
    if let Some(path) = save {
        save_details(path, &all)?;
    }
    if common.json {
        println!("{}", serde_json::to_string(&Headline::of(all))?);
    } else {
        print!("{}", all.table().text());
    }
    Ok(())
}

/// Every figure's details as pretty JSON, for `cell-bench table`.
fn save_details(path: &Path, all: &All) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, serde_json::to_string_pretty(all)?)
        .with_context(|| format!("writing {}", path.display()))?;
    say(&format!("details written to {}", path.display()));
    Ok(())
}

fn read_details(path: &Path) -> Result<All> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "{} is not the details of a `cell-bench all --save` run",
            path.display()
        )
    })
}

/// What `cell-bench lockstep` measures.
#[derive(Serialize)]
struct LockstepRun {
    handoff: handoff::Handoff,
    lockstep: lockstep::Lockstep,
    contention: contention::Contention,
}

impl LockstepRun {
    fn show(common: &Common) -> Result<()> {
        let ctx = common.ctx()?;
        let _l = lock()?;
        let contention = contention::measure(&ctx)?;
        let r = lockstep::measure_with_handoff(&ctx)?;
        let run = LockstepRun {
            handoff: r.handoff,
            lockstep: r.lockstep,
            contention,
        };
        let quiet = run
            .lockstep
            .quiet_row(run.handoff.cell.lockstep_tick.median_ns);
        common.show(
            &run,
            &[
                &run.handoff,
                &Rows(vec![quiet]),
                &run.lockstep,
                &run.contention,
            ],
        )
    }
}

/// Rows that need two figures' data.
struct Rows(Vec<cell_bench::table::Row>);

impl Figure for Rows {
    fn rows(&self) -> Vec<cell_bench::table::Row> {
        self.0.clone()
    }
}
