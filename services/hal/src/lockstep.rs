//! The lockstep clock: tick k only after the controller's answer to
//! k - 1 (and the shadow's, when there is one), as fast as the slower
//! loop goes, two samples in flight. An idle cell rests between slow
//! ticks until the supervisor rings.

use crate::{drain_requests, publish, ring, send, Clocks, Ports, Status};
use cell_hal::hal::{Answer, Hal, CHECK_EVERY, REPUBLISH_AT_NS};
use cell_hal::pacer::TickStart;
use cell_shared::channels::{HalFeedback, HandoverReason};
use cell_shared::config::{CellConfig, ClockMode, LockstepWait};
use cell_shared::doorbell::{Doorbell, Patience, Side};
use cell_shared::process::{self, ProcState};
use cell_shared::rt::{self, Shutdown};
use std::time::Duration;

/// Lockstep: after a controller timeout, wait this long per tick for a new controller [ns].
const ORPHAN_WAIT_NS: u64 = 1_000_000;
/// Longest sleep of an idle lockstep cell's rest without a doorbell (with
/// one, the supervisor's ring ends it), so that requests are taken in
/// time [ns].
const REST_SLICE_NS: u64 = 10_000_000;
/// Ticks a lockstep HAL woken by the supervisor runs before it rests again:
/// the controller takes in what was sent after its answer to the first of
/// them, so that answer still says idle.
const AWAKE_TICKS: u32 = 4;

/// The tick period of an idle lockstep cell, `None` for as fast as it goes.
fn idle_period_ns(idle_hz: f64) -> Option<u64> {
    (idle_hz > 0.0).then(|| (1e9 / idle_hz).round() as u64)
}

/// An idle lockstep cell's pause before its next tick, until `until_ns`:
/// asleep on the supervisor's ring (without a doorbell, in slices), and
/// over at once when the supervisor rang (a request or a job for the
/// loops), a stop or a clock change is asked for. True when it rang.
fn rest_until(
    until_ns: u64,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    bell: Option<&Doorbell>,
    stop: &Shutdown,
) -> bool {
    loop {
        let seen = bell.map(|b| b.rings(Side::Supervisor));
        drain_requests(hal, ports);
        status.push(hal, false);
        let now = rt::now_ns();
        if now >= until_ns || stop.requested() || hal.clock_request_pending() {
            return false;
        }
        let left = Duration::from_nanos(until_ns - now);
        match (bell, seen) {
            (Some(b), Some(seen)) => {
                b.sleep(Side::Supervisor, seen, left);
                // What it rang for is taken in at the tick boundary next.
                if b.rings(Side::Supervisor) != seen {
                    return true;
                }
            }
            _ => std::thread::sleep(left.min(Duration::from_nanos(REST_SLICE_NS))),
        }
    }
}

/// How often a lockstep wait for the shadow asks `/proc` whether it still
/// runs: a live shadow answers within microseconds.
const SHADOW_LOOK_NS: u64 = 1_000_000;

/// Lockstep: a shadow computes on every sample, so tick k waits for its
/// answer to k - 1 too, up to `handover.shadow_timeout_ms`; a shadow silent
/// longer, or found gone, is dropped. Its answer changes nothing of the
/// live one's.
fn wait_for_shadow(
    cfg: &CellConfig,
    hal: &mut Hal,
    ports: &Ports,
    status: &mut Status,
    k: u64,
    stop: &Shutdown,
) {
    if k == 0 || hal.owners.shadow_answered(k - 1) {
        return;
    }
    let t0 = rt::now_ns();
    let limit_ns = cfg.handover.shadow_timeout_ms * 1_000_000;
    let mut looked_ns = t0;
    let mut spins = 0u32;
    while !hal.owners.shadow_answered(k - 1) && !stop.requested() {
        match ports.commands.receive() {
            Ok(Some(c)) => {
                hal.offer_while_shadow_awaited(&c);
                continue;
            }
            _ => {
                spins += 1;
                rt::backoff(spins);
            }
        }
        if spins.is_multiple_of(CHECK_EVERY) {
            // A long wait must not look like a dead HAL to the supervisor.
            status.push(hal, false);
        }
        let now = rt::now_ns();
        if now - t0 > limit_ns {
            hal.owners.drop_shadow(HandoverReason::Silent);
        } else if now - looked_ns > SHADOW_LOOK_NS {
            // A shadow that died answers nothing: let go of it now instead
            // of holding the cell for the whole timeout. A stopped one may
            // go on, and keeps its timeout.
            looked_ns = now;
            if process::proc_state(hal.owners.shadow()) == ProcState::Gone {
                hal.owners.drop_shadow(HandoverReason::Exited);
            }
        }
    }
}

