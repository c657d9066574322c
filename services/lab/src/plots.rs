//! The paper's figures 4 to 6 from recorded runs: the 3-D path of reference,
//! IJC and CC, a magnified detail, and contour error against time.

use crate::series::Run;
use anyhow::Result;
use cell_readers::plots;
use std::path::Path;

pub fn paper_figures(dir: &Path, runs: &[&Run]) -> Result<()> {
    for feed in [0.04, 0.08, 0.16] {
        let at: Vec<&Run> = runs
            .iter()
            .copied()
            .filter(|r| r.summary.feed_m_s == feed)
            .collect();
        let Some(first) = at.first() else { continue };
        let tag = format!("{:.0}mm_s", feed * 1000.0);
        let mut series: Vec<(&str, &[[f64; 3]])> = vec![("reference", &first.x_ref_m)];
        for r in &at {
            series.push((r.summary.controller.as_str(), &r.x_m));
        }
        plots::path_3d(
            &dir.join(format!("fig4_path_{tag}.png")),
            &format!("Spiral at {feed} m/s: reference, IJC and CC"),
            &series,
        )?;
        // The detail is centred a quarter of the way along, away from the offset start.
        if let Some(c) = first.x_ref_m.get(first.x_ref_m.len() / 4) {
            plots::path_3d_detail(
                &dir.join(format!("fig5_detail_{tag}.png")),
                &format!("Detail at {feed} m/s (0.4 mm cube)"),
                &series,
                *c,
                0.2e-3,
            )?;
        }
        let errors: Vec<(&str, &[f64], &[f64])> = at
            .iter()
            .map(|r| {
                (
                    r.summary.controller.as_str(),
                    r.t_s.as_slice(),
                    r.e_m.as_slice(),
                )
            })
            .collect();
        plots::error_vs_time(
            &dir.join(format!("fig6_contour_error_{tag}.png")),
            &format!("Contour error at {feed} m/s"),
            &errors,
        )?;
    }
    Ok(())
}
