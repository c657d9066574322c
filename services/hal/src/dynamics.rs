//! Rigid-body dynamics of the delta: Codourey's lumped model, RK4, no heap.
//!
//! Decisions:
//! - Lumped masses (Codourey): each upper arm is a rod (CoM at L/2) plus the
//!   elbow and a share rho of its forearm pair at the elbow; the rest of the
//!   forearms rides on the plate. Output side:
//!   `Ib = Jm N^2 + m_b L^2/3 + (m_e + rho m_f) L^2`,
//!   `mP = m_plate + m_payload + 3 (1 - rho) m_f`,
//!   `(Ib I + mP J^T J) thetaddot = tau + G_arms - J^T mP (h + g e_z) - friction`.
//!   This is exactly the Euler-Lagrange equation of the lumped Lagrangian
//!   (J is the Jacobian of a map, so the velocity-product terms collapse to
//!   `mP J^T h`), which is why energy is conserved without friction and the test
//!   can hold the integrator to it. The rigid-body terms are the cell's one
//!   model, `cell_shared::model::Lumped` (with the plant's factors); this file
//!   adds friction, cogging and compliance, and integrates.
//! - Friction at the output: Coulomb `N Fc`, viscous `N^2 b` (motor-side
//!   values reflected through the gearhead).
//! - Coulomb friction sticks exactly (no creep, no stiff band): a joint whose
//!   velocity is exactly zero is a candidate to stick; it stays stuck while the
//!   torque needed to keep it still (with the coupling through mP J^T J, solved
//!   with the other joints free) is within the Coulomb level, else it breaks
//!   away in the direction of that torque, worst violator first. The mode
//!   (stuck set, friction directions) is fixed over a substep, so every RK4
//!   stage sees smooth dynamics; a sliding joint whose velocity crosses zero
//!   inside a substep is set to exactly zero at its end and the next substep
//!   decides stick or reverse. The cost is at most one substep (25 us at the
//!   shipped rates) of mistimed friction per reversal. A smooth tanh law was
//!   rejected: with 4.2 mNm of output-side friction against ~1e-5 kg m^2 a band
//!   narrow enough not to creep makes the ODE stiffer than RK4 at 25 us can
//!   take. Static and sliding levels are equal (the config has one number).
//! - The motor torque inside a tick is the drive's analytic current, evaluated
//!   at each RK4 stage time, so the current lag is not sampled away.
//! - Parameters are the plant's truth: the configured masses, rotor inertia and
//!   torque constant times `imperfections.plant_*_factor` (the controller keeps
//!   the configured, nominal values).
//! - Cogging is a torque `Tc sin(p q)` on the motor shaft (q the motor angle),
//!   `N Tc sin(p N theta)` at the output; it is evaluated at every RK4 stage
//!   and enters the stick/slip decision like any other torque.
//! - A compliant joint (`imperfections.joint_stiffness_n_m_rad` > 0) splits each
//!   joint in two bodies: the gear output (rotor through the gearhead, with the
//!   motor's friction and cogging) and the arm (rod, elbow and forearm share,
//!   coupled through the plate). Between them a spring with damping and a dead
//!   band: `tau = k (d -+ b/2) + c d'` outside the band, 0 inside, where
//!   `d = theta_motor - theta_arm`. Damping acts only in contact (free flanks
//!   touch nothing). Friction sticks the gear output alone (its mass matrix is
//!   diagonal), with the same substep mode rule as the rigid model. A rigid
//!   joint keeps the rigid model's code path, so the ideal plant is computed
//!   exactly as before.

use crate::drive::CurrentSegment;
use cell_shared::kinematics::{Delta, KinematicsError, Pose};
use cell_shared::model::Lumped;
use cell_shared::CellConfig;
use nalgebra::{Matrix3, Vector3};

/// Lumped parameters, output side, SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// N, q = N theta.
    pub gear_ratio: f64,
    /// Kt N: output torque per ampere [N m/A].
    pub torque_per_current_nm_a: f64,
    /// N Fc [N m].
    pub coulomb_nm: f64,
    /// N^2 b [N m s/rad].
    pub viscous_nm_s_rad: f64,
    pub theta_min_rad: f64,
    pub theta_max_rad: f64,
    /// N Tc: cogging amplitude at the output [N m]; 0 = none.
    pub cogging_nm: f64,
    /// p N: cogging periods per output radian [1/rad].
    pub cogging_per_rad: f64,
    /// The gear-to-arm joint when it is compliant; `None` = rigid.
    pub joint: Option<Joint>,
    /// Inertias, plate mass and arm moment (with the plant's mismatch
    /// factors), and the mass matrix.
    pub lumped: Lumped,
}

