//! The operator's commands: `cellctl` (client) to `cell-supervisor` (server)
//! over one iceoryx2 request-response service carrying bincode bytes.
//!
//! Commands change rarely and carry strings and options, so flexibility beats a
//! fixed layout here; the real-time channels stay fixed-layout. A request that
//! does not decode is answered with an error and counted, never acted on.

pub use crate::wire::CellState;
use crate::wire::{ClockMode, Law};
use serde::{Deserialize, Serialize};

/// Largest encoded request or response [bytes].
pub const MAX_MESSAGE: usize = 64 * 1024;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Request {
    Status,
    Run(RunRequest),
    /// Progress and, when finished, the summary of a job.
    Job {
        job_id: u64,
    },
    Switch {
        controller: String,
    },
    /// Enable the drives (after a fault: clears it first).
    Enable,
    Disable,
    /// Stop the running job: the controller holds where it is.
    Abort,
    /// Run the clock as `clock` ("realtime" or "lockstep") from the next
    /// tick on; refused while a job runs.
    Clock {
        clock: String,
    },
    /// Start a candidate controller process beside the live one.
    ShadowStart(ShadowStart),
    /// End the shadow: the HAL forgets it and its process is stopped.
    ShadowStop,
    /// Make the shadow live at a tick boundary, the live one its shadow;
    /// `rollback`: hand back to the controller a hand-over replaced.
    Handover {
        rollback: bool,
    },
}

