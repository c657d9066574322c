//! logger-bench: proves that recording every cell channel at 20 kHz loses no
//! sample and costs at most 15 % of one core.
//!
//! `logger-bench [--seconds 60] [--raw] [--keep DIR]`
//!
//! In its own domain (`lgb<pid>`), a thread publishes synthetic traffic at the
//! cell's rates (`cell_logger::synthetic`: telemetry 20 kHz ticks in 1 kHz
//! blocks, status 200 Hz, state 20 Hz, reference 20 kHz samples, requests).
//! The real `cell-logger` binary records it as a child process for the given
//! time; its CPU time is read from /proc/<pid>/stat (utime + stime, all
//! threads) just before it is reaped, and its lost count from its final lines.
//! At the same time a bare subscriber thread that only counts (same channels,
//! same poll, `recorder::POLL`) gives the baseline: what receiving alone costs.
//! Exit 0 when the logger lost nothing and stayed within the CPU budget.

use anyhow::{bail, Context, Result};
use cell_logger::recorder::POLL;
use cell_logger::synthetic::{self, Published, SynthOptions};
use cell_readers::gaps::GapCounter;
use cell_readers::taps::{self, logger_node};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The budget: share of one core.
const CPU_BUDGET: f64 = 0.15;

struct Args {
    seconds: f64,
    keep: Option<PathBuf>,
    /// Record with `cell-logger --raw`.
    raw: bool,
}

