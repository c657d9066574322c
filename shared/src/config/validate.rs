//! The second stage of loading: every numeric key against its range, then
//! what no single key's range can say.

use super::{listen_problem, AccessRule, CellConfig, ConfigError};
use std::path::Path;

impl CellConfig {
    pub(super) fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let c = Checker { path };
        for rule in RULES {
            c.check(rule, self)?;
        }
        self.check_relations(&c)
    }

    /// What no single key's range can say.
    fn check_relations(&self, c: &Checker) -> Result<(), ConfigError> {
        self.check_geometry(c)?;
        self.check_drive(c)?;
        self.check_controller(c)?;
        self.check_handover(c)?;
        self.check_imperfections(c)?;
        self.check_feed(c)?;
        self.check_bridge(c)
    }

    /// The arms can reach and turn.
    fn check_geometry(&self, c: &Checker) -> Result<(), ConfigError> {
        let g = &self.geometry;
        if g.theta_min_rad >= g.theta_max_rad {
            return c.fail(
                "geometry.theta_max_rad",
                g.theta_max_rad,
                "must exceed theta_min_rad",
            );
        }
        if g.forearm_m
            <= g.upper_arm_m
                .min((g.base_radius_m - g.platform_radius_m).abs())
        {
            return c.fail(
                "geometry.forearm_m",
                g.forearm_m,
                "too short for this base and arm",
            );
        }
        Ok(())
    }

    /// The currents are ordered and the watchdog outlasts a tick.
    fn check_drive(&self, c: &Checker) -> Result<(), ConfigError> {
        let d = &self.drive;
        if d.continuous_current_a > d.peak_current_a {
            return c.fail(
                "drive.continuous_current_a",
                d.continuous_current_a,
                "exceeds peak_current_a",
            );
        }
        if (d.watchdog_timeout_ns as f64) < 2.0 * 1e9 / self.cell.tick_hz {
            return c.fail(
                "drive.watchdog_timeout_ns",
                d.watchdog_timeout_ns,
                "is shorter than two ticks",
            );
        }
        Ok(())
    }

    /// The observers and the lockstep wait suit the tick and the HAL.
    fn check_controller(&self, c: &Checker) -> Result<(), ConfigError> {
        let d = &self.drive;
        let k = &self.controller;
        // The controller waits for streamed reference inside its tick; the
        // HAL must not take that wait for a dead controller.
        if k.lockstep_reference_wait_ms * 2 > d.lockstep_timeout_ms {
            return c.fail(
                "controller.lockstep_reference_wait_ms",
                k.lockstep_reference_wait_ms,
                "must be at most half of drive.lockstep_timeout_ms: the HAL would fault the controller while it waits",
            );
        }
        if k.velocity_observer_rad_s <= k.dob_cutoff_rad_s / 2.0 {
            return c.fail(
                "controller.velocity_observer_rad_s",
                k.velocity_observer_rad_s,
                "must be well above dob_cutoff_rad_s / 2, or the two observers diverge",
            );
        }
        let nyquist = std::f64::consts::PI * self.cell.tick_hz;
        if k.velocity_observer_rad_s >= nyquist || k.dob_cutoff_rad_s >= nyquist {
            return c.fail(
                "controller.velocity_observer_rad_s",
                k.velocity_observer_rad_s,
                "above the Nyquist rate of cell.tick_hz",
            );
        }
        Ok(())
    }

    /// A controller handed back still accepts the job's reference.
    fn check_handover(&self, c: &Checker) -> Result<(), ConfigError> {
        let k = &self.controller;
        let h = &self.handover;
        if h.tracking_error_bound_rad > k.max_reference_step_rad / 2.0 {
            return c.fail(
                "handover.tracking_error_bound_rad",
                h.tracking_error_bound_rad,
                "must be at most half of controller.max_reference_step_rad: the controller handed back would refuse the job",
            );
        }
        // Lockstep holds the tick while it waits for a silent shadow; the live
        // controller, which gets no sample meanwhile, must not take that wait
        // for a lost HAL before the shadow is dropped.
        if h.shadow_timeout_ms * 2 > self.drive.lockstep_timeout_ms {
            return c.fail(
                "handover.shadow_timeout_ms",
                h.shadow_timeout_ms,
                "must be at most half of drive.lockstep_timeout_ms: the live controller would take the HAL for lost while it waits for a silent shadow",
            );
        }
        Ok(())
    }

    /// The default feed is one the drives may be asked for.
    fn check_feed(&self, c: &Checker) -> Result<(), ConfigError> {
        let s = &self.supervisor;
        if s.feed_m_s > s.max_feed_m_s {
            return c.fail(
                "supervisor.feed_m_s",
                s.feed_m_s,
                "exceeds supervisor.max_feed_m_s",
            );
        }
        Ok(())
    }

    /// Every endpoint is one the bridge may offer, each with one privilege.
    fn check_bridge(&self, c: &Checker) -> Result<(), ConfigError> {
        let b = &self.bridge;
        if b.listen.is_empty() && b.access.is_empty() {
            return c.fail(
                "bridge.listen",
                "[]",
                "needs at least one endpoint (here or in [[bridge.access]])",
            );
        }
        for (i, e) in b.listen.iter().enumerate() {
            if let Some(problem) = listen_problem(e, b.has_tls(), b.loopback_tcp) {
                return c.fail(&format!("bridge.listen[{i}]"), e, problem);
            }
        }
        for (i, r) in b.access.iter().enumerate() {
            self.check_access(c, i, r)?;
        }
        for (i, e) in b.connect.iter().enumerate() {
            if !e.contains('/') {
                return c.fail(
                    &format!("bridge.connect[{i}]"),
                    e,
                    "is not a zenoh endpoint such as tcp/127.0.0.1:7447",
                );
            }
        }
        Ok(())
    }

    /// One `[[bridge.access]]` rule, against `bridge.listen` and the rules before it.
    fn check_access(&self, c: &Checker, i: usize, r: &AccessRule) -> Result<(), ConfigError> {
        let b = &self.bridge;
        let key = |k: &str| format!("bridge.access[{i}].{k}");
        if r.listen == "local" {
            return c.fail(
                &key("listen"),
                &r.listen,
                "is the owner's socket of bridge.listen: give a socket path of its own \
                 (unixsock-stream//run/cell/watch.sock)",
            );
        }
        let has_tls = b.tls_names(&r.tls_root_ca).is_some();
        if let Some(problem) = listen_problem(&r.listen, has_tls, b.loopback_tcp) {
            return c.fail(&key("listen"), &r.listen, problem);
        }
        let taken = b
            .listen
            .iter()
            .chain(b.access[..i].iter().map(|r| &r.listen));
        if taken.into_iter().any(|e| *e == r.listen) {
            return c.fail(
                &key("listen"),
                &r.listen,
                "is already an endpoint of this bridge: one endpoint, one privilege",
            );
        }
        let unix = r.listen.starts_with("unixsock-stream/");
        if let Err(problem) = r.socket_users() {
            return c.fail(&key("who"), &r.who, problem);
        }
        if !unix && !r.who.is_empty() {
            return c.fail(
                &key("who"),
                &r.who,
                "applies to unixsock-stream/ endpoints only: a tls/ endpoint lets in who \
                 holds a certificate of its tls_root_ca",
            );
        }
        if !r.listen.starts_with("tls/") && !r.tls_root_ca.is_empty() {
            return c.fail(
                &key("tls_root_ca"),
                &r.tls_root_ca,
                "applies to tls/ endpoints only",
            );
        }
        Ok(())
    }

    /// The joint model must be one the plant can integrate.
    fn check_imperfections(&self, c: &Checker) -> Result<(), ConfigError> {
        let im = &self.imperfections;
        let rigid = im.joint_stiffness_n_m_rad == 0.0;
        if rigid && im.backlash_rad > 0.0 {
            return c.fail(
                "imperfections.backlash_rad",
                im.backlash_rad,
                "needs imperfections.joint_stiffness_n_m_rad > 0 (the stiffness is the contact law)",
            );
        }
        if rigid && im.joint_damping_n_m_s_rad > 0.0 {
            return c.fail(
                "imperfections.joint_damping_n_m_s_rad",
                im.joint_damping_n_m_s_rad,
                "needs imperfections.joint_stiffness_n_m_rad > 0",
            );
        }
        if !rigid {
            // No joint mode is faster than the gear output against the arm
            // without the plate's share, sqrt(k (1/J_gear + 1/J_link)); RK4 is
            // accurate to well under a percent per period below omega h = 0.5
            // (and unstable from 2.8).
            let n = self.motor.gear_ratio;
            let motor_kg_m2 =
                self.motor.rotor_inertia_kg_m2 * im.plant_rotor_inertia_factor * n * n;
            let (m, l) = (&self.masses, self.geometry.upper_arm_m);
            let link_kg_m2 = im.plant_mass_factor
                * (m.upper_arm_kg / 3.0
                    + m.elbow_kg
                    + m.forearm_elbow_fraction * m.forearm_pair_kg)
                * l
                * l;
            let omega_rad_s =
                (im.joint_stiffness_n_m_rad * (1.0 / motor_kg_m2 + 1.0 / link_kg_m2)).sqrt();
            let h_s = self.period_s() / self.plant.substeps.max(1) as f64;
            if omega_rad_s * h_s > 0.5 {
                return c.fail(
                    "imperfections.joint_stiffness_n_m_rad",
                    im.joint_stiffness_n_m_rad,
                    "makes a joint mode too fast for the integrator: raise plant.substeps",
                );
            }
        }
        Ok(())
    }
}

