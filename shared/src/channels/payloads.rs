//! The payloads: the fixed-layout `#[repr(C)]` samples every channel
//! carries, and the bit sets and histograms inside them. Their layouts are
//! pinned (the tests below): a change breaks every client in every language.

use crate::payload;
use iceoryx2::prelude::ZeroCopySend;

/// Samples per reference block: 3.2 ms of reference at 20 kHz.
pub const REF_BLOCK: usize = 64;
/// Samples per telemetry block: 1 ms at 20 kHz.
pub const TELEMETRY_BLOCK: usize = 20;

/// Bits of `CurrentCommand::flags`.
pub mod cmd_flags {
    /// Lockstep only: the HAL puts the plant back to the home pose at rest before the
    /// next tick, so every job starts from the same state.
    pub const RESET_PLANT: u32 = 1;
    /// The controller has no job to follow and holds: a lockstep HAL then
    /// ticks at `cell.lockstep_idle_hz`, not as fast as the loops go.
    pub const IDLE: u32 = 2;
    /// Inside a job, the contour error of the tick before passed
    /// `handover.contour_error_bound_m`: right after a hand-over, the HAL
    /// hands the robot back to the former controller.
    pub const OVER_BOUND: u32 = 4;
    /// Inside a job, a joint of the tick before lagged its reference by more
    /// than `handover.tracking_error_bound_rad`: handed back as on
    /// `OVER_BOUND`, the reason `TrackingError`.
    pub const OVER_TRACKING: u32 = 8;
}

/// Bits of `ReferenceSample::flags`.
pub mod ref_flags {
    /// First sample of a job.
    pub const FIRST: u32 = 1;
    /// Last sample of a job: afterwards the controller holds it.
    pub const LAST: u32 = 2;
    /// Lockstep: reset the plant when this sample is consumed.
    pub const RESET: u32 = 4;
    /// Part of the contour the statistics cover (constant feed).
    pub const CONTOUR: u32 = 8;
}

/// Bits of `TelemetrySample::flags`.
pub mod tm_flags {
    /// No reference was available: the controller held the last one.
    pub const UNDERRUN: u32 = 1;
    /// A job reference was consumed this tick.
    pub const JOB: u32 = 2;
    /// The reference sample belongs to the contour (see `ref_flags::CONTOUR`).
    pub const CONTOUR: u32 = 4;
    /// The reference had no curvature: the last valid TNB frame was kept.
    pub const FRAME_HELD: u32 = 8;
    /// The cycle's compute time exceeded the overrun threshold.
    pub const OVERRUN: u32 = 16;
    /// The drives were disabled.
    pub const DRIVES_OFF: u32 = 32;
    /// The HAL's sample came from the lockstep clock.
    pub const LOCKSTEP: u32 = 64;
    /// The cycle took the measured pose as its hold and restarted its
    /// observers (new epoch, drives off, or a resync request).
    pub const RESYNCED: u32 = 128;
    /// A shadow's tick: computed on the live samples, never applied.
    pub const SHADOW: u32 = 256;
}

/// Runs of ticks in a row held without a fresh command, bucketed by length
/// (`HalStatus::miss_runs`).
pub mod miss_runs {
    /// Number of buckets.
    pub const COUNT: usize = 6;

    /// Lower bound of each bucket [ticks] and its label.
    pub const BUCKETS: [(u64, &str); COUNT] = [
        (1, "1"),
        (2, "2-3"),
        (4, "4-7"),
        (8, "8-19"),
        (20, "20-99"),
        (100, ">=100"),
    ];

    /// The bucket of a run of `n` ticks.
    pub fn bucket(n: u64) -> usize {
        BUCKETS.iter().rposition(|(lo, _)| n >= *lo).unwrap_or(0)
    }
}

/// Lateness of ticks, bucketed (`cellctl latency`, `cellctl monitor`).
pub mod lateness {
    /// Upper bound of each bucket but the last, which holds the rest [us].
    pub const BOUNDS_US: [u64; 8] = [1, 2, 5, 10, 20, 50, 100, 1000];

    /// Number of buckets: below each bound, and at or above the last.
    pub const COUNT: usize = BOUNDS_US.len() + 1;

