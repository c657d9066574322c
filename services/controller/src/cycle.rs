//! One control cycle: feedback in, command and telemetry out.
//!
//! `Cycle::new` allocates everything (the reference ring); `step` allocates
//! nothing, takes no lock and never blocks. The process shell decides *when* a
//! cycle runs (on each HAL sample) and moves samples to and from the channels.
//!
//! Reference policy: a job's samples are consumed one per tick. When the ring
//! runs dry inside a job the controller holds the last reference position with
//! zero velocity and counts an underrun. Between jobs it holds a hold
//! reference, re-synchronised to the measured position whenever the drives are
//! off, so that enabling them never makes the robot jump.

use crate::law::{ControlLaw, JointRef, LawParams, TaskRef};
use crate::reference::{Limits, RefRing, Rejected};
use cell_shared::channels::{
    cmd_flags, ref_flags, tm_flags, ClockMode, CurrentCommand, HalFeedback, ReferenceSample,
    Refusal, Segment, TelemetrySample,
};
use cell_shared::config::{CellConfig, Law};
use cell_shared::contour::ContourTracker;
use cell_shared::kinematics::{Delta, KinematicsError};
use nalgebra::Vector3;

mod snapshot;

/// Ticks without reference inside a job before the job is given up (0.1 s at 20 kHz).
const ABANDON_TICKS: u32 = 2_000;

pub struct Cycle {
    law: ControlLaw,
    refs: RefRing,
    tracker: ContourTracker,
    /// The same search for the HAL's true position.
    true_tracker: ContourTracker,
    active: Law,
    gear: f64,
    rad_per_count: f64,
    max_step_rad: f64,
    /// Rotor-side joint angles of the home pose a lockstep reset puts the plant in.
    home_q: Vector3<f64>,
    /// The reference used when no job sample is available.
    hold: ReferenceSample,
    epoch: Option<u32>,
    /// Inside a job (FIRST consumed, LAST not yet).
    in_job: bool,
    job_id: u64,
    job_done: bool,
    underruns: u64,
    /// Jobs given up because their stream stopped, and the last of them.
    abandoned: u64,
    given_up_job_id: u64,
    /// Consecutive ticks without a job sample inside a job.
    dry_ticks: u32,
    switch_tick: u64,
    /// A switch waits for its first cycle, whose tick is `switch_tick`.
    switch_pending: bool,
    last_iq: [f64; 3],
    /// Epoch and tick of the lockstep sample answered with a plant reset, until
    /// the next answer: the HAL may have sent the following sample (and copies
    /// of it) from the old pose before it reset.
    reset_at: Option<(u32, u64)>,
    /// What the last `answer` worked out, for `record`.
    worked: Worked,
    /// The sample answered last and its command, to answer a copy of it.
    answered: Option<(HalFeedback, CurrentCommand)>,
    /// `handover.contour_error_bound_m` and `tracking_error_bound_rad`, and
    /// which of them the last recorded tick of a job passed
    /// (`cmd_flags::OVER_BOUND` or `OVER_TRACKING`, in the next command).
    bound_m: f64,
    tracking_bound_rad: f64,
    past_bound: u32,
}

/// The reference stream as the controller's status reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stream {
    /// Samples consumed since start, and waiting in the ring.
    pub consumed: u64,
    pub buffered: u64,
    /// Blocks and samples refused, the job refused last and why (`Refusal` code).
    pub rejected: u64,
    pub refused_job_id: u64,
    pub refusal: u32,
    /// The job given up last because its reference stopped coming.
    pub given_up_job_id: u64,
    /// The last job's last sample was consumed.
    pub job_done: bool,
    /// Ticks inside a job without a reference sample.
    pub underruns: u64,
}

