//! `cargo run --release -p cell-logger --example report -- FILE.mcap [PLOT_DIR] [--csv DIR]`
//!
//! The library's report and CSV export from the command line, until `cellctl
//! report` and `cellctl export` wrap them.

use anyhow::{Context, Result};
use std::path::PathBuf;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let file: PathBuf = args
        .next()
        .context("usage: report FILE.mcap [PLOT_DIR] [--csv DIR]")?
        .into();
    let mut plots: Option<PathBuf> = None;
    let mut csv: Option<PathBuf> = None;
    while let Some(a) = args.next() {
        if a == "--csv" {
            csv = Some(args.next().context("--csv needs a directory")?.into());
        } else {
            plots = Some(a.into());
        }
    }
    let r = cell_logger::report(&file, plots.as_deref())?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    if let Some(dir) = csv {
        for f in cell_logger::export_csv(&file, &dir)? {
            eprintln!("wrote {}", f.display());
        }
    }
    Ok(())
}
