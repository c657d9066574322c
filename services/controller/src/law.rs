//! The control laws: independent joint control (IJC) and the paper's contour
//! controller (CC), with the velocity and disturbance observers they share.
//!
//! Pure logic, called once per 20 kHz tick: no iceoryx2, no heap allocation and
//! no panic in [`ControlLaw::step`] (nalgebra fixed-size types only). Everything is SI;
//! joint quantities are rotor side (`q = N * theta`).
//!
//! # One tick ([`ControlLaw::step`])
//!
//! 1. **Velocity observer** (per joint, a discrete 2nd-order Luenberger observer
//!    in current-estimator form, both poles at `exp(-w_obs T)`). It is fed the
//!    nominal model's acceleration `Ktn/Mn * (iq_prev - idis_hat)` as an input:
//!    an observer on position alone lags the true velocity by about `2/w_obs`,
//!    and `Kv` times that lag costs tens of micrometres at 8 cm/s.
//! 2. **Disturbance observer** with cut-off `g`:
//!    `z = LPF_g(iq_prev + K dq_hat)`, `idis_hat = z - K dq_hat`, the LPF
//!    discretised exactly (pole `exp(-g T)`). `K` is the discrete equivalent of
//!    `g Mn/Ktn`, `(1 - a)/(a T) * Mn/Ktn` with `a = exp(-g T)`, chosen so that
//!    `idis_hat` is *exactly* the first-order filtered per-tick disturbance
//!    `iq_prev - Mn/Ktn * (dq_hat[k] - dq_hat[k-1]) / T` (3 % above `g Mn/Ktn`
//!    at g = 1200 rad/s, 20 kHz).
//! 3. **IJC**: `ddq_des = ddq_ref - Kp (q - q_ref) - Kv (dq_hat - dq_ref)`,
//!    `ijc = Mn/Ktn ddq_des + idis_hat`.
//! 4. **CC** (computed every tick, also under IJC: shadow mode): TNB frame `J`
//!    from the task reference (see [`tnb_frame`]), `x = FK(q/N)`, `e = x - x_ref`,
//!    `de = Jd dq_hat - v_ref` with `Jd = J_delta / N` (rotor rad/s to platform
//!    m/s at the measured pose), `s = J de + C J e`,
//!    `i_tnb = -k * sw(s)` and `cc_term = Jd^T J^T i_tnb` ([`contour_correction`]).
//! 5. `iq = ijc` under [`Law::Ijc`], `iq = ijc + cc_term` under [`Law::Cc`].
//!
//! `Mn` is the paper's constant (`nominal_inertia_model = "constant"`), or
//! per joint and per tick the nominal lumped model's diagonal at the reference
//! pose (`"pose"`, see `ControlLaw::schedule_inertia`).
//!
//! The observers see the command the law itself put out last tick (or what the
//! caller reports with [`ControlLaw::set_applied_command`] after clamping), and run
//! identically in both modes, so a switch is bumpless: at any tick the only
//! difference between the modes is `cc_term`.
//!
//! # Choices (documented, not silent)
//!
//! - **Straight segments and standstill** (`|v x a| < min_curvature`): there is
//!   no Frenet normal. The last valid frame is kept (`frame_held = true`).
//!   If there never was a valid frame since [`ControlLaw::reset`] (e.g. the straight
//!   approach from home), CC adds nothing: `cc_term = 0`, `frame_held = false`,
//!   [`ControlLaw::has_frame`] is false. Optionally ([`FramePolicy::Transport`]) a
//!   held frame is turned each tick so that its T follows the reference
//!   velocity (the normal is carried along, parallel transport), which keeps the
//!   tangential axis right on a straight segment that follows a curve.
//! - **Switching function**: `boundary_layer_m_s = 0` is the paper's pure sign
//!   (with `sign(0) = 0`); `phi > 0` uses `sat(s/phi)`.
//! - **Kinematics failure** (FK or Jacobian error, should not happen inside the
//!   workspace): `kinematics_ok = false`, `cc_term = 0`, IJC continues, `x_m`
//!   repeats the last valid position.
//! - **Non-finite anything** (measured q, joint or task reference, or a result):
//!   the tick *holds*: `iq = idis_hat`, the last finite disturbance estimate,
//!   i.e. the current that held the arms against gravity and load (no
//!   acceleration demand, no CC). The observers are not updated from a
//!   non-finite measurement and never store a non-finite state, so the law
//!   recovers by itself at the next finite tick. `held_nonfinite` flags such
//!   ticks and [`ControlLaw::nonfinite_ticks`] counts them. Nothing non-finite ever
//!   leaves `step`.

use cell_shared::config::NominalInertia;
use cell_shared::kinematics::Delta;
use cell_shared::model::Lumped;
use cell_shared::CellConfig;
use nalgebra::{Matrix3, Vector3};

/// Gains and nominal model of the laws, SI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawParams {
    /// Position gain Kp [1/s^2].
    pub kp: f64,
    /// Velocity gain Kv [1/s].
    pub kv: f64,
    /// Disturbance observer cut-off g [rad/s].
    pub dob_cutoff_rad_s: f64,
    /// Velocity observer bandwidth: both observer poles sit at `exp(-w T)` [rad/s].
    pub velocity_observer_rad_s: f64,
    /// Nominal rotor-side inertia Mn of the constant model [kg m^2].
    pub mn_kg_m2: f64,
    /// Constant Mn, or scheduled on the reference pose.
    pub inertia_model: NominalInertia,
    /// The nominal lumped model `inertia_model = pose` takes Mn from.
    pub lumped: Lumped,
    /// Nominal torque constant Ktn [N m/A].
    pub ktn_nm_a: f64,
    /// Gear ratio N (q = N * theta).
    pub gear_ratio: f64,
    /// Sliding surface slopes cT, cN, cB [1/s].
    pub cc_c: [f64; 3],
    /// Switching gains kT, kN, kB [A·rad/m]: they act on the TNB surface
    /// through Jd^T J^T, so a gain times a joint angle per metre is a current.
    pub cc_k: [f64; 3],
    /// Boundary layer phi of sat(s/phi) [m/s]; 0 = pure sign().
    pub boundary_layer_m_s: f64,
    /// |v x a| below this means "no curvature" [m^2/s^3].
    pub min_curvature: f64,
    /// Control period T [s].
    pub period_s: f64,
}

impl LawParams {
    pub fn from_config(cfg: &CellConfig) -> Self {
        let k = &cfg.controller;
        Self {
            kp: k.kp,
            kv: k.kv,
            dob_cutoff_rad_s: k.dob_cutoff_rad_s,
            velocity_observer_rad_s: k.velocity_observer_rad_s,
            mn_kg_m2: k.nominal_inertia_kg_m2,
            inertia_model: k.nominal_inertia_model,
            lumped: Lumped::nominal(cfg),
            ktn_nm_a: k.nominal_torque_constant_nm_a,
            gear_ratio: cfg.motor.gear_ratio,
            cc_c: k.cc_c,
            cc_k: k.cc_k,
            boundary_layer_m_s: k.cc_boundary_layer_m_s,
            min_curvature: k.cc_min_curvature,
            period_s: cfg.period_s(),
        }
    }
}

/// Joint reference, rotor side.
#[derive(Clone, Copy, Debug, Default)]
pub struct JointRef {
    pub q_rad: Vector3<f64>,
    pub dq_rad_s: Vector3<f64>,
    pub ddq_rad_s2: Vector3<f64>,
}

/// Task-space (platform) reference.
#[derive(Clone, Copy, Debug, Default)]
pub struct TaskRef {
    pub x_m: Vector3<f64>,
    pub v_m_s: Vector3<f64>,
    pub a_m_s2: Vector3<f64>,
}

/// What one tick produced.
#[derive(Clone, Copy, Debug, Default)]
pub struct LawOutput {
    /// The command to send to the drives [A].
    pub iq_a: Vector3<f64>,
    /// The IJC part, `Mn/Ktn ddq_des + idis_hat` [A].
    pub ijc_a: Vector3<f64>,
    /// The CC correction `Jd^T J^T i_tnb`, computed every tick (shadow mode) [A].
    pub cc_term_a: Vector3<f64>,
    /// Per-joint bound of |cc_term|: `sum_m |(Jd^T J^T)[j][m]| k_m` [A].
    pub cc_bound_a: Vector3<f64>,
    /// Velocity observer output [rad/s].
    pub dq_hat_rad_s: Vector3<f64>,
    /// Disturbance observer output [A].
    pub idis_hat_a: Vector3<f64>,
    /// Platform position from FK of the measured joints [m].
    pub x_m: Vector3<f64>,
    /// Position error in the TNB frame [m] (zero without a frame).
    pub e_tnb_m: Vector3<f64>,
    /// Sliding variable s = de_tnb + C e_tnb [m/s] (zero without a frame).
    pub s_tnb_m_s: Vector3<f64>,
    /// The frame used this tick is a kept one (the reference had no curvature).
    pub frame_held: bool,
    /// FK and Jacobian succeeded this tick.
    pub kinematics_ok: bool,
    /// Something was non-finite: this tick held (`iq = idis_hat`, no CC).
    pub held_nonfinite: bool,
}

