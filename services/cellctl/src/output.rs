//! How cellctl prints: a human table by default, one JSON object with `--json`.

use crate::Failure;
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
    println!("  thread            cycles     period mean/max [us]   compute mean/max [us]   lateness mean/max [us]  overruns underruns");
    row("controller total", &s.loop_total);
    row("controller 1 s", &s.loop_last_s);
    row("hal total", &s.hal_loop);
    println!(
        "  loop        {}   allocations on the loop thread: own code {}, inside iceoryx2 {}",
        s.loop_sched, s.loop_allocations, s.transport_allocations
    );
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
    for r in &s.readers {
        println!("  reader      {}", reader_text(r));
    }
    for p in &s.privileges {
        println!("  privileges  {p}");
    }
    Ok(())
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
    let rpc = &channels::RPC;
    let mut services: Vec<_> = channels::all()
        .iter()
        .map(|c| {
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
        })
        .collect();
    services.push(json!({
        "name": rpc.name,
        "pattern": "request_response",
        "type_name": "[u8] (bincode rpc::Request / rpc::Response)",
        "server": rpc.server.name(),
        "clients": cell_shared::process::Process::names(rpc.clients, ", "),
        "max_clients": rpc.max_clients,
        "max_request_bytes": rpc.max_request_bytes,
        "max_response_bytes": rpc.max_response_bytes,
    }));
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
            let shown: Vec<_> = fields
                .iter()
                .filter(|f| !f.name.contains('[') || f.name.contains("[0]"))
                .collect();
            for f in shown {
                println!(
                    "    {:>6}  {:<4} x{:<3} {}",
                    f.offset, f.ty, f.count, f.name
                );
            }
            println!(
                "    ... {} fields in all (`cellctl schema --json` lists every one)",
                fields.len()
            );
        } else {
            for f in fields {
                println!(
                    "    {:>6}  {:<4} x{:<3} {}",
                    f.offset, f.ty, f.count, f.name
                );
            }
        }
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

/// A recording's report: the JSON as is, or its main figures.
pub fn report(v: &serde_json::Value, as_json: bool) -> Out {
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(v).map_err(anyhow::Error::from)?
        );
        return Ok(());
    }
    println!(
        "{}",
        serde_json::to_string_pretty(v).map_err(anyhow::Error::from)?
    );
    Ok(())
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
