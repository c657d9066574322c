//! A reader's own status on `cell/readers/status`: what it attached and what
//! it lost, twice a second, so that `cellctl status` and `cellctl monitor`
//! show every reader's losses, not only the reader's own stderr.
//!
//! Publishing is best effort: a reader that cannot open the channel (a cell
//! started before the channel existed, all publisher slots taken) records or
//! serves as before and says so once.

use anyhow::{Context, Result};
use cell_shared::channels::{self, ReaderStatus};
use cell_shared::ipc::{self, CellNode, Pub};
use cell_shared::process::Process;
use cell_shared::rt;
use std::time::{Duration, Instant};

/// How often a reader says what it lost.
pub const PERIOD: Duration = Duration::from_millis(500);

/// A reader's figures, summed over its channels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Figures {
    pub attached: u32,
    pub wanted: u32,
    pub samples: u64,
    pub lost: u64,
    pub telemetry_lost: u64,
}

pub struct Beacon {
    publisher: Pub<ReaderStatus>,
    template: ReaderStatus,
    last: Option<Instant>,
    _node: Option<CellNode>,
}

impl Beacon {
    /// A beacon on `node` for `program`, which writes or serves `name`.
    pub fn on(node: &CellNode, program: Process, name: &str) -> Result<Beacon> {
        let publisher = ipc::publisher(node, &channels::READER_STATUS)
            .with_context(|| format!("publishing on {}", channels::READER_STATUS.name))?;
        Ok(Beacon {
            publisher,
            template: template(program, name),
            last: None,
            _node: None,
        })
    }

    /// A beacon with a node of its own, for a thread that has none.
    pub fn open(domain: &str, program: Process, name: &str) -> Result<Beacon> {
        let node_name = format!("{}-beacon-{}", program.name(), std::process::id());
        let node = ipc::node_in(domain, &node_name, false)
            .with_context(|| format!("opening node {node_name}"))?;
        let mut b = Beacon::on(&node, program, name)?;
        b._node = Some(node);
        Ok(b)
    }

    /// Publishes what `figures` sums up when `PERIOD` has passed since the
    /// last time; between, the sums are not worked out.
    pub fn tick(&mut self, figures: impl FnOnce() -> Figures) {
        if self.last.is_some_and(|t| t.elapsed() < PERIOD) {
            return;
        }
        self.publish(figures());
    }

    /// Publishes `figures` now (a reader's last word before it exits).
    pub fn publish(&mut self, figures: Figures) {
        self.last = Some(Instant::now());
        let mut s = self.template;
        s.wall_ns = rt::now_ns();
        s.attached = figures.attached;
        s.wanted = figures.wanted;
        s.samples = figures.samples;
        s.lost = figures.lost;
        s.telemetry_lost = figures.telemetry_lost;
        ipc::send(&self.publisher, s);
    }
}

fn template(program: Process, name: &str) -> ReaderStatus {
    let mut s = ReaderStatus {
        pid: std::process::id(),
        program: program.code(),
        ..ReaderStatus::default()
    };
    s.set_name(name);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_name_is_cut_at_a_character_boundary() {
        let name = format!("{}é", "x".repeat(63));
        let s = template(Process::Logger, &name);
        assert_eq!(s.name_text(), "x".repeat(63));
        assert_eq!(s.program, Process::Logger.code());
        let s = template(Process::View, "ws://127.0.0.1:8765");
        assert_eq!(s.name_text(), "ws://127.0.0.1:8765");
    }
}
