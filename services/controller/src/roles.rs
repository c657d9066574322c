//! What the HAL's samples make of this controller process, and what that
//! asks of the loop. Every sample names the live controller and the shadow
//! (`HalFeedback::live_pid`, `shadow_pid`):
//!
//! - live: answer; when a new shadow is named, hand it this cycle's state
//!   just before answering that sample (`Cycle::snapshot`);
//! - shadow: answer the same way, ticks flagged `tm_flags::SHADOW`; the HAL
//!   compares, never applies;
//! - candidate (`--shadow`): wait until named the shadow, keeping the
//!   reference stream's history, then take up the live state
//!   (`Cycle::restore`) and answer from that very sample on;
//! - neither, beside a live controller: refused; after `REFUSED_FOR_NS`
//!   the process gives up with a message that names the live one.

use crate::publish::Telemetry;
use anyhow::anyhow;
use cell_controller::cycle::Cycle;
use cell_shared::channels::{
    self, cmd_flags, ControllerRole, ControllerSnapshot, CurrentCommand, HalFeedback,
    ReferenceBlock, REF_BLOCK, REF_RING,
};
use cell_shared::config::CellConfig;
use cell_shared::ipc::{self, CellNode, Sub};
use cell_shared::rt::{self, Shutdown};
use std::collections::VecDeque;
use std::time::Duration;

/// How long a controller refused beside a live one keeps trying [ns]: long
/// enough for the HAL to adopt it after the live one died (its lockstep
/// timeout and the watchdog), short enough to tell a mistaken start.
const REFUSED_FOR_NS: u64 = 5_000_000_000;
/// How long a candidate waits to be named the shadow [ns].
const UNNAMED_FOR_NS: u64 = 10_000_000_000;
/// Blocks of the reference history a candidate keeps: a whole ring.
const HISTORY_BLOCKS: usize = REF_RING / REF_BLOCK;
/// Live answers a shadow keeps, by tick.
const KEPT: usize = 8;
/// Lockstep: how long a shadow waits for the live answer to the sample
/// before the one it computes [ns].
const APPLIED_WAIT_NS: u64 = 200_000_000;

/// What the loop does with the sample it has.
pub enum Act {
    Answer,
    /// Not this process's to answer (yet).
    Wait,
    /// Give up: the error says why.
    Quit(anyhow::Error),
}

pub struct Roles {
    /// Every controller's answers: a shadow's observers take the live
    /// one's as what the motors got, as the live controller's own do.
    commands: Sub<CurrentCommand>,
    kept: [Option<CurrentCommand>; KEPT],
    /// The live controller of the sample before.
    prev_live: u32,
    role: ControllerRole,
    live_pid: u32,
    /// As live: the shadow whose state went out.
    served: u32,
    candidate: Option<Candidate>,
    /// After the take-up: blocks the ring had not taken in yet.
    backlog: VecDeque<ReferenceBlock>,
    refused_since_ns: Option<u64>,
    took_up: bool,
    started_as_candidate: bool,
}

struct Candidate {
    snapshots: Sub<ControllerSnapshot>,
    history: VecDeque<ReferenceBlock>,
    own_law: bool,
    snapshot_timeout_ns: u64,
    started_ns: u64,
}

impl Roles {
    /// A controller started as the cell's controller.
    pub fn live(node: &CellNode) -> anyhow::Result<Self> {
        Ok(Roles {
            commands: ipc::subscriber(node, &channels::COMMAND, None)?,
            kept: [None; KEPT],
            prev_live: 0,
            role: ControllerRole::Unowned,
            live_pid: 0,
            served: 0,
            candidate: None,
            backlog: VecDeque::new(),
            refused_since_ns: None,
            took_up: false,
            started_as_candidate: false,
        })
    }

