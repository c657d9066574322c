//! Counting the samples a logger lost, per channel, from the samples themselves.
//!
//! iceoryx2 tells a subscriber nothing when safe overflow drops its oldest
//! sample, so losses are read from the payloads:
//!
//! * telemetry samples carry their tick and the controller's cumulative count
//!   of ticks it never ran (`skipped_ticks`, realtime: a sample superseded
//!   before the controller looked). A gap in the ticks is those plus samples
//!   lost on the way, so the loss is exact: the tick gap less the skipped
//!   ticks. The controller's own ring losses (`lost`, dropped before the block
//!   was published) are subtracted too and reported apart as `upstream_lost`;
//!   skipped ticks are reported as `skipped`, never as a loss.
//! * reference blocks are consecutive within a job (`job_id`): exact, in samples.
//! * status channels are published at a fixed wall-clock rate and carry `wall_ns`
//!   (CLOCK_MONOTONIC when published). Their `tick` is the cell tick at publish
//!   time, which in lockstep does not advance at a fixed rate, and their wall
//!   spacing jitters by milliseconds on a busy machine, so spacing alone would
//!   report losses that never happened. The receiver knows when a loss was
//!   possible at all (it drained a full buffer, or dropped for a full queue);
//!   only then are the missing messages estimated, `round(dt / period) - 1`.
//! * operator requests share one sequence counter across two channels: their
//!   losses are not countable (and with a 16-sample buffer and a few requests a
//!   minute, never happen).
//!
//! A tick, wall time or pid that goes backwards or changes is a restarted
//! publisher, not a loss.

use crate::ctypes::read_uint;
use cell_shared::channels::{self, ChannelInfo};

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    /// Telemetry blocks: ticks and skipped-tick counters of each sample.
    Telemetry(TelemetryAt),
    /// Consecutive ticks: next = tick + count (count 1 when `count_at` is None).
    Ticks(TicksAt),
    /// Fixed wall-clock rate.
    Periodic(PeriodicAt),
    /// Losses cannot be counted.
    Uncountable,
}

