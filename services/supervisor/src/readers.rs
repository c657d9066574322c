//! The readers attached to the cell, as their beacons on
//! `cell/readers/status` tell (`cell_readers::beacon`): the latest word of
//! each, until it falls silent.

use cell_shared::channels::ReaderStatus;
use cell_shared::process::Process;
use cell_shared::rpc::ReaderInfo;

/// A reader silent this long has gone (its beacon speaks every 0.5 s) [ns].
pub const GONE_NS: u64 = 2_000_000_000;

/// Readers kept at most: more than the channel's publishers.
const MAX: usize = 64;

#[derive(Debug, Default)]
pub struct Readers {
    latest: Vec<ReaderStatus>,
}

impl Readers {
    /// Takes a reader's word; a pid not heard before is a new reader.
    pub fn take(&mut self, s: ReaderStatus) {
        if let Some(r) = self.latest.iter_mut().find(|r| r.pid == s.pid) {
            *r = s;
        } else if self.latest.len() < MAX {
            self.latest.push(s);
        }
    }

    /// Forgets readers silent for `GONE_NS` at `now_ns`.
    pub fn forget_silent(&mut self, now_ns: u64) {
        self.latest
            .retain(|r| now_ns.saturating_sub(r.wall_ns) < GONE_NS);
    }

    /// The readers heard from, by pid.
    pub fn list(&self, now_ns: u64) -> Vec<ReaderInfo> {
        let mut out: Vec<ReaderInfo> = self
            .latest
            .iter()
            .filter(|r| now_ns.saturating_sub(r.wall_ns) < GONE_NS)
            .map(|r| ReaderInfo {
                pid: r.pid,
                program: Process::from_code(r.program)
                    .map_or_else(|| format!("program {}", r.program), |p| p.name().into()),
                name: r.name_text(),
                attached: r.attached,
                wanted: r.wanted,
                samples: r.samples,
                lost: r.lost,
                telemetry_lost: r.telemetry_lost,
                age_ms: now_ns.saturating_sub(r.wall_ns) / 1_000_000,
            })
            .collect();
        out.sort_by_key(|r| r.pid);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn word(pid: u32, wall_ns: u64, lost: u64) -> ReaderStatus {
        let mut s = ReaderStatus {
            pid,
            wall_ns,
            lost,
            program: Process::Logger.code(),
            ..ReaderStatus::default()
        };
        s.set_name("a.mcap");
        s
    }

    #[test]
    fn each_reader_is_its_latest_word_until_it_falls_silent() {
        let mut r = Readers::default();
        r.take(word(7, 1_000, 0));
        r.take(word(3, 1_000, 0));
        r.take(word(7, 2_000, 5));
        let l = r.list(3_000);
        assert_eq!(
            l.iter().map(|x| (x.pid, x.lost)).collect::<Vec<_>>(),
            [(3, 0), (7, 5)]
        );
        assert_eq!(
            (l[0].program.as_str(), l[0].name.as_str()),
            ("cell-logger", "a.mcap")
        );
        // Silent readers leave the list before they are forgotten.
        assert_eq!(r.list(1_000 + GONE_NS).len(), 1);
        r.forget_silent(2_000 + GONE_NS);
        assert!(r.latest.is_empty());
    }

    #[test]
    fn an_unknown_program_is_named_by_its_code() {
        let mut r = Readers::default();
        let mut s = word(1, 0, 0);
        s.program = 99;
        r.take(s);
        assert_eq!(r.list(0)[0].program, "program 99");
    }
}
