//! The controller's reference ring: what the supervisor streamed ahead, held in
//! memory allocated once at start.
//!
//! Indices are absolute (samples written since start), so the ring can keep
//! `REF_LOOKBACK` consumed samples for the contour error and the supervisor can
//! count credits with `ref_consumed`. A block that does not continue the current
//! job, carries non-finite numbers, leaves the joint range or asks for more
//! speed or acceleration than the limits is refused whole and counted; the loop
//! never acts on it. A refusal changes nothing but the counters: a rogue block
//! with any job id cannot keep a later job out.

use cell_shared::channels::{
    ref_flags, ReferenceBlock, ReferenceSample, Refusal, REF_LOOKBACK, REF_RING,
};

/// Why a block was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    /// Not enough room: keep it in the channel and try later.
    Full,
    /// count is zero or larger than a block.
    BadCount,
    /// A sample is non-finite or outside the joint range.
    Invalid,
    /// The block does not continue the current job, or belongs to an aborted one.
    OutOfSequence,
}

impl Rejected {
    /// The refusal it reports (`Full` is none: the block waits).
    pub fn refusal(self) -> Refusal {
        match self {
            Rejected::Full => Refusal::None,
            Rejected::BadCount => Refusal::BadCount,
            Rejected::Invalid => Refusal::Invalid,
            Rejected::OutOfSequence => Refusal::OutOfSequence,
        }
    }
}

/// Samples of the path beyond the one being followed that the contour error
/// looks at: more than the tracker's look-ahead, and a fixed number, so that
/// the error does not depend on how far ahead the stream happens to be (in
/// lockstep the loop waits for them, which keeps the error deterministic).
pub const CURVE_AHEAD: u64 = 64;

/// How many aborted jobs are remembered, so that their late blocks are dropped.
const ABORTED_KEPT: usize = 4;

/// A ring's bookkeeping without its samples (`RefRing::state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RingState {
    pub written: u64,
    pub consumed: u64,
    pub job_id: u64,
    pub next_index: u64,
    pub job_lo: u64,
    pub contour_lo: Option<u64>,
    pub contour_hi: u64,
    pub aborted: [u64; ABORTED_KEPT],
    pub aborted_next: usize,
    pub rejected: u64,
    pub refused: (u64, Refusal),
}

/// What a reference sample may ask for.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Rotor-side joint range [rad].
    pub q_min_rad: f64,
    pub q_max_rad: f64,
    pub max_speed_rad_s: f64,
    pub max_accel_rad_s2: f64,
}

pub struct RefRing {
    buf: Box<[ReferenceSample]>,
    /// Samples written since start.
    written: u64,
    /// Next sample to consume.
    consumed: u64,
    /// Job being written and the next index it expects.
    job_id: u64,
    next_index: u64,
    /// Absolute index of the job's first sample, and its contour section so far.
    job_lo: u64,
    contour_lo: Option<u64>,
    contour_hi: u64,
    /// Recently aborted jobs: their late blocks are dropped.
    aborted: [u64; ABORTED_KEPT],
    aborted_next: usize,
    limits: Limits,
    pub rejected: u64,
    /// The job of the last refused block, and why.
    pub refused: (u64, Refusal),
}

impl RefRing {
    pub fn new(limits: Limits) -> Self {
        RefRing {
            buf: vec![ReferenceSample::default(); REF_RING].into_boxed_slice(),
            written: 0,
            consumed: 0,
            job_id: 0,
            next_index: 0,
            job_lo: 0,
            contour_lo: None,
            contour_hi: 0,
            aborted: [0; ABORTED_KEPT],
            aborted_next: 0,
            limits,
            rejected: 0,
            refused: (0, Refusal::None),
        }
    }

    pub fn buffered(&self) -> u64 {
        self.written - self.consumed
    }

    pub fn consumed(&self) -> u64 {
        self.consumed
    }

    /// Whether the next sample and the `CURVE_AHEAD` after it are here, or
    /// the job's last sample is: all that the next tick's contour error reads.
    #[inline]
    pub fn has_horizon(&self) -> bool {
        self.buffered() > CURVE_AHEAD || self.end_written()
    }

    /// The last sample written ends its job.
    fn end_written(&self) -> bool {
        self.written > self.job_lo
            && self.buf[((self.written - 1) % REF_RING as u64) as usize].flags & ref_flags::LAST
                != 0
    }

