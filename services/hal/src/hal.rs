//! The HAL's tick logic around the plant: command hand-off, the transport
//! delay line, the watchdog, validation and counters. The process shell only
//! moves samples between this and the channels.
//!
//! Order within tick k: `latch` takes the controller's answer to tick k-1 (the
//! transport delay line makes it effective `transport_delay_ticks` after its
//! sample), `feedback` samples the encoders at k, `step` integrates to k+1.
//! Computing the step right after publishing keeps the next sample ready at its
//! deadline in realtime mode. In lockstep mode the sample of k+1 goes out right
//! after the step, before the answer to k is in (it does not depend on it), so
//! HAL and controller work in parallel with two samples in flight.

use crate::owners::{Owners, Route};
use crate::pacer::TickStart;
use crate::plant::Plant;
use cell_shared::channels::{
    cmd_flags, lateness, miss_runs, CurrentCommand, Fault, HalFeedback, HalRequest, HalRequestKind,
    HalStatus, HandoverReason, LoopStats,
};
use cell_shared::config::{CellConfig, ClockMode};

const MAX_DELAY: usize = 16;

/// Lockstep: the newest sample is sent again when the answer it waits for is
/// still missing this long after the wait began [ns], for a controller that
/// subscribed after it went out. Only twice: with the sample and its two
/// copies the controller's queue (4, oldest dropped) still holds the last copy
/// of the older unanswered sample, however long the controller stalls.
pub const REPUBLISH_AT_NS: [u64; 2] = [1_000_000, 50_000_000];
/// Lockstep wait: requests, clock and status are looked at every this many
/// polls for the answer, so a poll is one `receive()` (an idle spin is a few
/// tens of ns; 16 of them stay far below the 1 ms republish period).
pub const CHECK_EVERY: u32 = 16;

/// What the lockstep wait for an answer found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answer {
    /// The answer to the awaited sample: tick on.
    Taken,
    /// An answer to a later sample: the awaited one will never be answered.
    Skipped,
    /// Nothing yet.
    Waiting,
}

/// What happened to one received command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandVerdict {
    Accepted,
    /// Non-finite: never applied; the drives fault.
    Rejected,
    /// Beyond the peak current: limited and the drives fault.
    Clamped,
}

#[derive(Debug, Default, Clone, Copy)]
pub struct Counters {
    pub late_commands: u64,
    /// Held ticks the controller had a whole period to prevent.
    pub missed_commands: u64,
    /// Every tick held without a fresh command.
    pub held_ticks: u64,
    pub rejected_commands: u64,
    pub clamped_commands: u64,
    pub late_ticks: u64,
    pub slips: u64,
    pub slipped_ticks: u64,
    /// Ticks in a row held so far, and the longest such run.
    pub miss_run: u64,
    pub longest_miss_run: u64,
    /// Ended runs of held ticks by length (`channels::miss_runs`).
    pub miss_runs: [u64; miss_runs::COUNT],
    /// Realtime ticks by how late they started (`channels::lateness`).
    pub lateness: [u64; lateness::COUNT],
}

/// Fresh realtime commands after which a controller counts as running at
/// its realtime priority (50 ms).
pub const SETTLED_ANSWERS: u64 = 1000;

pub struct Hal {
    pub plant: Plant,
    clock: ClockMode,
    period_ns: u64,
    period_s: f64,
    peak_a: f64,
    watchdog_timeout_ns: u64,
    /// Wall time since the last fresh command, the HAL's own stalls not
    /// counted [ns].
    silence_ns: u64,
    /// Fresh commands since the realtime clock began or the drives were
    /// enabled: a controller that answered this many runs at its realtime
    /// priority.
    fresh_in_realtime: u64,
    /// The previous tick started late: its sample gave the controller less
    /// than a period.
    prev_late: bool,
    /// Commands on their way to the drives, oldest first.
    delay: [[f64; 3]; MAX_DELAY],
    delay_len: usize,
    delay_head: usize,
    /// Newest command received since the last latch.
    pending: Option<CurrentCommand>,
    /// Lockstep: an answer to a sample after the awaited one, kept for its tick.
    early: Option<CurrentCommand>,
    tick: u64,
    epoch: u32,
    /// HAL-level fault (timeout, invalid command); plant faults come from the plant.
    fault: Fault,
    ack_seq: u64,
    /// A SET_CLOCK request waiting for the clock loop.
    requested_clock: Option<ClockMode>,
    fault_tick: u64,
    last_command_tick: u64,
    pub counters: Counters,
    /// How the clock loop is placed and scheduled, for the status.
    pub sched: cell_shared::rt::Applied,
    /// Wall time of the watchdog's trip and of the newest fresh command [ns].
    fault_wall_ns: u64,
    last_fresh_wall_ns: u64,
    /// The live controller, its shadow and everyone else.
    pub owners: Owners,
}