pub use cell_shared::wire::Law;

mod frenet;

use frenet::transport_frame;
pub use frenet::{contour_correction, tnb_frame, Contour, FramePolicy};

/// Per-tick coefficients, derived once from [`LawParams`].
#[derive(Clone, Copy, Debug)]
struct Coeffs {
    period_s: f64,
    /// Ktn/Mn per joint [rad/s^2 per A].
    accel_per_a: Vector3<f64>,
    /// Mn/Ktn per joint [A per rad/s^2].
    a_per_accel: Vector3<f64>,
    /// Observer gain on position (dimensionless).
    obs_l1: f64,
    /// Observer gain on velocity [1/s].
    obs_l2_per_s: f64,
    /// DOB filter pole exp(-g T).
    dob_pole: f64,
    /// Discrete g Mn/Ktn per joint [A s/rad].
    dob_gain_a_s_rad: Vector3<f64>,
    /// Ktn [N m/A], to rescale the three above when Mn changes.
    ktn_nm_a: f64,
    kp: f64,
    kv: f64,
    inv_gear: f64,
    c_per_s: Vector3<f64>,
    k_a: Vector3<f64>,
    phi_m_s: f64,
    min_curvature: f64,
}

impl Coeffs {
    fn new(p: &LawParams) -> Self {
        let t = p.period_s;
        // Current-estimator observer x+ = (I - L C) Phi x: char. polynomial
        // z^2 - (2 - l1 - l2 T) z + (1 - l1); both roots at p_obs gives these.
        let p_obs = (-p.velocity_observer_rad_s * t).exp();
        let dob_pole = (-p.dob_cutoff_rad_s * t).exp();
        let mut c = Self {
            period_s: t,
            accel_per_a: Vector3::zeros(),
            a_per_accel: Vector3::zeros(),
            obs_l1: 1.0 - p_obs * p_obs,
            obs_l2_per_s: (1.0 - p_obs) * (1.0 - p_obs) / t,
            dob_pole,
            dob_gain_a_s_rad: Vector3::zeros(),
            ktn_nm_a: p.ktn_nm_a,
            kp: p.kp,
            kv: p.kv,
            inv_gear: 1.0 / p.gear_ratio,
            c_per_s: Vector3::from(p.cc_c),
            k_a: Vector3::from(p.cc_k),
            phi_m_s: p.boundary_layer_m_s,
            min_curvature: p.min_curvature,
        };
        c.set_inertia(&Vector3::repeat(p.mn_kg_m2));
        c
    }

    /// The coefficients that follow Mn, per joint.
    #[inline]
    fn set_inertia(&mut self, mn_kg_m2: &Vector3<f64>) {
        let t = self.period_s;
        for i in 0..3 {
            let a_per_accel = mn_kg_m2[i] / self.ktn_nm_a;
            self.accel_per_a[i] = self.ktn_nm_a / mn_kg_m2[i];
            self.a_per_accel[i] = a_per_accel;
            self.dob_gain_a_s_rad[i] = (1.0 - self.dob_pole) / (self.dob_pole * t) * a_per_accel;
        }
    }
}

/// The law's state between two ticks, in plain arrays (see `ControlLaw::state`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LawState {
    pub q_hat_rad: [f64; 3],
    pub dq_hat_rad_s: [f64; 3],
    pub dob_z_a: [f64; 3],
    pub idis_hat_a: [f64; 3],
    pub iq_prev_a: [f64; 3],
    pub x_last_m: [f64; 3],
    /// The kept TNB frame, column by column.
    pub frame: Option<[f64; 9]>,
    pub started: bool,
    pub nonfinite_ticks: u64,
    pub kinematics_failures: u64,
}

/// State of the two observers, per joint.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Observers {
    q_hat_rad: Vector3<f64>,
    dq_hat_rad_s: Vector3<f64>,
    /// DOB filter state [A].
    z_a: Vector3<f64>,
    idis_hat_a: Vector3<f64>,
}

impl Observers {
    fn at_rest(q_rad: &Vector3<f64>) -> Self {
        Self {
            q_hat_rad: *q_rad,
            ..Self::default()
        }
    }

    fn is_finite(&self) -> bool {
        finite(&self.q_hat_rad)
            && finite(&self.dq_hat_rad_s)
            && finite(&self.z_a)
            && finite(&self.idis_hat_a)
    }

    /// One tick with the new measurement `q_rad`; `iq_prev_a` is the command
    /// of the previous tick. With `transport_delay_ticks = 1` that command
    /// acts during the period that starts now, not the one that just ended:
    /// the observers take it as the nominal model's input, one tick early,
    /// as the paper's discrete observers do with the last command.
    fn update(&self, c: &Coeffs, q_rad: &Vector3<f64>, iq_prev_a: &Vector3<f64>) -> Self {
        let t = c.period_s;
        // Nominal model acceleration over the last period: without it the
        // velocity estimate would lag by about 2/w_obs.
        let u = (iq_prev_a - self.idis_hat_a).component_mul(&c.accel_per_a);
        let q_pred = self.q_hat_rad + self.dq_hat_rad_s * t + u * (0.5 * t * t);
        let dq_pred = self.dq_hat_rad_s + u * t;
        let innovation = q_rad - q_pred;
        let dq_hat = dq_pred + innovation * c.obs_l2_per_s;
        let k_dq = dq_hat.component_mul(&c.dob_gain_a_s_rad);
        let z = self.z_a * c.dob_pole + (iq_prev_a + k_dq) * (1.0 - c.dob_pole);
        Self {
            q_hat_rad: q_pred + innovation * c.obs_l1,
            dq_hat_rad_s: dq_hat,
            z_a: z,
            idis_hat_a: z - k_dq,
        }
    }
}

/// IJC: `Mn/Ktn (ddq_ref - Kp (q - q_ref) - Kv (dq_hat - dq_ref)) + idis_hat`.
fn ijc_current(
    c: &Coeffs,
    q_rad: &Vector3<f64>,
    obs: &Observers,
    joint: &JointRef,
) -> Vector3<f64> {
    let ddq_des = joint.ddq_rad_s2
        - (q_rad - joint.q_rad) * c.kp
        - (obs.dq_hat_rad_s - joint.dq_rad_s) * c.kv;
    ddq_des.component_mul(&c.a_per_accel) + obs.idis_hat_a
}

fn finite(v: &Vector3<f64>) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

fn finite_m(m: &Matrix3<f64>) -> bool {
    m.iter().all(|x| x.is_finite())
}

/// IJC and CC with their observers; one [`ControlLaw::step`] per tick.
#[derive(Clone, Debug)]
pub struct ControlLaw {
    params: LawParams,
    coeffs: Coeffs,
    delta: Delta,
    obs: Observers,
    /// The previous tick's command [A]: with `transport_delay_ticks = 1` it
    /// drives the period that starts at this tick.
    iq_prev_a: Vector3<f64>,
    /// Last valid (or transported) TNB frame since reset.
    frame: Option<Matrix3<f64>>,
    frame_policy: FramePolicy,
    /// Last valid FK result [m].
    x_last_m: Vector3<f64>,
    /// False until the first reset: the first finite step then resets itself.
    started: bool,
    nonfinite_ticks: u64,
    kinematics_failures: u64,
    /// What the last `command` left for `complete`.
    pending: Pending,
}

/// The output of a commanded tick, or what is still needed to work it out.
#[derive(Clone, Copy, Debug)]
enum Pending {
    None,
    Done(LawOutput),
    /// IJC commanded; kinematics and CC terms are still to do.
    Telemetry {
        q_rad: Vector3<f64>,
        obs: Observers,
        task: TaskRef,
        ijc: Vector3<f64>,
    },
}

impl ControlLaw {
    /// The platform position of the rotor-side joint angles `q_rad`
    /// (forward kinematics): the one place the controller computes it.
    #[inline]
    pub fn platform_m(
        &self,
        q_rad: &Vector3<f64>,
    ) -> Result<Vector3<f64>, cell_shared::kinematics::KinematicsError> {
        self.delta.forward(&(q_rad * self.coeffs.inv_gear))
    }

