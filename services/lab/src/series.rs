//! A run recorded from the live telemetry, as the experiments and their
//! figures use it.

use cell_shared::rpc::JobSummary;

/// One recorded run.
pub struct Run {
    pub summary: JobSummary,
    /// Contour section: time from its start [s], contour error [m], position, reference [m].
    pub t_s: Vec<f64>,
    pub e_m: Vec<f64>,
    pub x_m: Vec<[f64; 3]>,
    pub x_ref_m: Vec<[f64; 3]>,
}
