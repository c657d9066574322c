//! cell-bench: the cell's performance figures, each side by side with its
//! baseline in the same run (issue 6; README "Performance").
//!
//!     cell-bench all [--quick] [--json]     every figure, a table or one JSON object
//!     cell-bench compute | handoff | lockstep | realtime | trajectory | logger
//!
//! Figures that run processes take the machine-wide cell lock the end-to-end
//! tests take, so a benchmark never shares the machine with a test cell. The
//! benchmarks only measure and print; nothing here asserts on timing.

#![recursion_limit = "256"]

use anyhow::{bail, Context, Result};
use cell_bench::cell::{self, Cell, TelemetryTap};
use cell_bench::compute::{self, Replay, Scenario};
use cell_bench::pair;
use cell_bench::raw;
use cell_bench::stats::{ratio, round1, Summary};
use cell_bench::sys;
use cell_shared::config::{CellConfig, Law};
use cell_shared::kinematics::Delta;
use cell_supervisor::job::{build_job, JobOptions};
use cell_supervisor::trajectory::spiral;
use clap::{Args, Parser, Subcommand};
use nalgebra::Vector3;
use serde_json::{json, Map, Value};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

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
        /// shares) to this file as pretty JSON.
        #[arg(long)]
        save: Option<PathBuf>,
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
    /// Lockstep speed of the real cell with and without a logger (also runs the hand-off).
    Lockstep {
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
    /// Generation time of the default job and of a 10 s job.
    Trajectory {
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
    /// Waits up to SECONDS for the machine to be under 25 % busy; prints how long it waited.
    WaitQuiet {
        #[arg(long, default_value_t = 300.0)]
        seconds: f64,
    },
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
        /// exchange: the setup (`cell_shared::exchange::Setup::to_arg`).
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

struct Ctx {
    bins: PathBuf,
    config_path: PathBuf,
    cfg: CellConfig,
    quick: bool,
    tag: String,
}

impl Ctx {
    fn new(c: &Common) -> Result<Ctx> {
        let bins = match &c.bin_dir {
            Some(d) => d.clone(),
            None => std::env::current_exe()?
                .parent()
                .context("binary directory")?
                .to_path_buf(),
        };
        for b in [
            "cell-hal",
            "cell-controller",
            "cell-supervisor",
            "cellctl",
            "cell-logger",
        ] {
            if !bins.join(b).exists() {
                bail!(
                    "{} not found: build the cell first (cargo build --release --bins)",
                    bins.join(b).display()
                );
            }
        }
        let config_path = c.config.clone().unwrap_or_else(CellConfig::default_path);
        let cfg = CellConfig::load(&config_path)?;
        Ok(Ctx {
            bins,
            config_path,
            cfg,
            quick: c.quick,
            tag: format!("{}", std::process::id() % 100_000),
        })
    }

    fn domain(&self, what: &str) -> String {
        format!("bench{}{}", self.tag, what)
    }
}

fn lock() -> Result<sys::CellLock> {
    let (l, waited) = sys::lock().context("taking the cell lock")?;
    if waited > Duration::from_millis(100) {
        eprintln!(
            "cell-bench: waited {:.1} s for the cell lock (a test cell was running)",
            waited.as_secs_f64()
        );
    }
    Ok(l)
}

fn say(msg: &str) {
    eprintln!("cell-bench: {msg}");
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Peer {
            mode,
            domain,
            poll,
            period_ns,
            setup,
            config,
            out,
        } => match mode.as_str() {
            "controller" => cell_bench::pair::controller_side(
                &domain,
                &config.context("--config")?,
                &out.context("--out")?,
            ),
            "pong" => raw::pong(&domain, &poll),
            "exchange" => {
                let setup = cell_shared::exchange::Setup::parse(&setup.context("--setup")?)
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                Ok(cell_shared::exchange::answer(&domain, setup, period_ns)?)
            }
            other => bail!("unknown peer mode {other}"),
        },
        Cmd::All {
            common,
            seconds,
            criterion,
            wait_quiet,
            save,
        } => {
            let ctx = Ctx::new(&common)?;
            let seconds = seconds.unwrap_or(if ctx.quick { 4.0 } else { 60.0 });
            let t0 = Instant::now();
            let mut waited = (0.0, f64::NAN);
            if wait_quiet > 0.0 {
                say(&format!(
                    "waiting up to {wait_quiet} s for the machine to be quiet"
                ));
                waited = sys::wait_quiet(Duration::from_secs_f64(wait_quiet), 0.25);
            }
            let _l = lock()?;
            let mut r = Map::new();
            let mut machine = sys::machine(Duration::from_millis(500));
            machine["waited_for_quiet_s"] = json!(round1(waited.0));
            r.insert("machine".into(), machine);
            let mut loads = Map::new();
            let load = sys::Load::start();
            r.insert("compute".into(), fig_compute(&ctx, None)?);
            r.insert("trajectory".into(), fig_trajectory(&ctx)?);
            loads.insert("compute".into(), load.json());
            let load = sys::Load::start();
            let (h, l) = fig_lockstep(&ctx)?;
            loads.insert("lockstep".into(), load.json());
            r.insert("handoff".into(), h);
            r.insert("lockstep".into(), l);
            let load = sys::Load::start();
            r.insert("realtime".into(), fig_realtime(&ctx, seconds)?);
            loads.insert("realtime".into(), load.json());
            let logger_s = if ctx.quick { 2.0 } else { seconds };
            let load = sys::Load::start();
            r.insert("logger".into(), fig_logger(&ctx, logger_s)?);
            loads.insert("logger".into(), load.json());
            r.insert("foreign_load".into(), Value::Object(loads));
            if let Some(dir) = criterion {
                r.insert("criterion".into(), criterion_results(&dir));
            }
            r.insert("machine_after".into(), json!({"loadavg": sys::loadavg()}));
            r.insert("wall_s".into(), json!(round1(t0.elapsed().as_secs_f64())));
            let all = Value::Object(r);
            if let Some(path) = &save {
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                }
                std::fs::write(path, serde_json::to_string_pretty(&all)?)
                    .with_context(|| format!("writing {}", path.display()))?;
                say(&format!("details written to {}", path.display()));
            }
            if common.json {
                println!("{}", serde_json::to_string(&summary_json(&all))?);
            } else {
                print_table(&all);
            }
            Ok(())
        }
        Cmd::WaitQuiet { seconds } => {
            let (w, b) = sys::wait_quiet(Duration::from_secs_f64(seconds), 0.25);
            say(&format!(
                "waited {w:.0} s for a quiet machine; {:.0} % busy now",
                b * 100.0
            ));
            Ok(())
        }
        Cmd::Compute { common, samples } => {
            let ctx = Ctx::new(&common)?;
            let _l = lock()?;
            emit(&common, fig_compute(&ctx, samples)?)
        }
        Cmd::Handoff { common } | Cmd::Lockstep { common } => {
            let ctx = Ctx::new(&common)?;
            let _l = lock()?;
            let (h, l) = fig_lockstep(&ctx)?;
            emit(&common, json!({"handoff": h, "lockstep": l}))
        }
        Cmd::Realtime {
            common,
            seconds,
            bare_only,
        } => {
            let ctx = Ctx::new(&common)?;
            let _l = lock()?;
            let s = seconds.unwrap_or(if ctx.quick { 4.0 } else { 60.0 });
            if bare_only {
                let b = cell_bench::figures::realtime::baselines(
                    &|what| ctx.domain(what),
                    &ctx.cfg,
                    s,
                    "only",
                )?;
                return emit(&common, serde_json::to_value(b)?);
            }
            emit(&common, fig_realtime(&ctx, s)?)
        }
        Cmd::Trajectory { common } => {
            let ctx = Ctx::new(&common)?;
            emit(&common, fig_trajectory(&ctx)?)
        }
        Cmd::Logger { common, seconds } => {
            let ctx = Ctx::new(&common)?;
            let _l = lock()?;
            let s = seconds.unwrap_or(if ctx.quick { 2.0 } else { 60.0 });
            emit(&common, fig_logger(&ctx, s)?)
        }
    }
}

