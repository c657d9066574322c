//! How cellctl prints: a human table by default, one JSON object with `--json`.

use crate::Failure;
use cell_readers::report::{Report, Spread};
use cell_shared::channels;
use cell_shared::ipc::LiveService;
use cell_shared::rpc::{CellStatus, JobReport, JobSummary, LoopInfo};
use serde_json::json;

type Out = Result<(), Failure>;

pub fn status(s: &CellStatus, as_json: bool) -> Out {
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(s).map_err(anyhow::Error::from)?
        );
        return Ok(());
    }
    print_state(s);
    print_hal(s);
    print_loops(s);
    print_liveness(s);
    print_extras(s);
    Ok(())
}

/// The cell's state, its processes and what it runs.
fn print_state(s: &CellStatus) {
    let yes = |b: bool| if b { "up" } else { "DOWN" };
    println!(
        "cell '{}': {}{}",
        s.domain,
        s.state.name(),
        if s.reason.is_empty() {
            String::new()
        } else {
            format!(" ({})", s.reason)
        }
    );
    println!(
        "  processes   hal {}  controller {}  supervisor {}",
        yes(s.processes.hal),
        yes(s.processes.controller),
        yes(s.processes.supervisor)
    );
    println!(
        "  clock       {}   tick {}   controller {}   job {}",
        s.clock_name(),
        s.tick,
        s.law_name(),
        s.job_id
    );
}

/// The drives, the HAL's command counters and its watchdog.
fn print_hal(s: &CellStatus) {
    println!(
        "  drives      {}   fault: {}   current [{:+.4} {:+.4} {:+.4}] A   I2t [{:.0}% {:.0}% {:.0}%]",
        if s.hal.drives_enabled { "enabled" } else { "disabled" },
        s.hal.fault_text,
        s.hal.current_a[0],
        s.hal.current_a[1],
        s.hal.current_a[2],
        s.hal.i2t_fraction[0] * 100.0,
        s.hal.i2t_fraction[1] * 100.0,
        s.hal.i2t_fraction[2] * 100.0
    );
    println!(
        "  hal         late commands {}  missed {}  rejected {}  clamped {}  late ticks {}",
        s.hal.late_commands,
        s.hal.missed_commands,
        s.hal.rejected_commands,
        s.hal.clamped_commands,
        s.hal.late_ticks
    );
    println!(
        "  watchdog    {:.1} ms   held ticks {}  longest run {} ticks   HAL stalls {} ({} ticks slipped)",
        s.hal.watchdog_timeout_ns as f64 * 1e-6,
        s.hal.held_ticks,
        s.hal.longest_miss_run_ticks,
        s.hal.slips,
        s.hal.slipped_ticks
    );
}

/// The loops' timing and their allocations.
fn print_loops(s: &CellStatus) {
    println!("  thread            cycles     period mean/max [us]   compute mean/max [us]   lateness mean/max [us]  overruns underruns");
    row("controller total", &s.loop_total);
    row("controller 1 s", &s.loop_last_s);
    row("hal total", &s.hal_loop);
    println!(
        "  loop        {}   allocations on the loop thread: own code {}, inside iceoryx2 {} (from its pool {})",
        s.loop_sched, s.loop_allocations, s.transport_allocations, s.pooled_allocations
    );
    println!(
        "  hal loop    allocations on the clock loop: from the heap {} (iceoryx2's included), from its pool {}",
        s.hal.heap_allocations, s.hal.pooled_allocations
    );
}

/// What was rejected or lost, and how fresh the processes' signs of life are.
fn print_liveness(s: &CellStatus) {
    println!(
        "  rejected    reference samples {}  operator requests {}   telemetry lost {}",
        s.reference_rejected, s.requests_rejected, s.telemetry_lost
    );
    let l = &s.liveness;
    let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.0} ms"));
    println!(
        "  liveness    pulse hal {} controller {}   status age hal {} controller {}   late statuses {}",
        ms(l.hal_pulse_age_ms),
        ms(l.controller_pulse_age_ms),
        ms(l.hal_status_age_ms),
        ms(l.controller_status_age_ms),
        l.late_statuses
    );
}

