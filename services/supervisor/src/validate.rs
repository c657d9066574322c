//! Validation before motion: a job is checked sample by sample before its
//! first sample is streamed, and refused whole on the first failure. The cell
//! stays idle; the error names the point or sample, where it is and what failed.
//!
//! Checks, in order, for every point of a point set ([`check_points`]) and
//! every sample of a job ([`check_samples`]):
//! - finite numbers;
//! - reachable: inverse kinematics has a solution;
//! - joint range: every arm angle within `geometry.theta_min_rad..theta_max_rad`;
//! - a margin from both singularities: `inverse_condition >=
//!   supervisor.min_inverse_condition`;
//! - samples only: rotor speed below the drive's back-EMF limit
//!   ([`DRIVE_SUPPLY_V`] / Ktn, times `supervisor.current_margin`), and the
//!   estimated current below `supervisor.current_margin * drive.peak_current_a`.
//!
//! The current estimate is deliberately conservative, since it decides
//! whether a job may start, not how it is controlled: per joint
//! `|i| <= (Mn |ddq| + |tau_load| / N + tau_c + b |dq|) / Ktn`, where Mn and Ktn
//! are the controller's nominal values (what the control law will command),
//! tau_c and b the motor's Coulomb and viscous friction, and tau_load the
//! arm-side load: the platform's weight and inertial force through the
//! Jacobian, `|J^T mP (a + g e_z)|`, plus the upper arm's and elbow's weight
//! `(m_b / 2 + m_e + rho m_f) g L |cos theta|`. Magnitudes are added, so every
//! sign combination is covered, and the platform's inertia is counted both in
//! Mn and in the load term.
//!
//! Feeds are refused when not finite, not positive, or above
//! `supervisor.max_feed_m_s`.
//!
//! The error messages are what `cellctl` prints.

use cell_shared::channels::ReferenceSample;
use cell_shared::config::CellConfig;
use cell_shared::kinematics::{Delta, KinematicsError};
use cell_shared::model::Lumped;
use nalgebra::{Matrix3, Vector3};
use std::fmt;

/// Supply voltage of the drives [V]: the 24 V winding of the Faulhaber
/// 1628 024 B. Plausible default, not in the config: with Ke = Kt in SI units
/// the rotor cannot turn faster than `U / Kt` (no-load, zero resistance), so
/// this bound is optimistic and is scaled by `supervisor.current_margin`.
pub const DRIVE_SUPPLY_V: f64 = 24.0;

/// What an index counts: points of the input set or samples of the job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subject {
    Point,
    Sample,
}

/// Where a check failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Location {
    pub subject: Subject,
    /// 0-based index of the point or sample.
    pub index: usize,
    /// Its position [m].
    pub x_m: [f64; 3],
}

impl Location {
    pub fn point(index: usize, x: &Vector3<f64>) -> Self {
        Self {
            subject: Subject::Point,
            index,
            x_m: (*x).into(),
        }
    }
    pub fn sample(index: usize, x: &Vector3<f64>) -> Self {
        Self {
            subject: Subject::Sample,
            index,
            x_m: (*x).into(),
        }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match self.subject {
            Subject::Point => "point",
            Subject::Sample => "sample",
        };
        let [x, y, z] = self.x_m;
        write!(f, "{what} {} at ({x:.6}, {y:.6}, {z:.6}) m", self.index)
    }
}

/// Why a feed, a point set or a job was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValidationError {
    /// The feed is NaN or infinite.
    #[error("feed {feed_m_s} m/s is not a finite number")]
    FeedNotFinite { feed_m_s: f64 },
    /// The feed is zero or negative.
    #[error("feed {feed_m_s} m/s: must be positive")]
    FeedNotPositive { feed_m_s: f64 },
    /// The feed exceeds `supervisor.max_feed_m_s`.
    #[error("feed {feed_m_s} m/s exceeds supervisor.max_feed_m_s = {max_m_s} m/s")]
    FeedTooHigh { feed_m_s: f64, max_m_s: f64 },
    /// A coordinate or reference value is NaN or infinite.
    #[error("{at}: non-finite value")]
    NonFinite { at: Location },
    /// Out of reach, or on a singularity (from the kinematics).
    #[error("{at}: {}", kinematics_problem(.source))]
    Kinematics {
        at: Location,
        source: KinematicsError,
    },
    /// An arm angle outside `geometry.theta_min_rad..theta_max_rad`.
    #[error(
        "{at}: joint {joint} angle {theta_rad:.4} rad outside geometry.theta_min_rad..theta_max_rad = {min_rad}..{max_rad} rad"
    )]
    JointLimit {
        at: Location,
        joint: usize,
        theta_rad: f64,
        min_rad: f64,
        max_rad: f64,
    },
    /// Closer to a singularity than `supervisor.min_inverse_condition`.
    #[error(
        "{at}: too close to a singularity (1/cond = {inverse_condition:.4} < supervisor.min_inverse_condition = {min})"
    )]
    NearSingular {
        at: Location,
        inverse_condition: f64,
        min: f64,
    },
    /// A rotor speed above the back-EMF limit.
    #[error("{at}: joint {joint} rotor speed {dq_rad_s:.1} rad/s above the drive's limit {max_rad_s:.1} rad/s; lower the feed")]
    JointSpeed {
        at: Location,
        joint: usize,
        dq_rad_s: f64,
        max_rad_s: f64,
    },
    /// An estimated current above the allowed share of the peak current.
    #[error(
        "{at}: joint {joint} needs an estimated {current_a:.3} A, above supervisor.current_margin x drive.peak_current_a = {limit_a:.3} A; lower the feed"
    )]
    Current {
        at: Location,
        joint: usize,
        current_a: f64,
        limit_a: f64,
    },
}