    /// The bucket of a lateness of `ns`.
    pub fn bucket(ns: u64) -> usize {
        BOUNDS_US
            .iter()
            .position(|us| ns < us * 1000)
            .unwrap_or(BOUNDS_US.len())
    }

    /// Each bucket's label: "<1", ..., ">=1000" [us].
    pub fn label(i: usize) -> String {
        match BOUNDS_US.get(i) {
            Some(b) => format!("<{b}"),
            None => format!(">={}", BOUNDS_US[BOUNDS_US.len() - 1]),
        }
    }
}

payload! {
    /// The encoder sample: what the HAL measured at the start of a tick.
    HalFeedback = "cell::HalFeedback" {
        /// Cell tick.
        tick: u64,
        /// Cell time, tick * period [ns].
        time_ns: u64,
        /// CLOCK_MONOTONIC when published [ns].
        wall_ns: u64,
        /// Output-shaft encoder counts (36000 per revolution by default), arm angle theta.
        counts: [i64; 3],
        /// Measured drive current [A].
        current_a: [f64; 3],
        /// 1 when the drives are enabled.
        drives_enabled: u32,
        /// `Fault` code, 0 when healthy.
        fault: u32,
        /// Increments at every plant reset (lockstep jobs).
        epoch: u32,
        /// `ClockMode` code.
        clock: u32,
        /// Realtime, cumulative since the HAL started: ticks held without a
        /// fresh command although the controller had the sample for a whole period.
        missed_commands: u64,
        /// Realtime, cumulative: ticks that started more than a quarter period late.
        late_ticks: u64,
        /// Realtime, cumulative: ticks of emulated time that never happened
        /// because the HAL itself was stalled (the world paused with it).
        slipped_ticks: u64,
        /// Realtime, cumulative: stalls that made emulated time slip.
        slips: u32,
        /// Realtime: ticks in a row, up to this one, held without a fresh command.
        miss_run: u32,
        /// The emulator's true platform position, from the arms' true angles
        /// [m]. Not a sensor: the controller only reports it (true contour
        /// error) and never acts on it.
        true_x_m: [f64; 3],
        /// The controller process whose answer to this sample the HAL
        /// applies (0 before it adopted one), and the shadow beside it (0 none).
        live_pid: u32,
        shadow_pid: u32,
    }
}

payload! {
    /// The current set-point for the three drives, answering one feedback tick.
    CurrentCommand = "cell::CurrentCommand" {
        /// The feedback tick this command answers.
        tick: u64,
        /// Cell time of that tick [ns].
        time_ns: u64,
        /// Quadrature current set-point per drive [A].
        iq_a: [f64; 3],
        /// `cmd_flags::*`.
        flags: u32,
        /// The feedback epoch this command answers.
        epoch: u32,
        /// The sending controller process: the HAL applies only the live
        /// one's (`HalFeedback::live_pid`).
        pid: u32,
        _pad: u32,
    }
}

payload! {
    /// One reference sample, task and joint space.
    ReferenceSample = "cell::ReferenceSample" {
        /// Index within the job, from 0.
        index: u64,
        /// Job time [ns].
        time_ns: u64,
        /// Platform position, base frame, z up [m].
        x_m: [f64; 3],
        /// Platform velocity [m/s].
        v_m_s: [f64; 3],
        /// Platform acceleration [m/s^2].
        a_m_s2: [f64; 3],
        /// Rotor-side joint angle q = N * theta [rad].
        q_rad: [f64; 3],
        /// Rotor-side joint velocity [rad/s].
        dq_rad_s: [f64; 3],
        /// Rotor-side joint acceleration [rad/s^2].
        ddq_rad_s2: [f64; 3],
        /// `ref_flags::*`.
        flags: u32,
        /// `Segment` code.
        segment: u32,
    }
}

payload! {
    /// A block of consecutive reference samples of one job.
    ReferenceBlock = "cell::ReferenceBlock" {
        /// Job index of the first sample.
        tick: u64,
        /// Job time of the first sample [ns].
        time_ns: u64,
        job_id: u64,
        /// Valid samples in `samples`.
        count: u32,
        _pad: u32,
        samples: [ReferenceSample; REF_BLOCK],
    }
}

