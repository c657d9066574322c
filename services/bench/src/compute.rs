//! The controller's compute time: `Cycle::step`, the whole per-tick cycle the
//! real controller runs (reference pop, observers, IJC, kinematics, CC term,
//! contour error, telemetry sample), on a realistic stream.
//!
//! A [`Scenario`] is recorded once per law: the default job (the supervisor's
//! own `plan_job` for the default spiral, from home, with the lockstep plant
//! reset) runs in closed loop against the real HAL tick logic and plant
//! (`cell_hal::hal::Hal`), and every encoder sample is kept. A [`Replay`] then
//! feeds those samples to a fresh `Cycle` with the job's reference blocks
//! pushed into its ring exactly as the controller does, so each timed step sees
//! the numbers it would see in the cell. Ring refills and restarts happen
//! between timed stretches, never inside them.

use anyhow::{anyhow, ensure, Result};
use cell_controller::cycle::Cycle;
use cell_hal::hal::Hal;
use cell_hal::plant::Plant;
use cell_shared::channels::{
    CurrentCommand, HalFeedback, HalRequest, HalRequestKind, ReferenceBlock, ReferenceSample,
    REF_BLOCK,
};
use cell_shared::config::{CellConfig, ClockMode, Law};
use cell_shared::kinematics::Delta;
use cell_shared::rt;
use cell_supervisor::job::{plan_job, JobOptions};
use cell_supervisor::trajectory::default_spiral;
use nalgebra::Vector3;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// The default job as the supervisor plans it in lockstep: from home, plant reset first.
pub fn default_job(cfg: &CellConfig) -> Result<Vec<ReferenceSample>> {
    let delta = Delta::new(&cfg.geometry);
    let path = default_spiral(&cfg.supervisor);
    let (job, _) = plan_job(
        &delta,
        cfg,
        Vector3::from(cfg.geometry.home_m),
        &path,
        cfg.supervisor.feed_m_s,
        JobOptions {
            offset_start: false,
            reset_plant: true,
        },
    )
    .map_err(|e| anyhow!("planning the default job: {e}"))?;
    Ok(job.samples)
}

/// The job cut into reference blocks, as the supervisor streams it.
pub fn blocks(samples: &[ReferenceSample], job_id: u64) -> Vec<ReferenceBlock> {
    samples
        .chunks(REF_BLOCK)
        .map(|c| {
            let mut b = ReferenceBlock {
                tick: c[0].index,
                time_ns: c[0].time_ns,
                job_id,
                count: c.len() as u32,
                ..Default::default()
            };
            b.samples[..c.len()].copy_from_slice(c);
            b
        })
        .collect()
}

/// One law's closed-loop run of the default job, recorded.
pub struct Scenario {
    pub cfg: CellConfig,
    pub law: Law,
    pub blocks: Vec<ReferenceBlock>,
    /// The encoder sample of every tick of the job (and one after it).
    pub feedback: Vec<HalFeedback>,
    /// The HAL's plant step (`Hal::step`) of every recorded tick [ns]: the work
    /// the lockstep HAL does while the controller computes.
    pub plant_step_ns: Vec<u64>,
}

impl Scenario {
    pub fn record(cfg: &CellConfig, law: Law) -> Result<Scenario> {
        let samples = default_job(cfg)?;
        let blocks = blocks(&samples, 1);
        let plant = Plant::new(cfg).map_err(|e| anyhow!("building the plant: {e}"))?;
        let mut hal = Hal::new(cfg, plant, ClockMode::Lockstep);
        hal.on_request(&HalRequest {
            seq: 1,
            kind: HalRequestKind::Enable.code(),
            ..Default::default()
        });
        let mut cycle = Cycle::new(cfg, law).map_err(|e| anyhow!("the home pose: {e}"))?;
        let mut next = 0;
        let ticks = samples.len() + 1;
        let mut feedback = Vec::with_capacity(ticks);
        let mut plant_step_ns = Vec::with_capacity(ticks);
        for _ in 0..ticks {
            while next < blocks.len() && cycle.has_room_for_block() {
                cycle
                    .take_block(&blocks[next])
                    .map_err(|e| anyhow!("reference block {next} refused: {e:?}"))?;
                next += 1;
            }
            // The lockstep HAL's order: latch, sample, integrate, then the answer.
            hal.latch(cell_hal::pacer::TickStart::default());
            let fb = hal.feedback(0);
            let t0 = rt::now_ns();
            hal.step();
            plant_step_ns.push(rt::now_ns() - t0);
            let out = cycle.step(&fb);
            hal.on_command(&out.command);
            feedback.push(fb);
        }
        ensure!(
            cycle.stream().job_done && cycle.stream().underruns == 0 && cycle.stream().rejected == 0,
            "the recorded {} run did not complete the job cleanly (done {}, underruns {}, rejected {})",
            law.name(),
            cycle.stream().job_done,
            cycle.stream().underruns,
            cycle.stream().rejected
        );
        ensure!(
            hal.fault() == cell_shared::channels::Fault::None,
            "the recorded {} run faulted the drives ({})",
            law.name(),
            hal.fault().describe()
        );
        Ok(Scenario {
            cfg: cfg.clone(),
            law,
            blocks,
            feedback,
            plant_step_ns,
        })
    }
}

/// Replays a scenario through fresh cycles, as often as asked.
pub struct Replay<'a> {
    sc: &'a Scenario,
    cycle: Cycle,
    next_block: usize,
    pos: usize,
}

impl<'a> Replay<'a> {
    pub fn new(sc: &'a Scenario) -> Self {
        let mut r = Replay {
            sc,
            cycle: Cycle::new(&sc.cfg, sc.law)
                .expect("the scenario's config built a cycle when it was recorded"),
            next_block: 0,
            pos: 0,
        };
        r.refill();
        r
    }

