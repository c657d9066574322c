//! The cell's clock and where its realtime loops run.

use super::ClockMode;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellSection {
    /// Control rate [Hz].
    pub tick_hz: f64,
    pub clock: ClockMode,
    /// How a lockstep loop waits for its peer (see `LockstepWait`).
    pub lockstep_wait: LockstepWait,
    /// Ticks per second of a lockstep cell with no job to follow [Hz]; 0 =
    /// as fast as the loops go. An idle cell has nothing to compute, and
    /// every job starts from a reset plant, so this costs no result.
    pub lockstep_idle_hz: f64,
}

/// How a lockstep loop waits for its peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LockstepWait {
    /// Spin while the peer is likely to answer soon, then sleep on the
    /// doorbell until it rings (`doorbell`): fast on a quiet machine and
    /// graceful on a busy one.
    Doorbell,
    /// Spin, then yield, never sleep: the policy to compare the doorbell with.
    Spin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Realtime {
    pub lock_memory: bool,
    /// Where the two loops run (see `Placement`).
    pub placement: Placement,
    /// The loops' CPU (`separate`: the HAL's; the controller takes the one
    /// below), -1 for the last CPU.
    pub loop_cpu: i32,
    /// Nice value of the loop threads (where permitted).
    pub loop_nice: i32,
    /// Nice value of the cell's other threads and processes.
    pub helper_nice: i32,
    /// SCHED_FIFO priority of the loop threads, 0 for SCHED_OTHER.
    pub fifo_priority: i32,
    /// Under SCHED_OTHER (FIFO not asked for or refused): the EEVDF slice
    /// the loop threads ask for, 0 for the kernel's default [ns].
    pub slice_ns: u64,
    /// Nice of each cell process's own session group (autogroup) while the
    /// clock is realtime, where permitted; lockstep sets it back to 0.
    pub session_nice: i32,
    /// Sleep until this long before a deadline, then wait the rest with the
    /// core handed to the other loop; at least the period: never sleep [ns].
    pub spin_ns: u64,
    /// The HAL catches up on the ticks it owes, tick by tick with the
    /// controller's answers, while it is at most this many ticks behind its
    /// deadline; further behind, emulated time slips.
    pub slip_after_ticks: u32,
}

/// Where the realtime loops run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// Both loops on one CPU, handing it to each other while they wait; the
    /// cell's other threads keep off it.
    Shared,
    /// Each loop on a CPU of its own; the other threads keep off both.
    Separate,
    /// No pinning.
    None,
}