    /// The job most recently written.
    pub fn job_id(&self) -> u64 {
        self.job_id
    }

    /// Room for `n` more samples while keeping the look-back intact.
    pub fn has_room(&self, n: usize) -> bool {
        let keep = self.consumed.saturating_sub(REF_LOOKBACK as u64);
        self.written + n as u64 - keep <= REF_RING as u64
    }

    /// Appends a block. Never panics on any input.
    pub fn push(&mut self, b: &ReferenceBlock) -> Result<(), Rejected> {
        let r = self.check(b);
        match r {
            Ok(()) => self.append(b),
            Err(Rejected::Full) => {}
            Err(why) => {
                self.rejected += 1;
                self.refused = (b.job_id, why.refusal());
            }
        }
        r
    }

    /// Whether `b` may be appended now; changes nothing.
    fn check(&self, b: &ReferenceBlock) -> Result<(), Rejected> {
        let n = b.count as usize;
        if n == 0 || n > b.samples.len() {
            return Err(Rejected::BadCount);
        }
        if !self.has_room(n) {
            return Err(Rejected::Full);
        }
        let first = &b.samples[0];
        let starts_job = first.flags & ref_flags::FIRST != 0 && first.index == 0;
        let continues = b.job_id == self.job_id && first.index == self.next_index;
        let new_job = starts_job && b.job_id != self.job_id && b.job_id != 0;
        if self.aborted.contains(&b.job_id) || !(new_job || continues) {
            return Err(Rejected::OutOfSequence);
        }
        for (i, s) in b.samples[..n].iter().enumerate() {
            if s.index != first.index + i as u64 || !self.valid(s) {
                return Err(Rejected::Invalid);
            }
        }
        Ok(())
    }

    fn append(&mut self, b: &ReferenceBlock) {
        let n = b.count as usize;
        let first = &b.samples[0];
        if first.flags & ref_flags::FIRST != 0 && first.index == 0 {
            self.job_id = b.job_id;
            self.job_lo = self.written;
            self.contour_lo = None;
        }
        for s in &b.samples[..n] {
            if s.flags & ref_flags::CONTOUR != 0 {
                self.contour_lo.get_or_insert(self.written);
                self.contour_hi = self.written + 1;
            }
            let slot = (self.written % REF_RING as u64) as usize;
            self.buf[slot] = *s;
            self.written += 1;
        }
        self.next_index = first.index + n as u64;
    }

    fn valid(&self, s: &ReferenceSample) -> bool {
        let l = &self.limits;
        let arrays = [s.x_m, s.v_m_s, s.a_m_s2, s.q_rad, s.dq_rad_s, s.ddq_rad_s2];
        arrays.iter().all(|a| a.iter().all(|x| x.is_finite()))
            && s.x_m.iter().all(|x| x.abs() < 1.0)
            && s.q_rad
                .iter()
                .all(|q| (l.q_min_rad..=l.q_max_rad).contains(q))
            && s.dq_rad_s.iter().all(|v| v.abs() <= l.max_speed_rad_s)
            && s.ddq_rad_s2.iter().all(|a| a.abs() <= l.max_accel_rad_s2)
    }

    /// Takes the next sample.
    /// The next sample, left in the ring.
    #[inline]
    pub fn peek(&self) -> Option<&ReferenceSample> {
        (self.consumed < self.written)
            .then(|| &self.buf[(self.consumed % REF_RING as u64) as usize])
    }

    #[inline]
    pub fn pop(&mut self) -> Option<ReferenceSample> {
        if self.consumed == self.written {
            return None;
        }
        let s = self.buf[(self.consumed % REF_RING as u64) as usize];
        self.consumed += 1;
        Some(s)
    }

    /// Drops everything buffered and refuses the rest of job `job_id`, whose
    /// late blocks may still be on their way. Any other job may start next.
    pub fn abort(&mut self, job_id: u64) {
        self.consumed = self.written;
        if job_id != 0 && !self.aborted.contains(&job_id) {
            self.aborted[self.aborted_next] = job_id;
            self.aborted_next = (self.aborted_next + 1) % ABORTED_KEPT;
        }
        self.contour_lo = None;
    }

    /// The job being consumed was refused for `why`: dropped, and it
    /// leaves nothing behind that could refuse the next one.
    pub fn refuse(&mut self, why: Refusal) {
        self.rejected += 1;
        self.refused = (self.job_id, why);
        self.abort(self.job_id);
    }

