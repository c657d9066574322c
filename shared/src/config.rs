//! Cell configuration: `config/cell.toml`.
//!
//! Two stages: serde parses the file strictly (`deny_unknown_fields`, every key
//! required, so a typo or a missing key fails with its name), then `validate`
//! checks units and physical limits and names the offending key. Nothing here
//! has a silent default: every number lives in the file, documented there.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The whole cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellConfig {
    pub cell: CellSection,
    pub geometry: Geometry,
    pub masses: Masses,
    pub motor: Motor,
    pub drive: Drive,
    pub encoder: Encoder,
    pub plant: PlantSection,
    pub imperfections: Imperfections,
    pub controller: ControllerSection,
    pub realtime: Realtime,
    pub supervisor: SupervisorSection,
    pub handover: HandoverSection,
    pub bridge: BridgeSection,
}

pub use crate::wire::{ClockMode, Law};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellSection {
    /// Control rate [Hz].
    pub tick_hz: f64,
    pub clock: ClockMode,
    /// How a lockstep loop waits for its peer (see `LockstepWait`).
    pub lockstep_wait: LockstepWait,
    /// Ticks per second of a lockstep cell with no job to follow [Hz]; 0 =
    /// as fast as the loops go. An idle cell has nothing to compute, and
    /// every job starts from a reset plant, so this costs no result.
    pub lockstep_idle_hz: f64,
}

/// How a lockstep loop waits for its peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LockstepWait {
    /// Spin while the peer is likely to answer soon, then sleep on the
    /// doorbell until it rings (`doorbell`): fast on a quiet machine and
    /// graceful on a busy one.
    Doorbell,
    /// Spin, then yield, never sleep: the policy to compare the doorbell with.
    Spin,
}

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
pub struct Realtime {
    pub lock_memory: bool,
    /// Where the two loops run (see `Placement`).
    pub placement: Placement,
    /// The loops' CPU (`separate`: the HAL's; the controller takes the one
    /// below), -1 for the last CPU.
    pub loop_cpu: i32,
    /// Nice value of the loop threads (where permitted).
    pub loop_nice: i32,
    /// Nice value of the cell's other threads and processes.
    pub helper_nice: i32,
    /// SCHED_FIFO priority of the loop threads, 0 for SCHED_OTHER.
    pub fifo_priority: i32,
    /// Under SCHED_OTHER (FIFO not asked for or refused): the EEVDF slice
    /// the loop threads ask for, 0 for the kernel's default [ns].
    pub slice_ns: u64,
    /// Nice of each cell process's own session group (autogroup) while the
    /// clock is realtime, where permitted; lockstep sets it back to 0.
    pub session_nice: i32,
    /// Sleep until this long before a deadline, then wait the rest with the
    /// core handed to the other loop; at least the period: never sleep [ns].
    pub spin_ns: u64,
    /// The HAL catches up on the ticks it owes, tick by tick with the
    /// controller's answers, while it is at most this many ticks behind its
    /// deadline; further behind, emulated time slips.
    pub slip_after_ticks: u32,
}

/// Where the realtime loops run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// Both loops on one CPU, handing it to each other while they wait; the
    /// cell's other threads keep off it.
    Shared,
    /// Each loop on a CPU of its own; the other threads keep off both.
    Separate,
    /// No pinning.
    None,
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

/// `cell-bridge`: the cell's non-real-time face on a zenoh network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSection {
    /// zenoh endpoints the bridge listens on. `local` is this user's
    /// owner-only Unix socket of the cell (`remote::local_socket`), which no
    /// other user of the host reaches; `tcp/` on loopback only with
    /// `loopback_tcp`; any other address needs `tls/` and the `tls_*` files.
    pub listen: Vec<String>,
    /// Accept plain `tcp/` endpoints on loopback, which every user of this
    /// host can reach (watch, abort and disable; control too with
    /// `allow_control`).
    #[serde(default)]
    pub loopback_tcp: bool,
    /// Other bridges or zenoh routers to join, for a fleet on one network.
    pub connect: Vec<String>,
    /// Allow the commands that move the robot (run, switch, enable) and the
    /// clock change over the network. Status, job reports, abort and
    /// disable are always allowed.
    pub allow_control: bool,
    /// How often the status is published [Hz] (also on every change of state).
    pub status_hz: f64,
    /// TLS with client certificates (mutual TLS) for `tls/` endpoints: the
    /// certificate authority both sides trust, and the bridge's own
    /// certificate and key (PEM files; relative to the config file).
    pub tls_root_ca: String,
    pub tls_certificate: String,
    pub tls_private_key: String,
    /// Further endpoints, each with its own privilege (`[[bridge.access]]`).
    #[serde(default)]
    pub access: Vec<AccessRule>,
}

