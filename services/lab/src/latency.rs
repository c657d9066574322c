//! `cellctl latency`: this machine's realtime floor, measured the way
//! LinuxCNC's latency test does it, with no cell code in the loop: a bare
//! two-process exchange at the cell's rate (`crate::exchange`), its
//! lateness distribution, the runs of missed answers and the longest stall,
//! and whether the shipped watchdog fits them. With `--load` it qualifies
//! the machine as LinuxCNC's acceptance does: the same figures beside each
//! load a cell's PC runs (`crate::load`), and a verdict.

use crate::exchange::{self, Setup, Stats, RUN_BUCKETS};
use crate::load::{self, Kind, Load};
use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels::lateness;
use cell_shared::config::CellConfig;
use cell_shared::process::Process;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Runs every setup (`all`) or the cell's own for `seconds` each and prints
/// the result.
pub fn run(
    config: &Path,
    seconds: f64,
    all: bool,
    out: Option<&Path>,
    as_json: bool,
) -> Result<()> {
    check_seconds(seconds)?;
    let cfg = CellConfig::load(config)?;
    let period_ns = cfg.period_ns();
    let cell_setup = Setup::of_config(&cfg.realtime);
    let setups = if all {
        let mut v = Setup::all();
        if !v.contains(&cell_setup) {
            v.push(cell_setup);
        }
        v
    } else {
        vec![cell_setup]
    };
    let busy = running_cells();
    if !busy.is_empty() && !as_json {
        eprintln!(
            "cellctl: note: cell processes are running here ({}); the figures include their load",
            busy.join(", ")
        );
    }
    let mut results = Vec::new();
    for s in &setups {
        if !as_json {
            eprintln!("measuring {} for {seconds} s ...", s.name());
        }
        results.push(measure(*s, seconds, period_ns)?);
    }
    let timeout_ns = cfg.drive.watchdog_timeout_ns;
    let best = results
        .iter()
        .min_by(|a, b| {
            (a.trips(timeout_ns), a.missed)
                .partial_cmp(&(b.trips(timeout_ns), b.missed))
                .unwrap_or(std::cmp::Ordering::Equal)
        })
        .map(|s| s.setup_name.clone())
        .unwrap_or_default();
    let cell = results
        .iter()
        .find(|s| s.setup == cell_setup)
        .ok_or_else(|| anyhow!("the cell's setup was not measured"))?;
    let trips = cell.trips(timeout_ns);
    let verdict = verdict(cell, timeout_ns);
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "period_ns": period_ns,
                "seconds_per_setup": seconds,
                "cpus": cell_shared::rt::CpuSet::allowed().cpus().count(),
                "setups": results,
                "cell_setup": cell.setup_name,
                "best_setup": best,
                "watchdog_timeout_ns": timeout_ns,
                "watchdog_trips": trips,
                "watchdog_fits": trips == 0,
                "verdict": verdict,
            }))?
        );
        return Ok(());
    }
    if let Some(dir) = out {
        let png = dir.join("latency.png");
        histogram_png(&png, cell, "quiet")?;
        eprintln!("wrote {}", png.display());
    }
    print_table(&results, &cell_setup, &best);
    println!();
    print_distributions(cell);
    println!();
    println!("{verdict}");
    Ok(())
}

fn check_seconds(seconds: f64) -> Result<()> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0) {
        bail!("--seconds {seconds}: give a number of seconds between 0 and 3600");
    }
    Ok(())
}

/// The cell's setup under one load.
#[derive(serde::Serialize)]
struct Loaded {
    load: String,
    name: String,
    stats: Stats,
    /// The hypervisor's steal time over the measurement, share of all CPU
    /// time [%]: what the machine took, as against what the cell lost.
    steal_percent: f64,
    watchdog_trips: usize,
    pass: bool,
}