    pub fn new(params: LawParams, delta: Delta) -> Self {
        Self {
            coeffs: Coeffs::new(&params),
            params,
            delta,
            obs: Observers::default(),
            iq_prev_a: Vector3::zeros(),
            frame: None,
            frame_policy: FramePolicy::default(),
            x_last_m: Vector3::zeros(),
            started: false,
            nonfinite_ticks: 0,
            kinematics_failures: 0,
            pending: Pending::None,
        }
    }

    /// What the law carries from one tick to the next, at a tick boundary:
    /// a shadow that takes it up computes the next tick as this law would.
    pub fn state(&self) -> LawState {
        LawState {
            q_hat_rad: self.obs.q_hat_rad.into(),
            dq_hat_rad_s: self.obs.dq_hat_rad_s.into(),
            dob_z_a: self.obs.z_a.into(),
            idis_hat_a: self.obs.idis_hat_a.into(),
            iq_prev_a: self.iq_prev_a.into(),
            x_last_m: self.x_last_m.into(),
            frame: self.frame.map(|m| {
                let mut f = [0.0; 9];
                f.copy_from_slice(m.as_slice());
                f
            }),
            started: self.started,
            nonfinite_ticks: self.nonfinite_ticks,
            kinematics_failures: self.kinematics_failures,
        }
    }

    /// The position observer at the measured rotor angles `q_rad`, velocity
    /// and disturbance estimates kept: for a state taken up some ticks late,
    /// whose position the motion since has left behind.
    pub fn align_position(&mut self, q_rad: &Vector3<f64>) {
        if finite(q_rad) {
            self.obs.q_hat_rad = *q_rad;
        }
    }

    /// Takes up `state` (see [`ControlLaw::state`]); gains stay this law's own.
    pub fn set_state(&mut self, state: &LawState) {
        self.complete();
        self.obs = Observers {
            q_hat_rad: state.q_hat_rad.into(),
            dq_hat_rad_s: state.dq_hat_rad_s.into(),
            z_a: state.dob_z_a.into(),
            idis_hat_a: state.idis_hat_a.into(),
        };
        self.iq_prev_a = state.iq_prev_a.into();
        self.x_last_m = state.x_last_m.into();
        self.frame = state.frame.map(|f| Matrix3::from_column_slice(&f));
        self.started = state.started;
        self.nonfinite_ticks = state.nonfinite_ticks;
        self.kinematics_failures = state.kinematics_failures;
    }

    /// Starts the observers at the measured rotor angles, zero velocity, zero
    /// disturbance; forgets the last command (taken as zero) and the TNB frame
    /// (a frame from an earlier job says nothing about the next one). A
    /// non-finite `q_rad` leaves the law unstarted: the first finite
    /// [`ControlLaw::step`] then starts it at its measurement. Counters are kept.
    pub fn reset(&mut self, q_rad: &Vector3<f64>) {
        // The last tick's frame update happens before the frame is forgotten.
        self.complete();
        self.iq_prev_a = Vector3::zeros();
        self.frame = None;
        if finite(q_rad) {
            self.obs = Observers::at_rest(q_rad);
            self.started = true;
        } else {
            self.obs = Observers::default();
            self.started = false;
        }
    }

    /// Tells the law what was actually applied after its last `step` (e.g. the
    /// command after current clamping, or zero while the drives are disabled),
    /// so the observers integrate what the motors really got. Without a call
    /// the law assumes its own output was applied. Non-finite values are ignored.
    pub fn set_applied_command(&mut self, iq_a: &Vector3<f64>) {
        if finite(iq_a) {
            self.iq_prev_a = *iq_a;
        }
    }

    pub fn set_frame_policy(&mut self, policy: FramePolicy) {
        self.frame_policy = policy;
    }

    pub fn frame_policy(&self) -> FramePolicy {
        self.frame_policy
    }

    pub fn params(&self) -> &LawParams {
        &self.params
    }

    pub fn delta(&self) -> &Delta {
        &self.delta
    }

    /// Whether CC has a frame (there was a curved reference since reset).
    pub fn has_frame(&self) -> bool {
        self.frame.is_some()
    }

    /// The command the observers take as applied during the next period [A].
    pub fn last_command_a(&self) -> Vector3<f64> {
        self.iq_prev_a
    }

    /// Ticks that held because something was non-finite.
    /// The Mn the last tick used, per joint [kg m^2].
    pub fn nominal_inertia_kg_m2(&self) -> Vector3<f64> {
        self.coeffs.a_per_accel * self.coeffs.ktn_nm_a
    }

    pub fn nonfinite_ticks(&self) -> u64 {
        self.nonfinite_ticks
    }

    /// Ticks whose FK or Jacobian failed (CC contributed nothing).
    pub fn kinematics_failures(&self) -> u64 {
        self.kinematics_failures
    }

    /// One control cycle, `command` then `complete`. `q_rad`: measured
    /// rotor-side joint angles (N * encoder angle).
    pub fn step(
        &mut self,
        q_rad: &Vector3<f64>,
        joint: &JointRef,
        task: &TaskRef,
        active: Law,
    ) -> LawOutput {
        self.command(q_rad, joint, task, active);
        self.complete()
    }

    /// The command of one control cycle [A]. Under IJC the kinematics and the
    /// CC terms, which only the telemetry needs then, are left to `complete`,
    /// so that a loop can send the command first; under CC they are part of
    /// the command. Either way `complete` gives the whole tick's output.
    pub fn command(
        &mut self,
        q_rad: &Vector3<f64>,
        joint: &JointRef,
        task: &TaskRef,
        active: Law,
    ) -> Vector3<f64> {
        // A tick that was never completed still owes its frame update.
        self.complete();
        let out = match self.observe(q_rad, joint, task) {
            None => self.hold(),
            Some((obs, ijc)) if active.commands_ijc_alone() => {
                self.iq_prev_a = ijc;
                self.pending = Pending::Telemetry {
                    q_rad: *q_rad,
                    obs,
                    task: *task,
                    ijc,
                };
                return ijc;
            }
            Some((obs, ijc)) => {
                let out = self.finish(q_rad, &obs, task, ijc, active);
                if finite(&out.iq_a) {
                    self.iq_prev_a = out.iq_a;
                    out
                } else {
                    self.hold()
                }
            }
        };
        self.pending = Pending::Done(out);
        out.iq_a
    }

    /// The whole output of the last `command`'s tick (working out what it
    /// left for the telemetry). Called again, or before any `command`, it
    /// gives the default output.
    pub fn complete(&mut self) -> LawOutput {
        match std::mem::replace(&mut self.pending, Pending::None) {
            Pending::None => LawOutput::default(),
            Pending::Done(out) => out,
            Pending::Telemetry {
                q_rad,
                obs,
                task,
                ijc,
            } => self.finish(&q_rad, &obs, &task, ijc, Law::Ijc),
        }
    }

    /// Observers and IJC: what both laws need. `None`: something was
    /// non-finite and the tick holds.
    fn observe(
        &mut self,
        q_rad: &Vector3<f64>,
        joint: &JointRef,
        task: &TaskRef,
    ) -> Option<(Observers, Vector3<f64>)> {
        if !finite(q_rad) {
            return None;
        }
        if !self.started {
            self.reset(q_rad);
        }
        if self.params.inertia_model == NominalInertia::Pose {
            self.schedule_inertia(joint, task);
        }
        let obs = self.obs.update(&self.coeffs, q_rad, &self.iq_prev_a);
        if !obs.is_finite() {
            return None;
        }
        // The observers run on the measurement alone, so they stay current even
        // when a reference is bad below.
        self.obs = obs;
        let refs_ok = finite(&joint.q_rad)
            && finite(&joint.dq_rad_s)
            && finite(&joint.ddq_rad_s2)
            && finite(&task.x_m)
            && finite(&task.v_m_s)
            && finite(&task.a_m_s2);
        if !refs_ok {
            return None;
        }
        let ijc = ijc_current(&self.coeffs, q_rad, &obs, joint);
        finite(&ijc).then_some((obs, ijc))
    }