/// Where a telemetry block keeps what the counter reads.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TelemetryAt {
    count_at: usize,
    upstream_at: usize,
    tick_at: usize,
    skipped_at: usize,
    stride: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct TicksAt {
    count_at: Option<usize>,
    upstream_at: Option<usize>,
    key_at: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct PeriodicAt {
    wall_at: usize,
    pid_at: Option<usize>,
    period_ns: u64,
}

/// Loss counter of one channel.
#[derive(Debug, Clone)]
pub struct GapCounter {
    kind: Kind,
    next_tick: Option<u64>,
    key: u64,
    last_wall: Option<u64>,
    pid: u64,
    /// Samples (ticks, reference samples or messages, see `unit`) the logger missed.
    pub lost: u64,
    /// Telemetry only: samples the controller's ring dropped before publishing.
    pub upstream_lost: u64,
    /// Telemetry only: ticks the controller never ran (not a loss).
    pub skipped: u64,
    /// Telemetry: tick and skipped-tick counter of the last sample seen.
    last_sample: Option<(u64, u64)>,
}

/// Parses the rate of a contract channel ("200 Hz wall clock", "1 kHz ...").
pub fn rate_hz(rate: &str) -> Option<f64> {
    let mut words = rate.split_whitespace();
    let n: f64 = words.next()?.parse().ok()?;
    match words.next()? {
        "Hz" => Some(n),
        "kHz" => Some(n * 1e3),
        _ => None,
    }
}

impl GapCounter {
    /// The counter that fits a contract channel; field offsets come from its schema.
    pub fn for_channel(info: &ChannelInfo) -> GapCounter {
        let fields = (info.fields)();
        let at = |name: &str| fields.iter().find(|f| f.name == name).map(|f| f.offset);
        let name = info.name;
        let telemetry = (
            at("count"),
            at("lost"),
            at("samples[0].tick"),
            at("samples[0].skipped_ticks"),
            at("samples[1].tick"),
        );
        let kind = if let (true, (Some(c), Some(u), Some(t), Some(k), Some(t1))) =
            (name == channels::TELEMETRY.name, telemetry)
        {
            Kind::Telemetry(TelemetryAt {
                count_at: c,
                upstream_at: u,
                tick_at: t,
                skipped_at: k,
                stride: t1 - t,
            })
        } else if name == channels::REFERENCE.name {
            Kind::Ticks(TicksAt {
                count_at: at("count"),
                upstream_at: None,
                key_at: at("job_id"),
            })
        } else if name == channels::FEEDBACK.name || name == channels::COMMAND.name {
            Kind::Ticks(TicksAt {
                count_at: None,
                upstream_at: None,
                key_at: None,
            })
        } else if let (Some(wall_at), Some(hz)) = (at("wall_ns"), rate_hz(info.rate)) {
            Kind::Periodic(PeriodicAt {
                wall_at,
                pid_at: at("pid"),
                period_ns: (1e9 / hz) as u64,
            })
        } else {
            Kind::Uncountable
        };
        GapCounter {
            kind,
            next_tick: None,
            key: 0,
            last_wall: None,
            pid: 0,
            lost: 0,
            upstream_lost: 0,
            skipped: 0,
            last_sample: None,
        }
    }

    /// What `lost` counts.
    pub fn unit(&self) -> &'static str {
        match self.kind {
            Kind::Ticks(TicksAt {
                count_at: Some(_),
                key_at: Some(_),
                ..
            }) => "reference samples",
            Kind::Ticks(_) | Kind::Telemetry(_) => "ticks",
            Kind::Periodic(_) => "messages (estimated)",
            Kind::Uncountable => "not countable",
        }
    }

    pub fn countable(&self) -> bool {
        self.kind != Kind::Uncountable
    }

    /// true when `lost` is exact (ticks), false when estimated or not countable.
    pub fn exact(&self) -> bool {
        matches!(self.kind, Kind::Ticks(_) | Kind::Telemetry(_))
    }

    /// Takes one recorded payload into account; `may_follow_loss`: samples may
    /// have been dropped just before this one (see the module comment).
    pub fn observe(&mut self, data: &[u8], may_follow_loss: bool) {
        match self.kind {
            Kind::Telemetry(at) => self.observe_telemetry(data, at),
            Kind::Ticks(at) => self.observe_ticks(data, at),
            Kind::Periodic(at) => self.observe_periodic(data, at, may_follow_loss),
            Kind::Uncountable => {}
        }
    }

    fn observe_telemetry(&mut self, data: &[u8], at: TelemetryAt) {
        let count = read_uint(data, at.count_at, 4).unwrap_or(0) as usize;
        let upstream = read_uint(data, at.upstream_at, 4).unwrap_or(0);
        let sample = |i: usize| {
            Some((
                read_uint(data, at.tick_at + i * at.stride, 8)?,
                read_uint(data, at.skipped_at + i * at.stride, 8)?,
            ))
        };
        let (Some(first), Some(last)) = (sample(0), sample(count.max(1) - 1)) else {
            return;
        };
        if count == 0 {
            return;
        }
        match self.last_sample {
            // The first block: its `lost` refers to a gap before it
            // that this logger never saw.
            None => {}
            Some((tick, skipped)) if first.0 > tick && first.1 >= skipped => {
                let gap = first.0 - tick - 1;
                let never_ran = first.1 - skipped;
                self.skipped += never_ran;
                self.upstream_lost += upstream;
                self.lost += gap.saturating_sub(never_ran).saturating_sub(upstream);
            }
            // Tick went backwards: the publisher restarted.
            Some(_) => {}
        }
        self.skipped += last.1.saturating_sub(first.1);
        self.last_sample = Some(last);
    }

    fn observe_ticks(&mut self, data: &[u8], at: TicksAt) {
        let Some(tick) = read_uint(data, 0, 8) else {
            return;
        };
        let count = at
            .count_at
            .map_or(Some(1), |o| read_uint(data, o, 4))
            .unwrap_or(1);
        let key = at.key_at.and_then(|o| read_uint(data, o, 8)).unwrap_or(0);
        let upstream = at
            .upstream_at
            .and_then(|o| read_uint(data, o, 4))
            .unwrap_or(0);
        match self.next_tick {
            // The first block: its `lost` refers to a gap before it that
            // this logger never saw.
            None => {}
            // A new job starts at index 0: what is missing at its start was lost.
            Some(_) if at.key_at.is_some() && key != self.key => self.lost += tick,
            Some(next) if tick >= next => {
                let gap = tick - next;
                self.upstream_lost += upstream;
                self.lost += gap.saturating_sub(upstream);
            }
            // Tick went backwards: the publisher restarted.
            Some(_) => {}
        }
        self.key = key;
        self.next_tick = Some(tick + count);
    }

    fn observe_periodic(&mut self, data: &[u8], at: PeriodicAt, may_follow_loss: bool) {
        let Some(wall) = read_uint(data, at.wall_at, 8) else {
            return;
        };
        let pid = at.pid_at.and_then(|o| read_uint(data, o, 4)).unwrap_or(0);
        if let Some(last) = self.last_wall {
            if may_follow_loss && pid == self.pid && wall > last && at.period_ns > 0 {
                let periods = ((wall - last) as f64 / at.period_ns as f64).round() as u64;
                self.lost += periods.saturating_sub(1);
            }
        }
        self.last_wall = Some(wall);
        self.pid = pid;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::channels::{ControllerStatus, ReferenceBlock, TelemetryBlock};

    fn bytes<T: Copy>(v: &T) -> Vec<u8> {
        // SAFETY: the contract's payloads are plain #[repr(C)] data with explicit padding.
        unsafe {
            core::slice::from_raw_parts(v as *const T as *const u8, core::mem::size_of::<T>())
        }
        .to_vec()
    }

    fn block(tick: u64, count: u32, lost: u32) -> Vec<u8> {
        skipping(tick, count, lost, 0, 0)
    }

    /// A block of `count` samples from `tick` after `skipped_before` ticks the
    /// controller never ran, skipping `skip_inside` more after its first sample.
    fn skipping(
        tick: u64,
        count: u32,
        lost: u32,
        skipped_before: u64,
        skip_inside: u64,
    ) -> Vec<u8> {
        let mut b = TelemetryBlock {
            tick,
            count,
            lost,
            ..Default::default()
        };
        for i in 0..count as usize {
            let extra = if i > 0 { skip_inside } else { 0 };
            b.samples[i].tick = tick + i as u64 + extra;
            b.samples[i].skipped_ticks = skipped_before + extra;
        }
        bytes(&b)
    }

    #[test]
    fn ticks_the_controller_never_ran_are_not_losses() {
        let mut g = GapCounter::for_channel(&channels::TELEMETRY.info());
        g.observe(&skipping(1000, 20, 0, 0, 0), true);
        // Three ticks skipped between the blocks, two inside the next one.
        g.observe(&skipping(1023, 20, 0, 3, 2), true);
        assert_eq!((g.lost, g.skipped), (0, 5));
        // The next block starts after 1023 + 19 + 2 = 1044: 10 lost, 1 skipped.
        g.observe(&skipping(1056, 20, 0, 6, 0), true);
        assert_eq!((g.lost, g.skipped), (10, 6));
    }

    #[test]
    fn telemetry_gaps_are_exact_in_ticks() {
        let mut g = GapCounter::for_channel(&channels::TELEMETRY.info());
        assert_eq!(g.unit(), "ticks");
        g.observe(&block(1000, 20, 7), true); // first block: its lost is not ours
        g.observe(&block(1020, 20, 0), true);
        g.observe(&block(1040, 13, 0), true); // short block
        g.observe(&block(1053, 20, 0), true);
        assert_eq!((g.lost, g.upstream_lost), (0, 0));
        g.observe(&block(1113, 20, 0), true); // two blocks (40 ticks) missing
        assert_eq!(g.lost, 40);
        g.observe(&block(1143, 20, 10), true); // the controller dropped 10 before this one
        assert_eq!((g.lost, g.upstream_lost), (40, 10));
        g.observe(&block(5, 20, 0), true); // restarted controller
        g.observe(&block(25, 20, 0), true);
        assert_eq!(g.lost, 40);
    }

    #[test]
    fn reference_gaps_restart_per_job() {
        let mut g = GapCounter::for_channel(&channels::REFERENCE.info());
        let b = |job: u64, tick: u64| {
            bytes(&ReferenceBlock {
                tick,
                job_id: job,
                count: 64,
                ..Default::default()
            })
        };
        g.observe(&b(1, 640), true); // attached mid-job
        g.observe(&b(1, 704), true);
        g.observe(&b(1, 832), true); // one block missing
        assert_eq!(g.lost, 64);
        g.observe(&b(2, 0), true); // next job from its start
        g.observe(&b(2, 128), true); // one block missing
        g.observe(&b(3, 64), true); // job 3's first block missing
        assert_eq!((g.lost, g.unit()), (64 + 64 + 64, "reference samples"));
    }

    #[test]
    fn status_losses_are_estimated_from_the_wall_clock() {
        let info = channels::CONTROLLER_STATUS.info();
        assert_eq!(rate_hz(info.rate), Some(200.0));
        let mut g = GapCounter::for_channel(&info);
        let s = |wall_ms: f64, pid: u32| {
            bytes(&ControllerStatus {
                wall_ns: (wall_ms * 1e6) as u64,
                pid,
                ..Default::default()
            })
        };
        for (i, jitter) in [0.0, 0.8, -0.9, 0.3].iter().enumerate() {
            g.observe(&s(100.0 + 5.0 * i as f64 + jitter, 7), true);
        }
        assert_eq!(g.lost, 0);
        g.observe(&s(100.0 + 5.0 * 5.0, 7), false); // a late publisher, nothing dropped
        assert_eq!(g.lost, 0);
        g.observe(&s(100.0 + 5.0 * 9.0, 7), true); // full buffer: 3 missing
        assert_eq!(g.lost, 3);
        g.observe(&s(3.0, 8), true); // new process
        g.observe(&s(8.1, 8), true);
        assert_eq!(g.lost, 3);
    }

    #[test]
    fn requests_are_not_countable() {
        let g = GapCounter::for_channel(&channels::HAL_REQUEST.info());
        assert!(!g.countable());
        assert_eq!(rate_hz("on operator command"), None);
        assert_eq!(rate_hz("1 kHz blocks of 20 ticks"), Some(1000.0));
    }
}