impl Hal {
    pub fn new(cfg: &CellConfig, plant: Plant, clock: ClockMode) -> Self {
        Hal {
            plant,
            clock,
            period_ns: cfg.period_ns(),
            period_s: cfg.period_s(),
            peak_a: cfg.drive.peak_current_a,
            watchdog_timeout_ns: cfg.drive.watchdog_timeout_ns,
            silence_ns: 0,
            fresh_in_realtime: 0,
            prev_late: false,
            delay: [[0.0; 3]; MAX_DELAY],
            delay_len: (cfg.drive.transport_delay_ticks as usize).clamp(1, MAX_DELAY),
            delay_head: 0,
            pending: None,
            early: None,
            tick: 0,
            epoch: 0,
            fault: Fault::None,
            ack_seq: 0,
            requested_clock: None,
            fault_tick: 0,
            last_command_tick: 0,
            counters: Counters::default(),
            sched: cell_shared::rt::Applied::default(),
            fault_wall_ns: 0,
            last_fresh_wall_ns: 0,
            owners: Owners::new(
                cfg.handover.window_ms * 1_000_000 / cfg.period_ns(),
                u64::from(cfg.handover.max_missed_in_row),
                (cfg.drive.watchdog_timeout_ns / cfg.period_ns()).max(1),
            ),
        }
    }

    /// The tick of the next sample to go out: the answer to it is the
    /// first under roles changed now. Lockstep has sent the current tick's
    /// sample already, realtime sends it after the latch.
    pub fn next_sample(&self) -> u64 {
        match self.clock {
            ClockMode::Realtime => self.tick,
            ClockMode::Lockstep => self.tick + 1,
        }
    }

