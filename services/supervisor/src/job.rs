//! Job assembly: from a start position and a point set to the reference
//! samples the controller consumes, one per tick.
//!
//! A job is a sequence of segments (`Segment`, its code on every sample):
//!
//! - **APPROACH**: a straight line from `start_m` to the path start, rest to
//!   rest, position `start + d S(u)` with the quintic smoothstep
//!   `S(u) = 10u^3 - 15u^4 + 6u^5`, so velocity and acceleration are zero at
//!   both ends; its duration is `|d| / supervisor.approach_speed_m_s` rounded
//!   up to whole ticks (the average speed never exceeds the setting; the peak
//!   is 1.875 times it). Absent when the start already is the target.
//! - **RAMP_IN**: along the path, speed `V S(t / T_r)` from 0 to the feed V over
//!   `T_r = supervisor.ramp_s` (rounded to an even number of ticks), covering
//!   `V T_r / 2`, which is then a whole number of constant-speed steps R.
//! - **FEED**: the paper's constant-speed samples, exactly R = V T_s apart,
//!   flagged `ref_flags::CONTOUR`; the contour statistics cover these. Their
//!   positions are kept in [`Job::contour_m`].
//! - **RAMP_OUT**: speed `V (1 - S(t / T'))` down to rest at the curve's end,
//!   with T' stretched (from `T_r`, by less than one step) so the leftover
//!   below one step R is absorbed without a jump.
//!
//! - **HOLD** (offset start only, see below): at rest at the offset point.
//!
//! Position, velocity and acceleration are continuous across every boundary:
//! `S` has zero first and second derivative at both ends, and the path
//! segments share one speed profile `s(t)` with `v = s' T(s)`,
//! `a = s'' T(s) + s'^2 K(s)` (see `trajectory`).
//!
//! With [`JobOptions::offset_start`] (convergence experiments) the approach
//! ends `supervisor.offset_start_m` from the path start, perpendicular to the
//! initial tangent (towards the centre of curvature, or horizontal where the
//! path starts straight), holds there at rest for `ramp_s` so the controller
//! starts from rest, and the first FEED sample is the path start at full feed:
//! the reference jumps onto the path, there is no ramp-in.
//!
//! Joint references per sample: `theta` from inverse kinematics, `q = N theta`,
//! `dq = N J^-1 v`, `ddq = N J^-1 (a - h(theta, dtheta))`.

use crate::trajectory::{self, SampledPath};
use crate::validate::{self, Location, Margins, ValidationError};
use cell_shared::channels::{ref_flags, ReferenceSample, Segment};
use cell_shared::config::CellConfig;
use cell_shared::kinematics::{Delta, KinematicsError, Singularity};
use nalgebra::Vector3;
use std::ops::Range;

/// Longest job accepted, in samples: 3.5 minutes at 20 kHz, about 700 MB.
pub const MAX_JOB_SAMPLES: usize = 1 << 22;

/// Options of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JobOptions {
    /// Start `supervisor.offset_start_m` off the path, at full feed (see module comment).
    pub offset_start: bool,
    /// Put `ref_flags::RESET` on sample 0 (lockstep: reset the plant first).
    pub reset_plant: bool,
}

/// A job ready to stream.
#[derive(Debug, Clone)]
pub struct Job {
    /// One sample per tick, `index` from 0.
    pub samples: Vec<ReferenceSample>,
    /// Positions of the FEED samples [m]: the curve for contour errors.
    pub contour_m: Vec<[f64; 3]>,
    /// Sample indices of the FEED section: `samples[contour][i].x_m == contour_m[i]`.
    pub contour: Range<usize>,
    /// Each segment and its sample range, in order.
    pub segments: Vec<(Segment, Range<usize>)>,
    pub feed_m_s: f64,
    pub period_ns: u64,
    /// Arc length of the path from its first point to its last [m].
    pub path_length_m: f64,
    /// Enhancement passes applied and the fine curve's point count.
    pub enhance_passes: u32,
    pub fine_points: usize,
}

impl Job {
    /// Job duration [s].
    pub fn duration_s(&self) -> f64 {
        self.samples.len() as f64 * self.period_ns as f64 * 1e-9
    }

    /// Sample range of the first segment of `kind`.
    pub fn segment(&self, kind: Segment) -> Option<Range<usize>> {
        self.segments
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, r)| r.clone())
    }
}

