//! From an operator's run request to a validated job, or a clear refusal.
//!
//! Everything is checked here, before the first sample is sent: the point set,
//! the feed, and every sample of the assembled job. A refused job leaves the
//! cell exactly as it was.

use crate::job::{self, JobOptions};
use crate::points::{self, Units};
use crate::trajectory;
use cell_shared::channels::ReferenceSample;
use cell_shared::config::CellConfig;
use cell_shared::kinematics::Delta;
use cell_shared::rpc::RunRequest;
use nalgebra::Vector3;
use std::path::Path;

/// A job ready to stream.
#[derive(Debug, Clone)]
pub struct Planned {
    pub job_id: u64,
    pub samples: Vec<ReferenceSample>,
    /// "spiral" or the point-set file name.
    pub name: String,
    pub feed_m_s: f64,
    /// Things the operator should know (dropped duplicates, ...).
    pub notes: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("{0}")]
    Points(#[from] points::PointsError),
    #[error("{0}")]
    Job(#[from] job::JobError),
}

pub fn plan(
    cfg: &CellConfig,
    delta: &Delta,
    job_id: u64,
    req: &RunRequest,
    start_m: [f64; 3],
    lockstep: bool,
) -> Result<Planned, PlanError> {
    let feed_m_s = req.feed_m_s.unwrap_or(cfg.supervisor.feed_m_s);
    let mut notes = Vec::new();
    let (name, path) = match &req.trajectory {
        Some(file) => {
            let units = if req.units_mm {
                Units::Millimetres
            } else {
                Units::Metres
            };
            let set = points::load_points(Path::new(file), units)?;
            if set.dropped_duplicates > 0 {
                notes.push(format!(
                    "dropped {} consecutive duplicate points",
                    set.dropped_duplicates
                ));
            }
            let name = Path::new(file)
                .file_name()
                .map_or(file.clone(), |n| n.to_string_lossy().into_owned());
            (name, set.points)
        }
        None => (
            "spiral".to_string(),
            trajectory::default_spiral(&cfg.supervisor),
        ),
    };
    let opts = JobOptions {
        offset_start: req.offset_start,
        reset_plant: lockstep,
    };
    let (job, _margins) = job::plan_job(delta, cfg, Vector3::from(start_m), &path, feed_m_s, opts)?;
    let samples = job.samples;
    Ok(Planned {
        job_id,
        samples,
        name,
        feed_m_s,
        notes,
    })
}