/// `cellctl shadow start`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShadowStart {
    /// The candidate's law (default: the live one's).
    pub law: Option<String>,
    /// The controller binary (default: the cell's own `cell-controller`).
    pub binary: Option<String>,
    /// Its config file (default: the cell's).
    pub config: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRequest {
    pub controller: Option<String>,
    pub feed_m_s: Option<f64>,
    /// Point-set file; `None` runs the default spiral.
    pub trajectory: Option<String>,
    pub units_mm: bool,
    /// Start ~1 mm off the path at full feed (convergence experiments).
    pub offset_start: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// One response per operator command: its size in memory does not matter.
#[allow(clippy::large_enum_variant)]
pub enum Response {
    Status(CellStatus),
    Started {
        job_id: u64,
        samples: u64,
        notes: Vec<String>,
    },
    Job(JobReport),
    Switched {
        controller: String,
        tick: u64,
    },
    Shadow(ShadowInfo),
    Handover(HandoverInfo),
    Done(String),
    Error(String),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HalInfo {
    pub alive: bool,
    pub drives_enabled: bool,
    pub fault: u32,
    pub fault_text: String,
    pub late_commands: u64,
    pub missed_commands: u64,
    pub rejected_commands: u64,
    pub clamped_commands: u64,
    pub late_ticks: u64,
    /// Tick at which the fault latched, and the tick the newest command answered.
    pub fault_tick: u64,
    pub last_command_tick: u64,
    pub current_a: [f64; 3],
    pub i2t_fraction: [f64; 3],
    /// Realtime: stalls of the HAL that made emulated time slip, and the
    /// ticks that slipped.
    pub slips: u64,
    pub slipped_ticks: u64,
    /// Ticks held without a fresh command, all of them (`missed_commands`
    /// excuses those after the HAL's own lateness).
    pub held_ticks: u64,
    pub longest_miss_run_ticks: u64,
    /// No fresh command for this long switches the drives off [ns].
    pub watchdog_timeout_ns: u64,
    /// Ended runs of held ticks by length (`channels::miss_runs::BUCKETS`).
    pub miss_runs: [u64; crate::channels::miss_runs::COUNT],
    /// Realtime ticks by how late the HAL started them
    /// (`channels::lateness::BOUNDS_US`: below 1, 2, 5, ... 1000 us, and the rest).
    pub lateness_hist: [u64; crate::channels::lateness::COUNT],
    /// CLOCK_MONOTONIC of the watchdog's trip (0 unless that is the
    /// fault) and of the tick that took in the newest fresh command [ns].
    pub watchdog_trip_wall_ns: u64,
    pub last_command_wall_ns: u64,
    /// The clock loop's heap allocations in its loops (iceoryx2's included),
    /// and the blocks its pool served there.
    pub heap_allocations: u64,
    pub pooled_allocations: u64,
}

/// Loop timing, `halcmd show thread` style, in ns.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LoopInfo {
    pub cycles: u64,
    pub period_mean_ns: f64,
    pub period_max_ns: f64,
    pub compute_mean_ns: f64,
    pub compute_max_ns: f64,
    pub lateness_mean_ns: f64,
    pub lateness_max_ns: f64,
    pub overruns: u64,
    pub underruns: u64,
}

impl From<&crate::channels::LoopStats> for LoopInfo {
    fn from(s: &crate::channels::LoopStats) -> Self {
        LoopInfo {
            cycles: s.cycles,
            period_mean_ns: s.period_mean_ns,
            period_max_ns: s.period_max_ns,
            compute_mean_ns: s.compute_mean_ns,
            compute_max_ns: s.compute_max_ns,
            lateness_mean_ns: s.lateness_mean_ns,
            lateness_max_ns: s.lateness_max_ns,
            overruns: s.overruns,
            underruns: s.underruns,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Processes {
    pub hal: bool,
    pub controller: bool,
    pub supervisor: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellStatus {
    pub state: CellState,
    /// Why the cell is in `fault`, empty otherwise.
    pub reason: String,
    /// The HAL's clock; `None` (`"unknown"` on the wire) while no HAL runs.
    #[serde(with = "clock_or_unknown")]
    pub clock: Option<ClockMode>,
    /// The controller's active law; `None` (`"none"` on the wire) while no
    /// controller runs.
    #[serde(with = "law_or_none")]
    pub controller: Option<Law>,
    pub tick: u64,
    pub domain: String,
    /// The supervisor's config file: `scripts/up.sh` starts every process
    /// of the cell with the same one, so it names the plant.
    #[serde(default)]
    pub config: String,
    pub processes: Processes,
    pub hal: HalInfo,
    /// Controller loop since start.
    #[serde(rename = "loop")]
    pub loop_total: LoopInfo,
    /// Controller loop over the last second.
    pub loop_last_s: LoopInfo,
    /// HAL tick pacing since start.
    pub hal_loop: LoopInfo,
    pub job_id: u64,
    /// Measured platform position (latest telemetry) [m]; `None` (null)
    /// until the supervisor has seen a telemetry block.
    pub platform_m: Option<[f64; 3]>,
    pub reference_rejected: u64,
    pub requests_rejected: u64,
    pub telemetry_lost: u64,
    /// Heap allocations by the controller loop's own code since its hot path
    /// started: 0 in a healthy cell.
    pub loop_allocations: u64,
    /// Heap allocations inside iceoryx2 calls on that thread: its connection
    /// set-ups, none per tick once the loop runs.
    pub transport_allocations: u64,
    /// Blocks that thread took from the pool it reserved before its hot
    /// path: iceoryx2 0.10's `Arc` per loaned sample, about one per tick.
    #[serde(default)]
    pub pooled_allocations: u64,
    /// The controller loop thread's placement and scheduling, e.g.
    /// "CPU 1, nice -20, SCHED_OTHER" (`rt::Applied::text`).
    pub loop_sched: String,
    /// How the supervisor sees the loops: their pulse and their status.
    #[serde(default)]
    pub liveness: Liveness,
    /// What the cell asked of the kernel in realtime and did not get, what
    /// that costs under load and how to grant it; empty when it got all.
    #[serde(default)]
    pub privileges: Vec<String>,
    /// The readers (loggers, views, bridges) that said within the last 2 s
    /// what they attached and lost (`cell/readers/status`).
    #[serde(default)]
    pub readers: Vec<ReaderInfo>,
    /// The shadow controller beside the live one; null without one.
    #[serde(default)]
    pub shadow: Option<ShadowInfo>,
    #[serde(default)]
    pub handover: HandoverInfo,
}

/// The shadow controller, as the HAL compares it and as it reports itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShadowInfo {
    pub pid: u32,
    /// `candidate` (started, not yet computing) or `shadow`.
    pub state: String,
    /// Its law, `none` until it reports.
    pub law: String,
    /// Its binary and config, when this supervisor started it.
    pub binary: String,
    pub config: String,
    /// Its first sample, the answers it sent and the ticks the HAL latched
    /// without its answer in (realtime: its missed deadlines).
    pub since_tick: u64,
    pub ticks: u64,
    pub missed: u64,
    /// Its answers compared with the applied ones, and |shadow - applied|
    /// per joint over them: largest and mean [A].
    pub compared: u64,
    pub diff_max_a: [f64; 3],
    pub diff_mean_a: [f64; 3],
}

/// Hand-overs between live and shadow, as the HAL counts them.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct HandoverInfo {
    /// The first sample under the last swap (the answer `cellctl handover` gives).
    pub tick: u64,
    /// The HAL's tick when it took that swap's request in (or decided it).
    #[serde(default)]
    pub asked_tick: u64,
    /// For a rollback on the contour bound: the tick of the first sample
    /// past it (0 otherwise).
    #[serde(default)]
    pub trigger_tick: u64,
    pub live_pid: u32,
    pub shadow_pid: u32,
    /// Hand-overs to the shadow, and rollbacks to the controller a
    /// hand-over replaced (by the operator or automatic).
    pub handovers: u64,
    pub rollbacks: u64,
    /// Why the last swap happened (`operator`, `rollback`, `missed-commands`, `contour-error`,
    /// `tracking-error`).
    pub reason: String,
    /// How the last shadow ended, empty while none has: why and which process.
    pub shadow_end: String,
    /// Commands of processes neither live nor shadow, refused, and the last such process.
    pub foreign_commands: u64,
    pub foreign_pid: u32,
}

/// A reader of the cell, as its beacon last told it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReaderInfo {
    pub pid: u32,
    /// `cell-logger`, `cell-view` or `cell-bridge`.
    pub program: String,
    /// What it writes or serves: a file, an address.
    pub name: String,
    pub attached: u32,
    pub wanted: u32,
    /// Samples it received, all channels.
    pub samples: u64,
    /// Samples it lost, all channels (each in its channel's unit).
    pub lost: u64,
    /// Telemetry ticks it lost.
    pub telemetry_lost: u64,
    /// Since its last word [ms].
    pub age_ms: u64,
}

impl CellStatus {
    /// The clock as the status prints it.
    pub fn clock_name(&self) -> &'static str {
        clock_text(self.clock)
    }

    /// The law as the status prints it.
    pub fn law_name(&self) -> &'static str {
        law_text(self.controller)
    }
}

