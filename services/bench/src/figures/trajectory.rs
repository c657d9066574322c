//! Figure 5, trajectory: how long the supervisor takes to build a job (the
//! whole pipeline, `build_job`), for the default job and for a 10 s job.

use crate::context::Ctx;
use crate::stats::{round3, Summary};
use crate::table::{Figure, Row};
use anyhow::Result;
use cell_shared::kinematics::Delta;
use cell_supervisor::job::{build_job, JobOptions};
use cell_supervisor::trajectory::spiral;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// A 10 s job must build within this [ms].
pub const GOAL_10S_JOB_MS: f64 = 100.0;

/// Whether building a 10 s job in `ms` meets the goal.
pub fn goal_met(ms: f64) -> bool {
    ms <= GOAL_10S_JOB_MS
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Trajectory {
    pub default_job: Job,
    pub job_10s: Job,
    /// Builds of each job.
    pub runs: usize,
}

/// One job's build times [ms, to 1 us].
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Job {
    pub samples: usize,
    /// Its length at the control period.
    #[serde(default)]
    pub seconds: f64,
    pub median_ms: f64,
    pub max_ms: f64,
}

/// Each job built 10 times (`--quick` 3).
pub fn measure(ctx: &Ctx) -> Result<Trajectory> {
    let runs = if ctx.quick { 3 } else { 10 };
    crate::say(&format!(
        "trajectory: building the default job and a 10 s job, {runs} times each"
    ));
    let cfg = &ctx.cfg;
    let delta = Delta::new(&cfg.geometry);
    let home = Vector3::from(cfg.geometry.home_m);
    let time = |path: &[Vector3<f64>]| -> Result<Job> {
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
        let s = Summary::of(&mut ms);
        Ok(Job {
            samples,
            seconds: samples as f64 * cfg.period_s(),
            median_ms: round3(s.median),
            max_ms: round3(s.max),
        })
    };
    let default_job = time(&cell_supervisor::trajectory::default_spiral(
        &cfg.supervisor,
    ))?;
    // The criterion bench's 10 s job: 11.2 turns of the default spiral's size.
    let turns = 11.2;
    let long = spiral(
        Vector3::new(0.0, 0.0, -0.055),
        0.010,
        0.020,
        turns,
        (turns * 64.0) as usize + 1,
    );
    Ok(Trajectory {
        default_job,
        job_10s: time(&long)?,
        runs,
    })
}

impl Figure for Trajectory {
    fn rows(&self) -> Vec<Row> {
        vec![Row::new(
            "5 trajectory: 10 s job generation",
            format!("{:.1} ms", self.job_10s.median_ms),
            "",
        )
        .goal("<= 100 ms", goal_met(self.job_10s.median_ms))]
    }
}
