//! A job's record, built from the controller's telemetry, and its summary.
//!
//! Overruns and underruns are counted from the telemetry flags of the job's own
//! ticks, not from the controller's running counters, so the summary of a
//! lockstep run depends on nothing but the run itself.

use cell_shared::channels::{tm_flags, Segment, TelemetrySample};
use cell_shared::config::Law;
use cell_shared::contour::Section;
use cell_shared::rpc::JobSummary;

/// Rounding allowance of the switch check [A].
const SWITCH_TOLERANCE_A: f64 = 1e-9;

#[derive(Debug, Clone)]
pub struct JobRecorder {
    pub job_id: u64,
    /// Samples in the job.
    pub total: u64,
    /// The contour section's samples.
    section: Section,
    next_tick: Option<u64>,
    first_time_ns: Option<u64>,
    last_time_ns: u64,
    /// Sum of the tick periods after the job's first tick [ns].
    wall_ns: u64,
    pub seen: u64,
    pub ticks_missing: u64,
    pub underruns: u64,
    pub overruns: u64,
    pub switches: u64,
    /// What a law switch is checked against: the sample before it.
    last: Option<SwitchSide>,
    pub switch_ticks: Vec<u64>,
    pub switch_max_step_a: f64,
    pub switch_bound_violations: u64,
    /// The laws of the contour section's samples, in the order they first ran.
    pub laws: Vec<u32>,
    pub finished: bool,
    /// Highest reference index seen.
    pub progress: u64,
    pub segment: u32,
    /// The job's first and latest samples' cumulative loop counters.
    first_counters: Option<LoopCounters>,
    last_counters: LoopCounters,
    longest_miss_run: u64,
    digest: Digest,
}

/// A 64-bit digest of the job's telemetry (see `JobSummary::telemetry_digest`),
/// a word at a time: each step (xor, odd multiply, xor-shift) is a bijection
/// of the state, so two runs that differ in one word always differ.
#[derive(Debug, Clone, Copy)]
struct Digest {
    hash: u64,
    first_tick: Option<u64>,
}

impl Default for Digest {
    fn default() -> Self {
        Digest {
            hash: 0xcbf2_9ce4_8422_2325,
            first_tick: None,
        }
    }
}

impl Digest {
    #[inline]
    fn word(&mut self, w: u64) {
        let h = (self.hash ^ w).wrapping_mul(0x0000_0100_0000_01b3);
        self.hash = h ^ (h >> 32);
    }

    fn add(&mut self, s: &TelemetrySample) {
        let Some(first) = self.first_tick else {
            // The first sample is answered before the plant reset.
            self.first_tick = Some(s.tick);
            return;
        };
        self.word(s.tick - first);
        self.word(s.ref_index);
        self.word(u64::from(s.law) | u64::from(s.flags) << 32);
        for v in s.q_rad.iter().chain(&s.iq_a).chain([&s.contour_error_m]) {
            self.word(v.to_bits());
        }
    }
}

/// A sample's law and currents, one side of a law switch.
#[derive(Debug, Clone, Copy)]
struct SwitchSide {
    law: u32,
    iq_a: [f64; 3],
    ijc_a: [f64; 3],
    cc_bound_a: [f64; 3],
}

impl SwitchSide {
    fn of(s: &TelemetrySample) -> Self {
        SwitchSide {
            law: s.law,
            iq_a: s.iq_a,
            ijc_a: s.ijc_a,
            cc_bound_a: s.cc_bound_a,
        }
    }
}

/// The cumulative counters a telemetry sample carries.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct LoopCounters {
    late_ticks: u64,
    missed_commands: u64,
    slipped_ticks: u64,
    skipped_ticks: u64,
}

impl LoopCounters {
    fn of(s: &TelemetrySample) -> Self {
        LoopCounters {
            late_ticks: s.hal_late_ticks,
            missed_commands: s.hal_missed_commands,
            slipped_ticks: s.hal_slipped_ticks,
            skipped_ticks: s.skipped_ticks,
        }
    }

    fn since(&self, start: &LoopCounters) -> LoopCounters {
        LoopCounters {
            late_ticks: self.late_ticks.saturating_sub(start.late_ticks),
            missed_commands: self.missed_commands.saturating_sub(start.missed_commands),
            slipped_ticks: self.slipped_ticks.saturating_sub(start.slipped_ticks),
            skipped_ticks: self.skipped_ticks.saturating_sub(start.skipped_ticks),
        }
    }
}