    /// `nominal_inertia_model = "pose"`: Mn from the nominal lumped model at
    /// the reference pose, where the arms are meant to be (smooth, known ahead,
    /// free of encoder noise). A reference the kinematics cannot carry keeps
    /// the last Mn.
    ///
    /// The DOB's filter state moves with the gain, `z += (K_new - K_old)
    /// dq_hat`, so that the estimate stays the filtered per-tick disturbance
    /// `iq - Mn (dq[k] - dq[k-1]) / (T Ktn)` with this tick's Mn. Without it
    /// the `z` form would estimate `iq - d(Mn dq)/dt / Ktn`, whose `dMn/dt dq`
    /// part the IJC does not command: IJC at 16 cm/s measured 114 against
    /// 67 um steady mean that way.
    fn schedule_inertia(&mut self, joint: &JointRef, task: &TaskRef) {
        if !(finite(&joint.q_rad) && finite(&task.x_m)) {
            return;
        }
        let theta = joint.q_rad * self.coeffs.inv_gear;
        if let Ok(j) = self.delta.jacobian(&theta, &task.x_m) {
            let mn = self.params.lumped.rotor_side_diagonal_kg_m2(&j);
            if mn.iter().all(|m| m.is_finite() && *m > 0.0) {
                let old_gain = self.coeffs.dob_gain_a_s_rad;
                self.coeffs.set_inertia(&mn);
                let shift =
                    (self.coeffs.dob_gain_a_s_rad - old_gain).component_mul(&self.obs.dq_hat_rad_s);
                self.obs.z_a += shift;
            }
        }
    }

    /// Kinematics, frame and CC terms, then the output with `active`'s
    /// command (the caller checks that it is finite).
    fn finish(
        &mut self,
        q_rad: &Vector3<f64>,
        obs: &Observers,
        task: &TaskRef,
        ijc: Vector3<f64>,
        active: Law,
    ) -> LawOutput {
        let c = self.coeffs;
        // Kinematics every tick: x_m is telemetry under IJC too, and CC must be
        // ready the moment it is switched in.
        let theta = q_rad * c.inv_gear;
        let kin = self.delta.pose(&theta).and_then(|pose| {
            let j = self.delta.jacobian_at(&pose)?;
            Ok((*pose.position_m(), j))
        });
        let kin = match kin {
            Ok((x, j)) if finite(&x) && finite_m(&j) => Some((x, j)),
            _ => None,
        };
        if let Some((x, _)) = kin {
            self.x_last_m = x;
        } else {
            self.kinematics_failures = self.kinematics_failures.saturating_add(1);
        }

        let (frame, frame_held) = self.update_frame(task);
        let contour = match (frame, kin) {
            (Some(frame), Some((x, j))) => {
                let jd = j * c.inv_gear;
                let e = x - task.x_m;
                let de = jd * obs.dq_hat_rad_s - task.v_m_s;
                let cc = contour_correction(&frame, &jd, &e, &de, &c.c_per_s, &c.k_a, c.phi_m_s);
                let ok = finite(&cc.cc_term_a)
                    && finite(&cc.cc_bound_a)
                    && finite(&cc.e_tnb_m)
                    && finite(&cc.s_tnb_m_s);
                if ok {
                    cc
                } else {
                    Contour::default()
                }
            }
            _ => Contour::default(),
        };

        LawOutput {
            iq_a: match active {
                Law::Ijc => ijc,
                Law::Cc => ijc + contour.cc_term_a,
            },
            ijc_a: ijc,
            cc_term_a: contour.cc_term_a,
            cc_bound_a: contour.cc_bound_a,
            dq_hat_rad_s: obs.dq_hat_rad_s,
            idis_hat_a: obs.idis_hat_a,
            x_m: self.x_last_m,
            e_tnb_m: contour.e_tnb_m,
            s_tnb_m_s: contour.s_tnb_m_s,
            frame_held: frame.is_some() && frame_held,
            kinematics_ok: kin.is_some(),
            held_nonfinite: false,
        }
    }

    /// The frame for this tick and whether it is a kept one.
    fn update_frame(&mut self, task: &TaskRef) -> (Option<Matrix3<f64>>, bool) {
        if let Some(f) = tnb_frame(&task.v_m_s, &task.a_m_s2, self.coeffs.min_curvature) {
            self.frame = Some(f);
            return (Some(f), false);
        }
        let Some(held) = self.frame else {
            return (None, false);
        };
        if self.frame_policy == FramePolicy::Transport {
            if let Some(f) = transport_frame(&held, &task.v_m_s) {
                self.frame = Some(f);
                return (Some(f), true);
            }
        }
        (Some(held), true)
    }

    /// Non-finite fallback: command the last finite disturbance estimate (the
    /// holding current), no acceleration demand, no CC.
    fn hold(&mut self) -> LawOutput {
        self.nonfinite_ticks = self.nonfinite_ticks.saturating_add(1);
        let iq = self.obs.idis_hat_a;
        self.iq_prev_a = iq;
        LawOutput {
            iq_a: iq,
            ijc_a: iq,
            dq_hat_rad_s: self.obs.dq_hat_rad_s,
            idis_hat_a: iq,
            x_m: self.x_last_m,
            frame_held: false,
            kinematics_ok: false,
            held_nonfinite: true,
            ..LawOutput::default()
        }
    }
}

// The counting allocator of this crate's test binary: tests check that the
// loop's code allocates nothing.
#[cfg(test)]
#[global_allocator]
static GLOBAL: cell_shared::alloc::Counting = cell_shared::alloc::Counting;

#[cfg(test)]
mod tests {
    use super::frenet::switching;
    use super::*;
    use nalgebra::DMatrix;
    use std::path::Path;

