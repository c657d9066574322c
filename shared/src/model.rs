//! The delta's lumped rigid-body model (CELL-BRIEF's): each arm one body of
//! inertia `Ib` about its motor axis (rotor through the gearhead, the upper
//! arm as a rod, the elbow and a share `rho` of the forearm pair), the plate a
//! point mass `mP` (plate, payload and the rest of the forearms). Output side:
//!
//! `M(theta) thetaddot = tau + G_arms(theta) - J^T mP (h + g e_z)`,
//! `M(theta) = Ib I + mP J^T J`, `G_arms = g (m_b L/2 + (m_e + rho m_f) L) cos(theta)`,
//!
//! with `pddot = J thetaddot + h` (`kinematics::Motion`). Because J is the
//! Jacobian of a map, the velocity-product terms of the Lagrangian collapse to
//! `mP J^T h`.
//!
//! This is the one model of the cell: the HAL's plant is it with the plant's
//! mismatch factors (plus friction, cogging and compliance), the controller's
//! nominal model and the supervisor's current bound are it with factors of 1,
//! so they cannot differ in anything but the factors. A law that needs the
//! model takes [`Lumped::inverse_dynamics_nm`] or its parts (`mass_matrix`,
//! `gravity_nm`, `velocity_nm`).

use crate::kinematics::Motion;
use crate::CellConfig;
use nalgebra::{Matrix3, Vector3};

/// Lumped parameters, output side, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lumped {
    /// Jm N^2: the gear output's own inertia [kg m^2].
    pub motor_inertia_kg_m2: f64,
    /// Ib - Jm N^2: arm rod, elbow and forearm share [kg m^2].
    pub link_inertia_kg_m2: f64,
    /// Ib = Jm N^2 + link [kg m^2].
    pub arm_inertia_kg_m2: f64,
    /// mP [kg].
    pub plate_mass_kg: f64,
    /// m_b L/2 + (m_e + rho m_f) L: gravity torque per g per cos(theta) [kg m].
    pub arm_moment_kg_m: f64,
    /// N, q = N theta.
    pub gear_ratio: f64,
    /// g, along -z [m/s^2].
    pub gravity_m_s2: f64,
}

impl Lumped {
    /// The configured robot with every mass times `mass_factor` and the rotor
    /// inertia times `rotor_inertia_factor` (the plant's mismatch; 1 and 1 for
    /// the nominal model).
    pub fn new(cfg: &CellConfig, mass_factor: f64, rotor_inertia_factor: f64) -> Self {
        let (m, mo) = (&cfg.masses, &cfg.motor);
        let mass = |kg: f64| kg * mass_factor;
        let big_l = cfg.geometry.upper_arm_m;
        let n = mo.gear_ratio;
        let elbow_kg = mass(m.elbow_kg) + m.forearm_elbow_fraction * mass(m.forearm_pair_kg);
        let motor_inertia_kg_m2 = mo.rotor_inertia_kg_m2 * rotor_inertia_factor * n * n;
        let rod_kg_m2 = mass(m.upper_arm_kg) * big_l * big_l / 3.0;
        let elbow_kg_m2 = elbow_kg * big_l * big_l;
        Self {
            motor_inertia_kg_m2,
            link_inertia_kg_m2: rod_kg_m2 + elbow_kg_m2,
            arm_inertia_kg_m2: motor_inertia_kg_m2 + rod_kg_m2 + elbow_kg_m2,
            plate_mass_kg: mass(m.plate_kg)
                + mass(m.payload_kg)
                + 3.0 * (1.0 - m.forearm_elbow_fraction) * mass(m.forearm_pair_kg),
            arm_moment_kg_m: mass(m.upper_arm_kg) * big_l / 2.0 + elbow_kg * big_l,
            gear_ratio: n,
            gravity_m_s2: m.gravity_m_s2,
        }
    }

    /// The controller's nominal model: the configured values as they are.
    pub fn nominal(cfg: &CellConfig) -> Self {
        Self::new(cfg, 1.0, 1.0)
    }

