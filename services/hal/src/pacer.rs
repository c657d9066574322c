//! The realtime clock: an absolute deadline every period, and what happens
//! when the HAL itself falls behind them.
//!
//! A tick that starts late is caught up: the next deadline stays where it
//! was, so emulated time keeps pace with the wall clock. A real drive's
//! clock does not stop when the PC that emulates it is paused (the
//! hypervisor took its vCPU, a busy program its CPU), so the HAL owes the
//! ticks it missed and runs them back to back, each after the controller's
//! answer to the sample before it (`cell-hal`'s `wait_for_deadline`); a
//! controller that does not answer gives the catch-up up
//! (`give_up_catching_up`) and the owed ticks slip.
//! Only a HAL further behind than `slip_after_ticks` (by default 200 ms)
//! lets emulated time *slip*: the tick runs now, the ticks it missed never
//! happen, and the next deadline is one period from now. A stall that long
//! is a stopped process (SIGSTOP, a debugger), not a busy machine: the
//! hypervisor of these VMs pauses a vCPU for up to about 100 ms.

/// When one tick started, measured against its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TickStart {
    /// When the tick started [ns, CLOCK_MONOTONIC].
    pub start_ns: u64,
    /// Behind the deadline [ns].
    pub lateness_ns: u64,
    /// More than a quarter period behind.
    pub late: bool,
    /// Ticks of emulated time that slipped before this one (0 normally).
    pub slipped: u64,
    /// Wall time since the previous tick started, for the watchdog: one
    /// period across a slip and for a late tick (one caught up), since the
    /// HAL's own stall is nobody's silence: the watchdog then counts the
    /// emulated time the controller had [ns].
    pub elapsed_ns: u64,
}

/// Absolute deadlines every period on CLOCK_MONOTONIC, with slips.
#[derive(Debug, Clone)]
pub struct Pacer {
    period_ns: u64,
    slip_after_ns: u64,
    deadline_ns: u64,
    prev_start_ns: Option<u64>,
    /// Ticks given up on since the last start (`give_up_catching_up`).
    owed: u64,
}

impl Pacer {
    /// A clock whose first tick is due at `first_deadline_ns`.
    pub fn new(period_ns: u64, slip_after_ticks: u32, first_deadline_ns: u64) -> Pacer {
        Pacer {
            period_ns,
            slip_after_ns: period_ns * u64::from(slip_after_ticks),
            deadline_ns: first_deadline_ns,
            prev_start_ns: None,
            owed: 0,
        }
    }

    /// When the next tick is due [ns, CLOCK_MONOTONIC].
    pub fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }

    /// Restarts the schedule: the next tick is due at `deadline_ns`, and
    /// the time since the previous one counts for nothing (a clock mode
    /// change, a HAL that was waiting in lockstep).
    pub fn restart(&mut self, deadline_ns: u64) {
        self.deadline_ns = deadline_ns;
        self.prev_start_ns = None;
    }

    /// The ticks owed up to `now_ns` will not be caught up (the controller
    /// is not answering them): the tick due now starts the schedule anew,
    /// and those before it slip (counted in its `slipped`).
    pub fn give_up_catching_up(&mut self, now_ns: u64) {
        if now_ns > self.deadline_ns {
            self.owed = (now_ns - self.deadline_ns) / self.period_ns;
            self.deadline_ns = now_ns;
        }
    }

    /// The tick due at `deadline_ns()` starts at `now_ns`; the deadline moves
    /// on to the next tick.
    pub fn start(&mut self, now_ns: u64) -> TickStart {
        let lateness_ns = now_ns.saturating_sub(self.deadline_ns);
        let late = lateness_ns > self.period_ns / 4;
        let mut slipped = std::mem::take(&mut self.owed);
        if lateness_ns > self.slip_after_ns {
            slipped += lateness_ns / self.period_ns;
            self.deadline_ns = now_ns;
        }
        let elapsed_ns = match self.prev_start_ns {
            Some(prev) if slipped == 0 && !late => now_ns.saturating_sub(prev),
            _ => self.period_ns,
        };
        self.prev_start_ns = Some(now_ns);
        self.deadline_ns += self.period_ns;
        TickStart {
            start_ns: now_ns,
            lateness_ns,
            late,
            slipped,
            elapsed_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 50_000;

    #[test]
    fn on_time_ticks_keep_absolute_deadlines() {
        let mut p = Pacer::new(P, 2, 1_000_000);
        for k in 0..10 {
            let t = p.start(1_000_000 + k * P + 1_000);
            assert_eq!((t.lateness_ns, t.late, t.slipped), (1_000, false, 0));
        }
        assert_eq!(p.deadline_ns(), 1_000_000 + 10 * P);
    }

    #[test]
    fn a_little_late_is_caught_up() {
        let mut p = Pacer::new(P, 2, 0);
        p.start(0);
        // 1.5 periods late: counted late, the schedule stays.
        let t = p.start(P + 3 * P / 2);
        assert!(t.late);
        assert_eq!(t.slipped, 0);
        // The watchdog counts the period the controller had, not the HAL's lateness.
        assert_eq!(t.elapsed_ns, P);
        assert_eq!(p.deadline_ns(), 2 * P);
    }

    #[test]
    fn ticks_given_up_on_slip_and_the_schedule_starts_anew() {
        let mut p = Pacer::new(P, 100, 1_000_000);
        p.start(1_000_000);
        // Ten periods behind, the controller silent: the owed ticks slip.
        p.give_up_catching_up(1_000_000 + 11 * P);
        let t = p.start(1_000_000 + 11 * P);
        assert_eq!((t.slipped, t.lateness_ns), (10, 0));
        assert_eq!(p.deadline_ns(), 1_000_000 + 12 * P);
        assert_eq!(p.start(1_000_000 + 12 * P).slipped, 0);
    }

    #[test]
    fn a_stall_slips_emulated_time() {
        let mut p = Pacer::new(P, 2, 0);
        p.start(0);
        // Stopped for 5 ms: 100 ticks slip, the next is due a period from now.
        let now = P + 5_000_000;
        let t = p.start(now);
        assert_eq!(t.slipped, 100);
        assert!(t.late);
        assert_eq!(t.elapsed_ns, P, "a stall is not the controller's silence");
        assert_eq!(p.deadline_ns(), now + P);
        let t = p.start(now + P);
        assert_eq!((t.lateness_ns, t.slipped, t.elapsed_ns), (0, 0, P));
    }
}