/// The kinematics' complaint in the words an operator needs.
fn kinematics_problem(e: &KinematicsError) -> String {
    match e {
        KinematicsError::Unreachable { arm, .. } => {
            format!("outside the workspace (out of reach of arm {arm})")
        }
        other => other.to_string(),
    }
}

/// Refuses a feed that is not finite, not positive or above the configured maximum.
pub fn check_feed(cfg: &CellConfig, feed_m_s: f64) -> Result<(), ValidationError> {
    if !feed_m_s.is_finite() {
        return Err(ValidationError::FeedNotFinite { feed_m_s });
    }
    if feed_m_s <= 0.0 {
        return Err(ValidationError::FeedNotPositive { feed_m_s });
    }
    let max_m_s = cfg.supervisor.max_feed_m_s;
    if feed_m_s > max_m_s {
        return Err(ValidationError::FeedTooHigh { feed_m_s, max_m_s });
    }
    Ok(())
}

/// Arm angles at `x`, checked for reach, joint range and singularity margin.
pub fn check_pose(
    cfg: &CellConfig,
    delta: &Delta,
    x: &Vector3<f64>,
    at: Location,
) -> Result<Vector3<f64>, ValidationError> {
    pose(cfg, delta, x, at).map(|(theta, _)| theta)
}

/// [`check_pose`] that also returns the inverse condition number it found.
fn pose(
    cfg: &CellConfig,
    delta: &Delta,
    x: &Vector3<f64>,
    at: Location,
) -> Result<(Vector3<f64>, f64), ValidationError> {
    if !x.iter().all(|c| c.is_finite()) {
        return Err(ValidationError::NonFinite { at });
    }
    let theta = delta
        .inverse(x)
        .map_err(|source| ValidationError::Kinematics { at, source })?;
    let (min_rad, max_rad) = (cfg.geometry.theta_min_rad, cfg.geometry.theta_max_rad);
    for joint in 0..3 {
        let theta_rad = theta[joint];
        if !(min_rad..=max_rad).contains(&theta_rad) {
            return Err(ValidationError::JointLimit {
                at,
                joint,
                theta_rad,
                min_rad,
                max_rad,
            });
        }
    }
    let inverse_condition = delta.inverse_condition(&theta, x);
    let min = cfg.supervisor.min_inverse_condition;
    if inverse_condition.is_nan() || inverse_condition < min {
        return Err(ValidationError::NearSingular {
            at,
            inverse_condition,
            min,
        });
    }
    Ok((theta, inverse_condition))
}

/// Checks every point of a point set: finite, reachable, in range, away from
/// singularities. The index is the point's position in `points`.
pub fn check_points(
    cfg: &CellConfig,
    delta: &Delta,
    points: &[Vector3<f64>],
) -> Result<(), ValidationError> {
    for (index, p) in points.iter().enumerate() {
        check_pose(cfg, delta, p, Location::point(index, p))?;
    }
    Ok(())
}

/// The largest values a job asks for, for the operator's summary.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Margins {
    /// Smallest inverse condition number met, and the sample where.
    pub min_inverse_condition: f64,
    pub min_inverse_condition_index: usize,
    /// Largest |dq| per joint [rad/s] and the limit.
    pub peak_dq_rad_s: [f64; 3],
    pub max_dq_rad_s: f64,
    /// Largest |ddq| per joint [rad/s^2].
    pub peak_ddq_rad_s2: [f64; 3],
    /// Largest estimated |current| per joint [A] and the limit.
    pub peak_current_a: [f64; 3],
    pub current_limit_a: f64,
}