payload! {
    /// What the controller saw and did in one tick.
    TelemetrySample = "cell::TelemetrySample" {
        tick: u64,
        time_ns: u64,
        /// 0 when no job has run yet.
        job_id: u64,
        /// Index of the reference sample used this tick.
        ref_index: u64,
        /// `Law` code of the law that produced `iq_a`.
        law: u32,
        /// `tm_flags::*`.
        flags: u32,
        /// `Segment` code of the reference.
        segment: u32,
        /// The HAL sample's epoch (plant resets so far): with `q_rad`, the
        /// clock (`tm_flags::LOCKSTEP`) and `flags`, what replay needs.
        epoch: u32,
        /// Measured rotor-side joint angle [rad].
        q_rad: [f64; 3],
        /// Reference rotor-side joint angle [rad].
        q_ref_rad: [f64; 3],
        /// Observed rotor-side joint velocity [rad/s].
        dq_hat_rad_s: [f64; 3],
        /// Reference rotor-side joint velocity [rad/s].
        dq_ref_rad_s: [f64; 3],
        /// Commanded current [A].
        iq_a: [f64; 3],
        /// IJC's current alone, computed every tick under both laws [A]:
        /// `iq_a - ijc_a` is the CC term actually applied (0 under IJC).
        ijc_a: [f64; 3],
        /// Measured drive current [A].
        iq_meas_a: [f64; 3],
        /// Disturbance observer estimate [A].
        idis_hat_a: [f64; 3],
        /// Contour-control term Jd^T J^T i_TNB, computed every tick, applied under CC [A].
        cc_term_a: [f64; 3],
        /// Bound of |cc_term_a| per joint from kT, kN, kB [A].
        cc_bound_a: [f64; 3],
        /// Measured platform position (forward kinematics) [m].
        x_m: [f64; 3],
        /// Reference platform position [m].
        x_ref_m: [f64; 3],
        /// Tracking error in the TNB frame [m].
        e_tnb_m: [f64; 3],
        /// Sliding surface s = de + C e [m/s].
        s_tnb_m_s: [f64; 3],
        /// Distance from x_m to the reference curve [m].
        contour_error_m: f64,
        /// The HAL's true platform position (`HalFeedback::true_x_m`) [m].
        true_x_m: [f64; 3],
        /// Distance from true_x_m to the reference curve: the contour error
        /// the encoders cannot see [m].
        true_contour_error_m: f64,
        /// Since the previous cycle started [ns].
        period_ns: u32,
        /// Feedback received to command sent [ns].
        compute_ns: u32,
        /// Feedback published to feedback received [ns].
        lateness_ns: u32,
        /// The HAL's `miss_run` in this tick's sample.
        hal_miss_run: u32,
        /// The HAL's cumulative counters in this tick's sample (see `HalFeedback`).
        hal_missed_commands: u64,
        hal_late_ticks: u64,
        hal_slipped_ticks: u64,
        /// Ticks the controller never ran (their samples were superseded
        /// before it looked), cumulative since it started. A gap in the ticks
        /// of the telemetry is these plus samples lost on the way.
        skipped_ticks: u64,
    }
}

payload! {
    /// Telemetry of consecutive ticks.
    TelemetryBlock = "cell::TelemetryBlock" {
        /// Tick of the first sample.
        tick: u64,
        /// Time of the first sample [ns].
        time_ns: u64,
        /// Valid samples in `samples`.
        count: u32,
        /// Samples the controller's ring dropped just before this block.
        lost: u32,
        samples: [TelemetrySample; TELEMETRY_BLOCK],
    }
}

/// A payload of up to `CAPACITY` consecutive samples after a header, in a
/// field `samples`.
///
/// # Safety
/// `SAMPLES_AT` is the offset of `samples`, an array of `CAPACITY` of
/// `Sample`, and every bit pattern of the header and trailing bytes is a
/// value (plain numbers): `ipc::loan_block` writes the payload from these.
pub unsafe trait Block: Copy {
    type Sample: Copy;
    const SAMPLES_AT: usize;
    const CAPACITY: usize;
}

// SAFETY: the offsets are the compiler's; both payloads are plain numbers.
unsafe impl Block for TelemetryBlock {
    type Sample = TelemetrySample;
    const SAMPLES_AT: usize = core::mem::offset_of!(TelemetryBlock, samples);
    const CAPACITY: usize = TELEMETRY_BLOCK;
}