/// Why a job could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// A feed, a point or a sample failed validation.
    #[error(transparent)]
    Invalid(#[from] ValidationError),
    /// Fewer than two distinct path points.
    #[error("the path has {count} distinct point(s); at least two are needed")]
    TooFewPoints { count: usize },
    /// The path is too short for the ramps at this feed.
    #[error(
        "the path is {:.3} mm long; ramping to {feed_m_s} m/s and back needs at least {:.3} mm (lower the feed or supervisor.ramp_s)",
        .length_m * 1e3,
        .needed_m * 1e3
    )]
    PathTooShort {
        length_m: f64,
        needed_m: f64,
        feed_m_s: f64,
    },
    /// The job would exceed [`MAX_JOB_SAMPLES`].
    #[error("the job would need about {samples:.0} samples, more than {MAX_JOB_SAMPLES}; raise the feed or shorten the path")]
    TooLong { samples: f64 },
}

/// Quintic smoothstep and its derivatives: S(0) = 0, S(1) = 1, S' and S''
/// zero at both ends.
fn smoothstep(u: f64) -> (f64, f64, f64) {
    let u2 = u * u;
    (
        u2 * u * (10.0 - 15.0 * u + 6.0 * u2),
        30.0 * u2 * (1.0 - u) * (1.0 - u),
        60.0 * u * (1.0 - u) * (1.0 - 2.0 * u),
    )
}

/// Integral of the smoothstep from 0 to u (1/2 at u = 1).
fn smoothstep_integral(u: f64) -> f64 {
    let u4 = u * u * u * u;
    u4 * (2.5 - 3.0 * u + u * u)
}

/// A sample with its task-space part; the joint part is filled later.
fn task(x: Vector3<f64>, v: Vector3<f64>, a: Vector3<f64>, segment: Segment) -> ReferenceSample {
    ReferenceSample {
        x_m: x.into(),
        v_m_s: v.into(),
        a_m_s2: a.into(),
        flags: if segment == Segment::Feed {
            ref_flags::CONTOUR
        } else {
            0
        },
        segment: segment.code(),
        ..ReferenceSample::default()
    }
}

/// Builds a job at the configured tick period from `start_m` (usually the
/// platform's present position) along the ordered point set `path`, at
/// `feed_m_s`. The enhancement passes are chosen by `trajectory::passes_for`.
///
/// Checks the feed and that every sample has inverse kinematics (joint
/// references need it); the other limits are [`validate::check_samples`]'s
/// job, or use [`plan_job`] for everything in order.
pub fn build_job(
    delta: &Delta,
    cfg: &CellConfig,
    start_m: Vector3<f64>,
    path: &[Vector3<f64>],
    feed_m_s: f64,
    opts: JobOptions,
) -> Result<Job, JobError> {
    build_job_with_passes(delta, cfg, start_m, path, feed_m_s, opts, None)
}

/// [`build_job`] with the number of enhancement passes set explicitly
/// (`None`: chosen from the resampling distance).
pub fn build_job_with_passes(
    delta: &Delta,
    cfg: &CellConfig,
    start_m: Vector3<f64>,
    path: &[Vector3<f64>],
    feed_m_s: f64,
    opts: JobOptions,
    passes: Option<u32>,
) -> Result<Job, JobError> {
    check_inputs(cfg, start_m, path, feed_m_s)?;
    let shape = Shape::of(cfg, start_m, path, feed_m_s, opts, passes)?;
    let mut b = Builder::with_capacity(shape.total);
    b.approach(&shape, start_m, cfg.period_s());
    if opts.offset_start {
        b.hold(&shape);
    } else {
        b.ramp_in(&shape, feed_m_s);
    }
    let contour = b.feed(&shape, feed_m_s);
    b.ramp_out(&shape, feed_m_s, cfg.period_s());
    debug_assert_eq!(b.tasks.len(), shape.total);
    let (mut samples, segments) = (b.tasks, b.segments);
    joint_references(delta, cfg, &mut samples, opts)?;
    let contour_m = samples[contour.clone()].iter().map(|s| s.x_m).collect();
    Ok(Job {
        samples,
        contour_m,
        contour,
        segments,
        feed_m_s,
        period_ns: cfg.period_ns(),
        path_length_m: shape.curve.length_m(),
        enhance_passes: shape.passes,
        fine_points: shape.fine_points,
    })
}

/// The inputs a job can be built from: a valid feed, finite numbers, and at
/// least two distinct points.
fn check_inputs(
    cfg: &CellConfig,
    start_m: Vector3<f64>,
    path: &[Vector3<f64>],
    feed_m_s: f64,
) -> Result<(), JobError> {
    validate::check_feed(cfg, feed_m_s)?;
    if !start_m.iter().all(|c| c.is_finite()) {
        return Err(ValidationError::NonFinite {
            at: Location::sample(0, &start_m),
        }
        .into());
    }
    if let Some((index, p)) = path
        .iter()
        .enumerate()
        .find(|(_, p)| !p.iter().all(|c| c.is_finite()))
    {
        return Err(ValidationError::NonFinite {
            at: Location::point(index, p),
        }
        .into());
    }
    let distinct = distinct_points(path);
    if path.len() < 2 || distinct < 2 {
        return Err(JobError::TooFewPoints {
            count: distinct.min(path.len()),
        });
    }
    Ok(())
}