fn emit(c: &Common, v: Value) -> Result<()> {
    if c.json {
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
}

// ---------------------------------------------------------------- compute

fn fig_compute(ctx: &Ctx, samples: Option<usize>) -> Result<Value> {
    let n = samples.unwrap_or(if ctx.quick { 30_000 } else { 100_000 });
    say(&format!(
        "compute: recording the default job in closed loop (IJC, CC), then {n} timed cycles each"
    ));
    let mut out = Map::new();
    let mut figures = Vec::new();
    for law in [Law::Ijc, Law::Cc] {
        let sc = Scenario::record(&ctx.cfg, law)?;
        let mut rp = Replay::new(&sc);
        let _ = rp.timed(5_000);
        let t = Summary::of_u64(&rp.timed(n));
        // Throughput over stretches (no per-step clock read), like criterion.
        let mut rp2 = Replay::new(&sc);
        let (mut steps, mut d) = (0u64, Duration::ZERO);
        while steps < n as u64 {
            let (m, dt) = rp2.run(n as u64 - steps);
            steps += m;
            d += dt;
        }
        let mean_batch = d.as_nanos() as f64 / steps as f64;
        let mut rp3 = Replay::new(&sc);
        let _ = rp3.timed_answer(5_000);
        let answer = Summary::of_u64(&rp3.timed_answer(n));
        out.insert(
            law.name().into(),
            json!({"per_step": t.json(), "per_answer": answer.json(), "mean_batched_ns": round1(mean_batch), "job_ticks": sc.feedback.len()}),
        );
        if law == Law::Ijc {
            let e = Summary::of_u64(&compute::timed_empty(&sc, n));
            out.insert("empty".into(), json!({"per_step": e.json()}));
            // The first ticks fault pages in; the HAL's steady state is what counts.
            let skip = sc.plant_step_ns.len().min(5_000);
            let p = Summary::of_u64(&sc.plant_step_ns[skip..]);
            out.insert("plant_step".into(), json!({"per_step": p.json()}));
        }
        figures.push(t);
    }
    let clock = Summary::of_u64(&compute::clock_overhead(n));
    out.insert("clock_read".into(), clock.json());
    let (ijc, cc) = (figures[0], figures[1]);
    out.insert("cc_p99_ns".into(), json!(round1(cc.p99)));
    out.insert("cc_mean_ns".into(), json!(round1(cc.mean)));
    out.insert("cc_over_ijc_p99".into(), json!(ratio(cc.p99, ijc.p99)));
    out.insert(
        "cc_p99_budget_share".into(),
        json!(cc.p99 / ctx.cfg.period_ns() as f64),
    );
    out.insert("samples".into(), json!(n));
    Ok(Value::Object(out))
}

// ---------------------------------------------------------------- trajectory

fn fig_trajectory(ctx: &Ctx) -> Result<Value> {
    let runs = if ctx.quick { 3 } else { 10 };
    say(&format!(
        "trajectory: building the default job and a 10 s job, {runs} times each"
    ));
    let cfg = &ctx.cfg;
    let delta = Delta::new(&cfg.geometry);
    let home = Vector3::from(cfg.geometry.home_m);
    let time = |path: &[Vector3<f64>]| -> Result<(Summary, usize)> {
        let mut ms = Vec::new();
        let mut samples = 0;
        for _ in 0..runs {
            let t0 = Instant::now();
            let job = build_job(
                &delta,
                cfg,
                home,
                path,
                cfg.supervisor.feed_m_s,
                JobOptions::default(),
            )
            .map_err(|e| anyhow::anyhow!("building the job: {e}"))?;
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
            samples = job.samples.len();
        }
        Ok((Summary::of(&mut ms), samples))
    };
    let default_path = cell_supervisor::trajectory::default_spiral(&cfg.supervisor);
    let (d, dn) = time(&default_path)?;
    // The criterion bench's 10 s job: 11.2 turns of the default spiral's size.
    let turns = 11.2;
    let long = spiral(
        Vector3::new(0.0, 0.0, -0.055),
        0.010,
        0.020,
        turns,
        (turns * 64.0) as usize + 1,
    );
    let (l, ln) = time(&long)?;
    Ok(json!({
        "default_job": {"samples": dn, "median_ms": round3(d.median), "max_ms": round3(d.max)},
        "job_10s": {"samples": ln, "seconds": ln as f64 * cfg.period_s(), "median_ms": round3(l.median), "max_ms": round3(l.max)},
        "runs": runs,
    }))
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

// ---------------------------------------------------------------- lockstep

fn job_speed(cell: &Cell, what: &str) -> Result<Value> {
    let pids = cell.pids();
    let c0 = cell::cpu_of(&pids);
    let (s, wall) = cell.run_job(&[])?;
    let c1 = cell::cpu_of(&pids);
    let dur = s["duration_s"].as_f64().unwrap_or(0.0);
    let run = s["speed_x"].as_f64().unwrap_or(f64::NAN);
    say(&format!(
        "lockstep: {what}: {dur:.3} s simulated at {run:.2}x while running; \
         {wall:.3} s wall per job = {:.2}x end to end",
        dur / wall
    ));
    Ok(json!({
        "duration_s": dur,
        "wall_s": round3(wall),
        // The job's ticks alone (the summary's speed_x): the cell's simulation speed.
        "speed_x": run,
        "run_wall_s": s["wall_s"],
        // `cellctl run --wait` from start to exit: planning and round trips too.
        "end_to_end_x": dur / wall,
        "ticks_missing": s["ticks_missing"],
        "underruns": s["underruns"],
        "cpu_share": cell::cpu_share(&c0, &c1, wall),
    }))
}

fn median(v: &mut [f64]) -> f64 {
    Summary::of(v).median
}

/// Share of the summed tick time spent in ticks longer than `ns`.
fn share_over(ticks: &[u64], ns: u64) -> f64 {
    let total: u64 = ticks.iter().sum();
    let slow: u64 = ticks.iter().filter(|&&t| t > ns).sum();
    if total == 0 {
        0.0
    } else {
        slow as f64 / total as f64
    }
}

/// How long a logger runs before the first job it is measured in: past its
/// start-up, as a logger attached to a running cell is.
const LOGGER_SETTLE: Duration = Duration::from_secs(1);

/// The lockstep cell: speed with and without a logger and a job under the
/// telemetry tap (the real cell's hand-off rows); then, the cell gone, the
/// hand-off pair interleaved with its raw ping-pong, and the raw ping-pong in
/// processes of its own.
fn fig_lockstep(ctx: &Ctx) -> Result<(Value, Value)> {
    // Rounds of: jobs without a logger; a logger attached (LOGGER_SETTLE
    // before) for a block of jobs; the same with lz4; one job right after a
    // fresh logger's attach, whose start-up (mapping the channels, first
    // buffers) then lands in the job.
    let (rounds, per_block) = if ctx.quick { (1, 1) } else { (3, 3) };
    let domain = ctx.domain("ls");
    say(&format!("lockstep: starting the cell in domain {domain}"));
    let mut c = Cell::start(&ctx.bins, &ctx.config_path, &domain, "--lockstep")?;
    let start_faults = c.start_faults.clone();
    let mcap = c.dir.join("bench.mcap");
    let lz4_mcap = c.dir.join("bench-lz4.mcap");
    let fresh_mcap = c.dir.join("bench-fresh.mcap");
    let mut plain = Vec::new();
    let mut logged = Vec::new();
    let mut logged_lz4 = Vec::new();
    let mut fresh = Vec::new();
    let mut logger_lines = String::new();
    if !ctx.quick {
        // Warm-up: the first job pays for page faults and cold caches.
        let _ = job_speed(&c, "warm-up job")?;
    }
    let block = |c: &Cell, runs: &mut Vec<Value>, what: &str| -> Result<()> {
        for _ in 0..per_block {
            runs.push(job_speed(c, what)?);
        }
        Ok(())
    };
    for _ in 0..rounds {
        block(&c, &mut plain, "default job, no logger")?;
        c.attach_logger(&mcap, &[])?;
        std::thread::sleep(LOGGER_SETTLE);
        block(&c, &mut logged, "default job, cell-logger attached")?;
        logger_lines = c.detach_logger();
        // What the default (no compression) saves, side by side.
        c.attach_logger(&lz4_mcap, &["--compression", "lz4"])?;
        std::thread::sleep(LOGGER_SETTLE);
        block(
            &c,
            &mut logged_lz4,
            "default job, cell-logger --compression lz4",
        )?;
        c.detach_logger();
        c.attach_logger(&fresh_mcap, &[])?;
        fresh.push(job_speed(&c, "default job, cell-logger just attached")?);
        c.detach_logger();
    }
    let file_bytes = |f: &Path| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
    let (mcap_bytes, lz4_mcap_bytes) = (file_bytes(&mcap), file_bytes(&lz4_mcap));
    // Hand-off: per-tick timing from the controller's own telemetry.
    let tap = TelemetryTap::start(&domain)?;
    let tapped = job_speed(&c, "default job, telemetry tap (hand-off)")?;
    std::thread::sleep(Duration::from_millis(200));
    let (ticks, tap_lost) = tap.stop()?;
    let status = c.status().unwrap_or(Value::Null);
    drop(c);
    let hd = cell::handoff(&ticks);

    // The pair with the raw ping-pong interleaved in blocks of a few
    // milliseconds, in the same two processes: the host moves the VM's cores
    // between faster and slower placements every few tenths of a second, and
    // blocks put both on the same placements (pair.rs).
    // Each run has its own processes and shared memory, and runs differ by
    // more than blocks within a run do: several runs.
    let (pair_runs, pair_blocks, own_rounds) = if ctx.quick {
        (3, 20, 30_000)
    } else {
        (8, 50, 200_000)
    };
    let mut pr = pair::PairRun::default();
    for r in 0..pair_runs {
        say(&format!(
            "handoff {}/{pair_runs}: HAL/controller pair (real Hal, Plant, Cycle and channels) and raw iceoryx2 ping-pong, {pair_blocks} blocks of {} ticks each, interleaved",
            r + 1,
            pair::BLOCK
        ));
        pr.extend(pair::run(
            &ctx.cfg,
            &ctx.config_path,
            &ctx.domain(&format!("pr{r}")),
            pair_blocks,
        )?);
    }
    say(&format!(
        "handoff: raw iceoryx2 ping-pong in processes of its own, {own_rounds} round trips (busy poll)"
    ));
    let pp = raw::ping_pong(
        &ctx.domain("pp"),
        own_rounds,
        2_000,
        Duration::from_secs(20),
        "spin",
    )?;
    let pp_backoff = if ctx.quick {
        None
    } else {
        say("handoff: raw ping-pong with the cell's rt::backoff polling on the answering side");
        Some(raw::ping_pong(
            &ctx.domain("pb"),
            own_rounds,
            2_000,
            Duration::from_secs(20),
            "backoff",
        )?)
    };

    let pair_h = Summary::of_u64(&pr.handoff);
    let raw_h = Summary::of_u64(&pr.raw.handoff);
    let cell_out = Summary::of_u64(&hd.out);
    let raw_out = Summary::of_u64(&pr.raw.out);
    let block_ratio = Summary::of(&mut pr.block_ratio);
    let handoff = json!({
        "method": "pair: the HAL's tick logic, plant and lockstep wait and the controller's Cycle and loop over the cell's channels in two processes, stamped per tick, hand-off = round trip minus the controller's receive-to-sent time; raw: busy-polling iceoryx2 ping-pong of HalFeedback/CurrentCommand on bare services between the same two processes, in blocks interleaved with the pair's, minus the peer's receive-to-sent time (raw_own_processes: the same in two processes of its own, run after); block_ratio: per block, the pair's median over the raw block's next to it; cell: per-tick telemetry of the real binaries in a lockstep default job",
        "pair": {
            "handoff": pair_h.json(),
            "out_leg": Summary::of_u64(&pr.out).json(),
            "back_leg": Summary::of_u64(&pr.back).json(),
            "controller": Summary::of_u64(&pr.ctl).json(),
            "rtt": Summary::of_u64(&pr.rtt).json(),
            "plant_step": Summary::of_u64(&pr.plant_step).json(),
            "ticks": pr.handoff.len(),
        },
        "raw": {
            "handoff": raw_h.json(),
            "rtt": Summary::of_u64(&pr.raw.rtt).json(),
            "out_leg": raw_out.json(),
            "back_leg": Summary::of_u64(&pr.raw.back).json(),
            "rounds": pr.raw.handoff.len(),
            "lost": pr.raw.lost,
            "interleaved_with_pair": true,
        },
        "blocks": pr.block_ratio.len(),
        "block_ticks": pair::BLOCK,
        "block_ratio": {
            "median": round3(block_ratio.median),
            "mean": round3(block_ratio.mean),
            "max": round3(block_ratio.max),
        },
        "raw_own_processes": {
            "handoff": Summary::of_u64(&pp.handoff).json(),
            "rtt": Summary::of_u64(&pp.rtt).json(),
            "out_leg": Summary::of_u64(&pp.out).json(),
            "back_leg": Summary::of_u64(&pp.back).json(),
            "rounds": pp.handoff.len(),
            "lost": pp.lost,
            "cpu_share": {"ping": pp.own_cpu_s / pp.wall_s, "pong": pp.peer_cpu_s / pp.wall_s},
        },
        "raw_backoff": pp_backoff.as_ref().map(|b| json!({
            "handoff": Summary::of_u64(&b.handoff).json(),
            "rtt": Summary::of_u64(&b.rtt).json(),
            "out_leg": Summary::of_u64(&b.out).json(),
        })),
        "cell": {
            "lockstep_tick": Summary::of_u64(&hd.tick).json(),
            "out_leg": cell_out.json(),
            "tick_minus_controller": Summary::of_u64(&hd.handoff).json(),
            "back_leg_plant_and_hal_turnaround": Summary::of_u64(&hd.back).json(),
            "controller_compute": Summary::of_u64(&hd.compute).json(),
            "ticks": hd.handoff.len(),
            "wall_share_in_ticks_over_20us": share_over(&hd.tick, 20_000),
            "wall_share_in_ticks_over_1ms": share_over(&hd.tick, 1_000_000),
            "ticks_over_20us": hd.tick.iter().filter(|&&t| t > 20_000).count(),
            "telemetry_lost": tap_lost,
            "hal_compute_mean_ns": status["hal_loop"]["compute_mean_ns"],
            "hal_period_mean_ns": status["hal_loop"]["period_mean_ns"],
        },
        // The figure: blocks side by side, so the host's placement of the
        // cores cancels; the pooled medians mix placements in whatever shares
        // the two sides happened to get.
        "ratio": round3(block_ratio.median),
        "ratio_median": ratio(pair_h.median, raw_h.median),
        "ratio_p99": ratio(pair_h.p99, raw_h.p99),
        "runs": pair_runs,
        "cell_out_leg_ratio_median": ratio(cell_out.median, raw_out.median),
        "goal_median_ratio": 1.25,
    });
    let speeds = |v: &[Value], key: &str| -> f64 {
        let mut s: Vec<f64> = v.iter().filter_map(|x| x[key].as_f64()).collect();
        median(&mut s)
    };
    let (sp, sl) = (speeds(&plain, "speed_x"), speeds(&logged, "speed_x"));
    let (sz, sf) = (speeds(&logged_lz4, "speed_x"), speeds(&fresh, "speed_x"));
    let (ep, el) = (
        speeds(&plain, "end_to_end_x"),
        speeds(&logged, "end_to_end_x"),
    );
    let lockstep = json!({
        "speed_x_with_logger": sl,
        "speed_x_without_logger": sp,
        "logger_ratio": ratio(sl, sp),
        "speed_x_with_logger_lz4": sz,
        "logger_lz4_ratio": ratio(sz, sp),
        "speed_x_with_fresh_logger": sf,
        "fresh_logger_ratio": ratio(sf, sp),
        "logger_settle_s": LOGGER_SETTLE.as_secs_f64(),
        "end_to_end_x_with_logger": el,
        "end_to_end_x_without_logger": ep,
        "with_telemetry_tap": tapped,
        "runs_without_logger": plain,
        "runs_with_logger": logged,
        "runs_with_logger_lz4": logged_lz4,
        "runs_with_fresh_logger": fresh,
        "mcap_bytes": mcap_bytes,
        "lz4_mcap_bytes": lz4_mcap_bytes,
        "cell_start_faults": start_faults,
        "logger_summary": logger_lines.lines().filter(|l| !l.contains("INFO")).collect::<Vec<_>>(),
        "goal_x": 10.0,
    });
    Ok((handoff, lockstep))
}

// ---------------------------------------------------------------- realtime

/// Figure 4 (`figures::realtime`): windows of `seconds` (pairs without and
/// with a logger), baselines of `seconds` per setup in all.
fn fig_realtime(ctx: &Ctx, seconds: f64) -> Result<Value> {
    let pairs = if ctx.quick { 1 } else { 3 };
    let window = if ctx.quick { seconds } else { seconds / 3.0 };
    let baseline = if ctx.quick { 2.0 } else { 10.0 };
    let r = cell_bench::figures::realtime::measure(
        &ctx.bins,
        &ctx.config_path,
        &ctx.cfg,
        &|what| ctx.domain(what),
        window,
        pairs,
        baseline,
    )?;
    Ok(serde_json::to_value(r)?)
}

// ---------------------------------------------------------------- logger

fn fig_logger(ctx: &Ctx, seconds: f64) -> Result<Value> {
    let exe = ctx.bins.join("logger-bench");
    if !exe.exists() {
        return Ok(json!({"error": format!("{} not found", exe.display())}));
    }
    say(&format!("logger: logger-bench --seconds {seconds}"));
    let out = Command::new(&exe)
        .args(["--seconds", &seconds.to_string()])
        .output()
        .with_context(|| format!("running {}", exe.display()))?;
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let pct = |key: &str| -> Vec<f64> {
        text.lines()
            .find(|l| l.contains(key))
            .map(|l| {
                l.split_whitespace()
                    .filter_map(|w| w.strip_suffix('%').and_then(|x| x.parse().ok()))
                    .collect()
            })
            .unwrap_or_default()
    };
    let nums = |key: &str| -> Vec<f64> {
        text.lines()
            .find(|l| l.trim_start().starts_with(key))
            .map(|l| {
                l.split_whitespace()
                    .filter_map(|w| w.parse().ok())
                    .collect()
            })
            .unwrap_or_default()
    };
    let whole = pct("CPU share of one core (whole run)");
    let steady = pct("CPU share of one core (after 2 s)");
    let lost = nums("lost");
    let samples = nums("samples (messages)");
    let mb = text
        .lines()
        .find(|l| l.contains("MCAP bytes per minute"))
        .and_then(|l| l.split_whitespace().rev().nth(1)?.parse::<f64>().ok());
    Ok(json!({
        "seconds": seconds,
        "pass": out.status.success(),
        "logger_cpu_share": whole.first().map(|x| x / 100.0),
        "bare_subscriber_cpu_share": whole.get(1).map(|x| x / 100.0),
        "logger_cpu_share_after_2s": steady.first().map(|x| x / 100.0),
        "cpu_ratio": match (whole.first(), whole.get(1)) { (Some(a), Some(b)) => ratio(*a, *b), _ => None },
        "messages": samples.first(),
        "bare_messages": samples.get(1),
        "lost": lost.first(),
        "mcap_mb_per_minute": mb,
        "budget_cpu_share": 0.15,
    }))
}

fn criterion_results(dir: &Path) -> Value {
    let mut m = Map::new();
    for id in [
        "cycle/empty",
        "cycle/ijc",
        "cycle/cc",
        "trajectory/build_job_10s_20khz",
    ] {
        let p = dir.join(id).join("new/estimates.json");
        if let Ok(t) = std::fs::read_to_string(&p) {
            if let Ok(v) = serde_json::from_str::<Value>(&t) {
                m.insert(
                    id.into(),
                    json!({
                        "mean_ns": v["mean"]["point_estimate"],
                        "median_ns": v["median"]["point_estimate"],
                    }),
                );
            }
        }
    }
    Value::Object(m)
}

// ---------------------------------------------------------------- output

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// The one JSON object of `--json`: the ratios and headline figures first,
/// everything measured under `details`.
fn summary_json(all: &Value) -> Value {
    let rt = RtHeadline::of(&all["realtime"]);
    let h = &all["handoff"];
    let c = &all["compute"];
    let l = &all["lockstep"];
    let r = &all["realtime"];
    let lg = &all["logger"];
    let m = &all["machine"];
    json!({
        "handoff_ratio": h["ratio"],
        "handoff_pooled_ratio": h["ratio_median"],
        "handoff_p99_ratio": h["ratio_p99"],
        "handoff_cell_median_ns": h["pair"]["handoff"]["median_ns"],
        "handoff_cell_p99_ns": h["pair"]["handoff"]["p99_ns"],
        "handoff_cell_out_leg_ratio": h["cell_out_leg_ratio_median"],
        "handoff_raw_median_ns": h["raw"]["handoff"]["median_ns"],
        "handoff_raw_p99_ns": h["raw"]["handoff"]["p99_ns"],
        "lockstep_tick_median_ns": h["cell"]["lockstep_tick"]["median_ns"],
        "ijc_mean_ns": c["ijc"]["per_step"]["mean_ns"],
        "ijc_p99_ns": c["ijc"]["per_step"]["p99_ns"],
        "cc_mean_ns": c["cc"]["per_step"]["mean_ns"],
        "cc_p99_ns": c["cc"]["per_step"]["p99_ns"],
        "empty_cycle_p99_ns": c["empty"]["per_step"]["p99_ns"],
        "plant_step_median_ns": c["plant_step"]["per_step"]["median_ns"],
        "cc_over_ijc_p99": c["cc_over_ijc_p99"],
        "lockstep_speed_x": l["speed_x_with_logger"],
        "lockstep_speed_nolog_x": l["speed_x_without_logger"],
        "lockstep_logger_ratio": l["logger_ratio"],
        "lockstep_fresh_logger_x": l["speed_x_with_fresh_logger"],
        "lockstep_fresh_logger_ratio": l["fresh_logger_ratio"],
        "lockstep_end_to_end_x": l["end_to_end_x_with_logger"],
        "lockstep_end_to_end_nolog_x": l["end_to_end_x_without_logger"],
        "realtime_cell_missed_rate": rt.cell_missed_rate,
        "realtime_cell_late_tick_rate": rt.cell_late_rate,
        "realtime_bare_missed_rate": rt.bare_missed_rate,
        "realtime_bare_late_tick_rate": rt.bare_late_rate,
        "realtime_best_bare_setup": r["best_baseline"],
        "realtime_missed_ratio": rt.missed_ratio,
        "realtime_late_ratio": rt.late_ratio,
        "realtime_logger_missed_ratio": r["logger_ratios"]["missed_commands"],
        "realtime_logger_late_ratio": r["logger_ratios"]["late_ticks"],
        "realtime_logger_overrun_ratio": r["logger_ratios"]["controller_overruns"],
        "realtime_jobs_done": rt.jobs_done,
        "realtime_jobs_failed": rt.jobs_failed,
        "realtime_drives_off_max_ms": rt.drives_off_max_ms,
        "trajectory_10s_job_ms": all["trajectory"]["job_10s"]["median_ms"],
        "logger_cpu_share": lg["logger_cpu_share"],
        "logger_bare_cpu_share": lg["bare_subscriber_cpu_share"],
        "logger_lost": lg["lost"],
        "goals": {
            "handoff_median_ratio_le_1_25": f(&h["ratio"]) <= 1.25,
            "cc_p99_le_2000_ns": f(&c["cc"]["per_step"]["p99_ns"]) <= 2000.0,
            "lockstep_speed_ge_10x": f(&l["speed_x_with_logger"]) >= 10.0,
            "realtime_missed_ratio_le_1_5": rt.missed_ok,
            "realtime_late_ratio_le_1_5": rt.late_ok,
            "realtime_logger_ratios_le_1_2": rt.logger_ok,
            "realtime_jobs_19_of_20": rt.jobs_ok,
            "realtime_drives_off_le_10_ms": rt.drives_off_ok,
        },
        "machine": {"nproc": m["nproc"], "kernel": m["kernel"], "loadavg": m["loadavg"], "busy_share_before": m["busy_share_before"], "other_busy_processes": m["other_busy_processes"]},
        "foreign_load_cores": {
            "compute": all["foreign_load"]["compute"]["foreign_cores"],
            "lockstep": all["foreign_load"]["lockstep"]["foreign_cores"],
            "realtime": all["foreign_load"]["realtime"]["foreign_cores"],
            "logger": all["foreign_load"]["logger"]["foreign_cores"],
        },
        "wall_s": all["wall_s"],
        "details": all,
    })
}

/// The realtime figure's headline numbers and goals, from its JSON.
struct RtHeadline {
    cell_missed_rate: f64,
    cell_late_rate: f64,
    bare_missed_rate: f64,
    bare_late_rate: f64,
    missed_ratio: f64,
    late_ratio: f64,
    jobs_done: f64,
    jobs_failed: usize,
    drives_off_max_ms: f64,
    missed_ok: bool,
    late_ok: bool,
    logger_ok: bool,
    jobs_ok: bool,
    drives_off_ok: bool,
}

impl RtHeadline {
    /// A rate difference this small is within a count or two per window.
    const NOISE_RATE: f64 = 1e-4;

    fn of(r: &Value) -> RtHeadline {
        let rate = |w: &Value, k: &str| f(&w[k]) / f(&w["ticks"]);
        let best = r["baselines"]
            .as_array()
            .and_then(|a| a.iter().find(|b| b["setup_name"] == r["best_baseline"]))
            .cloned()
            .unwrap_or(Value::Null);
        let cell = &r["cell"];
        let (cm, cl) = (rate(cell, "missed_commands"), rate(cell, "late_ticks"));
        let (bm, bl) = (rate(&best, "missed"), rate(&best, "late_ticks"));
        let within = |a: f64, b: f64| a <= 1.5 * b || a - b <= Self::NOISE_RATE;
        let windows = [&r["cell"], &r["cell_logger"], &r["stalled_logger"]];
        let done: f64 = windows.iter().map(|w| f(&w["jobs_done"])).sum();
        let failed: usize = windows
            .iter()
            .map(|w| w["jobs_failed"].as_array().map_or(0, |a| a.len()))
            .sum();
        let offs: Vec<f64> = ["sigstop_ms", "sigkill_ms"]
            .iter()
            .flat_map(|k| {
                r["drives_off"][*k]
                    .as_array()
                    .cloned()
                    .unwrap_or_default()
                    .into_iter()
                    .map(|v| f(&v))
            })
            .collect();
        let off_max = offs.iter().cloned().fold(f64::NAN, f64::max);
        let lr = &r["logger_ratios"];
        let cl_rate = |k: &str| rate(&r["cell_logger"], k);
        let logger_ok = ["missed_commands", "late_ticks", "controller_overruns"]
            .iter()
            .all(|k| f(&lr[*k]) <= 1.2 || cl_rate(k) - rate(cell, k) <= Self::NOISE_RATE);
        RtHeadline {
            cell_missed_rate: cm,
            cell_late_rate: cl,
            bare_missed_rate: bm,
            bare_late_rate: bl,
            missed_ratio: ratio(cm, bm).unwrap_or(f64::NAN),
            late_ratio: ratio(cl, bl).unwrap_or(f64::NAN),
            jobs_done: done,
            jobs_failed: failed,
            drives_off_max_ms: off_max,
            missed_ok: within(cm, bm),
            late_ok: within(cl, bl),
            logger_ok,
            jobs_ok: done >= 19.0 / 20.0 * (done + failed as f64) && done > 0.0,
            drives_off_ok: !offs.is_empty() && off_max <= 10.0,
        }
    }
}

fn us(x: f64) -> String {
    if x.is_finite() {
        format!("{:.2} us", x / 1e3)
    } else {
        "-".into()
    }
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.3} %", x * 100.0)
    } else {
        "-".into()
    }
}

