//! The emulated cell hardware behind one facade: three drives, the gearmotors
//! with their holding brakes, the encoders and the robot's body, with the
//! imperfections `[imperfections]` switches on (`config/robot.toml`).
//!
//! Decisions:
//! - One tick is: the drives advance their current loops (exact first-order
//!   lag, clamp, I^2 t), then the rigid body integrates `plant.substeps` RK4
//!   steps under the analytic current of the tick. The transport delay of the
//!   command path is not modelled here: the HAL process decides which command
//!   a tick applies.
//! - Disabled drives engage a holding brake: velocity 0, position frozen. The
//!   three drives are enabled and disabled together.
//! - Faults (`Fault::I2t`, `Fault::JointLimit`) latch and disable; enabling
//!   is refused until `clear_fault`. A joint faults when it leaves
//!   [theta_min_rad, theta_max_rad] or moves further out, so after a cleared
//!   fault it can be driven back in. A pose the kinematics cannot carry
//!   (singular, no assembly) also reports JOINT_LIMIT, the nearest code the
//!   channel contract has; `kinematic_error` keeps the reason.
//! - The encoder floors theta / (2 pi / counts_per_rev): a count c means
//!   theta in [c, c + 1) counts (theta with the encoder's eccentricity, see
//!   `sensors`).
//! - Two angles per joint when the joint is compliant: `theta_rad` is the gear
//!   output (motor side, what the encoder reads, what the brake holds) and
//!   `arm_theta_rad` the arm (link side). The platform position is the
//!   forward kinematics of the arm angles: the true pose, not the measured
//!   one. A rigid joint has one angle and both report it. A compliant plant
//!   starts (and resets) at rest at home with each joint already wound up to
//!   carry the arm's weight, so home is an equilibrium with the brakes on.
//! - `current_a` is what the drives measure: the true current plus offset and
//!   the tick's noise sample. The drives close their loops on it, so the true
//!   current, which makes the torque, follows the set-point minus that error.
//! - `step` touches only fixed-size values: no heap at 20 kHz.

use crate::drive::{CurrentSegment, Drive};
use crate::dynamics::{Dynamics, FlexState, State, StepError};
use crate::sensors::Sensors;
use cell_shared::channels::Fault;
use cell_shared::kinematics::{KinematicsError, Pose};
use cell_shared::CellConfig;
use nalgebra::Vector3;

/// Why a plant cannot be built from a config.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantError {
    #[error("geometry.home_m = {home_m:?} is unreachable: {source}")]
    HomeUnreachable {
        home_m: [f64; 3],
        source: KinematicsError,
    },
    /// Reachable, but singular or without a forward solution.
    #[error("geometry.home_m = {home_m:?} is not a usable pose: {source}")]
    HomeSingular {
        home_m: [f64; 3],
        source: KinematicsError,
    },
    #[error("geometry.home_m = {home_m:?} needs arm angles {theta_rad:?} rad, outside [theta_min_rad, theta_max_rad]")]
    HomeOutsideJointRange {
        home_m: [f64; 3],
        theta_rad: [f64; 3],
    },
}

#[derive(Debug, Clone)]
pub struct Plant {
    dynamics: Dynamics,
    drives: [Drive; 3],
    home: State,
    home_position_m: Vector3<f64>,
    /// Gear output (motor side); the whole joint when it is rigid.
    state: State,
    /// Arm (link side) of compliant joints, with its home; `None` when rigid.
    arm: Option<State>,
    home_arm: Option<State>,
    position_m: Vector3<f64>,
    /// The last pose computed, of the arm angles: the next step of a rigid
    /// joint starts from it when the angles have not moved since.
    pose: Option<Pose>,
    substeps: u32,
    sensors: Sensors,
    enabled: bool,
    fault: Fault,
    clamped: bool,
    rejected: bool,
    kinematic_error: Option<KinematicsError>,
}

impl Plant {
    /// At rest at geometry.home_m, drives disabled.
    pub fn new(cfg: &CellConfig) -> Result<Plant, PlantError> {
        let dynamics = Dynamics::new(cfg);
        let g = &cfg.geometry;
        let home_m = g.home_m;
        let theta = dynamics
            .delta()
            .inverse(&Vector3::from(home_m))
            .map_err(|source| PlantError::HomeUnreachable { home_m, source })?;
        if theta
            .iter()
            .any(|&t| t < g.theta_min_rad || t > g.theta_max_rad)
        {
            return Err(PlantError::HomeOutsideJointRange {
                home_m,
                theta_rad: theta.into(),
            });
        }
        let position = dynamics
            .delta()
            .forward(&theta)
            .map_err(|source| PlantError::HomeSingular { home_m, source })?;
        dynamics
            .mass_matrix(&theta)
            .map_err(|source| PlantError::HomeSingular { home_m, source })?;
        let drive = Drive::new(&cfg.drive);
        let home_arm = dynamics.params().joint.map(|_| State::at_rest(theta));
        let home = match dynamics.params().joint {
            // The gear output wound up against the arm's weight.
            Some(joint) => {
                let weight = dynamics
                    .gravity_torque_nm(&theta)
                    .map_err(|source| PlantError::HomeSingular { home_m, source })?;
                State::at_rest(theta + weight.map(|g| joint.deflection_rad(-g)))
            }
            None => State::at_rest(theta),
        };
        Ok(Plant {
            dynamics,
            drives: [drive.clone(), drive.clone(), drive],
            home,
            home_position_m: position,
            state: home,
            arm: home_arm,
            home_arm,
            position_m: position,
            pose: None,
            substeps: cfg.plant.substeps.max(1),
            sensors: Sensors::new(cfg),
            enabled: false,
            fault: Fault::None,
            clamped: false,
            rejected: false,
            kinematic_error: None,
        })
    }

    /// Home pose, at rest, currents and I^2 t zero, fault cleared; the drives
    /// keep their enable state.
    pub fn reset(&mut self) {
        for d in &mut self.drives {
            d.reset();
        }
        self.state = self.home;
        self.arm = self.home_arm;
        self.sensors.reset();
        self.position_m = self.home_position_m;
        self.pose = None;
        self.fault = Fault::None;
        self.clamped = false;
        self.rejected = false;
        self.kinematic_error = None;
        self.apply_enable();
    }