    fn refill(&mut self) {
        while self.next_block < self.sc.blocks.len() && self.cycle.has_room_for_block() {
            let _ = self.cycle.take_block(&self.sc.blocks[self.next_block]);
            self.next_block += 1;
        }
    }

    /// Steps that can run now without a refill or a restart (at least 1).
    fn ready(&mut self) -> usize {
        if self.pos >= self.sc.feedback.len() {
            self.cycle = Cycle::new(&self.sc.cfg, self.sc.law)
                .expect("the scenario's config built a cycle when it was recorded");
            self.next_block = 0;
            self.pos = 0;
        }
        self.refill();
        let left = self.sc.feedback.len() - self.pos;
        if self.next_block < self.sc.blocks.len() {
            left.min(self.cycle.stream().buffered as usize).max(1)
        } else {
            left
        }
    }

    /// Runs up to `n` steps in one timed stretch; returns the steps and their time.
    pub fn run(&mut self, n: u64) -> (u64, Duration) {
        let m = (self.ready() as u64).min(n);
        let fb = &self.sc.feedback[self.pos..self.pos + m as usize];
        let t0 = Instant::now();
        for f in fb {
            black_box(self.cycle.step(black_box(f)));
        }
        let d = t0.elapsed();
        self.pos += m as usize;
        (m, d)
    }

    /// `n` steps, each timed on CLOCK_MONOTONIC [ns] (includes one clock read).
    pub fn timed(&mut self, n: usize) -> Vec<u64> {
        self.timed_part(n, false)
    }

    /// `n` steps, each one's `Cycle::answer` alone timed [ns]: what a lockstep
    /// tick waits for (the loop sends, then records).
    pub fn timed_answer(&mut self, n: usize) -> Vec<u64> {
        self.timed_part(n, true)
    }

    fn timed_part(&mut self, n: usize, answer_only: bool) -> Vec<u64> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            let m = self.ready().min(n - out.len());
            for _ in 0..m {
                let f = &self.sc.feedback[self.pos];
                let t0 = rt::now_ns();
                if answer_only {
                    black_box(self.cycle.answer(black_box(f)));
                    out.push(rt::now_ns() - t0);
                    black_box(self.cycle.record());
                } else {
                    black_box(self.cycle.step(black_box(f)));
                    out.push(rt::now_ns() - t0);
                }
                self.pos += 1;
            }
        }
        out
    }
}

/// The empty cycle: what any controller must do per tick (scale the encoder
/// counts, answer with a command) and nothing else. Its time is the floor of
/// the measurement: mostly the clock read.
#[inline(never)]
pub fn empty_cycle(fb: &HalFeedback, rad_per_count: f64) -> CurrentCommand {
    let q = [
        fb.counts[0] as f64 * rad_per_count,
        fb.counts[1] as f64 * rad_per_count,
        fb.counts[2] as f64 * rad_per_count,
    ];
    CurrentCommand {
        tick: fb.tick,
        time_ns: fb.time_ns,
        iq_a: q,
        flags: 0,
        epoch: fb.epoch,
        ..Default::default()
    }
}

/// `n` empty cycles over the scenario's samples, each timed like [`Replay::timed`].
pub fn timed_empty(sc: &Scenario, n: usize) -> Vec<u64> {
    let k = std::f64::consts::TAU / sc.cfg.encoder.counts_per_rev as f64 * sc.cfg.motor.gear_ratio;
    (0..n)
        .map(|i| {
            let f = &sc.feedback[i % sc.feedback.len()];
            let t0 = rt::now_ns();
            black_box(empty_cycle(black_box(f), k));
            rt::now_ns() - t0
        })
        .collect()
}

/// Back-to-back clock reads [ns]: the overhead inside every timed sample.
pub fn clock_overhead(n: usize) -> Vec<u64> {
    (0..n)
        .map(|_| {
            let t0 = rt::now_ns();
            rt::now_ns() - t0
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// Closed loop, the default job: what the encoders report with the
    /// shipped `plant.substeps` against 16. Open loop the
    /// question has no good answer (friction's stick and slip moments shift by
    /// up to a substep and the arms drift apart); in closed loop the
    /// controller sees the difference, so it is measured there, in counts.
    #[test]
    fn the_shipped_substeps_are_converged_in_closed_loop() {
        let cfg = CellConfig::parse(
            include_str!("../../../config/cell.toml"),
            Path::new("config/cell.toml"),
        )
        .unwrap();
        let mut fine = cfg.clone();
        fine.plant.substeps = 16;
        for &law in Law::ALL {
            let a = Scenario::record(&cfg, law).unwrap();
            let b = Scenario::record(&fine, law).unwrap();
            assert_eq!(a.feedback.len(), b.feedback.len());
            let (mut worst, mut differ) = (0i64, 0usize);
            for (x, y) in a.feedback.iter().zip(&b.feedback) {
                let d = (0..3)
                    .map(|j| (x.counts[j] - y.counts[j]).abs())
                    .max()
                    .unwrap();
                worst = worst.max(d);
                differ += usize::from(d > 0);
            }
            println!(
                "{}: substeps {} against {}: {differ} of {} ticks differ, by at most {worst} counts",
                law.name(),
                cfg.plant.substeps,
                fine.plant.substeps,
                a.feedback.len()
            );
            // Encoder quantisation alone flips counts where the finer
            // integration lands on the other side of a count boundary.
            assert!(worst <= 2, "{}: {worst} counts", law.name());
            assert!(
                differ * 4 <= a.feedback.len(),
                "{}: {differ} ticks",
                law.name()
            );
        }
    }
}
