//! Delta robot kinematics: closed forms, no iteration, no heap.
//!
//! Conventions: base frame at the centre of the base triangle, z up; arm i sits at
//! angle phi_i = 0, 120, 240 degrees about z; theta_i is the upper arm's angle
//! below the horizontal (positive down); output-shaft angles, not rotor angles.
//!
//! Decisions:
//! - Inverse kinematics per arm solves `A cos(theta) + B sin(theta) = C` in the
//!   arm's own plane (R. L. Williams II) and takes the elbow-out root
//!   `atan2(B, A) + acos(C / |(A, B)|)`. On that branch `s_i . b_i` equals
//!   `|(A, B)| sin(acos(C / |(A, B)|)) / 2 >= 0`, so the branch is also the one on
//!   which `J_theta` keeps its sign across the whole workspace.
//! - Forward kinematics intersects the three spheres of radius l about the
//!   elbows shifted inward by r, by trilateration in the frame of the three
//!   centres (exact, no special case for equal heights), and keeps the branch
//!   with the lower z.
//! - `J = J_x^-1 J_theta` with `J_x` rows `s_i^T` and `J_theta = diag(s_i . b_i)`;
//!   `h = J_x^-1 k` with `k_i = (s_i . b'_i) thetadot_i^2 - |s_i dot|^2` from
//!   differentiating `s_i . s_i = l^2` twice (`b'_i = d b_i / d theta_i`).
//! - Distance to singularity (`inverse_condition`) is dimensionless and scale
//!   free: `1/cond(J_x)` on unit rows, and for the diagonal `J_theta` the
//!   smallest `|s_i . b_i| / (|s_i| |b_i|)`, i.e. its 1/cond measured against the
//!   ideal unit diagonal. The plain max/min ratio of the diagonal would read 1
//!   when all three arms stretch out together at the bottom of the workspace,
//!   which is exactly the serial singularity it is meant to catch.
//! - The hot-path functions (`forward`, `pose`, `jacobian`, `bias_acceleration`,
//!   `jacobian_and_bias`, and `motion` and `motion_at`, the plant's
//!   all-in-one, which `pose` lets start from a pose already computed) use
//!   fixed-size nalgebra types only and decide the 1e-9 singularity test with
//!   a determinant bound first; 1/cond itself is computed only when that
//!   bound cannot decide, and then (as in `inverse_condition`, which path
//!   validation calls per sample) in closed form, with nalgebra's SVD only
//!   near the singularity.

// Negated comparisons (`!(x > 0.0)`) are deliberate: NaN from an overflowing
// input must land in the error branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::config::Geometry;
use nalgebra::{Matrix3, Vector3};

/// Below this inverse condition number a pose counts as singular.
pub const SINGULAR_INVERSE_CONDITION: f64 = 1e-9;

/// `C / |(A, B)|` may exceed 1 by this much from rounding alone at the
/// workspace boundary; beyond it the point is out of reach.
const REACH_TOLERANCE: f64 = 1e-12;

const SQRT3_2: f64 = 0.866_025_403_784_438_6;

/// (cos phi_i, sin phi_i) for phi = 0, 120, 240 degrees, exact to the last bit
/// so the three arms are exactly symmetric.
const ARM_DIR: [(f64, f64); 3] = [(1.0, 0.0), (-0.5, SQRT3_2), (-0.5, -SQRT3_2)];

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("point ({x:.6}, {y:.6}, {z:.6}) m is out of reach of arm {arm}")]
    Unreachable { arm: usize, x: f64, y: f64, z: f64 },
    #[error("arm angles have no assembly (forearm spheres do not intersect)")]
    NoAssembly,
    #[error("{kind} singularity (1/cond = {inverse_condition:.2e})")]
    Singular {
        kind: Singularity,
        inverse_condition: f64,
    },
    #[error("non-finite input")]
    NonFinite,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Singularity {
    /// Arm and forearm aligned: det J_theta = 0 (workspace boundary).
    Inverse,
    /// Forearms coplanar: det J_x = 0 (platform gains a freedom).
    Direct,
}

impl std::fmt::Display for Singularity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Singularity::Inverse => "inverse (serial)",
            Singularity::Direct => "direct (parallel)",
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Delta {
    pub geometry: Geometry,
}

/// Per-arm vectors at a pose: forearm `s_i` (elbow to platform joint),
/// `b_i = d elbow / d theta_i` and `b'_i = d b_i / d theta_i`.
struct ArmVectors {
    s: [Vector3<f64>; 3],
    b: [Vector3<f64>; 3],
    db: [Vector3<f64>; 3],
}

/// Sines and cosines of the three arm angles, computed once and shared by
/// forward kinematics, the arm vectors and gravity.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ArmTrig {
    sin: [f64; 3],
    cos: [f64; 3],
}

impl ArmTrig {
    fn of(theta: &Vector3<f64>) -> Self {
        let t = [theta[0].sin_cos(), theta[1].sin_cos(), theta[2].sin_cos()];
        Self {
            sin: [t[0].0, t[1].0, t[2].0],
            cos: [t[0].1, t[1].1, t[2].1],
        }
    }
}

/// Arm angles with their platform position (`Delta::pose`), kept with the
/// sines and cosines that produced it, so a dynamics evaluation at the same
/// angles (`Delta::motion_at`) starts from them instead of computing them
/// again.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    theta_rad: Vector3<f64>,
    trig: ArmTrig,
    position_m: Vector3<f64>,
}