/// The readers, what the kernel did not grant, the shadow and the hand-overs.
fn print_extras(s: &CellStatus) {
    for r in &s.readers {
        println!("  reader      {}", reader_text(r));
    }
    for p in &s.privileges {
        println!("  privileges  {p}");
    }
    for line in crate::shadow::status_lines(s) {
        println!("{line}");
    }
}

/// One reader as the status and the monitor print it.
pub fn reader_text(r: &cell_shared::rpc::ReaderInfo) -> String {
    format!(
        "{} {} ({}): {} of {} channels, {} samples, lost {} (telemetry ticks {})",
        r.program, r.pid, r.name, r.attached, r.wanted, r.samples, r.lost, r.telemetry_lost
    )
}

fn row(name: &str, l: &LoopInfo) {
    println!(
        "  {:<17} {:>10}   {:>9.2} {:>9.2}   {:>9.2} {:>9.2}   {:>9.2} {:>9.2}   {:>8} {:>8}",
        name,
        l.cycles,
        l.period_mean_ns / 1e3,
        l.period_max_ns / 1e3,
        l.compute_mean_ns / 1e3,
        l.compute_max_ns / 1e3,
        l.lateness_mean_ns / 1e3,
        l.lateness_max_ns / 1e3,
        l.overruns,
        l.underruns
    );
}

pub fn job(r: &JobReport, as_json: bool) -> Out {
    if let Some(e) = &r.error {
        if as_json {
            println!(
                "{}",
                json!({"job_id": r.job_id, "error": e, "progress": r.progress, "total": r.total})
            );
        }
        return Err(anyhow::anyhow!("job {} failed: {e}", r.job_id).into());
    }
    match (&r.summary, as_json) {
        (Some(s), true) => println!(
            "{}",
            serde_json::to_string_pretty(s).map_err(anyhow::Error::from)?
        ),
        (Some(s), false) => summary(s),
        (None, true) => println!(
            "{}",
            json!({"job_id": r.job_id, "state": r.state, "progress": r.progress, "total": r.total})
        ),
        (None, false) => println!(
            "job {}: {} ({} of {} samples)",
            r.job_id,
            r.state.name(),
            r.progress,
            r.total
        ),
    }
    Ok(())
}

pub fn summary(s: &JobSummary) {
    println!(
        "job {} done: {} on {} at {:.3} m/s ({} clock, {:.3} s in {:.3} s wall, {:.2}x real time)",
        s.job_id,
        s.controller,
        s.trajectory,
        s.feed_m_s,
        s.clock,
        s.duration_s,
        s.wall_s,
        s.speed_x
    );
    println!(
        "  contour error   mean {:.2} um   max {:.2} um   over {} samples",
        s.mean_contour_error_m * 1e6,
        s.max_contour_error_m * 1e6,
        s.samples
    );
    println!(
        "  true error      mean {:.2} um   max {:.2} um   (the emulator's platform, not the encoders)",
        s.true_mean_contour_error_m * 1e6,
        s.true_max_contour_error_m * 1e6
    );
    if s.steady_mean_contour_error_m.is_finite() {
        println!(
            "  steady state    mean {:.2} um   max {:.2} um   true {:.2} / {:.2} um   ({:.2} to {:.2} s into the contour)",
            s.steady_mean_contour_error_m * 1e6,
            s.steady_max_contour_error_m * 1e6,
            s.true_steady_mean_contour_error_m * 1e6,
            s.true_steady_max_contour_error_m * 1e6,
            s.steady_from_s,
            s.steady_to_s
        );
    } else {
        println!(
            "  steady state    none: the job has no steady window (it starts {} s into the constant feed; the job did not get there)",
            cell_shared::contour::STEADY_AFTER_S
        );
    }
    let at50 = s
        .convergence_s_at_50um
        .map_or("never".to_string(), |t| format!("{t:.4} s"));
    println!(
        "  convergence     {:.4} s into the contour (band {:.2} um)   into 50 um: {at50}",
        s.convergence_s,
        s.convergence_band_m * 1e6
    );
    println!(
        "  loop            overruns {}   underruns {}   missing ticks {}   switches {}",
        s.overruns, s.underruns, s.ticks_missing, s.switches
    );
    if s.clock == "realtime" {
        println!(
            "  realtime        late ticks {}   missed commands {}   longest miss run {} ticks   slipped ticks {}   skipped ticks {}",
            s.late_ticks, s.missed_commands, s.longest_miss_run_ticks, s.slipped_ticks, s.skipped_ticks
        );
    }
}

