//! Who drives the robot: the live controller, a shadow computing beside it,
//! and everyone else, refused. Pure logic: the HAL's loop hands every
//! received command to `Owners::route` and applies only what comes back
//! `Live`.
//!
//! Roles change only between two samples: a sample names the live
//! controller and the shadow (`HalFeedback::live_pid`, `shadow_pid`), and
//! the answer to that sample is taken from the live one it names, never a
//! mix. A hand-over swaps the two from the next sample on, so the former
//! live controller keeps computing as the shadow: the way back is warm.

use cell_shared::channels::{CurrentCommand, HandoverReason};

/// Answers kept per side to compare live and shadow tick by tick.
const KEPT: usize = 16;

/// Where a received command goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// The live controller's: screened and applied.
    Live,
    /// The shadow's: compared, never applied.
    Shadow,
    /// Neither live nor shadow: counted and dropped.
    Foreign,
}

/// What the shadow did since it was registered.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ShadowStats {
    pub since_tick: u64,
    pub ticks: u64,
    pub compared: u64,
    pub missed: u64,
    pub diff_max_a: [f64; 3],
    pub diff_sum_a: [f64; 3],
}

/// One side's recent answers, by tick.
#[derive(Clone, Copy)]
struct Kept {
    /// tick + 1 of each slot's answer, 0 when empty.
    tag: [u64; KEPT],
    iq_a: [[f64; 3]; KEPT],
}

impl Kept {
    const EMPTY: Kept = Kept {
        tag: [0; KEPT],
        iq_a: [[0.0; 3]; KEPT],
    };

    fn put(&mut self, tick: u64, iq_a: [f64; 3]) {
        let i = (tick % KEPT as u64) as usize;
        self.tag[i] = tick + 1;
        self.iq_a[i] = iq_a;
    }

    fn take(&mut self, tick: u64) -> Option<[f64; 3]> {
        let i = (tick % KEPT as u64) as usize;
        (self.tag[i] == tick + 1).then(|| {
            self.tag[i] = 0;
            self.iq_a[i]
        })
    }
}

pub struct Owners {
    live: u32,
    shadow: u32,
    /// The roles apply to samples from this tick on; earlier samples keep
    /// `before` (live, shadow).
    since: u64,
    before: (u32, u32),
    /// Tick of the newest answer of the live controller and of the shadow.
    live_last: Option<u64>,
    shadow_last: Option<u64>,
    /// The shadow's newest answer, whole.
    shadow_newest: Option<CurrentCommand>,
    live_kept: Kept,
    shadow_kept: Kept,
    pub stats: ShadowStats,
    pub foreign_commands: u64,
    pub foreign_pid: u32,
    pub handovers: u64,
    pub rollbacks: u64,
    pub handover_tick: u64,
    /// The HAL's tick when the last swap was asked for or decided.
    pub handover_asked_tick: u64,
    /// For a rollback on the contour bound: the tick whose contour error
    /// passed it.
    pub trigger_tick: u64,
    pub handover_reason: HandoverReason,
    pub shadow_end: HandoverReason,
    pub shadow_end_pid: u32,
    /// Until this tick the new live controller is watched (`window_ticks`).
    watch_until: u64,
    window_ticks: u64,
    max_missed_in_row: u64,
    missed_in_row: u64,
    /// A controller silent this many ticks with the drives off may be
    /// replaced by the next one that commands.
    adopt_after_ticks: u64,
    /// The HAL's tick (`at_tick`).
    now: u64,
}

impl Owners {
    pub fn new(window_ticks: u64, max_missed_in_row: u64, adopt_after_ticks: u64) -> Self {
        Owners {
            live: 0,
            shadow: 0,
            since: 0,
            before: (0, 0),
            live_last: None,
            shadow_last: None,
            shadow_newest: None,
            live_kept: Kept::EMPTY,
            shadow_kept: Kept::EMPTY,
            stats: ShadowStats::default(),
            foreign_commands: 0,
            foreign_pid: 0,
            handovers: 0,
            rollbacks: 0,
            handover_tick: 0,
            handover_asked_tick: 0,
            trigger_tick: 0,
            handover_reason: HandoverReason::None,
            shadow_end: HandoverReason::None,
            shadow_end_pid: 0,
            watch_until: 0,
            window_ticks,
            max_missed_in_row: max_missed_in_row.max(1),
            missed_in_row: 0,
            adopt_after_ticks,
            now: 0,
        }
    }

