//! A cycle's state at a tick boundary, to and from `ControllerSnapshot`.
//! The live controller takes it just before it answers a sample; a shadow
//! takes it up, with the reference ring rebuilt from the stream's history
//! (`channels::REFERENCE_HISTORY`), and answers that sample and every later
//! one exactly as the live controller does, given the same gains.

use super::Cycle;
use crate::law::LawState;
use crate::reference::{RefRing, RingState};
use cell_shared::channels::{
    snapshot_flags as sf, ControllerSnapshot, Law, ReferenceBlock, ReferenceSample, Refusal,
};

impl Cycle {
    /// The state before sample `tick` is answered, for the shadow `for_pid`.
    pub fn snapshot(
        &self,
        tick: u64,
        time_ns: u64,
        from_pid: u32,
        for_pid: u32,
    ) -> ControllerSnapshot {
        let law = self.law.state();
        let ring = self.refs.state();
        let mut flags = 0;
        let mut set = |on: bool, bit: u32| {
            if on {
                flags |= bit;
            }
        };
        set(self.epoch.is_some(), sf::HAS_EPOCH);
        set(self.in_job, sf::IN_JOB);
        set(self.job_done, sf::JOB_DONE);
        set(self.switch_pending, sf::SWITCH_PENDING);
        set(self.reset_at.is_some(), sf::HAS_RESET_AT);
        set(self.answered.is_some(), sf::HAS_ANSWERED);
        set(law.started, sf::LAW_STARTED);
        set(law.frame.is_some(), sf::HAS_FRAME);
        set(ring.contour_lo.is_some(), sf::HAS_CONTOUR_LO);
        let (reset_at_epoch, reset_at_tick) = self.reset_at.unwrap_or((0, 0));
        let (answered_fb, answered_cmd) = self.answered.unwrap_or_default();
        ControllerSnapshot {
            tick,
            time_ns,
            from_pid,
            for_pid,
            law: self.active.code(),
            flags,
            epoch: self.epoch.unwrap_or(0),
            dry_ticks: self.dry_ticks,
            job_id: self.job_id,
            underruns: self.underruns,
            abandoned: self.abandoned,
            given_up_job_id: self.given_up_job_id,
            switch_tick: self.switch_tick,
            reset_at_tick,
            reset_at_epoch,
            _pad_reset: 0,
            last_iq_a: self.last_iq,
            hold: self.hold,
            answered_fb,
            answered_cmd,
            tracker_segment: self.tracker.segment() as u64,
            true_tracker_segment: self.true_tracker.segment() as u64,
            q_hat_rad: law.q_hat_rad,
            dq_hat_rad_s: law.dq_hat_rad_s,
            dob_z_a: law.dob_z_a,
            idis_hat_a: law.idis_hat_a,
            iq_prev_a: law.iq_prev_a,
            x_last_m: law.x_last_m,
            frame: law.frame.unwrap_or([0.0; 9]),
            nonfinite_ticks: law.nonfinite_ticks,
            kinematics_failures: law.kinematics_failures,
            ring_written: ring.written,
            ring_consumed: ring.consumed,
            ring_job_id: ring.job_id,
            ring_next_index: ring.next_index,
            ring_job_lo: ring.job_lo,
            ring_contour_lo: ring.contour_lo.unwrap_or(0),
            ring_contour_hi: ring.contour_hi,
            ring_aborted: ring.aborted,
            ring_aborted_next: ring.aborted_next as u64,
            ring_rejected: ring.rejected,
            ring_refused_job_id: ring.refused.0,
            ring_refusal: ring.refused.1.code(),
            _pad_ring: 0,
        }
    }