// SAFETY: as above.
unsafe impl Block for ReferenceBlock {
    type Sample = ReferenceSample;
    const SAMPLES_AT: usize = core::mem::offset_of!(ReferenceBlock, samples);
    const CAPACITY: usize = REF_BLOCK;
}

const _: () = {
    let t = <TelemetryBlock as Block>::SAMPLES_AT + TELEMETRY_BLOCK * size_of::<TelemetrySample>();
    let r = <ReferenceBlock as Block>::SAMPLES_AT + REF_BLOCK * size_of::<ReferenceSample>();
    assert!(t <= size_of::<TelemetryBlock>() && r <= size_of::<ReferenceBlock>());
};

payload! {
    /// Loop timing over a window, like `halcmd show thread`.
    LoopStats = "cell::LoopStats" {
        cycles: u64,
        period_mean_ns: f64,
        period_max_ns: f64,
        compute_mean_ns: f64,
        compute_max_ns: f64,
        lateness_mean_ns: f64,
        lateness_max_ns: f64,
        overruns: u64,
        underruns: u64,
    }
}

payload! {
    /// The controller's health and counters.
    ControllerStatus = "cell::ControllerStatus" {
        tick: u64,
        time_ns: u64,
        wall_ns: u64,
        pid: u32,
        /// `Law` code of the active law.
        law: u32,
        /// `LoopState` code.
        state: u32,
        clock: u32,
        /// Sequence of the last `ControllerRequest` carried out.
        ack_seq: u64,
        /// 1 when the last request was accepted, 0 when refused.
        ack_ok: u32,
        /// Loop thread scheduling: 0 SCHED_OTHER (not asked, or lockstep),
        /// the priority under SCHED_FIFO, or minus the errno of a refusal.
        fifo: i32,
        /// Loop thread's CPU, -1 when not pinned to one (see `rt::Applied`).
        loop_cpu: i32,
        /// Loop thread's nice value (see `rt::Applied`).
        loop_nice: i32,
        /// Loop thread's EEVDF slice under SCHED_OTHER (see `rt::Applied`).
        slice_us: i32,
        /// The process's session group (see `group::code`).
        group_nice: i32,
        /// Tick at which the last switch took effect.
        switch_tick: u64,
        /// Job of the reference in use.
        job_id: u64,
        /// Reference samples consumed since start.
        ref_consumed: u64,
        /// Reference samples waiting in the ring.
        ref_buffered: u64,
        /// Reference samples refused (non-finite or out of range).
        ref_rejected: u64,
        /// The job whose reference was refused last (0 none), and why (`Refusal` code).
        refused_job_id: u64,
        refusal: u32,
        _pad_refusal: u32,
        /// The job given up last because its reference stopped coming (0 none).
        given_up_job_id: u64,
        /// 1 after the job's last sample was consumed.
        job_done: u32,
        /// Feedback epoch in use.
        epoch: u32,
        telemetry_lost: u64,
        /// Lockstep: ticks that waited for the supervisor's reference.
        lockstep_waits: u64,
        /// Heap allocations on the loop thread since its hot path started,
        /// outside iceoryx2 calls (counted with `cell_shared::alloc::Counting`).
        loop_allocations: u64,
        /// Heap allocations inside iceoryx2 calls on the loop thread: its
        /// connection set-ups; the `Arc` iceoryx2 0.10 allocates per loaned
        /// sample comes from the loop's pool while a block is free.
        transport_allocations: u64,
        /// Blocks the loop thread took from its pool (`alloc::reserve_pool`),
        /// about one per tick.
        pooled_allocations: u64,
        /// `ControllerRole` code: what the HAL's samples make of this process.
        role: u32,
        /// The live controller the newest sample named (0: none adopted yet).
        live_pid: u32,
        total: LoopStats,
        last_s: LoopStats,
    }
}