    /// `inertia I + mP J^T J` for the Jacobian `j` (dp/dtheta) [kg m^2].
    #[inline]
    pub fn mass_with(&self, inertia_kg_m2: f64, j: &Matrix3<f64>) -> Matrix3<f64> {
        Matrix3::from_diagonal_element(inertia_kg_m2) + j.transpose() * j * self.plate_mass_kg
    }

    /// The mass matrix `Ib I + mP J^T J`, output side [kg m^2].
    #[inline]
    pub fn mass_matrix(&self, j: &Matrix3<f64>) -> Matrix3<f64> {
        self.mass_with(self.arm_inertia_kg_m2, j)
    }

    /// The arms' own weight as joint torques, from `cos(theta)`; positive
    /// pulls the arm down [N m].
    #[inline]
    pub fn arm_gravity_nm(&self, cos_theta: &Vector3<f64>) -> Vector3<f64> {
        cos_theta * (self.gravity_m_s2 * self.arm_moment_kg_m)
    }

    /// Gravity on arms and plate as joint torques, `G_arms - J^T mP g e_z`,
    /// from `cos(theta)` and the Jacobian [N m].
    #[inline]
    pub fn gravity_nm(&self, cos_theta: &Vector3<f64>, j: &Matrix3<f64>) -> Vector3<f64> {
        self.arm_gravity_nm(cos_theta)
            - j.transpose() * Vector3::z() * (self.plate_mass_kg * self.gravity_m_s2)
    }

    /// The velocity-product term `J^T mP h`: what the joints must give for
    /// the plate's `pddot = J thetaddot + h` beyond `J thetaddot` [N m].
    #[inline]
    pub fn velocity_nm(&self, m: &Motion) -> Vector3<f64> {
        m.jacobian.transpose() * m.bias_m_s2 * self.plate_mass_kg
    }

    /// What the joints must give the plate to move it at `pddot_m_s2` against
    /// gravity: `J^T mP (pddot + g e_z)` [N m].
    #[inline]
    pub fn plate_load_nm(&self, j: &Matrix3<f64>, pddot_m_s2: &Vector3<f64>) -> Vector3<f64> {
        j.transpose() * ((pddot_m_s2 + Vector3::z() * self.gravity_m_s2) * self.plate_mass_kg)
    }

    /// Potential energy of arms and plate at `theta` with the plate at
    /// `p_m`, zero at the base plane [J]: [`Lumped::gravity_nm`] is minus its
    /// gradient.
    pub fn potential_j(&self, theta_rad: &Vector3<f64>, p_m: &Vector3<f64>) -> f64 {
        let arms: f64 = theta_rad
            .iter()
            .map(|t| -self.gravity_m_s2 * self.arm_moment_kg_m * t.sin())
            .sum();
        arms + self.plate_mass_kg * self.gravity_m_s2 * p_m.z
    }

    /// The joint torques that give the accelerations `thetaddot_rad_s2` in
    /// the state `m`, friction aside:
    /// `M thetaddot - G + J^T mP h` [N m].
    #[inline]
    pub fn inverse_dynamics_nm(&self, m: &Motion, thetaddot_rad_s2: &Vector3<f64>) -> Vector3<f64> {
        self.mass_matrix(&m.jacobian) * thetaddot_rad_s2
            - self.gravity_nm(&m.cos_theta, &m.jacobian)
            + self.velocity_nm(m)
    }