fn args() -> Result<Args> {
    let mut a = Args {
        seconds: 60.0,
        keep: None,
        raw: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(x) = it.next() {
        match x.as_str() {
            "--seconds" => {
                a.seconds = it
                    .next()
                    .context("--seconds needs a value")?
                    .parse()
                    .context("--seconds")?
            }
            "--raw" => a.raw = true,
            "--keep" => a.keep = Some(it.next().context("--keep needs a directory")?.into()),
            "-h" | "--help" => {
                println!("logger-bench [--seconds S (60)] [--raw (cell-logger --raw)] [--keep DIR (keep the MCAP there)]");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}"),
        }
    }
    if !(a.seconds.is_finite() && a.seconds >= 1.0) {
        bail!("--seconds must be at least 1");
    }
    Ok(a)
}

fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid timespec pointer; the clock always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

struct Baseline {
    messages: u64,
    lost_ticks: u64,
    cpu_s: f64,
    wall_s: f64,
}

/// The bare subscriber: same channels, same poll, counts and nothing else.
fn baseline(domain: &str, stop: &AtomicBool) -> Result<Baseline> {
    let node = logger_node(domain, "bench-baseline")?;
    let mut taps = Vec::new();
    for c in taps::recordable() {
        // The late channels of the synthetic cell are retried below.
        taps.push((c, None));
    }
    let mut gaps = GapCounter::for_channel(&cell_shared::channels::TELEMETRY.info());
    let (cpu0, t0) = (thread_cpu_s(), Instant::now());
    let mut messages = 0u64;
    let mut last_scan = Instant::now() - Duration::from_secs(1);
    while !stop.load(Ordering::Relaxed) {
        if last_scan.elapsed() >= Duration::from_millis(500) {
            last_scan = Instant::now();
            for (c, t) in taps.iter_mut() {
                if t.is_none() {
                    *t = taps::open_tap(&node, c.name).and_then(|r| r.ok());
                }
            }
        }
        for (c, t) in taps.iter_mut() {
            let Some(t) = t else { continue };
            let is_tm = c.name == cell_shared::channels::TELEMETRY.name;
            messages += t.drain(&mut |b| {
                if is_tm {
                    gaps.observe(b, true);
                }
            })? as u64;
        }
        std::thread::sleep(POLL);
    }
    Ok(Baseline {
        messages,
        lost_ticks: gaps.lost,
        cpu_s: thread_cpu_s() - cpu0,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

fn field(line: &str, key: &str) -> Option<f64> {
    line.split_whitespace().find_map(|w| {
        w.strip_prefix(&format!("{key}="))
            .and_then(|v| v.parse().ok())
    })
}

fn main() {
    match run() {
        Ok(true) => {}
        Ok(false) => std::process::exit(1),
        Err(e) => {
            eprintln!("logger-bench: error: {e:#}");
            std::process::exit(2);
        }
    }
}

fn run() -> Result<bool> {
    let a = args()?;
    let domain = format!("lgb{}", std::process::id());
    let exe = logger_exe()?;
    let dir = a.keep.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("logger-bench-{}", std::process::id()))
    });
    std::fs::create_dir_all(&dir)?;
    let out = dir.join("bench.mcap");
    let stop = Arc::new(AtomicBool::new(false));
    let result = bench(&a, &domain, &exe, &out, &stop);
    stop.store(true, Ordering::Relaxed);
    cell_shared::ipc::remove_domain(&domain);
    if a.keep.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

/// The `cell-logger` binary beside this one.
fn logger_exe() -> Result<PathBuf> {
    let exe = std::env::current_exe()?
        .parent()
        .context("bench directory")?
        .join("cell-logger");
    if !exe.exists() {
        bail!(
            "{} not found: build it first (cargo build --release -p cell-logger)",
            exe.display()
        );
    }
    Ok(exe)
}

/// Publishes, records and counts at the same time, then reports; true on a pass.
fn bench(a: &Args, domain: &str, exe: &Path, out: &Path, stop: &Arc<AtomicBool>) -> Result<bool> {
    let publisher = {
        let (stop, opts) = (
            stop.clone(),
            SynthOptions {
                domain: domain.to_owned(),
                blocks: None,
                seconds: Some(a.seconds + 30.0),
                switch_at_block: None,
                wait_for_subscribers: false,
                late_channels: Duration::ZERO,
            },
        );
        std::thread::spawn(move || synthetic::publish(&opts, &stop))
    };
    std::thread::sleep(Duration::from_millis(300));
    let base = {
        let (stop, domain) = (stop.clone(), domain.to_owned());
        std::thread::spawn(move || baseline(&domain, &stop))
    };
    eprintln!(
        "logger-bench: recording {} s of synthetic 20 kHz traffic in domain {domain}",
        a.seconds
    );
    let rec = record(a, exe, out, domain)?;
    stop.store(true, Ordering::Relaxed);
    let base = base.join().expect("baseline thread")?;
    let published = publisher.join().expect("publisher thread")?;
    if !rec.output.status.success() {
        bail!(
            "cell-logger failed ({}): {}",
            rec.output.status,
            String::from_utf8_lossy(&rec.output.stderr)
        );
    }
    report(a, &published, &base, &rec)
}

/// The logger's run, measured from outside.
struct Recording {
    /// CPU time over the whole run [s], and the wall time it took [s].
    cpu_s: f64,
    wall_s: f64,
    /// CPU share of one core from 2 s in to the end.
    steady: Option<f64>,
    output: Output,
}

/// Runs `cell-logger` for the bench's time, watching its CPU time until it exits.
fn record(a: &Args, exe: &Path, out: &Path, domain: &str) -> Result<Recording> {
    let t0 = Instant::now();
    let child = Command::new(exe)
        .args([
            "--out",
            out.to_str().context("path")?,
            "--duration",
            &a.seconds.to_string(),
        ])
        .args(a.raw.then_some("--raw"))
        .env("CELL_DOMAIN", domain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    let pid = child.id();
    // CPU after start-up (2 s in) to the end: the steady-state share.
    let mut at_2s: Option<(f64, Instant)> = None;
    let (cpu_s, t_end) = loop {
        let Some((cpu, state)) = cell_shared::process::cpu_time_s(pid) else {
            bail!("lost track of the logger (pid {pid})")
        };
        if at_2s.is_none() && t0.elapsed() >= Duration::from_secs(2) {
            at_2s = Some((cpu, Instant::now()));
        }
        if state == 'Z' {
            break (cpu, Instant::now());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let wall_s = t_end.duration_since(t0).as_secs_f64();
    let output = child.wait_with_output()?;
    let steady = at_2s.map(|(c, t)| (cpu_s - c) / t_end.duration_since(t).as_secs_f64().max(1e-3));
    Ok(Recording {
        cpu_s,
        wall_s,
        steady,
        output,
    })
}

impl Recording {
    /// CPU share of one core over the whole run.
    fn share(&self) -> f64 {
        self.cpu_s / self.wall_s
    }
}

/// What cell-logger's final `total` and telemetry lines say.
struct Totals {
    samples: f64,
    lost: f64,
    file_bytes: f64,
    payload_bytes: f64,
    seconds: f64,
    telemetry_samples: f64,
}

impl Totals {
    /// From the logger's stdout; `seconds` stands in for a missing duration.
    fn parse(stdout: &str, seconds: f64) -> Result<Totals> {
        let total = stdout
            .lines()
            .find(|l| l.starts_with("total"))
            .context("no total line from cell-logger")?;
        let tm = stdout
            .lines()
            .find(|l| l.starts_with(cell_shared::channels::TELEMETRY.name))
            .unwrap_or("");
        Ok(Totals {
            samples: field(total, "samples").unwrap_or(0.0),
            lost: field(total, "lost").unwrap_or(f64::NAN),
            file_bytes: field(total, "file_bytes").unwrap_or(0.0),
            payload_bytes: field(total, "bytes").unwrap_or(0.0),
            seconds: field(total, "seconds").unwrap_or(seconds),
            telemetry_samples: field(tm, "samples").unwrap_or(0.0),
        })
    }
}

/// Prints the comparison and the verdict; true when the logger passed.
fn report(a: &Args, published: &Published, base: &Baseline, rec: &Recording) -> Result<bool> {
    let stdout = String::from_utf8_lossy(&rec.output.stdout);
    let totals = Totals::parse(&stdout, a.seconds)?;
    println!(
        "logger-bench: {} s, synthetic cell at 20 kHz (all recordable channels), {}",
        a.seconds,
        if a.raw {
            "cell-logger --raw"
        } else {
            "cell-logger (protobuf, 3-D scene)"
        }
    );
    println!("  published: {} telemetry blocks ({} ticks), {} reference blocks, {} status/state messages",
        published.telemetry_blocks, published.telemetry_ticks, published.reference_blocks,
        published.controller_status + published.hal_status + published.supervisor_state);
    print_table(base, rec, &totals);
    println!("  cell-logger's own figures:");
    for l in stdout.lines() {
        println!("    {l}");
    }
    let pass = totals.lost == 0.0 && rec.share() <= CPU_BUDGET;
    println!(
        "logger-bench: {} (budget: no lost sample, at most {:.0} % of one core)",
        if pass { "PASS" } else { "FAIL" },
        CPU_BUDGET * 100.0
    );
    Ok(pass)
}

/// The logger beside the bare subscriber.
fn print_table(base: &Baseline, rec: &Recording, t: &Totals) {
    println!(
        "  {:<34} {:>14} {:>16}",
        "", "cell-logger", "bare subscriber"
    );
    println!(
        "  {:<34} {:>13.2}% {:>15.2}%",
        "CPU share of one core (whole run)",
        rec.share() * 100.0,
        base.cpu_s / base.wall_s * 100.0
    );
    if let Some(s) = rec.steady {
        println!(
            "  {:<34} {:>13.2}% {:>16}",
            "CPU share of one core (after 2 s)",
            s * 100.0,
            ""
        );
    }
    println!(
        "  {:<34} {:>14} {:>16}",
        "samples (messages)", t.samples, base.messages
    );
    println!(
        "  {:<34} {:>14} {:>16}",
        "telemetry messages", t.telemetry_samples, ""
    );
    println!("  {:<34} {:>14} {:>16}", "lost", t.lost, base.lost_ticks);
    println!(
        "  {:<34} {:>11.1} MB {:>16}",
        "MCAP bytes per minute",
        t.file_bytes / t.seconds * 60.0 / 1e6,
        ""
    );
    println!(
        "  {:<34} {:>11.1} MB {:>16}",
        "payload bytes per minute",
        t.payload_bytes / t.seconds * 60.0 / 1e6,
        ""
    );
}