/// Conservative per-joint current bound [A] at a pose (see the module comment).
pub fn current_estimate(
    cfg: &CellConfig,
    theta: &Vector3<f64>,
    jacobian: &Matrix3<f64>,
    a_m_s2: &Vector3<f64>,
    dq_rad_s: &Vector3<f64>,
    ddq_rad_s2: &Vector3<f64>,
) -> Vector3<f64> {
    let mo = &cfg.motor;
    let k = &cfg.controller;
    let model = Lumped::nominal(cfg);
    let plate_nm = model.plate_load_nm(jacobian, a_m_s2);
    let arms_nm = model.arm_gravity_nm(&theta.map(f64::cos));
    Vector3::from_fn(|i, _| {
        let load_nm = plate_nm[i].abs() + arms_nm[i].abs();
        let rotor_nm = k.nominal_inertia_kg_m2 * ddq_rad_s2[i].abs()
            + load_nm / mo.gear_ratio
            + mo.coulomb_friction_nm
            + mo.viscous_friction_nm_s_rad * dq_rad_s[i].abs();
        rotor_nm / k.nominal_torque_constant_nm_a
    })
}

/// Checks every sample of a sample sequence; on success returns the peaks it
/// needs. Long sequences are checked in parallel chunks; the failure reported
/// is still the first in index order.
pub fn check_samples(
    cfg: &CellConfig,
    delta: &Delta,
    samples: &[ReferenceSample],
) -> Result<Margins, ValidationError> {
    let threads = if samples.len() >= 20_000 {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
    } else {
        1
    };
    if threads <= 1 {
        return check_range(cfg, delta, samples, 0);
    }
    let chunk = samples.len().div_ceil(threads);
    let results: Vec<Result<Margins, ValidationError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = samples
            .chunks(chunk)
            .enumerate()
            .map(|(c, part)| scope.spawn(move || check_range(cfg, delta, part, c * chunk)))
            .collect();
        // A chunk cannot panic on data (no unwrap on it); re-check serially if one did.
        handles
            .into_iter()
            .enumerate()
            .map(|(c, h)| {
                h.join().unwrap_or_else(|_| {
                    check_range(
                        cfg,
                        delta,
                        &samples[c * chunk..((c + 1) * chunk).min(samples.len())],
                        c * chunk,
                    )
                })
            })
            .collect()
    });
    let mut total: Option<Margins> = None;
    for r in results {
        let m = r?;
        total = Some(match total {
            None => m,
            Some(t) => merge(t, m),
        });
    }
    Ok(total.unwrap_or_default())
}

fn merge(a: Margins, b: Margins) -> Margins {
    let max3 = |x: [f64; 3], y: [f64; 3]| [x[0].max(y[0]), x[1].max(y[1]), x[2].max(y[2])];
    let (min_inverse_condition, min_inverse_condition_index) =
        if b.min_inverse_condition < a.min_inverse_condition {
            (b.min_inverse_condition, b.min_inverse_condition_index)
        } else {
            (a.min_inverse_condition, a.min_inverse_condition_index)
        };
    Margins {
        min_inverse_condition,
        min_inverse_condition_index,
        peak_dq_rad_s: max3(a.peak_dq_rad_s, b.peak_dq_rad_s),
        max_dq_rad_s: a.max_dq_rad_s,
        peak_ddq_rad_s2: max3(a.peak_ddq_rad_s2, b.peak_ddq_rad_s2),
        peak_current_a: max3(a.peak_current_a, b.peak_current_a),
        current_limit_a: a.current_limit_a,
    }
}