    /// The polyline to measure contour error against at the current position:
    /// the contour section when the last consumed sample is on it, else the job.
    /// Returns the absolute index range `lo..hi`.
    /// The ring's positions and bookkeeping, without its samples.
    pub fn state(&self) -> RingState {
        RingState {
            written: self.written,
            consumed: self.consumed,
            job_id: self.job_id,
            next_index: self.next_index,
            job_lo: self.job_lo,
            contour_lo: self.contour_lo,
            contour_hi: self.contour_hi,
            aborted: self.aborted,
            aborted_next: self.aborted_next,
            rejected: self.rejected,
            refused: self.refused,
        }
    }

    /// The first position a ring in `state` may still read: the oldest of
    /// its contour look-back within the job, or the next sample to consume.
    pub fn first_needed(state: &RingState) -> u64 {
        let keep = state.consumed.saturating_sub(REF_LOOKBACK as u64);
        state.consumed.min(state.job_lo.max(keep))
    }

    /// Takes up another ring's `state`, its samples from `first_needed` on
    /// given by `samples`, oldest first, ending at `state.written`. `Err`:
    /// too few samples, or a state no ring of this size can be in.
    pub fn restore(
        &mut self,
        state: &RingState,
        samples: &[ReferenceSample],
    ) -> Result<(), String> {
        let lo = Self::first_needed(state);
        if state.consumed > state.written || state.written - lo > REF_RING as u64 {
            return Err(format!(
                "a reference ring with {} samples written and {} consumed",
                state.written, state.consumed
            ));
        }
        let needed = (state.written - lo) as usize;
        if samples.len() < needed {
            return Err(format!(
                "{needed} reference samples are still needed and {} were found in the stream's history",
                samples.len()
            ));
        }
        let n = samples.len().min(REF_RING).min(state.written as usize);
        let first = state.written - n as u64;
        for (i, s) in samples[samples.len() - n..].iter().enumerate() {
            self.buf[((first + i as u64) % REF_RING as u64) as usize] = *s;
        }
        self.written = state.written;
        self.consumed = state.consumed;
        self.job_id = state.job_id;
        self.next_index = state.next_index;
        self.job_lo = state.job_lo;
        self.contour_lo = state.contour_lo;
        self.contour_hi = state.contour_hi;
        self.aborted = state.aborted;
        self.aborted_next = state.aborted_next % ABORTED_KEPT;
        self.rejected = state.rejected;
        self.refused = state.refused;
        Ok(())
    }

    #[inline]
    pub fn curve(&self, on_contour: bool) -> (u64, u64) {
        let keep = self.consumed.saturating_sub(REF_LOOKBACK as u64);
        let horizon = self.consumed + CURVE_AHEAD;
        match (on_contour, self.contour_lo) {
            (true, Some(lo)) => (lo.max(keep), self.contour_hi.min(horizon)),
            _ => (self.job_lo.max(keep), self.written.min(horizon)),
        }
    }

