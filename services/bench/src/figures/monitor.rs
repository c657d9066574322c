//! `cell-bench monitor`: what `cellctl monitor` costs the realtime loop. The
//! cell runs jobs in alternating windows, without and with the monitor open
//! in a real terminal (a tmux session of the bench's own), in one run; the
//! missed commands and late ticks of the two are compared.

use super::realtime::{window, Window};
use crate::cell::{self, Cell};
use crate::context::Ctx;
use crate::stats::ratio;
use crate::table::{Figure, Row};
use anyhow::{bail, Context, Result};
use cell_shared::config::ClockMode;
use serde::{Deserialize, Serialize};
use std::process::{Command, Stdio};
use std::time::Duration;

/// The monitor's windows may count at most this many times the misses and
/// late ticks of the windows without it.
pub const GOAL_RATIO: f64 = 1.2;

/// One count of a window.
type Count = fn(&Window) -> f64;

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MonitorCost {
    pub window_s: f64,
    pub without: Window,
    pub with: Window,
}

impl MonitorCost {
    fn ratio_of(&self, n: Count) -> Option<f64> {
        ratio(
            self.with.rate(n(&self.with)),
            self.without.rate(n(&self.without)),
        )
    }

    /// Within the goal: at most `GOAL_RATIO` times, or no more than one
    /// count beyond a base of zero.
    fn met(&self, n: Count) -> bool {
        match self.ratio_of(n) {
            Some(r) => r <= GOAL_RATIO,
            None => n(&self.with) <= 1.0,
        }
    }
}

/// The monitor in a tmux session of its own server (`-L`).
struct Screen {
    socket: String,
}

impl Screen {
    fn open(cell: &Cell, ctx: &Ctx) -> Result<Screen> {
        let socket = format!("cell-bench-monitor-{}", std::process::id());
        let command = format!(
            "env CELL_DOMAIN={} {} monitor",
            cell.domain,
            ctx.bins.join("cellctl").display()
        );
        let out = Command::new("tmux")
            .args(["-L", &socket, "new-session", "-d", "-s", "monitor"])
            .args(["-x", "120", "-y", "45", &command])
            .stdin(Stdio::null())
            .output()
            .context("starting tmux (Debian's tmux package)")?;
        if !out.status.success() {
            bail!("tmux: {}", String::from_utf8_lossy(&out.stderr));
        }
        let screen = Screen { socket };
        // The monitor draws its first screen within a second.
        for _ in 0..50 {
            if screen.text().contains("state ") {
                return Ok(screen);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        bail!("cellctl monitor drew no screen: {}", screen.text())
    }

    fn text(&self) -> String {
        Command::new("tmux")
            .args(["-L", &self.socket, "capture-pane", "-p", "-t", "monitor"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default()
    }
}

impl Drop for Screen {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .output();
    }
}

pub fn measure(ctx: &Ctx, seconds: f64, pairs: usize) -> Result<MonitorCost> {
    let name = ctx.domain("mon");
    crate::say(&format!(
        "monitor: starting a realtime cell in domain {name}"
    ));
    let mut c = cell::start(&ctx.bins, &ctx.config_path, &name, ClockMode::Realtime)?;
    std::thread::sleep(Duration::from_millis(500));
    let mcap = c.dir.join("unused.mcap");
    let mut cost = MonitorCost {
        window_s: seconds,
        ..Default::default()
    };
    for i in 0..pairs {
        crate::say(&format!(
            "monitor: window {} of {}: jobs",
            2 * i + 1,
            2 * pairs
        ));
        let w = window(&mut c, seconds, false, None, &mcap)?;
        cost.without.add(&w);
        crate::say(&format!(
            "monitor: window {} of {}: jobs + cellctl monitor",
            2 * i + 2,
            2 * pairs
        ));
        let screen = Screen::open(&c, ctx)?;
        let w = window(&mut c, seconds, false, None, &mcap)?;
        drop(screen);
        cost.with.add(&w);
    }
    Ok(cost)
}

impl Figure for MonitorCost {
    fn rows(&self) -> Vec<Row> {
        let x = |v: f64| format!("{v:.0}");
        let rows: [(&str, Count); 2] = [
            ("monitor open: missed commands (base: closed)", |w| {
                w.missed_commands
            }),
            ("monitor open: late ticks (base: closed)", |w| w.late_ticks),
        ];
        rows.iter()
            .map(|(name, n)| {
                Row::new(*name, x(n(&self.with)), x(n(&self.without)))
                    .ratio(self.ratio_of(*n))
                    .goal(format!("<= {GOAL_RATIO}x"), self.met(*n))
            })
            .collect()
    }

    fn notes(&self) -> Vec<String> {
        vec![format!(
            "monitor: {:.0} s with and {:.0} s without, alternating; ticks {:.0} / {:.0}, jobs {} / {}",
            self.with.seconds,
            self.without.seconds,
            self.with.ticks,
            self.without.ticks,
            self.with.jobs_done,
            self.without.jobs_done
        )]
    }
}