pub fn services(
    domain: &str,
    live: &[LiveService],
    counts: &[(&str, usize, usize)],
    as_json: bool,
) -> Out {
    let rows: Vec<_> = live
        .iter()
        .map(|l| {
            let c = counts.iter().find(|c| c.0 == l.name);
            json!({
                "name": l.name,
                "pattern": l.pattern,
                "type_name": l.type_name,
                "nodes": l.nodes,
                "publishers": c.map(|c| c.1),
                "subscribers": c.map(|c| c.2),
            })
        })
        .collect();
    if as_json {
        println!("{}", json!({"domain": domain, "services": rows}));
        return Ok(());
    }
    println!(
        "{:<38} {:<18} {:<28} {:>5} {:>5} {:>5}",
        "service", "pattern", "payload", "nodes", "pubs", "subs"
    );
    for (l, r) in live.iter().zip(&rows) {
        let n = |v: &serde_json::Value| v.as_u64().map_or("-".to_string(), |x| x.to_string());
        println!(
            "{:<38} {:<18} {:<28} {:>5} {:>5} {:>5}",
            l.name,
            l.pattern,
            l.type_name,
            l.nodes,
            n(&r["publishers"]),
            n(&r["subscribers"])
        );
    }
    Ok(())
}

pub fn schema(as_json: bool) -> Out {
    let mut services: Vec<_> = channels::all().iter().map(channel_json).collect();
    services.push(rpc_json());
    // Where a client of another language finds the services: iceoryx2's
    // root directory and this domain's name prefix (`cell_shared::ipc`).
    let domain = cell_shared::ipc::domain().map_err(anyhow::Error::from)?;
    let mut root = cell_shared::ipc::root_dir().display().to_string();
    if !root.ends_with('/') {
        root.push('/');
    }
    let prefix = cell_shared::ipc::prefix(&domain);
    if as_json {
        println!(
            "{}",
            json!({
                "iceoryx2": {"root": root, "prefix": prefix, "domain": domain},
                "services": services,
                "codes": cell_shared::schema::code_tables(),
            })
        );
        return Ok(());
    }
    println!("iceoryx2 root {root}, prefix {prefix} (domain {domain})");
    for c in channels::all() {
        print_channel(&c);
    }
    for t in cell_shared::schema::code_tables() {
        let codes: Vec<String> = t
            .codes
            .iter()
            .map(|c| format!("{} {}", c.code, c.name))
            .collect();
        println!("{} ({}): {}", t.ty, t.fields.join(", "), codes.join(", "));
    }
    Ok(())
}

fn channel_json(c: &channels::ChannelInfo) -> serde_json::Value {
    json!({
        "name": c.name,
        "pattern": "publish_subscribe",
        "type_name": c.type_name,
        "size": c.size,
        "alignment": c.align,
        "rate": c.rate,
        "publisher": c.publisher.to_string(),
        "subscribers": c.subscribers_text(),
        "qos": {
            "buffer": c.qos.buffer,
            "history": c.qos.history,
            "safe_overflow": c.qos.safe_overflow,
            "max_publishers": c.qos.max_publishers,
            "max_subscribers": c.qos.max_subscribers,
        },
        "fields": (c.fields)(),
    })
}