impl JobRecorder {
    pub fn new(job_id: u64, total: u64) -> Self {
        JobRecorder {
            job_id,
            total,
            section: Section::with_capacity(total as usize),
            next_tick: None,
            first_time_ns: None,
            last_time_ns: 0,
            wall_ns: 0,
            seen: 0,
            ticks_missing: 0,
            underruns: 0,
            overruns: 0,
            switches: 0,
            last: None,
            switch_ticks: Vec::new(),
            switch_max_step_a: 0.0,
            switch_bound_violations: 0,
            laws: Vec::new(),
            finished: false,
            progress: 0,
            segment: 0,
            first_counters: None,
            last_counters: LoopCounters::default(),
            longest_miss_run: 0,
            digest: Digest::default(),
        }
    }

    /// A switch between `p` and `s`: the applied current may change by IJC's
    /// own step plus the CC term switched on or off, and that term must stay
    /// within its bound (the paper's bounded `k sw(s)`). `iq - ijc` is the CC
    /// term actually applied, so the check needs no statistics: IJC runs
    /// every tick under both laws and its step is taken out exactly.
    fn check_switch(&mut self, p: &SwitchSide, s: &SwitchSide, tick: u64) {
        let bounded = |code: u32| Law::try_from(code).is_ok_and(Law::beyond_ijc_is_the_cc_term);
        let checked = bounded(p.law) && bounded(s.law);
        for j in 0..3 {
            let step = (s.iq_a[j] - p.iq_a[j]).abs();
            self.switch_max_step_a = self.switch_max_step_a.max(step);
            if !checked {
                continue;
            }
            let switched = ((s.iq_a[j] - s.ijc_a[j]) - (p.iq_a[j] - p.ijc_a[j])).abs();
            let bound = s.cc_bound_a[j].max(p.cc_bound_a[j]);
            if switched > bound + SWITCH_TOLERANCE_A {
                self.switch_bound_violations += 1;
                tracing::warn!(
                    tick,
                    joint = j,
                    step_a = step,
                    switched_a = switched,
                    cc_bound_a = bound,
                    "current step at a switch above the CC term's bound"
                );
            }
        }
    }

    /// Adds one telemetry sample; returns true when it completed the job.
    pub fn add(&mut self, s: &TelemetrySample) -> bool {
        let ours = s.job_id == self.job_id && s.flags & (tm_flags::JOB | tm_flags::UNDERRUN) != 0;
        if !ours || self.finished {
            return false;
        }
        if let Some(next) = self.next_tick {
            self.ticks_missing += s.tick.saturating_sub(next);
        }
        self.next_tick = Some(s.tick + 1);
        if self.first_time_ns.is_some() {
            // The first tick's period reaches back to before the job.
            self.wall_ns += u64::from(s.period_ns);
        }
        self.first_time_ns.get_or_insert(s.time_ns);
        self.last_time_ns = s.time_ns;
        self.last_counters = LoopCounters::of(s);
        self.first_counters.get_or_insert(self.last_counters);
        self.longest_miss_run = self.longest_miss_run.max(u64::from(s.hal_miss_run));
        self.digest.add(s);
        self.seen += 1;
        if s.flags & tm_flags::UNDERRUN != 0 {
            self.underruns += 1;
        }
        if s.flags & tm_flags::OVERRUN != 0 {
            self.overruns += 1;
        }
        let side = SwitchSide::of(s);
        if let Some(p) = self.last.filter(|p| p.law != s.law) {
            self.switches += 1;
            self.switch_ticks.push(s.tick);
            self.check_switch(&p, &side, s.tick);
        }
        self.last = Some(side);

        if s.flags & tm_flags::CONTOUR != 0 {
            // From the job's first tick in integer nanoseconds, so that the
            // figures do not depend on how long the cell ran before the job.
            let since_ns = s
                .time_ns
                .saturating_sub(self.first_time_ns.unwrap_or(s.time_ns));
            self.section.push(
                since_ns as f64 * 1e-9,
                s.contour_error_m,
                s.true_contour_error_m,
                s.segment == Segment::Feed.code(),
            );
            if !self.laws.contains(&s.law) {
                self.laws.push(s.law);
            }
        }
        self.segment = s.segment;
        self.progress = self.progress.max(s.ref_index + 1);
        if s.flags & tm_flags::JOB != 0 && s.ref_index + 1 == self.total {
            self.finished = true;
        }
        self.finished
    }

    /// Contour error over time of the contour section: (t [s] from its start, e [m]).
    pub fn series(&self) -> (Vec<f64>, &[f64]) {
        let t0 = self.section.t_s.first().copied().unwrap_or(0.0);
        (
            self.section.t_s.iter().map(|t| t - t0).collect(),
            &self.section.e_m,
        )
    }

    /// The job's law by name: one law, or the laws of a job switched while
    /// it ran in the order they first ran ("ijc+cc"); "none" before the
    /// contour.
    pub fn controller(&self) -> String {
        if self.laws.is_empty() {
            return "none".into();
        }
        let names: Vec<&str> = self
            .laws
            .iter()
            .map(|&c| Law::try_from(c).map_or("unknown", |l| l.name()))
            .collect();
        names.join("+")
    }

