//! The realtime clock: one tick per period of the wall clock. The loop
//! sleeps until close to each deadline, takes commands as they come, then
//! latches the newest, publishes the sample and steps the plant; a HAL
//! behind its deadlines catches up tick by tick, each after the
//! controller's answer to the one before.

use crate::{drain, publish, ring, Clocks, Ports, Status};
use cell_hal::hal::Hal;
use cell_hal::pacer::Pacer;
use cell_shared::config::ClockMode;
use cell_shared::doorbell::{Doorbell, Side};
use cell_shared::rt;

/// Realtime: one tick per period on the wall clock. Returns the clock mode
/// asked for next, or `None` on shutdown.
pub(crate) fn run_realtime(
    clocks: &Clocks,
    hal: &mut Hal,
    status: &mut Status,
) -> Option<ClockMode> {
    let (cfg, ports, bell, stop) = (clocks.cfg, clocks.ports, clocks.bell, clocks.stop);
    let period = cfg.period_ns();
    let spin = cfg.realtime.spin_ns;
    let mut pacer = Pacer::new(period, cfg.realtime.slip_after_ticks, rt::now_ns() + period);
    let shadow_timeout_ticks = cfg.handover.shadow_timeout_ms * 1_000_000 / period;
    // --- hot path start: one iteration per tick, no allocation, no lock, no log ---
    while !stop.requested() {
        // While the watchdog counts a silent controller the HAL does not
        // sleep: alone on its CPU, an idle vCPU here wakes up to tens of ms
        // late (the hypervisor takes it), and the drives' timeout is counted
        // on these ticks. Only a FIFO HAL, below the controller's priority:
        // it cannot keep a late controller off the CPU.
        let awake = hal.watchdog_counting() && hal.sched.fifo > 0;
        let spin_now = if awake { period } else { spin };
        if wait_for_deadline(pacer.deadline_ns(), spin_now, period, hal, ports, bell)
            == Wait::Unanswered
        {
            pacer.give_up_catching_up(rt::now_ns());
        }
        let start = rt::now_ns();
        let t = pacer.start(start);
        drain(hal, ports);
        hal.latch(t);
        hal.watch_shadow(shadow_timeout_ticks);
        publish(hal, ports);
        // Wakes a controller asleep until the sample; it runs as soon as
        // this loop sleeps or hands the CPU over.
        ring(bell);
        hal.step();
        let end = rt::now_ns();
        status.timer.cycle(start, end, t.lateness_ns);
        status.push_at(hal, end, false);
        if let Some(mode) = hal.take_clock_request() {
            return Some(mode);
        }
    }
    // --- hot path end ---
    None
}

/// Waits for the tick's deadline, taking commands as they come. Sleeps
/// while the deadline is further than `spin_ns` away: that is when the
/// controller answers, on the CPU the loops share, and when other programs
/// get that CPU. Closer to the deadline it hands the CPU over
/// (`rt::relax`), at least once even when the deadline has passed already,
/// unless the controller is asleep waiting for the next sample: then it has
/// answered the newest one, and a hand-over would only give the CPU to
/// another program for a whole time slice. A HAL that came in behind its
/// deadline is catching up: it goes on only once the controller has
/// answered the sample before (or had `catch_up_wait_ns` for it), so a burst
/// of owed ticks never publishes over a sample the controller did not see.
#[inline]
fn wait_for_deadline(
    deadline_ns: u64,
    spin_ns: u64,
    catch_up_wait_ns: u64,
    hal: &mut Hal,
    ports: &Ports,
    bell: Option<&Doorbell>,
) -> Wait {
    let behind = rt::now_ns() >= deadline_ns;
    loop {
        let now = rt::now_ns();
        if deadline_ns.saturating_sub(now) > spin_ns {
            rt::sleep_until(deadline_ns - spin_ns, 0);
        } else if hal.answered(hal.tick().saturating_sub(1))
            && bell.is_some_and(|b| b.awaited(Side::Hal))
        {
            std::hint::spin_loop();
        } else {
            rt::relax();
        }
        drain(hal, ports);
        let now = rt::now_ns();
        if now >= deadline_ns {
            if !behind || caught_up(hal) {
                return Wait::OnTime;
            }
            if now - deadline_ns > catch_up_wait_ns {
                return Wait::Unanswered;
            }
        }
    }
}

/// How a wait for a deadline ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wait {
    /// At the deadline, or catching up with the controller's answer in.
    OnTime,
    /// Catching up, and the controller did not answer within a period: it
    /// does not share the CPU at the loops' priority (yet), so a HAL that
    /// went on catching up would keep it off that CPU. The ticks still owed
    /// slip.
    Unanswered,
}

/// Behind its deadlines, the HAL runs the ticks it owes back to back, each
/// only after the controller has answered the sample before it (or had
/// `catch_up_wait_ns` to do so): the controller sees every sample, as the
/// emulated drives would have given it, and emulated time catches up with
/// the wall clock instead of slipping.
#[inline]
fn caught_up(hal: &Hal) -> bool {
    hal.tick() == 0 || hal.answered(hal.tick() - 1) || !hal.plant.enabled()
}