/// What a bridge client may ask of the cell. Each level includes the ones
/// before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Privilege {
    /// Status, job reports, the state and faults, every relayed channel.
    Watch,
    /// Also abort and disable.
    Stop,
    /// Also run, switch, enable and clock: what moves the robot.
    Control,
}

impl Privilege {
    pub fn name(self) -> &'static str {
        match self {
            Privilege::Watch => "watch",
            Privilege::Stop => "stop",
            Privilege::Control => "control",
        }
    }
}

/// One more endpoint of the bridge and what its clients may do. The
/// endpoint is the identity: who can reach a Unix socket is who its file
/// mode lets in (`who`); who gets through a `tls/` endpoint is who holds a
/// certificate its CA signed (`tls_root_ca`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessRule {
    /// A `unixsock-stream/` path, a `tls/` address, or loopback `tcp/` with
    /// `bridge.loopback_tcp`; not one of `bridge.listen`.
    pub listen: String,
    /// What its clients may do: `watch`, `stop` or `control`.
    pub may: Privilege,
    /// For a Unix socket, who may connect: `owner` (the default),
    /// `group:NAME` (the socket's group, mode 0660) or `anyone` (0666).
    #[serde(default)]
    pub who: String,
    /// For `tls/`: the CA whose client certificates this endpoint accepts
    /// (default: `bridge.tls_root_ca`).
    #[serde(default)]
    pub tls_root_ca: String,
}

/// Who may connect to a bridge's Unix socket.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SocketUsers {
    Owner,
    Group(String),
    Anyone,
}

impl AccessRule {
    /// `who` as a value, or why it is not one.
    pub fn socket_users(&self) -> Result<SocketUsers, &'static str> {
        match self.who.as_str() {
            "" | "owner" => Ok(SocketUsers::Owner),
            "anyone" => Ok(SocketUsers::Anyone),
            w => match w.strip_prefix("group:") {
                Some(g) if !g.is_empty() => Ok(SocketUsers::Group(g.to_string())),
                _ => Err("is not owner, group:NAME or anyone"),
            },
        }
    }
}

impl BridgeSection {
    /// The (CA, certificate, key) file names a TLS session uses, with `ca`
    /// in place of `tls_root_ca` when given; `None` unless all three are set.
    pub fn tls_names<'a>(&'a self, ca: &'a str) -> Option<[&'a str; 3]> {
        let ca = if ca.is_empty() { &self.tls_root_ca } else { ca };
        let names = [ca, &self.tls_certificate, &self.tls_private_key];
        names.iter().all(|f| !f.is_empty()).then_some(names)
    }

    /// What clients of `listen` may do: stop, or control with `allow_control`.
    pub fn listen_may(&self) -> Privilege {
        if self.allow_control {
            Privilege::Control
        } else {
            Privilege::Stop
        }
    }

    /// Whether `tls_*` are all given.
    pub fn has_tls(&self) -> bool {
        self.tls_names("").is_some()
    }
}

/// What is wrong with a zenoh endpoint a bridge would listen on, if
/// anything: `local` and absolute `unixsock-stream/` paths are fine; `tcp/`
/// must be loopback and allowed by `loopback_tcp`; `tls/` needs TLS
/// configured.
pub fn listen_problem(endpoint: &str, has_tls: bool, loopback_tcp: bool) -> Option<&'static str> {
    if endpoint == "local" {
        return None;
    }
    let Some((proto, address)) = endpoint.split_once('/') else {
        return Some("is not a zenoh endpoint such as local or tls/0.0.0.0:7447");
    };
    if proto == "unixsock-stream" {
        return if address.starts_with('/') {
            None
        } else {
            Some("needs an absolute socket path (unixsock-stream//run/cell/bridge.sock)")
        };
    }
    let Some((host, port)) = address.rsplit_once(':') else {
        return Some("has no port (tls/0.0.0.0:7447)");
    };
    if port.parse::<u16>().is_err() {
        return Some("has no valid port (tls/0.0.0.0:7447)");
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let loopback = host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback());
    match proto {
        "tcp" if loopback && loopback_tcp => None,
        "tcp" if loopback => Some(
            "is reachable by every user of this host: use \"local\" (an owner-only Unix socket), \
             tls/ with client certificates, or set bridge.loopback_tcp = true to accept that",
        ),
        "tls" if has_tls => None,
        "tls" => Some(
            "needs bridge.tls_root_ca, tls_certificate and tls_private_key: a TLS bridge \
             accepts only clients with a certificate",
        ),
        "tcp" => Some(
            "is not loopback: a bridge on another address must use tls/ with client certificates \
             (bridge.tls_root_ca, tls_certificate, tls_private_key)",
        ),
        _ => Some("has a protocol the bridge does not offer (local, unixsock-stream, tcp or tls)"),
    }
}

