//! Where a tool finds the cell's config when it is not given one: the way
//! every command of the cell looks, so that each works from any directory.
//!
//! In order: `--config`, `$CELL_CONFIG`, the file the cell running in this
//! domain was started with (its supervisor says), `config/cell.toml` under the
//! working directory, and `config/cell.toml` beside the installed binaries
//! (the repository a `target/release` binary was built in).

use std::path::{Path, PathBuf};
use std::time::Duration;

/// Where a config file came from, for messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Given,
    Env,
    RunningCell,
    WorkingDir,
    Install,
}

impl Source {
    pub fn text(self) -> &'static str {
        match self {
            Source::Given => "--config",
            Source::Env => "$CELL_CONFIG",
            Source::RunningCell => "the running cell's",
            Source::WorkingDir => "the working directory's",
            Source::Install => "the installation's",
        }
    }
}

const RELATIVE: &str = "config/cell.toml";

/// The config file to use, or `None` when no place has one. `ask_cell`
/// lets the running cell of this domain be asked (a local tool; a remote
/// cell's path means nothing here).
pub fn config_file(explicit: Option<&Path>, ask_cell: bool) -> Option<(PathBuf, Source)> {
    if let Some(p) = explicit {
        return Some((p.to_path_buf(), Source::Given));
    }
    if let Some(p) = std::env::var_os("CELL_CONFIG").filter(|p| !p.is_empty()) {
        return Some((PathBuf::from(p), Source::Env));
    }
    if ask_cell {
        if let Some(p) = running_cell_config() {
            return Some((p, Source::RunningCell));
        }
    }
    let here = PathBuf::from(RELATIVE);
    if here.is_file() {
        return Some((here, Source::WorkingDir));
    }
    beside_binaries().map(|p| (p, Source::Install))
}

/// `config_file`, or an error naming the places it looked.
pub fn find(explicit: Option<&Path>, ask_cell: bool) -> anyhow::Result<PathBuf> {
    config_file(explicit, ask_cell)
        .map(|(p, _)| p)
        .ok_or_else(|| anyhow::anyhow!("no cell config found (looked at {})", places()))
}

/// Where `config_file` found nothing: the places it looked, for an error.
pub fn places() -> String {
    format!("--config, $CELL_CONFIG, the running cell, ./{RELATIVE}, {RELATIVE} above the binaries")
}

/// The config file the cell of this domain runs with, when one runs here.
fn running_cell_config() -> Option<PathBuf> {
    use crate::rpc::{decode, encode, Request, Response};
    let domain = crate::ipc::domain().ok()?;
    if crate::ipc::live_nodes(&domain)
        .ok()?
        .iter()
        .all(|n| n != crate::process::Process::Supervisor.name())
    {
        return None;
    }
    let node = crate::ipc::node(&format!("cell-locate-{}", std::process::id()), false).ok()?;
    let answer = crate::ipc::call(
        &node,
        &encode(&Request::Status).ok()?,
        Duration::from_secs(2),
    )
    .ok()?;
    match decode::<Response>(&answer).ok()? {
        Response::Status(s) => {
            Some(PathBuf::from(s.config)).filter(|p| p.is_absolute() && p.is_file())
        }
        _ => None,
    }
}

/// `config/cell.toml` in a directory above the running binary.
fn beside_binaries() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    exe.parent()?
        .ancestors()
        .map(|d| d.join(RELATIVE))
        .find(|p| p.is_file())
}
