//! The robot and the emulated plant: geometry, masses, motor, drive,
//! encoder, the integrator and what the plant has that the model does not.

use serde::{Deserialize, Serialize};

/// Clavel delta, arms at 0/120/240 degrees, z up, theta positive downward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    pub base_radius_m: f64,
    pub platform_radius_m: f64,
    pub upper_arm_m: f64,
    pub forearm_m: f64,
    /// Home pose of the platform [m].
    pub home_m: [f64; 3],
    /// Arm angle range [rad].
    pub theta_min_rad: f64,
    pub theta_max_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Masses {
    pub upper_arm_kg: f64,
    pub elbow_kg: f64,
    pub forearm_pair_kg: f64,
    /// Fraction rho of a forearm pair lumped at the elbow.
    pub forearm_elbow_fraction: f64,
    pub plate_kg: f64,
    pub payload_kg: f64,
    pub gravity_m_s2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Motor {
    pub torque_constant_nm_a: f64,
    pub rotor_inertia_kg_m2: f64,
    pub gear_ratio: f64,
    /// Coulomb friction at the motor shaft [N m].
    pub coulomb_friction_nm: f64,
    /// Viscous friction at the motor shaft [N m s/rad].
    pub viscous_friction_nm_s_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drive {
    /// First-order current loop time constant [s].
    pub current_time_constant_s: f64,
    pub peak_current_a: f64,
    pub continuous_current_a: f64,
    /// Thermal time constant of the I^2 t integrator [s].
    pub i2t_time_constant_s: f64,
    /// Ticks between a command's arrival and its effect.
    pub transport_delay_ticks: u32,
    /// Realtime watchdog: wall time without a fresh command (not counting
    /// the HAL's own stalls) before the drives switch off; until then the
    /// last set-point is held [ns].
    pub watchdog_timeout_ns: u64,
    /// Lockstep: wall time the HAL waits for a command before faulting [ms].
    pub lockstep_timeout_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Encoder {
    /// Output-shaft counts per revolution.
    pub counts_per_rev: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSection {
    /// Integrator substeps per tick.
    pub substeps: u32,
}

/// What the emulated plant has that the controller's model does not. Every
/// item is off at zero (the factors at one), so `config/cell.toml` lists them
/// all switched off and `config/robot.toml` switches them on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Imperfections {
    /// Full gearhead dead band between gear output and arm, output side [rad].
    /// Needs `joint_stiffness_n_m_rad` > 0: the stiffness is the contact law.
    pub backlash_rad: f64,
    /// Gear and link stiffness between gear output and arm [N m/rad]; 0 = rigid.
    pub joint_stiffness_n_m_rad: f64,
    /// Damping of that joint while in contact [N m s/rad].
    pub joint_damping_n_m_s_rad: f64,
    /// Once-per-motor-revolution encoder angle error, amplitude at the motor
    /// shaft (the output sees it divided by the gear ratio) [rad].
    pub encoder_eccentricity_rad: f64,
    /// Phase of that error at motor angle 0 [rad].
    pub encoder_eccentricity_phase_rad: f64,
    /// Standard deviation of the measured-current noise, per sample [A].
    pub current_noise_std_a: f64,
    /// Offset of each drive's current measurement [A].
    pub current_offset_a: [f64; 3],
    /// Seed of the noise generator; the same seed gives the same noise.
    pub noise_seed: u64,
    /// Cogging torque amplitude at the motor shaft [N m].
    pub cogging_torque_n_m: f64,
    /// Cogging periods per motor revolution.
    pub cogging_periods_per_rev: u32,
    /// The plant's masses are the configured ones times this.
    pub plant_mass_factor: f64,
    /// The plant's rotor inertia is the configured one times this.
    pub plant_rotor_inertia_factor: f64,
    /// The plant's torque constant is the configured one times this.
    pub plant_torque_constant_factor: f64,
}

impl Imperfections {
    /// Every imperfection switched off: the ideal plant.
    pub fn all_off(&self) -> bool {
        [
            self.backlash_rad,
            self.joint_stiffness_n_m_rad,
            self.joint_damping_n_m_s_rad,
            self.encoder_eccentricity_rad,
            self.current_noise_std_a,
            self.cogging_torque_n_m,
        ]
        .iter()
        .all(|&x| x == 0.0)
            && self.current_offset_a == [0.0; 3]
            && [
                self.plant_mass_factor,
                self.plant_rotor_inertia_factor,
                self.plant_torque_constant_factor,
            ]
            .iter()
            .all(|&f| f == 1.0)
    }
}