/// A reported clock as the status prints it: its name, or "unknown".
pub fn clock_text(clock: Option<ClockMode>) -> &'static str {
    clock.map_or(clock_or_unknown::ABSENT, ClockMode::name)
}

/// A reported law as the status prints it: its name, or "none".
pub fn law_text(law: Option<Law>) -> &'static str {
    law.map_or(law_or_none::ABSENT, Law::name)
}

/// Serde for an optional wire enum as its name, or a fixed word when absent,
/// so that the JSON keeps the plain strings scripts read.
macro_rules! name_or {
    ($module:ident, $ty:ty, $absent:literal) => {
        pub mod $module {
            use super::*;

            pub const ABSENT: &str = $absent;

            pub fn serialize<S: serde::Serializer>(
                v: &Option<$ty>,
                s: S,
            ) -> Result<S::Ok, S::Error> {
                s.serialize_str(v.map_or(ABSENT, |v| v.name()))
            }

            pub fn deserialize<'de, D: serde::Deserializer<'de>>(
                d: D,
            ) -> Result<Option<$ty>, D::Error> {
                let text = String::deserialize(d)?;
                if text == ABSENT {
                    return Ok(None);
                }
                text.parse().map(Some).map_err(serde::de::Error::custom)
            }
        }
    };
}
name_or!(clock_or_unknown, ClockMode, "unknown");
name_or!(law_or_none, Law, "none");

