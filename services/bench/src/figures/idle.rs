//! `cell-bench idle`: what an idle lockstep cell costs the machine. A cell
//! with the shipped config (it rests at `cell.lockstep_idle_hz`) and the same
//! cell with `lockstep_idle_hz = 0` (it ticks as fast as its loops go) sit
//! idle one after the other; the CPU time of their processes over a window,
//! from `/proc`, is compared with an idle process's over the same length.
//! Then each runs the default job, so that resting is seen to cost a job
//! neither its start nor its speed.

use crate::cell::{self, cpu_of, BenchCell};
use crate::context::Ctx;
use crate::stats::ratio;
use crate::table::{Figure, Row};
use anyhow::{Context, Result};
use cell_shared::config::ClockMode;
use serde::{Deserialize, Serialize};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// An idle lockstep cell may take at most this share of one core [%].
pub const GOAL_PERCENT: f64 = 2.0;

/// One idle cell, measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct IdleCell {
    /// `cell.lockstep_idle_hz` it ran with [Hz].
    pub idle_hz: f64,
    /// CPU of all its processes over the window, in % of one core.
    pub cpu_percent: f64,
    /// The same per process.
    pub per_process_percent: Vec<(String, f64)>,
    /// Ticks it made over the window.
    pub ticks: u64,
    /// The default job afterwards: wall time of `cellctl run --wait` [s]
    /// and its speed against real time.
    pub job_wall_s: f64,
    pub job_speed_x: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Idle {
    pub window_s: f64,
    pub resting: IdleCell,
    pub spinning: IdleCell,
    /// An idle process (`sleep`) over the same window, in % of one core.
    pub idle_process_percent: f64,
}

fn measure_cell(ctx: &Ctx, idle_hz: f64, window: Duration) -> Result<IdleCell> {
    let name = ctx.domain(&format!("idle{}", idle_hz as u64));
    let dir = std::env::temp_dir().join(format!("cell-bench-{name}-config"));
    let config = cell::overlay_config(
        &ctx.config_path,
        &dir,
        "idle.toml",
        &format!("[cell]\nlockstep_idle_hz = {idle_hz:.1}\n"),
    )?;
    crate::say(&format!(
        "idle: a lockstep cell with lockstep_idle_hz = {idle_hz} in domain {name}, idle for {:.0} s",
        window.as_secs_f64()
    ));
    let c = cell::start(&ctx.bins, &config, &name, ClockMode::Lockstep)?;
    // Past the start-up's own work (maps, first statuses).
    std::thread::sleep(Duration::from_secs(2));
    let pids = c.pids();
    let (a, tick0, t0) = (cpu_of(&pids), c.status()?.tick, Instant::now());
    std::thread::sleep(window);
    let (b, tick1, wall_s) = (cpu_of(&pids), c.status()?.tick, t0.elapsed().as_secs_f64());
    let per: Vec<(String, f64)> = cell::cpu_share(&a, &b, wall_s)
        .into_iter()
        .map(|(n, s)| (n, s * 100.0))
        .collect();
    let t = Instant::now();
    let (summary, _) = c.run_job(&[])?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(IdleCell {
        idle_hz,
        cpu_percent: per.iter().map(|(_, s)| s).sum(),
        per_process_percent: per,
        ticks: tick1.saturating_sub(tick0),
        job_wall_s: t.elapsed().as_secs_f64(),
        job_speed_x: summary["speed_x"].as_f64().unwrap_or(f64::NAN),
    })
}

/// An idle process's CPU over `window`, in % of one core.
fn idle_process(window: Duration) -> Result<f64> {
    let mut child = Command::new("sleep")
        .arg(format!("{}", window.as_secs_f64() + 1.0))
        .stdin(Stdio::null())
        .spawn()
        .context("starting sleep")?;
    let pid = child.id();
    let a = crate::sys::proc_cpu_s(pid).unwrap_or(f64::NAN);
    std::thread::sleep(window);
    let b = crate::sys::proc_cpu_s(pid).unwrap_or(f64::NAN);
    let _ = child.kill();
    let _ = child.wait();
    Ok((b - a) / window.as_secs_f64() * 100.0)
}

pub fn measure(ctx: &Ctx, seconds: f64) -> Result<Idle> {
    let window = Duration::from_secs_f64(seconds);
    let resting = measure_cell(ctx, ctx.cfg.cell.lockstep_idle_hz, window)?;
    let spinning = measure_cell(ctx, 0.0, window)?;
    Ok(Idle {
        window_s: seconds,
        resting,
        spinning,
        idle_process_percent: idle_process(window)?,
    })
}

impl Figure for Idle {
    fn rows(&self) -> Vec<Row> {
        let (r, s) = (&self.resting, &self.spinning);
        vec![
            Row::new(
                "idle lockstep cell: CPU [% of a core] (base: an idle process)",
                format!("{:.1}", r.cpu_percent),
                format!("{:.1}", self.idle_process_percent),
            )
            .goal(
                format!("<= {GOAL_PERCENT} %"),
                r.cpu_percent <= GOAL_PERCENT,
            ),
            Row::new(
                "idle lockstep cell: CPU [% of a core] (base: ticking as fast as it goes)",
                format!("{:.1}", r.cpu_percent),
                format!("{:.1}", s.cpu_percent),
            )
            .ratio(ratio(r.cpu_percent, s.cpu_percent)),
            Row::new(
                "default job after idling: wall [s] (base: after idling at full speed)",
                format!("{:.3}", r.job_wall_s),
                format!("{:.3}", s.job_wall_s),
            )
            .ratio(ratio(r.job_wall_s, s.job_wall_s)),
        ]
    }

    fn notes(&self) -> Vec<String> {
        let per = |c: &IdleCell| {
            c.per_process_percent
                .iter()
                .map(|(n, s)| format!("{n} {s:.1} %"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        vec![
            format!(
                "idle: {:.0} s each; resting at {} Hz: {} ticks ({}); as fast as it goes: {} ticks ({})",
                self.window_s,
                self.resting.idle_hz,
                self.resting.ticks,
                per(&self.resting),
                self.spinning.ticks,
                per(&self.spinning)
            ),
            format!(
                "idle: the default job afterwards ran at {:.1}x and {:.1}x real time",
                self.resting.job_speed_x, self.spinning.job_speed_x
            ),
        ]
    }
}
