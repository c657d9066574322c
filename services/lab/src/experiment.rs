//! `cellctl experiment paper`: the paper's comparison, IJC against CC, on the
//! running cell, in lockstep mode, realtime mode or both.
//!
//! Each run starts 1 mm off the path at full feed (the paper's robot converges
//! onto the contour from an initial error); the cell resets its plant at the
//! start of every lockstep job, so IJC and CC start from the same state (a
//! realtime job approaches its start from wherever the last one ended, at
//! rest). The runs' telemetry is recorded here, from the live channel, for the
//! plots.

use anyhow::{anyhow, bail, Result};
use cell_shared::channels::{self, tm_flags, TelemetryBlock, TelemetrySample};
use cell_shared::config::{ClockMode, Law};
use cell_shared::ipc::{self, CellNode};
use cell_shared::rpc::{JobSummary, Request, Response, RunRequest};
use serde_json::json;
use std::path::Path;
use std::time::{Duration, Instant};

use crate::paper_table::Table;
pub use crate::series::Run;

/// The paper's figures (section V): mean, max contour error [m], convergence [s].
pub const PAPER_IJC: (f64, f64, f64) = (62.67e-6, 73.54e-6, 0.6);
pub const PAPER_CC: (f64, f64, f64) = (17.39e-6, 29.4e-6, 0.2);

/// Which clocks `experiment paper` runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Clocks {
    Lockstep,
    Realtime,
    /// Every run on both, with the realtime/lockstep ratios.
    Both,
}

impl Clocks {
    pub(crate) fn names(self) -> &'static [&'static str] {
        match self {
            Clocks::Lockstep => &["lockstep"],
            Clocks::Realtime => &["realtime"],
            Clocks::Both => &["lockstep", "realtime"],
        }
    }
}

pub(crate) const FEEDS: [f64; 3] = [0.08, 0.04, 0.16];

/// The cell's clock, from its status.
fn current_clock(call: &dyn Fn(&Request) -> Result<Response>) -> Result<String> {
    match call(&Request::Status)? {
        Response::Status(s) => match s.clock {
            Some(c) => Ok(c.name().to_string()),
            None => bail!("the cell's clock is unknown (is the HAL running?)"),
        },
        other => bail!("unexpected answer: {other:?}"),
    }
}

/// Switches the cell's clock to `clock` unless it runs that already.
fn set_clock(call: &dyn Fn(&Request) -> Result<Response>, clock: &str) -> Result<()> {
    if current_clock(call)? == clock {
        return Ok(());
    }
    match call(&Request::Clock {
        clock: clock.into(),
    })? {
        Response::Done(_) => Ok(()),
        Response::Error(e) => bail!("cannot switch the clock to {clock}: {e}"),
        other => bail!("unexpected answer: {other:?}"),
    }
}

/// The plant's name: the stem of the config file the cell runs with.
fn plant_of(call: &dyn Fn(&Request) -> Result<Response>) -> Result<String> {
    match call(&Request::Status)? {
        Response::Status(s) if !s.config.is_empty() => Ok(Path::new(&s.config)
            .file_stem()
            .map_or(s.config.clone(), |f| f.to_string_lossy().into_owned())),
        Response::Status(_) => {
            bail!("the supervisor does not say which config it runs; name the plant with --plant-name")
        }
        other => bail!("unexpected answer: {other:?}"),
    }
}

pub fn paper(
    node: &CellNode,
    call: &dyn Fn(&Request) -> Result<Response>,
    out: Option<&Path>,
    clocks: Clocks,
    plant_name: Option<&str>,
    as_json: bool,
) -> Result<()> {
    let original = current_clock(call)?;
    let plant = match plant_name {
        Some(p) => p.to_string(),
        None => plant_of(call)?,
    };
    let steps = crate::progress::Steps::new(
        "experiment paper",
        (clocks.names().len() * FEEDS.len() * 2) as u64,
        as_json,
    );
    let recorded = (|| -> Result<Vec<Run>> {
        let mut runs = Vec::new();
        for clock in clocks.names() {
            set_clock(call, clock)?;
            for feed in FEEDS {
                for law in Law::ALL.iter().map(|l| l.name()) {
                    steps.doing(format!("{law} at {feed} m/s ({clock})"));
                    runs.push(record(node, call, law, feed)?);
                    steps.done_one();
                }
            }
        }
        Ok(runs)
    })();
    drop(steps);
    // The cell goes back to its clock whatever happened.
    let restored = set_clock(call, &original);
    let runs = recorded?;
    restored?;
    if let Some(dir) = out {
        write_outputs(dir, &runs, clocks.names()[0])?;
    }
    let table = Table::new(&runs, clocks);
    if as_json {
        println!("{}", serde_json::to_string_pretty(&table.json(&plant))?);
    } else {
        table.print(&plant, out);
    }
    Ok(())
}

