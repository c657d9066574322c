//! When the logger's writer works: at once, unless the cell runs faster than
//! real time.
//!
//! A lockstep cell's loops hand each tick back and forth as fast as they can
//! and keep both cores of a small machine busy, so every microsecond the writer
//! spends encoding during a run is taken from the run: on 2 cores a logger that
//! wrote as the samples came made a lockstep job about 0.7 times as fast, and
//! one that holds them about 0.9 times (the receiver's copies are left). When
//! cell time runs at least `FAST` times faster than the wall clock, the writer
//! holds what arrives in memory (up to `HOLD_LIMIT` bytes, under the
//! receiver's `QUEUE_LIMIT`, so nothing is dropped for it) and writes it when
//! the runs rest: `LINGER` after the last fast window (jobs started back to
//! back are one hold), at a stop, or at the limit (it then writes as fast as
//! samples come, holding that much, and the run pays for it again).
//!
//! What that costs: during a lockstep run, up to `HOLD_LIMIT` of the
//! recording is in memory and not yet in the file, where a realtime recording
//! is at most `FLUSH_EVERY` behind. A lockstep run is reproducible bit for bit,
//! so a killed logger's lost tail can be recorded again. A realtime cell runs at
//! 1x and is never held.

use std::time::{Duration, Instant};

/// Cell time at least this many times faster than the wall clock is a
/// lockstep run (its slowest, beside busy programs, is about 6x; a realtime
/// cell runs at 1x, and its samples arrive every receiver poll).
pub const FAST: f64 = 3.0;
/// The wall-clock window over which the pace is measured.
pub const WINDOW: Duration = Duration::from_millis(20);
/// How long a hold outlasts the last fast window: longer than the gap between
/// two jobs started one after the other (planning, `cellctl` starting).
pub const LINGER: Duration = Duration::from_millis(300);
/// How often the writer looks again while it holds.
pub const RECHECK: Duration = Duration::from_millis(20);
/// The most the writer holds back: about 5 default jobs of a lockstep cell
/// with every channel recorded.
pub const HOLD_LIMIT: usize = 256 << 20;

/// How fast cell time runs against the wall clock, from the samples that
/// arrive.
#[derive(Debug, Default)]
pub struct Pace {
    window: Option<(Instant, u64)>,
    /// When a window last ran fast.
    fast_at: Option<Instant>,
}

impl Pace {
    /// A sample of cell time `time_ns` arrived at `now`.
    pub fn saw(&mut self, now: Instant, time_ns: u64) {
        let Some((since, from_ns)) = self.window else {
            self.window = Some((now, time_ns));
            return;
        };
        let wall = now.saturating_duration_since(since);
        if wall >= WINDOW {
            // A cell time that went back (a new cell) is not fast.
            let cell_ns = time_ns.saturating_sub(from_ns) as f64;
            if cell_ns > FAST * wall.as_nanos() as f64 {
                self.fast_at = Some(now);
            }
            self.window = Some((now, time_ns));
        }
    }

    /// Nothing arrived for a while: the next sample starts a new window.
    pub fn rested(&mut self) {
        self.window = None;
    }

    /// Cell time ran faster than real time within `LINGER` of `now`.
    pub fn fast(&self, now: Instant) -> bool {
        self.fast_at
            .is_some_and(|t| now.saturating_duration_since(t) < LINGER)
    }

    /// Whether the writer holds back at `now`, with `queued` bytes not yet
    /// written.
    pub fn holds(&self, now: Instant, queued: usize) -> bool {
        self.fast(now) && queued < HOLD_LIMIT
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// Samples every 5 ms of wall time from `from` to `to` whose cell time runs
    /// `speed` times as fast.
    fn run(p: &mut Pace, t0: Instant, from: Duration, to: Duration, speed: f64) {
        let mut t = from;
        while t <= to {
            p.saw(t0 + t, (t.as_nanos() as f64 * speed) as u64);
            t += Duration::from_millis(5);
        }
    }

    #[test]
    fn a_lockstep_run_is_fast_and_a_realtime_cell_is_not() {
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let mut realtime = Pace::default();
        run(&mut realtime, t0, s(0), s(2), 1.0);
        assert!(!realtime.fast(t0 + s(2)));
        let mut lockstep = Pace::default();
        run(&mut lockstep, t0, s(0), WINDOW / 2, 20.0);
        assert!(!lockstep.fast(t0 + WINDOW / 2), "not before a whole window");
        run(&mut lockstep, t0, WINDOW / 2, WINDOW * 2, 20.0);
        let now = t0 + WINDOW * 2;
        assert!(lockstep.fast(now));
        assert!(lockstep.holds(now, 0));
        assert!(!lockstep.holds(now, HOLD_LIMIT), "the limit ends the hold");
    }

    #[test]
    fn a_gap_between_jobs_holds_on_and_a_rest_ends_the_hold() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut p = Pace::default();
        run(&mut p, t0, ms(0), ms(200), 20.0);
        // Between two jobs the idle cell ticks at 10 Hz: status still
        // arrives, slowly in cell time.
        let idle_ns = 200 * MS * 20;
        for k in 0..20u64 {
            p.saw(t0 + ms(200 + 5 * k), idle_ns + k * MS / 20);
        }
        assert!(p.fast(t0 + ms(300)), "a gap shorter than LINGER");
        run(&mut p, t0, ms(300), ms(500), 20.0);
        assert!(p.fast(t0 + ms(500) + LINGER / 2));
        p.rested();
        assert!(!p.fast(t0 + ms(500) + LINGER), "rested");
    }

    #[test]
    fn cell_time_that_goes_back_is_not_fast() {
        let t0 = Instant::now();
        let mut p = Pace::default();
        p.saw(t0, 1_000 * MS);
        p.saw(t0 + WINDOW, 0);
        assert!(!p.fast(t0 + WINDOW));
    }
}