/// Checks `samples`, the first of which has job index `offset`.
fn check_range(
    cfg: &CellConfig,
    delta: &Delta,
    samples: &[ReferenceSample],
    offset: usize,
) -> Result<Margins, ValidationError> {
    let current_limit_a = cfg.supervisor.current_margin * cfg.drive.peak_current_a;
    let max_dq_rad_s = cfg.supervisor.current_margin * DRIVE_SUPPLY_V
        / cfg.controller.nominal_torque_constant_nm_a;
    let mut margins = Margins {
        min_inverse_condition: f64::INFINITY,
        max_dq_rad_s,
        current_limit_a,
        ..Margins::default()
    };
    for (k, s) in samples.iter().enumerate() {
        let index = offset + k;
        let x = Vector3::from(s.x_m);
        let at = Location::sample(index, &x);
        let finite = [s.x_m, s.v_m_s, s.a_m_s2, s.q_rad, s.dq_rad_s, s.ddq_rad_s2]
            .iter()
            .flatten()
            .all(|v| v.is_finite());
        if !finite {
            return Err(ValidationError::NonFinite { at });
        }
        let (theta, inverse_condition) = pose(cfg, delta, &x, at)?;
        if inverse_condition < margins.min_inverse_condition {
            margins.min_inverse_condition = inverse_condition;
            margins.min_inverse_condition_index = index;
        }
        let jacobian = delta
            .jacobian(&theta, &x)
            .map_err(|source| ValidationError::Kinematics { at, source })?;
        let dq = Vector3::from(s.dq_rad_s);
        let ddq = Vector3::from(s.ddq_rad_s2);
        let current = current_estimate(cfg, &theta, &jacobian, &Vector3::from(s.a_m_s2), &dq, &ddq);
        for joint in 0..3 {
            let dq_rad_s = dq[joint].abs();
            if dq_rad_s > max_dq_rad_s {
                return Err(ValidationError::JointSpeed {
                    at,
                    joint,
                    dq_rad_s,
                    max_rad_s: max_dq_rad_s,
                });
            }
            if current[joint] > current_limit_a {
                return Err(ValidationError::Current {
                    at,
                    joint,
                    current_a: current[joint],
                    limit_a: current_limit_a,
                });
            }
            margins.peak_dq_rad_s[joint] = margins.peak_dq_rad_s[joint].max(dq_rad_s);
            margins.peak_ddq_rad_s2[joint] = margins.peak_ddq_rad_s2[joint].max(ddq[joint].abs());
            margins.peak_current_a[joint] = margins.peak_current_a[joint].max(current[joint]);
        }
    }
    Ok(margins)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn cfg() -> CellConfig {
        CellConfig::parse(
            include_str!("../../../config/cell.toml"),
            Path::new("cell.toml"),
        )
        .unwrap()
    }

    #[test]
    fn feeds_are_checked() {
        let c = cfg();
        assert!(check_feed(&c, 0.08).is_ok());
        for (feed, word) in [
            (0.0, "positive"),
            (-0.01, "positive"),
            (f64::NAN, "finite"),
            (f64::INFINITY, "finite"),
            (0.9, "max_feed"),
        ] {
            let e = check_feed(&c, feed).unwrap_err().to_string();
            assert!(e.contains(word), "{feed}: {e}");
        }
    }

    #[test]
    fn unreachable_point_is_named_with_its_index() {
        let c = cfg();
        let d = Delta::new(&c.geometry);
        let mut pts: Vec<_> = (0..10)
            .map(|i| Vector3::new(0.001 * i as f64, 0.0, -0.055))
            .collect();
        assert!(check_points(&c, &d, &pts).is_ok());
        pts[7] = Vector3::new(0.0, 0.0, -0.5);
        let e = check_points(&c, &d, &pts).unwrap_err();
        assert!(
            matches!(
                e,
                ValidationError::Kinematics {
                    at: Location {
                        subject: Subject::Point,
                        index: 7,
                        ..
                    },
                    ..
                }
            ),
            "{e:?}"
        );
        let msg = e.to_string();
        assert!(
            msg.contains("point 7")
                && msg.contains("-0.500000")
                && msg.contains("outside the workspace"),
            "{msg}"
        );
    }

    #[test]
    fn non_finite_point_is_named() {
        let c = cfg();
        let d = Delta::new(&c.geometry);
        let pts = [
            Vector3::new(0.0, 0.0, -0.055),
            Vector3::new(f64::NAN, 0.0, -0.055),
        ];
        let e = check_points(&c, &d, &pts).unwrap_err().to_string();
        assert!(e.contains("point 1") && e.contains("non-finite"), "{e}");
    }

    #[test]
    fn singularity_margin_is_enforced() {
        let mut c = cfg();
        let d = Delta::new(&c.geometry);
        let p = Vector3::new(0.0, 0.0, -0.055);
        let theta = d.inverse(&p).unwrap();
        let k = d.inverse_condition(&theta, &p);
        c.supervisor.min_inverse_condition = (k * 1.01).min(1.0);
        let e = check_points(&c, &d, &[p]).unwrap_err().to_string();
        assert!(e.contains("point 0") && e.contains("singularity"), "{e}");
    }

    #[test]
    fn joint_limit_is_enforced() {
        let mut c = cfg();
        let d = Delta::new(&c.geometry);
        let p = Vector3::new(0.0, 0.0, -0.055);
        let theta = d.inverse(&p).unwrap();
        c.geometry.theta_max_rad = theta.max() - 1e-3;
        let e = check_points(&c, &d, &[p]).unwrap_err().to_string();
        assert!(e.contains("joint") && e.contains("theta_max_rad"), "{e}");
    }

    #[test]
    fn holding_current_is_small_and_positive() {
        let c = cfg();
        let d = Delta::new(&c.geometry);
        let p = Vector3::new(0.0, 0.0, -0.055);
        let theta = d.inverse(&p).unwrap();
        let j = d.jacobian(&theta, &p).unwrap();
        let i = current_estimate(
            &c,
            &theta,
            &j,
            &Vector3::zeros(),
            &Vector3::zeros(),
            &Vector3::zeros(),
        );
        // Friction 0.3 mNm / 6.6 mNm/A = 45 mA plus tens of mA of gravity.
        for k in 0..3 {
            assert!(i[k] > 0.045 && i[k] < 0.2, "{i:?}");
        }
    }
}