payload! {
    /// What a reader (a logger, a 3-D view, a bridge) has attached and lost,
    /// so that the operator sees every reader's losses in one place.
    ReaderStatus = "cell::ReaderStatus" {
        /// Readers keep no cell time: 0.
        tick: u64,
        time_ns: u64,
        /// CLOCK_MONOTONIC when published [ns].
        wall_ns: u64,
        pid: u32,
        /// The program (`Process::code`).
        program: u32,
        /// Channels attached, of those it wants.
        attached: u32,
        wanted: u32,
        /// Samples received on all channels.
        samples: u64,
        /// Samples lost on all channels, in each channel's unit
        /// (`cellctl report` names them).
        lost: u64,
        /// Telemetry ticks lost (part of `lost`).
        telemetry_lost: u64,
        /// What it writes or serves (a file, an address), UTF-8, NUL-padded.
        name: [u8; 64],
    }
}

impl ReaderStatus {
    /// `name` as sent, up to its first NUL.
    pub fn name_text(&self) -> String {
        let end = self
            .name
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(self.name.len());
        String::from_utf8_lossy(&self.name[..end]).into_owned()
    }

    /// Sets `name`, cut at a character boundary where it does not fit.
    pub fn set_name(&mut self, name: &str) {
        let mut end = name.len().min(self.name.len());
        while !name.is_char_boundary(end) {
            end -= 1;
        }
        self.name = [0; 64];
        self.name[..end].copy_from_slice(&name.as_bytes()[..end]);
    }
}

payload! {
    /// A controller's state at a tick boundary, before it answers sample
    /// `tick`: what a shadow takes up to compute from there on exactly as
    /// the live controller would (`cell_controller::snapshot`).
    ControllerSnapshot = "cell::ControllerSnapshot" {
        /// The sample the state is ready for.
        tick: u64,
        time_ns: u64,
        /// The live controller that took it, and the shadow it is for.
        from_pid: u32,
        for_pid: u32,
        /// `Law` code of the live law.
        law: u32,
        /// `snapshot_flags::*`.
        flags: u32,
        epoch: u32,
        dry_ticks: u32,
        job_id: u64,
        underruns: u64,
        abandoned: u64,
        given_up_job_id: u64,
        switch_tick: u64,
        reset_at_tick: u64,
        reset_at_epoch: u32,
        _pad_reset: u32,
        last_iq_a: [f64; 3],
        hold: ReferenceSample,
        answered_fb: HalFeedback,
        answered_cmd: CurrentCommand,
        tracker_segment: u64,
        true_tracker_segment: u64,
        /// The observers [rad, rad/s, A], the previous command and the last
        /// platform position [A, m], the kept TNB frame (columns).
        q_hat_rad: [f64; 3],
        dq_hat_rad_s: [f64; 3],
        dob_z_a: [f64; 3],
        idis_hat_a: [f64; 3],
        iq_prev_a: [f64; 3],
        x_last_m: [f64; 3],
        frame: [f64; 9],
        nonfinite_ticks: u64,
        kinematics_failures: u64,
        /// The reference ring: positions written and consumed since start,
        /// the job and next index it expects, where the job and its contour
        /// start, the jobs aborted, refusals.
        ring_written: u64,
        ring_consumed: u64,
        ring_job_id: u64,
        ring_next_index: u64,
        ring_job_lo: u64,
        ring_contour_lo: u64,
        ring_contour_hi: u64,
        ring_aborted: [u64; 4],
        ring_aborted_next: u64,
        ring_rejected: u64,
        ring_refused_job_id: u64,
        ring_refusal: u32,
        _pad_ring: u32,
    }
}

/// Bits of `ControllerSnapshot::flags`.
pub mod snapshot_flags {
    pub const HAS_EPOCH: u32 = 1;
    pub const IN_JOB: u32 = 2;
    pub const JOB_DONE: u32 = 4;
    pub const SWITCH_PENDING: u32 = 8;
    pub const HAS_RESET_AT: u32 = 16;
    pub const HAS_ANSWERED: u32 = 32;
    pub const LAW_STARTED: u32 = 64;
    pub const HAS_FRAME: u32 = 128;
    pub const HAS_CONTOUR_LO: u32 = 256;
}

