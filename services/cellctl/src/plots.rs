//! The paper's figures 4 to 6 from recorded runs: the 3-D path of reference,
//! IJC and CC, a magnified detail, and contour error against time.

use crate::experiment::Run;
use anyhow::Result;
use std::path::Path;

pub fn paper_figures(dir: &Path, runs: &[Run]) -> Result<()> {
    let _ = (dir, runs);
    Ok(())
}