/// What `update` made of one HAL sample.
// Returned by value on the hot path: boxing the tick would allocate per tick.
#[allow(clippy::large_enum_variant)]
pub enum Update {
    /// A lockstep sample from before this controller's plant reset: the HAL
    /// sends the same tick again from the new pose. Nothing was sent.
    Superseded,
    /// The sample answered last, sent again (lockstep start-up): its command
    /// went out again; nothing was computed and no reference consumed.
    Repeat,
    /// A new sample: its command went out, and this is the tick's record.
    Tick(Tick),
}

/// A new sample's cycle, for the loop to account and publish.
pub struct Tick {
    pub command: CurrentCommand,
    pub telemetry: TelemetrySample,
    /// Inside a job without a reference sample.
    pub underrun: bool,
    /// Ticks of the same epoch between the sample answered before and this
    /// one, which the loop never acted on.
    pub skipped: u64,
}

/// What one cycle produced.
pub struct Output {
    pub command: CurrentCommand,
    pub telemetry: TelemetrySample,
    pub underrun: bool,
}

/// The reference a tick follows and what taking it said.
struct Taken {
    r: ReferenceSample,
    /// Telemetry flags (`tm_flags`).
    flags: u32,
    /// Command flags (`cmd_flags`).
    cmd_flags: u32,
    underrun: bool,
}

/// What `answer` computed that the tick's telemetry still needs.
#[derive(Clone, Copy, Default)]
struct Worked {
    fb: HalFeedback,
    q: Vector3<f64>,
    r: ReferenceSample,
    /// The command went to the drives (they are on, no plant reset).
    powered: bool,
    iq: [f64; 3],
    flags: u32,
    underrun: bool,
}

impl Cycle {
    /// Fails only when the configured home pose is out of reach.
    pub fn new(cfg: &CellConfig, law: Law) -> Result<Self, KinematicsError> {
        let delta = Delta::new(&cfg.geometry);
        let n = cfg.motor.gear_ratio;
        let home_q = delta.inverse(&Vector3::from(cfg.geometry.home_m))? * n;
        Ok(Cycle {
            law: ControlLaw::new(LawParams::from_config(cfg), delta),
            refs: RefRing::new(Limits {
                q_min_rad: cfg.geometry.theta_min_rad * n,
                q_max_rad: cfg.geometry.theta_max_rad * n,
                max_speed_rad_s: cfg.controller.max_reference_speed_rad_s,
                max_accel_rad_s2: cfg.controller.max_reference_accel_rad_s2,
            }),
            tracker: ContourTracker::default(),
            true_tracker: ContourTracker::default(),
            active: law,
            gear: n,
            rad_per_count: std::f64::consts::TAU / cfg.encoder.counts_per_rev as f64,
            max_step_rad: cfg.controller.max_reference_step_rad,
            home_q,
            hold: ReferenceSample::default(),
            epoch: None,
            in_job: false,
            job_id: 0,
            job_done: false,
            underruns: 0,
            abandoned: 0,
            given_up_job_id: 0,
            dry_ticks: 0,
            switch_tick: 0,
            switch_pending: false,
            last_iq: [0.0; 3],
            reset_at: None,
            worked: Worked::default(),
            answered: None,
            bound_m: cfg.handover.contour_error_bound_m,
            tracking_bound_rad: cfg.handover.tracking_error_bound_rad,
            past_bound: 0,
        })
    }

    pub fn law(&self) -> Law {
        self.active
    }

    /// The reference stream's counters.
    pub fn stream(&self) -> Stream {
        Stream {
            consumed: self.refs.consumed(),
            buffered: self.refs.buffered(),
            rejected: self.refs.rejected,
            refused_job_id: self.refs.refused.0,
            refusal: self.refs.refused.1.code(),
            given_up_job_id: self.given_up_job_id,
            job_done: self.job_done,
            underruns: self.underruns,
        }
    }

    /// The ring has room for one more reference block.
    #[inline]
    pub fn has_room_for_block(&self) -> bool {
        self.refs.has_room(cell_shared::channels::REF_BLOCK)
    }