impl Pose {
    /// The arm angles [rad].
    pub fn theta_rad(&self) -> &Vector3<f64> {
        &self.theta_rad
    }

    /// The platform position [m].
    pub fn position_m(&self) -> &Vector3<f64> {
        &self.position_m
    }

    /// Whether these are exactly the angles `theta_rad`, bit for bit.
    pub fn is_at(&self, theta_rad: &Vector3<f64>) -> bool {
        self.theta_rad
            .iter()
            .zip(theta_rad.iter())
            .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

/// The kinematic terms of one dynamics evaluation (`Delta::motion`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// Platform position p [m].
    pub position_m: Vector3<f64>,
    /// J with pdot = J thetadot [m/rad].
    pub jacobian: Matrix3<f64>,
    /// h with pddot = J thetaddot + h [m/s^2].
    pub bias_m_s2: Vector3<f64>,
    /// cos(theta_i), for the arms' gravity torque.
    pub cos_theta: Vector3<f64>,
}

fn finite3(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn finite_matrix(m: &Matrix3<f64>) -> bool {
    m.iter().all(|x| x.is_finite())
}

/// Finite input can still overflow (|p| near 1e300): report it, never pass NaN on.
fn checked(v: Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
    if finite3(&v) {
        Ok(v)
    } else {
        Err(KinematicsError::NonFinite)
    }
}

fn unit_dir(i: usize) -> Vector3<f64> {
    let (c, s) = ARM_DIR[i];
    Vector3::new(c, s, 0.0)
}

/// Below this 1/cond the closed form of `inverse_condition_of` leaves the
/// exact SVD to decide: its smallest eigenvalue carries an absolute error of
/// a few eps times the largest, i.e. about 1e-10 relative at 1/cond = 1e-3.
const CLOSED_FORM_MIN: f64 = 1e-3;

/// 1/cond_2 = sigma_min / sigma_max of a 3x3 matrix, in [0, 1].
///
/// From the eigenvalues of the symmetric `M^T M` in closed form (the
/// trigonometric solution of its characteristic cubic), about ten times
/// cheaper than nalgebra's iterative SVD, which runs only where the closed
/// form loses precision: near a singularity, at a double eigenvalue (the
/// delta's symmetric poses) and on overflow. Path validation calls this for
/// every sample of a job.
fn inverse_condition_of(m: &Matrix3<f64>) -> f64 {
    if !finite_matrix(m) {
        return 0.0;
    }
    let a = m.transpose() * m;
    let off = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    let p2 =
        (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * off;
    if q.is_finite() && p2.is_finite() {
        if q > 0.0 && p2 <= (1e-30 * q).powi(2) {
            return 1.0;
        }
        let p = (p2 / 6.0).sqrt();
        let b = (a - Matrix3::from_diagonal_element(q)) * (1.0 / p);
        let r = b.determinant() / 2.0;
        // |r| near 1 is a double eigenvalue, where acos turns eps into sqrt(eps).
        if r.abs() < 1.0 - 1e-6 {
            let phi = r.acos() / 3.0;
            let largest = q + 2.0 * p * phi.cos();
            let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
            if largest > 0.0 && smallest >= CLOSED_FORM_MIN * CLOSED_FORM_MIN * largest {
                return (smallest / largest).sqrt().clamp(0.0, 1.0);
            }
        }
    }
    let sv = m.singular_values();
    let max = sv.max();
    if !(max > 0.0) {
        return 0.0;
    }
    (sv.min() / max).clamp(0.0, 1.0)
}

impl Delta {
    pub fn new(geometry: &Geometry) -> Self {
        Self {
            geometry: geometry.clone(),
        }
    }

    /// Arm angles theta [rad] that put the platform at `p` [m].
    pub fn inverse(&self, p: &Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
        if !finite3(p) {
            return Err(KinematicsError::NonFinite);
        }
        let g = &self.geometry;
        let (big_l, l) = (g.upper_arm_m, g.forearm_m);
        let offset = g.base_radius_m - g.platform_radius_m;
        let mut theta = Vector3::zeros();
        for i in 0..3 {
            let (cu, su) = ARM_DIR[i];
            // Platform point in the arm's frame: x outward along the arm, y along
            // the joint axis, z up; the platform radius folds into the offset.
            let dx = cu * p.x + su * p.y - offset;
            let py = -su * p.x + cu * p.y;
            let pz = p.z;
            let a = -2.0 * big_l * dx;
            let b = 2.0 * big_l * pz;
            let c = l * l - big_l * big_l - dx * dx - py * py - pz * pz;
            let rho = a.hypot(b);
            let unreachable = KinematicsError::Unreachable {
                arm: i,
                x: p.x,
                y: p.y,
                z: p.z,
            };
            if !(rho > 0.0) {
                return Err(unreachable);
            }
            let ratio = c / rho;
            if !(ratio.abs() <= 1.0 + REACH_TOLERANCE) {
                return Err(unreachable);
            }
            let mut t = b.atan2(a) + ratio.clamp(-1.0, 1.0).acos();
            if t > std::f64::consts::PI {
                t -= std::f64::consts::TAU;
            }
            theta[i] = t;
        }
        checked(theta)
    }

    /// Platform position [m] for arm angles `theta` [rad] (the lower assembly branch).
    pub fn forward(&self, theta: &Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
        self.pose(theta).map(|p| p.position_m)
    }

    /// `forward`, with what it computed on the way kept for `motion_at`.
    pub fn pose(&self, theta: &Vector3<f64>) -> Result<Pose, KinematicsError> {
        if !finite3(theta) {
            return Err(KinematicsError::NonFinite);
        }
        let trig = ArmTrig::of(theta);
        Ok(Pose {
            theta_rad: *theta,
            trig,
            position_m: self.forward_trig(&trig)?,
        })
    }

    fn forward_trig(&self, trig: &ArmTrig) -> Result<Vector3<f64>, KinematicsError> {
        let g = &self.geometry;
        let l = g.forearm_m;
        // Sphere centres: elbows moved inward by the platform radius, so the
        // spheres meet at the platform centre instead of at the joints.
        let centre = |i: usize| {
            let (st, ct) = (trig.sin[i], trig.cos[i]);
            let radial = g.base_radius_m - g.platform_radius_m + g.upper_arm_m * ct;
            let (cu, su) = ARM_DIR[i];
            Vector3::new(radial * cu, radial * su, -g.upper_arm_m * st)
        };
        let (c1, c2, c3) = (centre(0), centre(1), centre(2));
        let e12 = c2 - c1;
        let d = e12.norm();
        let w = c3 - c1;
        // Coincident or collinear centres leave a circle of solutions.
        let scale = d.max(w.norm());
        if !(d > 1e-12 * l) {
            return Err(KinematicsError::Singular {
                kind: Singularity::Direct,
                inverse_condition: 0.0,
            });
        }
        let ex = e12 * (1.0 / d);
        let i = ex.dot(&w);
        let ey_raw = w - ex * i;
        let j = ey_raw.norm();
        if !(j > 1e-12 * scale) {
            return Err(KinematicsError::Singular {
                kind: Singularity::Direct,
                inverse_condition: 0.0,
            });
        }
        let inv_j = 1.0 / j;
        let ey = ey_raw * inv_j;
        let ez = ex.cross(&ey);
        // Equal radii: the radical planes give x = d/2 and y from the third sphere.
        let x = 0.5 * d;
        let y = (i * i + j * j - 2.0 * i * x) * (0.5 * inv_j);
        let z2 = l * l - x * x - y * y;
        if !(z2 >= 0.0) {
            return Err(KinematicsError::NoAssembly);
        }
        let z = z2.sqrt();
        let down = if ez.z > 0.0 { -z } else { z };
        checked(c1 + ex * x + ey * y + ez * down)
    }

    fn arm_vectors(&self, trig: &ArmTrig, p: &Vector3<f64>) -> ArmVectors {
        let g = &self.geometry;
        let big_l = g.upper_arm_m;
        let mut out = ArmVectors {
            s: [Vector3::zeros(); 3],
            b: [Vector3::zeros(); 3],
            db: [Vector3::zeros(); 3],
        };
        for i in 0..3 {
            let u = unit_dir(i);
            let (st, ct) = (trig.sin[i], trig.cos[i]);
            let elbow = u * (g.base_radius_m + big_l * ct) - Vector3::z() * (big_l * st);
            out.s[i] = p + u * g.platform_radius_m - elbow;
            out.b[i] = -(u * (big_l * st)) - Vector3::z() * (big_l * ct);
            out.db[i] = -(u * (big_l * ct)) + Vector3::z() * (big_l * st);
        }
        out
    }

    /// Both distances to singularity, (direct: 1/cond of unit-row J_x, inverse:
    /// min_i cos angle(s_i, b_i)).
    fn conditions(&self, v: &ArmVectors) -> (f64, f64) {
        let mut rows = Matrix3::zeros();
        let mut inverse = f64::INFINITY;
        let big_l = self.geometry.upper_arm_m;
        for i in 0..3 {
            let n = v.s[i].norm();
            if !(n > 0.0 && n.is_finite()) {
                return (0.0, 0.0);
            }
            let unit = v.s[i] / n;
            rows.set_row(i, &unit.transpose());
            inverse = inverse.min((unit.dot(&v.b[i]) / big_l).abs());
        }
        let direct = inverse_condition_of(&rows);
        (direct, inverse.min(1.0))
    }

    /// The arm vectors at a pose, after the finiteness test.
    fn checked_arms(
        &self,
        theta: &Vector3<f64>,
        p: &Vector3<f64>,
    ) -> Result<ArmVectors, KinematicsError> {
        if !finite3(theta) || !finite3(p) {
            return Err(KinematicsError::NonFinite);
        }
        Ok(self.arm_vectors(&ArmTrig::of(theta), p))
    }

    /// J_x^-1 and the diagonal of J_theta at a pose, after the singularity test.
    // The arm vectors are borrowed, never moved through a `Result`: that copy
    // was a tenth of the plant's time.
    fn parts(&self, v: &ArmVectors) -> Result<(Matrix3<f64>, Vector3<f64>), KinematicsError> {
        // One pass for the singularity test and J_x^-1 (four of these run
        // per plant substep): the inverse is the adjugate (cross products of the
        // rows) over the determinant, and the determinant decides the direct
        // test: unit rows have sigma_max in [1, sqrt(3)] and
        // sigma_1 sigma_2 sigma_3 = |det|, so |det| / 3^(3/2) <= 1/cond; only
        // when that bound cannot clear the threshold is 1/cond computed.
        const SQRT27: f64 = 5.196_152_422_706_632;
        let big_l = self.geometry.upper_arm_m;
        let mut norm_product = 1.0;
        let mut jtheta = Vector3::zeros();
        let mut inverse = 1.0f64;
        for i in 0..3 {
            let n = v.s[i].norm();
            if !(n > 0.0 && n.is_finite()) {
                return Err(KinematicsError::Singular {
                    kind: Singularity::Direct,
                    inverse_condition: 0.0,
                });
            }
            norm_product *= n;
            jtheta[i] = v.s[i].dot(&v.b[i]);
            let c = (jtheta[i] / (n * big_l)).abs();
            if c.is_nan() {
                return Err(KinematicsError::NonFinite);
            }
            inverse = inverse.min(c);
        }
        let adjugate = Matrix3::from_columns(&[
            v.s[1].cross(&v.s[2]),
            v.s[2].cross(&v.s[0]),
            v.s[0].cross(&v.s[1]),
        ]);
        let det = v.s[0].dot(&adjugate.column(0));
        let direct = if (det / norm_product).abs() / SQRT27 >= SINGULAR_INVERSE_CONDITION {
            1.0
        } else {
            self.conditions(v).0
        };
        if direct < SINGULAR_INVERSE_CONDITION || !(inverse >= SINGULAR_INVERSE_CONDITION) {
            let (kind, inverse_condition) = if direct <= inverse {
                (Singularity::Direct, direct)
            } else {
                (Singularity::Inverse, inverse)
            };
            return Err(KinematicsError::Singular {
                kind,
                inverse_condition,
            });
        }
        let jx_inv = adjugate * (1.0 / det);
        if !finite_matrix(&jx_inv) {
            return Err(KinematicsError::Singular {
                kind: Singularity::Direct,
                inverse_condition: direct,
            });
        }
        Ok((jx_inv, jtheta))
    }

    /// J with pdot = J thetadot, at a consistent pair (theta, p).
    /// Errors with `Singular` when 1/cond(J_x) or 1/cond(J_theta) is below 1e-9.
    pub fn jacobian(
        &self,
        theta: &Vector3<f64>,
        p: &Vector3<f64>,
    ) -> Result<Matrix3<f64>, KinematicsError> {
        self.jacobian_of(&self.checked_arms(theta, p)?)
    }

    /// `jacobian` at a pose already computed: the same values, bit for bit,
    /// without the pose's sines and cosines again.
    pub fn jacobian_at(&self, pose: &Pose) -> Result<Matrix3<f64>, KinematicsError> {
        self.jacobian_of(&self.arm_vectors(&pose.trig, &pose.position_m))
    }

    fn jacobian_of(&self, v: &ArmVectors) -> Result<Matrix3<f64>, KinematicsError> {
        let (jx_inv, jtheta) = self.parts(v)?;
        let j = jx_inv * Matrix3::from_diagonal(&jtheta);
        if !finite_matrix(&j) {
            return Err(KinematicsError::NonFinite);
        }
        Ok(j)
    }

    /// h with pddot = J thetaddot + h(theta, thetadot), at a consistent (theta, p);
    /// pdot = J thetadot.
    pub fn bias_acceleration(
        &self,
        theta: &Vector3<f64>,
        dtheta: &Vector3<f64>,
        p: &Vector3<f64>,
    ) -> Result<Vector3<f64>, KinematicsError> {
        self.jacobian_and_bias(theta, dtheta, p).map(|(_, h)| h)
    }

    /// `(J, h)` together, sharing the work; what a dynamics model needs per
    /// evaluation. Same contract and errors as `jacobian` and `bias_acceleration`.
    pub fn jacobian_and_bias(
        &self,
        theta: &Vector3<f64>,
        dtheta: &Vector3<f64>,
        p: &Vector3<f64>,
    ) -> Result<(Matrix3<f64>, Vector3<f64>), KinematicsError> {
        if !finite3(dtheta) {
            return Err(KinematicsError::NonFinite);
        }
        let v = self.checked_arms(theta, p)?;
        self.jacobian_and_bias_of(&v, dtheta)
    }

    fn jacobian_and_bias_of(
        &self,
        v: &ArmVectors,
        dtheta: &Vector3<f64>,
    ) -> Result<(Matrix3<f64>, Vector3<f64>), KinematicsError> {
        let (jx_inv, jtheta) = self.parts(v)?;
        let j = jx_inv * Matrix3::from_diagonal(&jtheta);
        let pdot = j * dtheta;
        let mut k = Vector3::zeros();
        for i in 0..3 {
            let sdot = pdot - v.b[i] * dtheta[i];
            k[i] = v.s[i].dot(&v.db[i]) * dtheta[i] * dtheta[i] - sdot.norm_squared();
        }
        let h = jx_inv * k;
        if !(finite_matrix(&j) && finite3(&h)) {
            return Err(KinematicsError::NonFinite);
        }
        Ok((j, h))
    }

    /// Position, `J` and `h` at `(theta, thetadot)` in one pass, from one
    /// `sin_cos` per arm: what a dynamics model needs per evaluation (the
    /// plant runs four per RK4 substep). Same values and errors as `forward`
    /// followed by `jacobian_and_bias`, except that a non-finite `thetadot` is
    /// reported before any kinematic error.
    pub fn motion(
        &self,
        theta: &Vector3<f64>,
        dtheta: &Vector3<f64>,
    ) -> Result<Motion, KinematicsError> {
        if !finite3(theta) || !finite3(dtheta) {
            return Err(KinematicsError::NonFinite);
        }
        self.motion_at(&self.pose(theta)?, dtheta)
    }

    /// `motion` at a pose already computed: the same values, bit for bit,
    /// without the pose's sines, cosines and forward kinematics.
    pub fn motion_at(&self, pose: &Pose, dtheta: &Vector3<f64>) -> Result<Motion, KinematicsError> {
        if !finite3(dtheta) {
            return Err(KinematicsError::NonFinite);
        }
        let arms = self.arm_vectors(&pose.trig, &pose.position_m);
        let (jacobian, bias_m_s2) = self.jacobian_and_bias_of(&arms, dtheta)?;
        Ok(Motion {
            position_m: pose.position_m,
            jacobian,
            bias_m_s2,
            cos_theta: Vector3::from(pose.trig.cos),
        })
    }

    /// Distance from both singularities: min(1/cond(J_x), 1/cond(J_theta)) in [0, 1].
    ///
    /// `1/cond(J_x)` is sigma_min / sigma_max of J_x with its rows scaled to unit
    /// length (for a consistent pose all rows have length l, so this is plain
    /// 1/cond(J_x)): 0 when the forearms are coplanar. `1/cond(J_theta)` is
    /// min_i |s_i . b_i| / (|s_i| |b_i|), the cosine between forearm and elbow
    /// velocity of the worst arm: 1/cond of the diagonal measured against the
    /// ideal diag(1, 1, 1), 0 when an arm and its forearm are in line. Both are
    /// 1 at best. Non-finite input or a degenerate pose gives 0, never NaN.
    pub fn inverse_condition(&self, theta: &Vector3<f64>, p: &Vector3<f64>) -> f64 {
        if !finite3(theta) || !finite3(p) {
            return 0.0;
        }
        let v = self.arm_vectors(&ArmTrig::of(theta), p);
        let (direct, inverse) = self.conditions(&v);
        let k = direct.min(inverse);
        if k.is_finite() {
            k
        } else {
            0.0
        }
    }
}

/// The robot's joints at a pose, for drawing it: shoulders on the base, elbows,
/// and the platform's joints, per arm [m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skeleton {
    pub shoulders: [Vector3<f64>; 3],
    pub elbows: [Vector3<f64>; 3],
    pub wrists: [Vector3<f64>; 3],
}

impl Delta {
    /// The joints for arm angles `theta` and the platform at `p` (both as
    /// measured: the forearms then join them whatever their lengths say).
    pub fn skeleton(&self, theta: &Vector3<f64>, p: &Vector3<f64>) -> Skeleton {
        let g = &self.geometry;
        let arm = |i: usize| {
            let (cu, su) = ARM_DIR[i];
            let (st, ct) = theta[i].sin_cos();
            let radial = g.base_radius_m + g.upper_arm_m * ct;
            (
                Vector3::new(g.base_radius_m * cu, g.base_radius_m * su, 0.0),
                Vector3::new(radial * cu, radial * su, -g.upper_arm_m * st),
                p + Vector3::new(g.platform_radius_m * cu, g.platform_radius_m * su, 0.0),
            )
        };
        let a = [arm(0), arm(1), arm(2)];
        Skeleton {
            shoulders: a.map(|x| x.0),
            elbows: a.map(|x| x.1),
            wrists: a.map(|x| x.2),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> Geometry {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cell.toml"))
                .unwrap();
        crate::CellConfig::parse(&text, std::path::Path::new("cell.toml"))
            .unwrap()
            .geometry
    }

    fn delta() -> Delta {
        Delta::new(&geometry())
    }

    /// Points of a cubic grid with `n` points per side, half-width `half` about `c`.
    fn grid(c: Vector3<f64>, half: f64, n: usize) -> impl Iterator<Item = Vector3<f64>> {
        let f = move |k: usize| -half + 2.0 * half * k as f64 / (n - 1) as f64;
        (0..n * n * n).map(move |m| c + Vector3::new(f(m % n), f(m / n % n), f(m / (n * n))))
    }

    const CUBE_CENTRE: Vector3<f64> = Vector3::new(0.0, 0.0, -0.055);

    #[test]
    fn forward_inverts_inverse_over_the_cube_and_beyond() {
        let d = delta();
        let mut worst: f64 = 0.0;
        for p in grid(CUBE_CENTRE, 0.010, 21) {
            let theta = d
                .inverse(&p)
                .unwrap_or_else(|e| panic!("{p:?} in the cube: {e}"));
            let back = d.forward(&theta).unwrap();
            worst = worst.max((back - p).norm());
        }
        assert!(worst < 1e-12, "cube: |FK(IK(p)) - p| up to {worst:e} m");
        // A 40 mm cube around the same centre: wherever IK succeeds, FK must agree.
        let (mut reached, mut total) = (0, 0);
        for p in grid(CUBE_CENTRE, 0.020, 21) {
            total += 1;
            if let Ok(theta) = d.inverse(&p) {
                reached += 1;
                let back = d.forward(&theta).unwrap();
                worst = worst.max((back - p).norm());
            }
        }
        assert!(worst < 1e-12, "|FK(IK(p)) - p| up to {worst:e} m");
        println!(
            "FK(IK(p)): worst {worst:.2e} m; 40 mm cube: {reached} of {total} points reachable"
        );
        assert!(reached > total / 2);
    }

    #[test]
    fn inverse_is_elbow_out_at_home() {
        let d = delta();
        let home = Vector3::from(geometry().home_m);
        let theta = d.inverse(&home).unwrap();
        // Symmetric pose: equal angles, arms below the horizontal, elbows outside
        // the base circle.
        assert!(
            (theta[0] - theta[1]).abs() < 1e-14 && (theta[0] - theta[2]).abs() < 1e-14,
            "{theta:?}"
        );
        assert!(theta[0] > 0.0 && theta[0].cos() > 0.0, "{theta:?}");
        assert!((d.forward(&theta).unwrap() - home).norm() < 1e-15);
    }

    #[test]
    fn jacobian_matches_finite_differences_of_forward() {
        let d = delta();
        let step = 1e-6;
        let mut worst: f64 = 0.0;
        for p in grid(CUBE_CENTRE, 0.010, 5) {
            let theta = d.inverse(&p).unwrap();
            let j = d.jacobian(&theta, &p).unwrap();
            for k in 0..3 {
                let mut e = Vector3::zeros();
                e[k] = step;
                let fd = (d.forward(&(theta + e)).unwrap() - d.forward(&(theta - e)).unwrap())
                    / (2.0 * step);
                worst = worst.max((fd - j.column(k)).norm() / j.norm());
            }
        }
        assert!(worst < 1e-8, "relative J error {worst:e}");
        // Plate descends when an arm goes down.
        let home = Vector3::from(geometry().home_m);
        let j = d.jacobian(&d.inverse(&home).unwrap(), &home).unwrap();
        assert!(j.row(2).iter().all(|&v| v < 0.0), "{j}");
    }

    #[test]
    fn jacobian_at_a_pose_is_the_jacobian_to_the_bit() {
        let d = delta();
        let home = d.inverse(&CUBE_CENTRE).unwrap();
        for theta in grid(home, 0.3, 7) {
            let (Ok(pose), Ok(p)) = (d.pose(&theta), d.forward(&theta)) else {
                continue;
            };
            let (a, b) = (d.jacobian_at(&pose), d.jacobian(&theta, &p));
            match (a, b) {
                (Ok(a), Ok(b)) => assert!(
                    a.iter()
                        .zip(b.iter())
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{theta:?}"
                ),
                (a, b) => assert_eq!(a.err(), b.err(), "{theta:?}"),
            }
        }
    }

    #[test]
    fn bias_matches_finite_differences_of_forward() {
        let d = delta();
        let dt = 1e-4;
        let mut worst: f64 = 0.0;
        let rates = [
            Vector3::new(1.0, -0.5, 2.0),
            Vector3::new(-3.0, 0.7, 0.2),
            Vector3::new(0.0, 0.0, 1.5),
        ];
        for p in grid(CUBE_CENTRE, 0.010, 5) {
            let theta = d.inverse(&p).unwrap();
            for w in &rates {
                // theta(t) = theta + w t has thetaddot = 0, so pddot = h.
                let h = d.bias_acceleration(&theta, w, &p).unwrap();
                let at = |t: f64| d.forward(&(theta + w * t)).unwrap();
                let fd = (at(dt) - 2.0 * at(0.0) + at(-dt)) / (dt * dt);
                worst = worst.max((fd - h).norm() / h.norm());
            }
            // With an acceleration too: pddot = J thetaddot + h.
            let (w, a) = (rates[0], Vector3::new(50.0, -20.0, 10.0));
            let (j, h) = d.jacobian_and_bias(&theta, &w, &p).unwrap();
            let at = |t: f64| d.forward(&(theta + w * t + a * (0.5 * t * t))).unwrap();
            let fd = (at(dt) - 2.0 * at(0.0) + at(-dt)) / (dt * dt);
            let model = j * a + h;
            worst = worst.max((fd - model).norm() / model.norm());
        }
        assert!(worst < 1e-5, "relative h error {worst:e}");
    }

    #[test]
    fn inverse_condition_is_comfortable_over_the_cube() {
        let d = delta();
        let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
        let (mut lo_x, mut lo_t) = (f64::INFINITY, f64::INFINITY);
        let (mut cond_lo, mut cond_hi) = (f64::INFINITY, 0.0f64);
        for p in grid(CUBE_CENTRE, 0.010, 21) {
            let theta = d.inverse(&p).unwrap();
            let k = d.inverse_condition(&theta, &p);
            lo = lo.min(k);
            hi = hi.max(k);
            let (kx, kt) = d.conditions(&d.arm_vectors(&ArmTrig::of(&theta), &p));
            lo_x = lo_x.min(kx);
            lo_t = lo_t.min(kt);
            let sv = d.jacobian(&theta, &p).unwrap().singular_values();
            let cond = sv.max() / sv.min();
            cond_lo = cond_lo.min(cond);
            cond_hi = cond_hi.max(cond);
        }
        println!(
            "inverse_condition over the 20 mm cube: {lo:.4} .. {hi:.4} \
             (min 1/cond(J_x) {lo_x:.4}, min 1/cond(J_theta) {lo_t:.4}); cond(J) {cond_lo:.3} .. {cond_hi:.3}"
        );
        assert!(lo > 0.05, "inverse_condition down to {lo}");
    }

    #[test]
    fn closed_form_condition_matches_the_svd() {
        // Pseudo-random matrices from well conditioned down to nearly
        // singular (the last column pulled onto the first two).
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut closed_form = 0;
        for k in 0..3000 {
            let mut m = Matrix3::from_fn(|_, _| next());
            let squash = 10f64.powi(-(k % 12));
            let mixed = m.column(0) * next() + m.column(1) * next();
            let last = mixed + (m.column(2) - mixed) * squash;
            m.set_column(2, &last);
            let sv = m.singular_values();
            let want = sv.min() / sv.max();
            let got = inverse_condition_of(&m);
            assert!(
                (got - want).abs() <= 1e-9 * want.max(1e-6),
                "matrix {m}: closed form {got}, SVD {want}"
            );
            closed_form += usize::from(want >= CLOSED_FORM_MIN);
        }
        assert!(closed_form > 500, "only {closed_form} took the closed form");
        // The delta's symmetric pose (three rows 120 degrees apart): a double
        // eigenvalue, left to the SVD.
        let d = delta();
        let p = CUBE_CENTRE;
        let theta = d.inverse(&p).unwrap();
        let arms = d.arm_vectors(&ArmTrig::of(&theta), &p);
        let rows = Matrix3::from_rows(&[
            arms.s[0].normalize().transpose(),
            arms.s[1].normalize().transpose(),
            arms.s[2].normalize().transpose(),
        ]);
        let sv = rows.singular_values();
        assert_eq!(
            inverse_condition_of(&rows),
            (sv.min() / sv.max()).clamp(0.0, 1.0)
        );
        // Overflowing entries: the SVD's answer, not a made-up 1.
        let huge = Matrix3::new(1e200, 1e200, 1e200, 1e200, 1e200, 1e200, 1.0, 2.0, 3.0);
        assert!(inverse_condition_of(&huge) < 1e-3);
        assert_eq!(inverse_condition_of(&Matrix3::identity()), 1.0);
        assert_eq!(inverse_condition_of(&Matrix3::zeros()), 0.0);
        let nan = Matrix3::from_element(f64::NAN);
        assert_eq!(inverse_condition_of(&nan), 0.0);
    }

    #[test]
    fn motion_agrees_with_forward_and_jacobian_and_bias() {
        let d = delta();
        let dtheta = Vector3::new(0.7, -1.3, 2.1);
        for p in grid(CUBE_CENTRE, 0.010, 5) {
            let theta = d.inverse(&p).unwrap();
            let x = d.forward(&theta).unwrap();
            let (j, h) = d.jacobian_and_bias(&theta, &dtheta, &x).unwrap();
            let m = d.motion(&theta, &dtheta).unwrap();
            assert_eq!(m.position_m, x);
            assert_eq!(m.jacobian, j);
            assert_eq!(m.bias_m_s2, h);
            assert_eq!(m.cos_theta, theta.map(|t| t.sin_cos().1));
            let pose = d.pose(&theta).unwrap();
            assert!(pose.is_at(&theta) && !pose.is_at(&(theta * (1.0 + 1e-15))));
            assert_eq!(*pose.position_m(), x);
            assert_eq!(d.motion_at(&pose, &dtheta).unwrap(), m);
        }
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(
            d.motion(&nan, &dtheta).unwrap_err(),
            KinematicsError::NonFinite
        );
        assert_eq!(
            d.motion(&Vector3::zeros(), &nan).unwrap_err(),
            KinematicsError::NonFinite
        );
    }

    #[test]
    fn unreachable_point_names_an_arm() {
        let d = delta();
        assert!(matches!(
            d.inverse(&Vector3::new(0.0, 0.0, -0.2)),
            Err(KinematicsError::Unreachable { arm: 0, .. })
        ));
        // Far out opposite arm k, arm k is the only one that cannot follow.
        for k in 0..3 {
            let away = -unit_dir(k);
            assert!(d
                .inverse(&(away * 0.04 + Vector3::new(0.0, 0.0, -0.05)))
                .is_ok());
            match d.inverse(&(away * 0.05 + Vector3::new(0.0, 0.0, -0.05))) {
                Err(KinematicsError::Unreachable { arm, .. }) => assert_eq!(arm, k),
                other => panic!("arm {k}: {other:?}"),
            }
        }
        // Arm angles whose forearm spheres do not meet: arm 0 folded inward, the
        // others horizontal (circumradius of the sphere centres above l).
        assert_eq!(
            d.forward(&Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
            Err(KinematicsError::NoAssembly)
        );
    }

    #[test]
    fn non_finite_input_is_refused() {
        let d = delta();
        let nan = Vector3::new(0.0, f64::NAN, -0.05);
        let inf = Vector3::new(f64::INFINITY, 0.0, 0.0);
        assert_eq!(d.inverse(&nan), Err(KinematicsError::NonFinite));
        assert_eq!(d.forward(&inf), Err(KinematicsError::NonFinite));
        let home = Vector3::from(geometry().home_m);
        let theta = d.inverse(&home).unwrap();
        assert_eq!(d.jacobian(&nan, &home), Err(KinematicsError::NonFinite));
        assert_eq!(d.jacobian(&theta, &inf), Err(KinematicsError::NonFinite));
        assert_eq!(
            d.bias_acceleration(&theta, &nan, &home),
            Err(KinematicsError::NonFinite)
        );
        assert_eq!(d.inverse_condition(&nan, &home), 0.0);
        // Finite but overflowing: an error, never NaN.
        let huge = Vector3::new(1e300, -1e300, 1e300);
        assert!(d.inverse(&huge).is_err());
        assert!(d.jacobian(&theta, &huge).is_err());
        assert!(d.bias_acceleration(&theta, &huge, &home).is_err());
        assert_eq!(d.inverse_condition(&theta, &huge), 0.0);
        assert!(d
            .forward(&huge)
            .map(|p| p.iter().all(|x| x.is_finite()))
            .unwrap_or(true));
    }

    fn expect_singular(d: &Delta, theta: &Vector3<f64>, p: &Vector3<f64>, want: Singularity) {
        match d.jacobian(theta, p) {
            Err(KinematicsError::Singular {
                kind,
                inverse_condition,
            }) => {
                assert_eq!(kind, want);
                assert!(
                    inverse_condition < SINGULAR_INVERSE_CONDITION,
                    "{inverse_condition:e}"
                );
            }
            other => panic!("{other:?}"),
        }
        assert!(d.inverse_condition(theta, p) < SINGULAR_INVERSE_CONDITION);
        let e = d.bias_acceleration(theta, &Vector3::new(1.0, 1.0, 1.0), p);
        assert!(
            matches!(e, Err(KinematicsError::Singular { kind, .. }) if kind == want),
            "{e:?}"
        );
    }

    #[test]
    fn inverse_singularity_is_reported() {
        let d = delta();
        let g = geometry();
        let (offset, reach) = (
            g.base_radius_m - g.platform_radius_m,
            g.upper_arm_m + g.forearm_m,
        );
        // Bottom of the workspace: all three arms stretched in line with their
        // forearms at once. The raw diagonal of J_theta has max/min = 1 here;
        // the normalised measure sees the singularity.
        let depth = (reach * reach - offset * offset).sqrt();
        let bottom = Vector3::new(0.0, 0.0, -depth);
        let t = depth.atan2(-offset);
        expect_singular(&d, &Vector3::new(t, t, t), &bottom, Singularity::Inverse);
        let theta = d
            .inverse(&bottom)
            .expect("the bottom is on the boundary, still reachable");
        assert!((theta - Vector3::new(t, t, t)).norm() < 1e-5, "{theta:?}");
        let below = bottom - Vector3::new(0.0, 0.0, 1e-7);
        assert!(
            matches!(
                d.inverse(&below),
                Err(KinematicsError::Unreachable { arm: 0, .. })
            ),
            "{:?}",
            d.inverse(&below)
        );
        // One arm alone stretched (arm 0 at 2.0 rad), the others well inside.
        let t0: f64 = 2.0;
        let arm = Vector3::new(t0.cos(), 0.0, -t0.sin());
        let p = Vector3::new(offset, 0.0, 0.0) + arm * reach;
        let mut theta = d.inverse(&p).unwrap();
        assert!((theta[0] - t0).abs() < 1e-5, "{theta:?}");
        theta[0] = t0;
        expect_singular(&d, &theta, &p, Singularity::Inverse);
        assert!(matches!(
            d.inverse(&(p + arm * 1e-7)),
            Err(KinematicsError::Unreachable { arm: 0, .. })
        ));
    }

    /// Circumcentre and circumradius of the triangle of sphere centres.
    fn circumcircle(d: &Delta, theta: &Vector3<f64>) -> (Vector3<f64>, f64) {
        let g = &d.geometry;
        let c = |i: usize| {
            let radial = g.base_radius_m - g.platform_radius_m + g.upper_arm_m * theta[i].cos();
            unit_dir(i) * radial - Vector3::z() * (g.upper_arm_m * theta[i].sin())
        };
        let (a, b, cc) = (c(0), c(1), c(2));
        let (u, v) = (b - a, cc - a);
        let n = u.cross(&v);
        let centre =
            a + (v * u.norm_squared() - u * v.norm_squared()).cross(&n) / (2.0 * n.norm_squared());
        (centre, (centre - a).norm())
    }

    #[test]
    fn direct_singularity_is_reported() {
        // Arm 0 folded inward, arms 1 and 2 out: an obtuse triangle of sphere
        // centres. Where its circumradius equals l the two assembly branches
        // meet at the circumcentre, in the plane of the centres: the forearms
        // are coplanar.
        let d = delta();
        let l = d.geometry.forearm_m;
        let family = |t: f64| Vector3::new(std::f64::consts::PI, t, t);
        let radius = |t: f64| circumcircle(&d, &family(t)).1 - l;
        let (mut lo, mut hi) = (0.0, 0.1);
        assert!(
            radius(lo) > 0.0 && radius(hi) < 0.0,
            "{} {}",
            radius(lo),
            radius(hi)
        );
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if radius(mid).signum() == radius(lo).signum() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let theta = family(lo);
        let (p, _) = circumcircle(&d, &theta);
        expect_singular(&d, &theta, &p, Singularity::Direct);
        // On one side the two branches separate and the lower one is regular; on
        // the other the spheres miss each other.
        let inside = family(lo + 0.01);
        let q = d.forward(&inside).unwrap();
        assert!(d.inverse_condition(&inside, &q) > 1e-3);
        assert_eq!(
            d.forward(&family(lo - 0.01)),
            Err(KinematicsError::NoAssembly)
        );
    }

    #[test]
    fn the_skeleton_of_an_inverse_pose_has_forearms_of_their_length() {
        let d = Delta::new(&geometry());
        let p = Vector3::new(0.01, -0.005, -0.06);
        let sk = d.skeleton(&d.inverse(&p).unwrap(), &p);
        for i in 0..3 {
            let l = (sk.wrists[i] - sk.elbows[i]).norm();
            assert!((l - d.geometry.forearm_m).abs() < 1e-12, "arm {i}: {l}");
            let u = (sk.elbows[i] - sk.shoulders[i]).norm();
            assert!((u - d.geometry.upper_arm_m).abs() < 1e-12, "arm {i}: {u}");
        }
    }
}