    /// Position of the sample at absolute index `i` (valid within `curve`).
    #[inline]
    pub fn point(&self, i: u64) -> [f64; 3] {
        self.buf[(i % REF_RING as u64) as usize].x_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_shared::channels::REF_BLOCK;

    fn block(job: u64, first: u64, n: usize) -> ReferenceBlock {
        let mut b = ReferenceBlock {
            job_id: job,
            tick: first,
            count: n as u32,
            ..Default::default()
        };
        for i in 0..n {
            let s = &mut b.samples[i];
            s.index = first + i as u64;
            s.x_m = [s.index as f64 * 1e-6, 0.0, -0.05];
            s.flags = if s.index == 0 {
                ref_flags::FIRST
            } else {
                ref_flags::CONTOUR
            };
        }
        b
    }

    fn ring() -> RefRing {
        RefRing::new(Limits {
            q_min_rad: -20.0,
            q_max_rad: 20.0,
            max_speed_rad_s: 1000.0,
            max_accel_rad_s2: 3e5,
        })
    }

    #[test]
    fn streams_in_order_and_counts_credit() {
        let mut r = ring();
        r.push(&block(1, 0, REF_BLOCK)).unwrap();
        r.push(&block(1, 64, REF_BLOCK)).unwrap();
        assert_eq!(r.buffered(), 128);
        for i in 0..128 {
            assert_eq!(r.pop().unwrap().index, i);
        }
        assert!(r.pop().is_none());
        assert_eq!(r.consumed(), 128);
    }

    #[test]
    fn the_contour_reads_a_fixed_stretch_ahead_however_far_the_stream_is() {
        let mut near = ring();
        let mut far = ring();
        near.push(&block(1, 0, REF_BLOCK)).unwrap();
        near.push(&block(1, 64, REF_BLOCK)).unwrap();
        for k in 0..4 {
            far.push(&block(1, 64 * k, REF_BLOCK)).unwrap();
        }
        for r in [&mut near, &mut far] {
            assert!(r.has_horizon());
            for _ in 0..10 {
                r.pop().unwrap();
            }
        }
        assert_eq!(near.curve(true), far.curve(true));
        assert_eq!(near.curve(false), (0, 10 + CURVE_AHEAD));
        // Short of the stretch ahead: the loop waits, until the job's end is in.
        for _ in 0..60 {
            near.pop().unwrap();
        }
        assert!(!near.has_horizon());
        let mut end = block(1, 128, 5);
        end.samples[4].flags |= ref_flags::LAST;
        near.push(&end).unwrap();
        assert!(near.has_horizon());
        assert_eq!(near.curve(true).1, 133);
    }

    #[test]
    fn refuses_garbage() {
        let mut r = ring();
        assert_eq!(r.push(&block(1, 64, 10)), Err(Rejected::OutOfSequence));
        let mut b = block(1, 0, 10);
        b.samples[3].q_rad[1] = f64::NAN;
        assert_eq!(r.push(&b), Err(Rejected::Invalid));
        let mut b = block(1, 0, 10);
        b.samples[3].q_rad[1] = 100.0;
        assert_eq!(r.push(&b), Err(Rejected::Invalid));
        let mut b = block(1, 0, 10);
        b.count = 1000;
        assert_eq!(r.push(&b), Err(Rejected::BadCount));
        let mut b = block(1, 0, 10);
        b.samples[5].dq_rad_s[2] = 1e4;
        assert_eq!(r.push(&b), Err(Rejected::Invalid));
        let mut b = block(1, 0, 10);
        b.samples[5].ddq_rad_s2[0] = -1e6;
        assert_eq!(r.push(&b), Err(Rejected::Invalid));
        assert_eq!(r.rejected, 6);
        assert_eq!(r.refused, (1, Refusal::Invalid));
        assert_eq!(r.buffered(), 0);
    }

    #[test]
    fn never_overwrites_unconsumed_or_lookback() {
        let mut r = ring();
        let mut next = 0;
        while r.push(&block(1, next, REF_BLOCK)).is_ok() {
            next += REF_BLOCK as u64;
        }
        assert_eq!(r.buffered(), (REF_RING / REF_BLOCK * REF_BLOCK) as u64);
        for _ in 0..REF_LOOKBACK {
            r.pop();
        }
        assert_eq!(r.push(&block(1, next, REF_BLOCK)), Err(Rejected::Full));
        for _ in 0..REF_BLOCK {
            r.pop();
        }
        r.push(&block(1, next, REF_BLOCK)).unwrap();
    }

    #[test]
    fn abort_drops_late_blocks() {
        let mut r = ring();
        r.push(&block(1, 0, 10)).unwrap();
        r.abort(1);
        assert!(r.pop().is_none());
        assert_eq!(r.push(&block(1, 10, 10)), Err(Rejected::OutOfSequence));
        r.push(&block(2, 0, 10)).unwrap();
    }

    /// A rogue block with a huge job id, refused when consumed, must not keep
    /// the next real job (with a smaller id) out.
    #[test]
    fn a_refused_job_leaves_nothing_behind() {
        let mut r = ring();
        r.push(&block(1 << 60, 0, 1)).unwrap();
        assert!(r.pop().is_some());
        r.refuse(Refusal::TooFar);
        assert_eq!(r.refused, (1 << 60, Refusal::TooFar));
        r.push(&block(7, 0, 10)).unwrap();
        assert_eq!(r.pop().unwrap().index, 0);
        // Its late blocks stay out.
        assert_eq!(r.push(&block(1 << 60, 1, 10)), Err(Rejected::OutOfSequence));
    }
}