impl Params {
    pub fn from_config(cfg: &CellConfig) -> Self {
        let (g, mo, im) = (&cfg.geometry, &cfg.motor, &cfg.imperfections);
        let lumped = Lumped::new(cfg, im.plant_mass_factor, im.plant_rotor_inertia_factor);
        let n = mo.gear_ratio;
        Self {
            gear_ratio: n,
            torque_per_current_nm_a: mo.torque_constant_nm_a * im.plant_torque_constant_factor * n,
            coulomb_nm: mo.coulomb_friction_nm * n,
            viscous_nm_s_rad: mo.viscous_friction_nm_s_rad * n * n,
            theta_min_rad: g.theta_min_rad,
            theta_max_rad: g.theta_max_rad,
            lumped,
            cogging_nm: im.cogging_torque_n_m * n,
            cogging_per_rad: im.cogging_periods_per_rev as f64 * n,
            joint: (im.joint_stiffness_n_m_rad > 0.0).then_some(Joint {
                stiffness_n_m_rad: im.joint_stiffness_n_m_rad,
                damping_n_m_s_rad: im.joint_damping_n_m_s_rad,
                half_backlash_rad: im.backlash_rad / 2.0,
            }),
        }
    }
}

/// The compliant joint between gear output and arm, output side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Joint {
    pub stiffness_n_m_rad: f64,
    pub damping_n_m_s_rad: f64,
    /// Half the dead band: the flanks are at d = +-b/2 [rad].
    pub half_backlash_rad: f64,
}

impl Joint {
    /// Spring wind-up beyond the flank, `d` = theta_motor - theta_arm; 0 in
    /// the band [rad].
    pub fn wind_rad(&self, d_rad: f64) -> f64 {
        let b = self.half_backlash_rad;
        if d_rad > b {
            d_rad - b
        } else if d_rad < -b {
            d_rad + b
        } else {
            0.0
        }
    }

    /// Torque the gear output puts on the arm (the arm puts its negative on
    /// the gear) [N m].
    pub fn torque_nm(&self, d_rad: f64, dd_rad_s: f64) -> f64 {
        let wind = self.wind_rad(d_rad);
        if wind == 0.0 {
            0.0
        } else {
            self.stiffness_n_m_rad * wind + self.damping_n_m_s_rad * dd_rad_s
        }
    }

    /// `d` at which the joint, at rest, carries `torque_nm` to the arm [rad].
    pub fn deflection_rad(&self, torque_nm: f64) -> f64 {
        if torque_nm == 0.0 {
            0.0
        } else {
            torque_nm / self.stiffness_n_m_rad + self.half_backlash_rad * torque_nm.signum()
        }
    }
}

/// The two sides of compliant joints: the gear output (where the motor, its
/// friction and the encoder are) and the arm (what the platform follows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlexState {
    pub motor: State,
    pub arm: State,
}

/// Joint state, output shaft.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub theta_rad: Vector3<f64>,
    pub dtheta_rad_s: Vector3<f64>,
}

impl State {
    pub fn at_rest(theta_rad: Vector3<f64>) -> Self {
        Self {
            theta_rad,
            dtheta_rad_s: Vector3::zeros(),
        }
    }
}

/// Why a step stopped early.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepError {
    /// The joint left [theta_min_rad, theta_max_rad] (or moved further out).
    JointLimit { joint: usize },
    /// The pose became singular or lost its assembly.
    Kinematics(KinematicsError),
    /// A substep moved a joint by more than `MAX_SUBSTEP_RAD`: the integration
    /// has blown up (only near a direct singularity, outside the shipped joint
    /// range).
    Diverged { joint: usize },
}

/// Far beyond any physical motion per substep (0.05 rad in 25 us is
/// 2000 rad/s at the output shaft).
pub const MAX_SUBSTEP_RAD: f64 = 0.05;

impl From<KinematicsError> for StepError {
    fn from(e: KinematicsError) -> Self {
        StepError::Kinematics(e)
    }
}

/// Friction mode over one substep.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Mode {
    stuck: [bool; 3],
    /// Sign of the Coulomb torque of each sliding joint (0: none).
    direction: [f64; 3],
}

const FREE: Mode = Mode {
    stuck: [false; 3],
    direction: [0.0; 3],
};

/// Mass matrix and every generalised force except Coulomb friction at a state.
struct Forces {
    mass: Matrix3<f64>,
    force: Vector3<f64>,
}

/// A substep that took joint `i` from `before` to `after` [rad] left its
/// range, or moved further out of it.
fn beyond_limit(q: &Params, i: usize, before: f64, after: f64) -> Option<StepError> {
    let outside_low = after < q.theta_min_rad && (before >= q.theta_min_rad || after < before);
    let outside_high = after > q.theta_max_rad && (before <= q.theta_max_rad || after > before);
    (outside_low || outside_high).then_some(StepError::JointLimit { joint: i })
}

#[derive(Debug, Clone, PartialEq)]
pub struct Dynamics {
    delta: Delta,
    params: Params,
}

impl Dynamics {
    pub fn new(cfg: &CellConfig) -> Self {
        Self {
            delta: Delta::new(&cfg.geometry),
            params: Params::from_config(cfg),
        }
    }