    /// A candidate (`--shadow`); `own_law`: keep the law it was started
    /// with rather than take the live one's.
    pub fn candidate(node: &CellNode, cfg: &CellConfig, own_law: bool) -> anyhow::Result<Self> {
        let candidate = Candidate {
            snapshots: ipc::subscriber(node, &channels::SNAPSHOT, None)?,
            history: VecDeque::with_capacity(HISTORY_BLOCKS + 1),
            own_law,
            snapshot_timeout_ns: cfg.handover.snapshot_timeout_ms * 1_000_000,
            started_ns: rt::now_ns(),
        };
        Ok(Roles {
            role: ControllerRole::Candidate,
            candidate: Some(candidate),
            backlog: VecDeque::with_capacity(HISTORY_BLOCKS + 1),
            started_as_candidate: true,
            ..Roles::live(node)?
        })
    }

    /// A process started as a candidate ends when its cell's HAL does.
    pub fn ends_with_the_hal(&self) -> bool {
        self.started_as_candidate
    }

    pub fn role(&self) -> ControllerRole {
        self.role
    }

    pub fn live_pid(&self) -> u32 {
        self.live_pid
    }

    /// Once, right after the take-up: its allocations are set-up, not the
    /// loop's own.
    pub fn just_took_up(&mut self) -> bool {
        std::mem::take(&mut self.took_up)
    }

    /// The role for the sample `fb`, and what the loop does with it.
    #[inline]
    pub fn take(
        &mut self,
        fb: &HalFeedback,
        cycle: &mut Cycle,
        telemetry: &mut Telemetry,
        me: u32,
        reference: &Sub<ReferenceBlock>,
        stop: &Shutdown,
    ) -> Act {
        self.live_pid = fb.live_pid;
        if self.candidate.is_some() {
            match self.take_up(fb, cycle, me, reference, stop) {
                Ok(true) => {}
                Ok(false) => return Act::Wait,
                Err(e) => return Act::Quit(e),
            }
        }
        self.role = if fb.live_pid == me {
            ControllerRole::Live
        } else if fb.shadow_pid == me {
            ControllerRole::Shadow
        } else {
            ControllerRole::Unowned
        };
        if self.role == ControllerRole::Live && fb.shadow_pid != self.served {
            self.served = fb.shadow_pid;
            if fb.shadow_pid != 0 {
                let s = cycle.snapshot(fb.tick, fb.time_ns, me, fb.shadow_pid);
                let _ = telemetry.snapshots.push(s);
            }
        }
        if self.role != ControllerRole::Unowned || fb.live_pid == 0 {
            self.refused_since_ns = None;
            return Act::Answer;
        }
        let now = rt::now_ns();
        let since = *self.refused_since_ns.get_or_insert(now);
        if now - since > REFUSED_FOR_NS {
            return Act::Quit(anyhow!(
                "cell-controller (pid {}) drives the robot and this one (pid {me}) is neither \
                 its live controller nor its shadow: the HAL refuses its commands; try it \
                 beside the live one with `cellctl shadow start`",
                fb.live_pid
            ));
        }
        Act::Answer
    }

    /// A shadow, before it computes the sample `fb` right after the one it
    /// answered last: its observers take the live controller's answer to
    /// that one as applied (the motors got it, not the shadow's own), which
    /// lockstep waits for. Exact where the laws agree: the live
    /// controller's observers take the same.
    #[inline]
    pub fn take_applied(&mut self, fb: &HalFeedback, cycle: &mut Cycle, stop: &Shutdown) {
        // Right after the take-up the sample before was the live one's too.
        let live = match std::mem::replace(&mut self.prev_live, fb.live_pid) {
            0 => fb.live_pid,
            p => p,
        };
        if self.role != ControllerRole::Shadow || fb.tick == 0 {
            return;
        }
        let Some((last, _)) = cycle.last_answered() else {
            return;
        };
        let k = fb.tick - 1;
        if last != k {
            return;
        }
        let lockstep = fb.clock == cell_shared::config::ClockMode::Lockstep.code();
        let t0 = rt::now_ns();
        let mut spins = 0;
        loop {
            while let Ok(Some(c)) = self.commands.receive() {
                if c.pid == live && c.pid != 0 {
                    self.kept[(c.tick % KEPT as u64) as usize] = Some(*c);
                }
            }
            let found = self.kept[(k % KEPT as u64) as usize]
                .filter(|c| c.tick == k && c.epoch == fb.epoch && c.pid == live);
            if let Some(c) = found {
                // Unpowered answers (drives off, a plant reset) are zeros
                // the live law did not take as its own: neither does this one.
                if fb.drives_enabled != 0 && c.flags & cmd_flags::RESET_PLANT == 0 {
                    cycle.set_applied(c.iq_a);
                }
                return;
            }
            if !lockstep || rt::now_ns() - t0 > APPLIED_WAIT_NS || stop.requested() {
                return;
            }
            spins += 1;
            rt::backoff(spins);
        }
    }

