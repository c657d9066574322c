//! Figure 3b: lockstep speed when the cell shares the machine with CPU-bound
//! processes, under the doorbell (`lockstep_wait = "doorbell"`: spin while
//! the peer is likely to answer, then sleep until it rings) against spinning
//! and yielding (`"spin"`), in the same run.
//!
//! Each block starts a fresh cell with one policy, starts 0, 1 or 2 busy
//! loops (`sh -c 'while :; do :; done'`) beside it and runs the default job;
//! the policies alternate block by block so that both see the same machine.
//! The figure is the median `speed_x` of each policy's jobs per load.

use super::lockstep::{job_speed, median_of, JobRun};
use crate::cell;
use crate::context::Ctx;
use crate::stats::{or_nan, ratio};
use crate::table::{Figure, Row};
use anyhow::{bail, Context, Result};
use cell_shared::config::ClockMode;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// Quiet machine: the doorbell keeps at least this share of spinning's speed.
pub const GOAL_QUIET_RATIO: f64 = 0.95;
/// Speed with one busy process beside the cell [x real time].
pub const GOAL_ONE_BUSY_X: f64 = 10.0;
/// Speed with two busy processes beside the cell [x real time].
pub const GOAL_TWO_BUSY_X: f64 = 6.0;

/// The policies compared, as `lockstep_wait` spells them.
const POLICIES: [&str; 2] = ["doorbell", "spin"];

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Contention {
    /// One per number of busy processes: 0, 1, 2.
    pub loads: Vec<Load>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Load {
    /// Busy processes beside the cell.
    pub busy: usize,
    /// Median `speed_x` [x real time].
    #[serde(deserialize_with = "or_nan")]
    pub doorbell_x: f64,
    #[serde(deserialize_with = "or_nan")]
    pub spin_x: f64,
    pub doorbell_runs: Vec<JobRun>,
    pub spin_runs: Vec<JobRun>,
}

impl Contention {
    /// The figures with `busy` processes beside the cell (empty if not measured).
    pub fn load(&self, busy: usize) -> Load {
        self.loads
            .iter()
            .find(|l| l.busy == busy)
            .cloned()
            .unwrap_or(Load {
                busy,
                doorbell_x: f64::NAN,
                spin_x: f64::NAN,
                ..Load::default()
            })
    }

    /// Doorbell over spin-and-yield on a quiet machine.
    pub fn quiet_ratio(&self) -> Option<f64> {
        self.load(0).ratio()
    }
}

impl Load {
    fn ratio(&self) -> Option<f64> {
        ratio(self.doorbell_x, self.spin_x)
    }

    pub fn goal_met(&self) -> bool {
        match self.busy {
            0 => self.ratio().is_some_and(|r| r >= GOAL_QUIET_RATIO),
            1 => self.doorbell_x >= GOAL_ONE_BUSY_X,
            _ => self.doorbell_x >= GOAL_TWO_BUSY_X,
        }
    }
}

/// Busy loops, stopped when dropped.
struct Busy(Vec<Child>);

impl Busy {
    fn start(n: usize) -> Result<Busy> {
        let mut v = Vec::new();
        for _ in 0..n {
            v.push(
                Command::new("sh")
                    .args(["-c", "while :; do :; done"])
                    .stdin(Stdio::null())
                    .spawn()
                    .context("starting a busy loop")?,
            );
        }
        Ok(Busy(v))
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `config` with `cell.lockstep_wait` set to `policy`, written to `dir`.
fn config_with(config: &Path, policy: &str, dir: &Path) -> Result<PathBuf> {
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    let mut found = false;
    let out: Vec<String> = text
        .lines()
        .map(|l| {
            if l.trim_start().starts_with("lockstep_wait") {
                found = true;
                format!("lockstep_wait = \"{policy}\"")
            } else {
                l.to_string()
            }
        })
        .collect();
    if !found {
        bail!("{} has no cell.lockstep_wait to vary", config.display());
    }
    std::fs::create_dir_all(dir)?;
    let path = dir.join(format!("cell-{policy}.toml"));
    std::fs::write(&path, out.join("\n") + "\n")?;
    Ok(path)
}

/// Jobs per block: a quiet job takes a quarter of a second, and the quiet
/// ratio is a close one; a loaded job under spin-and-yield can take half a
/// minute.
fn jobs_per_block(ctx: &Ctx, busy: usize) -> usize {
    match (busy, ctx.quick) {
        (0, false) => 5,
        (0, true) => 2,
        _ => 1,
    }
}

/// Rounds (3, `--quick` 1) of: for 0, 1, 2 busy processes, a block per
/// policy, each a fresh cell and its default jobs.
pub fn measure(ctx: &Ctx) -> Result<Contention> {
    let rounds = if ctx.quick { 1 } else { 3 };
    let dir = std::env::temp_dir().join(format!("cell-bench-{}", ctx.domain("contention")));
    let configs: Vec<PathBuf> = POLICIES
        .iter()
        .map(|p| config_with(&ctx.config_path, p, &dir))
        .collect::<Result<_>>()?;
    let mut loads: Vec<Load> = (0..=2)
        .map(|busy| Load {
            busy,
            ..Load::default()
        })
        .collect();
    for round in 0..rounds {
        for load in &mut loads {
            // Alternate which policy goes first from round to round.
            let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
            for p in order {
                let policy = POLICIES[p];
                let domain = ctx.domain(&format!("ct{}{}", load.busy, &policy[..1]));
                let cell = cell::start(&ctx.bins, &configs[p], &domain, ClockMode::Lockstep)?;
                let busy = Busy::start(load.busy)?;
                let what = format!(
                    "round {}: {policy}, {} busy process(es) beside the cell",
                    round + 1,
                    load.busy
                );
                for _ in 0..jobs_per_block(ctx, load.busy) {
                    let run = job_speed(&cell, &what, &["--timeout", "600"])?;
                    if p == 0 {
                        load.doorbell_runs.push(run);
                    } else {
                        load.spin_runs.push(run);
                    }
                }
                drop(busy);
                drop(cell);
            }
        }
    }
    let speed = |r: &JobRun| r.speed_x;
    for load in &mut loads {
        load.doorbell_x = median_of(&load.doorbell_runs, speed);
        load.spin_x = median_of(&load.spin_runs, speed);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Contention { loads })
}

impl Figure for Contention {
    fn rows(&self) -> Vec<Row> {
        let x = |v: f64| format!("{v:.2}x");
        self.loads
            .iter()
            .map(|l| {
                let (name, goal) = match l.busy {
                    0 => (
                        "3 doorbell wait, quiet (base: spin, yield)",
                        format!(">= {GOAL_QUIET_RATIO} of base"),
                    ),
                    1 => (
                        "  one busy process beside the cell",
                        format!(">= {GOAL_ONE_BUSY_X}x"),
                    ),
                    _ => (
                        "  two busy processes beside the cell",
                        format!(">= {GOAL_TWO_BUSY_X}x"),
                    ),
                };
                Row::new(name, x(l.doorbell_x), x(l.spin_x))
                    .ratio(l.ratio())
                    .goal(goal, l.goal_met())
            })
            .collect()
    }
}