/// A config problem, naming the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    // The I/O error is in the message, not a `source`: an error chain
    // printed with `{:#}` would say it twice.
    #[error("cannot read config file {path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config file {path}: key `base` = {base:?}: {problem}")]
    Base {
        path: PathBuf,
        base: String,
        problem: String,
    },
    #[error("config file {path}: key `{key}` = {value}: {problem}")]
    Invalid {
        path: PathBuf,
        key: String,
        value: String,
        problem: &'static str,
    },
}

/// A config file is at most this long [bytes]: the shipped ones are 10 kB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads a config file: a regular file of at most `MAX_CONFIG_BYTES`, so
/// that `/dev/zero` or a FIFO is refused by name instead of read for ever.
pub fn read_capped(path: &Path) -> std::io::Result<String> {
    use std::io::Read;
    let file = std::fs::File::open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file",
        ));
    }
    let mut text = String::new();
    file.take(MAX_CONFIG_BYTES + 1).read_to_string(&mut text)?;
    if text.len() as u64 > MAX_CONFIG_BYTES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("longer than {MAX_CONFIG_BYTES} bytes"),
        ));
    }
    Ok(text)
}

impl CellConfig {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = read_capped(path).map_err(|error| ConfigError::Read {
            path: path.to_owned(),
            error,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates config text; `path` names it in errors and, when
    /// the text names a `base`, is where that base is looked for.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let parse_error = |e: &dyn std::fmt::Display| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().replace('\n', " | "),
        };
        let doc: toml::Table = text.parse().map_err(|e| parse_error(&e))?;
        let cfg: CellConfig = if doc.contains_key("base") {
            let merged = resolve(doc, path, &mut Vec::new())?;
            toml::Value::Table(merged)
                .try_into()
                .map_err(|e| parse_error(&e))?
        } else {
            // Straight from the text: its errors carry line and column.
            toml::from_str(text).map_err(|e| parse_error(&e))?
        };
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// The file the processes use: `$CELL_CONFIG`, else `config/cell.toml`.
    pub fn default_path() -> PathBuf {
        std::env::var_os("CELL_CONFIG")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("config/cell.toml"))
    }

    /// Tick period [ns].
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.cell.tick_hz).round() as u64
    }

    /// Tick period [s].
    pub fn period_s(&self) -> f64 {
        1.0 / self.cell.tick_hz
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let c = Checker { path };
        for rule in RULES {
            c.check(rule, self)?;
        }
        self.check_relations(&c)
    }

    /// What no single key's range can say.
    fn check_relations(&self, c: &Checker) -> Result<(), ConfigError> {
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
        let h = &self.handover;
        if h.tracking_error_bound_rad > k.max_reference_step_rad / 2.0 {
            return c.fail(
                "handover.tracking_error_bound_rad",
                h.tracking_error_bound_rad,
                "must be at most half of controller.max_reference_step_rad: the controller handed back would refuse the job",
            );
        }
        self.check_imperfections(c)?;
        let s = &self.supervisor;
        if s.feed_m_s > s.max_feed_m_s {
            return c.fail(
                "supervisor.feed_m_s",
                s.feed_m_s,
                "exceeds supervisor.max_feed_m_s",
            );
        }
        self.check_bridge(c)
    }
}