    /// A candidate: `Ok(false)` until the HAL names it the shadow, then
    /// the live state taken up (`Ok(true)`, once).
    #[cold]
    fn take_up(
        &mut self,
        fb: &HalFeedback,
        cycle: &mut Cycle,
        me: u32,
        reference: &Sub<ReferenceBlock>,
        stop: &Shutdown,
    ) -> anyhow::Result<bool> {
        let Some(c) = self.candidate.as_mut() else {
            return Ok(true);
        };
        c.keep_history(reference);
        if fb.shadow_pid != me {
            if rt::now_ns() - c.started_ns > UNNAMED_FOR_NS {
                return Err(anyhow!(
                    "not named the shadow within {} s: `cellctl shadow start` starts a candidate \
                     and names it",
                    UNNAMED_FOR_NS / 1_000_000_000
                ));
            }
            return Ok(false);
        }
        let t0 = rt::now_ns();
        let snapshot = loop {
            let mut found = None;
            while let Ok(Some(s)) = c.snapshots.receive() {
                if s.for_pid == me && s.from_pid == fb.live_pid {
                    found = Some(*s);
                }
            }
            if let Some(s) = found {
                break s;
            }
            if rt::now_ns() - t0 > c.snapshot_timeout_ns || stop.requested() {
                return Err(anyhow!(
                    "the live controller (pid {}) sent no state within {} ms \
                     (handover.snapshot_timeout_ms)",
                    fb.live_pid,
                    c.snapshot_timeout_ns / 1_000_000
                ));
            }
            std::thread::sleep(Duration::from_micros(100));
            c.keep_history(reference);
        };
        c.keep_history(reference);
        let history = c.history.make_contiguous();
        let next = cycle
            .restore(&snapshot, history, c.own_law)
            .map_err(|e| anyhow!("taking up the live controller's state: {e}"))?;
        self.backlog.extend(history[next..].iter().copied());
        if fb.tick > snapshot.tick {
            cycle.align_to(fb);
        }
        self.candidate = None;
        self.took_up = true;
        tracing::info!(
            tick = snapshot.tick,
            live = fb.live_pid,
            "took up the live controller's state; computing as its shadow"
        );
        Ok(true)
    }

    /// Moves the blocks left from the take-up into the ring while it has
    /// room; `true` once none is left (the channel's turn).
    #[inline]
    pub fn take_backlog(&mut self, cycle: &mut Cycle) -> bool {
        while let Some(b) = self.backlog.front() {
            if !cycle.has_room_for_block() {
                return false;
            }
            let _ = cycle.take_block(b);
            self.backlog.pop_front();
        }
        true
    }
}

impl Candidate {
    /// Keeps what the reference stream sends, the newest ring's worth.
    fn keep_history(&mut self, reference: &Sub<ReferenceBlock>) {
        while let Ok(Some(b)) = reference.receive() {
            if self.history.len() == HISTORY_BLOCKS {
                self.history.pop_front();
            }
            self.history.push_back(*b);
        }
    }
}
