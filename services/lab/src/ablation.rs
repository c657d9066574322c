//! `cellctl experiment ablation`: the paper's comparison at 8 cm/s (IJC and
//! CC, 1 mm offset start, lockstep) on the realistic plant with each of its
//! imperfections alone, all together and none.
//!
//! The plant is fixed when the HAL starts, so each variant runs in a cell of
//! its own: the cell's binaries from this program's directory, in a private
//! iceoryx2 domain, with a config that takes the realistic plant as its
//! `base` and switches every other imperfection off. The operator's own cell
//! is not touched. Each run's summary comes from `cellctl run --wait --json`
//! in that domain.

use crate::experiment::{PAPER_CC, PAPER_IJC};
use anyhow::{anyhow, bail, Context, Result};
use cell_harness::Cell;
use cell_shared::config::{CellConfig, Law};
use cell_shared::process::Process;
use cell_shared::rpc::JobSummary;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The feed of the paper's comparison [m/s].
const FEED_M_S: f64 = 0.08;

/// A variant: its name, what it is, and the `[imperfections]` keys it
/// leaves as the realistic plant has them (every other one is switched off).
struct Variant {
    name: &'static str,
    what: &'static str,
    keep: &'static [&'static str],
}

/// Every imperfection key with the value that switches it off.
const OFF: &[(&str, &str)] = &[
    ("backlash_rad", "0.0"),
    ("joint_stiffness_n_m_rad", "0.0"),
    ("joint_damping_n_m_s_rad", "0.0"),
    ("encoder_eccentricity_rad", "0.0"),
    ("current_noise_std_a", "0.0"),
    ("current_offset_a", "[0.0, 0.0, 0.0]"),
    ("cogging_torque_n_m", "0.0"),
    ("plant_mass_factor", "1.0"),
    ("plant_rotor_inertia_factor", "1.0"),
    ("plant_torque_constant_factor", "1.0"),
];

const VARIANTS: &[Variant] = &[
    Variant {
        name: "none",
        what: "the ideal plant",
        keep: &[],
    },
    Variant {
        name: "compliance",
        what: "joint stiffness and damping",
        keep: &["joint_stiffness_n_m_rad", "joint_damping_n_m_s_rad"],
    },
    Variant {
        name: "backlash",
        what: "gearhead backlash (with the joint compliance, its contact law)",
        keep: &[
            "backlash_rad",
            "joint_stiffness_n_m_rad",
            "joint_damping_n_m_s_rad",
        ],
    },
    Variant {
        name: "eccentricity",
        what: "encoder eccentricity",
        keep: &["encoder_eccentricity_rad"],
    },
    Variant {
        name: "current",
        what: "current-measurement noise and offset",
        keep: &["current_noise_std_a", "current_offset_a"],
    },
    Variant {
        name: "cogging",
        what: "cogging torque",
        keep: &["cogging_torque_n_m"],
    },
    Variant {
        name: "mismatch",
        what: "plant masses, rotor inertia and torque constant off the nominal model",
        keep: &[
            "plant_mass_factor",
            "plant_rotor_inertia_factor",
            "plant_torque_constant_factor",
        ],
    },
    Variant {
        name: "all",
        what: "every imperfection of the realistic plant",
        keep: &[
            "backlash_rad",
            "joint_stiffness_n_m_rad",
            "joint_damping_n_m_s_rad",
            "encoder_eccentricity_rad",
            "current_noise_std_a",
            "current_offset_a",
            "cogging_torque_n_m",
            "plant_mass_factor",
            "plant_rotor_inertia_factor",
            "plant_torque_constant_factor",
        ],
    },
];

/// One variant's two runs.
#[derive(Debug, Serialize)]
pub struct Row {
    pub variant: String,
    pub what: String,
    pub ijc: JobSummary,
    pub cc: JobSummary,
    /// CC over IJC, steady-state mean and max (measured).
    pub cc_over_ijc_steady_mean: f64,
    pub cc_over_ijc_steady_max: f64,
    /// The same on the true contour error.
    pub true_cc_over_ijc_steady_mean: f64,
}

