//! Jobs: start one, follow one to its summary, switch the law under one.

use crate::cli::{RunArgs, Units};
use crate::link::Link;
use crate::{output, unexpected, Failure};
use anyhow::{anyhow, bail, Context, Result};
use cell_shared::config::Law;
use cell_shared::rpc::{JobReport, Request, Response, RunRequest};
use std::time::{Duration, Instant};

/// Polls a job until it ends. `progress`: a progress bar on stderr, when
/// that is a terminal (nothing is added to a pipe or to `--json`).
/// `job_id`, or the cell's current or last job.
/// `cellctl run`: starts a job; with `--wait`, follows it to its summary.
pub(crate) fn run(link: &Link, args: RunArgs) -> Result<(), Failure> {
    if let Some(f) = args.feed {
        if !f.is_finite() || f <= 0.0 {
            return Err(anyhow!("--feed {f}: the feed must be a positive number of m/s").into());
        }
    }
    let trajectory = match &args.trajectory {
        Some(p) => Some(
            std::fs::canonicalize(p)
                .with_context(|| format!("trajectory file {}", p.display()))?
                .to_string_lossy()
                .into_owned(),
        ),
        None => None,
    };
    let req = RunRequest {
        controller: args.controller.map(|l| l.name().to_string()),
        feed_m_s: args.feed,
        trajectory,
        units_mm: matches!(args.units, Units::Mm),
        offset_start: args.offset_start,
    };
    let (job_id, samples, notes) = match link.call(&Request::Run(req))? {
        Response::Started {
            job_id,
            samples,
            notes,
        } => (job_id, samples, notes),
        Response::Error(e) => return Err(anyhow!("{e}").into()),
        other => return unexpected(other),
    };
    for n in &notes {
        eprintln!("cellctl: note: {n}");
    }
    let json = args.json;
    if !args.wait {
        if json {
            println!(
                "{}",
                serde_json::json!({"job_id": job_id, "samples": samples, "notes": notes})
            );
        } else {
            println!(
                "job {job_id} started ({samples} reference samples); `cellctl job {job_id}` shows progress"
            );
        }
        return Ok(());
    }
    let timeout = Duration::from_secs_f64(args.timeout.max(0.0));
    let report = wait_for(link, job_id, timeout, !json)?;
    output::job(&report, json)
}

/// `cellctl job [ID]`: a job's progress or summary (the last job's without
/// an id); with `wait`, its summary once it has one.
pub(crate) fn job(link: &Link, job_id: Option<u64>, wait: bool, json: bool) -> Result<(), Failure> {
    let job_id = job_or_last(link, job_id)?;
    if wait {
        return output::job(
            &wait_for(link, job_id, Duration::from_secs(900), !json)?,
            json,
        );
    }
    match link.call(&Request::Job { job_id })? {
        Response::Job(r) => output::job(&r, json),
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => unexpected(other),
    }
}

/// `cellctl switch LAW`: a hot swap, answered with the tick it took effect.
pub(crate) fn switch(link: &Link, controller: Law, json: bool) -> Result<(), Failure> {
    let controller = controller.name().to_string();
    match link.call(&Request::Switch { controller })? {
        Response::Switched { controller, tick } => {
            if json {
                println!(
                    "{}",
                    serde_json::json!({"controller": controller, "tick": tick})
                );
            } else {
                println!("switched to {controller} at tick {tick}");
            }
            Ok(())
        }
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => unexpected(other),
    }
}

pub(crate) fn job_or_last(link: &Link, job_id: Option<u64>) -> Result<u64> {
    if let Some(id) = job_id {
        return Ok(id);
    }
    match link.call(&Request::Status)? {
        Response::Status(s) if s.job_id > 0 => Ok(s.job_id),
        Response::Status(_) => bail!("no job has run on this cell yet (`cellctl run` starts one)"),
        Response::Error(e) => bail!("{e}"),
        other => bail!("unexpected answer from the supervisor: {other:?}"),
    }
}

pub(crate) fn wait_for(
    link: &Link,
    job_id: u64,
    timeout: Duration,
    progress: bool,
) -> Result<JobReport> {
    let bar = cell_lab::progress::Steps::new(&format!("job {job_id}"), 1, !progress);
    let t0 = Instant::now();
    let mut poll = Poll::default();
    loop {
        let pause = match link.call(&Request::Job { job_id })? {
            Response::Job(r) if r.finished => return Ok(r),
            Response::Job(r) => {
                bar.at(r.progress, r.total, r.state.name());
                poll.next(r.progress, r.total, Instant::now())
            }
            Response::Error(e) => bail!("{e}"),
            other => bail!("unexpected answer from the supervisor: {other:?}"),
        };
        if t0.elapsed() > timeout {
            bail!(
                "job {job_id} not done after {:.0} s (it keeps running; `cellctl abort` stops it)",
                timeout.as_secs_f64()
            );
        }
        std::thread::sleep(pause);
    }
}

/// When to ask about a running job again. Near its end every `FINE`, so
/// `--wait` returns within a few ms of it (a lockstep job can take a few
/// hundred ms in all); before, half the time its progress says is left, up
/// to `COARSE`: on two CPUs each call wakes this process and the supervisor,
/// and either preempts a loop of the cell.
#[derive(Debug, Default)]
struct Poll {
    /// The first progress seen moving, and when.
    since: Option<(u64, Instant)>,
}

impl Poll {
    const FINE: Duration = Duration::from_millis(5);
    const COARSE: Duration = Duration::from_millis(50);

    fn next(&mut self, progress: u64, total: u64, now: Instant) -> Duration {
        let Some((from, at)) = self.since.filter(|(from, _)| progress > *from) else {
            if progress > 0 && self.since.is_none() {
                self.since = Some((progress, now));
            }
            return Self::FINE;
        };
        let rate = (progress - from) as f64 / now.duration_since(at).as_secs_f64().max(1e-9);
        let left_s = total.saturating_sub(progress) as f64 / rate;
        Duration::from_secs_f64(left_s / 2.0).clamp(Self::FINE, Self::COARSE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polls_finely_until_the_job_moves_and_again_near_its_end() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut p = Poll::default();
        // Planned, not moving yet; then moving, with no rate yet.
        assert_eq!(p.next(0, 70_000, at(0)), Poll::FINE);
        assert_eq!(p.next(1_000, 70_000, at(5)), Poll::FINE);
        // 100 samples a ms: 590 ms left is far, 40 ms left is near.
        assert_eq!(p.next(11_000, 70_000, at(105)), Poll::COARSE);
        assert_eq!(p.next(66_000, 70_000, at(655)), Duration::from_millis(20));
        assert_eq!(p.next(69_900, 70_000, at(694)), Poll::FINE);
        // A stalled job is asked about finely, not given up on.
        let mut q = Poll::default();
        q.next(500, 1_000, at(0));
        assert_eq!(q.next(500, 1_000, at(100)), Poll::FINE);
    }
}