/// Lockstep: tick k only after the answer to k - 1. Returns the clock mode
/// asked for next, or `None` on shutdown. A wait that outlasts a quiet
/// hand-off sleeps on the doorbell (`cell_shared::doorbell`).
pub(crate) fn run_lockstep(
    clocks: &Clocks,
    hal: &mut Hal,
    status: &mut Status,
) -> Option<ClockMode> {
    let (cfg, ports, bell, stop) = (clocks.cfg, clocks.ports, clocks.bell, clocks.stop);
    // Sample k goes out as soon as tick k - 1 is integrated, before the answer
    // to k - 1 is in: with a transport delay of at least one tick it does not
    // depend on that answer. So the controller works on k while this loop waits
    // for, latches and integrates the answer to k - 1: two samples in flight,
    // the same samples and commands as one at a time.
    let mut ls = Lockstep::new(cfg, bell, publish(hal, ports));
    ring(bell);
    // --- hot path start: one iteration per tick, no allocation, no lock, no log ---
    while !stop.requested() {
        let k = hal.tick();
        let epoch = hal.epoch();
        ls.await_answer(k, hal, ports, status, stop);
        if !ls.orphaned {
            wait_for_shadow(cfg, hal, ports, status, k, stop);
        }
        ls.rest_while_idle(hal, ports, status, stop);
        let start = rt::now_ns();
        ls.last_start = start;
        if hal.epoch() != epoch {
            // The answer reset the plant: sample k as it is now replaces the
            // one sent before the reset, which the controller then skips.
            publish(hal, ports);
        }
        // Requests (enable, disable) take effect at a tick boundary.
        drain_requests(hal, ports);
        hal.latch(TickStart::default());
        hal.step();
        ls.fb = publish(hal, ports);
        ring(bell);
        let end = rt::now_ns();
        ls.last_end = end;
        status.timer.cycle(start, end, 0);
        status.push_at(hal, end, false);
        if let Some(mode) = hal.take_clock_request() {
            return Some(mode);
        }
    }
    // --- hot path end ---
    None
}

/// What the lockstep loop carries from one tick to the next.
struct Lockstep<'a> {
    /// The wait for a live controller's answer before it counts as gone [ns].
    timeout_ns: u64,
    /// The tick period of an idle cell, `None` for as fast as it goes.
    idle_period_ns: Option<u64>,
    /// Rung always (it is the loop's pulse).
    bell: Option<&'a Doorbell>,
    /// The same, slept on only when configured.
    sleep_bell: Option<&'a Doorbell>,
    patience: Patience,
    /// The controller timed out and none has answered since.
    orphaned: bool,
    /// When the last tick started [ns].
    last_start: u64,
    /// When the last tick's sample went out [ns]: where the wait for its
    /// answer begins, within a few bookkeeping steps.
    last_end: u64,
    /// Ticks left without a rest after the supervisor's ring.
    awake: u32,
    /// The sample out last, sent again to a controller that missed it.
    fb: HalFeedback,
}