fn rpc_json() -> serde_json::Value {
    let rpc = &channels::RPC;
    json!({
        "name": rpc.name,
        "pattern": "request_response",
        "type_name": "[u8] (bincode rpc::Request / rpc::Response)",
        "server": rpc.server.name(),
        "clients": cell_shared::process::Process::names(rpc.clients, ", "),
        "max_clients": rpc.max_clients,
        "max_request_bytes": rpc.max_request_bytes,
        "max_response_bytes": rpc.max_response_bytes,
    })
}

/// A channel and its fields; a long layout shows only each array's first
/// element, so that it stays readable.
fn print_channel(c: &channels::ChannelInfo) {
    println!(
        "{}  ({}, {} bytes, align {}, {}; {} -> {})",
        c.name,
        c.type_name,
        c.size,
        c.align,
        c.rate,
        c.publisher,
        c.subscribers_text()
    );
    let fields = (c.fields)();
    if fields.len() > 40 {
        let shown = fields
            .iter()
            .filter(|f| !f.name.contains('[') || f.name.contains("[0]"));
        for f in shown {
            print_field(f);
        }
        println!(
            "    ... {} fields in all (`cellctl schema --json` lists every one)",
            fields.len()
        );
    } else {
        for f in &fields {
            print_field(f);
        }
    }
}

fn print_field(f: &cell_shared::schema::Field) {
    println!(
        "    {:>6}  {:<4} x{:<3} {}",
        f.offset, f.ty, f.count, f.name
    );
}

/// `cellctl report FILE`: the report as JSON, or its main figures.
pub fn report(r: &Report, as_json: bool) -> Out {
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(r).map_err(anyhow::Error::from)?
        );
    } else {
        print!("{}", report_text(r));
    }
    Ok(())
}

/// A recording's report as lines for a terminal: one per segment, the loop
/// timing, one per channel, then the plots.
pub fn report_text(r: &Report) -> String {
    let mut out = format!("recording {}: {} messages", r.file, r.messages);
    if let Some(t) = &r.telemetry {
        out += &format!(
            ", telemetry {:.3} to {:.3} s ({} samples, {} lost, {} skipped)",
            t.start_s,
            t.end_s,
            t.samples,
            count_or_unknown(t.lost_ticks),
            count_or_unknown(t.skipped_ticks)
        );
    }
    out.push('\n');
    if let Some(why) = &r.truncated {
        out += &format!("truncated: {why} (what was read is reported)\n");
    }
    for g in &r.segments {
        let label = g.label();
        out += &format!(
            "segment  {label:<12} {:>9.3} to {:>9.3} s {:>9} samples  ",
            g.start_s, g.end_s, g.samples
        );
        out += &match &g.contour {
            Some(c) => format!(
                "contour error mean {:.2} um, max {:.2} um after {:.3} s (band {:.2} um)\n",
                c.mean_um,
                c.max_um,
                c.convergence_s,
                c.band_m * 1e6
            ),
            None => "no contour error (no contour section)\n".to_string(),
        };
    }
    if let Some(t) = &r.timing {
        let us = |s: &Option<Spread>| match s {
            Some(s) => format!(
                "{:.2}/{:.2}/{:.2}",
                s.mean * 1e-3,
                s.p99 as f64 * 1e-3,
                s.max as f64 * 1e-3
            ),
            None => "-".to_string(),
        };
        out += &format!(
            "timing   {} cycles; mean/p99/max [us]: period {}, compute {}, lateness {}; {} overruns, {} underruns\n",
            t.cycles,
            us(&t.period_ns),
            us(&t.compute_ns),
            us(&t.lateness_ns),
            t.overruns,
            t.underruns
        );
    }
    for c in &r.channels {
        let lost = match (c.lost, &c.lost_unit) {
            (_, Some(unit)) if unit.starts_with("not countable") => format!("loss {unit}"),
            (Some(n), Some(unit)) if unit.starts_with("drawn") => format!("lost {n} ({unit})"),
            (Some(n), Some(unit)) => format!("lost {n} {unit} ({})", c.lost_source),
            (Some(n), None) => format!("lost {n} ({})", c.lost_source),
            (None, _) => format!("lost: {}", c.lost_source),
        };
        out += &format!(
            "channel  {:<34} {:>9} messages {:>12} bytes  {lost}\n",
            c.channel, c.messages, c.bytes
        );
    }
    for p in &r.plots {
        out += &format!("plot     {p}\n");
    }
    for e in &r.plot_errors {
        out += &format!("no plot  {e}\n");
    }
    out
}

