//! The report of a recording: contour error, loop timing, losses, plots.
//!
//! Telemetry blocks are decoded into `cell_shared::channels::TelemetryBlock`
//! after checking that the recorded schema has the same type name and size, so
//! a recording of another layout is refused rather than misread.
//!
//! Segments: the recording is split wherever the control law or the job
//! changes, so that a controller switch during a run gives one segment per
//! controller, and two jobs are never mixed into one convergence figure. Contour
//! statistics (`cell_shared::contour::contour_stats`: mean and max after
//! convergence) cover the samples flagged `tm_flags::CONTOUR` of each segment.
//! Loop timing covers every recorded sample.
//!
//! Memory stays bounded on long recordings: the statistics keep what they need
//! per sample (16 bytes for contour error, 12 for timing), plot series are
//! thinned as they grow (`Thin`).

use crate::ctypes::CtypesSchema;
use crate::gaps::GapCounter;
use crate::plots;
use crate::read::{for_each_message, load, Schemas};
use anyhow::{bail, Result};
use cell_shared::channels::{self, tm_flags, Law, TelemetryBlock, TELEMETRY_BLOCK};
use cell_shared::contour::contour_stats;
use cell_shared::schema::Payload;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// Points kept per plot series.
const PLOT_POINTS: usize = 20_000;

/// A series that halves itself when it grows past twice its capacity, keeping
/// evenly spaced points of everything pushed so far.
#[derive(Debug, Clone)]
pub struct Thin<T> {
    cap: usize,
    stride: usize,
    n: usize,
    pub v: Vec<T>,
}

impl<T: Copy> Thin<T> {
    pub fn new(cap: usize) -> Self {
        Thin {
            cap: cap.max(1),
            stride: 1,
            n: 0,
            v: Vec::new(),
        }
    }
    pub fn push(&mut self, x: T) {
        if self.n.is_multiple_of(self.stride) {
            self.v.push(x);
            if self.v.len() >= 2 * self.cap {
                self.v = self.v.iter().step_by(2).copied().collect();
                self.stride *= 2;
            }
        }
        self.n += 1;
    }
}

pub fn controller_name(code: u32) -> String {
    match Law::try_from(code) {
        Ok(law) => law.name().into(),
        Err(n) => format!("law{n}"),
    }
}

struct Segment {
    law: u32,
    job_id: u64,
    start_s: f64,
    end_s: f64,
    samples: u64,
    t_s: Vec<f64>,
    e_m: Vec<f64>,
    path: Thin<[f64; 3]>,
}

impl Segment {
    fn label(&self) -> String {
        if self.job_id == 0 {
            controller_name(self.law)
        } else {
            format!("{} job {}", controller_name(self.law), self.job_id)
        }
    }
}

/// mean, p99 and max of a list of values (sorted in place).
fn summary(v: &mut [u32]) -> Value {
    if v.is_empty() {
        return Value::Null;
    }
    let mean = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
    let k = ((v.len() - 1) as f64 * 0.99).round() as usize;
    let (_, p99, _) = v.select_nth_unstable(k);
    let p99 = *p99;
    let max = v.iter().copied().max().unwrap_or(0);
    json!({ "mean": mean, "p99": p99, "max": max })
}

fn decode_block(data: &[u8]) -> Option<TelemetryBlock> {
    if data.len() != core::mem::size_of::<TelemetryBlock>() {
        return None;
    }
    // SAFETY: the length matches and TelemetryBlock is plain #[repr(C)] data for
    // which every bit pattern is valid; read_unaligned copes with any alignment.
    Some(unsafe { std::ptr::read_unaligned(data.as_ptr() as *const TelemetryBlock) })
}