payload! {
    /// The HAL's drive state, fault and counters.
    HalStatus = "cell::HalStatus" {
        tick: u64,
        time_ns: u64,
        wall_ns: u64,
        pid: u32,
        clock: u32,
        drives_enabled: u32,
        fault: u32,
        /// Sequence of the last `HalRequest` carried out.
        ack_seq: u64,
        /// Commands applied after their tick's deadline (realtime).
        late_commands: u64,
        /// Ticks held without a fresh command although the controller had
        /// the sample for a whole period (realtime).
        missed_commands: u64,
        /// Commands refused: a non-finite current, or (lockstep) an answer to
        /// a sample never published.
        rejected_commands: u64,
        /// Commands limited to the peak current.
        clamped_commands: u64,
        /// Ticks that started late by more than a quarter period (realtime).
        late_ticks: u64,
        /// Tick at which the current fault latched (0 when healthy).
        fault_tick: u64,
        /// Tick the newest command answered.
        last_command_tick: u64,
        epoch: u32,
        /// Stalls of the HAL that made emulated time slip (realtime).
        slips: u32,
        /// Ticks of emulated time skipped by those stalls.
        slipped_ticks: u64,
        /// Ticks held without a fresh command, all of them (ride-through),
        /// including those after a HAL stall that `missed_commands` excuses.
        held_ticks: u64,
        /// Longest run of ticks in a row held without a fresh command.
        longest_miss_run_ticks: u64,
        /// The watchdog: no fresh command for this long switches the drives off [ns].
        watchdog_timeout_ns: u64,
        /// Clock loop's CPU, -1 when not pinned to one (see `rt::Applied`).
        loop_cpu: i32,
        /// Clock loop's nice value (see `rt::Applied`).
        loop_nice: i32,
        /// Clock loop's scheduling, as `ControllerStatus.fifo`.
        fifo: i32,
        /// Clock loop's EEVDF slice under SCHED_OTHER (see `rt::Applied`).
        slice_us: i32,
        /// The process's session group (see `group::code`).
        group_nice: i32,
        _pad_sched: i32,
        /// Runs of held ticks by length (`miss_runs::BUCKETS`).
        miss_runs: [u64; miss_runs::COUNT],
        /// Realtime ticks by how late they started (`lateness::BOUNDS_US`).
        lateness_hist: [u64; lateness::COUNT],
        /// CLOCK_MONOTONIC of the tick at which the watchdog switched the
        /// drives off, 0 unless that is the current fault [ns].
        fault_wall_ns: u64,
        /// CLOCK_MONOTONIC of the tick that took in the newest fresh command [ns].
        last_command_wall_ns: u64,
        /// Drive current [A].
        current_a: [f64; 3],
        /// I^2 t integrator as a fraction of its limit.
        i2t_fraction: [f64; 3],
        /// Arm angle theta (output shaft) [rad].
        theta_rad: [f64; 3],
        /// The controller whose commands drive the robot, and its shadow (0 none).
        live_pid: u32,
        shadow_pid: u32,
        /// The shadow's first sample, its answers taken in, those compared
        /// with the applied ones, and the ticks latched without its answer
        /// in (realtime: its missed deadlines).
        shadow_since_tick: u64,
        shadow_ticks: u64,
        shadow_compared: u64,
        shadow_missed: u64,
        /// |shadow - applied| per joint over the compared answers: largest
        /// and sum (the mean is sum / compared) [A].
        shadow_diff_max_a: [f64; 3],
        shadow_diff_sum_a: [f64; 3],
        /// Commands of processes neither live nor shadow, never applied, and
        /// the last such process.
        foreign_commands: u64,
        foreign_pid: u32,
        /// `HandoverReason` of the last swap, and of the last shadow's end.
        handover_reason: u32,
        shadow_end: u32,
        /// The process the last shadow was.
        shadow_end_pid: u32,
        /// Swaps of live and shadow, those that were rollbacks, and the first
        /// sample of the last one.
        handovers: u64,
        rollbacks: u64,
        handover_tick: u64,
        /// The HAL's tick when it took the last swap's request in (or, for
        /// an automatic one, decided it).
        handover_asked_tick: u64,
        /// For a rollback on the contour bound: the tick whose contour error passed it.
        handover_trigger_tick: u64,
        /// Heap allocations on the clock loop thread inside its loops,
        /// iceoryx2's calls included (counted with `alloc::Counting`); the
        /// `Arc` iceoryx2 0.10 allocates per loaned sample comes from the
        /// loop's pool while a block is free.
        heap_allocations: u64,
        /// Blocks the clock loop took from its pool there, about one per tick.
        pooled_allocations: u64,
        total: LoopStats,
        last_s: LoopStats,
    }
}