    /// One tick of `dt_s` with current set-points `iq_cmd_a` [A].
    pub fn step(&mut self, iq_cmd_a: [f64; 3], dt_s: f64) {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return;
        }
        let mut segments = [CurrentSegment {
            start_a: 0.0,
            target_a: 0.0,
            time_constant_s: 1.0,
            torque: false,
        }; 3];
        // The drives regulate what they measure: this tick's measurement error.
        self.sensors.sample();
        for (k, d) in self.drives.iter_mut().enumerate() {
            segments[k] = d.step(iq_cmd_a[k], self.sensors.current_error_a(k), dt_s);
        }
        self.clamped = self.drives.iter().any(|d| d.clamped());
        self.rejected = self.drives.iter().any(|d| d.rejected());
        if self.drives.iter().any(|d| d.fault()) {
            self.trip(Fault::I2t);
        }
        if self.arm.is_some() {
            return self.step_flex(&segments, dt_s);
        }
        if !self.enabled {
            self.state.dtheta_rad_s = Vector3::zeros();
            return;
        }
        let result = self.dynamics.advance(
            &mut self.state,
            self.pose.as_ref(),
            &segments,
            dt_s,
            self.substeps,
        );
        self.settle(result, self.state.theta_rad);
    }

    /// After a step: a failed step trips the drives, and the platform's
    /// position follows the arms' angles `arm_theta_rad`.
    fn settle(&mut self, result: Result<(), StepError>, arm_theta_rad: Vector3<f64>) {
        match result {
            Ok(()) => {}
            Err(StepError::JointLimit { .. } | StepError::Diverged { .. }) => {
                self.trip(Fault::JointLimit)
            }
            Err(StepError::Kinematics(e)) => {
                self.kinematic_error = Some(e);
                self.trip(Fault::JointLimit);
            }
        }
        match self.dynamics.delta().pose(&arm_theta_rad) {
            Ok(p) => {
                self.position_m = *p.position_m();
                self.pose = Some(p);
            }
            Err(e) => {
                self.kinematic_error = Some(e);
                self.trip(Fault::JointLimit);
            }
        }
    }

    /// A tick of compliant joints: with the brakes on the arms still swing on
    /// the joints.
    fn step_flex(&mut self, segments: &[CurrentSegment; 3], dt_s: f64) {
        let Some(arm) = self.arm else { return };
        let mut s = FlexState {
            motor: self.state,
            arm,
        };
        let result =
            self.dynamics
                .advance_flex(&mut s, segments, dt_s, self.substeps, !self.enabled);
        self.state = s.motor;
        self.arm = Some(s.arm);
        self.settle(result, s.arm.theta_rad);
    }

    /// Latches the first fault and engages the brake.
    fn trip(&mut self, code: Fault) {
        if self.fault == Fault::None {
            self.fault = code;
        }
        self.enabled = false;
        self.apply_enable();
        self.state.dtheta_rad_s = Vector3::zeros();
    }

    fn apply_enable(&mut self) {
        for d in &mut self.drives {
            d.set_enabled(self.enabled);
        }
    }

    /// Encoder counts at the output, floored to the count below; the encoder
    /// reads the gear output (motor side).
    pub fn encoder_counts(&self) -> [i64; 3] {
        self.state
            .theta_rad
            .map(|t| self.sensors.encoder_counts(t))
            .into()
    }

    /// Measured drive currents (offset and noise included) [A].
    pub fn current_a(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| {
            self.sensors
                .measured_current_a(k, self.drives[k].current_a())
        })
    }

    /// True drive currents, what makes the torque [A].
    pub fn true_current_a(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| self.drives[k].current_a())
    }

    /// Gear-output angles, output side: the motor side of the joint, what the
    /// encoder reads (before its own errors) [rad]. The arm angles when the
    /// joint is rigid.
    pub fn theta_rad(&self) -> [f64; 3] {
        self.state.theta_rad.into()
    }

    /// Gear-output velocities, output side [rad/s].
    pub fn dtheta_rad_s(&self) -> [f64; 3] {
        self.state.dtheta_rad_s.into()
    }

    /// Arm angles (link side), what the platform follows [rad]; equal to
    /// `theta_rad` when the joint is rigid.
    pub fn arm_theta_rad(&self) -> [f64; 3] {
        self.arm.unwrap_or(self.state).theta_rad.into()
    }

    /// Arm velocities (link side) [rad/s].
    pub fn arm_dtheta_rad_s(&self) -> [f64; 3] {
        self.arm.unwrap_or(self.state).dtheta_rad_s.into()
    }

    /// True platform position: forward kinematics of the arm (link-side)
    /// angles [m].
    pub fn position_m(&self) -> [f64; 3] {
        self.position_m.into()
    }

    /// Enabling is refused while a fault is latched.
    pub fn set_enabled(&mut self, on: bool) {
        self.enabled = on && self.fault == Fault::None;
        self.apply_enable();
        if !self.enabled {
            self.state.dtheta_rad_s = Vector3::zeros();
        }
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The latched fault, `Fault::None` when healthy.
    pub fn fault(&self) -> Fault {
        self.fault
    }

    /// Unlatches the fault; the drives stay disabled until `set_enabled(true)`.
    pub fn clear_fault(&mut self) {
        self.fault = Fault::None;
        self.kinematic_error = None;
        for d in &mut self.drives {
            d.clear_fault();
        }
    }

    /// The kinematic reason behind a JOINT_LIMIT fault, when there was one.
    pub fn kinematic_error(&self) -> Option<KinematicsError> {
        self.kinematic_error
    }

    /// I^2 t state of each drive as a fraction of its limit.
    pub fn i2t_fraction(&self) -> [f64; 3] {
        [
            self.drives[0].i2t_fraction(),
            self.drives[1].i2t_fraction(),
            self.drives[2].i2t_fraction(),
        ]
    }

    /// The last step limited a set-point to the peak current.
    pub fn clamped(&self) -> bool {
        self.clamped
    }

    /// The last step refused a non-finite set-point (applied 0 instead).
    pub fn rejected(&self) -> bool {
        self.rejected
    }

    /// Motor currents that hold the arms still at `theta` against gravity
    /// (negative with theta positive down) [A]. NaN where `theta` has no
    /// assembly or is singular.
    pub fn holding_current_a(&self, theta: [f64; 3]) -> [f64; 3] {
        let per_amp = self.dynamics.params().torque_per_current_nm_a;
        match self.dynamics.gravity_torque_nm(&Vector3::from(theta)) {
            Ok(g) => (-g / per_amp).into(),
            Err(_) => [f64::NAN; 3],
        }
    }

    /// Kinetic plus potential energy, potential zero at the base plane; with
    /// compliant joints both sides and the springs [J].
    pub fn energy_j(&self) -> f64 {
        match self.arm {
            Some(arm) => self.dynamics.flex_energy_j(&FlexState {
                motor: self.state,
                arm,
            }),
            None => self.dynamics.energy_j(&self.state),
        }
        .unwrap_or(f64::NAN)
    }

    /// The rotor-side inertia a joint sees at home: diagonal of the mass matrix
    /// divided by N^2 (equal for the three joints at a symmetric home; their
    /// mean otherwise). What the controller's Mn should be.
    pub fn nominal_rotor_inertia_kg_m2(&self) -> f64 {
        let n = self.dynamics.params().gear_ratio;
        match self.dynamics.mass_matrix(&self.home.theta_rad) {
            Ok(m) => m.diagonal().mean() / (n * n),
            Err(_) => f64::NAN,
        }
    }

    /// The rigid-body model, for tests and tools that want its parts.
    pub fn dynamics(&self) -> &Dynamics {
        &self.dynamics
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static ALLOCATOR: cell_shared::alloc::Counting = cell_shared::alloc::Counting;

    fn allocations() -> u64 {
        cell_shared::alloc::thread_allocations()
    }

    fn config() -> CellConfig {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/cell.toml"
        ))
        .unwrap();
        CellConfig::parse(&text, std::path::Path::new("cell.toml")).unwrap()
    }

    fn frictionless() -> CellConfig {
        let mut cfg = config();
        cfg.motor.coulomb_friction_nm = 0.0;
        cfg.motor.viscous_friction_nm_s_rad = 0.0;
        cfg
    }

    /// A stiff PD loop on the true state around `theta0`, plus gravity
    /// compensation: lets tests push current through the motors without the
    /// arms running away.
    fn hold(plant: &Plant, theta0: [f64; 3]) -> [f64; 3] {
        let (kp_a_rad, kd_a_s_rad) = (4.0, 0.03);
        let (t, v, g) = (
            plant.theta_rad(),
            plant.dtheta_rad_s(),
            plant.holding_current_a(theta0),
        );
        [0, 1, 2].map(|k| g[k] + kp_a_rad * (theta0[k] - t[k]) - kd_a_s_rad * v[k])
    }

    /// +-1 at 500 Hz (20 ticks per half-wave at 20 kHz), starting mid half-wave
    /// so the velocity it causes swings about zero instead of drifting.
    fn square_wave(tick: usize) -> f64 {
        if ((tick + 10) / 20).is_multiple_of(2) {
            1.0
        } else {
            -1.0
        }
    }

    /// The realistic plant, config/robot.toml over config/cell.toml.
    fn robot() -> CellConfig {
        CellConfig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/robot.toml"
        )))
        .unwrap()
    }

    /// Zero crossings (upward) of a sampled signal, linearly interpolated [s].
    fn upward_crossings(samples: &[f64], dt_s: f64) -> Vec<f64> {
        samples
            .windows(2)
            .enumerate()
            .filter(|(_, w)| w[0] < 0.0 && w[1] >= 0.0)
            .map(|(k, w)| (k as f64 + w[0] / (w[0] - w[1])) * dt_s)
            .collect()
    }

    fn mean_period(crossings: &[f64]) -> f64 {
        (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64
    }

    /// FNV-1a over the bits of everything the plant shows, tick by tick, for a
    /// run that moves, sticks, reverses and brakes.
    fn digest(cfg: &CellConfig) -> u64 {
        let mut plant = Plant::new(cfg).unwrap();
        trace(&mut plant, cfg)
    }

    fn trace(plant: &mut Plant, cfg: &CellConfig) -> u64 {
        plant.set_enabled(true);
        let theta0 = plant.theta_rad();
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        let mut eat = |x: u64| {
            for b in x.to_le_bytes() {
                h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
            }
        };
        for tick in 0..4000 {
            if tick == 3000 {
                plant.set_enabled(false);
            }
            let sign = square_wave(tick);
            let hold = hold(plant, theta0);
            plant.step(hold.map(|x| x + sign * 0.3), cfg.period_s());
            for k in 0..3 {
                eat(plant.theta_rad()[k].to_bits());
                eat(plant.dtheta_rad_s()[k].to_bits());
                eat(plant.position_m()[k].to_bits());
                eat(plant.current_a()[k].to_bits());
                eat(plant.encoder_counts()[k] as u64);
            }
        }
        h
    }

    /// What the rigid, ideal plant computed before the imperfections existed
    /// (taken from that code, x86-64 Linux): switching them all off must give
    /// exactly it.
    const IDEAL_DIGEST: u64 = 0x8e29_d145_967e_6cbd;

    #[test]
    fn ideal_plant_is_bit_identical_to_the_rigid_model() {
        assert_eq!(digest(&config()), IDEAL_DIGEST, "{:#x}", digest(&config()));
    }

    /// Each imperfection's off value removes it, whatever its other settings
    /// say; and robot.toml with every one off is the ideal plant.
    #[test]
    fn every_imperfection_switches_off_on_its_own() {
        let mut cfg = config();
        let im = &mut cfg.imperfections;
        im.cogging_periods_per_rev = 13;
        im.encoder_eccentricity_phase_rad = 1.3;
        im.noise_seed = 99;
        assert_eq!(digest(&cfg), IDEAL_DIGEST);
        let mut cfg = robot();
        let im = &mut cfg.imperfections;
        im.backlash_rad = 0.0;
        im.joint_stiffness_n_m_rad = 0.0;
        im.joint_damping_n_m_s_rad = 0.0;
        im.encoder_eccentricity_rad = 0.0;
        im.current_noise_std_a = 0.0;
        im.current_offset_a = [0.0; 3];
        im.cogging_torque_n_m = 0.0;
        im.plant_mass_factor = 1.0;
        im.plant_rotor_inertia_factor = 1.0;
        im.plant_torque_constant_factor = 1.0;
        assert_eq!(digest(&cfg), IDEAL_DIGEST);
        // And each one on alone changes the plant.
        let base = cfg.clone();
        let on: [fn(&mut CellConfig); 7] = [
            |c| c.imperfections.joint_stiffness_n_m_rad = 10.0,
            |c| c.imperfections.encoder_eccentricity_rad = 2e-3,
            |c| c.imperfections.current_noise_std_a = 0.005,
            |c| c.imperfections.current_offset_a = [0.0, 0.001, 0.0],
            |c| c.imperfections.cogging_torque_n_m = 1e-5,
            |c| c.imperfections.plant_mass_factor = 1.1,
            |c| c.imperfections.plant_torque_constant_factor = 0.95,
        ];
        for (k, f) in on.iter().enumerate() {
            let mut c = base.clone();
            f(&mut c);
            assert_ne!(digest(&c), IDEAL_DIGEST, "item {k}");
        }
    }

    /// Lockstep needs the realistic plant deterministic, and a reset must
    /// replay a run exactly (noise included).
    #[test]
    fn robot_plant_is_deterministic_across_resets() {
        let cfg = robot();
        let mut plant = Plant::new(&cfg).unwrap();
        let first = trace(&mut plant, &cfg);
        assert_eq!(first, digest(&cfg));
        plant.clear_fault();
        plant.reset();
        assert_eq!(trace(&mut plant, &cfg), first);
        assert_ne!(first, IDEAL_DIGEST);
    }

    #[test]
    fn robot_plant_rests_at_home_with_the_joints_wound_up() {
        let cfg = robot();
        let mut plant = Plant::new(&cfg).unwrap();
        let joint = plant.dynamics().params().joint.unwrap();
        let arm0 = plant.arm_theta_rad();
        let g = plant
            .dynamics()
            .gravity_torque_nm(&Vector3::from(arm0))
            .unwrap();
        // The arm hangs on the upper flank of the band (theta positive down).
        for k in 0..3 {
            let d = plant.theta_rad()[k] - arm0[k];
            assert!(
                (joint.torque_nm(d, 0.0) + g[k]).abs() < 1e-12 * g[k].abs(),
                "{k}"
            );
            assert!(d < -joint.half_backlash_rad, "{d}");
        }
        // Brakes on: it stays (to rounding), and the pose is the configured home.
        for _ in 0..2000 {
            plant.step([0.0; 3], cfg.period_s());
        }
        let moved = (Vector3::from(plant.arm_theta_rad()) - Vector3::from(arm0)).amax();
        assert!(moved < 1e-12, "{moved}");
        let off = (Vector3::from(plant.position_m()) - Vector3::from(cfg.geometry.home_m)).norm();
        assert!(off < 1e-12, "{off}");
        let m = plant.dynamics().mass_matrix(&Vector3::from(arm0)).unwrap();
        let q = plant.dynamics().params();
        let sym = (m.sum() / 3.0 - q.lumped.motor_inertia_kg_m2) / 1.0;
        println!(
            "robot plant: wind-up at home {:.3e} rad beyond the flank; arm-side inertia of the \
             symmetric mode {sym:.3e} kg m^2, gear-output inertia {:.3e} kg m^2; joint modes: \
             motor held {:.0} Hz, free {:.0} Hz",
            g[0] / joint.stiffness_n_m_rad,
            q.lumped.motor_inertia_kg_m2,
            (joint.stiffness_n_m_rad / sym).sqrt() / std::f64::consts::TAU,
            (joint.stiffness_n_m_rad * (1.0 / sym + 1.0 / q.lumped.motor_inertia_kg_m2)).sqrt()
                / std::f64::consts::TAU,
        );
    }

    /// No gravity and no friction: the gear output driven slowly from one
    /// flank must turn through the whole band before the arm moves.
    #[test]
    fn backlash_dead_band_is_the_configured_one() {
        let mut cfg = robot();
        cfg.masses.gravity_m_s2 = 0.0;
        cfg.motor.coulomb_friction_nm = 0.0;
        cfg.motor.viscous_friction_nm_s_rad = 0.0;
        cfg.imperfections.cogging_torque_n_m = 0.0;
        // A 1 mA push: the measurement's offset would outweigh it.
        cfg.imperfections.current_noise_std_a = 0.0;
        cfg.imperfections.current_offset_a = [0.0; 3];
        let band_rad = cfg.imperfections.backlash_rad;
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        // Without gravity home sits in the middle of the band.
        let arm0 = plant.arm_theta_rad();
        assert_eq!(plant.theta_rad(), arm0);
        // Onto the lower flank, at rest.
        let start = Vector3::from(arm0).add_scalar(-band_rad / 2.0);
        plant.state = State::at_rest(start);
        plant.set_enabled(true);
        let (mut travel_rad, mut per_tick_rad) = (0.0f64, 0.0f64);
        for _ in 0..5000 {
            let before = plant.theta_rad()[0];
            plant.step([0.001; 3], dt);
            per_tick_rad = plant.theta_rad()[0] - before;
            if (plant.arm_theta_rad()[0] - arm0[0]).abs() > 1e-9 {
                travel_rad = plant.theta_rad()[0] - start[0];
                break;
            }
        }
        assert_eq!(plant.fault(), Fault::None);
        println!(
            "dead band: gear output turned {travel_rad:.5e} rad before the arm moved \
             (configured {band_rad:.5e} rad, {per_tick_rad:.2e} rad a tick)"
        );
        assert!(
            travel_rad >= band_rad - per_tick_rad && travel_rad <= band_rad + 3.0 * per_tick_rad,
            "{travel_rad} vs {band_rad}"
        );
        assert!(per_tick_rad < 0.02 * band_rad);
    }

    /// Brakes on (gear outputs held), no gravity, no damping, no band: the
    /// arms swing on the joint springs at sqrt(k/J)/(2 pi), J the arm-side
    /// inertia of the mode (all three arms together: at the symmetric home
    /// that is an eigenvector of the mass matrix).
    #[test]
    fn compliance_natural_frequency_is_sqrt_k_over_j() {
        let mut cfg = robot();
        cfg.masses.gravity_m_s2 = 0.0;
        cfg.imperfections.backlash_rad = 0.0;
        cfg.imperfections.joint_damping_n_m_s_rad = 0.0;
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        assert!(!plant.enabled());
        let home = Vector3::from(plant.arm_theta_rad());
        plant.arm = Some(State::at_rest(home.add_scalar(1e-4)));
        let mut x = Vec::new();
        for _ in 0..(0.2 / dt) as usize {
            plant.step([0.0; 3], dt);
            x.push(plant.arm_theta_rad()[0] - home[0]);
            assert_eq!(plant.theta_rad(), <[f64; 3]>::from(home), "the brake holds");
        }
        let q = plant.dynamics().params();
        let m = plant.dynamics().mass_matrix(&home).unwrap();
        let j_arm = m.sum() / 3.0 - q.lumped.motor_inertia_kg_m2;
        let want_hz =
            (cfg.imperfections.joint_stiffness_n_m_rad / j_arm).sqrt() / std::f64::consts::TAU;
        let got_hz = 1.0 / mean_period(&upward_crossings(&x, dt));
        println!("joint mode, gear held: {got_hz:.3} Hz measured, {want_hz:.3} Hz from sqrt(k/J)");
        assert!((got_hz - want_hz).abs() < 2e-3 * want_hz);
        // Undamped: the amplitude stays.
        let late = x[x.len() - 400..]
            .iter()
            .fold(0.0f64, |a, v| a.max(v.abs()));
        assert!((late - 1e-4).abs() < 1e-6, "{late}");
    }

    #[test]
    fn current_noise_has_the_configured_statistics_and_replays() {
        let cfg = robot();
        let im = &cfg.imperfections;
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        let n = 100_000;
        let mut samples = vec![[0.0; 3]; n];
        for s in samples.iter_mut() {
            plant.step([0.0; 3], dt);
            *s = plant.current_a();
            assert_eq!(plant.true_current_a(), [0.0; 3]);
        }
        for k in 0..3 {
            let mean = samples.iter().map(|s| s[k]).sum::<f64>() / n as f64;
            let var = samples.iter().map(|s| (s[k] - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let std = var.sqrt();
            println!(
                "drive {k}: mean {mean:.3e} A (offset {:.3e}), std {std:.4e} A (configured {:.4e})",
                im.current_offset_a[k], im.current_noise_std_a
            );
            // Four standard errors of each estimate.
            let sigma = im.current_noise_std_a;
            assert!((mean - im.current_offset_a[k]).abs() < 4.0 * sigma / (n as f64).sqrt());
            assert!((std - sigma).abs() < 4.0 * sigma / (2.0 * n as f64).sqrt());
        }
        plant.reset();
        for s in samples.iter().take(1000) {
            plant.step([0.0; 3], dt);
            assert_eq!(plant.current_a().map(f64::to_bits), s.map(f64::to_bits));
        }
    }

    /// The drives regulate what they measure: an offset moves the true current
    /// by minus the offset, and noise reaches the true current through the
    /// current loop's lag.
    #[test]
    fn current_error_reaches_the_true_current_through_the_loop() {
        let mut cfg = robot();
        cfg.imperfections.backlash_rad = 0.0;
        cfg.imperfections.joint_stiffness_n_m_rad = 0.0;
        let im = cfg.imperfections.clone();
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        let hold = plant.holding_current_a(plant.theta_rad());
        let n = 20_000;
        let (mut truth, mut measured) = ([0.0; 3], [0.0; 3]);
        let mut wander: [f64; 3] = [0.0; 3];
        for tick in 0..n {
            plant.step(hold, dt);
            if tick < n / 2 {
                continue;
            }
            for k in 0..3 {
                let t = plant.true_current_a()[k];
                truth[k] += t / (n / 2) as f64;
                measured[k] += plant.current_a()[k] / (n / 2) as f64;
                wander[k] = wander[k].max((t - (hold[k] - im.current_offset_a[k])).abs());
            }
        }
        let sigma = im.current_noise_std_a;
        for k in 0..3 {
            println!(
                "drive {k}: set-point {:.5} A, true mean {:.5} A, measured mean {:.5} A, \
                 largest true deviation {:.2e} A",
                hold[k], truth[k], measured[k], wander[k]
            );
            let tol = 1e-4;
            assert!((truth[k] - (hold[k] - im.current_offset_a[k])).abs() < tol);
            assert!((measured[k] - hold[k]).abs() < tol);
            // Noise moves the true current, less than it moves the measurement
            // (the loop's lag filters it).
            assert!(
                wander[k] > 0.1 * sigma && wander[k] < 6.0 * sigma,
                "{wander:?}"
            );
        }
    }

    /// A fine encoder so the counts show the eccentricity, not the grid.
    #[test]
    fn encoder_eccentricity_repeats_once_per_motor_revolution() {
        let mut cfg = robot();
        cfg.encoder.counts_per_rev = 1_000_000_000;
        let count_rad = std::f64::consts::TAU / cfg.encoder.counts_per_rev as f64;
        let n = cfg.motor.gear_ratio;
        let amp_rad = cfg.imperfections.encoder_eccentricity_rad / n;
        let motor_rev_rad = std::f64::consts::TAU / n;
        let mut plant = Plant::new(&cfg).unwrap();
        let theta0 = plant.theta_rad()[0];
        let steps = 20_000;
        let step_rad = 3.0 * motor_rev_rad / steps as f64;
        let error: Vec<f64> = (0..steps)
            .map(|k| {
                let t = theta0 + k as f64 * step_rad;
                plant.state.theta_rad = Vector3::new(t, t, t);
                plant.encoder_counts()[0] as f64 * count_rad - t
            })
            .collect();
        // Floor: the error sits within one count below the eccentricity.
        let peak = error.iter().fold(0.0f64, |a, e| a.max(e.abs()));
        let period_rad = mean_period(&upward_crossings(&error, step_rad));
        println!(
            "eccentricity: peak {peak:.4e} rad (configured {amp_rad:.4e} at the output), period \
             {period_rad:.5e} rad (one motor revolution {motor_rev_rad:.5e})"
        );
        assert!((peak - amp_rad).abs() < 2.0 * count_rad + 1e-4 * amp_rad);
        assert!((period_rad - motor_rev_rad).abs() < 1e-4 * motor_rev_rad);
        let per_rev = (motor_rev_rad / step_rad).round() as usize;
        for k in 0..steps - per_rev {
            // The same a motor revolution later, to the grid and the sweep's rounding.
            let shifted = (error[k + per_rev] - error[k]).abs();
            assert!(shifted < 0.02 * amp_rad, "{k}: {shifted}");
        }
    }

    #[test]
    fn numbers_for_the_config() {
        let cfg = config();
        let plant = Plant::new(&cfg).unwrap();
        let hold = plant.holding_current_a(plant.theta_rad());
        println!(
            "home {:?} m, theta {:?} rad; holding current {:?} A; nominal rotor inertia {:.4e} kg m^2 \
             (config controller.nominal_inertia_kg_m2 = {:e})",
            plant.position_m(),
            plant.theta_rad(),
            hold,
            plant.nominal_rotor_inertia_kg_m2(),
            cfg.controller.nominal_inertia_kg_m2
        );
        // Cost of a tick (informative; run with --release for real numbers).
        let mut moving = plant.clone();
        moving.set_enabled(true);
        let started = std::time::Instant::now();
        for k in 0..2000 {
            moving.step([if k % 40 < 20 { 0.3 } else { -0.3 }; 3], cfg.period_s());
        }
        let per_tick_s = started.elapsed().as_secs_f64() / 2000.0;
        println!("Plant::step: {:.2} us per tick", per_tick_s * 1e6);
        let m = plant
            .dynamics()
            .mass_matrix(&Vector3::from(plant.theta_rad()))
            .unwrap();
        let n2 = cfg.motor.gear_ratio.powi(2);
        assert!((plant.nominal_rotor_inertia_kg_m2() - m[(0, 0)] / n2).abs() < 1e-20);
        assert!(plant.nominal_rotor_inertia_kg_m2() > cfg.motor.rotor_inertia_kg_m2);
    }

    #[test]
    fn holding_current_is_the_analytic_gravity_torque() {
        let cfg = config();
        let plant = Plant::new(&cfg).unwrap();
        let theta = plant.theta_rad();
        let (g, m, mo, geo) = (
            cfg.masses.gravity_m_s2,
            &cfg.masses,
            &cfg.motor,
            &cfg.geometry,
        );
        // Arm: rod CoM at L/2, elbow mass (with its forearm share) at L.
        let elbow = m.elbow_kg + m.forearm_elbow_fraction * m.forearm_pair_kg;
        let arm =
            g * theta[0].cos() * (m.upper_arm_kg * geo.upper_arm_m / 2.0 + elbow * geo.upper_arm_m);
        // Plate: virtual work of its weight under a symmetric arm motion, which
        // each of the three (symmetric) arms carries a third of.
        let plate_kg =
            m.plate_kg + m.payload_kg + 3.0 * (1.0 - m.forearm_elbow_fraction) * m.forearm_pair_kg;
        let d = plant.dynamics().delta();
        let z = |t: f64| d.forward(&Vector3::from(theta).add_scalar(t)).unwrap().z;
        let dz_dtheta = (z(1e-6) - z(-1e-6)) / 2e-6;
        let plate = -plate_kg * g * dz_dtheta / 3.0;
        let want = -(arm + plate) / (mo.torque_constant_nm_a * mo.gear_ratio);
        let got = plant.holding_current_a(theta);
        println!(
            "static holding current at home: {got:?} A (arm {arm:.4e} N m, plate {plate:.4e} N m)"
        );
        for (k, i) in got.iter().enumerate() {
            assert!((i - want).abs() < 1e-8 * want.abs(), "{k}: {i} vs {want}");
            assert!(*i < 0.0);
        }
        // It is an equilibrium of the dynamics, not only a number.
        let per_amp = plant.dynamics().params().torque_per_current_nm_a;
        let still = State::at_rest(Vector3::from(theta));
        let a = Dynamics::new(&frictionless())
            .acceleration(&still, &(Vector3::from(got) * per_amp))
            .unwrap();
        assert!(a.amax() < 1e-9, "{a}");
        // Off home too.
        let off = [theta[0] + 0.2, theta[1] - 0.1, theta[2] + 0.05];
        let got = plant.holding_current_a(off);
        let a = Dynamics::new(&frictionless())
            .acceleration(
                &State::at_rest(Vector3::from(off)),
                &(Vector3::from(got) * per_amp),
            )
            .unwrap();
        assert!(a.amax() < 1e-9, "{a}");
    }

    #[test]
    fn holding_current_holds_with_friction_on() {
        let cfg = config();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        let theta0 = plant.theta_rad();
        let hold = plant.holding_current_a(theta0);
        for _ in 0..10_000 {
            plant.step(hold, cfg.period_s());
        }
        assert_eq!(plant.theta_rad(), theta0);
        assert_eq!(plant.dtheta_rad_s(), [0.0; 3]);
        assert_eq!(plant.fault(), Fault::None);
        // Stiction: up to the Coulomb level more current still holds, beyond it
        // the arm moves.
        let per_amp = plant.dynamics().params().torque_per_current_nm_a;
        let breakaway_a = plant.dynamics().params().coulomb_nm / per_amp;
        let push = [hold[0] + 0.9 * breakaway_a, hold[1], hold[2]];
        for _ in 0..2_000 {
            plant.step(push, cfg.period_s());
        }
        assert_eq!(plant.theta_rad(), theta0);
        let push = [hold[0] + 1.2 * breakaway_a, hold[1], hold[2]];
        for _ in 0..2_000 {
            plant.step(push, cfg.period_s());
        }
        assert!(plant.theta_rad()[0] > theta0[0], "{:?}", plant.theta_rad());
    }

    #[test]
    fn energy_is_conserved_without_friction() {
        // Let go from 1.2 rad down, the arms swing to about 2.3 rad: past the
        // shipped theta_max (the equilibrium, ~1.74 rad, lies beyond it) and
        // through the stretched pose at the bottom of the workspace (an inverse
        // singularity, harmless to the dynamics since J stays finite there).
        // So this copy of the config opens the range.
        let mut cfg = frictionless();
        cfg.geometry.theta_max_rad = 2.6;
        let mut plant = Plant::new(&cfg).unwrap();
        let start = plant
            .dynamics()
            .delta()
            .inverse(&Vector3::new(0.004, -0.003, -0.07))
            .unwrap();
        plant.state = State::at_rest(start);
        plant.set_enabled(true);
        let e0 = plant.energy_j();
        let (mut worst, mut kinetic_max) = (0.0f64, 0.0f64);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let potential0 = e0;
        let ticks = (1.0 / cfg.period_s()).round() as usize;
        for _ in 0..ticks {
            plant.step([0.0; 3], cfg.period_s());
            assert_eq!(
                plant.fault(),
                Fault::None,
                "{:?} {:?}",
                plant.theta_rad(),
                plant.kinematic_error()
            );
            worst = worst.max((plant.energy_j() - e0).abs());
            let s = State {
                theta_rad: plant.theta_rad().into(),
                dtheta_rad_s: plant.dtheta_rad_s().into(),
            };
            let m = plant.dynamics().mass_matrix(&s.theta_rad).unwrap();
            kinetic_max = kinetic_max.max(0.5 * s.dtheta_rad_s.dot(&(m * s.dtheta_rad_s)));
            lo = lo.min(plant.theta_rad()[0]);
            hi = hi.max(plant.theta_rad()[0]);
        }
        println!(
            "1 s frictionless fall: E0 {potential0:.6e} J, max kinetic {kinetic_max:.4e} J, \
             max |E - E0| {worst:.3e} J ({:.2e} of the kinetic peak); theta0 in [{lo:.4}, {hi:.4}] rad",
            worst / kinetic_max
        );
        assert!(kinetic_max > 1e-4, "it did fall");
        assert!(worst < 1e-9 * kinetic_max, "energy drift {worst:e} J");
    }

    #[test]
    fn encoder_counts_are_whole_hundredths_of_a_degree() {
        let cfg = config();
        let mut plant = Plant::new(&cfg).unwrap();
        let count_rad = std::f64::consts::TAU / cfg.encoder.counts_per_rev as f64;
        let count_deg = 360.0 / cfg.encoder.counts_per_rev as f64;
        assert!((count_deg - 0.01).abs() < 1e-15);
        for theta in [
            0.0,
            1e-9,
            -1e-9,
            0.5,
            -0.5,
            1.234_567,
            -1.1999,
            0.01f64.to_radians() * 1234.5,
        ] {
            plant.state.theta_rad = Vector3::new(theta, -theta, theta / 3.0);
            let c = plant.encoder_counts();
            for (k, t) in [theta, -theta, theta / 3.0].iter().enumerate() {
                // Floor: the count names the grid line at or below the angle.
                let below = c[k] as f64 * count_rad;
                assert!(
                    below <= *t && *t < below + count_rad,
                    "{t} rad -> {} counts",
                    c[k]
                );
                let deg = c[k] as f64 * count_deg;
                assert!(
                    (deg - (t.to_degrees() / 0.01).floor() * 0.01).abs() < 1e-9,
                    "{t}: {deg} deg"
                );
            }
        }
        assert_eq!(
            plant.encoder_counts()[1],
            -((0.01f64.to_radians() * 1234.5) / count_rad).floor() as i64 - 1
        );
        // While falling, every reading is a whole count below the true angle.
        let mut plant = Plant::new(&frictionless()).unwrap();
        plant.set_enabled(true);
        for _ in 0..2000 {
            plant.step([0.0; 3], cfg.period_s());
            for (c, t) in plant.encoder_counts().iter().zip(plant.theta_rad()) {
                let below = *c as f64 * count_rad;
                assert!(below <= t && t < below + count_rad);
            }
        }
    }

    #[test]
    fn i2t_faults_under_sustained_overcurrent() {
        let cfg = config();
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        let theta0 = plant.theta_rad();
        // 2.5x the continuous current as a 500 Hz square wave on top of a
        // position hold; the hold keeps the arms near home.
        let amp = 2.5 * cfg.drive.continuous_current_a;
        let mut t = 0.0;
        let mut tick = 0usize;
        while plant.fault() == Fault::None && t < 2.0 {
            let sign = square_wave(tick);
            let h = hold(&plant, theta0);
            plant.step(h.map(|x| x + sign * amp), dt);
            t += dt;
            tick += 1;
        }
        assert_eq!(
            plant.fault(),
            Fault::I2t,
            "after {t} s, i2t {:?}",
            plant.i2t_fraction()
        );
        // Each 1 ms half-wave loses about 2 tau_current of amp^2 to the current
        // loop's edges; with that mean square x(t) = ms (1 - exp(-t/tau))
        // reaches ic^2 at -tau ln(1 - ic^2/ms).
        let ms = amp * amp * (1.0 - 2.0 * cfg.drive.current_time_constant_s / 1e-3);
        let ic2 = cfg.drive.continuous_current_a.powi(2);
        let expect = -cfg.drive.i2t_time_constant_s * (1.0 - ic2 / ms).ln();
        assert!(
            (t - expect).abs() < 0.1 * expect,
            "tripped after {t} s, about {expect} s expected"
        );
        assert!(!plant.enabled());
        let frozen = plant.theta_rad();
        plant.set_enabled(true);
        assert!(!plant.enabled(), "enable must be refused while faulted");
        for _ in 0..100 {
            plant.step([1.0; 3], dt);
        }
        assert_eq!(
            (plant.theta_rad(), plant.dtheta_rad_s()),
            (frozen, [0.0; 3])
        );
        assert!(plant.current_a().iter().all(|i| i.abs() < 1e-6));
        plant.clear_fault();
        plant.set_enabled(true);
        assert!(plant.enabled());
    }

    #[test]
    fn i2t_does_not_fault_at_continuous_current() {
        // A short thermal time constant so ten of them fit in a quick test.
        let mut cfg = config();
        cfg.drive.i2t_time_constant_s = 0.2;
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        let theta0 = plant.theta_rad();
        let amp = cfg.drive.continuous_current_a;
        for tick in 0..(10.0 * cfg.drive.i2t_time_constant_s / dt) as usize {
            let sign = square_wave(tick);
            let h = hold(&plant, theta0);
            plant.step(h.map(|x| x + sign * amp), dt);
        }
        assert_eq!(plant.fault(), Fault::None, "i2t {:?}", plant.i2t_fraction());
        let f = plant.i2t_fraction();
        // The current loop's edges take about 20 % off the command's mean square.
        assert!(f.iter().all(|&x| x > 0.7 && x < 1.0), "{f:?}");
    }

    #[test]
    fn disabled_drives_brake_the_joints() {
        let cfg = config();
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        assert!(!plant.enabled());
        let home = plant.theta_rad();
        for _ in 0..1000 {
            plant.step([1.0, -1.0, 0.5], dt);
        }
        assert_eq!(
            (plant.theta_rad(), plant.dtheta_rad_s(), plant.current_a()),
            (home, [0.0; 3], [0.0; 3])
        );
        // Moving, then disabled: stops dead and stays.
        plant.set_enabled(true);
        for _ in 0..100 {
            plant.step([0.2, 0.2, 0.2], dt);
        }
        assert!(plant.dtheta_rad_s().iter().all(|&v| v > 0.0));
        plant.set_enabled(false);
        assert_eq!(plant.dtheta_rad_s(), [0.0; 3]);
        let frozen = plant.theta_rad();
        for _ in 0..1000 {
            plant.step([0.2, 0.2, 0.2], dt);
        }
        assert_eq!(
            (plant.theta_rad(), plant.dtheta_rad_s()),
            (frozen, [0.0; 3])
        );
        assert!(plant.current_a().iter().all(|i| i.abs() < 1e-12));
        assert!(!plant.clamped());
        // Reset: home, at rest, cold, still disabled.
        plant.reset();
        assert_eq!(
            (plant.theta_rad(), plant.dtheta_rad_s(), plant.current_a()),
            (home, [0.0; 3], [0.0; 3])
        );
        assert!(!plant.enabled());
        plant.set_enabled(true);
        plant.step([9.0; 3], dt);
        assert!(plant.clamped());
        plant.reset();
        assert!(plant.enabled() && plant.i2t_fraction() == [0.0; 3]);
        assert!(
            (Vector3::from(plant.position_m()) - Vector3::from(cfg.geometry.home_m)).norm() < 1e-15
        );
    }

    #[test]
    fn joint_limit_faults_and_can_be_driven_back() {
        let cfg = config();
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        let (mut ticks, mut speed_rad_s) = (0, 0.0f64);
        while plant.fault() == Fault::None && ticks < 20_000 {
            speed_rad_s = speed_rad_s.max(plant.dtheta_rad_s()[0].abs());
            plant.step([-0.3, 0.0, 0.0], dt);
            ticks += 1;
        }
        assert_eq!(plant.fault(), Fault::JointLimit, "{:?}", plant.theta_rad());
        // Braked at the last pose inside the range, within a substep of the limit.
        let t0 = plant.theta_rad()[0];
        let substep_rad = speed_rad_s * dt / cfg.plant.substeps as f64;
        assert!(
            t0 >= cfg.geometry.theta_min_rad && t0 < cfg.geometry.theta_min_rad + substep_rad,
            "{t0}, a substep {substep_rad} rad"
        );
        assert!(!plant.enabled() && plant.dtheta_rad_s() == [0.0; 3]);
        // Braked while the operator looks: the current dies away.
        for _ in 0..100 {
            plant.step([-0.3, 0.0, 0.0], dt);
        }
        assert!(plant.current_a()[0].abs() < 1e-6);
        plant.clear_fault();
        plant.set_enabled(true);
        for k in 0..200 {
            plant.step([0.3, 0.0, 0.0], dt);
            assert_eq!(
                plant.fault(),
                Fault::None,
                "tick {k}: {:?} {:?} {:?}",
                plant.theta_rad(),
                plant.dtheta_rad_s(),
                plant.kinematic_error()
            );
        }
        assert!(plant.theta_rad()[0] > cfg.geometry.theta_min_rad);
    }

    #[test]
    fn bad_home_is_refused() {
        let mut cfg = config();
        cfg.geometry.home_m = [0.0, 0.0, -0.2];
        assert!(matches!(
            Plant::new(&cfg),
            Err(PlantError::HomeUnreachable { .. })
        ));
        let mut cfg = config();
        cfg.geometry.theta_max_rad = 0.1;
        let e = Plant::new(&cfg).unwrap_err();
        assert!(matches!(e, PlantError::HomeOutsideJointRange { .. }));
        assert!(e.to_string().contains("home_m"), "{e}");
    }

    #[test]
    fn step_does_not_allocate() {
        let cfg = config();
        let dt = cfg.period_s();
        let mut plant = Plant::new(&cfg).unwrap();
        plant.set_enabled(true);
        plant.step([0.0; 3], dt);
        let theta0 = plant.theta_rad();
        let before = allocations();
        for tick in 0..2000 {
            let sign = square_wave(tick);
            let h = hold(&plant, theta0);
            plant.step(h.map(|x| x + sign * 0.3), dt);
            let _ = (
                plant.encoder_counts(),
                plant.position_m(),
                plant.current_a(),
                plant.energy_j(),
            );
        }
        let d = plant.dynamics().delta();
        let (t, p) = (
            Vector3::from(plant.theta_rad()),
            Vector3::from(plant.position_m()),
        );
        let _ = (
            d.forward(&t),
            d.jacobian(&t, &p),
            d.bias_acceleration(&t, &Vector3::new(1.0, 2.0, 3.0), &p),
        );
        assert_eq!(allocations() - before, 0);
        assert_eq!(plant.fault(), Fault::None);
    }
}
