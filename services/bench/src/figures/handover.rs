//! `cell-bench handover`: a new controller process taking over a moving
//! robot, against the in-process hot swap of the same pair of laws.
//!
//! - Lockstep, IJC to CC at about the same point of the same job: once as a
//!   hot swap (`cellctl switch cc`), once as a hand-over to a CC shadow
//!   (`cellctl shadow start --law cc`, `cellctl handover`). From each run's
//!   telemetry: the largest per-joint current step at the law change and the
//!   contour-error excursion (the largest error in the 50 ms after it, less
//!   the largest in the 50 ms before).
//! - Realtime, 20 swaps (hand-over and rollback, alternating) during one
//!   job, against the same job without: missed commands; the HAL's ticks
//!   from taking each request in to its effect; `cellctl handover`'s round
//!   trip against `cellctl switch`'s.
//! - Lockstep, a candidate whose gains let the contour error pass the
//!   bound: ticks from the sample past it to the hand-back.

use crate::cell;
use crate::context::Ctx;
use crate::stats::ratio;
use crate::table::{Figure, Row};
use anyhow::{bail, Context, Result};
use cell_shared::channels::{self, tm_flags, Law, TelemetryBlock};
use cell_shared::config::ClockMode;
use cell_shared::ipc;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Goals of the issue: effect within 2 ticks, excursion at most the hot swap's.
pub const GOAL_TICKS: u64 = 2;
const WINDOW_TICKS: u64 = 1000;
/// The law changes this far into the job (cell time) [ticks].
const CHANGE_AT_TICKS: u64 = 40_000;

/// One law change, from the telemetry around it.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Change {
    pub tick: u64,
    pub step_a: f64,
    pub excursion_m: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Handover {
    pub hot_swaps: Vec<Change>,
    pub handovers: Vec<Change>,
    /// Realtime: missed commands of the job with 20 swaps, and without.
    pub swaps: u64,
    pub missed_with_swaps: u64,
    pub missed_without: u64,
    /// Per swap: the HAL's ticks from taking the request in to its effect.
    pub request_to_effect_ticks: Vec<u64>,
    /// Round trips of `cellctl handover` and `cellctl switch` [ms].
    pub handover_ms: Vec<f64>,
    pub switch_ms: Vec<f64>,
    /// Per automatic rollback: ticks from the sample past the bound to the hand-back.
    pub rollback_ticks: Vec<u64>,
}

/// Telemetry of the live controller: (tick, law, flags, contour error, currents).
type Tick = (u64, u32, u32, f64, [f64; 3]);

struct Tap {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Result<Vec<Tick>>>,
}