    /// Live and shadow for the sample of `tick`.
    #[inline]
    pub fn of(&self, tick: u64) -> (u32, u32) {
        if tick >= self.since {
            (self.live, self.shadow)
        } else {
            self.before
        }
    }

    pub fn live(&self) -> u32 {
        self.live
    }

    pub fn shadow(&self) -> u32 {
        self.shadow
    }

    /// The HAL's tick, for what it decides between two.
    pub fn at_tick(&mut self, now: u64) {
        self.now = now;
    }

    /// Where the command `c` goes, `now` being the HAL's tick. The first
    /// controller to command becomes the live one; another takes its place
    /// only once the drives are off and the live one has been silent for
    /// `adopt_after_ticks` (it died, and the watchdog switched them off).
    #[inline]
    pub fn route(&mut self, c: &CurrentCommand, now: u64, drives_on: bool) -> Route {
        let (live, shadow) = self.of(c.tick);
        if c.pid != 0 && c.pid == live {
            self.live_last = Some(self.live_last.map_or(c.tick, |t| t.max(c.tick)));
            return Route::Live;
        }
        if c.pid != 0 && c.pid == shadow {
            return Route::Shadow;
        }
        let live_gone = self.live == 0
            || (!drives_on
                && self
                    .live_last
                    .is_none_or(|t| now.saturating_sub(t) >= self.adopt_after_ticks));
        if c.pid != 0 && c.pid != self.shadow && live_gone {
            self.live = c.pid;
            self.before = (c.pid, self.shadow);
            self.since = 0;
            self.live_last = Some(c.tick);
            self.watch_until = 0;
            return Route::Live;
        }
        self.foreign_commands += 1;
        self.foreign_pid = c.pid;
        Route::Foreign
    }

    /// The live controller's command for `tick`, as applied.
    #[inline]
    pub fn applied(&mut self, tick: u64, iq_a: [f64; 3]) {
        match self.shadow_kept.take(tick) {
            Some(s) => self.compare(&s, &iq_a),
            None => self.live_kept.put(tick, iq_a),
        }
    }

    /// A shadow's answer. `false`: it is garbage (non-finite), and the
    /// shadow is dropped. One beyond the peak current is compared as sent:
    /// the difference says what it would ask of the drives.
    #[inline]
    pub fn shadow_answer(&mut self, c: &CurrentCommand) -> bool {
        if !c.iq_a.iter().all(|x| x.is_finite()) {
            self.drop_shadow(HandoverReason::Garbage);
            return false;
        }
        if c.tick < self.stats.since_tick {
            return true;
        }
        self.stats.ticks += 1;
        self.shadow_last = Some(self.shadow_last.map_or(c.tick, |t| t.max(c.tick)));
        self.shadow_newest = Some(*c);
        match self.live_kept.take(c.tick) {
            Some(l) => self.compare(&c.iq_a, &l),
            None => self.shadow_kept.put(c.tick, c.iq_a),
        }
        true
    }

    fn compare(&mut self, shadow: &[f64; 3], live: &[f64; 3]) {
        self.stats.compared += 1;
        for j in 0..3 {
            let d = (shadow[j] - live[j]).abs();
            self.stats.diff_max_a[j] = self.stats.diff_max_a[j].max(d);
            self.stats.diff_sum_a[j] += d;
        }
    }

    /// Has the shadow answered the sample of `tick` (true without a shadow
    /// for that sample)?
    #[inline]
    pub fn shadow_answered(&self, tick: u64) -> bool {
        let (_, shadow) = self.of(tick);
        shadow == 0 || tick < self.stats.since_tick || self.shadow_last.is_some_and(|t| t >= tick)
    }

    /// The shadow's newest answer, if it answers the sample of `tick`.
    pub fn shadow_command(&self, tick: u64) -> Option<CurrentCommand> {
        self.shadow_newest.filter(|c| c.tick == tick)
    }

