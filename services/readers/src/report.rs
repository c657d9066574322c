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
use crate::read::{for_each_message, load, ReadInfo, Schemas};
use anyhow::{bail, Result};
use cell_shared::channels::{self, tm_flags, Law, TelemetryBlock, TELEMETRY_BLOCK};
use cell_shared::contour::contour_stats;
use cell_shared::schema::Payload;
use serde::{Deserialize, Serialize};
use serde_json::Value;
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
        segment_label(&controller_name(self.law), self.job_id)
    }
}

/// A segment's name in plots and text: its law, and its job if any.
fn segment_label(controller: &str, job_id: u64) -> String {
    if job_id == 0 {
        controller.to_string()
    } else {
        format!("{controller} job {job_id}")
    }
}

/// What `cellctl report` says of a recording (`--json` prints it as is).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub file: String,
    /// Why reading stopped early (a file cut short by a crash).
    pub truncated: Option<String>,
    pub messages: u64,
    pub channels: Vec<ChannelReport>,
    /// `None` without a telemetry message.
    pub telemetry: Option<TelemetryReport>,
    pub segments: Vec<SegmentReport>,
    pub timing: Option<TimingReport>,
    /// The logger's own metadata record, each value as the JSON it wrote.
    pub logger: Option<Value>,
    /// Paths of the plots written.
    pub plots: Vec<String>,
    pub plot_errors: Vec<String>,
}

/// One channel of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelReport {
    pub channel: String,
    pub messages: u64,
    pub bytes: u64,
    /// What the logger missed, in `lost_unit`; `None` where neither the
    /// logger's counts nor the file can tell.
    pub lost: Option<u64>,
    pub lost_unit: Option<String>,
    /// "logger", "ticks in the file" or "not countable from the file".
    pub lost_source: String,
    pub upstream_lost: Option<u64>,
    pub skipped_ticks: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryReport {
    pub blocks: u64,
    pub samples: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub lost_ticks: Option<u64>,
    pub upstream_lost: Option<u64>,
    pub skipped_ticks: Option<u64>,
}

/// A stretch of one control law and one job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentReport {
    pub controller: String,
    pub law: u32,
    pub job_id: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub samples: u64,
    pub contour_samples: usize,
    pub contour: Option<ContourReport>,
}