    pub fn delta(&self) -> &Delta {
        &self.delta
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    fn mass(&self, j: &Matrix3<f64>) -> Matrix3<f64> {
        self.params.lumped.mass_matrix(j)
    }

    /// Mass matrix (Ib I + mP J^T J) at `theta` [kg m^2].
    pub fn mass_matrix(&self, theta: &Vector3<f64>) -> Result<Matrix3<f64>, KinematicsError> {
        let p = self.delta.forward(theta)?;
        Ok(self.mass(&self.delta.jacobian(theta, &p)?))
    }

    /// Joint torques of gravity at rest, output side [N m]; positive pulls the
    /// arm down.
    pub fn gravity_torque_nm(&self, theta: &Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
        let p = self.delta.forward(theta)?;
        let j = self.delta.jacobian(theta, &p)?;
        Ok(self.params.lumped.gravity_nm(&theta.map(f64::cos), &j))
    }

    /// Kinetic plus potential energy, z = 0 at the base plane [J].
    pub fn energy_j(&self, s: &State) -> Result<f64, KinematicsError> {
        let q = &self.params;
        let p = self.delta.forward(&s.theta_rad)?;
        let j = self.delta.jacobian(&s.theta_rad, &p)?;
        let kinetic = 0.5 * s.dtheta_rad_s.dot(&(self.mass(&j) * s.dtheta_rad_s));
        Ok(kinetic + q.lumped.potential_j(&s.theta_rad, &p) + self.cogging_energy_j(&s.theta_rad))
    }

    /// Cogging torque at output angle `theta_rad`, output side [N m].
    pub fn cogging_torque_nm(&self, theta_rad: f64) -> f64 {
        self.params.cogging_nm * (self.params.cogging_per_rad * theta_rad).sin()
    }

    /// `torque_nm` plus cogging at `theta` (untouched when there is none, so
    /// the ideal plant's numbers stay exactly what they were).
    fn with_cogging(&self, theta: &Vector3<f64>, torque_nm: &Vector3<f64>) -> Vector3<f64> {
        if self.params.cogging_nm == 0.0 {
            *torque_nm
        } else {
            torque_nm + theta.map(|t| self.cogging_torque_nm(t))
        }
    }

    /// Potential of the cogging torque, `tau = -dV/dtheta` [J].
    fn cogging_energy_j(&self, theta: &Vector3<f64>) -> f64 {
        let q = &self.params;
        if q.cogging_nm == 0.0 {
            return 0.0;
        }
        theta
            .iter()
            .map(|t| q.cogging_nm / q.cogging_per_rad * (q.cogging_per_rad * t).cos())
            .sum()
    }

    fn forces(&self, s: &State, torque_nm: &Vector3<f64>) -> Result<Forces, KinematicsError> {
        self.forces_at(s, None, torque_nm)
    }

    /// `forces`, from `pose` when it is the pose of `s` (the same values).
    fn forces_at(
        &self,
        s: &State,
        pose: Option<&Pose>,
        torque_nm: &Vector3<f64>,
    ) -> Result<Forces, KinematicsError> {
        let q = &self.params;
        let m = match pose {
            Some(p) if p.is_at(&s.theta_rad) => self.delta.motion_at(p, &s.dtheta_rad_s)?,
            _ => self.delta.motion(&s.theta_rad, &s.dtheta_rad_s)?,
        };
        let j = &m.jacobian;
        let torque_nm = &self.with_cogging(&s.theta_rad, torque_nm);
        let force = torque_nm + q.lumped.gravity_nm(&m.cos_theta, j)
            - q.lumped.velocity_nm(&m)
            - s.dtheta_rad_s * q.viscous_nm_s_rad;
        Ok(Forces {
            mass: self.mass(j),
            force,
        })
    }

    /// The motors' torque at `t_s` into the tick, output side [N m].
    #[inline]
    fn motor_torque_at(&self, currents: &[CurrentSegment; 3], t_s: f64) -> Vector3<f64> {
        Vector3::from(CurrentSegment::torque_currents_at(currents, t_s))
            * self.params.torque_per_current_nm_a
    }

    /// Accelerations under `mode`: stuck joints held at zero acceleration,
    /// sliding ones with Coulomb torque against `direction`.
    fn solve(&self, f: &Forces, mode: &Mode) -> Result<Vector3<f64>, KinematicsError> {
        let mut m = f.mass;
        let mut rhs = f.force;
        for i in 0..3 {
            if mode.stuck[i] {
                m.set_row(i, &Vector3::ith(i, 1.0).transpose());
                rhs[i] = 0.0;
            } else {
                rhs[i] -= self.params.coulomb_nm * mode.direction[i];
            }
        }
        // M is symmetric positive definite; with rows replaced by unit rows it
        // stays invertible (its free block is a principal minor).
        let inv = m.try_inverse().ok_or(KinematicsError::NonFinite)?;
        Ok(inv * rhs)
    }

    /// Accelerations with no Coulomb friction at all [rad/s^2].
    pub fn acceleration(
        &self,
        s: &State,
        torque_nm: &Vector3<f64>,
    ) -> Result<Vector3<f64>, KinematicsError> {
        self.solve(&self.forces(s, torque_nm)?, &FREE)
    }

    /// Stick or slip for each joint at the start of a substep (see module doc),
    /// from the forces `f` at that state.
    fn mode(&self, s: &State, f: &Forces) -> Result<Mode, KinematicsError> {
        let fc = self.params.coulomb_nm;
        if fc <= 0.0 {
            return Ok(FREE);
        }
        let mut mode = FREE;
        for i in 0..3 {
            let v = s.dtheta_rad_s[i];
            mode.stuck[i] = v == 0.0;
            mode.direction[i] = if v == 0.0 { 0.0 } else { v.signum() };
        }
        for _ in 0..3 {
            if !mode.stuck.iter().any(|&x| x) {
                break;
            }
            let a = self.solve(f, &mode)?;
            let held = f.force - f.mass * a;
            let mut worst: Option<(usize, f64)> = None;
            for i in 0..3 {
                let excess = held[i].abs() - fc;
                if mode.stuck[i] && excess > 0.0 && worst.is_none_or(|(_, e)| excess > e) {
                    worst = Some((i, excess));
                }
            }
            match worst {
                Some((i, _)) => {
                    mode.stuck[i] = false;
                    mode.direction[i] = held[i].signum();
                }
                None => break,
            }
        }
        Ok(mode)
    }

    fn derivative(
        &self,
        s: &State,
        torque_nm: &Vector3<f64>,
        mode: &Mode,
    ) -> Result<(Vector3<f64>, Vector3<f64>), KinematicsError> {
        Ok((
            s.dtheta_rad_s,
            self.solve(&self.forces(s, torque_nm)?, mode)?,
        ))
    }

    /// Advances one tick of `dt_s` in `substeps` RK4 steps, with the motor
    /// currents of the tick. `pose` is the pose of `s` if the caller has it
    /// (the last tick's `Delta::pose`): the first stage then starts from it.
    /// On any error the state is put back to the start of the failing substep
    /// (the last pose known good, within one substep of where the joint
    /// crossed), at rest.
    pub fn advance(
        &self,
        s: &mut State,
        pose: Option<&Pose>,
        currents: &[CurrentSegment; 3],
        dt_s: f64,
        substeps: u32,
    ) -> Result<(), StepError> {
        let q = &self.params;
        let n = substeps.max(1);
        let h = dt_s / n as f64;
        let torque = |t: f64| self.motor_torque_at(currents, t);
        for k in 0..n {
            let t0 = k as f64 * h;
            let start = *s;
            let pose = pose.filter(|_| k == 0);
            let result = self.rk4(s, pose, &torque, t0, h);
            if let Err(e) = result {
                *s = State::at_rest(start.theta_rad);
                return Err(e.into());
            }
            for i in 0..3 {
                let (before, after) = (start.theta_rad[i], s.theta_rad[i]);
                let error = if (after - before).abs() > MAX_SUBSTEP_RAD {
                    Some(StepError::Diverged { joint: i })
                } else {
                    beyond_limit(q, i, before, after)
                };
                if let Some(e) = error {
                    *s = State::at_rest(start.theta_rad);
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    fn rk4(
        &self,
        s: &mut State,
        pose: Option<&Pose>,
        torque: &impl Fn(f64) -> Vector3<f64>,
        t0: f64,
        h: f64,
    ) -> Result<(), KinematicsError> {
        let f1 = self.forces_at(s, pose, &torque(t0))?;
        let mode = self.mode(s, &f1)?;
        let shifted = |dq: Vector3<f64>, dv: Vector3<f64>, by: f64| State {
            theta_rad: s.theta_rad + dq * by,
            dtheta_rad_s: s.dtheta_rad_s + dv * by,
        };
        let (q1, v1) = (s.dtheta_rad_s, self.solve(&f1, &mode)?);
        let mid = torque(t0 + h / 2.0);
        let (q2, v2) = self.derivative(&shifted(q1, v1, h / 2.0), &mid, &mode)?;
        let (q3, v3) = self.derivative(&shifted(q2, v2, h / 2.0), &mid, &mode)?;
        let (q4, v4) = self.derivative(&shifted(q3, v3, h), &torque(t0 + h), &mode)?;
        let mut next = State {
            theta_rad: s.theta_rad + (q1 + (q2 + q3) * 2.0 + q4) * (h / 6.0),
            dtheta_rad_s: s.dtheta_rad_s + (v1 + (v2 + v3) * 2.0 + v4) * (h / 6.0),
        };
        for i in 0..3 {
            if mode.stuck[i] {
                // Exactly still, not merely within rounding of it.
                next.theta_rad[i] = s.theta_rad[i];
                next.dtheta_rad_s[i] = 0.0;
            } else if mode.direction[i] != 0.0 && next.dtheta_rad_s[i] * mode.direction[i] <= 0.0 {
                // Friction stopped it inside the substep; stick or reverse is
                // decided at the next one.
                next.dtheta_rad_s[i] = 0.0;
            }
        }
        if !(next
            .theta_rad
            .iter()
            .chain(next.dtheta_rad_s.iter())
            .all(|x| x.is_finite()))
        {
            return Err(KinematicsError::NonFinite);
        }
        *s = next;
        Ok(())
    }
}

/// Compliant joints: the gear output and the arm integrated as two bodies
/// per joint (see the module doc).
impl Dynamics {
    /// Kinetic plus potential energy of both sides, the spring included [J].
    pub fn flex_energy_j(&self, s: &FlexState) -> Result<f64, KinematicsError> {
        let q = &self.params;
        let joint = self.params.joint.ok_or(KinematicsError::NonFinite)?;
        let p = self.delta.forward(&s.arm.theta_rad)?;
        let j = self.delta.jacobian(&s.arm.theta_rad, &p)?;
        let arm_mass = self.mass_with(q.lumped.link_inertia_kg_m2, &j);
        let kinetic = 0.5 * s.arm.dtheta_rad_s.dot(&(arm_mass * s.arm.dtheta_rad_s))
            + 0.5 * q.lumped.motor_inertia_kg_m2 * s.motor.dtheta_rad_s.norm_squared();
        let spring: f64 = (0..3)
            .map(|i| {
                let w = joint.wind_rad(s.motor.theta_rad[i] - s.arm.theta_rad[i]);
                0.5 * joint.stiffness_n_m_rad * w * w
            })
            .sum();
        Ok(kinetic
            + q.lumped.potential_j(&s.arm.theta_rad, &p)
            + spring
            + self.cogging_energy_j(&s.motor.theta_rad))
    }

    fn mass_with(&self, inertia_kg_m2: f64, j: &Matrix3<f64>) -> Matrix3<f64> {
        self.params.lumped.mass_with(inertia_kg_m2, j)
    }

    /// Torque of each joint on its arm [N m].
    fn joint_torque(joint: &Joint, s: &FlexState) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            joint.torque_nm(
                s.motor.theta_rad[i] - s.arm.theta_rad[i],
                s.motor.dtheta_rad_s[i] - s.arm.dtheta_rad_s[i],
            )
        })
    }

    /// Net torque on each gear output except Coulomb friction [N m].
    fn motor_torque(&self, joint: &Joint, s: &FlexState, torque_nm: &Vector3<f64>) -> Vector3<f64> {
        self.with_cogging(&s.motor.theta_rad, torque_nm)
            - s.motor.dtheta_rad_s * self.params.viscous_nm_s_rad
            - Self::joint_torque(joint, s)
    }

    /// Stick or slip of each gear output at the start of a substep.
    fn flex_mode(&self, net_nm: &Vector3<f64>, s: &FlexState, held: bool) -> Mode {
        let fc = self.params.coulomb_nm;
        let mut mode = FREE;
        for i in 0..3 {
            let v = s.motor.dtheta_rad_s[i];
            if held {
                mode.stuck[i] = true;
            } else if fc <= 0.0 {
                continue;
            } else if v != 0.0 {
                mode.direction[i] = v.signum();
            } else if net_nm[i].abs() <= fc {
                mode.stuck[i] = true;
            } else {
                mode.direction[i] = net_nm[i].signum();
            }
        }
        mode
    }

    /// Time derivative of the flex state: (motor, arm) velocities and
    /// accelerations, each packed as a `State`.
    fn flex_derivative(
        &self,
        joint: &Joint,
        s: &FlexState,
        torque_nm: &Vector3<f64>,
        mode: &Mode,
    ) -> Result<FlexState, KinematicsError> {
        let q = &self.params;
        let net = self.motor_torque(joint, s, torque_nm);
        let motor_accel = Vector3::from_fn(|i, _| {
            if mode.stuck[i] {
                0.0
            } else {
                (net[i] - q.coulomb_nm * mode.direction[i]) / q.lumped.motor_inertia_kg_m2
            }
        });
        let m = self.delta.motion(&s.arm.theta_rad, &s.arm.dtheta_rad_s)?;
        let force = Self::joint_torque(joint, s) + q.lumped.gravity_nm(&m.cos_theta, &m.jacobian)
            - q.lumped.velocity_nm(&m);
        let inv = self
            .mass_with(q.lumped.link_inertia_kg_m2, &m.jacobian)
            .try_inverse()
            .ok_or(KinematicsError::NonFinite)?;
        Ok(FlexState {
            motor: State {
                theta_rad: s.motor.dtheta_rad_s,
                dtheta_rad_s: motor_accel,
            },
            arm: State {
                theta_rad: s.arm.dtheta_rad_s,
                dtheta_rad_s: inv * force,
            },
        })
    }

    /// As `advance`, for compliant joints; `held`: the brakes hold the gear
    /// outputs still (drives off) while the arms swing on the joints. Joint
    /// limits apply to the arms. Needs `params().joint`.
    pub fn advance_flex(
        &self,
        s: &mut FlexState,
        currents: &[CurrentSegment; 3],
        dt_s: f64,
        substeps: u32,
        held: bool,
    ) -> Result<(), StepError> {
        let q = &self.params;
        let Some(joint) = q.joint else {
            return Err(StepError::Kinematics(KinematicsError::NonFinite));
        };
        let n = substeps.max(1);
        let h = dt_s / n as f64;
        let torque = |t: f64| self.motor_torque_at(currents, t);
        if held {
            s.motor.dtheta_rad_s = Vector3::zeros();
        }
        for k in 0..n {
            let start = *s;
            let at_rest = FlexState {
                motor: State::at_rest(start.motor.theta_rad),
                arm: State::at_rest(start.arm.theta_rad),
            };
            if let Err(e) = self.flex_rk4(&joint, s, &torque, k as f64 * h, h, held) {
                *s = at_rest;
                return Err(e.into());
            }
            for i in 0..3 {
                let (before, after) = (start.arm.theta_rad[i], s.arm.theta_rad[i]);
                let moved = (s.motor.theta_rad[i] - start.motor.theta_rad[i]).abs();
                let error = if (after - before).abs() > MAX_SUBSTEP_RAD || moved > MAX_SUBSTEP_RAD {
                    Some(StepError::Diverged { joint: i })
                } else {
                    beyond_limit(q, i, before, after)
                };
                if let Some(e) = error {
                    *s = at_rest;
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    fn flex_rk4(
        &self,
        joint: &Joint,
        s: &mut FlexState,
        torque: &impl Fn(f64) -> Vector3<f64>,
        t0: f64,
        h: f64,
        held: bool,
    ) -> Result<(), KinematicsError> {
        let tau0 = torque(t0);
        let mode = self.flex_mode(&self.motor_torque(joint, s, &tau0), s, held);
        let shifted = |d: &FlexState, by: f64| FlexState {
            motor: State {
                theta_rad: s.motor.theta_rad + d.motor.theta_rad * by,
                dtheta_rad_s: s.motor.dtheta_rad_s + d.motor.dtheta_rad_s * by,
            },
            arm: State {
                theta_rad: s.arm.theta_rad + d.arm.theta_rad * by,
                dtheta_rad_s: s.arm.dtheta_rad_s + d.arm.dtheta_rad_s * by,
            },
        };
        let mid = torque(t0 + h / 2.0);
        let k1 = self.flex_derivative(joint, s, &tau0, &mode)?;
        let k2 = self.flex_derivative(joint, &shifted(&k1, h / 2.0), &mid, &mode)?;
        let k3 = self.flex_derivative(joint, &shifted(&k2, h / 2.0), &mid, &mode)?;
        let k4 = self.flex_derivative(joint, &shifted(&k3, h), &torque(t0 + h), &mode)?;
        let avg = |f: fn(&FlexState) -> Vector3<f64>| {
            (f(&k1) + (f(&k2) + f(&k3)) * 2.0 + f(&k4)) * (h / 6.0)
        };
        let mut next = FlexState {
            motor: State {
                theta_rad: s.motor.theta_rad + avg(|d| d.motor.theta_rad),
                dtheta_rad_s: s.motor.dtheta_rad_s + avg(|d| d.motor.dtheta_rad_s),
            },
            arm: State {
                theta_rad: s.arm.theta_rad + avg(|d| d.arm.theta_rad),
                dtheta_rad_s: s.arm.dtheta_rad_s + avg(|d| d.arm.dtheta_rad_s),
            },
        };
        for i in 0..3 {
            if mode.stuck[i] {
                next.motor.theta_rad[i] = s.motor.theta_rad[i];
                next.motor.dtheta_rad_s[i] = 0.0;
            } else if mode.direction[i] != 0.0
                && next.motor.dtheta_rad_s[i] * mode.direction[i] <= 0.0
            {
                next.motor.dtheta_rad_s[i] = 0.0;
            }
        }
        let all = [next.motor, next.arm];
        if !all
            .iter()
            .flat_map(|x| x.theta_rad.iter().chain(x.dtheta_rad_s.iter()))
            .all(|x| x.is_finite())
        {
            return Err(KinematicsError::NonFinite);
        }
        *s = next;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::CurrentSegment;

    fn config() -> CellConfig {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/cell.toml"
        ))
        .unwrap();
        CellConfig::parse(&text, std::path::Path::new("cell.toml")).unwrap()
    }

    fn constant(i_a: [f64; 3]) -> [CurrentSegment; 3] {
        i_a.map(|i| CurrentSegment {
            start_a: i,
            target_a: i,
            time_constant_s: 1e-4,
            torque: true,
        })
    }

    fn home(d: &Dynamics, cfg: &CellConfig) -> Vector3<f64> {
        d.delta()
            .inverse(&Vector3::from(cfg.geometry.home_m))
            .unwrap()
    }

    #[test]
    fn lumped_parameters_follow_the_brief() {
        let cfg = config();
        let q = Params::from_config(&cfg);
        let (l, n) = (0.025, 14.0);
        let ib = 2.5e-8 * n * n + 0.002 * l * l / 3.0 + (0.0005 + 0.5 * 0.0015) * l * l;
        assert!((q.lumped.arm_inertia_kg_m2 - ib).abs() < 1e-18);
        assert!((q.lumped.plate_mass_kg - (0.008 + 0.001 + 3.0 * 0.5 * 0.0015)).abs() < 1e-15);
        assert!((q.coulomb_nm - 14.0 * 0.0003).abs() < 1e-15);
        assert!((q.viscous_nm_s_rad - 196.0 * 1e-6).abs() < 1e-15);
    }

    #[test]
    fn gravity_is_the_gradient_of_the_potential() {
        let cfg = config();
        let d = Dynamics::new(&cfg);
        let theta = home(&d, &cfg) + Vector3::new(0.1, -0.05, 0.2);
        let g = d.gravity_torque_nm(&theta).unwrap();
        assert!(g.iter().all(|&x| x > 0.0), "{g}");
        let step = 1e-6;
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = step;
            let v = |t: Vector3<f64>| d.energy_j(&State::at_rest(t)).unwrap();
            let fd = -(v(theta + e) - v(theta - e)) / (2.0 * step);
            assert!((fd - g[k]).abs() < 1e-9 * g.norm(), "{k}: {fd} vs {}", g[k]);
        }
    }

    #[test]
    fn model_matches_lagrange_via_power_balance() {
        // dE/dt = thetadot . (tau - viscous) for the frictionless Coulomb-free
        // model: checks M, h and gravity together.
        let mut cfg = config();
        cfg.motor.coulomb_friction_nm = 0.0;
        let d = Dynamics::new(&cfg);
        let theta = home(&d, &cfg) + Vector3::new(0.1, -0.05, 0.2);
        let s = State {
            theta_rad: theta,
            dtheta_rad_s: Vector3::new(2.0, -1.0, 0.5),
        };
        let tau = Vector3::new(1e-3, -2e-3, 0.5e-3);
        let a = d.acceleration(&s, &tau).unwrap();
        let dt = 1e-6;
        let e = |t: f64| {
            d.energy_j(&State {
                theta_rad: s.theta_rad + s.dtheta_rad_s * t + a * (0.5 * t * t),
                dtheta_rad_s: s.dtheta_rad_s + a * t,
            })
            .unwrap()
        };
        let de_dt = (e(dt) - e(-dt)) / (2.0 * dt);
        let power = s
            .dtheta_rad_s
            .dot(&(tau - s.dtheta_rad_s * d.params().viscous_nm_s_rad));
        assert!(
            (de_dt - power).abs() < 1e-7 * power.abs().max(1e-6),
            "{de_dt} vs {power}"
        );
    }

    /// The nominal model the laws may use and the plant are one: with the
    /// plant's factors at 1 and no friction or cogging, the torques of the
    /// nominal inverse dynamics give the plant exactly the accelerations
    /// asked for.
    #[test]
    fn plant_follows_the_nominal_inverse_dynamics() {
        let mut cfg = config();
        cfg.motor.coulomb_friction_nm = 0.0;
        cfg.motor.viscous_friction_nm_s_rad = 0.0;
        cfg.imperfections.cogging_torque_n_m = 0.0;
        cfg.imperfections.plant_mass_factor = 1.0;
        cfg.imperfections.plant_rotor_inertia_factor = 1.0;
        let d = Dynamics::new(&cfg);
        let nominal = Lumped::nominal(&cfg);
        let s = State {
            theta_rad: home(&d, &cfg) + Vector3::new(0.1, -0.05, 0.2),
            dtheta_rad_s: Vector3::new(2.0, -1.0, 0.5),
        };
        let want = Vector3::new(30.0, -12.0, 4.0);
        let motion = d.delta().motion(&s.theta_rad, &s.dtheta_rad_s).unwrap();
        let tau = nominal.inverse_dynamics_nm(&motion, &want);
        let got = d.acceleration(&s, &tau).unwrap();
        assert!((got - want).norm() < 1e-9 * want.norm(), "{got} vs {want}");
    }

    /// Gravity and friction off, at rest: the mass matrix times the
    /// acceleration is the cogging torque alone.
    #[test]
    fn cogging_has_its_period_and_amplitude() {
        let mut cfg = config();
        cfg.masses.gravity_m_s2 = 0.0;
        cfg.motor.coulomb_friction_nm = 0.0;
        cfg.imperfections.cogging_torque_n_m = 1e-5;
        cfg.imperfections.cogging_periods_per_rev = 6;
        let d = Dynamics::new(&cfg);
        let n = cfg.motor.gear_ratio;
        let theta = home(&d, &cfg);
        let period_rad = std::f64::consts::TAU / (6.0 * n);
        let steps = 3000;
        let step_rad = 3.0 * period_rad / steps as f64;
        let torque: Vec<f64> = (0..steps)
            .map(|k| {
                let t = theta + Vector3::new(k as f64 * step_rad, 0.0, 0.0);
                let a = d
                    .acceleration(&State::at_rest(t), &Vector3::zeros())
                    .unwrap();
                (d.mass_matrix(&t).unwrap() * a)[0]
            })
            .collect();
        let peak = torque.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        let want_nm = n * 1e-5;
        assert!(
            (peak - want_nm).abs() < 1e-3 * want_nm,
            "{peak} vs {want_nm}"
        );
        let ups: Vec<usize> = (1..steps)
            .filter(|&k| torque[k - 1] < 0.0 && torque[k] >= 0.0)
            .collect();
        let measured_rad = (ups[ups.len() - 1] - ups[0]) as f64 * step_rad / (ups.len() - 1) as f64;
        assert!(
            (measured_rad - period_rad).abs() < 2.0 * step_rad,
            "{measured_rad}"
        );
        for (k, x) in torque.iter().enumerate() {
            let t = theta[0] + k as f64 * step_rad;
            assert!((x - want_nm * (6.0 * n * t).sin()).abs() < 1e-12, "{k}");
        }
    }

    /// No friction and no damping: the compliant model (both sides, the
    /// springs and the band) conserves energy.
    #[test]
    fn compliant_joints_conserve_energy() {
        let mut cfg = config();
        cfg.motor.coulomb_friction_nm = 0.0;
        cfg.motor.viscous_friction_nm_s_rad = 0.0;
        cfg.imperfections.joint_stiffness_n_m_rad = 10.0;
        cfg.imperfections.backlash_rad = 1e-3;
        cfg.imperfections.cogging_torque_n_m = 1e-5;
        // The arms fall as well; past the shipped theta_max (see the plant's
        // energy test).
        cfg.geometry.theta_max_rad = 2.6;
        let d = Dynamics::new(&cfg);
        let theta = home(&d, &cfg);
        let mut s = FlexState {
            motor: State::at_rest(theta + Vector3::new(0.01, -0.005, 0.0)),
            arm: State::at_rest(theta),
        };
        let e0 = d.flex_energy_j(&s).unwrap();
        let (mut worst, mut swing) = (0.0f64, 0.0f64);
        for _ in 0..2000 {
            d.advance_flex(&mut s, &constant([0.0; 3]), 50e-6, 1, false)
                .unwrap();
            worst = worst.max((d.flex_energy_j(&s).unwrap() - e0).abs());
            swing = swing.max(
                0.5 * d.params().lumped.motor_inertia_kg_m2 * s.motor.dtheta_rad_s.norm_squared(),
            );
        }
        assert!(swing > 1e-7, "{swing}");
        assert!(
            worst < 1e-3 * swing,
            "drift {worst:e} J against {swing:e} J"
        );
    }

    #[test]
    fn coulomb_friction_holds_below_and_breaks_away_above() {
        let cfg = config();
        let d = Dynamics::new(&cfg);
        let theta = home(&d, &cfg);
        let q = d.params().clone();
        let g = d.gravity_torque_nm(&theta).unwrap();
        // Gravity alone is below the output-side Coulomb level: it holds.
        assert!(
            g.amax() < q.coulomb_nm,
            "gravity {g} vs friction {}",
            q.coulomb_nm
        );
        let mut s = State::at_rest(theta);
        d.advance(&mut s, None, &constant([0.0; 3]), 50e-6, 4)
            .unwrap();
        assert_eq!(s, State::at_rest(theta));
        // A torque on joint 0 that beats friction moves it, the others stay.
        let i = -(g[0] + 2.0 * q.coulomb_nm) / q.torque_per_current_nm_a;
        for _ in 0..20 {
            d.advance(&mut s, None, &constant([i, 0.0, 0.0]), 50e-6, 4)
                .unwrap();
        }
        assert!(s.dtheta_rad_s[0] < 0.0 && s.theta_rad[0] < theta[0]);
        // Coupling through the plate is well below friction here, so 1 and 2 stick.
        assert_eq!((s.theta_rad[1], s.theta_rad[2]), (theta[1], theta[2]));
        // Released, it decelerates and sticks again, exactly still.
        for _ in 0..400 {
            d.advance(&mut s, None, &constant([0.0; 3]), 50e-6, 4)
                .unwrap();
        }
        assert_eq!(s.dtheta_rad_s, Vector3::zeros());
        let held = s;
        d.advance(&mut s, None, &constant([0.0; 3]), 50e-6, 4)
            .unwrap();
        assert_eq!(s, held);
    }
}