    /// Tick boundary: the answer to the sample of `answered` was latched
    /// (`fresh`: it came in time, or the tick is excused; `past_bound`: its
    /// controller found the tick before past a bound, `ContourError` or
    /// `TrackingError`), the sample of `next` goes out next. Counts the
    /// shadow's misses and watches a new live controller: `Some` is an
    /// automatic hand-back, carried out.
    #[inline]
    pub fn latched(
        &mut self,
        answered: u64,
        next: u64,
        fresh: bool,
        past_bound: Option<HandoverReason>,
        realtime: bool,
    ) -> Option<HandoverReason> {
        if self.shadow != 0 && !self.shadow_answered(answered) {
            self.stats.missed += 1;
        }
        if next > self.watch_until {
            return None;
        }
        let shadow_keeps_up = self.shadow_last.is_some_and(|t| t + 2 >= answered);
        if let Some(reason) = past_bound.filter(|_| shadow_keeps_up) {
            self.trigger_tick = answered.saturating_sub(1);
            self.swap(next, reason);
            return Some(reason);
        }
        if !realtime {
            return None;
        }
        if fresh {
            self.missed_in_row = 0;
            return None;
        }
        self.missed_in_row += 1;
        if self.missed_in_row >= self.max_missed_in_row && shadow_keeps_up {
            let reason = HandoverReason::MissedCommands;
            self.swap(next, reason);
            return Some(reason);
        }
        None
    }

    /// The shadow has been silent for `ticks` ticks at tick `now`.
    pub fn shadow_silent_for(&self, now: u64) -> u64 {
        if self.shadow == 0 {
            return 0;
        }
        now.saturating_sub(self.shadow_last.unwrap_or(self.stats.since_tick))
    }

    /// Registers `pid` as the shadow from the sample of `next` on (0 drops
    /// it). `false`: refused, `pid` being the live controller.
    pub fn set_shadow(&mut self, pid: u32, next: u64) -> bool {
        if pid != 0 && pid == self.live {
            return false;
        }
        if pid == 0 {
            self.drop_shadow(HandoverReason::Operator);
            return true;
        }
        self.before = self.of(next.saturating_sub(1));
        self.since = next;
        self.shadow = pid;
        self.fresh_shadow(next);
        true
    }

    /// Ends the shadow at once: its answers are foreign from now on.
    pub fn drop_shadow(&mut self, why: HandoverReason) {
        if self.shadow == 0 {
            return;
        }
        self.shadow_end = why;
        self.shadow_end_pid = self.shadow;
        self.shadow = 0;
        self.before.1 = 0;
        self.shadow_last = None;
        self.shadow_newest = None;
        self.watch_until = 0;
    }

    /// Makes the shadow `pid` live from the sample of `next` on, the live
    /// one its shadow. `false`: refused, `pid` not being the shadow.
    pub fn hand_over(&mut self, pid: u32, next: u64, why: HandoverReason) -> bool {
        if pid == 0 || pid != self.shadow {
            return false;
        }
        self.swap(next, why);
        true
    }

    fn swap(&mut self, next: u64, why: HandoverReason) {
        self.before = self.of(next.saturating_sub(1));
        self.since = next;
        std::mem::swap(&mut self.live, &mut self.shadow);
        std::mem::swap(&mut self.live_last, &mut self.shadow_last);
        self.handover_tick = next;
        self.handover_asked_tick = self.now;
        self.handover_reason = why;
        if why.is_rollback() {
            self.rollbacks += 1;
            self.watch_until = 0;
        } else {
            self.handovers += 1;
            self.watch_until = next + self.window_ticks;
        }
        self.missed_in_row = 0;
        self.fresh_shadow(next);
    }

    fn fresh_shadow(&mut self, next: u64) {
        self.stats = ShadowStats {
            since_tick: next,
            ..ShadowStats::default()
        };
        self.shadow_newest = None;
        self.live_kept = Kept::EMPTY;
        self.shadow_kept = Kept::EMPTY;
    }