/// Reads a recording and returns its statistics as JSON; with `out_dir`, also
/// writes `path_3d.png`, `contour_error.png`, `currents.png` and
/// `period_hist.png` there (their paths are listed under `plots`).
pub fn report(file: &Path, out_dir: Option<&Path>) -> Result<Value> {
    let buf = load(file)?;
    let contract: BTreeMap<&str, channels::ChannelInfo> =
        channels::all().into_iter().map(|c| (c.name, c)).collect();
    let mut schemas = Schemas::default();
    let mut per_channel: BTreeMap<String, (u64, u64, Option<GapCounter>)> = BTreeMap::new();
    let mut segments: Vec<Segment> = Vec::new();
    let mut blocks = 0u64;
    let mut samples = 0u64;
    let (mut period, mut compute, mut lateness) = (Vec::new(), Vec::new(), Vec::new());
    let (mut overruns, mut underruns) = (0u64, 0u64);
    let mut reference = Thin::<[f64; 3]>::new(PLOT_POINTS);
    let mut currents = Thin::<(f64, [f64; 3])>::new(PLOT_POINTS);
    let (mut first_s, mut last_s) = (f64::INFINITY, f64::NEG_INFINITY);

    let info = for_each_message(&buf, |m| {
        let topic = m.channel.topic.as_str();
        let entry = per_channel
            .entry(topic.to_string())
            .or_insert_with(|| (0, 0, contract.get(topic).map(GapCounter::for_channel)));
        entry.0 += 1;
        entry.1 += m.data.len() as u64;
        if let Some(g) = entry.2.as_mut() {
            // Without the receiver's overflow knowledge only exact (tick) counts
            // can be redone from the file; see `gaps`.
            g.observe(&m.data, false);
        }
        if topic != channels::TELEMETRY.name {
            return Ok(());
        }
        if let Some(s) = schemas.of(m)? {
            check_layout(s)?;
        }
        let Some(b) = decode_block(&m.data) else {
            bail!(
                "a {} message has {} bytes, not {}",
                topic,
                m.data.len(),
                core::mem::size_of::<TelemetryBlock>()
            );
        };
        blocks += 1;
        for s in &b.samples[..(b.count as usize).min(TELEMETRY_BLOCK)] {
            samples += 1;
            let t = s.time_ns as f64 * 1e-9;
            first_s = first_s.min(t);
            last_s = last_s.max(t);
            let same = segments
                .last()
                .is_some_and(|g| g.law == s.law && g.job_id == s.job_id);
            if !same {
                segments.push(Segment {
                    law: s.law,
                    job_id: s.job_id,
                    start_s: t,
                    end_s: t,
                    samples: 0,
                    t_s: Vec::new(),
                    e_m: Vec::new(),
                    path: Thin::new(PLOT_POINTS),
                });
            }
            let g = segments.last_mut().expect("pushed above");
            g.end_s = t;
            g.samples += 1;
            g.path.push(s.x_m);
            if s.flags & tm_flags::CONTOUR != 0 {
                g.t_s.push(t);
                g.e_m.push(s.contour_error_m);
            }
            reference.push(s.x_ref_m);
            currents.push((t, s.iq_a));
            if s.period_ns > 0 {
                period.push(s.period_ns);
            }
            compute.push(s.compute_ns);
            lateness.push(s.lateness_ns);
            overruns += u64::from(s.flags & tm_flags::OVERRUN != 0);
            underruns += u64::from(s.flags & tm_flags::UNDERRUN != 0);
        }
        Ok(())
    })?;

    // Channels that carried no message are still listed (from the summary).
    if let Ok(Some(summary)) = mcap::Summary::read(&buf) {
        for c in summary.channels.values() {
            per_channel.entry(c.topic.clone()).or_insert_with(|| {
                (
                    0,
                    0,
                    contract.get(c.topic.as_str()).map(GapCounter::for_channel),
                )
            });
        }
    }
    // The logger's own counts (written when it finished) know about overflows;
    // a file cut short has only the recount from ticks.
    let logged: BTreeMap<String, Value> = info
        .metadata
        .get("cell-logger")
        .and_then(|m| m.get("channels"))
        .and_then(|c| serde_json::from_str::<Vec<Value>>(c).ok())
        .unwrap_or_default()
        .into_iter()
        .filter_map(|c| Some((c["channel"].as_str()?.to_string(), c)))
        .collect();
    let channels_json: Vec<Value> = per_channel
        .iter()
        .map(|(name, (n, bytes, g))| {
            let recount = g.as_ref().filter(|g| g.exact());
            let (lost, unit, source) = match (logged.get(name), recount) {
                (Some(l), _) => (l["lost"].clone(), l["lost_unit"].clone(), "logger"),
                (None, Some(g)) => (json!(g.lost), json!(g.unit()), "ticks in the file"),
                (None, None) => (Value::Null, Value::Null, "not countable from the file"),
            };
            json!({
                "channel": name,
                "messages": n,
                "bytes": info.stored_bytes.get(name).copied().unwrap_or(*bytes),
                "lost": lost,
                "lost_unit": unit,
                "lost_source": source,
                "upstream_lost": g.as_ref().map(|g| g.upstream_lost),
                "skipped_ticks": g.as_ref().map(|g| g.skipped),
            })
        })
        .collect();
    let tm_gaps = per_channel
        .get(channels::TELEMETRY.name)
        .and_then(|c| c.2.as_ref());
    let telemetry = (blocks > 0).then(|| {
        json!({
            "blocks": blocks,
            "samples": samples,
            "start_s": first_s,
            "end_s": last_s,
            "lost_ticks": tm_gaps.map(|g| g.lost),
            "upstream_lost": tm_gaps.map(|g| g.upstream_lost),
            "skipped_ticks": tm_gaps.map(|g| g.skipped),
        })
    });
    let segments_json: Vec<Value> = segments
        .iter()
        .map(|g| {
            let contour = contour_stats(&g.t_s, &g.e_m).map(|c| {
                json!({
                    "samples": c.samples,
                    "mean_m": c.mean_m,
                    "max_m": c.max_m,
                    "mean_um": c.mean_m * 1e6,
                    "max_um": c.max_m * 1e6,
                    "convergence_s": c.convergence_s,
                    "band_m": c.band_m,
                })
            });
            json!({
                "controller": controller_name(g.law),
                "law": g.law,
                "job_id": g.job_id,
                "start_s": g.start_s,
                "end_s": g.end_s,
                "samples": g.samples,
                "contour_samples": g.e_m.len(),
                "contour": contour,
            })
        })
        .collect();
    let timing = (samples > 0).then(|| {
        json!({
            "cycles": samples,
            "period_ns": summary(&mut period),
            "compute_ns": summary(&mut compute),
            "lateness_ns": summary(&mut lateness),
            "overruns": overruns,
            "underruns": underruns,
        })
    });
    let logger = info.metadata.get("cell-logger").map(|m| {
        let mut v = json!({});
        for (k, s) in m {
            v[k] = serde_json::from_str(s).unwrap_or_else(|_| Value::String(s.clone()));
        }
        v
    });

    let mut plots_written = Vec::new();
    let mut plot_errors = Vec::new();
    if let Some(dir) = out_dir {
        if samples == 0 {
            plot_errors.push(format!("no {} samples to plot", channels::TELEMETRY.name));
        } else {
            let mut try_plot = |name: &str, r: Result<()>| match r {
                Ok(()) => plots_written.push(dir.join(name).display().to_string()),
                Err(e) => plot_errors.push(format!("{name}: {e:#}")),
            };
            let title = file
                .file_name()
                .map_or(String::new(), |f| f.to_string_lossy().into_owned());
            let labels: Vec<String> = segments.iter().map(Segment::label).collect();
            // At most 7 runs besides the reference: more would not be readable.
            let mut paths: Vec<(&str, &[[f64; 3]])> = vec![("reference", reference.v.as_slice())];
            paths.extend(
                segments
                    .iter()
                    .zip(&labels)
                    .take(7)
                    .map(|(g, l)| (l.as_str(), g.path.v.as_slice())),
            );
            try_plot(
                "path_3d.png",
                plots::path_3d(
                    &dir.join("path_3d.png"),
                    &format!("path against reference: {title}"),
                    &paths,
                ),
            );
            let errs: Vec<(&str, &[f64], &[f64])> = segments
                .iter()
                .zip(&labels)
                .filter(|(g, _)| !g.e_m.is_empty())
                .map(|(g, l)| (l.as_str(), g.t_s.as_slice(), g.e_m.as_slice()))
                .collect();
            try_plot(
                "contour_error.png",
                plots::error_vs_time(
                    &dir.join("contour_error.png"),
                    &format!("contour error: {title}"),
                    &errs,
                ),
            );
            let t: Vec<f64> = currents.v.iter().map(|c| c.0).collect();
            let iq: Vec<Vec<f64>> = (0..3)
                .map(|j| currents.v.iter().map(|c| c.1[j]).collect())
                .collect();
            let names = ["iq_a[0]", "iq_a[1]", "iq_a[2]"];
            let series: Vec<(&str, &[f64], &[f64])> = (0..3)
                .map(|j| (names[j], t.as_slice(), iq[j].as_slice()))
                .collect();
            try_plot(
                "currents.png",
                plots::lines_vs_time(
                    &dir.join("currents.png"),
                    &format!("commanded joint currents: {title}"),
                    "iq [A]",
                    &series,
                ),
            );
            let us: Vec<f64> = period.iter().map(|p| *p as f64 * 1e-3).collect();
            try_plot(
                "period_hist.png",
                plots::histogram(
                    &dir.join("period_hist.png"),
                    &format!("loop period: {title}"),
                    "period [us]",
                    &us,
                    100,
                ),
            );
        }
    }

    Ok(json!({
        "file": file.display().to_string(),
        "truncated": info.truncated,
        "messages": info.messages,
        "channels": channels_json,
        "telemetry": telemetry,
        "segments": segments_json,
        "timing": timing,
        "logger": logger,
        "plots": plots_written,
        "plot_errors": plot_errors,
    }))
}

fn check_layout(s: &CtypesSchema) -> Result<()> {
    let size = core::mem::size_of::<TelemetryBlock>();
    if s.type_name != TelemetryBlock::TYPE_NAME || s.size != size {
        bail!(
            "the recording's telemetry is {} of {} bytes; this build reads {} of {size} bytes",
            s.type_name,
            s.size,
            TelemetryBlock::TYPE_NAME
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thin_keeps_evenly_spaced_points() {
        let mut t = Thin::new(10);
        for i in 0..1000 {
            t.push(i);
        }
        assert!(t.v.len() >= 10 && t.v.len() < 20, "{}", t.v.len());
        let d = t.v[1] - t.v[0];
        assert!(t.v.windows(2).all(|w| w[1] - w[0] == d));
        assert_eq!(t.v[0], 0);
    }

    #[test]
    fn timing_summary() {
        let mut v: Vec<u32> = (1..=100).collect();
        let s = summary(&mut v);
        assert_eq!(
            (s["mean"].as_f64(), s["p99"].as_u64(), s["max"].as_u64()),
            (Some(50.5), Some(99), Some(100))
        );
        assert_eq!(summary(&mut []), Value::Null);
    }
}