payload! {
    /// Supervisor to HAL: drive enable and disable.
    HalRequest = "cell::HalRequest" {
        tick: u64,
        time_ns: u64,
        seq: u64,
        /// `HalRequestKind` code.
        kind: u32,
        /// `ClockMode` code for SET_CLOCK.
        clock: u32,
        /// The controller process for SHADOW and HANDOVER.
        pid: u32,
        /// `HandoverReason` code for HANDOVER.
        reason: u32,
    }
}

payload! {
    /// Supervisor to controller: switch law, abort, resync.
    ControllerRequest = "cell::ControllerRequest" {
        tick: u64,
        time_ns: u64,
        seq: u64,
        /// `ControllerRequestKind` code.
        kind: u32,
        /// `Law` code for SWITCH.
        law: u32,
    }
}

payload! {
    /// The supervisor's state machine, for loggers and dashboards.
    SupervisorState = "cell::SupervisorState" {
        tick: u64,
        time_ns: u64,
        wall_ns: u64,
        pid: u32,
        /// `rpc::CellState` as u32: 0 idle, 1 approach, 2 run, 3 done, 4 fault.
        state: u32,
        job_id: u64,
        /// Reference samples sent for the current job.
        sent: u64,
        /// Samples in the current job.
        total: u64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::Payload;

    #[test]
    fn lateness_buckets_cover_every_lateness_once() {
        assert_eq!(lateness::bucket(0), 0);
        assert_eq!(lateness::bucket(999), 0);
        assert_eq!(lateness::bucket(1_000), 1);
        assert_eq!(lateness::bucket(999_999), lateness::COUNT - 2);
        assert_eq!(lateness::bucket(u64::MAX / 2000), lateness::COUNT - 1);
        assert_eq!(lateness::label(0), "<1");
        assert_eq!(lateness::label(lateness::COUNT - 1), ">=1000");
    }
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn layouts_are_pinned() {
        // A layout change must be deliberate: it breaks every client in every language.
        assert_eq!(
            (size_of::<HalFeedback>(), align_of::<HalFeedback>()),
            (152, 8)
        );
        assert_eq!(
            (size_of::<CurrentCommand>(), align_of::<CurrentCommand>()),
            (56, 8)
        );
        assert_eq!(
            (size_of::<ReferenceSample>(), align_of::<ReferenceSample>()),
            (168, 8)
        );
        assert_eq!(size_of::<ReferenceBlock>(), 32 + REF_BLOCK * 168);
        assert_eq!(
            (size_of::<TelemetrySample>(), align_of::<TelemetrySample>()),
            (472, 8)
        );
        assert_eq!(size_of::<TelemetryBlock>(), 24 + TELEMETRY_BLOCK * 472);
        assert_eq!(size_of::<LoopStats>(), 72);
        assert_eq!(size_of::<ControllerStatus>(), 336);
        assert_eq!(size_of::<HalStatus>(), 616 + 8 * lateness::COUNT);
        assert_eq!(size_of::<ControllerSnapshot>(), 864);
        assert_eq!(size_of::<HalRequest>(), 40);
        assert_eq!(size_of::<ControllerRequest>(), 32);
        assert_eq!(size_of::<SupervisorState>(), 56);
        assert_eq!(size_of::<ReaderStatus>(), 128);
    }

    #[test]
    fn schema_matches_offsets() {
        let f = HalFeedback::fields();
        let counts = f.iter().find(|x| x.name == "counts").unwrap();
        assert_eq!(
            (counts.offset, counts.count, counts.ty),
            (offset_of!(HalFeedback, counts), 3, "i64")
        );
        let block = TelemetryBlock::fields();
        let last = block
            .iter()
            .find(|x| x.name == "samples[19].contour_error_m")
            .unwrap();
        assert_eq!(
            last.offset,
            offset_of!(TelemetryBlock, samples)
                + 19 * size_of::<TelemetrySample>()
                + offset_of!(TelemetrySample, contour_error_m)
        );
    }
}