/// `latency --load`: the cell's setup beside each load in turn; passes
/// when the watchdog would not have tripped under any of them.
pub fn qualify(
    config: &Path,
    seconds: f64,
    letters: Option<&str>,
    out: Option<&Path>,
    as_json: bool,
) -> Result<()> {
    check_seconds(seconds)?;
    let kinds = parse_loads(letters)?;
    let cfg = CellConfig::load(config)?;
    let bench = LoadBench {
        exe: std::env::current_exe().context("finding cellctl's own executable")?,
        setup: Setup::of_config(&cfg.realtime),
        seconds,
        period_ns: cfg.period_ns(),
        timeout_ns: cfg.drive.watchdog_timeout_ns,
        out,
    };
    let mut rows = Vec::new();
    for kind in kinds {
        if !as_json {
            eprintln!(
                "load {}: {} for {seconds} s ...",
                kind.letter(),
                kind.name()
            );
        }
        rows.push(bench.under(kind)?);
    }
    let pass = rows.iter().all(|r| r.pass);
    let verdict = bench.verdict(&rows, pass);
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "period_ns": bench.period_ns,
                "seconds_per_load": seconds,
                "setup": bench.setup.name(),
                "watchdog_timeout_ns": bench.timeout_ns,
                "loads": rows,
                "pass": pass,
                "verdict": verdict,
            }))?
        );
    } else {
        print_loads(&rows);
        println!();
        println!("{verdict}");
    }
    if pass {
        Ok(())
    } else {
        Err(anyhow!("{verdict}"))
    }
}

/// `--loads` as load kinds; every one without it.
fn parse_loads(letters: Option<&str>) -> Result<Vec<Kind>> {
    match letters {
        None => Ok(Kind::ALL.to_vec()),
        Some(l) => l
            .chars()
            .map(|c| {
                Kind::from_letter(c)
                    .ok_or_else(|| anyhow!("--loads {l}: '{c}' is no load (a to e)"))
            })
            .collect(),
    }
}

/// What every load of `latency --load` is measured with.
struct LoadBench<'a> {
    /// Started again as each load's processes.
    exe: PathBuf,
    setup: Setup,
    seconds: f64,
    period_ns: u64,
    timeout_ns: u64,
    /// Where the histograms go, if anywhere.
    out: Option<&'a Path>,
}

impl LoadBench<'_> {
    /// The cell's setup while `kind` runs beside it.
    fn under(&self, kind: Kind) -> Result<Loaded> {
        let running = Load::start(kind, &self.exe, "latency-load")?;
        // Let it take hold (a build starts slowly).
        std::thread::sleep(Duration::from_secs(1));
        let before = load::steal_now();
        let stats = measure(self.setup, self.seconds, self.period_ns);
        let steal = load::steal_share(before, load::steal_now()) * 100.0;
        drop(running);
        let stats = stats?;
        let trips = stats.trips(self.timeout_ns);
        if let Some(dir) = self.out {
            let png = dir.join(format!("latency-load-{}.png", kind.letter()));
            histogram_png(&png, &stats, kind.name())?;
        }
        Ok(Loaded {
            load: kind.letter().to_string(),
            name: kind.name().into(),
            stats,
            steal_percent: steal,
            watchdog_trips: trips,
            pass: trips == 0,
        })
    }

    fn verdict(&self, rows: &[Loaded], pass: bool) -> String {
        format!(
            "{}: the watchdog ({:.1} ms) {} under {} of {} loads with the cell's setup ({})",
            if pass { "PASS" } else { "FAIL" },
            self.timeout_ns as f64 * 1e-6,
            if pass {
                "would not have tripped"
            } else {
                "would have tripped"
            },
            if pass {
                rows.len()
            } else {
                rows.iter().filter(|r| !r.pass).count()
            },
            rows.len(),
            self.setup.name()
        )
    }
}

fn print_loads(rows: &[Loaded]) {
    println!(
        "{:<4} {:<48} {:>9} {:>10} {:>9} {:>8} {:>12} {:>9} {:>8} {:>6}",
        "load",
        "",
        "ticks",
        "late >1/4",
        "missed",
        "runs>=20",
        "longest run",
        "slipped",
        "steal",
        "trips"
    );
    for r in rows {
        let s = &r.stats;
        println!(
            "{:<4} {:<48} {:>9} {:>9.3}% {:>8.4}% {:>8} {:>6} ticks {:>8.3}% {:>7.2}% {:>6}",
            r.load,
            r.name,
            s.ticks,
            s.rate(s.late_ticks) * 100.0,
            s.rate(s.missed) * 100.0,
            s.long_runs.len(),
            s.longest_miss_run_ticks,
            s.rate(s.slipped_ticks) * 100.0,
            r.steal_percent,
            r.watchdog_trips
        );
    }
    for r in rows {
        println!();
        println!("load {} ({}):", r.load, r.name);
        print_distributions(&r.stats);
    }
}

