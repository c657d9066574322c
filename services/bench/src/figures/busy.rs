//! Figure 4, busy machine: the realtime cell beside loads a cell's PC runs
//! (`cell_lab::load`: a, b and d), against the best bare exchange under
//! the same load, side by side in one run. Per load: the load starts, every
//! bare exchange runs under it, then a fresh cell runs 20 default jobs back
//! to back, then the load stops. The hypervisor's steal time over each
//! part says what the machine took.

use super::realtime::{baseline, jobs_window, Window, GOAL_RATIO};
use crate::cell;
use crate::table::{js, pct, Row};
use anyhow::{Context, Result};
use cell_lab::exchange::{Setup, Stats};
use cell_lab::load::{self, Kind, Load};
use cell_shared::config::CellConfig;
use cell_shared::config::ClockMode;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// The loads of the busy-machine rows.
pub const LOADS: [Kind; 3] = [Kind::Busy, Kind::TwoBusy, Kind::Build];

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct BusyRow {
    pub load: String,
    pub name: String,
    pub cell: Window,
    /// The best bare exchange under this load, and the cell's own setup's.
    pub best: Stats,
    pub cells_own: Stats,
    /// Steal time during the cell's window and during the bare exchanges [%].
    pub steal_cell_percent: f64,
    pub steal_bare_percent: f64,
}

impl BusyRow {
    pub fn missed_ratio(&self) -> f64 {
        let (c, b) = (
            self.cell.rate(self.cell.missed_commands),
            self.best.rate(self.best.missed),
        );
        if c == 0.0 && b == 0.0 {
            1.0
        } else {
            c / b
        }
    }

    /// Missed commands within the goal ratio of the bare exchange's, or
    /// within a count or two (both near zero); and no job failed.
    pub fn met(&self) -> bool {
        let (c, b) = (
            self.cell.rate(self.cell.missed_commands),
            self.best.rate(self.best.missed),
        );
        (c <= GOAL_RATIO * b || c - b <= 1e-4) && self.cell.jobs_failed.is_empty()
    }
}

/// Each load of `LOADS` in turn: bare exchanges of `bare_s` each, then the
/// cell for `jobs` default jobs.
pub fn measure(
    bins: &Path,
    config: &Path,
    cfg: &CellConfig,
    domain: &dyn Fn(&str) -> String,
    jobs: u64,
    bare_s: f64,
) -> Result<Vec<BusyRow>> {
    let exe = std::env::current_exe().context("own executable")?;
    let mut rows = Vec::new();
    for kind in LOADS {
        crate::say(&format!(
            "realtime, busy machine: load {} ({})",
            kind.letter(),
            kind.name()
        ));
        let running = Load::start(kind, &exe, "load-child")?;
        std::thread::sleep(Duration::from_secs(1));
        let before = load::steal_now();
        let mut bare: Vec<Stats> = Vec::new();
        let own = Setup::of_config(&cfg.realtime);
        let mut setups = Setup::all();
        if !setups.contains(&own) {
            setups.push(own);
        }
        for (i, s) in setups.iter().enumerate() {
            let d = domain(&format!("busy{}{i}", kind.letter()));
            bare.push(baseline(&d, *s, bare_s, cfg.period_ns())?);
        }
        let steal_bare = load::steal_share(before, load::steal_now()) * 100.0;
        let name = domain(&format!("busyrt{}", kind.letter()));
        let mut c = cell::start(bins, config, &name, ClockMode::Realtime)?;
        std::thread::sleep(Duration::from_millis(500));
        let before = load::steal_now();
        let w = jobs_window(&mut c, jobs)?;
        let steal_cell = load::steal_share(before, load::steal_now()) * 100.0;
        drop(c);
        drop(running);
        let timeout = cfg.drive.watchdog_timeout_ns;
        // Best: no watchdog trip, then the fewest ticks lost to real time,
        // answers missed or emulated time slipped (a setup that yields to
        // the load misses nothing while time slips away).
        let best = bare
            .iter()
            .min_by_key(|s| (s.trips(timeout), s.missed_all + s.slipped_ticks))
            .cloned()
            .unwrap_or_default();
        let cells_own = bare
            .iter()
            .find(|s| s.setup == own)
            .cloned()
            .unwrap_or_default();
        rows.push(BusyRow {
            load: kind.letter().to_string(),
            name: kind.name().into(),
            cell: w,
            best,
            cells_own,
            steal_cell_percent: steal_cell,
            steal_bare_percent: steal_bare,
        });
    }
    Ok(rows)
}

/// The table rows of the busy-machine part.
pub fn rows(busy: &[BusyRow]) -> Vec<Row> {
    let mut out = Vec::new();
    for (i, b) in busy.iter().enumerate() {
        let head = if i == 0 {
            format!(
                "4 busy machine, load {} ({}): missed commands",
                b.load, b.name
            )
        } else {
            format!("  load {} ({}): missed commands", b.load, b.name)
        };
        out.push(
            Row::new(
                head,
                pct(b.cell.rate(b.cell.missed_commands)),
                pct(b.best.rate(b.best.missed)),
            )
            .ratio(Some(b.missed_ratio()))
            .goal("<= 1.5x, no job failed", b.met()),
        );
        out.push(Row::new(
            "    jobs; slipped ticks; steal",
            format!(
                "{} of {}; {}; {:.2} %",
                b.cell.jobs_done,
                b.cell.jobs_done + b.cell.jobs_failed.len() as u64,
                pct(b.cell.rate(b.cell.slipped_ticks)),
                b.steal_cell_percent
            ),
            format!(
                "{}; {:.2} %",
                pct(b.best.rate(b.best.slipped_ticks)),
                b.steal_bare_percent
            ),
        ));
    }
    out
}

/// A line per load for the notes.
pub fn notes(busy: &[BusyRow]) -> Vec<String> {
    busy.iter()
        .map(|b| {
            format!(
                "busy machine, load {} ({}): cell {} ticks, {} jobs, failures {}, runs of missed commands {}; best bare exchange {} (missed {}), the cell's own setup missed {}",
                b.load,
                b.name,
                b.cell.ticks,
                b.cell.jobs_done,
                js(&b.cell.jobs_failed),
                js(&b.cell.miss_runs),
                b.best.setup_name,
                pct(b.best.rate(b.best.missed)),
                pct(b.cells_own.rate(b.cells_own.missed))
            )
        })
        .collect()
}