    /// A received command, to whichever owner it belongs: the live
    /// controller's is offered for the next latch, the shadow's compared,
    /// anyone else's dropped.
    #[inline]
    pub fn offer(&mut self, cmd: &CurrentCommand) -> Route {
        let route = self.owners.route(cmd, self.tick, self.plant.enabled());
        match route {
            Route::Live => {
                self.on_command(cmd);
            }
            Route::Shadow => {
                self.owners.shadow_answer(cmd);
            }
            Route::Foreign => {}
        }
        route
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Counts plant resets: samples and answers of an older epoch belong to
    /// the pose before the last reset.
    pub fn epoch(&self) -> u32 {
        self.epoch
    }

    pub fn fault(&self) -> Fault {
        if self.fault != Fault::None {
            self.fault
        } else {
            self.plant.fault()
        }
    }

    /// Offers a received command; the newest one wins at the next latch.
    pub fn on_command(&mut self, cmd: &CurrentCommand) -> CommandVerdict {
        let mut c = *cmd;
        let verdict = self.screen(&mut c);
        if verdict != CommandVerdict::Rejected {
            self.accept(c);
        }
        verdict
    }

    /// Takes a screened command as the newest one.
    fn accept(&mut self, mut c: CurrentCommand) {
        if c.flags & cmd_flags::RESET_PLANT != 0 && self.clock == ClockMode::Lockstep {
            self.reset_plant();
            // Whatever was computed for the old pose must not reach the new one.
            c.iq_a = [0.0; 3];
        }
        self.last_command_tick = c.tick;
        self.owners.applied(c.tick, c.iq_a);
        self.pending = Some(c);
    }

    /// Trips the drives on a command no controller in its right mind sends,
    /// whatever tick it claims to answer: a non-finite current (never
    /// applied) or one over the peak current (limited to it).
    fn screen(&mut self, c: &mut CurrentCommand) -> CommandVerdict {
        if !c.iq_a.iter().all(|x| x.is_finite()) {
            self.counters.rejected_commands += 1;
            self.trip(Fault::InvalidCommand);
            return CommandVerdict::Rejected;
        }
        if c.iq_a.iter().any(|x| x.abs() > self.peak_a) {
            for x in &mut c.iq_a {
                *x = x.clamp(-self.peak_a, self.peak_a);
            }
            self.counters.clamped_commands += 1;
            self.trip(Fault::OverCurrent);
            return CommandVerdict::Clamped;
        }
        CommandVerdict::Accepted
    }

    /// Lockstep: takes commands from `next` until one answers tick `k`, and
    /// stops there (the hand-off's critical path). Commands for an earlier
    /// tick are second answers to a sample sent again: carried out once
    /// already, and a `RESET_PLANT` in one must not reset the plant a tick
    /// late, so they are skipped, which keeps lockstep independent of when
    /// the machine stalled. So are answers to a sample of the pose before a
    /// reset (an older epoch), sent before the reset was known.
    ///
    /// An answer to a *later* sample means the controller never saw sample
    /// `k` (it subscribed after it went out): tick `k + 1` holds the last
    /// set-point (`Answer::Skipped`), and that answer waits for its own tick.
    /// Taking it for `k`'s would leave the loops a sample out of step: each
    /// command would then drive the tick of its own sample, and the next plant
    /// reset would cost a tick.
    pub fn take_answer(
        &mut self,
        k: u64,
        mut next: impl FnMut() -> Option<CurrentCommand>,
    ) -> Answer {
        // Taken in already: the clock was realtime until this tick.
        if self.pending.is_some_and(|c| c.tick == k) {
            return Answer::Taken;
        }
        loop {
            let (mut c, stashed) = match self.early.take() {
                Some(c) => (c, true),
                None => match next() {
                    Some(c) => (c, false),
                    None => return Answer::Waiting,
                },
            };
            if !stashed {
                match self.owners.route(&c, self.tick, self.plant.enabled()) {
                    Route::Live => {}
                    Route::Shadow => {
                        self.owners.shadow_answer(&c);
                        continue;
                    }
                    Route::Foreign => continue,
                }
                if self.screen(&mut c) == CommandVerdict::Rejected {
                    continue;
                }
            }
            if c.tick < k || c.epoch != self.epoch {
                continue;
            }
            // Samples up to k + 1 are out: a later tick answers none of them.
            if c.tick > k + 1 {
                self.counters.rejected_commands += 1;
                continue;
            }
            if c.tick > k {
                self.early = Some(c);
                return Answer::Skipped;
            }
            self.accept(c);
            return Answer::Taken;
        }
    }

    /// Lockstep, the live answer to the awaited sample taken: a command
    /// received while the shadow's answer is awaited. The live
    /// controller's next answer waits for its own tick, as in `take_answer`.
    #[inline]
    pub fn offer_while_shadow_awaited(&mut self, cmd: &CurrentCommand) {
        match self.owners.route(cmd, self.tick, self.plant.enabled()) {
            Route::Live => {
                let mut c = *cmd;
                let answered = self.pending.map_or(0, |p| p.tick);
                if c.tick > answered
                    && c.epoch == self.epoch
                    && self.early.is_none()
                    && self.screen(&mut c) != CommandVerdict::Rejected
                {
                    self.early = Some(c);
                }
            }
            Route::Shadow => {
                self.owners.shadow_answer(cmd);
            }
            Route::Foreign => {}
        }
    }

    /// Whether the controller's latest answer says it has no job to follow.
    pub fn controller_idle(&self) -> bool {
        self.pending.is_some_and(|c| c.flags & cmd_flags::IDLE != 0)
    }

    /// Has the controller answered the feedback of tick `k`?
    pub fn answered(&self, k: u64) -> bool {
        self.pending.is_some_and(|c| c.tick >= k)
    }

    /// Tick boundary: the newest command enters the delay line, the oldest one
    /// reaches the drives. Without a fresh command the last set-point is held
    /// (ride-through). Realtime: `t` says when the tick started; the
    /// watchdog switches the drives off once the controller has been silent
    /// for `watchdog_timeout_ns` of wall time, not counting the HAL's own
    /// stalls, and a held tick counts as the controller's miss only when it
    /// had the sample for a whole period. Lockstep passes a default `t`.
    pub fn latch(&mut self, t: TickStart) {
        let expected = self.tick.saturating_sub(1);
        let realtime = self.clock == ClockMode::Realtime;
        if realtime {
            self.counters.late_ticks += u64::from(t.late);
            self.counters.lateness[lateness::bucket(t.lateness_ns)] += 1;
            if t.slipped > 0 {
                self.counters.slips += 1;
                self.counters.slipped_ticks += t.slipped;
            }
        }
        let had_whole_period = !self.prev_late && t.slipped == 0;
        self.prev_late = t.late;
        let fresh = self.pending.is_some();
        let past_bound = self.pending.and_then(|c| past_bound(c.flags));
        let next_sample = self.next_sample();
        self.owners.at_tick(self.tick);
        self.owners.latched(
            expected,
            next_sample,
            fresh || !had_whole_period || !self.plant.enabled(),
            past_bound,
            realtime,
        );
        let next = match self.pending.take() {
            Some(c) => {
                if c.tick < expected {
                    self.counters.late_commands += 1;
                }
                self.silence_ns = 0;
                self.last_fresh_wall_ns = t.start_ns;
                if realtime {
                    self.fresh_in_realtime = self.fresh_in_realtime.saturating_add(1);
                }
                if self.counters.miss_run > 0 {
                    self.counters.miss_runs[miss_runs::bucket(self.counters.miss_run)] += 1;
                    self.counters.miss_run = 0;
                }
                c.iq_a
            }
            None => {
                // Disabled drives hold nothing: no miss to count.
                if self.tick > 0 && self.plant.enabled() {
                    self.counters.held_ticks += 1;
                    self.counters.miss_run += 1;
                    self.counters.longest_miss_run =
                        self.counters.longest_miss_run.max(self.counters.miss_run);
                    if !realtime || had_whole_period {
                        self.counters.missed_commands += 1;
                    }
                }
                if realtime && self.plant.enabled() {
                    self.silence_ns += t.elapsed_ns;
                    if self.silence_ns >= self.watchdog_timeout_ns {
                        self.fault_wall_ns = t.start_ns;
                        self.trip(Fault::ControllerTimeout);
                    }
                }
                // Hold the last set-point until the watchdog decides.
                self.delay[(self.delay_head + self.delay_len - 1) % self.delay_len]
            }
        };
        self.delay[self.delay_head] = next;
        self.delay_head = (self.delay_head + 1) % self.delay_len;
    }

    /// Wall time the controller has been silent, as the watchdog counts it [ns].
    pub fn silence_ns(&self) -> u64 {
        self.silence_ns
    }

    /// Whether the watchdog counts the silence of a controller that had
    /// been answering in realtime (at least `SETTLED_ANSWERS` since the
    /// clock began or the drives were enabled), with the drives on. One
    /// that has not answered so far may not have taken up its realtime
    /// priority yet, and must not be kept off the CPU by this loop.
    pub fn watchdog_counting(&self) -> bool {
        self.silence_ns > 0 && self.plant.enabled() && self.fresh_in_realtime >= SETTLED_ANSWERS
    }

    /// The encoder sample of the current tick.
    pub fn feedback(&self, wall_ns: u64) -> HalFeedback {
        HalFeedback {
            tick: self.tick,
            time_ns: self.tick * self.period_ns,
            wall_ns,
            counts: self.plant.encoder_counts(),
            current_a: self.plant.current_a(),
            drives_enabled: self.plant.enabled() as u32,
            fault: self.fault().code(),
            epoch: self.epoch,
            clock: self.clock.code(),
            missed_commands: self.counters.missed_commands,
            late_ticks: self.counters.late_ticks,
            slipped_ticks: self.counters.slipped_ticks,
            slips: self.counters.slips.min(u32::MAX as u64) as u32,
            miss_run: self.counters.miss_run.min(u32::MAX as u64) as u32,
            true_x_m: self.plant.position_m(),
            live_pid: self.owners.of(self.tick).0,
            shadow_pid: self.owners.of(self.tick).1,
        }
    }

    /// Integrates the plant to the next tick with the command at the head of the line.
    pub fn step(&mut self) {
        let iq = if self.plant.enabled() {
            self.delay[self.delay_head]
        } else {
            [0.0; 3]
        };
        self.plant.step(iq, self.period_s);
        self.tick += 1;
    }

    /// Lockstep: the controller did not answer in time.
    pub fn controller_timeout(&mut self) {
        // Disabled drives command nothing, so there is nothing to time out.
        if self.plant.enabled() {
            self.trip(Fault::ControllerTimeout);
        }
    }

    /// Carries out a request; one of an unknown kind is ignored (and not
    /// acknowledged, so its sender learns it was not carried out).
    pub fn on_request(&mut self, req: &HalRequest) {
        let Ok(kind) = HalRequestKind::try_from(req.kind) else {
            return;
        };
        self.owners.at_tick(self.tick);
        match kind {
            HalRequestKind::Enable => {
                self.fault = Fault::None;
                self.plant.clear_fault();
                self.clear_line();
                self.silence_ns = 0;
                self.fresh_in_realtime = 0;
                self.fault_wall_ns = 0;
                self.plant.set_enabled(true);
            }
            HalRequestKind::Disable => self.plant.set_enabled(false),
            HalRequestKind::SetClock => match ClockMode::try_from(req.clock) {
                Ok(mode) => self.requested_clock = Some(mode),
                Err(_) => return,
            },
            HalRequestKind::Shadow => {
                if !self.owners.set_shadow(req.pid, self.next_sample()) {
                    return;
                }
            }
            HalRequestKind::Handover => {
                let why = HandoverReason::try_from(req.reason).unwrap_or(HandoverReason::Operator);
                if !self.owners.hand_over(req.pid, self.next_sample(), why) {
                    return;
                }
            }
        }
        self.ack_seq = req.seq;
    }

    /// The clock mode asked for by the last SET_CLOCK request, once.
    /// Whether a request to change the clock waits for the next tick boundary.
    pub fn clock_request_pending(&self) -> bool {
        self.requested_clock.is_some_and(|mode| mode != self.clock)
    }

    pub fn take_clock_request(&mut self) -> Option<ClockMode> {
        self.requested_clock
            .take()
            .filter(|mode| *mode != self.clock)
    }

    pub fn clock(&self) -> ClockMode {
        self.clock
    }

    /// Runs the clock in `mode` from the next tick on. Drives stay as they
    /// are; the watchdog starts afresh.
    pub fn set_clock(&mut self, mode: ClockMode) {
        self.clock = mode;
        self.silence_ns = 0;
        self.fresh_in_realtime = 0;
        self.prev_late = false;
    }

    pub fn status(&self, wall_ns: u64, pid: u32, total: LoopStats, last_s: LoopStats) -> HalStatus {
        let theta = self.plant.theta_rad();
        HalStatus {
            tick: self.tick,
            time_ns: self.tick * self.period_ns,
            wall_ns,
            pid,
            clock: self.clock.code(),
            drives_enabled: self.plant.enabled() as u32,
            fault: self.fault().code(),
            ack_seq: self.ack_seq,
            late_commands: self.counters.late_commands,
            missed_commands: self.counters.missed_commands,
            rejected_commands: self.counters.rejected_commands,
            clamped_commands: self.counters.clamped_commands,
            late_ticks: self.counters.late_ticks,
            fault_tick: if self.fault() == Fault::None {
                0
            } else {
                self.fault_tick
            },
            last_command_tick: self.last_command_tick,
            epoch: self.epoch,
            slips: self.counters.slips.min(u32::MAX as u64) as u32,
            slipped_ticks: self.counters.slipped_ticks,
            held_ticks: self.counters.held_ticks,
            longest_miss_run_ticks: self.counters.longest_miss_run,
            watchdog_timeout_ns: self.watchdog_timeout_ns,
            loop_cpu: self.sched.cpu,
            loop_nice: self.sched.nice,
            fifo: self.sched.fifo,
            slice_us: self.sched.slice_us,
            group_nice: cell_shared::group::code(),
            _pad_sched: 0,
            miss_runs: self.counters.miss_runs,
            lateness_hist: self.counters.lateness,
            fault_wall_ns: if self.fault() == Fault::ControllerTimeout {
                self.fault_wall_ns
            } else {
                0
            },
            last_command_wall_ns: self.last_fresh_wall_ns,
            current_a: self.plant.current_a(),
            i2t_fraction: self.plant.i2t_fraction(),
            theta_rad: theta,
            live_pid: self.owners.live(),
            shadow_pid: self.owners.shadow(),
            shadow_since_tick: self.owners.stats.since_tick,
            shadow_ticks: self.owners.stats.ticks,
            shadow_compared: self.owners.stats.compared,
            shadow_missed: self.owners.stats.missed,
            shadow_diff_max_a: self.owners.stats.diff_max_a,
            shadow_diff_sum_a: self.owners.stats.diff_sum_a,
            foreign_commands: self.owners.foreign_commands,
            foreign_pid: self.owners.foreign_pid,
            handover_reason: self.owners.handover_reason.code(),
            shadow_end: self.owners.shadow_end.code(),
            shadow_end_pid: self.owners.shadow_end_pid,
            handovers: self.owners.handovers,
            rollbacks: self.owners.rollbacks,
            handover_tick: self.owners.handover_tick,
            handover_asked_tick: self.owners.handover_asked_tick,
            handover_trigger_tick: self.owners.trigger_tick,
            // The loop's process fills these in (`alloc::HotCount`).
            heap_allocations: 0,
            pooled_allocations: 0,
            total,
            last_s,
        }
    }

    /// Realtime: drops a shadow silent for `timeout_ticks`.
    #[inline]
    pub fn watch_shadow(&mut self, timeout_ticks: u64) {
        if self.owners.shadow_silent_for(self.tick) > timeout_ticks {
            self.owners.drop_shadow(HandoverReason::Silent);
        }
    }

    fn trip(&mut self, code: Fault) {
        if self.fault == Fault::None {
            self.fault = code;
            self.fault_tick = self.tick;
        }
        self.plant.set_enabled(false);
        self.clear_line();
    }

    fn clear_line(&mut self) {
        self.delay = [[0.0; 3]; MAX_DELAY];
    }

    fn reset_plant(&mut self) {
        self.plant.reset();
        self.clear_line();
        self.epoch = self.epoch.wrapping_add(1);
    }

    pub fn is_lockstep(&self) -> bool {
        self.clock == ClockMode::Lockstep
    }
}

/// The bound a command's controller says the tick before passed, if any.
fn past_bound(flags: u32) -> Option<HandoverReason> {
    if flags & cmd_flags::OVER_BOUND != 0 {
        Some(HandoverReason::ContourError)
    } else if flags & cmd_flags::OVER_TRACKING != 0 {
        Some(HandoverReason::TrackingError)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hal(clock: ClockMode) -> Hal {
        let cfg = CellConfig::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/cell.toml"
        )))
        .unwrap();
        let mut h = Hal::new(&cfg, Plant::new(&cfg).unwrap(), clock);
        h.on_request(&HalRequest {
            tick: 0,
            time_ns: 0,
            seq: 1,
            kind: HalRequestKind::Enable.code(),
            clock: 0,
            pid: 0,
            reason: 0,
        });
        h
    }

    const P: u64 = 50_000;

    fn on_time() -> TickStart {
        TickStart {
            elapsed_ns: P,
            ..Default::default()
        }
    }

    fn cmd(tick: u64, iq: f64) -> CurrentCommand {
        CurrentCommand {
            tick,
            time_ns: 0,
            iq_a: [iq; 3],
            flags: 0,
            epoch: 0,
            pid: 7,
            _pad: 0,
        }
    }

    #[test]
    fn take_answer_skips_second_answers_and_stops_at_the_answer() {
        let mut h = hal(ClockMode::Lockstep);
        let mut late = cmd(4, 0.0);
        late.flags = cmd_flags::RESET_PLANT;
        let mut queue = vec![cmd(6, 0.2), cmd(5, 0.1), late];
        let epoch = h.epoch;
        assert_eq!(h.take_answer(5, || queue.pop()), Answer::Taken);
        assert_eq!(h.epoch, epoch, "a second answer for tick 4 reset the plant");
        assert_eq!(h.pending.map(|c| c.tick), Some(5));
        assert_eq!(queue.len(), 1, "the answer for tick 6 waits for its tick");
        assert_eq!(h.take_answer(7, || None), Answer::Waiting);
    }

    /// Two samples in flight: the answer to k - 1 resets the plant while the
    /// sample of k from the old pose is already out. Its answer (old epoch)
    /// must not drive the new pose; the one to k sent again from it does.
    #[test]
    fn after_a_reset_answers_of_the_old_epoch_are_skipped() {
        let mut h = hal(ClockMode::Lockstep);
        let old = h.epoch();
        let mut reset = cmd(4, 0.3);
        reset.flags = cmd_flags::RESET_PLANT;
        let mut stale = cmd(5, 0.2);
        stale.epoch = old;
        let mut fresh = cmd(5, 0.1);
        fresh.epoch = old.wrapping_add(1);
        let mut queue = vec![fresh, stale, reset];
        assert_eq!(h.take_answer(4, || queue.pop()), Answer::Taken);
        assert_eq!(h.epoch(), old.wrapping_add(1), "the reset was carried out");
        assert_eq!(
            h.pending.map(|c| c.iq_a),
            Some([0.0; 3]),
            "no current into the new pose"
        );
        h.latch(TickStart::default());
        assert_eq!(h.take_answer(5, || queue.pop()), Answer::Taken);
        assert!(queue.is_empty());
        assert_eq!(
            h.pending.map(|c| (c.epoch, c.iq_a)),
            Some((fresh.epoch, [0.1; 3]))
        );
    }

    /// Ticks `k` of a realtime HAL whose controller answers while `answer(k)`.
    fn run(h: &mut Hal, ticks: std::ops::Range<u64>, answer: impl Fn(u64) -> bool) {
        for k in ticks {
            h.latch(on_time());
            let _ = h.feedback(0);
            if answer(k) {
                h.on_command(&cmd(k, 0.1));
            }
            h.step();
        }
    }

    /// Right after a hand-over, a command flagged `OVER_BOUND` or
    /// `OVER_TRACKING` hands the robot back at the next sample.
    #[test]
    fn a_new_live_controller_past_a_bound_is_handed_back() {
        for (over, why) in [
            (cmd_flags::OVER_BOUND, HandoverReason::ContourError),
            (cmd_flags::OVER_TRACKING, HandoverReason::TrackingError),
        ] {
            handed_back_on(over, why);
        }
    }

    fn handed_back_on(over: u32, why: HandoverReason) {
        let mut h = hal(ClockMode::Realtime);
        let answer = |h: &mut Hal, pid: u32, k: u64, flags: u32| {
            let mut c = cmd(k, 0.1);
            c.pid = pid;
            c.flags = flags;
            h.offer(&c);
        };
        let request = |h: &mut Hal, kind: HalRequestKind, pid: u32| {
            h.on_request(&HalRequest {
                seq: 9,
                kind: kind.code(),
                pid,
                reason: HandoverReason::Operator.code(),
                ..Default::default()
            });
        };
        for k in 0..20 {
            if k == 5 {
                request(&mut h, HalRequestKind::Shadow, 8);
            }
            if k == 10 {
                request(&mut h, HalRequestKind::Handover, 8);
            }
            h.latch(on_time());
            let _ = h.feedback(0);
            let flag = if k >= 15 { over } else { 0 };
            answer(&mut h, 7, k, 0);
            answer(&mut h, 8, k, flag);
            h.step();
        }
        assert_eq!(
            (h.owners.handovers, h.owners.rollbacks, h.owners.live()),
            (1, 1, 7)
        );
        assert_eq!(h.owners.handover_reason, why);
        assert_eq!(h.owners.handover_tick, 16);
    }

    /// A controller that subscribed late answers sample 1 first: tick 1 holds,
    /// and that answer drives tick 2, never tick 1 (the loops stay in step).
    #[test]
    fn an_answer_to_a_later_sample_waits_for_its_own_tick() {
        let mut h = hal(ClockMode::Lockstep);
        h.step();
        let mut queue = vec![cmd(2, 0.2), cmd(1, 0.1)];
        assert_eq!(h.take_answer(0, || queue.pop()), Answer::Skipped);
        h.latch(TickStart::default());
        assert_eq!(h.counters.missed_commands, 1);
        assert_eq!(h.take_answer(1, || queue.pop()), Answer::Taken);
        assert_eq!(h.pending.map(|c| c.tick), Some(1));
        h.latch(TickStart::default());
        h.step();
        assert_eq!(h.take_answer(2, || queue.pop()), Answer::Taken);
        assert_eq!(h.pending.map(|c| c.iq_a), Some([0.2; 3]));
    }

    /// A rogue command for a sample never published neither stands in for
    /// the answer nor blocks the real one; a non-finite one faults whatever
    /// tick it claims.
    #[test]
    fn commands_for_unpublished_samples_are_dropped_and_bad_values_trip() {
        let mut h = hal(ClockMode::Lockstep);
        h.step();
        let mut queue = vec![cmd(0, 0.1), cmd(u64::MAX / 2, 0.3)];
        assert_eq!(h.take_answer(0, || queue.pop()), Answer::Taken);
        assert_eq!(h.pending.map(|c| c.iq_a), Some([0.1; 3]));
        assert_eq!(h.counters.rejected_commands, 1);
        let mut queue = vec![cmd(u64::MAX / 2, f64::NAN)];
        assert_eq!(h.take_answer(1, || queue.pop()), Answer::Waiting);
        assert_eq!(h.fault(), Fault::InvalidCommand);
    }

    #[test]
    fn watchdog_rides_through_then_switches_off() {
        let mut h = hal(ClockMode::Realtime);
        run(&mut h, 0..10, |_| true);
        // Silent for just under the 5 ms timeout (the answer to tick 9
        // still drives tick 10, the answer to 10 + limit - 1 comes after
        // the latch of its tick): the set-point is held.
        let limit = h.watchdog_timeout_ns / P;
        run(&mut h, 10..10 + limit - 1, |_| false);
        assert!(h.plant.enabled(), "tripped before the timeout");
        assert_eq!(
            h.delay[(h.delay_head + h.delay_len - 1) % h.delay_len],
            [0.1; 3]
        );
        assert_eq!(h.counters.missed_commands, limit - 2);
        // The controller comes back: the run ends, nothing latched.
        run(&mut h, 10 + limit - 1..20 + limit, |_| true);
        assert_eq!(h.fault(), Fault::None);
        assert_eq!(h.counters.longest_miss_run, limit - 1);
        assert_eq!(h.counters.miss_run, 0);
        // Silent for the whole timeout: off.
        run(&mut h, 20 + limit..21 + 2 * limit, |_| false);
        assert_eq!(h.fault(), Fault::ControllerTimeout);
        assert!(!h.plant.enabled());
    }

    #[test]
    fn the_watchdog_keeps_the_hal_awake_only_for_a_settled_controller() {
        let mut h = hal(ClockMode::Realtime);
        // Just taken up the realtime clock: its silence may be a controller
        // that has not raised its priority yet.
        let n = SETTLED_ANSWERS;
        run(&mut h, 0..n - 1, |_| true);
        run(&mut h, n - 1..n + 1, |_| false);
        assert!(h.plant.enabled() && !h.watchdog_counting());
        run(&mut h, n + 1..n + 3, |_| true);
        run(&mut h, n + 3..n + 5, |_| false);
        assert!(h.watchdog_counting());
        // Answering again, or tripped: nothing to count.
        run(&mut h, n + 5..n + 7, |_| true);
        assert!(!h.watchdog_counting());
        let limit = h.watchdog_timeout_ns / P;
        run(&mut h, n + 7..n + 7 + 2 * limit, |_| false);
        assert_eq!(h.fault(), Fault::ControllerTimeout);
        assert!(!h.watchdog_counting());
        // A new clock starts the count again.
        h.set_clock(ClockMode::Realtime);
        assert!(!h.watchdog_counting());
    }

    #[test]
    fn a_hal_stall_is_a_slip_not_the_controllers_miss() {
        let mut h = hal(ClockMode::Realtime);
        run(&mut h, 0..5, |_| true);
        // The HAL was stopped for 20 ms after publishing tick 4.
        h.latch(TickStart {
            lateness_ns: 20_000_000,
            late: true,
            slipped: 400,
            elapsed_ns: P,
            ..Default::default()
        });
        assert_eq!((h.counters.slips, h.counters.slipped_ticks), (1, 400));
        assert_eq!(
            h.counters.held_ticks, 0,
            "the answer was in before the stall"
        );
        h.step();
        // Stalled again, this time before the answer came.
        h.latch(TickStart {
            lateness_ns: 20_000_000,
            late: true,
            slipped: 400,
            elapsed_ns: P,
            ..Default::default()
        });
        assert_eq!(h.counters.missed_commands, 0, "a slip is not a miss");
        assert_eq!(h.counters.held_ticks, 1);
        assert_eq!(h.silence_ns(), P);
        assert!(h.plant.enabled());
    }

    #[test]
    fn a_miss_after_a_late_tick_is_excused_but_watched() {
        let mut h = hal(ClockMode::Realtime);
        run(&mut h, 0..5, |_| true);
        h.latch(TickStart {
            lateness_ns: 30_000,
            late: true,
            slipped: 0,
            elapsed_ns: P + 30_000,
            ..Default::default()
        });
        h.step();
        // Its sample went out 30 us late: no answer 20 us later is no miss.
        h.latch(TickStart {
            lateness_ns: 0,
            late: false,
            slipped: 0,
            elapsed_ns: 20_000,
            ..Default::default()
        });
        assert_eq!(h.counters.missed_commands, 0);
        assert_eq!(h.counters.held_ticks, 1);
        assert_eq!(h.silence_ns(), 20_000);
    }

    #[test]
    fn non_finite_is_never_applied() {
        let mut h = hal(ClockMode::Lockstep);
        assert_eq!(h.on_command(&cmd(0, f64::NAN)), CommandVerdict::Rejected);
        assert_eq!(h.fault(), Fault::InvalidCommand);
        assert!(!h.plant.enabled());
        assert_eq!(h.counters.rejected_commands, 1);
        let mut h = hal(ClockMode::Lockstep);
        assert_eq!(h.on_command(&cmd(0, 1e6)), CommandVerdict::Clamped);
        assert_eq!(h.fault(), Fault::OverCurrent);
        assert!(h.fault().describe().contains("over the peak current"));
        assert_eq!(h.counters.clamped_commands, 1);
    }

    #[test]
    fn late_commands_are_counted() {
        let mut h = hal(ClockMode::Realtime);
        h.latch(on_time());
        h.step();
        h.step();
        h.on_command(&cmd(0, 0.0));
        h.latch(on_time());
        assert_eq!(h.counters.late_commands, 1);
    }
}