    /// Takes up the live controller's state `s`. `history` holds the
    /// reference blocks received so far, oldest first; the ring is rebuilt
    /// from those the live ring holds, and the index of the first block it
    /// has not taken yet is returned (the caller pushes it and the rest).
    /// `own_law`: keep this cycle's law, not the live one's.
    pub fn restore(
        &mut self,
        s: &ControllerSnapshot,
        history: &[ReferenceBlock],
        own_law: bool,
    ) -> Result<usize, String> {
        let has = |bit: u32| s.flags & bit != 0;
        let ring = RingState {
            written: s.ring_written,
            consumed: s.ring_consumed,
            job_id: s.ring_job_id,
            next_index: s.ring_next_index,
            job_lo: s.ring_job_lo,
            contour_lo: has(sf::HAS_CONTOUR_LO).then_some(s.ring_contour_lo),
            contour_hi: s.ring_contour_hi,
            aborted: s.ring_aborted,
            aborted_next: s.ring_aborted_next as usize,
            rejected: s.ring_rejected,
            refused: (
                s.ring_refused_job_id,
                Refusal::try_from(s.ring_refusal).unwrap_or(Refusal::None),
            ),
        };
        let (samples, next) = ring_samples(&ring, history)?;
        self.refs.restore(&ring, &samples)?;
        self.law.set_state(&LawState {
            q_hat_rad: s.q_hat_rad,
            dq_hat_rad_s: s.dq_hat_rad_s,
            dob_z_a: s.dob_z_a,
            idis_hat_a: s.idis_hat_a,
            iq_prev_a: s.iq_prev_a,
            x_last_m: s.x_last_m,
            frame: has(sf::HAS_FRAME).then_some(s.frame),
            started: has(sf::LAW_STARTED),
            nonfinite_ticks: s.nonfinite_ticks,
            kinematics_failures: s.kinematics_failures,
        });
        if !own_law {
            self.active = Law::try_from(s.law).map_err(|c| format!("law code {c}"))?;
        }
        self.tracker.reset(s.tracker_segment as usize);
        self.true_tracker.reset(s.true_tracker_segment as usize);
        self.hold = s.hold;
        self.epoch = has(sf::HAS_EPOCH).then_some(s.epoch);
        self.in_job = has(sf::IN_JOB);
        self.job_id = s.job_id;
        self.job_done = has(sf::JOB_DONE);
        self.underruns = s.underruns;
        self.abandoned = s.abandoned;
        self.given_up_job_id = s.given_up_job_id;
        self.dry_ticks = s.dry_ticks;
        self.switch_tick = s.switch_tick;
        self.switch_pending = has(sf::SWITCH_PENDING);
        self.last_iq = s.last_iq_a;
        self.reset_at = has(sf::HAS_RESET_AT).then_some((s.reset_at_epoch, s.reset_at_tick));
        self.answered = has(sf::HAS_ANSWERED).then_some((s.answered_fb, s.answered_cmd));
        Ok(next)
    }
}

/// The samples a ring in `state` holds from `RefRing::first_needed` on,
/// found in `history` (oldest first), and the index of the first block
/// after the ring's last one.
fn ring_samples(
    state: &RingState,
    history: &[ReferenceBlock],
) -> Result<(Vec<ReferenceSample>, usize), String> {
    let lo = RefRing::first_needed(state);
    let needed = state.written - lo.min(state.written);
    if needed == 0 {
        // Nothing left to read: every later block is new to the ring.
        let next = history
            .iter()
            .rposition(|b| ends_at(b, state.job_id, state.next_index))
            .map_or(0, |i| i + 1);
        return Ok((Vec::new(), next));
    }
    let last = history
        .iter()
        .rposition(|b| ends_at(b, state.job_id, state.next_index))
        .ok_or_else(|| {
            format!(
                "the stream's history has no block of job {} ending at sample {}",
                state.job_id, state.next_index
            )
        })?;
    // Back from the ring's last block until the needed samples are in.
    let mut blocks = Vec::new();
    let mut have = 0u64;
    let mut i = last;
    loop {
        let b = &history[i];
        blocks.push(b);
        have += u64::from(b.count);
        if have >= needed {
            break;
        }
        let continues = b.samples[0].index != 0;
        let Some(prev) = i.checked_sub(1).map(|p| &history[p]) else {
            return Err(format!(
                "the stream's history holds {have} of the {needed} reference samples the live ring still reads"
            ));
        };
        if continues && (prev.job_id != b.job_id || prev.tick + u64::from(prev.count) != b.tick) {
            return Err(format!(
                "the stream's history breaks before block {} of job {}: a block the live ring refused lies in its window",
                b.tick, b.job_id
            ));
        }
        i -= 1;
    }
    let mut samples = Vec::with_capacity(have as usize);
    for b in blocks.iter().rev() {
        samples.extend_from_slice(&b.samples[..b.count as usize]);
    }
    Ok((samples, last + 1))
}

fn ends_at(b: &ReferenceBlock, job_id: u64, next_index: u64) -> bool {
    b.job_id == job_id && b.count > 0 && b.tick + u64::from(b.count) == next_index
}