    pub fn summary(
        &self,
        controller: &str,
        feed_m_s: f64,
        trajectory: &str,
        clock: &str,
    ) -> JobSummary {
        let figures = self.section.figures();
        let stats = figures.map(|f| f.stats);
        let fig =
            |f: fn(&cell_shared::contour::Figures) -> f64| figures.as_ref().map_or(f64::NAN, f);
        let duration_s = self
            .last_time_ns
            .saturating_sub(self.first_time_ns.unwrap_or(0)) as f64
            * 1e-9;
        let wall_s = self.wall_ns as f64 * 1e-9;
        let counted = self
            .last_counters
            .since(&self.first_counters.unwrap_or_default());
        JobSummary {
            // Counted by the supervisor, which sees the hand-overs.
            handovers: 0,
            rollbacks: 0,
            rollback_reasons: Vec::new(),
            job_id: self.job_id,
            controller: controller.to_string(),
            feed_m_s,
            samples: stats.map_or(0, |s| s.samples as u64),
            mean_contour_error_m: stats.map_or(f64::NAN, |s| s.mean_m),
            max_contour_error_m: stats.map_or(f64::NAN, |s| s.max_m),
            convergence_s: stats.map_or(f64::NAN, |s| s.convergence_s),
            convergence_band_m: stats.map_or(f64::NAN, |s| s.band_m),
            true_mean_contour_error_m: fig(|f| f.true_mean_m),
            true_max_contour_error_m: fig(|f| f.true_max_m),
            steady_from_s: fig(|f| f.steady_from_s),
            steady_to_s: fig(|f| f.steady_to_s),
            steady_mean_contour_error_m: fig(|f| f.steady_mean_m),
            steady_max_contour_error_m: fig(|f| f.steady_max_m),
            true_steady_mean_contour_error_m: fig(|f| f.true_steady_mean_m),
            true_steady_max_contour_error_m: fig(|f| f.true_steady_max_m),
            convergence_s_at_50um: figures.and_then(|f| f.convergence_s_at_50um),
            convergence_s_at_10um: figures.and_then(|f| f.convergence_s_at_10um),
            overruns: self.overruns,
            underruns: self.underruns,
            telemetry_lost: self.ticks_missing.saturating_sub(counted.skipped_ticks),
            ticks_missing: self.ticks_missing,
            switches: self.switches,
            switch_ticks: self.switch_ticks.clone(),
            switch_max_step_a: self.switch_max_step_a,
            switch_bound_violations: self.switch_bound_violations,
            duration_s,
            wall_s,
            speed_x: if wall_s > 0.0 {
                duration_s / wall_s
            } else {
                0.0
            },
            trajectory: trajectory.to_string(),
            clock: clock.to_string(),
            late_ticks: counted.late_ticks,
            missed_commands: counted.missed_commands,
            slipped_ticks: counted.slipped_ticks,
            longest_miss_run_ticks: self.longest_miss_run,
            skipped_ticks: counted.skipped_ticks,
            telemetry_digest: format!("{:016x}", self.digest.hash),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(tick: u64, index: u64, e: f64, flags: u32) -> TelemetrySample {
        TelemetrySample {
            tick,
            time_ns: tick * 50_000,
            job_id: 7,
            ref_index: index,
            flags,
            contour_error_m: e,
            // Five times real time.
            period_ns: 10_000,
            ..Default::default()
        }
    }

    #[test]
    fn a_switched_job_is_named_after_every_law_it_ran() {
        let mut r = JobRecorder::new(7, 30);
        assert_eq!(r.controller(), "none");
        for i in 0..30u64 {
            let mut s = sample(1000 + i, i, 1e-5, tm_flags::JOB | tm_flags::CONTOUR);
            s.law = if (10..20).contains(&i) { CC } else { IJC };
            r.add(&s);
        }
        assert_eq!(r.controller(), "ijc+cc");
        assert_eq!(r.switches, 2);
    }

    #[test]
    fn records_a_job_and_counts_gaps() {
        let mut r = JobRecorder::new(7, 100);
        for i in 0..100u64 {
            if i == 50 {
                continue; // lost telemetry
            }
            let flags = tm_flags::JOB | if i >= 10 { tm_flags::CONTOUR } else { 0 };
            let done = r.add(&sample(1000 + i, i, 1e-5, flags));
            assert_eq!(done, i == 99);
        }
        let s = r.summary("ijc", 0.08, "spiral", "lockstep");
        assert_eq!(s.ticks_missing, 1);
        assert_eq!(s.samples, 89);
        assert!((s.mean_contour_error_m - 1e-5).abs() < 1e-15);
        assert!(
            (s.duration_s - 99.0 * 50e-6).abs() < 1e-12,
            "{}",
            s.duration_s
        );
        // 98 periods arrived after the first sample (one sample was lost).
        assert!((s.wall_s - 98.0 * 10e-6).abs() < 1e-12, "{}", s.wall_s);
        assert!(
            (s.speed_x - 99.0 * 5.0 / 98.0).abs() < 1e-9,
            "{}",
            s.speed_x
        );
    }

    const IJC: u32 = Law::Ijc.code();
    const CC: u32 = Law::Cc.code();

    /// A sample under `law` whose IJC current is `ijc` and applied CC term `cc`.
    fn powered(tick: u64, law: u32, ijc: f64, cc: f64, bound: f64) -> TelemetrySample {
        let mut s = sample(tick, tick, 1e-5, tm_flags::JOB);
        s.law = law;
        s.ijc_a = [ijc; 3];
        s.iq_a = [ijc + cc; 3];
        s.cc_term_a = [cc; 3];
        s.cc_bound_a = [bound; 3];
        s
    }

    #[test]
    fn a_switch_may_add_or_drop_the_bounded_term_on_top_of_ijcs_own_step() {
        let mut r = JobRecorder::new(7, 100);
        r.add(&powered(1, IJC, 0.10, 0.0, 0.02));
        // IJC jumps by 50 mA on the switch tick (an encoder count), CC adds 20 mA.
        r.add(&powered(2, CC, 0.15, 0.02, 0.02));
        r.add(&powered(3, CC, 0.15, -0.02, 0.02));
        r.add(&powered(4, IJC, 0.16, 0.0, 0.02));
        assert_eq!(r.switches, 2);
        assert_eq!(r.switch_bound_violations, 0);
        assert!((r.switch_max_step_a - 0.07).abs() < 1e-12);
    }

    #[test]
    fn a_switch_that_applies_more_than_the_bound_is_counted_per_joint() {
        let mut r = JobRecorder::new(7, 100);
        r.add(&powered(1, IJC, 0.10, 0.0, 0.02));
        let mut s = powered(2, CC, 0.10, 0.02, 0.02);
        s.iq_a[1] += 0.01; // 30 mA applied on joint 1 against a 20 mA bound
        r.add(&s);
        assert_eq!(r.switch_bound_violations, 1);
    }

    #[test]
    fn counts_the_hal_and_controller_events_of_the_job() {
        let mut r = JobRecorder::new(7, 10);
        for i in 0..10u64 {
            let mut s = sample(100 + i, i, 1e-5, tm_flags::JOB);
            // Events before the job (at i = 0) are not the job's.
            s.hal_late_ticks = 40 + i / 2;
            s.hal_missed_commands = 5 + u64::from(i >= 6);
            s.hal_slipped_ticks = 1000 + if i >= 3 { 200 } else { 0 };
            s.skipped_ticks = 3 + i / 5;
            s.hal_miss_run = if i == 6 { 4 } else { 0 };
            r.add(&s);
        }
        let s = r.summary("ijc", 0.08, "spiral", "realtime");
        assert_eq!(
            (
                s.late_ticks,
                s.missed_commands,
                s.slipped_ticks,
                s.skipped_ticks,
                s.longest_miss_run_ticks
            ),
            (4, 1, 200, 1, 4)
        );
    }

    #[test]
    fn the_digest_covers_the_stream_after_the_first_sample() {
        let run = |first_q: f64, shift: u64, bump: Option<u64>| {
            let mut r = JobRecorder::new(7, 10);
            for i in 0..10u64 {
                let mut s = sample(shift + i, i, 1e-5, tm_flags::JOB);
                s.q_rad = [if i == 0 { first_q } else { 0.1 * i as f64 }; 3];
                if bump == Some(i) {
                    s.iq_a[1] = f64::from_bits(1);
                }
                r.add(&s);
            }
            r.summary("ijc", 0.08, "spiral", "lockstep")
                .telemetry_digest
        };
        let a = run(0.5, 100, None);
        assert_eq!(
            a,
            run(9.0, 5000, None),
            "the pre-reset sample or the start tick counted"
        );
        assert_ne!(a, run(0.5, 100, Some(4)), "a one-bit change went unseen");
    }

    #[test]
    fn ignores_other_jobs_and_idle_ticks() {
        let mut r = JobRecorder::new(7, 10);
        let mut s = sample(1, 0, 1.0, tm_flags::JOB);
        s.job_id = 6;
        assert!(!r.add(&s));
        assert!(!r.add(&sample(2, 0, 1.0, 0)));
        assert_eq!(r.seen, 0);
    }
}