    /// Takes a streamed reference block into the ring (see `RefRing::push`).
    #[inline]
    pub fn take_block(
        &mut self,
        b: &cell_shared::channels::ReferenceBlock,
    ) -> Result<(), Rejected> {
        self.refs.push(b)
    }

    /// The tick at which the last switch took effect.
    pub fn switch_tick(&self) -> u64 {
        self.switch_tick
    }

    pub fn job_id(&self) -> u64 {
        self.job_id
    }

    /// The HAL epoch the observers were started in.
    pub fn epoch(&self) -> Option<u32> {
        self.epoch
    }

    /// Inside a job, short of what the next tick reads: its sample and the
    /// path ahead that the contour error looks at. (A job's first tick needs
    /// no wait: blocks come whole, and its first block holds more of the
    /// path than the tracker looks ahead from the start.)
    pub fn starved(&self) -> bool {
        self.in_job && !self.refs.has_horizon()
    }

    /// The command the motors got during the period that starts now, where
    /// another controller's answer drove it (see `ControlLaw::set_applied_command`).
    pub fn set_applied(&mut self, iq_a: [f64; 3]) {
        self.law.set_applied_command(&iq_a.into());
    }

    /// Switches the law at this cycle boundary; the observers carry on untouched.
    pub fn switch(&mut self, law: Law) {
        self.active = law;
        self.switch_pending = true;
    }

    /// Drops the streamed reference and holds the last reference position.
    pub fn abort(&mut self) {
        self.refs.abort(self.job_id);
        self.hold_still();
    }

    /// Holds the last reference position, at rest, outside any job.
    fn hold_still(&mut self) {
        self.hold.v_m_s = [0.0; 3];
        self.hold.a_m_s2 = [0.0; 3];
        self.hold.dq_rad_s = [0.0; 3];
        self.hold.ddq_rad_s2 = [0.0; 3];
        self.in_job = false;
    }

    /// The stream stopped inside a job (the supervisor died): hold the last
    /// reference for good instead of counting an underrun every tick.
    pub fn abandon(&mut self) {
        if self.in_job {
            self.abort();
            self.abandoned += 1;
            self.given_up_job_id = self.job_id;
        }
    }

    /// A lockstep sample the HAL sent before it carried out this controller's
    /// plant reset: it shows the old pose, and the HAL sends the same tick
    /// again from the new one. Skip it (no answer, no reference used).
    fn superseded(&self, fb: &HalFeedback) -> bool {
        fb.clock == ClockMode::Lockstep.code()
            && self
                .reset_at
                .is_some_and(|(epoch, tick)| fb.epoch == epoch && fb.tick == tick + 1)
    }

    /// Forgets the hold reference: the next cycle holds where the robot is.
    pub fn resync(&mut self) {
        self.epoch = None;
    }

    fn measured_q(&self, fb: &HalFeedback) -> Vector3<f64> {
        Vector3::from_fn(|i, _| fb.counts[i] as f64 * self.rad_per_count * self.gear)
    }

    /// Holds the measured pose from now on: observers restart, hold = here.
    fn hold_here(&mut self, q: &Vector3<f64>) {
        self.law.reset(q);
        let x = self
            .law
            .platform_m(q)
            .map(|p| p.into())
            .unwrap_or(self.hold.x_m);
        self.hold = ReferenceSample {
            x_m: x,
            q_rad: [q.x, q.y, q.z],
            segment: Segment::Hold.code(),
            ..Default::default()
        };
        self.last_iq = [0.0; 3];
    }

    /// The sample answered last: its tick and emulated time.
    pub fn last_answered(&self) -> Option<(u64, u64)> {
        self.answered.map(|(fb, _)| (fb.tick, fb.time_ns))
    }