/// What a key's value must be.
#[derive(Clone, Copy)]
enum Must {
    Finite,
    Positive,
    NonNegative,
    Within(f64, f64),
}

/// One key's check: its name in the file, how to read it, what it must be.
pub(super) struct Rule {
    pub(super) key: &'static str,
    value: fn(&CellConfig) -> Vec<f64>,
    must: Must,
}

/// `rule!(section.key => Must)`: the key is written once, as its path.
macro_rules! rule {
    ($section:ident . $key:ident => $must:expr) => {
        Rule {
            key: concat!(stringify!($section), ".", stringify!($key)),
            value: |c| Values::of(&c.$section.$key),
            must: $must,
        }
    };
}

/// A key's value as numbers: one, or one per element of an array.
trait Values {
    fn of(&self) -> Vec<f64>;
}

impl Values for f64 {
    fn of(&self) -> Vec<f64> {
        vec![*self]
    }
}

impl Values for [f64; 3] {
    fn of(&self) -> Vec<f64> {
        self.to_vec()
    }
}

macro_rules! integer_values {
    ($($t:ty),*) => {$(
        impl Values for $t {
            fn of(&self) -> Vec<f64> {
                vec![*self as f64]
            }
        }
    )*};
}
integer_values!(u32, u64, i32);

use Must::*;