fn distinct_points(path: &[Vector3<f64>]) -> usize {
    1 + path.windows(2).filter(|w| w[1] != w[0]).count()
}

/// Everything a job's samples follow from: the resampled curve and each
/// segment's extent.
struct Shape {
    curve: SampledPath,
    passes: u32,
    fine_points: usize,
    /// Where the approach ends: the path start, or the offset point beside it.
    target: Vector3<f64>,
    approach_ticks: usize,
    /// Ticks of the ramp-in (or, offset start, of the hold), and its length [s].
    ramp_ticks: usize,
    ramp_s: f64,
    /// Grid indices of the first and last FEED sample.
    feed_first: usize,
    feed_last: usize,
    /// Ramp-out: from this arc length [m], over `out_s` [s] in `out_ticks` ticks.
    out_from_m: f64,
    out_s: f64,
    out_ticks: usize,
    total: usize,
}

impl Shape {
    fn of(
        cfg: &CellConfig,
        start_m: Vector3<f64>,
        path: &[Vector3<f64>],
        feed_m_s: f64,
        opts: JobOptions,
        passes: Option<u32>,
    ) -> Result<Shape, JobError> {
        let s = &cfg.supervisor;
        let period_s = cfg.period_s();
        let step_m = feed_m_s * period_s;
        check_estimate(cfg, start_m, path, step_m)?;
        let (curve, passes, fine_points) = resample(path, step_m, passes)?;
        let length_m = curve.length_m();

        // Ramps: an even number of ticks, so V T_r / 2 is a whole number of steps.
        let ramp_ticks = (((s.ramp_s / period_s) / 2.0).round() as usize).max(1) * 2;
        let ramp_s = ramp_ticks as f64 * period_s;
        let ramp_m = feed_m_s * ramp_s / 2.0;
        let last_full = curve.samples().len() - 2; // the last sample R from its predecessor
        let feed_first = if opts.offset_start { 0 } else { ramp_ticks / 2 };
        let feed_last = (((length_m - ramp_m) / step_m).floor().max(0.0) as usize).min(last_full);
        if feed_last <= feed_first {
            let needed_m = if opts.offset_start {
                ramp_m
            } else {
                2.0 * ramp_m
            } + 2.0 * step_m;
            return Err(JobError::PathTooShort {
                length_m,
                needed_m,
                feed_m_s,
            });
        }

        let (target, approach_ticks) = approach(cfg, &curve, start_m, opts);
        // Ramp-out over what is left, D' in [V T_r / 2, V T_r / 2 + R): T' = 2 D' / V.
        let out_from_m = feed_last as f64 * step_m;
        let out_s = 2.0 * (length_m - out_from_m) / feed_m_s;
        let out_ticks = ((out_s / period_s) - 1e-9).ceil().max(1.0) as usize;
        // Exact size: approach, ramp-in or hold, feed, ramp-out.
        let total = approach_ticks + ramp_ticks + (feed_last + 1 - feed_first) + out_ticks;
        if total > MAX_JOB_SAMPLES {
            return Err(JobError::TooLong {
                samples: total as f64,
            });
        }
        Ok(Shape {
            curve,
            passes,
            fine_points,
            target,
            approach_ticks,
            ramp_ticks,
            ramp_s,
            feed_first,
            feed_last,
            out_from_m,
            out_s,
            out_ticks,
            total,
        })
    }
}

/// Refuses before allocating: the enhanced curve is close to the input
/// polyline's length (a few percent longer at most on sensible data).
fn check_estimate(
    cfg: &CellConfig,
    start_m: Vector3<f64>,
    path: &[Vector3<f64>],
    step_m: f64,
) -> Result<(), JobError> {
    let s = &cfg.supervisor;
    let period_s = cfg.period_s();
    let polyline_m: f64 = path.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    let approach_m = (path[0] - start_m).norm() + s.offset_start_m;
    let estimate = 1.5 * polyline_m / step_m
        + approach_m / (s.approach_speed_m_s * period_s)
        + 4.0 * s.ramp_s / period_s;
    if estimate.is_nan() || estimate > MAX_JOB_SAMPLES as f64 {
        return Err(JobError::TooLong { samples: estimate });
    }
    Ok(())
}