    // --- hot path start: called once per tick ---
    /// One HAL sample in, as the loop gets it. The command goes out through
    /// `send` as soon as it is known, before the tick's telemetry is worked
    /// out: the HAL waits for the command, nobody for the telemetry.
    #[inline]
    pub fn update(&mut self, fb: &HalFeedback, send: impl FnOnce(&CurrentCommand)) -> Update {
        if self.superseded(fb) {
            return Update::Superseded;
        }
        let epoch = self.epoch;
        let skipped = match self.answered {
            Some((last, c)) if last.tick == fb.tick && epoch == Some(fb.epoch) => {
                send(&c);
                return Update::Repeat;
            }
            Some((last, _)) if fb.tick > last.tick + 1 && fb.epoch == epoch.unwrap_or(0) => {
                fb.tick - last.tick - 1
            }
            _ => 0,
        };
        if skipped > 0 {
            self.skip_reference(skipped);
        }
        let command = self.answer(fb);
        send(&command);
        self.answered = Some((*fb, command));
        let (telemetry, underrun) = self.record();
        Update::Tick(Tick {
            command,
            telemetry,
            underrun,
            skipped,
        })
    }

    /// A state taken up for an earlier sample than `fb` (realtime: the
    /// samples between were lost while it came): the position observer
    /// starts from `fb`'s measurement instead of a pose the robot has left.
    pub fn align_to(&mut self, fb: &HalFeedback) {
        let q = self.measured_q(fb);
        self.law.align_position(&q);
    }

    /// The index in its job of the next reference sample, `None` with the
    /// ring empty.
    pub fn next_reference_index(&self) -> Option<u64> {
        self.refs.peek().map(|s| s.index)
    }

    /// Realtime ticks this loop never ran still pass on the reference's
    /// time line: inside a job, the samples they would have used are
    /// dropped, so the reference stays locked to the HAL's ticks (and a
    /// shadow that starts late on the live one's). A job's first or last
    /// sample is never skipped.
    #[inline]
    pub fn skip_reference(&mut self, ticks: u64) {
        if !self.in_job {
            return;
        }
        for _ in 0..ticks {
            match self.refs.peek() {
                Some(s) if s.flags & (ref_flags::FIRST | ref_flags::LAST) == 0 => {
                    self.refs.pop();
                }
                _ => break,
            }
        }
    }

    /// One cycle for the HAL sample `fb`: `answer`, then `record`.
    pub fn step(&mut self, fb: &HalFeedback) -> Output {
        let command = self.answer(fb);
        let (telemetry, underrun) = self.record();
        Output {
            command,
            telemetry,
            underrun,
        }
    }

    /// The command for the HAL sample `fb`. What only the telemetry needs (the
    /// contour error, and under IJC the kinematics and CC terms) is left to
    /// `record`, so that a loop can send the command first: the HAL waits for it.
    pub fn answer(&mut self, fb: &HalFeedback) -> CurrentCommand {
        if self.switch_pending {
            self.switch_pending = false;
            self.switch_tick = fb.tick;
        }
        // Only the sample right after the reset's one can be from the old pose.
        self.reset_at = None;
        let q = self.measured_q(fb);
        let drives_on = fb.drives_enabled != 0;
        let mut flags = 0;
        if self.epoch != Some(fb.epoch) || !drives_on {
            self.hold_here(&q);
            self.epoch = Some(fb.epoch);
            flags |= tm_flags::RESYNCED;
        }

        let Taken {
            r,
            flags: taken_flags,
            cmd_flags: cmd_flags_out,
            underrun,
        } = self.take_reference(fb, &q);
        flags |= taken_flags;

        let joint = JointRef {
            q_rad: r.q_rad.into(),
            dq_rad_s: r.dq_rad_s.into(),
            ddq_rad_s2: r.ddq_rad_s2.into(),
        };
        let task = TaskRef {
            x_m: r.x_m.into(),
            v_m_s: r.v_m_s.into(),
            a_m_s2: r.a_m_s2.into(),
        };
        let law_iq = self.law.command(&q, &joint, &task, self.active);
        // On the reset tick the plant is about to jump to the home pose: no current.
        let powered = drives_on && cmd_flags_out & cmd_flags::RESET_PLANT == 0;
        let iq = if powered { law_iq.into() } else { [0.0; 3] };
        self.last_iq = iq;
        self.worked = Worked {
            fb: *fb,
            q,
            r,
            powered,
            iq,
            flags,
            underrun,
        };
        CurrentCommand {
            tick: fb.tick,
            time_ns: fb.time_ns,
            iq_a: iq,
            flags: cmd_flags_out,
            epoch: fb.epoch,
            // The loop puts its process's in as it sends.
            pid: 0,
            _pad: 0,
        }
    }

