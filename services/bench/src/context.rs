//! What every figure needs: the cell's binaries and config, whether the run
//! is the short one, and private iceoryx2 domain names.

use crate::sys;
use anyhow::{bail, Context, Result};
use cell_shared::config::CellConfig;
use std::path::PathBuf;
use std::time::Duration;

pub struct Ctx {
    /// Directory of the cell's release binaries.
    pub bins: PathBuf,
    pub config_path: PathBuf,
    pub cfg: CellConfig,
    /// Short runs: fewer samples, runs and seconds (noisier figures).
    pub quick: bool,
    /// Part of every domain name, so that two benches never share one.
    tag: String,
}

impl Ctx {
    /// `bin_dir` defaults to this binary's directory, `config` to
    /// `$CELL_CONFIG` or config/cell.toml.
    pub fn new(bin_dir: Option<PathBuf>, config: Option<PathBuf>, quick: bool) -> Result<Ctx> {
        let bins = match bin_dir {
            Some(d) => d,
            None => std::env::current_exe()?
                .parent()
                .context("binary directory")?
                .to_path_buf(),
        };
        for b in [
            "cell-hal",
            "cell-controller",
            "cell-supervisor",
            "cellctl",
            "cell-logger",
        ] {
            if !bins.join(b).exists() {
                bail!(
                    "{} not found: build the cell first (cargo build --release --bins)",
                    bins.join(b).display()
                );
            }
        }
        let config_path = config.unwrap_or_else(CellConfig::default_path);
        let cfg = CellConfig::load(&config_path)?;
        Ok(Ctx {
            bins,
            config_path,
            cfg,
            quick,
            tag: format!("{}", std::process::id() % 100_000),
        })
    }

    /// A domain of this run's own for `what`.
    pub fn domain(&self, what: &str) -> String {
        format!("bench{}{}", self.tag, what)
    }
}

/// Takes the machine-wide cell lock (see [`sys::lock`]), saying so when a
/// test cell held it.
pub fn lock() -> Result<sys::CellLock> {
    let (l, waited) = sys::lock().context("taking the cell lock")?;
    if waited > Duration::from_millis(100) {
        crate::say(&format!(
            "waited {:.1} s for the cell lock (a test cell was running)",
            waited.as_secs_f64()
        ));
    }
    Ok(l)
}