/// The path enhanced and resampled at `step_m`, with the passes the
/// enhancement applied and the points it made.
fn resample(
    path: &[Vector3<f64>],
    step_m: f64,
    passes: Option<u32>,
) -> Result<(SampledPath, u32, usize), JobError> {
    let passes = passes.unwrap_or_else(|| trajectory::passes_for(path, step_m));
    let fine = trajectory::enhance(path, passes);
    let fine_points = fine.len();
    // What enhance applied (it stops short of MAX_FINE_POINTS): N - 1 grew by 2^k.
    let passes = ((fine_points - 1) / (path.len() - 1)).trailing_zeros();
    let curve = SampledPath::new(&fine, step_m).ok_or(JobError::TooFewPoints {
        count: distinct_points(path),
    })?;
    Ok((curve, passes, fine_points))
}

/// Where the approach from `start_m` ends, and its ticks.
fn approach(
    cfg: &CellConfig,
    curve: &SampledPath,
    start_m: Vector3<f64>,
    opts: JobOptions,
) -> (Vector3<f64>, usize) {
    let s = &cfg.supervisor;
    let first = curve.samples()[0];
    let target = if opts.offset_start {
        first + offset_direction(curve) * s.offset_start_m
    } else {
        first
    };
    let dist = (target - start_m).norm();
    let approach_ticks = if dist > 1e-12 {
        (dist / (s.approach_speed_m_s * cfg.period_s()))
            .ceil()
            .max(1.0) as usize
    } else {
        0
    };
    (target, approach_ticks)
}

/// The task-space samples of a job, segment by segment.
struct Builder {
    tasks: Vec<ReferenceSample>,
    segments: Vec<(Segment, Range<usize>)>,
}

impl Builder {
    fn with_capacity(total: usize) -> Builder {
        Builder {
            tasks: Vec::with_capacity(total),
            segments: Vec::new(),
        }
    }

    /// Appends the samples `fill` pushes as one segment of `kind`.
    fn segment(
        &mut self,
        kind: Segment,
        fill: impl FnOnce(&mut Vec<ReferenceSample>),
    ) -> Range<usize> {
        let start = self.tasks.len();
        fill(&mut self.tasks);
        let range = start..self.tasks.len();
        self.segments.push((kind, range.clone()));
        range
    }

    /// Rest to rest from `start_m` to the target (absent when already there).
    fn approach(&mut self, shape: &Shape, start_m: Vector3<f64>, period_s: f64) {
        let ticks = shape.approach_ticks;
        if ticks == 0 {
            return;
        }
        let d = shape.target - start_m;
        let dur = ticks as f64 * period_s;
        self.segment(Segment::Approach, |tasks| {
            for k in 0..ticks {
                let (p, dp, ddp) = smoothstep(k as f64 / ticks as f64);
                tasks.push(task(
                    start_m + d * p,
                    d * (dp / dur),
                    d * (ddp / (dur * dur)),
                    Segment::Approach,
                ));
            }
        });
    }

    /// Offset start: at rest at the offset point.
    fn hold(&mut self, shape: &Shape) {
        self.segment(Segment::Hold, |tasks| {
            for _ in 0..shape.ramp_ticks {
                tasks.push(task(
                    shape.target,
                    Vector3::zeros(),
                    Vector3::zeros(),
                    Segment::Hold,
                ));
            }
        });
    }

    /// From rest to the feed along the path.
    fn ramp_in(&mut self, shape: &Shape, feed_m_s: f64) {
        let (ticks, ramp_s, curve) = (shape.ramp_ticks, shape.ramp_s, &shape.curve);
        self.segment(Segment::RampIn, |tasks| {
            for k in 0..ticks {
                let u = k as f64 / ticks as f64;
                let (sv, dsv, _) = smoothstep(u);
                let arc = feed_m_s * ramp_s * smoothstep_integral(u);
                let (v, a) = curve.derivatives_at(arc, feed_m_s * sv, feed_m_s / ramp_s * dsv);
                let x = if k == 0 {
                    curve.samples()[0]
                } else {
                    curve.position_at(arc)
                };
                tasks.push(task(x, v, a, Segment::RampIn));
            }
        });
    }

    /// The paper's constant-speed samples; returns their sample range.
    fn feed(&mut self, shape: &Shape, feed_m_s: f64) -> Range<usize> {
        self.segment(Segment::Feed, |tasks| {
            for (g, x) in shape
                .curve
                .samples()
                .iter()
                .enumerate()
                .take(shape.feed_last + 1)
                .skip(shape.feed_first)
            {
                let (v, a) = shape.curve.derivatives(g, feed_m_s);
                tasks.push(task(*x, v, a, Segment::Feed));
            }
        })
    }