    /// The reference sample this tick follows: the ring's next one, or the
    /// hold when it is dry (an underrun in a job) or refused.
    #[inline]
    fn take_reference(&mut self, fb: &HalFeedback, q: &Vector3<f64>) -> Taken {
        let mut taken = Taken {
            r: self.hold,
            flags: 0,
            cmd_flags: self.past_bound,
            underrun: false,
        };
        match self.refs.pop() {
            Some(s) if self.reference_ok(&s, q, fb.clock) => {
                self.dry_ticks = 0;
                taken.cmd_flags |= self.follow(&s, fb);
                taken.flags |= tm_flags::JOB;
                taken.r = s;
            }
            Some(_) => {
                // A reference the robot cannot follow from here: drop the job,
                // hold, and leave nothing behind that could refuse the next.
                self.refs.refuse(Refusal::TooFar);
                self.hold_still();
                taken.r = self.hold;
            }
            None if self.in_job => {
                taken.underrun = true;
                self.underruns += 1;
                taken.flags |= tm_flags::UNDERRUN;
                self.dry_ticks += 1;
                if self.dry_ticks >= ABANDON_TICKS {
                    self.abandon();
                }
                taken.r = self.hold;
            }
            None => taken.cmd_flags |= cmd_flags::IDLE,
        }
        taken
    }

    /// Follows the job's sample `s`: a job starts or ends on its flags, and
    /// the hold becomes `s` at rest. Returns the command flags it asks for.
    #[inline]
    fn follow(&mut self, s: &ReferenceSample, fb: &HalFeedback) -> u32 {
        let mut out = 0;
        if s.flags & ref_flags::FIRST != 0 {
            self.in_job = true;
            self.job_done = false;
            self.job_id = self.refs_job_id();
            self.tracker.reset(0);
            self.true_tracker.reset(0);
        }
        // Realtime resets nothing: the world does not jump.
        if s.flags & ref_flags::RESET != 0 && fb.clock == ClockMode::Lockstep.code() {
            out |= cmd_flags::RESET_PLANT;
            self.reset_at = Some((fb.epoch, fb.tick));
        }
        if s.flags & ref_flags::LAST != 0 {
            self.in_job = false;
            self.job_done = true;
        }
        self.hold = ReferenceSample {
            v_m_s: [0.0; 3],
            a_m_s2: [0.0; 3],
            dq_rad_s: [0.0; 3],
            ddq_rad_s2: [0.0; 3],
            ..*s
        };
        if s.flags & ref_flags::LAST != 0 {
            self.hold.segment = Segment::Hold.code();
            self.hold.flags = 0;
        }
        out
    }