impl CellConfig {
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

/// `doc` (read from `path`) with its `base` chain merged under it: the base's
/// tables first, then this file's keys over them, table by table and key by
/// key. `seen` holds the files already on the chain, to refuse a loop.
fn resolve(
    mut doc: toml::Table,
    path: &Path,
    seen: &mut Vec<PathBuf>,
) -> Result<toml::Table, ConfigError> {
    let here = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_owned());
    seen.push(here);
    let Some(base) = doc.remove("base") else {
        return Ok(doc);
    };
    let fail = |base: &str, problem: String| ConfigError::Base {
        path: path.to_owned(),
        base: base.to_owned(),
        problem,
    };
    let name = match base {
        toml::Value::String(s) => s,
        other => {
            return Err(fail(
                &other.to_string(),
                "must be a file name (a string)".into(),
            ))
        }
    };
    let base_path = path.parent().unwrap_or(Path::new("")).join(&name);
    let canonical = std::fs::canonicalize(&base_path)
        .map_err(|e| fail(&name, format!("cannot read {}: {e}", base_path.display())))?;
    if seen.contains(&canonical) {
        return Err(fail(
            &name,
            format!(
                "{} is already on this file's base chain (a loop)",
                base_path.display()
            ),
        ));
    }
    let text = read_capped(&canonical)
        .map_err(|e| fail(&name, format!("cannot read {}: {e}", base_path.display())))?;
    let base_doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: base_path.clone(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
    let mut merged = resolve(base_doc, &base_path, seen)?;
    for (key, value) in doc {
        match (merged.get_mut(&key), value) {
            (Some(toml::Value::Table(under)), toml::Value::Table(over)) => {
                for (k, v) in over {
                    under.insert(k, v);
                }
            }
            (_, value) => {
                merged.insert(key, value);
            }
        }
    }
    Ok(merged)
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
struct Rule {
    key: &'static str,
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
const RULES: &[Rule] = &[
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

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cell.toml"))
            .unwrap()
    }

    fn config_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../config")
    }

    /// A recording keeps its cell's config as TOML (the logger writes it):
    /// read back, it is the same config, for every shipped file.
    #[test]
    fn a_config_written_as_toml_reads_back_the_same() {
        for name in ["cell.toml", "robot.toml"] {
            let cfg = CellConfig::load(&config_dir().join(name)).unwrap();
            let text = toml::to_string(&cfg).unwrap();
            let back = CellConfig::parse(&text, Path::new("kept")).unwrap();
            assert_eq!(back, cfg, "{name}");
        }
    }

    /// A number in a shipped file without a rule would go unchecked.
    #[test]
    fn every_number_in_the_file_has_a_rule() {
        for file in ["cell.toml", "robot.toml"] {
            let text = std::fs::read_to_string(config_dir().join(file)).unwrap();
            let doc: toml::Table = text.parse().unwrap();
            every_number_has_a_rule(&doc);
        }
    }

    fn every_number_has_a_rule(doc: &toml::Table) {
        for (section, table) in doc {
            if section == "base" {
                continue;
            }
            for (key, value) in table.as_table().unwrap() {
                let numeric = match value {
                    toml::Value::Integer(_) | toml::Value::Float(_) => true,
                    toml::Value::Array(a) => {
                        !a.is_empty() && a.iter().all(|x| x.is_float() || x.is_integer())
                    }
                    _ => false,
                };
                let name = format!("{section}.{key}");
                if numeric {
                    assert!(RULES.iter().any(|r| r.key == name), "no rule for {name}");
                }
            }
        }
    }

    #[test]
    fn shipped_config_is_valid() {
        CellConfig::parse(&shipped(), Path::new("cell.toml")).unwrap();
    }

    #[test]
    fn ideal_plant_has_every_imperfection_off() {
        let im = CellConfig::parse(&shipped(), Path::new("cell.toml"))
            .unwrap()
            .imperfections;
        let zeros = [
            im.backlash_rad,
            im.joint_stiffness_n_m_rad,
            im.joint_damping_n_m_s_rad,
            im.encoder_eccentricity_rad,
            im.current_noise_std_a,
            im.cogging_torque_n_m,
        ];
        assert!(zeros.iter().all(|&x| x == 0.0), "{im:?}");
        assert_eq!(im.current_offset_a, [0.0; 3]);
        assert!(im.all_off());
        let factors = [
            im.plant_mass_factor,
            im.plant_rotor_inertia_factor,
            im.plant_torque_constant_factor,
        ];
        assert_eq!(factors, [1.0; 3]);
    }

    /// robot.toml is cell.toml with its own keys over it, nothing else.
    #[test]
    fn robot_config_is_cell_with_its_imperfections() {
        let robot = CellConfig::load(&config_dir().join("robot.toml")).unwrap();
        let cell = CellConfig::load(&config_dir().join("cell.toml")).unwrap();
        assert!(robot.imperfections.joint_stiffness_n_m_rad > 0.0);
        assert!(robot.imperfections.backlash_rad > 0.0);
        assert_ne!(robot.imperfections, cell.imperfections);
        // Keys robot.toml does not name come from the base, within a table too.
        let same = CellConfig {
            imperfections: cell.imperfections.clone(),
            ..robot.clone()
        };
        assert_eq!(same, cell);
        assert_eq!(robot.imperfections.cogging_periods_per_rev, 6);
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cell-config-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn base_overrides_key_by_key() {
        let dir = temp_dir("merge");
        std::fs::write(dir.join("cell.toml"), shipped()).unwrap();
        std::fs::write(
            dir.join("over.toml"),
            "base = \"cell.toml\"\n[masses]\nplate_kg = 0.009\n",
        )
        .unwrap();
        let cfg = CellConfig::load(&dir.join("over.toml")).unwrap();
        assert_eq!(cfg.masses.plate_kg, 0.009);
        assert_eq!(cfg.masses.payload_kg, 0.001);
        // A value the base would refuse is named, with the overlay's path.
        std::fs::write(
            dir.join("bad.toml"),
            "base = \"cell.toml\"\n[masses]\nplate_kg = -1.0\n",
        )
        .unwrap();
        let e = CellConfig::load(&dir.join("bad.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("masses.plate_kg") && e.contains("bad.toml"),
            "{e}"
        );
        std::fs::write(
            dir.join("typo.toml"),
            "base = \"cell.toml\"\n[masses]\nplate_kgs = 1.0\n",
        )
        .unwrap();
        let e = CellConfig::load(&dir.join("typo.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("plate_kgs"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn missing_or_looping_base_is_named() {
        let dir = temp_dir("base");
        std::fs::write(dir.join("a.toml"), "base = \"nowhere.toml\"\n").unwrap();
        let e = CellConfig::load(&dir.join("a.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("base") && e.contains("nowhere.toml") && e.contains("a.toml"),
            "{e}"
        );
        std::fs::write(dir.join("b.toml"), "base = \"c.toml\"\n").unwrap();
        std::fs::write(dir.join("c.toml"), "base = \"b.toml\"\n").unwrap();
        let e = CellConfig::load(&dir.join("b.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("base") && e.contains("loop"), "{e}");
        std::fs::write(dir.join("d.toml"), "base = \"d.toml\"\n").unwrap();
        let e = CellConfig::load(&dir.join("d.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("loop"), "{e}");
        std::fs::write(dir.join("e.toml"), "base = 3\n").unwrap();
        let e = CellConfig::load(&dir.join("e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("base"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn backlash_needs_a_stiffness() {
        let text = shipped().replace("backlash_rad = 0.0", "backlash_rad = 0.001");
        let e = CellConfig::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("imperfections.backlash_rad"), "{e}");
        let text = shipped().replace(
            "joint_stiffness_n_m_rad = 0.0",
            "joint_stiffness_n_m_rad = 1.0e6",
        );
        let e = CellConfig::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("imperfections.joint_stiffness_n_m_rad") && e.contains("substeps"),
            "{e}"
        );
    }

    #[test]
    fn missing_key_is_named() {
        let text = shipped().replace("forearm_m = ", "# forearm_m = ");
        let e = CellConfig::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("forearm_m") && e.contains("x.toml"), "{e}");
    }

    #[test]
    fn unknown_key_is_named() {
        let text = shipped().replace("[geometry]", "[geometry]\nforarm_m = 1.0");
        let e = CellConfig::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("forarm_m"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let text = shipped().replace("plate_kg = 0.008", "plate_kg = \"heavy\"");
        let e = CellConfig::parse(&text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("plate_kg"), "{e}");
    }

    #[test]
    fn impossible_values_are_named() {
        for (from, to, key) in [
            ("plate_kg = 0.008", "plate_kg = -0.008", "masses.plate_kg"),
            ("tick_hz = 20000.0", "tick_hz = 0.0", "cell.tick_hz"),
            ("substeps = 1", "substeps = 0", "plant.substeps"),
            (
                "cc_c = [350.0, 350.0, 350.0]",
                "cc_c = [350.0, -1.0, 350.0]",
                "controller.cc_c[1]",
            ),
            (
                "watchdog_timeout_ns = 5000000",
                "watchdog_timeout_ns = 60000",
                "drive.watchdog_timeout_ns",
            ),
            (
                "lockstep_reference_wait_ms = 1000",
                "lockstep_reference_wait_ms = 1500",
                "controller.lockstep_reference_wait_ms",
            ),
            (
                "tracking_error_bound_rad = 0.5 ",
                "tracking_error_bound_rad = 1.5 ",
                "handover.tracking_error_bound_rad",
            ),
        ] {
            assert!(shipped().contains(from), "{from}");
            let e =
                CellConfig::parse(&shipped().replace(from, to), Path::new("x.toml")).unwrap_err();
            assert!(e.to_string().contains(key), "{e}");
        }
    }

    #[test]
    fn a_bridge_off_loopback_needs_tls_with_client_certificates() {
        for ok in ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447"] {
            assert_eq!(listen_problem(ok, false, true), None, "{ok}");
            let p = listen_problem(ok, false, false).unwrap_or_else(|| panic!("{ok} accepted"));
            assert!(
                p.contains("every user") && p.contains("loopback_tcp"),
                "{p}"
            );
        }
        for ok in ["local", "unixsock-stream//run/cell/b.sock"] {
            assert_eq!(listen_problem(ok, false, false), None, "{ok}");
        }
        assert_eq!(listen_problem("tls/0.0.0.0:7447", true, false), None);
        for (bad, why) in [
            ("tcp/0.0.0.0:7447", "not loopback"),
            ("tcp/10.1.2.3:7447", "not loopback"),
            ("tls/0.0.0.0:7447", "tls_root_ca"),
            ("tls/127.0.0.1:7447", "tls_root_ca"),
            ("udp/127.0.0.1:7447", "protocol"),
            ("127.0.0.1:7447", "not a zenoh endpoint"),
            ("tcp/127.0.0.1", "port"),
            ("tcp/127.0.0.1:99999", "port"),
            ("unixsock-stream/relative.sock", "absolute"),
        ] {
            let p = listen_problem(bad, false, true).unwrap_or_else(|| panic!("{bad} accepted"));
            assert!(p.contains(why), "{bad}: {p}");
        }
        let open = shipped().replace(r#"listen = ["local"]"#, r#"listen = ["tcp/0.0.0.0:7447"]"#);
        let e = CellConfig::parse(&open, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bridge.listen[0]") && e.contains("tls/"), "{e}");
    }

    #[test]
    fn access_rules_are_checked_by_their_key() {
        let with = |rules: &str| {
            CellConfig::parse(&format!("{}\n{rules}", shipped()), Path::new("x.toml"))
                .map(|c| c.bridge.access)
                .map_err(|e| e.to_string())
        };
        let ok = with(
            "[[bridge.access]]\nlisten = \"unixsock-stream//run/cell/w.sock\"\nmay = \"watch\"\nwho = \"group:ops\"\n",
        )
        .unwrap();
        assert_eq!(ok[0].may, Privilege::Watch);
        assert_eq!(ok[0].socket_users(), Ok(SocketUsers::Group("ops".into())));
        for (rule, key, says) in [
            (
                "listen = \"local\"\nmay = \"watch\"",
                "bridge.access[0].listen",
                "owner's socket",
            ),
            (
                "listen = \"unixsock-stream//a.sock\"\nmay = \"all\"",
                "may",
                "unknown variant",
            ),
            (
                "listen = \"unixsock-stream//a.sock\"\nmay = \"stop\"\nwho = \"root\"",
                "bridge.access[0].who",
                "group:NAME",
            ),
            (
                "listen = \"tls/0.0.0.0:7448\"\nmay = \"stop\"",
                "bridge.access[0].listen",
                "tls_root_ca",
            ),
            (
                "listen = \"tcp/127.0.0.1:7448\"\nmay = \"watch\"",
                "bridge.access[0].listen",
                "every user",
            ),
            (
                "listen = \"unixsock-stream//a.sock\"\nmay = \"stop\"\ntls_root_ca = \"ca.pem\"",
                "tls_root_ca",
                "tls/ endpoints only",
            ),
        ] {
            let e = with(&format!("[[bridge.access]]\n{rule}\n")).unwrap_err();
            assert!(e.contains(key) && e.contains(says), "{rule}: {e}");
        }
        let twice = "[[bridge.access]]\nlisten = \"unixsock-stream//a.sock\"\nmay = \"watch\"\n";
        let e = with(&format!("{twice}{twice}")).unwrap_err();
        assert!(
            e.contains("bridge.access[1].listen") && e.contains("one endpoint, one privilege"),
            "{e}"
        );
    }
}