/// The loops as the supervisor sees them. A loop is alive while its pulse
/// (the doorbell's ring count, advanced by the loop thread itself) or its
/// status moves; a status that is old while the pulse moves is late (its
/// helper thread was starved), not a dead process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Liveness {
    /// Since the HAL's loop last rang [ms]; null when it was never seen to.
    pub hal_pulse_age_ms: Option<f64>,
    pub controller_pulse_age_ms: Option<f64>,
    /// Age of the newest status received [ms]; null before the first.
    pub hal_status_age_ms: Option<f64>,
    pub controller_status_age_ms: Option<f64>,
    /// Statuses that arrived more than 100 ms after they were sent, HAL and
    /// controller together.
    pub late_statuses: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobReport {
    pub job_id: u64,
    pub state: CellState,
    pub finished: bool,
    /// Reference samples consumed so far / in the job.
    pub progress: u64,
    pub total: u64,
    pub summary: Option<JobSummary>,
    pub error: Option<String>,
}

/// What `cellctl run --wait --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct JobSummary {
    pub job_id: u64,
    /// The job's law on the contour; a job switched while it ran names every
    /// law in the order they first ran (`ijc+cc`).
    pub controller: String,
    pub feed_m_s: f64,
    /// Telemetry samples of the contour section.
    pub samples: u64,
    pub mean_contour_error_m: f64,
    pub max_contour_error_m: f64,
    pub convergence_s: f64,
    /// The band the error settled into (see docs/experiments.md, "Contour error and convergence").
    pub convergence_band_m: f64,
    /// The emulator's true contour error over the same samples as
    /// `mean_contour_error_m` / `max_contour_error_m` (those are from the
    /// encoders, as a real cell measures).
    pub true_mean_contour_error_m: f64,
    pub true_max_contour_error_m: f64,
    /// The steady-state window, the same for every controller:
    /// `contour::STEADY_AFTER_S` (0.3 s) after the constant feed starts to
    /// its end, from the contour section's start [s].
    pub steady_from_s: f64,
    pub steady_to_s: f64,
    pub steady_mean_contour_error_m: f64,
    pub steady_max_contour_error_m: f64,
    pub true_steady_mean_contour_error_m: f64,
    pub true_steady_max_contour_error_m: f64,
    /// From the contour section's start until the error stays within 50 um
    /// (10 um) for 50 ms, the same band for every controller [s]; null when
    /// it never does.
    pub convergence_s_at_50um: Option<f64>,
    pub convergence_s_at_10um: Option<f64>,
    pub overruns: u64,
    pub underruns: u64,
    pub telemetry_lost: u64,
    /// Job ticks whose telemetry never arrived.
    pub ticks_missing: u64,
    pub switches: u64,
    /// Ticks at which the telemetry shows the law changing.
    pub switch_ticks: Vec<u64>,
    /// Largest per-joint change of the commanded current at a switch [A].
    pub switch_max_step_a: f64,
    /// Per switch and joint: the applied CC term (`iq_a - ijc_a`) changed by
    /// more than its bound `cc_bound_a` (IJC's own step taken out exactly).
    pub switch_bound_violations: u64,
    /// Hand-overs and rollbacks between live and shadow while the job ran,
    /// and why each rollback happened (`operator`, `missed-commands`, ...).
    #[serde(default)]
    pub handovers: u64,
    #[serde(default)]
    pub rollbacks: u64,
    #[serde(default)]
    pub rollback_reasons: Vec<String>,
    pub duration_s: f64,
    /// Wall-clock time of the same ticks: the sum of the controller's tick
    /// periods after the first [s] (ticks whose telemetry was lost, see
    /// `ticks_missing`, are not in it).
    pub wall_s: f64,
    /// `duration_s / wall_s`: the real-time factor while the job ran (1 in
    /// realtime; lockstep runs as fast as the machine allows; 0 when no tick
    /// period arrived). Planning and the operator's round trips are not in it.
    pub speed_x: f64,
    pub trajectory: String,
    pub clock: String,
    /// Realtime: job ticks the HAL started more than a quarter period late.
    pub late_ticks: u64,
    /// Realtime: job ticks the drives held the last set-point because no
    /// fresh command had come, although the controller had had the sample
    /// for a whole period.
    pub missed_commands: u64,
    /// Realtime: ticks of emulated time that never happened because the HAL
    /// itself was stalled (the world paused with it).
    pub slipped_ticks: u64,
    /// Longest run of ticks in a row held without a fresh command.
    pub longest_miss_run_ticks: u64,
    /// Job ticks the controller never ran (their samples were superseded
    /// before it looked): together with lost telemetry, `ticks_missing`.
    pub skipped_ticks: u64,
    /// 64-bit digest (hex, a word at a time) of the job's telemetry after
    /// its first sample: each sample's tick from the job's start, reference index, law,
    /// flags, q, commanded current and contour error, bit for bit. Two
    /// lockstep runs of a job agree on it; the first sample is answered in
    /// the pose the previous job left, before the plant reset.
    pub telemetry_digest: String,
}