    /// The telemetry of the last `answer`'s tick, and whether it ran dry of
    /// reference. Call it once per `answer`, before anything changes the
    /// reference ring.
    pub fn record(&mut self) -> (TelemetrySample, bool) {
        let Worked {
            fb,
            q,
            r,
            powered,
            iq,
            mut flags,
            underrun,
        } = self.worked;
        let out = self.law.complete();
        let ijc = if powered { out.ijc_a.into() } else { [0.0; 3] };
        let on_contour = r.flags & ref_flags::CONTOUR != 0;
        if on_contour {
            flags |= tm_flags::CONTOUR;
        }
        if out.frame_held {
            flags |= tm_flags::FRAME_HELD;
        }
        if fb.drives_enabled == 0 {
            flags |= tm_flags::DRIVES_OFF;
        }
        if fb.clock == ClockMode::Lockstep.code() {
            flags |= tm_flags::LOCKSTEP;
        }
        let x = [out.x_m.x, out.x_m.y, out.x_m.z];
        let (contour, true_contour) = if flags & tm_flags::JOB != 0 || underrun {
            let (lo, hi) = self.refs.curve(on_contour);
            let refs = &self.refs;
            let point = |i: usize| refs.point(i as u64);
            (
                self.tracker.distance(&x, lo as usize, hi as usize, point),
                self.true_tracker
                    .distance(&fb.true_x_m, lo as usize, hi as usize, point),
            )
        } else {
            (None, None)
        };
        let contour_error_m = contour.unwrap_or_else(|| dist(&x, &r.x_m));
        self.past_bound = self.bound_passed(flags, contour_error_m, &q, &r.q_rad);
        let true_contour_error_m = true_contour.unwrap_or_else(|| dist(&fb.true_x_m, &r.x_m));

        let telemetry = TelemetrySample {
            tick: fb.tick,
            time_ns: fb.time_ns,
            job_id: self.job_id,
            ref_index: r.index,
            law: self.law().code(),
            flags,
            segment: r.segment,
            epoch: fb.epoch,
            q_rad: q.into(),
            q_ref_rad: r.q_rad,
            dq_hat_rad_s: out.dq_hat_rad_s.into(),
            dq_ref_rad_s: r.dq_rad_s,
            iq_a: iq,
            ijc_a: ijc,
            iq_meas_a: fb.current_a,
            idis_hat_a: out.idis_hat_a.into(),
            cc_term_a: out.cc_term_a.into(),
            cc_bound_a: out.cc_bound_a.into(),
            x_m: x,
            x_ref_m: r.x_m,
            e_tnb_m: out.e_tnb_m.into(),
            s_tnb_m_s: out.s_tnb_m_s.into(),
            contour_error_m,
            true_x_m: fb.true_x_m,
            true_contour_error_m,
            period_ns: 0,
            compute_ns: 0,
            lateness_ns: 0,
            hal_miss_run: 0,
            hal_missed_commands: 0,
            hal_late_ticks: 0,
            hal_slipped_ticks: 0,
            skipped_ticks: 0,
        };
        (telemetry, underrun)
    }
    // --- hot path end ---

    fn refs_job_id(&self) -> u64 {
        self.refs.job_id()
    }

    /// A job sample is followed only if it is within reach of where the
    /// robot is (a rogue or stale reference must not yank the arms). No flag
    /// exempts a sample: a lockstep RESET sample is measured against the home
    /// pose the reset puts the plant in, and in realtime, where nothing is
    /// reset, against the robot.
    /// Which hand-over bound a job's tick passed: its contour error, else a
    /// joint's lag behind its reference. NaN passes too: no number is no
    /// bound kept.
    fn bound_passed(
        &self,
        flags: u32,
        contour_error_m: f64,
        q: &Vector3<f64>,
        q_ref: &[f64; 3],
    ) -> u32 {
        if flags & tm_flags::JOB == 0 {
            return 0;
        }
        if !contour_error_m.is_finite() || contour_error_m > self.bound_m {
            return cmd_flags::OVER_BOUND;
        }
        let within = |i: usize| (q[i] - q_ref[i]).abs() <= self.tracking_bound_rad;
        if (0..3).all(within) {
            0
        } else {
            cmd_flags::OVER_TRACKING
        }
    }