    fn config() -> CellConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/cell.toml");
        CellConfig::load(Path::new(path)).unwrap()
    }

    fn params() -> LawParams {
        LawParams::from_config(&config())
    }

    fn delta() -> Delta {
        Delta::new(&config().geometry)
    }

    /// Rotor angles that put the platform at `x`.
    fn rotor_at(x: &Vector3<f64>) -> Vector3<f64> {
        delta().inverse(x).unwrap() * params().gear_ratio
    }

    fn frames() -> Vec<(Vector3<f64>, Vector3<f64>)> {
        vec![
            (Vector3::new(0.08, 0.0, 0.0), Vector3::new(0.0, 0.64, 0.0)),
            (Vector3::new(0.0, 0.08, 0.01), Vector3::new(-0.64, 0.0, 0.0)),
            (
                Vector3::new(0.03, -0.05, 0.02),
                Vector3::new(0.2, 0.4, -0.7),
            ),
            (
                Vector3::new(-1e-3, 2e-3, -4e-3),
                Vector3::new(5.0, -3.0, 0.1),
            ),
        ]
    }

    /// A well-conditioned stand-in for J_delta/N, so the CC algebra is tested
    /// independently of the kinematics.
    fn synthetic_jd() -> Matrix3<f64> {
        Matrix3::new(1.2, 0.3, -0.2, -0.4, 0.9, 0.5, 0.6, 0.7, 1.1) * 1.8e-3
    }

    #[test]
    fn tnb_frame_is_orthonormal_right_handed_and_follows_v() {
        for (v, a) in frames() {
            let j = tnb_frame(&v, &a, 1e-9).expect("curved");
            assert!(
                (j * j.transpose() - Matrix3::identity()).norm() < 1e-12,
                "{j}"
            );
            assert!((j.determinant() - 1.0).abs() < 1e-12);
            let t: Vector3<f64> = j.row(0).transpose();
            let n: Vector3<f64> = j.row(1).transpose();
            let b: Vector3<f64> = j.row(2).transpose();
            assert!((t - v.normalize()).norm() < 1e-12);
            // N points to the inside of the bend, B is normal to v and a.
            assert!(n.dot(&a) > 0.0);
            assert!(b.dot(&v).abs() < 1e-12 && b.dot(&a).abs() < 1e-12 * a.norm());
        }
    }

    #[test]
    fn tnb_frame_none_without_curvature() {
        let v = Vector3::new(0.01, 0.02, -0.03);
        assert!(
            tnb_frame(&v, &(v * 3.0), 1e-9).is_none(),
            "straight, accelerating"
        );
        assert!(
            tnb_frame(&v, &Vector3::zeros(), 1e-9).is_none(),
            "straight, constant speed"
        );
        assert!(
            tnb_frame(&Vector3::zeros(), &Vector3::new(1.0, 0.0, 0.0), 1e-9).is_none(),
            "standstill"
        );
        assert!(
            tnb_frame(&v, &Vector3::new(1e-12, 0.0, 0.0), 1e-9).is_none(),
            "below min_curvature"
        );
        assert!(
            tnb_frame(&v, &Vector3::new(f64::NAN, 0.0, 0.0), 1e-9).is_none(),
            "NaN"
        );
        assert!(
            tnb_frame(&v, &Vector3::zeros(), 0.0).is_none(),
            "zero threshold, zero curvature"
        );
    }

    /// e_tnb . (J Jd cc_term) < 0: the platform acceleration the correction asks
    /// for (Jd Ktn/Mn cc_term, Ktn/Mn > 0) opposes the error, per TNB axis.
    fn check_sign(jd: &Matrix3<f64>, phi: f64) {
        let p = params();
        let c = Vector3::from(p.cc_c);
        let k = Vector3::from(p.cc_k);
        for (v, a) in frames() {
            let j = tnb_frame(&v, &a, 1e-9).unwrap();
            for axis in 0..3 {
                for sign in [1.0, -1.0] {
                    let mut e_tnb = Vector3::zeros();
                    e_tnb[axis] = sign * 20e-6;
                    // e along one frame axis; its other TNB components are only
                    // rounding-small, which the boundary layer (phi > 0) turns
                    // into negligible currents. Pure sign() is tested on an
                    // axis-aligned frame, where they are exact zeros.
                    let e = j.transpose() * e_tnb;
                    let cc = contour_correction(&j, jd, &e, &Vector3::zeros(), &c, &k, phi);
                    let push = j * jd * cc.cc_term_a;
                    assert!(
                        cc.e_tnb_m.dot(&push) < 0.0,
                        "axis {axis} sign {sign}: e {e_tnb} push {push}"
                    );
                    assert!(push[axis] * e_tnb[axis] < 0.0, "axis {axis}: {push}");
                }
            }
        }
    }

    #[test]
    fn cc_pushes_back_synthetic_jacobian_boundary_layer() {
        check_sign(&synthetic_jd(), 1e-3);
    }

    #[test]
    fn cc_pushes_back_pure_sign_axis_aligned_frame() {
        // v along x, a along y: T, N, B are exactly the axes, so an error along
        // one of them has exactly zero other components and sign(0) = 0 applies.
        let p = params();
        let j = tnb_frame(
            &Vector3::new(0.08, 0.0, 0.0),
            &Vector3::new(0.0, 0.64, 0.0),
            1e-9,
        )
        .unwrap();
        assert_eq!(j, Matrix3::identity());
        let jd = synthetic_jd();
        for axis in 0..3 {
            let mut e = Vector3::zeros();
            e[axis] = 5e-6;
            let cc = contour_correction(
                &j,
                &jd,
                &e,
                &Vector3::zeros(),
                &Vector3::from(p.cc_c),
                &Vector3::from(p.cc_k),
                0.0,
            );
            let push = j * jd * cc.cc_term_a;
            assert!(cc.e_tnb_m.dot(&push) < 0.0);
            // Only this axis' switching current is on: cc = -k Jd^T row.
            let expect = jd.transpose() * (-p.cc_k[axis] * j.row(axis).transpose());
            assert!((cc.cc_term_a - expect).norm() < 1e-15);
        }
    }

    #[test]
    fn switching_sign_and_saturation() {
        assert_eq!(switching(0.0, 0.0), 0.0);
        assert_eq!(switching(-0.0, 0.0), 0.0);
        assert_eq!(switching(1e-300, 0.0), 1.0);
        assert_eq!(switching(-2.0, 0.0), -1.0);
        assert_eq!(switching(0.5e-3, 1e-3), 0.5);
        assert_eq!(switching(-5e-3, 1e-3), -1.0);
    }

    #[test]
    fn cc_term_within_bound() {
        let p = params();
        let c = Vector3::from(p.cc_c);
        let k = Vector3::from(p.cc_k);
        let mut seed = 1u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for _ in 0..2000 {
            let v = Vector3::new(rnd(), rnd(), rnd()) * 0.1;
            let a = Vector3::new(rnd(), rnd(), rnd());
            let Some(j) = tnb_frame(&v, &a, 1e-9) else {
                continue;
            };
            let jd = synthetic_jd() + Matrix3::from_fn(|_, _| rnd() * 1e-3);
            let e = Vector3::new(rnd(), rnd(), rnd()) * 1e-4;
            let de = Vector3::new(rnd(), rnd(), rnd()) * 1e-2;
            for phi in [0.0, 1e-3] {
                let cc = contour_correction(&j, &jd, &e, &de, &c, &k, phi);
                for m in 0..3 {
                    assert!(
                        cc.cc_term_a[m].abs() <= cc.cc_bound_a[m] * (1.0 + 1e-12),
                        "{cc:?}"
                    );
                }
            }
        }
    }

    /// Exact ZOH double integrator per joint: Mn_true ddq = Ktn (iq - d),
    /// optionally with a one-tick transport delay of the command.
    struct Plant {
        q: Vector3<f64>,
        dq: Vector3<f64>,
        d_a: Vector3<f64>,
        inertia_ratio: f64,
        pending: Vector3<f64>,
        delay: bool,
    }

    impl Plant {
        fn new(q: Vector3<f64>, d_a: Vector3<f64>) -> Self {
            Self {
                q,
                dq: Vector3::zeros(),
                d_a,
                inertia_ratio: 1.0,
                pending: Vector3::zeros(),
                delay: false,
            }
        }
        fn advance(&mut self, p: &LawParams, iq: &Vector3<f64>) {
            let applied = if self.delay {
                std::mem::replace(&mut self.pending, *iq)
            } else {
                *iq
            };
            let t = p.period_s;
            let acc = (applied - self.d_a) * (p.ktn_nm_a / (p.mn_kg_m2 * self.inertia_ratio));
            self.q += self.dq * t + acc * (0.5 * t * t);
            self.dq += acc * t;
        }
    }

    #[test]
    fn closed_loop_converges_and_dob_estimates_disturbance() {
        let p = params();
        let x0 = Vector3::new(0.002, -0.003, -0.055);
        let q0 = rotor_at(&x0);
        let q_ref = q0 + Vector3::new(0.05, -0.03, 0.02);
        let d = Vector3::new(-0.03, 0.02, 0.05);
        let mut law = ControlLaw::new(p, delta());
        law.reset(&q0);
        let mut plant = Plant::new(q0, d);
        let joint = JointRef {
            q_rad: q_ref,
            ..JointRef::default()
        };
        let task = TaskRef {
            x_m: x0,
            ..TaskRef::default()
        };
        let mut out = LawOutput::default();
        for _ in 0..50_000 {
            out = law.step(&plant.q, &joint, &task, Law::Ijc);
            plant.advance(&p, &out.iq_a);
        }
        assert!((plant.q - q_ref).norm() < 1e-9, "{}", plant.q - q_ref);
        assert!((out.idis_hat_a - d).norm() < 1e-9, "{}", out.idis_hat_a - d);
        assert!((out.iq_a - d).norm() < 1e-9);
        assert!(out.dq_hat_rad_s.norm() < 1e-6);
        assert!(out.kinematics_ok && !out.held_nonfinite);

        // Moving reference: a sinusoid per joint, tracked with the exact model.
        let w = 2.0 * std::f64::consts::PI * 5.0;
        let amp = Vector3::new(0.5, -0.4, 0.3);
        // The acceleration feedforward acts as a zero-order hold over the next
        // period, so it must be the reference acceleration at mid-period
        // (t + T/2): sampled at t, the plant lags by T/2 and the PD loop is left
        // with an error of about (jerk T/2) / |Kp - w^2 + j Kv w|, which the DOB
        // cannot see (for it the model is exact). Both are measured here.
        for (mid_period, bound) in [(true, 1e-6), (false, 2e-4)] {
            let mut law = ControlLaw::new(p, delta());
            law.reset(&q0);
            let mut plant = Plant::new(q0, d);
            let mut worst_late = 0.0f64;
            for k in 0..50_000 {
                let t = k as f64 * p.period_s;
                let t_acc = if mid_period { t + 0.5 * p.period_s } else { t };
                let joint = JointRef {
                    q_rad: q0 + amp * (w * t).sin(),
                    dq_rad_s: amp * (w * (w * t).cos()),
                    ddq_rad_s2: amp * (-w * w * (w * t_acc).sin()),
                };
                let out = law.step(&plant.q, &joint, &task, Law::Ijc);
                if t > 2.0 {
                    worst_late = worst_late.max((plant.q - joint.q_rad).amax());
                }
                plant.advance(&p, &out.iq_a);
            }
            let predicted = amp.amax() * w.powi(3) * p.period_s
                / 2.0
                / nalgebra::Complex::new(p.kp - w * w, p.kv * w).norm();
            println!(
                "sinusoid 5 Hz, feedforward at mid-period {mid_period}: \
                 max error {worst_late:.3e} rad (half-sample prediction {predicted:.3e})"
            );
            assert!(worst_late < bound, "tracking error {worst_late}");
        }
    }

    #[test]
    fn closed_loop_with_inertia_mismatch_and_delay_converges() {
        let p = params();
        let q0 = rotor_at(&Vector3::new(0.0, 0.0, -0.055));
        let q_ref = q0 + Vector3::new(0.02, 0.02, -0.02);
        let d = Vector3::new(-0.03, 0.02, 0.05);
        for (ratio, delay) in [(0.6, false), (1.6, false), (1.0, true), (0.8, true)] {
            let mut law = ControlLaw::new(p, delta());
            law.reset(&q0);
            let mut plant = Plant::new(q0, d);
            plant.inertia_ratio = ratio;
            plant.delay = delay;
            let joint = JointRef {
                q_rad: q_ref,
                ..JointRef::default()
            };
            let mut out = LawOutput::default();
            for _ in 0..60_000 {
                out = law.step(&plant.q, &joint, &TaskRef::default(), Law::Ijc);
                plant.advance(&p, &out.iq_a);
            }
            assert!(
                (plant.q - q_ref).norm() < 1e-8,
                "ratio {ratio} delay {delay}: {}",
                plant.q - q_ref
            );
            assert!(
                (out.idis_hat_a - d).norm() < 1e-8,
                "ratio {ratio} delay {delay}"
            );
        }
    }

    /// A curved task reference at the platform pose of `q`: a circle of radius
    /// 10 mm at 8 cm/s through `x`, with a given error offset.
    fn curved_task(x: &Vector3<f64>, offset: &Vector3<f64>) -> TaskRef {
        TaskRef {
            x_m: x - offset,
            v_m_s: Vector3::new(0.08, 0.0, 0.0),
            a_m_s2: Vector3::new(0.0, 0.64, 0.0),
        }
    }

    #[test]
    fn switching_to_cc_is_bumpless() {
        let p = params();
        let x0 = Vector3::new(0.001, 0.002, -0.056);
        let q0 = rotor_at(&x0);
        let d = Vector3::new(-0.03, 0.01, 0.02);
        let mut a = ControlLaw::new(p, delta());
        let mut b = ControlLaw::new(p, delta());
        a.reset(&q0);
        b.reset(&q0);
        let mut plant = Plant::new(q0, d);
        let joint = JointRef {
            q_rad: q0 + Vector3::new(0.01, 0.0, -0.01),
            ..JointRef::default()
        };
        let task = curved_task(&x0, &Vector3::new(3e-6, -2e-6, 4e-6));
        for k in 0..300 {
            let oa = a.step(&plant.q, &joint, &task, Law::Ijc);
            let ob = b.step(
                &plant.q,
                &joint,
                &task,
                if k < 200 { Law::Ijc } else { Law::Cc },
            );
            if k < 200 {
                assert_eq!(oa.iq_a, ob.iq_a);
            }
            if k == 200 {
                // Same state, same IJC, same shadow CC: the switch adds exactly cc_term.
                assert_eq!(oa.ijc_a, ob.ijc_a);
                assert_eq!(oa.cc_term_a, ob.cc_term_a);
                assert_eq!(ob.iq_a, oa.iq_a + ob.cc_term_a);
                assert!(ob.cc_term_a.norm() > 0.0);
                assert!(oa.kinematics_ok && !oa.frame_held);
            }
            plant.advance(&p, &oa.iq_a);
        }
    }

    /// `command` under IJC leaves kinematics, frame and CC terms to
    /// `complete`; a law driven that way, with some `complete`s left out (the
    /// next `command` catches up), stays exactly on the path of one driven by
    /// `step`, through a switch to CC.
    #[test]
    fn command_then_complete_is_step_even_when_complete_is_skipped() {
        let p = params();
        let x0 = Vector3::new(0.001, 0.002, -0.056);
        let q0 = rotor_at(&x0);
        let d = Vector3::new(-0.03, 0.01, 0.02);
        let mut a = ControlLaw::new(p, delta());
        let mut b = ControlLaw::new(p, delta());
        for law in [&mut a, &mut b] {
            law.set_frame_policy(FramePolicy::Transport);
            law.reset(&q0);
        }
        let mut plant = Plant::new(q0, d);
        let joint = JointRef {
            q_rad: q0 + Vector3::new(0.01, 0.0, -0.01),
            ..JointRef::default()
        };
        let curved = curved_task(&x0, &Vector3::new(3e-6, -2e-6, 4e-6));
        let straight = TaskRef {
            v_m_s: Vector3::new(0.0, 0.03, 0.01),
            ..curved
        };
        for k in 0..400 {
            let task = if (k / 50) % 2 == 0 { curved } else { straight };
            let active = if k < 300 { Law::Ijc } else { Law::Cc };
            let oa = a.step(&plant.q, &joint, &task, active);
            let iq = b.command(&plant.q, &joint, &task, active);
            assert_eq!(iq, oa.iq_a, "tick {k}");
            if k % 3 != 0 {
                let ob = b.complete();
                assert_eq!(
                    (ob.iq_a, ob.ijc_a, ob.cc_term_a, ob.e_tnb_m, ob.x_m),
                    (oa.iq_a, oa.ijc_a, oa.cc_term_a, oa.e_tnb_m, oa.x_m),
                    "tick {k}"
                );
                assert_eq!(ob.frame_held, oa.frame_held, "tick {k}");
            }
            plant.advance(&p, &oa.iq_a);
        }
        assert_eq!(b.complete().iq_a, a.last_command_a());
        assert_eq!(b.complete().iq_a, Vector3::zeros(), "completed only once");
        assert!(a.frame.is_some() && a.frame == b.frame);
    }

    #[test]
    fn step_cc_term_matches_contour_correction_and_bound() {
        let p = params();
        let x0 = Vector3::new(-0.004, 0.003, -0.06);
        let q0 = rotor_at(&x0);
        let mut law = ControlLaw::new(p, delta());
        law.reset(&q0);
        let task = curved_task(&x0, &Vector3::new(10e-6, 0.0, 0.0));
        let out = law.step(
            &q0,
            &JointRef {
                q_rad: q0,
                ..JointRef::default()
            },
            &task,
            Law::Cc,
        );
        assert!(out.kinematics_ok);
        assert!((out.x_m - x0).norm() < 1e-9, "{}", out.x_m - x0);
        let theta = q0 / p.gear_ratio;
        let jd = delta().jacobian(&theta, &out.x_m).unwrap() / p.gear_ratio;
        let frame = tnb_frame(&task.v_m_s, &task.a_m_s2, p.min_curvature).unwrap();
        let expect = contour_correction(
            &frame,
            &jd,
            &(out.x_m - task.x_m),
            &(jd * out.dq_hat_rad_s - task.v_m_s),
            &Vector3::from(p.cc_c),
            &Vector3::from(p.cc_k),
            p.boundary_layer_m_s,
        );
        assert!((out.cc_term_a - expect.cc_term_a).norm() < 1e-12);
        for m in 0..3 {
            assert!(out.cc_term_a[m].abs() <= out.cc_bound_a[m] * (1.0 + 1e-12));
        }
        // SI gains: kT = 3 A maps to milliamperes at the joints.
        assert!(
            out.cc_bound_a.amax() < 0.05 && out.cc_bound_a.amin() > 1e-4,
            "{}",
            out.cc_bound_a
        );
        assert_eq!(out.iq_a, out.ijc_a + out.cc_term_a);
    }

    #[test]
    fn cc_with_real_jacobian_pushes_back() {
        let p = params();
        let x0 = Vector3::new(0.005, -0.004, -0.05);
        let theta = delta().inverse(&x0).unwrap();
        let jd = delta().jacobian(&theta, &x0).unwrap() / p.gear_ratio;
        check_sign(&jd, 1e-3);
    }

    #[test]
    fn frame_is_held_on_straight_segment_and_absent_before_any_curve() {
        let p = params();
        let x0 = Vector3::new(0.0, 0.0, -0.055);
        let q0 = rotor_at(&x0);
        let joint = JointRef {
            q_rad: q0,
            ..JointRef::default()
        };
        let straight = TaskRef {
            x_m: x0 - Vector3::new(0.0, 5e-6, 0.0),
            v_m_s: Vector3::new(0.0, 0.0, 0.02),
            a_m_s2: Vector3::zeros(),
        };
        for policy in [FramePolicy::Hold, FramePolicy::Transport] {
            let mut law = ControlLaw::new(p, delta());
            law.set_frame_policy(policy);
            law.reset(&q0);
            let out = law.step(&q0, &joint, &straight, Law::Cc);
            assert!(!law.has_frame() && !out.frame_held);
            assert_eq!(out.cc_term_a, Vector3::zeros());
            assert_eq!(out.iq_a, out.ijc_a);
            let curved = curved_task(&x0, &Vector3::new(0.0, 5e-6, 0.0));
            let out = law.step(&q0, &joint, &curved, Law::Cc);
            assert!(law.has_frame() && !out.frame_held && out.cc_term_a.norm() > 0.0);
            let curved_frame = law.frame.unwrap();
            let out = law.step(&q0, &joint, &straight, Law::Cc);
            assert!(out.frame_held && out.cc_term_a.norm() > 0.0);
            let held = law.frame.unwrap();
            match policy {
                FramePolicy::Hold => assert_eq!(held, curved_frame),
                FramePolicy::Transport => {
                    assert!((held.row(0).transpose() - straight.v_m_s.normalize()).norm() < 1e-12);
                    assert!((held * held.transpose() - Matrix3::identity()).norm() < 1e-12);
                    assert!((held.determinant() - 1.0).abs() < 1e-12);
                }
            }
            // Standstill keeps it too.
            let stop = TaskRef {
                x_m: straight.x_m,
                ..TaskRef::default()
            };
            let out = law.step(&q0, &joint, &stop, Law::Cc);
            assert!(out.frame_held && law.frame == Some(held));
            law.reset(&q0);
            assert!(!law.has_frame());
        }
    }

    #[test]
    fn never_nan_and_recovers() {
        let p = params();
        let x0 = Vector3::new(0.0, 0.002, -0.055);
        let q0 = rotor_at(&x0);
        let d = Vector3::new(-0.03, 0.01, 0.02);
        let mut law = ControlLaw::new(p, delta());
        law.reset(&q0);
        let mut plant = Plant::new(q0, d);
        let good_joint = JointRef {
            q_rad: q0,
            ..JointRef::default()
        };
        let good_task = curved_task(&x0, &Vector3::zeros());
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        let inf = Vector3::new(0.0, f64::INFINITY, 0.0);
        let mut held = 0;
        for k in 0..50_000 {
            let bad = k < 6000 && k % 500 == 250;
            let q = if bad && k % 1000 == 250 {
                plant.q + nan
            } else {
                plant.q
            };
            let joint = if bad && k % 1500 == 750 {
                JointRef {
                    dq_rad_s: inf,
                    ..good_joint
                }
            } else {
                good_joint
            };
            let task = if bad && k % 2000 == 1250 {
                TaskRef {
                    a_m_s2: nan,
                    ..good_task
                }
            } else {
                good_task
            };
            // The task reference moves (it needs a frame) while the joint
            // reference stands still, so CC would pull away from q0: switch it
            // in only during the bad stretch, then let IJC settle.
            let active = if k < 6000 && k % 2 == 0 {
                Law::Cc
            } else {
                Law::Ijc
            };
            let out = law.step(&q, &joint, &task, active);
            for v in [
                out.iq_a,
                out.ijc_a,
                out.cc_term_a,
                out.cc_bound_a,
                out.dq_hat_rad_s,
                out.idis_hat_a,
                out.x_m,
                out.e_tnb_m,
                out.s_tnb_m_s,
            ] {
                assert!(finite(&v), "tick {k}: {out:?}");
            }
            if out.held_nonfinite {
                held += 1;
                assert_eq!(out.iq_a, out.idis_hat_a);
            }
            plant.advance(&p, &out.iq_a);
        }
        assert_eq!(held, law.nonfinite_ticks());
        assert!(held >= 6, "{held}");
        assert!((plant.q - q0).norm() < 1e-6, "recovers: {}", plant.q - q0);
        // Fully non-finite input from the start, including the reset.
        let mut law = ControlLaw::new(p, delta());
        law.reset(&Vector3::repeat(f64::NAN));
        let all_nan = Vector3::repeat(f64::NAN);
        let out = law.step(
            &all_nan,
            &JointRef {
                q_rad: all_nan,
                dq_rad_s: all_nan,
                ddq_rad_s2: all_nan,
            },
            &TaskRef {
                x_m: all_nan,
                v_m_s: all_nan,
                a_m_s2: all_nan,
            },
            Law::Cc,
        );
        assert!(finite(&out.iq_a) && out.held_nonfinite);
        // The first finite measurement starts it.
        let out = law.step(&q0, &good_joint, &good_task, Law::Cc);
        assert!(!out.held_nonfinite && finite(&out.iq_a));
    }

    #[test]
    fn step_allocates_nothing() {
        for model in [NominalInertia::Constant, NominalInertia::Pose] {
            step_allocates_nothing_with(LawParams {
                inertia_model: model,
                ..params()
            });
        }
    }

    fn step_allocates_nothing_with(p: LawParams) {
        let x0 = Vector3::new(0.0, 0.0, -0.055);
        let q0 = rotor_at(&x0);
        let mut law = ControlLaw::new(p, delta());
        law.reset(&q0);
        let mut plant = Plant::new(q0, Vector3::new(-0.02, 0.0, 0.01));
        let joint = JointRef {
            q_rad: q0,
            ..JointRef::default()
        };
        let tasks = [
            curved_task(&x0, &Vector3::new(2e-6, 0.0, -1e-6)),
            TaskRef {
                x_m: x0,
                v_m_s: Vector3::new(0.0, 0.0, 0.01),
                a_m_s2: Vector3::zeros(),
            },
            TaskRef {
                x_m: Vector3::new(f64::NAN, 0.0, 0.0),
                ..TaskRef::default()
            },
        ];
        law.set_frame_policy(FramePolicy::Transport);
        let before = cell_shared::alloc::thread_allocations();
        let started = std::time::Instant::now();
        let mut sum = 0.0;
        for k in 0..3000 {
            let out = law.step(
                &plant.q,
                &joint,
                &tasks[k % 3],
                if k % 7 < 3 { Law::Cc } else { Law::Ijc },
            );
            sum += out.iq_a.x;
            plant.advance(&p, &out.iq_a);
        }
        let after = cell_shared::alloc::thread_allocations();
        // Includes the test plant; for information only (debug builds are slow).
        println!(
            "step + plant: {:.0} ns per tick",
            started.elapsed().as_nanos() as f64 / 3000.0
        );
        assert!(sum.is_finite());
        assert_eq!(after - before, 0, "step allocated {} times", after - before);
    }

    /// Under either inertia model the DOB's estimate is the first-order
    /// filtered per-tick disturbance `iq_prev - Mn (dq[k] - dq[k-1]) / (T Ktn)`
    /// with the tick's own Mn, also while a pose-scheduled Mn changes.
    #[test]
    fn dob_is_the_filtered_per_tick_disturbance_under_both_inertia_models() {
        for model in [NominalInertia::Constant, NominalInertia::Pose] {
            let p = LawParams {
                inertia_model: model,
                ..params()
            };
            let (t, a) = (p.period_s, (-p.dob_cutoff_rad_s * p.period_s).exp());
            let centre = Vector3::new(0.0, 0.0, -0.055);
            let x_at = |k: usize| {
                let w = std::f64::consts::TAU * 4.0 * k as f64 * t;
                centre + Vector3::new(0.012 * w.sin(), 0.012 * w.cos(), 0.008 * w.sin())
            };
            let q0 = rotor_at(&x_at(0));
            let mut law = ControlLaw::new(p, delta());
            law.reset(&q0);
            let mut plant = Plant::new(q0, Vector3::new(-0.02, 0.0, 0.01));
            let (mut idis, mut dq_prev, mut iq_prev) =
                (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
            let (mut mn_min, mut mn_max) = (f64::INFINITY, 0.0f64);
            for k in 0..4000 {
                let x = x_at(k);
                let joint = JointRef {
                    q_rad: rotor_at(&x),
                    ..JointRef::default()
                };
                let task = TaskRef {
                    x_m: x,
                    ..TaskRef::default()
                };
                let out = law.step(&plant.q, &joint, &task, Law::Ijc);
                let mn = law.nominal_inertia_kg_m2();
                (mn_min, mn_max) = (mn_min.min(mn.x), mn_max.max(mn.x));
                let per_tick =
                    iq_prev - (out.dq_hat_rad_s - dq_prev).component_mul(&mn) / (t * p.ktn_nm_a);
                let want = idis * a + per_tick * (1.0 - a);
                let err = (out.idis_hat_a - want).amax();
                assert!(
                    err < 1e-12,
                    "{model:?} tick {k}: {:?} vs {want:?}",
                    out.idis_hat_a
                );
                (idis, dq_prev, iq_prev) = (out.idis_hat_a, out.dq_hat_rad_s, out.iq_a);
                plant.advance(&p, &out.iq_a);
            }
            if model == NominalInertia::Pose {
                assert!(
                    mn_max > 1.02 * mn_min,
                    "Mn did not change: {mn_min:e}..{mn_max:e}"
                );
            }
        }
    }

    #[test]
    fn pose_inertia_is_the_lumped_diagonal_at_the_reference_pose() {
        let cfg = config();
        let d = delta();
        let pose = LawParams {
            inertia_model: NominalInertia::Pose,
            ..params()
        };
        let home = Vector3::from(cfg.geometry.home_m);
        let at = |model: LawParams, x: Vector3<f64>| {
            let q = rotor_at(&x);
            let mut law = ControlLaw::new(model, delta());
            law.reset(&q);
            let joint = JointRef {
                q_rad: q,
                ..JointRef::default()
            };
            let task = TaskRef {
                x_m: x,
                ..TaskRef::default()
            };
            law.step(&q, &joint, &task, Law::Ijc);
            let j = d.jacobian(&(q / model.gear_ratio), &x).unwrap();
            (
                law.nominal_inertia_kg_m2(),
                model.lumped.rotor_side_diagonal_kg_m2(&j),
            )
        };
        let close = |a: f64, b: f64, rel: f64| (a - b).abs() <= rel * b;
        for x in [
            home,
            Vector3::new(0.0, 0.0, -0.055),
            Vector3::new(0.012, -0.008, -0.058),
        ] {
            let (got, want) = at(pose, x);
            for i in 0..3 {
                assert!(
                    close(got[i], want[i], 1e-12),
                    "{x:?} joint {i}: {got:?} vs {want:?}"
                );
            }
            let (constant, _) = at(params(), x);
            assert_eq!(constant, Vector3::repeat(params().mn_kg_m2));
        }
        // The shipped constant is the home pose's value; lower poses weigh more.
        let (at_home, _) = at(pose, home);
        let (lower, _) = at(pose, Vector3::new(0.0, 0.0, -0.055));
        for i in 0..3 {
            assert!(close(at_home[i], params().mn_kg_m2, 1e-3), "{at_home:?}");
            assert!(lower[i] > 1.05 * at_home[i], "{lower:?} vs {at_home:?}");
        }
    }

    // ---- Observer stability margins (linear analysis of one joint) ----

    /// The closed loop of one joint, linear about zero reference: plant q, w,
    /// drive current (first-order lag `tau_s`, 0 = none), transport delay of
    /// `delay` ticks (0 or 1, then the command computed last tick acts now);
    /// law state q_hat, dq_hat, z, idis_hat, iq_prev.
    /// Built by applying one tick to unit states (the tick is linear).
    fn loop_matrix(p: &LawParams, inertia_ratio: f64, tau_s: f64, delay: usize) -> DMatrix<f64> {
        let c = Coeffs::new(p);
        let n = 8;
        let b_true = p.ktn_nm_a / (p.mn_kg_m2 * inertia_ratio);
        let tick = |x: &[f64]| -> Vec<f64> {
            let (q, w, i_act) = (x[0], x[1], x[2]);
            let obs = Observers {
                q_hat_rad: Vector3::new(x[3], 0.0, 0.0),
                dq_hat_rad_s: Vector3::new(x[4], 0.0, 0.0),
                z_a: Vector3::new(x[5], 0.0, 0.0),
                idis_hat_a: Vector3::new(x[6], 0.0, 0.0),
            };
            let iq_prev = x[7];
            let qv = Vector3::new(q, 0.0, 0.0);
            let obs = obs.update(&c, &qv, &Vector3::new(iq_prev, 0.0, 0.0));
            let iq = ijc_current(&c, &qv, &obs, &JointRef::default()).x;
            // Command reaching the drive this period.
            let cmd = if delay == 0 { iq } else { iq_prev };
            // Plant over one period, RK4 substeps (linear, so the map is exact
            // to integration accuracy).
            let (mut q, mut w, mut i) = (q, w, i_act);
            let sub = 50;
            let h = p.period_s / sub as f64;
            let f = |_q: f64, w: f64, i: f64| -> (f64, f64, f64) {
                let di = if tau_s > 0.0 { (cmd - i) / tau_s } else { 0.0 };
                let cur = if tau_s > 0.0 { i } else { cmd };
                (w, b_true * cur, di)
            };
            for _ in 0..sub {
                let k1 = f(q, w, i);
                let k2 = f(q + h / 2.0 * k1.0, w + h / 2.0 * k1.1, i + h / 2.0 * k1.2);
                let k3 = f(q + h / 2.0 * k2.0, w + h / 2.0 * k2.1, i + h / 2.0 * k2.2);
                let k4 = f(q + h * k3.0, w + h * k3.1, i + h * k3.2);
                q += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
                w += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
                i += h / 6.0 * (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2);
            }
            // Without a lag the current is no state: keep it at zero.
            let i = if tau_s > 0.0 { i } else { 0.0 };
            vec![
                q,
                w,
                i,
                obs.q_hat_rad.x,
                obs.dq_hat_rad_s.x,
                obs.z_a.x,
                obs.idis_hat_a.x,
                iq,
            ]
        };
        let mut a = DMatrix::zeros(n, n);
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            let col = tick(&e);
            for i in 0..n {
                a[(i, j)] = col[i];
            }
        }
        a
    }

    fn spectral_radius(a: DMatrix<f64>) -> f64 {
        a.complex_eigenvalues()
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max)
    }

    fn rho(p: &LawParams, w_obs: f64, g: f64, ratio: f64, tau_s: f64, delay: usize) -> f64 {
        let p = LawParams {
            velocity_observer_rad_s: w_obs,
            dob_cutoff_rad_s: g,
            ..*p
        };
        spectral_radius(loop_matrix(&p, ratio, tau_s, delay))
    }

    /// Smallest observer bandwidth (on a grid) with a stable loop.
    fn min_stable_w_obs(
        p: &LawParams,
        g: f64,
        ratio: f64,
        tau_s: f64,
        delay: usize,
    ) -> Option<f64> {
        (1..=400)
            .map(|i| i as f64 * 50.0)
            .find(|&w| rho(p, w, g, ratio, tau_s, delay) < 1.0)
    }

    #[test]
    fn observer_margins() {
        let p = params();
        let tau = config().drive.current_time_constant_s;
        // The configured loop is stable, also with the plant's current lag, a
        // one-tick transport delay and +-40 % inertia error.
        for (ratio, tau_s, delay) in [(1.0, 0.0, 0), (1.0, tau, 1), (0.6, tau, 1), (1.4, tau, 1)] {
            let r = rho(
                &p,
                p.velocity_observer_rad_s,
                p.dob_cutoff_rad_s,
                ratio,
                tau_s,
                delay,
            );
            println!(
                "config: inertia x{ratio}, tau {tau_s:e} s, delay {delay}: spectral radius {r:.5}"
            );
            assert!(
                r < 1.0,
                "unstable: inertia x{ratio} tau {tau_s} delay {delay}: {r}"
            );
        }
        for (ratio, tau_s, delay) in [(1.0, 0.0, 0), (1.0, tau, 1), (0.6, tau, 1), (1.4, tau, 1)] {
            for g in [600.0, 1200.0, 2400.0] {
                let w = min_stable_w_obs(&p, g, ratio, tau_s, delay);
                println!("g {g}: inertia x{ratio}, tau {tau_s:e}, delay {delay}: min stable w_obs {w:?} rad/s");
            }
        }
        // Decay rates of all closed-loop modes at the configured gains, and the
        // range of true/nominal inertia the loop tolerates.
        for (tau_s, delay) in [(0.0, 0), (tau, 1)] {
            let a = loop_matrix(&p, 1.0, tau_s, delay);
            let mut rates: Vec<f64> = a
                .complex_eigenvalues()
                .iter()
                .map(|z| -z.norm().ln() / p.period_s)
                .filter(|r| r.is_finite())
                .collect();
            rates.sort_by(f64::total_cmp);
            println!("modes (tau {tau_s:e}, delay {delay}): decay rates {rates:.0?} 1/s");
            let w = p.velocity_observer_rad_s;
            let g = p.dob_cutoff_rad_s;
            let stable = |r: f64| rho(&p, w, g, r, tau_s, delay) < 1.0;
            let lo = (1..=100).map(|i| i as f64 * 0.01).find(|&r| stable(r));
            let hi = (100..=3000)
                .map(|i| i as f64 * 0.01)
                .take_while(|&r| stable(r))
                .last();
            println!("stable true/nominal inertia (tau {tau_s:e}, delay {delay}): from {lo:?} to {hi:?} (grid 0.01..30)");
            assert!(lo.is_some_and(|lo| lo <= 0.5) && hi.is_some_and(|hi| hi >= 3.0));
        }
    }
}