#[derive(Debug, thiserror::Error)]
pub enum RpcError {
    #[error("message of {0} bytes exceeds the {MAX_MESSAGE} byte limit")]
    TooLarge(usize),
    #[error("cannot decode message: {0}")]
    Decode(String),
    #[error("cannot encode message: {0}")]
    Encode(String),
}

pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, RpcError> {
    let v = bincode::serde::encode_to_vec(msg, bincode::config::standard())
        .map_err(|e| RpcError::Encode(e.to_string()))?;
    if v.len() > MAX_MESSAGE {
        return Err(RpcError::TooLarge(v.len()));
    }
    Ok(v)
}

pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, RpcError> {
    if bytes.len() > MAX_MESSAGE {
        return Err(RpcError::TooLarge(bytes.len()));
    }
    let cfg = bincode::config::standard().with_limit::<MAX_MESSAGE>();
    let (v, used) = bincode::serde::decode_from_slice(bytes, cfg)
        .map_err(|e| RpcError::Decode(e.to_string()))?;
    if used != bytes.len() {
        return Err(RpcError::Decode(format!(
            "{} trailing bytes",
            bytes.len() - used
        )));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let r = Request::Run(RunRequest {
            controller: Some("cc".into()),
            feed_m_s: Some(0.08),
            trajectory: None,
            units_mm: false,
            offset_start: true,
        });
        assert_eq!(decode::<Request>(&encode(&r).unwrap()).unwrap(), r);
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Reported {
        #[serde(with = "clock_or_unknown")]
        clock: Option<ClockMode>,
        #[serde(with = "law_or_none")]
        law: Option<Law>,
    }

    #[test]
    fn reported_enums_are_their_names_or_the_absent_word() {
        for (r, text) in [
            (
                Reported {
                    clock: Some(ClockMode::Realtime),
                    law: Some(Law::Cc),
                },
                r#"{"clock":"realtime","law":"cc"}"#,
            ),
            (
                Reported {
                    clock: None,
                    law: None,
                },
                r#"{"clock":"unknown","law":"none"}"#,
            ),
        ] {
            assert_eq!(serde_json::to_string(&r).unwrap(), text);
            assert_eq!(serde_json::from_str::<Reported>(text).unwrap(), r);
            assert_eq!(decode::<Reported>(&encode(&r).unwrap()).unwrap(), r);
        }
        let bad = serde_json::from_str::<Reported>(r#"{"clock":"fast","law":"none"}"#);
        assert!(bad
            .unwrap_err()
            .to_string()
            .contains("unknown clock 'fast'"));
    }

    #[test]
    fn garbage_is_rejected() {
        assert!(decode::<Request>(&[0xff, 0xff, 0xff, 0xff, 0x01]).is_err());
        assert!(decode::<Request>(&[]).is_err());
        let mut ok = encode(&Request::Status).unwrap();
        ok.push(0);
        assert!(decode::<Request>(&ok).is_err());
    }
}