impl Tap {
    fn start(domain: &str) -> Result<Tap> {
        let stop = Arc::new(AtomicBool::new(false));
        let (d, s) = (domain.to_string(), stop.clone());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let handle = std::thread::spawn(move || -> Result<Vec<Tick>> {
            let node = crate::raw::node(&d, "bench-handover-tap")?;
            let sub = ipc::subscriber::<TelemetryBlock>(&node, &channels::TELEMETRY, None)?;
            let _ = ready_tx.send(());
            let mut out = Vec::with_capacity(1 << 20);
            while !s.load(Ordering::Relaxed) {
                while let Ok(Some(b)) = sub.receive() {
                    for t in &b.samples[..(b.count as usize).min(b.samples.len())] {
                        out.push((t.tick, t.law, t.flags, t.contour_error_m, t.iq_a));
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            out.sort_by_key(|t| t.0);
            Ok(out)
        });
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .context("the telemetry tap did not start")?;
        Ok(Tap { stop, handle })
    }

    fn stop(self) -> Result<Vec<Tick>> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle
            .join()
            .map_err(|_| anyhow::anyhow!("the tap panicked"))?
    }
}

/// The first change to CC in `ticks` and what it did.
fn change(ticks: &[Tick]) -> Result<Change> {
    let i = ticks
        .iter()
        .position(|t| t.1 == Law::Cc.code() && t.2 & tm_flags::JOB != 0)
        .context("no tick under CC in the job")?;
    if i == 0 {
        bail!("the job ran under CC from its first tick");
    }
    let c = ticks[i].0;
    let step_a = (0..3)
        .map(|j| (ticks[i].4[j] - ticks[i - 1].4[j]).abs())
        .fold(0.0, f64::max);
    let max_in = |lo: u64, hi: u64| {
        ticks
            .iter()
            .filter(|t| t.0 >= lo && t.0 < hi && t.2 & tm_flags::JOB != 0)
            .map(|t| t.3)
            .fold(0.0, f64::max)
    };
    let before = max_in(c.saturating_sub(WINDOW_TICKS), c);
    let after = max_in(c, c + WINDOW_TICKS);
    Ok(Change {
        tick: c,
        step_a,
        excursion_m: (after - before).max(0.0),
    })
}

fn tick_of(c: &cell::Cell) -> Result<u64> {
    Ok(c.json(&["status", "--json"])?["tick"].as_u64().unwrap_or(0))
}

/// Waits until the job started at tick `t0` is `CHANGE_AT_TICKS` in.
fn change_point(c: &cell::Cell, t0: u64, what: &str) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(60);
    while tick_of(c)? < t0 + CHANGE_AT_TICKS {
        if Instant::now() > deadline {
            bail!("{what}: the job did not get {CHANGE_AT_TICKS} ticks in");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}

/// One lockstep job with the law changed to CC `CHANGE_AT_TICKS` in, by
/// hot swap or by hand-over to a CC shadow.
fn lockstep_change(ctx: &Ctx, by_handover: bool, run: usize) -> Result<Change> {
    let what = if by_handover { "handover" } else { "swap" };
    let name = ctx.domain(&format!("ho{what}{run}"));
    let c = cell::start(&ctx.bins, &ctx.config_path, &name, ClockMode::Lockstep)?;
    if by_handover {
        c.json(&["shadow", "start", "--law", "cc", "--json"])?;
    }
    let tap = Tap::start(&c.domain)?;
    let t0 = tick_of(&c)?;
    c.json(&["run", "--feed", "0.02", "--json"])?;
    change_point(&c, t0, what)?;
    if by_handover {
        c.json(&["handover", "--json"])?;
    } else {
        c.json(&["switch", "cc", "--json"])?;
    }
    let job = c.json(&["job", "--wait", "--json"])?;
    if job.get("duration_s").is_none() {
        bail!("{what}: the job did not finish: {job}");
    }
    // The last blocks reach the tap.
    std::thread::sleep(Duration::from_millis(50));
    change(&tap.stop()?)
}

/// Realtime: a job with 20 swaps against one without.
fn realtime(ctx: &Ctx, out: &mut Handover) -> Result<()> {
    let name = ctx.domain("hort");
    let c = cell::start(&ctx.bins, &ctx.config_path, &name, ClockMode::Realtime)?;
    let missed = |v: &Value| v["missed_commands"].as_u64().unwrap_or(u64::MAX);
    let quiet = c.json(&["run", "--feed", "0.02", "--wait", "--json"])?;
    out.missed_without = missed(&quiet);
    for _ in 0..10 {
        let t = Instant::now();
        c.json(&["switch", "ijc", "--json"])?;
        out.switch_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    c.json(&["shadow", "start", "--json"])?;
    c.json(&["run", "--feed", "0.01", "--json"])?;
    std::thread::sleep(Duration::from_millis(500));
    for i in 0..20 {
        let args: &[&str] = if i % 2 == 0 {
            &["handover", "--json"]
        } else {
            &["handover", "--rollback", "--json"]
        };
        let t = Instant::now();
        let h = c.json(args)?;
        out.handover_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let effect = h["tick"].as_u64().unwrap_or(0);
        let asked = h["asked_tick"].as_u64().unwrap_or(0);
        out.request_to_effect_ticks
            .push(effect.saturating_sub(asked));
        out.swaps += 1;
        std::thread::sleep(Duration::from_millis(200));
    }
    let job = c.json(&["job", "--wait", "--json"])?;
    out.missed_with_swaps = missed(&job);
    c.json(&["shadow", "stop", "--json"])?;
    Ok(())
}

/// Lockstep: a candidate with a thousandth of the gains and its disturbance
/// observer all but off, handed over to mid-job and handed back by the HAL
/// when its contour error passes the bound.
fn rollbacks(ctx: &Ctx, out: &mut Handover) -> Result<()> {
    let name = ctx.domain("horoll");
    let dir = std::env::temp_dir().join(format!("cell-bench-{name}-weak"));
    let weak = cell::overlay_config(
        &ctx.config_path,
        &dir,
        "weak.toml",
        "[controller]\nkp = 1.0\nkv = 1.0\ndob_cutoff_rad_s = 1.0\n",
    )?;
    let c = cell::start(&ctx.bins, &ctx.config_path, &name, ClockMode::Lockstep)?;
    let runs = if ctx.quick { 1 } else { 3 };
    for _ in 0..runs {
        c.json(&[
            "shadow",
            "start",
            "--config",
            weak.to_str().context("path")?,
            "--json",
        ])?;
        let t0 = tick_of(&c)?;
        c.json(&["run", "--feed", "0.02", "--json"])?;
        change_point(&c, t0, "rollback")?;
        let before = c.json(&["status", "--json"])?["handover"]["rollbacks"]
            .as_u64()
            .unwrap_or(0);
        c.json(&["handover", "--json"])?;
        let deadline = Instant::now() + Duration::from_secs(20);
        let h = loop {
            let h = c.json(&["status", "--json"])?["handover"].clone();
            if h["rollbacks"].as_u64().unwrap_or(0) > before {
                break h;
            }
            if Instant::now() > deadline {
                bail!("the weak candidate was not rolled back within 20 s: {h}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let (effect, trigger) = (
            h["tick"].as_u64().unwrap_or(0),
            h["trigger_tick"].as_u64().unwrap_or(0),
        );
        out.rollback_ticks.push(effect.saturating_sub(trigger));
        c.json(&["job", "--wait", "--json"])?;
        c.json(&["shadow", "stop", "--json"])?;
        // The stopped shadow is gone before the next starts.
        std::thread::sleep(Duration::from_millis(500));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

pub fn measure(ctx: &Ctx) -> Result<Handover> {
    let mut out = Handover::default();
    let runs = if ctx.quick { 1 } else { 3 };
    for run in 0..runs {
        crate::say(&format!("handover: lockstep IJC to CC, run {}", run + 1));
        out.hot_swaps.push(lockstep_change(ctx, false, run)?);
        out.handovers.push(lockstep_change(ctx, true, run)?);
    }
    crate::say("handover: realtime, 20 swaps during a job");
    realtime(ctx, &mut out)?;
    crate::say("handover: lockstep, automatic rollbacks from a candidate past the contour bound");
    rollbacks(ctx, &mut out)?;
    Ok(out)
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

impl Figure for Handover {
    fn rows(&self) -> Vec<Row> {
        let step = |v: &[Change]| mean(v.iter().map(|c| c.step_a));
        let exc = |v: &[Change]| mean(v.iter().map(|c| c.excursion_m * 1e6));
        let (hs, hh) = (step(&self.hot_swaps), step(&self.handovers));
        let (es, eh) = (exc(&self.hot_swaps), exc(&self.handovers));
        let worst = self
            .request_to_effect_ticks
            .iter()
            .copied()
            .max()
            .unwrap_or(0);
        let exc_ratio = ratio(eh, es);
        vec![
            Row::new(
                "hand-over IJC to CC: current step at the change [A] (base: hot swap)",
                format!("{hh:.4}"),
                format!("{hs:.4}"),
            )
            .ratio(ratio(hh, hs))
            .goal("<= 1.0x", hh <= hs * 1.0 + 1e-9),
            Row::new(
                "hand-over IJC to CC: contour-error excursion [um] (base: hot swap)",
                format!("{eh:.2}"),
                format!("{es:.2}"),
            )
            .ratio(exc_ratio)
            .goal("<= 1.0x", eh <= es + 1e-9),
            Row::new(
                format!(
                    "realtime: missed commands over {} hand-overs and rollbacks (base: the same job without)",
                    self.swaps
                ),
                self.missed_with_swaps.to_string(),
                self.missed_without.to_string(),
            )
            .goal("0", self.missed_with_swaps == 0),
            Row::new(
                "realtime: ticks from the HAL taking a hand-over in to its effect, worst",
                worst.to_string(),
                "",
            )
            .goal(format!("<= {GOAL_TICKS}"), worst <= GOAL_TICKS),
            Row::new(
                "cellctl handover round trip, median [ms] (base: cellctl switch)",
                format!("{:.1}", median(&self.handover_ms)),
                format!("{:.1}", median(&self.switch_ms)),
            )
            .ratio(ratio(median(&self.handover_ms), median(&self.switch_ms))),
            Row::new(
                "automatic rollback: ticks from the sample past the contour bound to the hand-back, worst",
                self.rollback_ticks
                    .iter()
                    .max()
                    .map_or("n/a".into(), |t| t.to_string()),
                "",
            ),
        ]
    }

    fn notes(&self) -> Vec<String> {
        let list = |v: &[Change]| {
            v.iter()
                .map(|c| {
                    format!(
                        "tick {} step {:.4} A excursion {:.2} um",
                        c.tick,
                        c.step_a,
                        c.excursion_m * 1e6
                    )
                })
                .collect::<Vec<_>>()
                .join("; ")
        };
        vec![
            format!("handover: hot swaps: {}", list(&self.hot_swaps)),
            format!("handover: hand-overs: {}", list(&self.handovers)),
            format!(
                "handover: rollback latencies {:?} ticks; request-to-effect {:?} ticks",
                self.rollback_ticks, self.request_to_effect_ticks
            ),
        ]
    }
}