fn count_or_unknown(n: Option<u64>) -> String {
    n.map_or("?".to_string(), |n| n.to_string())
}

/// `cellctl --remote ENDPOINT fleet`.
pub fn fleet(endpoint: &str, cells: &[cell_shared::remote::FleetEntry], as_json: bool) -> Out {
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "cells": cells }))
                .map_err(anyhow::Error::from)?
        );
        return Ok(());
    }
    if cells.is_empty() {
        println!("no cell answers at {endpoint}");
        return Ok(());
    }
    println!(
        "{:<20} {:<10} {:<9} {:<10} {:>12}  fault",
        "cell", "state", "clock", "controller", "tick"
    );
    for c in cells {
        println!(
            "{:<20} {:<10} {:<9} {:<10} {:>12}  {}",
            c.name,
            c.state.name(),
            cell_shared::rpc::clock_text(c.clock),
            cell_shared::rpc::law_text(c.controller),
            c.tick,
            c.fault.as_deref().unwrap_or("-")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use cell_readers::report::{ChannelReport, ContourReport, SegmentReport, TimingReport};

    #[test]
    fn a_report_reads_as_one_line_per_segment_and_channel() {
        let r = Report {
            file: "run.mcap".into(),
            truncated: None,
            messages: 3,
            channels: vec![ChannelReport {
                channel: "cell/controller/telemetry".into(),
                messages: 2,
                bytes: 4096,
                lost: Some(0),
                lost_unit: Some("ticks".into()),
                lost_source: "logger".into(),
                upstream_lost: Some(0),
                skipped_ticks: Some(0),
            }],
            telemetry: None,
            segments: vec![SegmentReport {
                controller: "cc".into(),
                law: 1,
                job_id: 2,
                start_s: 0.0,
                end_s: 1.5,
                samples: 30_000,
                contour_samples: 20_000,
                contour: Some(ContourReport {
                    samples: 20_000,
                    mean_m: 4e-6,
                    max_m: 9e-6,
                    mean_um: 4.0,
                    max_um: 9.0,
                    convergence_s: 0.1,
                    band_m: 5e-6,
                }),
            }],
            timing: Some(TimingReport {
                cycles: 30_000,
                period_ns: Some(Spread {
                    mean: 50_000.0,
                    p99: 52_000,
                    max: 70_000,
                }),
                compute_ns: None,
                lateness_ns: None,
                overruns: 0,
                underruns: 0,
            }),
            logger: None,
            plots: vec![],
            plot_errors: vec!["currents.png: no font".into()],
        };
        let text = report_text(&r);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 5, "{text}");
        assert!(
            lines[1].starts_with("segment  cc job 2")
                && lines[1].contains("mean 4.00 um, max 9.00 um")
        );
        assert!(
            lines[2].contains("period 50.00/52.00/70.00, compute -"),
            "{text}"
        );
        assert!(lines[3].contains("lost 0 ticks (logger)"), "{text}");
        assert!(lines[4].starts_with("no plot  currents.png"), "{text}");
    }
}