/// The config of `variant`: `plant` as its base, the other imperfections off.
fn variant_config(plant: &Path, variant: &Variant) -> String {
    let mut text = format!(
        "# cellctl experiment ablation, variant {}: {}\nbase = {:?}\n\n[imperfections]\n",
        variant.name,
        variant.what,
        plant.display().to_string()
    );
    for (key, off) in OFF {
        if !variant.keep.contains(key) {
            text += &format!("{key} = {off}\n");
        }
    }
    text
}

/// One job of the paper's comparison in a variant's cell, to its summary.
fn run(cell: &Cell, law: Law) -> Result<JobSummary> {
    let feed = FEED_M_S.to_string();
    let out = cell.cellctl(&[
        "run",
        "--controller",
        law.name(),
        "--feed",
        &feed,
        "--offset-start",
        "--wait",
        "--json",
        "--timeout",
        "600",
    ])?;
    if !out.status.success() {
        bail!(
            "{law} in domain {}: {}",
            cell.domain,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    serde_json::from_slice(&out.stdout)
        .map_err(|e| anyhow!("{law} in domain {}: unreadable summary: {e}", cell.domain))
}

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        f64::NAN
    }
}

pub fn ablation(plant: &Path, out: &Path, as_json: bool) -> Result<()> {
    let plant = realistic_plant(plant)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let bins = cell_bins()?;
    let steps = crate::progress::Steps::new("ablation", VARIANTS.len() as u64, as_json);
    let mut rows = Vec::new();
    for (i, v) in VARIANTS.iter().enumerate() {
        rows.push(run_variant(&plant, &bins, out, i, v, &steps)?);
    }
    let json = summary_json(&plant, &rows);
    std::fs::write(
        out.join("ablation.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&json)?);
        return Ok(());
    }
    print_table(&plant, &rows);
    println!("\nconfigs, logs and ablation.json in {}", out.display());
    Ok(())
}

/// `plant`, canonical, once it is known to load with something to ablate:
/// every variant is built on it.
fn realistic_plant(plant: &Path) -> Result<PathBuf> {
    let cfg = CellConfig::load(plant)?;
    if cfg.imperfections.all_off() {
        bail!(
            "{} has no imperfection switched on: nothing to ablate (use config/robot.toml)",
            plant.display()
        );
    }
    plant
        .canonicalize()
        .with_context(|| format!("config {}", plant.display()))
}

/// This program's directory, once every cell binary is found in it.
fn cell_bins() -> Result<PathBuf> {
    let bins: PathBuf = std::env::current_exe()?
        .parent()
        .context("this program's directory")?
        .to_path_buf();
    for b in Process::CELL.map(Process::name) {
        if !bins.join(b).exists() {
            bail!(
                "{} not found: build the cell first (cargo build --release --bins)",
                bins.join(b).display()
            );
        }
    }
    Ok(bins)
}

/// Variant `v` (the `i`th) in a cell of its own: its config, its two runs.
fn run_variant(
    plant: &Path,
    bins: &Path,
    out: &Path,
    i: usize,
    v: &Variant,
    steps: &crate::progress::Steps,
) -> Result<Row> {
    let path = out.join(format!("ablation-{}.toml", v.name));
    std::fs::write(&path, variant_config(plant, v))
        .with_context(|| format!("writing {}", path.display()))?;
    // The variant's config must load before a cell is started on it.
    CellConfig::load(&path)?;
    steps.doing(format!("{}: {}", v.name, v.what));
    let domain = format!("abl{}v{i}", std::process::id());
    let cell = Cell::builder(bins, &domain)
        .dir(out.join(format!("logs-{}", v.name)))
        .keep_logs(true)
        .config(&path)
        .start()?;
    let ijc = run(&cell, Law::Ijc)?;
    let cc = run(&cell, Law::Cc)?;
    drop(cell);
    steps.done_one();
    Ok(Row::new(v, ijc, cc))
}

impl Row {
    fn new(v: &Variant, ijc: JobSummary, cc: JobSummary) -> Row {
        Row {
            variant: v.name.into(),
            what: v.what.into(),
            cc_over_ijc_steady_mean: ratio(
                cc.steady_mean_contour_error_m,
                ijc.steady_mean_contour_error_m,
            ),
            cc_over_ijc_steady_max: ratio(
                cc.steady_max_contour_error_m,
                ijc.steady_max_contour_error_m,
            ),
            true_cc_over_ijc_steady_mean: ratio(
                cc.true_steady_mean_contour_error_m,
                ijc.true_steady_mean_contour_error_m,
            ),
            ijc,
            cc,
        }
    }
}

/// What `ablation.json` holds (and `--json` prints).
fn summary_json(plant: &Path, rows: &[Row]) -> serde_json::Value {
    let paper = serde_json::json!({
        "ijc": {"mean_contour_error_m": PAPER_IJC.0, "max_contour_error_m": PAPER_IJC.1},
        "cc": {"mean_contour_error_m": PAPER_CC.0, "max_contour_error_m": PAPER_CC.1},
        "cc_over_ijc_mean": PAPER_CC.0 / PAPER_IJC.0,
        "cc_over_ijc_max": PAPER_CC.1 / PAPER_IJC.1,
    });
    serde_json::json!({
        "plant": plant.display().to_string(),
        "feed_m_s": FEED_M_S,
        "steady_after_feed_start_s": cell_shared::contour::STEADY_AFTER_S,
        "variants": rows,
        "paper": paper,
    })
}

fn um(v: f64) -> f64 {
    v * 1e6
}

fn print_table(plant: &Path, rows: &[Row]) {
    println!(
        "ablation on {} at {FEED_M_S} m/s, 1 mm offset start, lockstep. Steady state: from {} s \
         after the constant feed starts to its end. Measured: from the encoders; true: the \
         emulator's platform. [um]",
        plant.display(),
        cell_shared::contour::STEADY_AFTER_S
    );
    println!(
        "{:<13} {:>9} {:>9} {:>9} {:>9}   {:>9} {:>9} {:>9} {:>9}   {:>7} {:>7} {:>7}",
        "variant",
        "IJC mean",
        "IJC max",
        "true mean",
        "true max",
        "CC mean",
        "CC max",
        "true mean",
        "true max",
        "CC/IJC",
        "max",
        "true"
    );
    for r in rows {
        print_row(r);
    }
    print_paper_row();
}

fn print_row(r: &Row) {
    let (i, c) = (&r.ijc, &r.cc);
    println!(
        "{:<13} {:>9.2} {:>9.2} {:>9.2} {:>9.2}   {:>9.2} {:>9.2} {:>9.2} {:>9.2}   {:>7.3} {:>7.3} {:>7.3}",
        r.variant,
        um(i.steady_mean_contour_error_m),
        um(i.steady_max_contour_error_m),
        um(i.true_steady_mean_contour_error_m),
        um(i.true_steady_max_contour_error_m),
        um(c.steady_mean_contour_error_m),
        um(c.steady_max_contour_error_m),
        um(c.true_steady_mean_contour_error_m),
        um(c.true_steady_max_contour_error_m),
        r.cc_over_ijc_steady_mean,
        r.cc_over_ijc_steady_max,
        r.true_cc_over_ijc_steady_mean,
    );
}

fn print_paper_row() {
    println!(
        "{:<13} {:>9.2} {:>9.2} {:>9} {:>9}   {:>9.2} {:>9.2} {:>9} {:>9}   {:>7.3} {:>7.3} {:>7}",
        "paper",
        um(PAPER_IJC.0),
        um(PAPER_IJC.1),
        "-",
        "-",
        um(PAPER_CC.0),
        um(PAPER_CC.1),
        "-",
        "-",
        PAPER_CC.0 / PAPER_IJC.0,
        PAPER_CC.1 / PAPER_IJC.1,
        "-"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_switches_off_what_it_does_not_keep() {
        for v in VARIANTS {
            for k in v.keep {
                assert!(
                    OFF.iter().any(|(o, _)| o == k),
                    "{}: unknown key {k}",
                    v.name
                );
            }
            let text = variant_config(Path::new("/x/robot.toml"), v);
            for (k, _) in OFF {
                assert_eq!(
                    text.contains(&format!("\n{k} = ")),
                    !v.keep.contains(k),
                    "{}: {k}",
                    v.name
                );
            }
        }
    }
}