    fn reference_ok(&self, s: &ReferenceSample, q: &Vector3<f64>, clock: u32) -> bool {
        let from = if s.flags & ref_flags::RESET != 0 && clock == ClockMode::Lockstep.code() {
            self.home_q
        } else {
            *q
        };
        (0..3).all(|i| (s.q_rad[i] - from[i]).abs() <= self.max_step_rad)
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn cycle() -> Cycle {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/cell.toml");
        let cfg = CellConfig::load(Path::new(path)).unwrap();
        Cycle::new(&cfg, Law::Ijc).unwrap()
    }

    fn sample(tick: u64, clock: ClockMode) -> HalFeedback {
        HalFeedback {
            tick,
            time_ns: tick * 50_000,
            counts: [1000, -2000, 3000],
            drives_enabled: 1,
            epoch: 1,
            clock: clock.code(),
            ..Default::default()
        }
    }

    /// Calls `update` and returns what it did, with every command it sent.
    fn update(c: &mut Cycle, fb: &HalFeedback) -> (Update, Vec<CurrentCommand>) {
        let mut sent = Vec::new();
        let u = c.update(fb, |cmd| sent.push(*cmd));
        (u, sent)
    }

    #[test]
    fn a_new_sample_sends_its_command_once_and_counts_the_ticks_between() {
        let mut c = cycle();
        let (u, sent) = update(&mut c, &sample(10, ClockMode::Realtime));
        let Update::Tick(t) = u else {
            panic!("a first sample is a tick")
        };
        assert_eq!((sent.len(), sent[0].tick, t.skipped), (1, 10, 0));
        assert_eq!(t.command, sent[0]);
        assert_eq!(t.telemetry.tick, 10);
        let (u, _) = update(&mut c, &sample(14, ClockMode::Realtime));
        assert!(matches!(u, Update::Tick(Tick { skipped: 3, .. })));
        assert_eq!(c.last_answered(), Some((14, 14 * 50_000)));
    }

    #[test]
    fn a_copy_of_the_last_sample_is_answered_again_without_a_cycle() {
        let mut c = cycle();
        let fb = sample(5, ClockMode::Lockstep);
        let (_, first) = update(&mut c, &fb);
        let consumed = c.stream().consumed;
        let (u, again) = update(&mut c, &fb);
        assert!(matches!(u, Update::Repeat));
        assert_eq!(again, first);
        assert_eq!(c.stream().consumed, consumed);
    }

    #[test]
    fn a_sample_from_before_a_lockstep_reset_is_skipped_unanswered() {
        let mut c = cycle();
        c.reset_at = Some((1, 7));
        let (u, sent) = update(&mut c, &sample(8, ClockMode::Lockstep));
        assert!(matches!(u, Update::Superseded));
        assert!(sent.is_empty());
    }

    /// Inside a job, the contour error is checked first; a joint lagging its
    /// reference past the tracking bound is flagged even on the path.
    #[test]
    fn a_job_tick_past_a_bound_is_flagged_for_the_next_command() {
        let c = cycle();
        let q = Vector3::new(1.0, 2.0, 3.0);
        let on = [1.0, 2.0, 3.0];
        let lagging = [1.0, 2.0 + 1.5 * c.tracking_bound_rad, 3.0];
        let job = tm_flags::JOB;
        assert_eq!(c.bound_passed(job, 0.0, &q, &on), 0);
        assert_eq!(
            c.bound_passed(job, 2.0 * c.bound_m, &q, &on),
            cmd_flags::OVER_BOUND
        );
        assert_eq!(
            c.bound_passed(job, f64::NAN, &q, &on),
            cmd_flags::OVER_BOUND
        );
        assert_eq!(
            c.bound_passed(job, 0.0, &q, &lagging),
            cmd_flags::OVER_TRACKING
        );
        let lost = [f64::NAN, 2.0, 3.0];
        assert_eq!(
            c.bound_passed(job, 0.0, &q, &lost),
            cmd_flags::OVER_TRACKING
        );
        assert_eq!(
            c.bound_passed(0, 2.0 * c.bound_m, &q, &lagging),
            0,
            "no job, no bound"
        );
    }
}