    /// From the feed to rest at the curve's end.
    fn ramp_out(&mut self, shape: &Shape, feed_m_s: f64, period_s: f64) {
        let (ticks, out_s, curve) = (shape.out_ticks, shape.out_s, &shape.curve);
        let grid = curve.samples();
        let end = grid[grid.len() - 1];
        self.segment(Segment::RampOut, |tasks| {
            for k in 1..=ticks {
                if k == ticks {
                    tasks.push(task(
                        end,
                        Vector3::zeros(),
                        Vector3::zeros(),
                        Segment::RampOut,
                    ));
                    break;
                }
                let u = (k as f64 * period_s / out_s).min(1.0);
                let (sv, dsv, _) = smoothstep(u);
                let arc = shape.out_from_m + feed_m_s * out_s * (u - smoothstep_integral(u));
                let (v, a) =
                    curve.derivatives_at(arc, feed_m_s * (1.0 - sv), -feed_m_s / out_s * dsv);
                tasks.push(task(curve.position_at(arc), v, a, Segment::RampOut));
            }
        });
    }
}

/// Unit vector perpendicular to the initial tangent for the offset start:
/// towards the centre of curvature where the path bends (radius below 1 m),
/// else horizontal (or along x when the path starts vertically).
fn offset_direction(curve: &SampledPath) -> Vector3<f64> {
    let (t, k) = curve.frame(0);
    if k.norm() > 1.0 {
        return k.normalize();
    }
    let side = t.cross(&Vector3::z());
    let side = if side.norm() > 1e-6 {
        side
    } else {
        t.cross(&Vector3::x())
    };
    side.normalize()
}

/// Fills index, time and the joint references of every sample from its task
/// space part, in parallel chunks on long jobs; the first failing sample
/// (lowest index) is reported. Sets the job's first and last flags.
fn joint_references(
    delta: &Delta,
    cfg: &CellConfig,
    samples: &mut [ReferenceSample],
    opts: JobOptions,
) -> Result<(), JobError> {
    let period_ns = cfg.period_ns();
    let n_gear = cfg.motor.gear_ratio;
    let fill = |offset: usize, out: &mut [ReferenceSample]| -> Result<(), ValidationError> {
        for (k, s) in out.iter_mut().enumerate() {
            let index = offset + k;
            let (x, v, a) = (
                Vector3::from(s.x_m),
                Vector3::from(s.v_m_s),
                Vector3::from(s.a_m_s2),
            );
            let at = Location::sample(index, &x);
            let kin = |source: KinematicsError| ValidationError::Kinematics { at, source };
            let theta = delta.inverse(&x).map_err(kin)?;
            let j = delta.jacobian(&theta, &x).map_err(kin)?;
            let singular = KinematicsError::Singular {
                kind: Singularity::Direct,
                inverse_condition: 0.0,
            };
            let j_inv = j.try_inverse().ok_or_else(|| kin(singular))?;
            let dtheta = j_inv * v;
            let h = delta.bias_acceleration(&theta, &dtheta, &x).map_err(kin)?;
            let ddtheta = j_inv * (a - h);
            s.index = index as u64;
            s.time_ns = index as u64 * period_ns;
            s.q_rad = (theta * n_gear).into();
            s.dq_rad_s = (dtheta * n_gear).into();
            s.ddq_rad_s2 = (ddtheta * n_gear).into();
        }
        Ok(())
    };
    let threads = if samples.len() >= 20_000 {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
    } else {
        1
    };
    if threads <= 1 {
        fill(0, samples)?;
    } else {
        let chunk = samples.len().div_ceil(threads);
        let results: Vec<Result<(), ValidationError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = samples
                .chunks_mut(chunk)
                .enumerate()
                .map(|(c, out)| {
                    let fill = &fill;
                    scope.spawn(move || fill(c * chunk, out))
                })
                .collect();
            // fill has no panicking path on data; a panic is a bug and is passed on.
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        // Chunks are in index order: the first error is the lowest index.
        if let Some(e) = results.into_iter().find_map(Result::err) {
            return Err(e.into());
        }
    }
    if let Some(first) = samples.first_mut() {
        first.flags |= ref_flags::FIRST;
        if opts.reset_plant {
            first.flags |= ref_flags::RESET;
        }
    }
    if let Some(last) = samples.last_mut() {
        last.flags |= ref_flags::LAST;
    }
    Ok(())
}