impl<'a> Lockstep<'a> {
    fn new(cfg: &CellConfig, bell: Option<&'a Doorbell>, fb: HalFeedback) -> Lockstep<'a> {
        let now = rt::now_ns();
        Lockstep {
            timeout_ns: cfg.drive.lockstep_timeout_ms * 1_000_000,
            idle_period_ns: idle_period_ns(cfg.cell.lockstep_idle_hz),
            bell,
            sleep_bell: bell.filter(|_| cfg.cell.lockstep_wait == LockstepWait::Doorbell),
            patience: Patience::new(now),
            orphaned: false,
            last_start: now,
            last_end: now,
            awake: 0,
            fb,
        }
    }

    /// Waits for the answer to k - 1, which drives tick k: the clock is the
    /// slowest participant. Tick 0 is driven by no answer.
    #[inline]
    fn await_answer(
        &mut self,
        k: u64,
        hal: &mut Hal,
        ports: &Ports,
        status: &mut Status,
        stop: &Shutdown,
    ) {
        let waited = self.last_end;
        let mut republished = 0;
        let mut spins = 0u32;
        if self.idle_period_ns.is_some() && hal.controller_idle() {
            self.patience.begin_resting(waited);
        } else {
            self.patience.begin(waited);
        }
        if k == 0 {
            return;
        }
        loop {
            // Decided before looking: a ring after this wakes the sleep below.
            let step = self.patience.plan(self.sleep_bell, Side::Controller);
            // The answer first, and nothing else before acting on it: this is
            // the hand-off's critical path.
            let answer = hal.take_answer(k - 1, || {
                ports.commands.receive().ok().flatten().map(|c| *c)
            });
            if answer != Answer::Waiting {
                self.orphaned = false;
                return;
            }
            spins += 1;
            let slept = step.take(self.sleep_bell, Side::Controller, spins);
            if !slept && !spins.is_multiple_of(CHECK_EVERY) {
                continue;
            }
            drain_requests(hal, ports);
            let now = rt::now_ns();
            if REPUBLISH_AT_NS
                .get(republished)
                .is_some_and(|&at| now - waited > at)
            {
                // A controller that subscribed after the sample went out never saw
                // it; it answers a sample it has already answered again.
                self.fb.wall_ns = now;
                send(&self.fb, ports);
                ring(self.bell);
                republished += 1;
            }
            if now - waited > self.wait_limit_ns(hal) {
                if !self.orphaned {
                    hal.controller_timeout();
                    self.orphaned = true;
                }
                return;
            }
            if stop.requested() {
                return;
            }
            // A long wait must not look like a dead HAL to the supervisor.
            status.push(hal, false);
        }
    }

    /// How long a silent controller may hold a tick up. Disabled drives
    /// command nothing, so a silent controller holds nothing up (a fault
    /// disabled them after it died): the plant coasts on at the orphan's
    /// pace, and a new controller finds samples to take up.
    #[inline]
    fn wait_limit_ns(&self, hal: &Hal) -> u64 {
        let limit = if self.orphaned {
            ORPHAN_WAIT_NS
        } else {
            self.timeout_ns
        };
        if hal.plant.enabled() {
            limit
        } else {
            limit.min(ORPHAN_WAIT_NS)
        }
    }

    /// An idle cell ticks at `cell.lockstep_idle_hz`, resting in between;
    /// a ring of the supervisor keeps it awake for `AWAKE_TICKS`.
    #[inline]
    fn rest_while_idle(
        &mut self,
        hal: &mut Hal,
        ports: &Ports,
        status: &mut Status,
        stop: &Shutdown,
    ) {
        if self.awake > 0 {
            self.awake -= 1;
            if self.awake == 0 {
                // What woke the cell (enable, disable) took effect at a tick
                // boundary since: the status says so at once, not at the
                // status thread's next look, which an idle cell makes rare.
                status.push(hal, true);
                status.thread.unpark();
            }
        }
        let idle = hal.controller_idle() && self.awake == 0;
        if let Some(period) = self.idle_period_ns.filter(|_| idle) {
            if rest_until(
                self.last_start + period,
                hal,
                ports,
                status,
                self.bell,
                stop,
            ) {
                self.awake = AWAKE_TICKS;
            }
        }
    }
}
