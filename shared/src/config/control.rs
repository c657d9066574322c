//! The controller's laws and limits, the supervisor's jobs and hand-overs.

use super::Law;
use serde::{Deserialize, Serialize};

/// The IJC's nominal inertia Mn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NominalInertia {
    /// `controller.nominal_inertia_kg_m2` for every joint at every pose: the
    /// paper's choice.
    Constant,
    /// Each joint's diagonal of the nominal lumped mass matrix at the
    /// reference pose, over N^2, every tick (`model::Lumped`).
    Pose,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSection {
    pub law: Law,
    /// Position gain [1/s^2].
    pub kp: f64,
    /// Velocity gain [1/s].
    pub kv: f64,
    /// Disturbance observer cut-off g [rad/s].
    pub dob_cutoff_rad_s: f64,
    /// Velocity observer bandwidth [rad/s].
    pub velocity_observer_rad_s: f64,
    /// Nominal rotor-side inertia Mn per joint [kg m^2] (the constant model's).
    pub nominal_inertia_kg_m2: f64,
    /// Where Mn comes from (see `NominalInertia`).
    pub nominal_inertia_model: NominalInertia,
    /// Nominal torque constant Ktn [N m/A].
    pub nominal_torque_constant_nm_a: f64,
    /// Sliding surface slopes cT, cN, cB [1/s].
    pub cc_c: [f64; 3],
    /// Switching gains kT, kN, kB [A·rad/m] (they act through Jd^T J^T).
    pub cc_k: [f64; 3],
    /// Boundary layer width of sat(s/phi) [m/s]; 0 means the paper's pure sign().
    pub cc_boundary_layer_m_s: f64,
    /// |v x a| below this counts as no curvature [m^2/s^3].
    pub cc_min_curvature: f64,
    /// Compute time above this counts as an overrun [ns].
    pub overrun_ns: u64,
    /// Lockstep: wall time the controller waits for a streamed reference before
    /// counting an underrun [ms].
    pub lockstep_reference_wait_ms: u64,
    /// Realtime: wall time without feedback before the controller reports the HAL lost [ms].
    pub hal_timeout_ms: u64,
    /// Largest |q_ref - q| a reference may ask for before it is rejected [rad].
    pub max_reference_step_rad: f64,
    /// Largest rotor-side joint speed a reference may ask for [rad/s].
    pub max_reference_speed_rad_s: f64,
    /// Largest rotor-side joint acceleration a reference may ask for [rad/s^2].
    pub max_reference_accel_rad_s2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorSection {
    pub feed_m_s: f64,
    /// Default job: spiral centre [m].
    pub spiral_center_m: [f64; 3],
    pub spiral_radius_m: f64,
    pub spiral_height_m: f64,
    pub spiral_turns: f64,
    /// Speed of the approach from the home pose to the start [m/s].
    pub approach_speed_m_s: f64,
    /// Duration of the ramp-in to and ramp-out from the feed [s].
    pub ramp_s: f64,
    /// Offset of the start from the path for convergence experiments [m].
    pub offset_start_m: f64,
    /// Largest feed the drives are allowed to be asked for [m/s].
    pub max_feed_m_s: f64,
    /// Smallest distance to a singularity, as the Jacobian's inverse condition number.
    pub min_inverse_condition: f64,
    /// Fraction of the peak current a trajectory may need.
    pub current_margin: f64,
}

/// A shadow controller beside the live one, and hand-overs between them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandoverSection {
    /// After a hand-over, how long the new live controller is watched and
    /// handed back on a failure [ms].
    pub window_ms: u64,
    /// Within the window: this many commands missed in a row hand back.
    pub max_missed_in_row: u32,
    /// Within the window: a contour error above this hands back [m].
    pub contour_error_bound_m: f64,
    /// Within the window: a joint further than this from its reference
    /// hands back, rotor side [rad]. A lag along the path is no contour
    /// error; below `controller.max_reference_step_rad`, so that the
    /// controller handed back still accepts the job's reference.
    pub tracking_error_bound_rad: f64,
    /// A shadow that sends nothing for this long is dropped; in lockstep
    /// the HAL waits this long for its answer [ms].
    pub shadow_timeout_ms: u64,
    /// How long a candidate waits for the live controller's state [ms].
    pub snapshot_timeout_ms: u64,
}