    /// What each joint's motor shaft sees: the mass matrix's diagonal over
    /// N^2, `Ib + mP |J_col|^2` per joint [kg m^2]. The IJC's nominal inertia
    /// `Mn` at the pose whose Jacobian is `j`.
    #[inline]
    pub fn rotor_side_diagonal_kg_m2(&self, j: &Matrix3<f64>) -> Vector3<f64> {
        let per_n2 = 1.0 / (self.gear_ratio * self.gear_ratio);
        Vector3::from_fn(|i, _| {
            (self.arm_inertia_kg_m2 + self.plate_mass_kg * j.column(i).norm_squared()) * per_n2
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Delta;

    fn config() -> CellConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cell.toml");
        CellConfig::load(std::path::Path::new(path)).unwrap()
    }

    #[test]
    fn diagonal_is_the_mass_matrix_diagonal_over_n_squared() {
        let cfg = config();
        let lumped = Lumped::nominal(&cfg);
        let delta = Delta::new(&cfg.geometry);
        let p = Vector3::new(0.004, -0.003, -0.052);
        let theta = delta.inverse(&p).unwrap();
        let j = delta.jacobian(&theta, &p).unwrap();
        let n = cfg.motor.gear_ratio;
        let m = lumped.mass_matrix(&j);
        let d = lumped.rotor_side_diagonal_kg_m2(&j);
        for i in 0..3 {
            let want = m[(i, i)] / (n * n);
            assert!(
                (d[i] - want).abs() <= 1e-15 * want,
                "joint {i}: {} vs {want}",
                d[i]
            );
        }
    }

    #[test]
    fn shipped_constant_mn_is_the_home_diagonal() {
        let cfg = config();
        let lumped = Lumped::nominal(&cfg);
        let delta = Delta::new(&cfg.geometry);
        let home = Vector3::from(cfg.geometry.home_m);
        let j = delta
            .jacobian(&delta.inverse(&home).unwrap(), &home)
            .unwrap();
        let d = lumped.rotor_side_diagonal_kg_m2(&j);
        let mn = cfg.controller.nominal_inertia_kg_m2;
        for i in 0..3 {
            // The config gives Mn to four digits.
            assert!(
                (d[i] - mn).abs() < 1e-3 * mn,
                "joint {i}: {:e} vs {mn:e}",
                d[i]
            );
        }
    }

    #[test]
    fn inverse_dynamics_is_the_power_balance() {
        // d/dt (kinetic + potential) = tau . thetadot for the torques the
        // inverse dynamics gives: checked by central differences along a
        // motion with constant joint accelerations.
        let cfg = config();
        let lumped = Lumped::nominal(&cfg);
        let delta = Delta::new(&cfg.geometry);
        let theta0 = delta.inverse(&Vector3::new(0.01, -0.02, -0.06)).unwrap();
        let (dtheta0, ddtheta) = (Vector3::new(0.8, -1.1, 0.4), Vector3::new(-3.0, 5.0, 2.0));
        let at = |t: f64| {
            (
                theta0 + dtheta0 * t + ddtheta * (0.5 * t * t),
                dtheta0 + ddtheta * t,
            )
        };
        let energy = |t: f64| {
            let (th, dth) = at(t);
            let m = delta.motion(&th, &dth).unwrap();
            let kinetic = 0.5 * dth.dot(&(lumped.mass_matrix(&m.jacobian) * dth));
            kinetic + lumped.potential_j(&th, &m.position_m)
        };
        let (t, h) = (0.01, 1e-5);
        let (th, dth) = at(t);
        let tau = lumped.inverse_dynamics_nm(&delta.motion(&th, &dth).unwrap(), &ddtheta);
        let power_w = tau.dot(&dth);
        let d_energy_w = (energy(t + h) - energy(t - h)) / (2.0 * h);
        assert!(
            (power_w - d_energy_w).abs() <= 1e-6 * power_w.abs().max(1e-3),
            "{power_w} W vs {d_energy_w} W"
        );
    }

    #[test]
    fn factors_scale_masses_and_rotor() {
        let cfg = config();
        let a = Lumped::nominal(&cfg);
        let b = Lumped::new(&cfg, 2.0, 3.0);
        assert!((b.plate_mass_kg - 2.0 * a.plate_mass_kg).abs() < 1e-15);
        assert!((b.link_inertia_kg_m2 - 2.0 * a.link_inertia_kg_m2).abs() < 1e-18);
        assert!((b.motor_inertia_kg_m2 - 3.0 * a.motor_inertia_kg_m2).abs() < 1e-18);
    }
}
