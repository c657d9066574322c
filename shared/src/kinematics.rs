//! Delta robot kinematics (STUB: interface fixed, bodies to be written).
//!
//! Conventions: base frame at the centre of the base triangle, z up; arm i sits at
//! angle phi_i = 0, 120, 240 degrees about z; theta_i is the upper arm's angle
//! below the horizontal (positive down); output-shaft angles, not rotor angles.

use crate::config::Geometry;
use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("point ({x:.6}, {y:.6}, {z:.6}) m is out of reach of arm {arm}")]
    Unreachable { arm: usize, x: f64, y: f64, z: f64 },
    #[error("arm angles have no assembly (forearm spheres do not intersect)")]
    NoAssembly,
    #[error("{kind} singularity (1/cond = {inverse_condition:.2e})")]
    Singular { kind: Singularity, inverse_condition: f64 },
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

impl Delta {
    pub fn new(geometry: &Geometry) -> Self {
        Self { geometry: geometry.clone() }
    }

    /// Arm angles theta [rad] that put the platform at `p` [m].
    pub fn inverse(&self, p: &Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
        let _ = p;
        todo!()
    }

    /// Platform position [m] for arm angles `theta` [rad] (the lower assembly branch).
    pub fn forward(&self, theta: &Vector3<f64>) -> Result<Vector3<f64>, KinematicsError> {
        let _ = theta;
        todo!()
    }

    /// J with pdot = J thetadot, at a consistent pair (theta, p).
    /// Errors with `Singular` when 1/cond(J_x) or 1/cond(J_theta) is below 1e-9.
    pub fn jacobian(&self, theta: &Vector3<f64>, p: &Vector3<f64>) -> Result<Matrix3<f64>, KinematicsError> {
        let _ = (theta, p);
        todo!()
    }

    /// h with pddot = J thetaddot + h(theta, thetadot), at a consistent (theta, p);
    /// pdot = J thetadot.
    pub fn bias_acceleration(
        &self,
        theta: &Vector3<f64>,
        dtheta: &Vector3<f64>,
        p: &Vector3<f64>,
    ) -> Result<Vector3<f64>, KinematicsError> {
        let _ = (theta, dtheta, p);
        todo!()
    }

    /// Distance from both singularities: min(1/cond(J_x), 1/cond(J_theta)) in [0, 1].
    pub fn inverse_condition(&self, theta: &Vector3<f64>, p: &Vector3<f64>) -> f64 {
        let _ = (theta, p);
        todo!()
    }
}