/// Everything before motion, in order: the feed, every input point, the job's
/// construction, every sample. On success the job and the peaks it needs.
pub fn plan_job(
    delta: &Delta,
    cfg: &CellConfig,
    start_m: Vector3<f64>,
    path: &[Vector3<f64>],
    feed_m_s: f64,
    opts: JobOptions,
) -> Result<(Job, Margins), JobError> {
    validate::check_feed(cfg, feed_m_s)?;
    validate::check_points(cfg, delta, path)?;
    let job = build_job(delta, cfg, start_m, path, feed_m_s, opts)?;
    let margins = validate::check_samples(cfg, delta, &job.samples)?;
    Ok((job, margins))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn cfg() -> CellConfig {
        CellConfig::parse(
            include_str!("../../../config/cell.toml"),
            Path::new("cell.toml"),
        )
        .unwrap()
    }

    fn setup() -> (CellConfig, Delta, Vector3<f64>, Vec<Vector3<f64>>) {
        let c = cfg();
        let d = Delta::new(&c.geometry);
        let home = Vector3::from(c.geometry.home_m);
        // 1.5 turns of the default spiral's radius and pitch: the default job's
        // shape at half the length, to keep debug-build tests quick.
        let s = &c.supervisor;
        let pitch_m = s.spiral_height_m / s.spiral_turns;
        let path = trajectory::spiral(
            Vector3::from(s.spiral_center_m),
            s.spiral_radius_m,
            1.5 * pitch_m,
            1.5,
            97,
        );
        (c, d, home, path)
    }

    fn v3(a: [f64; 3]) -> Vector3<f64> {
        Vector3::from(a)
    }

    #[test]
    fn default_job_structure() {
        let (c, d, home, path) = setup();
        let job = build_job(&d, &c, home, &path, 0.08, JobOptions::default()).unwrap();
        let n = job.samples.len();
        let kinds: Vec<Segment> = job.segments.iter().map(|(k, _)| *k).collect();
        assert_eq!(
            kinds,
            [
                Segment::Approach,
                Segment::RampIn,
                Segment::Feed,
                Segment::RampOut
            ]
        );
        assert_eq!(job.segments.last().unwrap().1.end, n);
        for (i, s) in job.samples.iter().enumerate() {
            assert_eq!(s.index, i as u64);
            assert_eq!(s.time_ns, i as u64 * 50_000);
            assert_eq!(
                s.flags & ref_flags::CONTOUR != 0,
                job.contour.contains(&i),
                "{i}"
            );
            assert_eq!(
                s.flags & ref_flags::CONTOUR != 0,
                s.segment == Segment::Feed.code()
            );
        }
        assert_eq!(
            job.samples[0].flags & (ref_flags::FIRST | ref_flags::RESET),
            ref_flags::FIRST
        );
        assert_eq!(job.samples[n - 1].flags & ref_flags::LAST, ref_flags::LAST);
        assert_eq!(
            job.samples
                .iter()
                .filter(|s| s.flags & ref_flags::LAST != 0)
                .count(),
            1
        );
        assert_eq!(job.samples[0].x_m, <[f64; 3]>::from(home));
        assert_eq!(
            job.samples[n - 1].x_m,
            <[f64; 3]>::from(*path.last().unwrap())
        );
        assert_eq!(job.samples[n - 1].v_m_s, [0.0; 3]);
        assert_eq!(job.contour_m.len(), job.contour.len());
        assert_eq!(job.contour_m[0], job.samples[job.contour.start].x_m);
        // The ramp-in starts exactly at the first path point.
        let ramp = job.segment(Segment::RampIn).unwrap();
        assert_eq!(job.samples[ramp.start].x_m, <[f64; 3]>::from(path[0]));
        // 1.5 turns of 10 mm radius rising 10 mm: 94.8 mm.
        assert!(
            (job.path_length_m - 0.09478).abs() < 1e-4,
            "{}",
            job.path_length_m
        );
        let reset = build_job(
            &d,
            &c,
            home,
            &path,
            0.08,
            JobOptions {
                reset_plant: true,
                ..Default::default()
            },
        )
        .unwrap();
        assert_ne!(reset.samples[0].flags & ref_flags::RESET, 0);
    }

    #[test]
    fn feed_section_is_r_apart_at_the_feed() {
        let (c, d, home, path) = setup();
        let feed = 0.08;
        let job = build_job(&d, &c, home, &path, feed, JobOptions::default()).unwrap();
        let r = feed * c.period_s();
        for w in job.contour_m.windows(2) {
            let dist = (v3(w[1]) - v3(w[0])).norm();
            assert!(((dist - r) / r).abs() < 1e-9, "{dist}");
        }
        for s in &job.samples[job.contour.clone()] {
            let v = v3(s.v_m_s);
            assert!(((v.norm() - feed) / feed).abs() < 1e-12, "{}", v.norm());
            assert!(v.dot(&v3(s.a_m_s2)).abs() < 1e-9);
        }
    }

    #[test]
    fn no_step_in_position_or_velocity() {
        let (c, d, home, path) = setup();
        let feed = 0.08;
        let period = c.period_s();
        let job = build_job(&d, &c, home, &path, feed, JobOptions::default()).unwrap();
        let approach_peak = 1.875 * c.supervisor.approach_speed_m_s;
        let max_step = feed.max(approach_peak) * period * (1.0 + 1e-6);
        // Largest acceleration anywhere, to bound velocity steps per tick.
        let a_max = job
            .samples
            .iter()
            .map(|s| v3(s.a_m_s2).norm())
            .fold(0.0, f64::max);
        for (i, w) in job.samples.windows(2).enumerate() {
            let dx = (v3(w[1].x_m) - v3(w[0].x_m)).norm();
            assert!(
                dx <= max_step,
                "position step {dx} at {i} (segments {} -> {})",
                w[0].segment,
                w[1].segment
            );
            let dv = (v3(w[1].v_m_s) - v3(w[0].v_m_s)).norm();
            assert!(
                dv <= a_max * period * 1.05 + 1e-9,
                "velocity step {dv} at {i} (segments {} -> {})",
                w[0].segment,
                w[1].segment
            );
            // The velocity reference matches the positions (trapezoidal rule).
            let mid = (v3(w[0].v_m_s) + v3(w[1].v_m_s)) * 0.5 * period;
            assert!(
                (v3(w[1].x_m) - v3(w[0].x_m) - mid).norm() < 2e-3 * feed * period + 1e-12,
                "v vs x at {i}"
            );
        }
        assert!(a_max < 10.0, "{a_max}");
        // Joint references agree with their own finite differences.
        for i in (1..job.samples.len() - 1).step_by(37) {
            let (p, s, n) = (&job.samples[i - 1], &job.samples[i], &job.samples[i + 1]);
            // The tangent's fine-scale ripple (a few 1e-4 rad) bounds the agreement.
            let scale = 1.0 + v3(s.dq_rad_s).amax();
            for k in 0..3 {
                let fd = (n.q_rad[k] - p.q_rad[k]) / (2.0 * period);
                assert!(
                    (fd - s.dq_rad_s[k]).abs() < 5e-3 * scale,
                    "dq at {i}: {fd} vs {}",
                    s.dq_rad_s[k]
                );
            }
        }
    }

    #[test]
    fn offset_start_jumps_onto_the_path_at_full_feed() {
        let (c, d, home, path) = setup();
        let feed = 0.08;
        let job = build_job(
            &d,
            &c,
            home,
            &path,
            feed,
            JobOptions {
                offset_start: true,
                reset_plant: false,
            },
        )
        .unwrap();
        let kinds: Vec<Segment> = job.segments.iter().map(|(k, _)| *k).collect();
        assert_eq!(
            kinds,
            [
                Segment::Approach,
                Segment::Hold,
                Segment::Feed,
                Segment::RampOut
            ]
        );
        let first = &job.samples[job.contour.start];
        let before = &job.samples[job.contour.start - 1];
        assert_eq!(first.x_m, <[f64; 3]>::from(path[0]));
        assert!(((v3(first.v_m_s).norm() - feed) / feed).abs() < 1e-12);
        assert_eq!(before.v_m_s, [0.0; 3]);
        let off = v3(before.x_m) - path[0];
        assert!((off.norm() - c.supervisor.offset_start_m).abs() < 1e-12);
        assert!(
            off.dot(&v3(first.v_m_s)).abs() < 1e-9 * feed,
            "offset not perpendicular"
        );
    }

    #[test]
    fn derivative_magnitude_is_the_feed_for_several_feeds() {
        let (c, d, home, path) = setup();
        for feed in [0.04, 0.08, 0.3] {
            let job = build_job(&d, &c, home, &path, feed, JobOptions::default()).unwrap();
            for s in &job.samples[job.contour.clone()] {
                assert!(((v3(s.v_m_s).norm() - feed) / feed).abs() < 1e-12);
            }
            // Ramp-out ends at rest at the end, within one step of the profile.
            let out = job.segment(Segment::RampOut).unwrap();
            let t_out = out.len() as f64 * c.period_s();
            assert!(
                (t_out - c.supervisor.ramp_s).abs()
                    < 2.0 * c.period_s() + 2.0 * feed * c.period_s() / feed,
                "{t_out}"
            );
        }
    }

    #[test]
    fn bad_inputs_are_refused_not_panicked_on() {
        let (c, d, home, path) = setup();
        let o = JobOptions::default();
        for feed in [0.0, -0.08, f64::NAN, 1.0] {
            assert!(
                matches!(
                    build_job(&d, &c, home, &path, feed, o),
                    Err(JobError::Invalid(_))
                ),
                "{feed}"
            );
        }
        assert!(matches!(
            build_job(&d, &c, home, &[], 0.08, o),
            Err(JobError::TooFewPoints { .. })
        ));
        assert!(matches!(
            build_job(&d, &c, home, &[path[0]; 5], 0.08, o),
            Err(JobError::TooFewPoints { .. })
        ));
        let short = [path[0], path[0] + Vector3::new(0.001, 0.0, 0.0)];
        let e = build_job(&d, &c, home, &short, 0.08, o).unwrap_err();
        assert!(matches!(e, JobError::PathTooShort { .. }), "{e}");
        let mut nan = path.clone();
        nan[3].y = f64::NAN;
        let e = build_job(&d, &c, home, &nan, 0.08, o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("point 3"), "{e}");
        let e = build_job(
            &d,
            &c,
            Vector3::new(f64::INFINITY, 0.0, 0.0),
            &path,
            0.08,
            o,
        )
        .unwrap_err();
        assert!(matches!(
            e,
            JobError::Invalid(ValidationError::NonFinite { .. })
        ));
        // A huge, slow job is refused before anything is allocated.
        let e = build_job(&d, &c, home, &path, 1e-7, o).unwrap_err();
        assert!(matches!(e, JobError::TooLong { .. }), "{e}");
    }

    #[test]
    fn unreachable_sample_is_refused_with_its_index() {
        let (c, d, home, _) = setup();
        // A straight path that leaves the workspace below.
        let path: Vec<_> = (0..50)
            .map(|i| Vector3::new(0.0, 0.0, -0.055 - 0.002 * i as f64))
            .collect();
        let e = build_job(&d, &c, home, &path, 0.08, JobOptions::default()).unwrap_err();
        let JobError::Invalid(ValidationError::Kinematics { at, .. }) = &e else {
            panic!("{e}")
        };
        assert_eq!(at.subject, validate::Subject::Sample);
        assert!(at.index > 0 && at.x_m[2] < -0.06, "{e}");
        assert!(e.to_string().contains(&format!("sample {}", at.index)));
        let e = plan_job(&d, &c, home, &path, 0.08, JobOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("point "), "{e}");
    }

    #[test]
    fn default_job_passes_validation() {
        let (c, d, home, path) = setup();
        let (job, m) = plan_job(&d, &c, home, &path, 0.08, JobOptions::default()).unwrap();
        assert!(m.min_inverse_condition >= c.supervisor.min_inverse_condition);
        assert!(
            m.peak_current_a
                .iter()
                .all(|&i| i > 0.0 && i < m.current_limit_a),
            "{m:?}"
        );
        assert!(
            job.duration_s() > 1.5 && job.duration_s() < 3.5,
            "{}",
            job.duration_s()
        );
        let (_, m) = plan_job(
            &d,
            &c,
            home,
            &path,
            0.08,
            JobOptions {
                offset_start: true,
                reset_plant: true,
            },
        )
        .unwrap();
        assert!(m.min_inverse_condition >= c.supervisor.min_inverse_condition);
    }

    #[test]
    fn validation_refuses_excess_current() {
        let (mut c, d, home, path) = setup();
        c.drive.peak_current_a = 0.01;
        let e = plan_job(&d, &c, home, &path, 0.08, JobOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("sample 0") && e.contains("estimated"), "{e}");
    }

    #[test]
    fn shipped_point_sets_plan_at_the_default_feed() {
        use crate::points::{load_points, Units};
        let (c, d, home, _) = setup();
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paths");
        for name in [
            "helix.csv",
            "figure8.txt",
            "trefoil.csv",
            "rounded_square.csv",
        ] {
            let units = if name.ends_with(".txt") {
                Units::Millimetres
            } else {
                Units::Metres
            };
            let set = load_points(&dir.join(name), units).unwrap();
            let (job, m) = plan_job(
                &d,
                &c,
                home,
                &set.points,
                c.supervisor.feed_m_s,
                JobOptions::default(),
            )
            .unwrap_or_else(|e| panic!("{name}: {e}"));
            let a_max = job
                .samples
                .iter()
                .map(|s| v3(s.a_m_s2).norm())
                .fold(0.0, f64::max);
            println!(
                "{name}: {} points, {:.1} mm, {} samples ({:.2} s), {} passes, a_max {a_max:.2} m/s^2, 1/cond >= {:.3}, peak current {:.3} A",
                set.points.len(),
                job.path_length_m * 1e3,
                job.samples.len(),
                job.duration_s(),
                job.enhance_passes,
                m.min_inverse_condition,
                m.peak_current_a.iter().fold(0.0f64, |a, &b| a.max(b))
            );
        }
    }
}