fn xr(v: &Value) -> String {
    match v.as_f64() {
        Some(x) if x.is_finite() => format!("{x:.2}x"),
        _ => "n/a".into(),
    }
}

fn ok(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "NO"
    }
}

fn print_table(all: &Value) {
    let m = &all["machine"];
    println!(
        "cell-bench: {} vCPU, kernel {}, {}; load average {} at start, CPU busy {:.0} % before the run (after waiting {} s for quiet){}",
        m["nproc"],
        m["kernel"].as_str().unwrap_or(""),
        m["cpu"].as_str().unwrap_or(""),
        m["loadavg"],
        f(&m["busy_share_before"]) * 100.0,
        m["waited_for_quiet_s"],
        match m["other_busy_processes"].as_array() {
            Some(a) if !a.is_empty() => format!(
                " (busy: {})",
                a.iter()
                    .map(|p| format!("{} pid {} {:.0} %", p["name"].as_str().unwrap_or(""), p["pid"], f(&p["core_share"]) * 100.0))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            _ => String::new(),
        }
    );
    println!();
    println!(
        "{:<44} {:>16} {:>16} {:>9} {:>14} {:>4}",
        "figure", "cell", "baseline", "ratio", "goal", "met"
    );
    println!("{}", "-".repeat(108));
    let row = |name: &str, a: String, b: String, r: String, goal: &str, met: &str| {
        println!("{name:<44} {a:>16} {b:>16} {r:>9} {goal:>14} {met:>4}");
    };
    let h = &all["handoff"];
    let (hp, hr, hc) = (&h["pair"], &h["raw"], &h["cell"]);
    let med = |v: &Value, k: &str| f(&v[k]["median_ns"]);
    row(
        "1 hand-off median (per-block ratio, raw)",
        us(med(hp, "handoff")),
        us(med(hr, "handoff")),
        xr(&h["ratio"]),
        "<= 1.25x",
        ok(f(&h["ratio"]) <= 1.25),
    );
    row(
        &format!(
            "  pooled medians ({} runs, {} blocks)",
            h["runs"].as_u64().unwrap_or(0),
            h["blocks"].as_u64().unwrap_or(0)
        ),
        "".into(),
        "".into(),
        xr(&h["ratio_median"]),
        "",
        "",
    );
    row(
        "  hand-off p99",
        us(f(&hp["handoff"]["p99_ns"])),
        us(f(&hr["handoff"]["p99_ns"])),
        xr(&h["ratio_p99"]),
        "",
        "",
    );
    row(
        "  raw ping-pong, processes of its own",
        "".into(),
        us(med(&h["raw_own_processes"], "handoff")),
        "".into(),
        "",
        "",
    );
    if h["raw_backoff"].is_object() {
        row(
            "  raw ping-pong, answering with rt::backoff",
            "".into(),
            us(med(&h["raw_backoff"], "handoff")),
            "".into(),
            "",
            "",
        );
    }
    row(
        "  out leg median (HAL -> controller)",
        us(med(hp, "out_leg")),
        us(med(hr, "out_leg")),
        xr(&json!(ratio(med(hp, "out_leg"), med(hr, "out_leg")))),
        "",
        "",
    );
    row(
        "  back leg median (controller -> HAL)",
        us(med(hp, "back_leg")),
        us(med(hr, "back_leg")),
        xr(&json!(ratio(med(hp, "back_leg"), med(hr, "back_leg")))),
        "",
        "",
    );
    row(
        "  real cell: out leg median (telemetry)",
        us(med(hc, "out_leg")),
        us(med(hr, "out_leg")),
        xr(&h["cell_out_leg_ratio_median"]),
        "",
        "",
    );
    row(
        "  real cell: lockstep tick median",
        us(med(hc, "lockstep_tick")),
        "".into(),
        "".into(),
        "",
        "",
    );
    row(
        "  pair: plant step / controller median",
        us(med(hp, "plant_step")),
        us(med(hp, "controller")),
        "".into(),
        "",
        "",
    );
    let c = &all["compute"];
    row(
        "2 CC cycle p99 (baseline IJC)",
        us(f(&c["cc"]["per_step"]["p99_ns"])),
        us(f(&c["ijc"]["per_step"]["p99_ns"])),
        xr(&c["cc_over_ijc_p99"]),
        "CC <= 2 us",
        ok(f(&c["cc"]["per_step"]["p99_ns"]) <= 2000.0),
    );
    row(
        "  cycle mean (per-step clock read incl.)",
        us(f(&c["cc"]["per_step"]["mean_ns"])),
        us(f(&c["ijc"]["per_step"]["mean_ns"])),
        xr(&json!(ratio(
            f(&c["cc"]["per_step"]["mean_ns"]),
            f(&c["ijc"]["per_step"]["mean_ns"])
        ))),
        "",
        "",
    );
    row(
        "  answer alone median (what lockstep waits for)",
        us(f(&c["cc"]["per_answer"]["median_ns"])),
        us(f(&c["ijc"]["per_answer"]["median_ns"])),
        xr(&json!(ratio(
            f(&c["cc"]["per_answer"]["median_ns"]),
            f(&c["ijc"]["per_answer"]["median_ns"])
        ))),
        "",
        "",
    );
    row(
        "  cycle mean, batched (no clock read)",
        us(f(&c["cc"]["mean_batched_ns"])),
        us(f(&c["ijc"]["mean_batched_ns"])),
        "".into(),
        "",
        "",
    );
    row(
        "  empty cycle p99 / clock read p99",
        us(f(&c["empty"]["per_step"]["p99_ns"])),
        us(f(&c["clock_read"]["p99_ns"])),
        "".into(),
        "",
        "",
    );
    row(
        "  HAL plant step median / p99 (lockstep)",
        us(f(&c["plant_step"]["per_step"]["median_ns"])),
        us(f(&c["plant_step"]["per_step"]["p99_ns"])),
        "".into(),
        "",
        "",
    );
    if let Some(cr) = all.get("criterion").and_then(|v| v.as_object()) {
        let g = |id: &str, k: &str| f(&cr.get(id).cloned().unwrap_or(Value::Null)[k]);
        if cr.contains_key("cycle/cc") {
            row(
                "  criterion Cycle::step mean CC / IJC",
                us(g("cycle/cc", "mean_ns")),
                us(g("cycle/ijc", "mean_ns")),
                xr(&json!(ratio(
                    g("cycle/cc", "mean_ns"),
                    g("cycle/ijc", "mean_ns")
                ))),
                "",
                "",
            );
        }
    }
    let l = &all["lockstep"];
    row(
        "3 lockstep speed, logger attached (base: none)",
        format!("{:.2}x", f(&l["speed_x_with_logger"])),
        format!("{:.2}x", f(&l["speed_x_without_logger"])),
        xr(&l["logger_ratio"]),
        ">= 10x",
        ok(f(&l["speed_x_with_logger"]) >= 10.0),
    );
    row(
        "  logger --compression lz4 (base: none)",
        format!("{:.2}x", f(&l["speed_x_with_logger_lz4"])),
        format!("{:.2}x", f(&l["speed_x_without_logger"])),
        xr(&l["logger_lz4_ratio"]),
        "",
        "",
    );
    row(
        "  logger started just before the job",
        format!("{:.2}x", f(&l["speed_x_with_fresh_logger"])),
        format!("{:.2}x", f(&l["speed_x_without_logger"])),
        xr(&l["fresh_logger_ratio"]),
        "",
        "",
    );
    row(
        "  end to end per job (planning, round trips)",
        format!("{:.2}x", f(&l["end_to_end_x_with_logger"])),
        format!("{:.2}x", f(&l["end_to_end_x_without_logger"])),
        xr(&json!(ratio(
            f(&l["end_to_end_x_with_logger"]),
            f(&l["end_to_end_x_without_logger"])
        ))),
        "",
        "",
    );
    let r = &all["realtime"];
    let rt = RtHeadline::of(r);
    let (cell, cl) = (&r["cell"], &r["cell_logger"]);
    let rate = |w: &Value, k: &str| f(&w[k]) / f(&w["ticks"]);
    let best = r["baselines"]
        .as_array()
        .and_then(|a| a.iter().find(|b| b["setup_name"] == r["best_baseline"]))
        .cloned()
        .unwrap_or(Value::Null);
    row(
        "4 realtime cell: missed commands",
        pct(rt.cell_missed_rate),
        pct(rt.bare_missed_rate),
        xr(&json!(rt.missed_ratio)),
        "<= 1.5x",
        ok(rt.missed_ok),
    );
    row(
        "  late ticks (> 1/4 period)",
        pct(rt.cell_late_rate),
        pct(rt.bare_late_rate),
        xr(&json!(rt.late_ratio)),
        "<= 1.5x",
        ok(rt.late_ok),
    );
    row(
        "  runs of >= 20 missed in a row",
        format!("{}", f(&cell["miss_runs"][4]) + f(&cell["miss_runs"][5])),
        format!("{}", best["long_runs"].as_array().map_or(0, |a| a.len())),
        "".into(),
        "",
        "",
    );
    row(
        "  HAL stalls (emulated time slipped)",
        format!(
            "{} ({} ticks)",
            f(&cell["slips"]),
            f(&cell["slipped_ticks"])
        ),
        format!(
            "{} ({} ticks)",
            f(&best["slips"]),
            f(&best["slipped_ticks"])
        ),
        "".into(),
        "",
        "",
    );
    row(
        "  ticks held (all misses, ride-through)",
        pct(rate(cell, "held_ticks")),
        pct(rate(&best, "missed_all")),
        "".into(),
        "",
        "",
    );
    let lr = &r["logger_ratios"];
    for (k, name) in [
        (
            "missed_commands",
            "4 with a logger attached: missed commands",
        ),
        ("late_ticks", "  late ticks"),
        ("controller_overruns", "  controller overruns"),
    ] {
        row(
            name,
            pct(rate(cl, k)),
            pct(rate(cell, k)),
            xr(&lr[k]),
            "<= 1.2x",
            ok(f(&lr[k]) <= 1.2 || rate(cl, k) - rate(cell, k) <= RtHeadline::NOISE_RATE),
        );
    }
    row(
        "  logger stopped 3 s: missed commands",
        pct(rate(&r["stalled_logger"], "missed_commands")),
        pct(rate(cell, "missed_commands")),
        xr(&json!(ratio(
            rate(&r["stalled_logger"], "missed_commands"),
            rate(cell, "missed_commands")
        ))),
        "",
        "",
    );
    row(
        "4 realtime jobs completed",
        format!(
            "{} of {}",
            rt.jobs_done,
            rt.jobs_done + rt.jobs_failed as f64
        ),
        "".into(),
        "".into(),
        ">= 19 of 20",
        ok(rt.jobs_ok),
    );
    row(
        "4 controller stopped/killed: drives off",
        format!("{:.2} ms", rt.drives_off_max_ms),
        format!("{} ms", f(&r["drives_off"]["watchdog_timeout_ms"])),
        "".into(),
        "<= 10 ms",
        ok(rt.drives_off_ok),
    );
    let t = &all["trajectory"];
    row(
        "5 trajectory: 10 s job generation",
        format!("{:.1} ms", f(&t["job_10s"]["median_ms"])),
        "".into(),
        "".into(),
        "<= 100 ms",
        ok(f(&t["job_10s"]["median_ms"]) <= 100.0),
    );
    if let Some(tr) = all["criterion"].get("trajectory/build_job_10s_20khz") {
        row(
            "  criterion build_job_10s_20khz mean",
            format!("{:.1} ms", f(&tr["mean_ns"]) / 1e6),
            "".into(),
            "".into(),
            "<= 100 ms",
            ok(f(&tr["mean_ns"]) <= 100e6),
        );
    }
    let lg = &all["logger"];
    row(
        "5 logger CPU share (base: bare subscriber)",
        pct(f(&lg["logger_cpu_share"])),
        pct(f(&lg["bare_subscriber_cpu_share"])),
        xr(&lg["cpu_ratio"]),
        "<= 15 %, 0 lost",
        ok(f(&lg["logger_cpu_share"]) <= 0.15 && f(&lg["lost"]) == 0.0),
    );
    println!();
    println!(
        "realtime: {} windows of {:.1} s, jobs back to back, without and with a logger in turn; cell {} ticks, + logger {} ticks; start-up faults {}; first job failure: {}",
        r["windows"].as_array().map_or(0, |a| a.len()),
        f(&r["window_s"]),
        f(&cell["ticks"]),
        f(&cl["ticks"]),
        r["cell_start_faults"],
        ["cell", "cell_logger", "stalled_logger"]
            .iter()
            .find_map(|k| r[*k]["jobs_failed"][0].as_str())
            .unwrap_or("none")
    );
    println!(
        "realtime drives off after SIGSTOP {} ms, after SIGKILL {} ms (watchdog {} ms); logger's telemetry lost {} ticks, skipped (never run) {}",
        r["drives_off"]["sigstop_ms"],
        r["drives_off"]["sigkill_ms"],
        f(&r["drives_off"]["watchdog_timeout_ms"]),
        cl["logger_lost"],
        cl["logger_skipped"]
    );
    println!(
        "bare exchanges ({} s each; best: {}; the cell's: {}):",
        f(&best["seconds"]),
        r["best_baseline"].as_str().unwrap_or(""),
        r["cell_setup"].as_str().unwrap_or("")
    );
    for b in r["baselines"].as_array().cloned().unwrap_or_default() {
        println!(
            "  {:<42} late {:>8}  missed {:>8}  all misses {:>8}  runs >= 20: {:>3}  longest {:>4} ticks  stalls {:>4}",
            b["setup_name"].as_str().unwrap_or(""),
            pct(rate(&b, "late_ticks")),
            pct(rate(&b, "missed")),
            pct(rate(&b, "missed_all")),
            b["long_runs"].as_array().map_or(0, |a| a.len()),
            b["longest_miss_run_ticks"],
            b["slips"]
        );
    }
    println!(
        "runs of missed commands (1, 2-3, 4-7, 8-19, 20-99, >=100 ticks): cell {}, best bare {}",
        cell["miss_runs"], best["miss_runs"]
    );
    println!(
        "hand-off: {} pair ticks, {} raw rounds; real cell {} lockstep ticks (telemetry lost {}), HAL compute (latch + publish + plant) mean {} per tick",
        hp["ticks"],
        hr["rounds"],
        hc["ticks"],
        hc["telemetry_lost"],
        us(f(&hc["hal_compute_mean_ns"])),
    );
    println!(
        "real lockstep cell: {} of {} ticks took over 20 us and hold {:.0} % of the job's tick time ({:.0} % in ticks over 1 ms)",
        hc["ticks_over_20us"],
        hc["ticks"],
        f(&hc["wall_share_in_ticks_over_20us"]) * 100.0,
        f(&hc["wall_share_in_ticks_over_1ms"]) * 100.0
    );
    let fl = &all["foreign_load"];
    println!(
        "other work on the machine during the figures (cores busy not counting ours): compute {}, lockstep + hand-off {}, realtime {}, logger {}",
        fl["compute"]["foreign_cores"],
        fl["lockstep"]["foreign_cores"],
        fl["realtime"]["foreign_cores"],
        fl["logger"]["foreign_cores"]
    );
    println!(
        "load average at the end {}; whole run {:.0} s",
        all["machine_after"]["loadavg"],
        f(&all["wall_s"])
    );
}