/// Runs one offset-start job and records its contour-section telemetry.
pub fn record(
    node: &CellNode,
    call: &dyn Fn(&Request) -> Result<Response>,
    law: &str,
    feed: f64,
) -> Result<Run> {
    let telemetry = ipc::subscriber(node, &channels::TELEMETRY, None)?;
    let req = RunRequest {
        controller: Some(law.into()),
        feed_m_s: Some(feed),
        trajectory: None,
        units_mm: false,
        offset_start: true,
    };
    let job_id = match call(&Request::Run(req))? {
        Response::Started { job_id, .. } => job_id,
        Response::Error(e) => bail!("{e}"),
        other => bail!("unexpected answer: {other:?}"),
    };
    let mut run = Run {
        summary: empty_summary(),
        t_s: Vec::new(),
        e_m: Vec::new(),
        x_m: Vec::new(),
        x_ref_m: Vec::new(),
    };
    let mut t0 = None;
    let mut take = |run: &mut Run, finished: bool| {
        each_contour_sample(&telemetry, job_id, |s| {
            run.t_s
                .push(s.time_ns as f64 * 1e-9 - origin(&mut t0, s, finished));
            run.e_m.push(s.contour_error_m);
            run.x_m.push(s.x_m);
            run.x_ref_m.push(s.x_ref_m);
        })
    };
    let started = Instant::now();
    let mut last_poll = Instant::now();
    loop {
        take(&mut run, false);
        if last_poll.elapsed() > Duration::from_millis(50) {
            last_poll = Instant::now();
            match call(&Request::Job { job_id })? {
                Response::Job(r) if r.finished => {
                    if let Some(e) = r.error {
                        bail!("job {job_id} failed: {e}");
                    }
                    run.summary = r
                        .summary
                        .ok_or_else(|| anyhow!("job {job_id} finished without a summary"))?;
                    // The last blocks may still be in flight.
                    std::thread::sleep(Duration::from_millis(20));
                    take(&mut run, true);
                    return Ok(run);
                }
                Response::Job(_) => {}
                Response::Error(e) => bail!("{e}"),
                other => bail!("unexpected answer: {other:?}"),
            }
        }
        if started.elapsed() > Duration::from_secs(900) {
            bail!("job {job_id} did not finish within 900 s");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn empty_summary() -> JobSummary {
    JobSummary {
        mean_contour_error_m: f64::NAN,
        max_contour_error_m: f64::NAN,
        convergence_s: f64::NAN,
        convergence_band_m: f64::NAN,
        ..Default::default()
    }
}

/// Series as CSV (one file per run; realtime runs' names end in
/// `_realtime`) and the figures, drawn from the runs on `plotted`.
fn write_outputs(dir: &Path, runs: &[Run], plotted: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    for r in runs {
        let name = format!(
            "{}_{:.0}mm_s{}.csv",
            r.summary.controller,
            r.summary.feed_m_s * 1000.0,
            if r.summary.clock == "realtime" {
                "_realtime"
            } else {
                ""
            }
        );
        let mut text = String::from("t_s,contour_error_m,x_m,y_m,z_m,x_ref_m,y_ref_m,z_ref_m\n");
        for i in 0..r.t_s.len() {
            let (x, xr) = (r.x_m[i], r.x_ref_m[i]);
            text.push_str(&format!(
                "{},{},{},{},{},{},{},{}\n",
                r.t_s[i], r.e_m[i], x[0], x[1], x[2], xr[0], xr[1], xr[2]
            ));
        }
        std::fs::write(dir.join(&name), text).map_err(|e| anyhow!("cannot write {name}: {e}"))?;
    }
    let plotted: Vec<&Run> = runs.iter().filter(|r| r.summary.clock == plotted).collect();
    crate::plots::paper_figures(dir, &plotted)
}

/// The switch waits for IJC's contour error to exceed this [m].
const SWITCH_ABOVE_M: f64 = 100e-6;

/// `cellctl experiment switch`: IJC on the spiral, a switch to CC `after_s`
/// into the contour (at the first moment IJC's error is above 100 um), and how long the contour error takes to settle into CC's
/// steady-state band (the convergence definition of docs/experiments.md, applied to the
/// samples after the switch).
pub fn switch(
    node: &CellNode,
    call: &dyn Fn(&Request) -> Result<Response>,
    after_s: f64,
    as_json: bool,
) -> Result<()> {
    require_lockstep(call)?;
    let steps = crate::progress::Steps::new("experiment switch", 0, as_json);
    steps.doing("IJC on the spiral, then the switch to CC");
    let telemetry = ipc::subscriber(node, &channels::TELEMETRY, None)?;
    let job_id = start_ijc(call)?;
    let (trace, switch_tick, summary) = run_with_switch(call, &telemetry, job_id, after_s)?;
    let outcome = SwitchOutcome::new(&trace, switch_tick, summary)?;
    drop(steps);
    if as_json {
        println!("{}", serde_json::to_string_pretty(&outcome.json())?);
    } else {
        outcome.print();
    }
    Ok(())
}

fn require_lockstep(call: &dyn Fn(&Request) -> Result<Response>) -> Result<()> {
    match call(&Request::Status)? {
        Response::Status(s) if s.clock == Some(ClockMode::Lockstep) => Ok(()),
        Response::Status(s) => bail!(
            "the experiment needs the lockstep clock, the cell runs {}",
            s.clock_name()
        ),
        other => bail!("unexpected answer: {other:?}"),
    }
}

/// Starts IJC on the configured trajectory, to its job id.
fn start_ijc(call: &dyn Fn(&Request) -> Result<Response>) -> Result<u64> {
    let req = RunRequest {
        controller: Some("ijc".into()),
        feed_m_s: None,
        trajectory: None,
        units_mm: false,
        offset_start: false,
    };
    match call(&Request::Run(req))? {
        Response::Started { job_id, .. } => Ok(job_id),
        Response::Error(e) => bail!("{e}"),
        other => bail!("unexpected answer: {other:?}"),
    }
}

/// Hands each of the job's contour samples received so far to `take`.
fn each_contour_sample(
    telemetry: &ipc::Sub<TelemetryBlock>,
    job_id: u64,
    mut take: impl FnMut(&TelemetrySample),
) {
    while let Ok(Some(b)) = telemetry.receive() {
        for s in &b.samples[..(b.count as usize).min(b.samples.len())] {
            if s.job_id == job_id && s.flags & tm_flags::CONTOUR != 0 {
                take(s);
            }
        }
    }
}

/// The time origin of a job's contour samples [s]: while the job runs, its
/// first sample sets it; samples that arrive after it has finished only use
/// the origin there is.
fn origin(t0: &mut Option<f64>, s: &TelemetrySample, finished: bool) -> f64 {
    if finished {
        t0.unwrap_or(0.0)
    } else {
        *t0.get_or_insert(s.time_ns as f64 * 1e-9)
    }
}

/// A job's contour samples: time from its first sample [s], error [m], tick.
#[derive(Default)]
struct Trace {
    t: Vec<f64>,
    e: Vec<f64>,
    ticks: Vec<u64>,
    t0: Option<f64>,
}

impl Trace {
    /// Takes in the job's contour samples received so far (`origin` says
    /// where their time starts).
    fn drain(&mut self, telemetry: &ipc::Sub<TelemetryBlock>, job_id: u64, finished: bool) {
        each_contour_sample(telemetry, job_id, |s| {
            self.t
                .push(s.time_ns as f64 * 1e-9 - origin(&mut self.t0, s, finished));
            self.e.push(s.contour_error_m);
            self.ticks.push(s.tick);
        });
    }

    /// Switch while IJC's error is large, so there is something to settle from.
    fn due(&self, after_s: f64) -> bool {
        self.t.last().is_some_and(|x| *x >= after_s)
            && self.e.last().is_some_and(|x| *x > SWITCH_ABOVE_M)
    }
}

/// Follows the IJC job, switches it to CC once due, and waits for its end:
/// its trace, the tick of the switch and its summary.
fn run_with_switch(
    call: &dyn Fn(&Request) -> Result<Response>,
    telemetry: &ipc::Sub<TelemetryBlock>,
    job_id: u64,
    after_s: f64,
) -> Result<(Trace, u64, JobSummary)> {
    let mut trace = Trace::default();
    let mut switch_tick = None;
    let started = Instant::now();
    loop {
        trace.drain(telemetry, job_id, false);
        if switch_tick.is_none() && trace.due(after_s) {
            switch_tick = Some(switch_to_cc(call)?);
        }
        if let Response::Job(r) = call(&Request::Job { job_id })? {
            if r.finished {
                let summary = r
                    .summary
                    .ok_or_else(|| anyhow!("job {job_id} failed: {:?}", r.error))?;
                std::thread::sleep(Duration::from_millis(20));
                trace.drain(telemetry, job_id, true);
                let k = switch_tick
                    .ok_or_else(|| anyhow!("the job ended before {after_s} s of contour"))?;
                return Ok((trace, k, summary));
            }
        }
        if started.elapsed() > Duration::from_secs(600) {
            bail!("job {job_id} did not finish");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Switches the running job to CC, to the tick of the switch.
fn switch_to_cc(call: &dyn Fn(&Request) -> Result<Response>) -> Result<u64> {
    match call(&Request::Switch {
        controller: "cc".into(),
    })? {
        Response::Switched { tick, .. } => Ok(tick),
        Response::Error(e) => bail!("switch refused: {e}"),
        other => bail!("unexpected answer: {other:?}"),
    }
}

/// The switch's figures: IJC before it, CC's settling after it.
struct SwitchOutcome {
    tick: u64,
    at_s: f64,
    ijc_mean_m: f64,
    cc: cell_shared::contour::ContourStats,
    summary: JobSummary,
}

impl SwitchOutcome {
    fn new(trace: &Trace, tick: u64, summary: JobSummary) -> Result<SwitchOutcome> {
        let at = trace
            .ticks
            .iter()
            .position(|x| *x >= tick)
            .ok_or_else(|| anyhow!("no telemetry after the switch"))?;
        let before = &trace.e[..at];
        let cc = cell_shared::contour::contour_stats(&trace.t[at..], &trace.e[at..])
            .ok_or_else(|| anyhow!("too few samples after the switch"))?;
        Ok(SwitchOutcome {
            tick,
            at_s: trace.t[at],
            ijc_mean_m: before.iter().sum::<f64>() / before.len().max(1) as f64,
            cc,
            summary,
        })
    }

    fn json(&self) -> serde_json::Value {
        json!({
            "switch_tick": self.tick,
            "switch_at_s": self.at_s,
            "ijc_mean_contour_error_m": self.ijc_mean_m,
            "cc_mean_contour_error_m": self.cc.mean_m,
            "cc_band_m": self.cc.band_m,
            "settling_s": self.cc.convergence_s,
            "switch_max_step_a": self.summary.switch_max_step_a,
            "switch_bound_violations": self.summary.switch_bound_violations,
            "underruns": self.summary.underruns,
        })
    }

    fn print(&self) {
        println!(
            "switch IJC -> CC at tick {} ({:.3} s into the contour)",
            self.tick, self.at_s
        );
        println!("  IJC mean before  {:.2} um", self.ijc_mean_m * 1e6);
        println!(
            "  CC mean after    {:.2} um (band {:.2} um)",
            self.cc.mean_m * 1e6,
            self.cc.band_m * 1e6
        );
        println!(
            "  settled into CC's band {:.4} s after the switch",
            self.cc.convergence_s
        );
        println!(
            "  largest current step at the switch {:.2} mA; bound violations {}",
            self.summary.switch_max_step_a * 1e3,
            self.summary.switch_bound_violations
        );
    }
}