/// Every numeric key with its range, in the file's order.
pub(super) const RULES: &[Rule] = &[
    rule!(cell.tick_hz => Within(100.0, 100_000.0)),
    rule!(cell.lockstep_idle_hz => Within(0.0, 100_000.0)),
    rule!(geometry.base_radius_m => Positive),
    rule!(geometry.platform_radius_m => Positive),
    rule!(geometry.upper_arm_m => Positive),
    rule!(geometry.forearm_m => Positive),
    rule!(geometry.home_m => Finite),
    rule!(geometry.theta_min_rad => Finite),
    rule!(geometry.theta_max_rad => Finite),
    rule!(masses.upper_arm_kg => Positive),
    rule!(masses.elbow_kg => NonNegative),
    rule!(masses.forearm_pair_kg => Positive),
    rule!(masses.forearm_elbow_fraction => Within(0.0, 1.0)),
    rule!(masses.plate_kg => Positive),
    rule!(masses.payload_kg => NonNegative),
    rule!(masses.gravity_m_s2 => Within(0.0, 100.0)),
    rule!(motor.torque_constant_nm_a => Positive),
    rule!(motor.rotor_inertia_kg_m2 => Positive),
    rule!(motor.gear_ratio => Within(1.0, 10_000.0)),
    rule!(motor.coulomb_friction_nm => NonNegative),
    rule!(motor.viscous_friction_nm_s_rad => NonNegative),
    rule!(drive.current_time_constant_s => Positive),
    rule!(drive.peak_current_a => Positive),
    rule!(drive.continuous_current_a => Positive),
    rule!(drive.i2t_time_constant_s => Positive),
    rule!(drive.transport_delay_ticks => Within(1.0, 16.0)),
    rule!(drive.watchdog_timeout_ns => Within(1.0, 1e9)),
    rule!(drive.lockstep_timeout_ms => Within(1.0, 600_000.0)),
    rule!(encoder.counts_per_rev => Within(4.0, 1e9)),
    rule!(plant.substeps => Within(1.0, 1000.0)),
    rule!(imperfections.backlash_rad => Within(0.0, 0.1)),
    rule!(imperfections.joint_stiffness_n_m_rad => NonNegative),
    rule!(imperfections.joint_damping_n_m_s_rad => NonNegative),
    rule!(imperfections.encoder_eccentricity_rad => Within(0.0, 0.1)),
    rule!(imperfections.encoder_eccentricity_phase_rad => Finite),
    rule!(imperfections.current_noise_std_a => Within(0.0, 1.0)),
    rule!(imperfections.current_offset_a => Within(-1.0, 1.0)),
    rule!(imperfections.noise_seed => NonNegative),
    rule!(imperfections.cogging_torque_n_m => Within(0.0, 0.01)),
    rule!(imperfections.cogging_periods_per_rev => Within(1.0, 1000.0)),
    rule!(imperfections.plant_mass_factor => Within(0.5, 2.0)),
    rule!(imperfections.plant_rotor_inertia_factor => Within(0.5, 2.0)),
    rule!(imperfections.plant_torque_constant_factor => Within(0.5, 2.0)),
    rule!(controller.kp => Positive),
    rule!(controller.kv => Positive),
    rule!(controller.dob_cutoff_rad_s => Positive),
    rule!(controller.velocity_observer_rad_s => Positive),
    rule!(controller.nominal_inertia_kg_m2 => Positive),
    rule!(controller.nominal_torque_constant_nm_a => Positive),
    rule!(controller.cc_c => Positive),
    rule!(controller.cc_k => NonNegative),
    rule!(controller.cc_boundary_layer_m_s => NonNegative),
    rule!(controller.cc_min_curvature => Positive),
    rule!(controller.overrun_ns => Within(1.0, 1e9)),
    rule!(controller.lockstep_reference_wait_ms => Within(1.0, 600_000.0)),
    rule!(controller.hal_timeout_ms => Within(1.0, 600_000.0)),
    rule!(controller.max_reference_step_rad => Positive),
    rule!(controller.max_reference_speed_rad_s => Positive),
    rule!(controller.max_reference_accel_rad_s2 => Positive),
    rule!(realtime.fifo_priority => Within(0.0, 98.0)),
    rule!(realtime.loop_cpu => Within(-1.0, 1023.0)),
    rule!(realtime.loop_nice => Within(-20.0, 19.0)),
    rule!(realtime.helper_nice => Within(-20.0, 19.0)),
    rule!(realtime.spin_ns => Within(0.0, 1e7)),
    rule!(realtime.slice_ns => Within(0.0, 1e8)),
    rule!(realtime.session_nice => Within(-20.0, 19.0)),
    rule!(realtime.slip_after_ticks => Within(1.0, 1e6)),
    rule!(supervisor.feed_m_s => Positive),
    rule!(supervisor.spiral_center_m => Finite),
    rule!(supervisor.spiral_radius_m => Positive),
    rule!(supervisor.spiral_height_m => NonNegative),
    rule!(supervisor.spiral_turns => Positive),
    rule!(supervisor.approach_speed_m_s => Positive),
    rule!(supervisor.ramp_s => Positive),
    rule!(supervisor.offset_start_m => NonNegative),
    rule!(supervisor.max_feed_m_s => Positive),
    rule!(supervisor.min_inverse_condition => Within(1e-6, 1.0)),
    rule!(supervisor.current_margin => Within(0.01, 1.0)),
    rule!(handover.window_ms => Within(0.0, 3_600_000.0)),
    rule!(handover.max_missed_in_row => Within(1.0, 1e6)),
    rule!(handover.contour_error_bound_m => Within(1e-7, 1.0)),
    rule!(handover.tracking_error_bound_rad => Positive),
    rule!(handover.shadow_timeout_ms => Within(1.0, 600_000.0)),
    rule!(handover.snapshot_timeout_ms => Within(1.0, 600_000.0)),
    rule!(bridge.status_hz => Within(0.1, 1000.0)),
];

struct Checker<'a> {
    path: &'a Path,
}

impl Checker<'_> {
    fn fail(
        &self,
        key: &str,
        value: impl std::fmt::Display,
        problem: &'static str,
    ) -> Result<(), ConfigError> {
        Err(ConfigError::Invalid {
            path: self.path.to_owned(),
            key: key.to_string(),
            value: value.to_string(),
            problem,
        })
    }

    /// Applies one rule; an array's elements are named `key[i]`.
    fn check(&self, rule: &Rule, cfg: &CellConfig) -> Result<(), ConfigError> {
        let values = (rule.value)(cfg);
        for (i, v) in values.iter().enumerate() {
            let problem = match rule.must {
                _ if !v.is_finite() => Some("must be a finite number"),
                Finite => None,
                Positive if *v <= 0.0 => Some("must be positive"),
                NonNegative if *v < 0.0 => Some("must be zero or positive"),
                Within(lo, hi) if *v < lo || *v > hi => Some("is outside its allowed range"),
                _ => None,
            };
            if let Some(problem) = problem {
                let key = if values.len() > 1 {
                    format!("{}[{i}]", rule.key)
                } else {
                    rule.key.to_string()
                };
                return self.fail(&key, v, problem);
            }
        }
        Ok(())
    }
}
