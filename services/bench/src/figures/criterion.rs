//! Criterion's estimates (`cargo bench` ran first, scripts/bench.sh): the
//! means of `Cycle::step` and of the 10 s job's build, for the compute and
//! trajectory rows.

use super::trajectory;
use crate::stats::ratio;
use crate::table::{us, Row};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The benchmarks the table shows, by criterion id.
const IDS: [&str; 4] = [
    "cycle/empty",
    "cycle/ijc",
    "cycle/cc",
    "trajectory/build_job_10s_20khz",
];

/// Estimates by benchmark id, those criterion had written.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Criterion(pub BTreeMap<String, Estimate>);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Estimate {
    pub mean_ns: Option<f64>,
    pub median_ns: Option<f64>,
}

/// The estimates under criterion's output directory `dir`.
pub fn read(dir: &Path) -> Criterion {
    let mut m = BTreeMap::new();
    for id in IDS {
        let p = dir.join(id).join("new/estimates.json");
        if let Ok(t) = std::fs::read_to_string(&p) {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&t) {
                m.insert(
                    id.to_string(),
                    Estimate {
                        mean_ns: v["mean"]["point_estimate"].as_f64(),
                        median_ns: v["median"]["point_estimate"].as_f64(),
                    },
                );
            }
        }
    }
    Criterion(m)
}

impl Criterion {
    fn mean_ns(&self, id: &str) -> f64 {
        self.0.get(id).and_then(|e| e.mean_ns).unwrap_or(f64::NAN)
    }

    /// Under the compute figure's rows.
    pub fn cycle_rows(&self) -> Vec<Row> {
        if !self.0.contains_key("cycle/cc") {
            return Vec::new();
        }
        let (cc, ijc) = (self.mean_ns("cycle/cc"), self.mean_ns("cycle/ijc"));
        vec![
            Row::new("  criterion Cycle::step mean CC / IJC", us(cc), us(ijc))
                .ratio(ratio(cc, ijc)),
        ]
    }

    /// Under the trajectory figure's rows.
    pub fn trajectory_rows(&self) -> Vec<Row> {
        let id = "trajectory/build_job_10s_20khz";
        if !self.0.contains_key(id) {
            return Vec::new();
        }
        let ms = self.mean_ns(id) / 1e6;
        vec![Row::new(
            "  criterion build_job_10s_20khz mean",
            format!("{ms:.1} ms"),
            "",
        )
        .goal("<= 100 ms", trajectory::goal_met(ms))]
    }
}