impl SegmentReport {
    /// As the plots' legends name it: "cc job 2".
    pub fn label(&self) -> String {
        segment_label(&self.controller, self.job_id)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContourReport {
    pub samples: usize,
    pub mean_m: f64,
    pub max_m: f64,
    pub mean_um: f64,
    pub max_um: f64,
    pub convergence_s: f64,
    pub band_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimingReport {
    pub cycles: u64,
    pub period_ns: Option<Spread>,
    pub compute_ns: Option<Spread>,
    pub lateness_ns: Option<Spread>,
    pub overruns: u64,
    pub underruns: u64,
}

/// Mean, 99th percentile and maximum of a list of values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub mean: f64,
    pub p99: u32,
    pub max: u32,
}

/// The spread of a list of values (sorted in place); `None` when empty.
fn spread(v: &mut [u32]) -> Option<Spread> {
    if v.is_empty() {
        return None;
    }
    let mean = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
    let k = ((v.len() - 1) as f64 * 0.99).round() as usize;
    let (_, p99, _) = v.select_nth_unstable(k);
    let p99 = *p99;
    let max = v.iter().copied().max().unwrap_or(0);
    Some(Spread { mean, p99, max })
}

fn decode_block(data: &[u8]) -> Option<TelemetryBlock> {
    if data.len() != core::mem::size_of::<TelemetryBlock>() {
        return None;
    }
    // SAFETY: the length matches and TelemetryBlock is plain #[repr(C)] data for
    // which every bit pattern is valid; read_unaligned copes with any alignment.
    Some(unsafe { std::ptr::read_unaligned(data.as_ptr() as *const TelemetryBlock) })
}

/// Messages and bytes of a channel, and its gaps where the contract knows it.
type Tally = (u64, u64, Option<GapCounter>);

/// What one pass over a file gathers.
struct Scan {
    per_channel: BTreeMap<String, Tally>,
    segments: Vec<Segment>,
    blocks: u64,
    samples: u64,
    period: Vec<u32>,
    compute: Vec<u32>,
    lateness: Vec<u32>,
    overruns: u64,
    underruns: u64,
    reference: Thin<[f64; 3]>,
    currents: Thin<(f64, [f64; 3])>,
    first_s: f64,
    last_s: f64,
}

impl Scan {
    fn new() -> Scan {
        Scan {
            per_channel: BTreeMap::new(),
            segments: Vec::new(),
            blocks: 0,
            samples: 0,
            period: Vec::new(),
            compute: Vec::new(),
            lateness: Vec::new(),
            overruns: 0,
            underruns: 0,
            reference: Thin::new(PLOT_POINTS),
            currents: Thin::new(PLOT_POINTS),
            first_s: f64::INFINITY,
            last_s: f64::NEG_INFINITY,
        }
    }

    /// Takes in one telemetry block.
    fn block(&mut self, b: &TelemetryBlock) {
        self.blocks += 1;
        for s in &b.samples[..(b.count as usize).min(TELEMETRY_BLOCK)] {
            self.samples += 1;
            let t = s.time_ns as f64 * 1e-9;
            self.first_s = self.first_s.min(t);
            self.last_s = self.last_s.max(t);
            let same = self
                .segments
                .last()
                .is_some_and(|g| g.law == s.law && g.job_id == s.job_id);
            if !same {
                self.segments.push(Segment {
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
            let g = self.segments.last_mut().expect("pushed above");
            g.end_s = t;
            g.samples += 1;
            g.path.push(s.x_m);
            if s.flags & tm_flags::CONTOUR != 0 {
                g.t_s.push(t);
                g.e_m.push(s.contour_error_m);
            }
            self.reference.push(s.x_ref_m);
            self.currents.push((t, s.iq_a));
            if s.period_ns > 0 {
                self.period.push(s.period_ns);
            }
            self.compute.push(s.compute_ns);
            self.lateness.push(s.lateness_ns);
            self.overruns += u64::from(s.flags & tm_flags::OVERRUN != 0);
            self.underruns += u64::from(s.flags & tm_flags::UNDERRUN != 0);
        }
    }

    fn telemetry_gaps(&self) -> Option<&GapCounter> {
        self.per_channel
            .get(channels::TELEMETRY.name)
            .and_then(|c| c.2.as_ref())
    }
}

/// Reads a recording and returns its statistics; with `out_dir`, also writes
/// `path_3d.png`, `contour_error.png`, `currents.png` and `period_hist.png`
/// there (their paths are listed under `plots`).
pub fn report(file: &Path, out_dir: Option<&Path>) -> Result<Report> {
    let buf = load(file)?;
    let contract: BTreeMap<&str, channels::ChannelInfo> =
        channels::all().into_iter().map(|c| (c.name, c)).collect();
    let mut schemas = Schemas::default();
    let mut scan = Scan::new();
    let info = for_each_message(&buf, |m| {
        let topic = m.channel.topic.as_str();
        let entry = scan
            .per_channel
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
        scan.block(&b);
        Ok(())
    })?;
    // Channels that carried no message are still listed (from the summary).
    if let Ok(Some(summary)) = mcap::Summary::read(&buf) {
        for c in summary.channels.values() {
            scan.per_channel.entry(c.topic.clone()).or_insert_with(|| {
                (
                    0,
                    0,
                    contract.get(c.topic.as_str()).map(GapCounter::for_channel),
                )
            });
        }
    }
    let (plots, plot_errors) = match out_dir {
        Some(dir) => plot(&scan, file, dir),
        None => (Vec::new(), Vec::new()),
    };
    Ok(Report {
        file: file.display().to_string(),
        truncated: info.truncated.clone(),
        messages: info.messages,
        channels: channel_reports(&scan, &info),
        telemetry: telemetry_report(&scan),
        segments: scan.segments.iter().map(segment_report).collect(),
        timing: timing_report(&mut scan),
        logger: logger_metadata(&info),
        plots,
        plot_errors,
    })
}

/// Each channel's counts. The logger's own counts (written when it finished)
/// know about overflows; a file cut short has only the recount from ticks.
fn channel_reports(scan: &Scan, info: &ReadInfo) -> Vec<ChannelReport> {
    let logged: BTreeMap<String, Value> = info
        .metadata
        .get("cell-logger")
        .and_then(|m| m.get("channels"))
        .and_then(|c| serde_json::from_str::<Vec<Value>>(c).ok())
        .unwrap_or_default()
        .into_iter()
        .filter_map(|c| Some((c["channel"].as_str()?.to_string(), c)))
        .collect();
    scan.per_channel
        .iter()
        .map(|(name, (n, bytes, g))| {
            let recount = g.as_ref().filter(|g| g.exact());
            let (lost, lost_unit, source) = match (logged.get(name), recount) {
                (Some(l), _) => (
                    l["lost"].as_u64(),
                    l["lost_unit"].as_str().map(str::to_string),
                    "logger",
                ),
                (None, Some(g)) => (
                    Some(g.lost),
                    Some(g.unit().to_string()),
                    "ticks in the file",
                ),
                (None, None) => (None, None, "not countable from the file"),
            };
            ChannelReport {
                channel: name.clone(),
                messages: *n,
                bytes: info.stored_bytes.get(name).copied().unwrap_or(*bytes),
                lost,
                lost_unit,
                lost_source: source.to_string(),
                upstream_lost: g.as_ref().map(|g| g.upstream_lost),
                skipped_ticks: g.as_ref().map(|g| g.skipped),
            }
        })
        .collect()
}

fn telemetry_report(scan: &Scan) -> Option<TelemetryReport> {
    let gaps = scan.telemetry_gaps();
    (scan.blocks > 0).then(|| TelemetryReport {
        blocks: scan.blocks,
        samples: scan.samples,
        start_s: scan.first_s,
        end_s: scan.last_s,
        lost_ticks: gaps.map(|g| g.lost),
        upstream_lost: gaps.map(|g| g.upstream_lost),
        skipped_ticks: gaps.map(|g| g.skipped),
    })
}

fn segment_report(g: &Segment) -> SegmentReport {
    let contour = contour_stats(&g.t_s, &g.e_m).map(|c| ContourReport {
        samples: c.samples,
        mean_m: c.mean_m,
        max_m: c.max_m,
        mean_um: c.mean_m * 1e6,
        max_um: c.max_m * 1e6,
        convergence_s: c.convergence_s,
        band_m: c.band_m,
    });
    SegmentReport {
        controller: controller_name(g.law),
        law: g.law,
        job_id: g.job_id,
        start_s: g.start_s,
        end_s: g.end_s,
        samples: g.samples,
        contour_samples: g.e_m.len(),
        contour,
    }
}

/// Sorts the timing series in place: call it after the plots.
fn timing_report(scan: &mut Scan) -> Option<TimingReport> {
    (scan.samples > 0).then(|| TimingReport {
        cycles: scan.samples,
        period_ns: spread(&mut scan.period),
        compute_ns: spread(&mut scan.compute),
        lateness_ns: spread(&mut scan.lateness),
        overruns: scan.overruns,
        underruns: scan.underruns,
    })
}

/// The logger's metadata record, each value read back as the JSON it wrote
/// (a string where it is none).
fn logger_metadata(info: &ReadInfo) -> Option<Value> {
    info.metadata.get("cell-logger").map(|m| {
        Value::Object(
            m.iter()
                .map(|(k, s)| {
                    let v = serde_json::from_str(s).unwrap_or_else(|_| Value::String(s.clone()));
                    (k.clone(), v)
                })
                .collect(),
        )
    })
}

/// Writes the four plots into `dir`: the paths written and what failed.
fn plot(scan: &Scan, file: &Path, dir: &Path) -> (Vec<String>, Vec<String>) {
    let mut written = Vec::new();
    let mut errors = Vec::new();
    if scan.samples == 0 {
        errors.push(format!("no {} samples to plot", channels::TELEMETRY.name));
        return (written, errors);
    }
    let mut try_plot = |name: &str, r: Result<()>| match r {
        Ok(()) => written.push(dir.join(name).display().to_string()),
        Err(e) => errors.push(format!("{name}: {e:#}")),
    };
    let title = file
        .file_name()
        .map_or(String::new(), |f| f.to_string_lossy().into_owned());
    let labels: Vec<String> = scan.segments.iter().map(Segment::label).collect();
    // At most 7 runs besides the reference: more would not be readable.
    let mut paths: Vec<(&str, &[[f64; 3]])> = vec![("reference", scan.reference.v.as_slice())];
    paths.extend(
        scan.segments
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
    let errs: Vec<(&str, &[f64], &[f64])> = scan
        .segments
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
    let t: Vec<f64> = scan.currents.v.iter().map(|c| c.0).collect();
    let iq: Vec<Vec<f64>> = (0..3)
        .map(|j| scan.currents.v.iter().map(|c| c.1[j]).collect())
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
    let us: Vec<f64> = scan.period.iter().map(|p| *p as f64 * 1e-3).collect();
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
    (written, errors)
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
    fn timing_spread() {
        let mut v: Vec<u32> = (1..=100).collect();
        let s = spread(&mut v).unwrap();
        assert_eq!((s.mean, s.p99, s.max), (50.5, 99, 100));
        assert_eq!(spread(&mut []), None);
    }
}