    /// Within the window after a hand-over at tick `now`.
    pub fn watching(&self, now: u64) -> bool {
        now <= self.watch_until
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(pid: u32, tick: u64, iq: f64) -> CurrentCommand {
        CurrentCommand {
            tick,
            iq_a: [iq, 0.0, -iq],
            pid,
            ..Default::default()
        }
    }

    #[test]
    fn the_first_controller_is_adopted_and_a_second_is_foreign() {
        let mut o = Owners::new(100, 3, 100);
        assert_eq!(o.route(&cmd(10, 0, 0.1), 1, true), Route::Live);
        assert_eq!(o.route(&cmd(11, 1, 0.1), 2, true), Route::Foreign);
        assert_eq!((o.foreign_commands, o.foreign_pid), (1, 11));
        // The live one died and the watchdog switched the drives off.
        assert_eq!(o.route(&cmd(11, 50, 0.1), 50, false), Route::Foreign);
        assert_eq!(o.route(&cmd(11, 200, 0.1), 200, false), Route::Live);
        assert_eq!(o.live(), 11);
    }

    #[test]
    fn a_hand_over_swaps_roles_between_two_samples() {
        let mut o = Owners::new(100, 3, 100);
        o.route(&cmd(10, 0, 0.1), 1, true);
        assert!(o.set_shadow(20, 5));
        assert_eq!(o.of(4), (10, 0));
        assert_eq!(o.of(5), (10, 20));
        assert_eq!(o.route(&cmd(20, 4, 0.2), 6, true), Route::Foreign);
        assert_eq!(o.route(&cmd(20, 5, 0.2), 6, true), Route::Shadow);
        assert!(o.shadow_answer(&cmd(20, 5, 0.2)));
        o.applied(5, [0.1, 0.0, -0.1]);
        assert_eq!(o.stats.compared, 1);
        assert!((o.stats.diff_max_a[0] - 0.1).abs() < 1e-12);
        assert!(!o.hand_over(10, 8, HandoverReason::Operator));
        assert!(o.hand_over(20, 8, HandoverReason::Operator));
        // Answers to samples before the hand-over are the old live one's.
        assert_eq!(o.route(&cmd(10, 7, 0.1), 8, true), Route::Live);
        assert_eq!(o.route(&cmd(20, 7, 0.1), 8, true), Route::Shadow);
        assert_eq!(o.route(&cmd(20, 8, 0.1), 9, true), Route::Live);
        assert_eq!(o.route(&cmd(10, 8, 0.1), 9, true), Route::Shadow);
        assert_eq!((o.handovers, o.rollbacks, o.handover_tick), (1, 0, 8));
    }

    #[test]
    fn missed_commands_in_the_window_hand_back() {
        let mut o = Owners::new(100, 3, 100);
        o.route(&cmd(10, 0, 0.1), 1, true);
        o.set_shadow(20, 2);
        for k in 2..6 {
            o.route(&cmd(20, k, 0.1), k + 1, true);
            o.shadow_answer(&cmd(20, k, 0.1));
        }
        o.hand_over(20, 6, HandoverReason::Operator);
        for k in 6..8 {
            assert!(o.shadow_answer(&cmd(10, k, 0.1)));
            assert_eq!(o.latched(k, k + 1, false, None, true), None);
        }
        assert!(o.shadow_answer(&cmd(10, 8, 0.1)));
        assert_eq!(
            o.latched(8, 9, false, None, true),
            Some(HandoverReason::MissedCommands)
        );
        assert_eq!((o.live(), o.shadow(), o.rollbacks), (10, 20, 1));
    }

    #[test]
    fn a_garbage_shadow_is_dropped_and_the_live_one_stays() {
        let mut o = Owners::new(100, 3, 100);
        o.route(&cmd(10, 0, 0.1), 1, true);
        o.set_shadow(20, 2);
        assert!(!o.shadow_answer(&cmd(20, 2, f64::NAN)));
        assert_eq!((o.live(), o.shadow()), (10, 0));
        assert_eq!(o.shadow_end, HandoverReason::Garbage);
        assert_eq!(o.route(&cmd(20, 3, 0.1), 4, true), Route::Foreign);
    }
}
