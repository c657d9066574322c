//! Cell configuration: `config/cell.toml`.
//!
//! Two stages: serde parses the file strictly (`deny_unknown_fields`, every key
//! required, so a typo or a missing key fails with its name), then `validate`
//! checks units and physical limits and names the offending key. Nothing here
//! has a silent default: every number lives in the file, documented there.

mod bridge;
mod cell;
mod control;
mod file;
mod robot;
mod validate;

pub use bridge::{listen_problem, AccessRule, BridgeSection, Privilege, SocketUsers};
pub use cell::{CellSection, LockstepWait, Placement, Realtime};
pub use control::{ControllerSection, HandoverSection, NominalInertia, SupervisorSection};
pub use file::{read_capped, MAX_CONFIG_BYTES};
pub use robot::{Drive, Encoder, Geometry, Imperfections, Masses, Motor, PlantSection};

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
            let merged = file::resolve(doc, path, &mut Vec::new())?;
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
}

#[cfg(test)]
mod tests {
    use super::validate::RULES;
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
            (
                "shadow_timeout_ms = 1000 ",
                "shadow_timeout_ms = 1001 ",
                "handover.shadow_timeout_ms",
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