/// The lateness histogram of `s` as a PNG.
fn histogram_png(path: &Path, s: &Stats, what: &str) -> Result<()> {
    let labels: Vec<String> = (0..lateness::COUNT).map(lateness::label).collect();
    cell_readers::plots::bars(
        path,
        &format!("tick lateness, {} ({what})", s.setup_name),
        "lateness [us]",
        &labels,
        &s.lateness_hist,
    )
}

/// One setup in a private domain (the answerer: `cellctl latency-answer`).
fn measure(setup: Setup, seconds: f64, period_ns: u64) -> Result<Stats> {
    let domain = format!("latency-{}", std::process::id());
    exchange::measure(&domain, setup, seconds, period_ns, &["latency-answer"])
}

/// The answering process (`cellctl latency-answer`, started by `measure`).
pub fn answer(domain: &str, setup: &str, period_ns: u64) -> Result<()> {
    let setup = Setup::parse(setup).map_err(|e| anyhow!("{e}"))?;
    exchange::answer(domain, setup, period_ns)?;
    Ok(())
}

fn verdict(cell: &Stats, timeout_ns: u64) -> String {
    let ms = |ticks: u64| ticks as f64 * cell.period_ns as f64 * 1e-6;
    let trips = cell.trips(timeout_ns);
    let head = format!(
        "watchdog (drive.watchdog_timeout_ns = {:.1} ms) against the cell's setup ({}):",
        timeout_ns as f64 * 1e-6,
        cell.setup_name
    );
    if trips == 0 {
        format!(
            "{head} fits. The longest run of missed answers was {} ticks ({:.2} ms); the \
             pacer's own stalls (longest {:.2} ms) pause emulated time and trip nothing.",
            cell.longest_miss_run_ticks,
            ms(cell.longest_miss_run_ticks),
            cell.longest_stall_ns as f64 * 1e-6
        )
    } else {
        format!(
            "{head} does NOT fit: it would have tripped {trips} times in {:.0} s (longest run of \
             missed answers {} ticks, {:.2} ms). Raise it above that, or run the cell on a \
             quieter machine or with a CPU to itself.",
            cell.seconds,
            cell.longest_miss_run_ticks,
            ms(cell.longest_miss_run_ticks)
        )
    }
}

fn print_table(results: &[Stats], cell: &Setup, best: &str) {
    println!(
        "{:<40} {:>9} {:>10} {:>9} {:>9} {:>8} {:>13} {:>13} {:>12}",
        "setup",
        "ticks",
        "late >1/4",
        "missed",
        "all miss",
        "runs>=20",
        "longest run",
        "longest stall",
        "max late us"
    );
    for s in results {
        let mut name = s.setup_name.clone();
        if s.setup == *cell {
            name += " (cell)";
        }
        if s.setup_name == best {
            name += " *";
        }
        println!(
            "{:<40} {:>9} {:>9.3}% {:>8.3}% {:>8.3}% {:>8} {:>7} ticks {:>10.2} ms {:>12.1}",
            name,
            s.ticks,
            s.rate(s.late_ticks) * 100.0,
            s.rate(s.missed) * 100.0,
            s.rate(s.missed_all) * 100.0,
            s.long_runs.len(),
            s.longest_miss_run_ticks,
            s.longest_stall_ns as f64 * 1e-6,
            s.lateness_max_ns as f64 * 1e-3
        );
    }
    println!(
        "late: ticks that started more than a quarter period late; missed: answers not in by \
         the next tick although the sample went out on time (what the HAL counts); all miss: \
         including those after a late tick; * best"
    );
}

fn print_distributions(s: &Stats) {
    let mut lat = String::from("lateness:");
    for (i, n) in s.lateness_hist.iter().enumerate() {
        lat += &format!("  {} us {n}", lateness::label(i));
    }
    println!("{lat}");
    let mut runs = String::from("runs of missed answers [ticks]:");
    for ((_, label), n) in RUN_BUCKETS.iter().zip(s.miss_runs) {
        runs += &format!("  {label}: {n}");
    }
    println!("{runs}");
}

/// Names and pids of the cell processes running on this machine.
fn running_cells() -> Vec<String> {
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    rd.flatten()
        .filter_map(|e| {
            let pid: u32 = e.file_name().to_str()?.parse().ok()?;
            let comm = std::fs::read_to_string(e.path().join("comm")).ok()?;
            let comm = comm.trim();
            [Process::Hal, Process::Controller]
                .iter()
                .any(|p| p.name() == comm)
                .then(|| format!("{comm} {pid}"))
        })
        .collect()
}
