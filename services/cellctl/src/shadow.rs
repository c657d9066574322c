//! `cellctl shadow start|stop` and `cellctl handover`: a candidate
//! controller process beside the live one, and the hand-over between them.

use super::{unexpected, Failure, Link};
use anyhow::anyhow;
use cell_shared::config::Law;
use cell_shared::rpc::{CellStatus, HandoverInfo, Request, Response, ShadowInfo, ShadowStart};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long `shadow start` waits for the candidate to compute.
const START_WAIT: Duration = Duration::from_secs(20);

/// A path as the supervisor, in another directory, must see it.
fn absolute(p: &Path) -> Result<String, Failure> {
    let abs = std::fs::canonicalize(p).map_err(|e| anyhow!("{}: {e}", p.display()))?;
    Ok(abs.display().to_string())
}

fn status(link: &Link) -> Result<CellStatus, Failure> {
    match link.call(&Request::Status)? {
        Response::Status(s) => Ok(s),
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => Err(anyhow!("unexpected answer from the supervisor: {other:?}").into()),
    }
}

/// Starts the candidate and waits until it computes as the shadow.
pub fn start(
    link: &Link,
    law: Option<Law>,
    binary: Option<PathBuf>,
    config: Option<PathBuf>,
    json: bool,
) -> Result<(), Failure> {
    let req = ShadowStart {
        law: law.map(|l| l.name().to_string()),
        binary: binary.as_deref().map(absolute).transpose()?,
        config: config.as_deref().map(absolute).transpose()?,
    };
    let started = match link.call(&Request::ShadowStart(req))? {
        Response::Shadow(info) => info,
        Response::Error(e) => return Err(anyhow!("{e}").into()),
        other => return unexpected(other),
    };
    let t0 = Instant::now();
    let info = loop {
        let s = status(link)?;
        match s.shadow {
            Some(i) if i.pid == started.pid && i.state == "shadow" && i.ticks > 0 => break i,
            Some(i) if i.pid == started.pid => {}
            _ => {
                return Err(anyhow!(
                    "the candidate (pid {}) did not become the shadow: {}",
                    started.pid,
                    if s.handover.shadow_end.is_empty() {
                        "it is gone".to_string()
                    } else {
                        s.handover.shadow_end
                    }
                )
                .into())
            }
        }
        if t0.elapsed() > START_WAIT {
            return Err(anyhow!(
                "the candidate (pid {}) runs but has not taken up the live state within {} s",
                started.pid,
                START_WAIT.as_secs()
            )
            .into());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    print_shadow(&info, json);
    Ok(())
}

pub fn stop(link: &Link, json: bool) -> Result<(), Failure> {
    match link.call(&Request::ShadowStop)? {
        Response::Done(m) => {
            if json {
                println!("{}", serde_json::json!({ "stopped": m }));
            } else {
                println!("{m}");
            }
            Ok(())
        }
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => unexpected(other),
    }
}

pub fn handover(link: &Link, rollback: bool, json: bool) -> Result<(), Failure> {
    match link.call(&Request::Handover { rollback })? {
        Response::Handover(h) => {
            print_handover(&h, json);
            Ok(())
        }
        Response::Error(e) => Err(anyhow!("{e}").into()),
        other => unexpected(other),
    }
}

fn print_shadow(i: &ShadowInfo, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(i).unwrap_or_default());
        return;
    }
    println!(
        "shadow pid {} ({}) computes from tick {}: {} ticks, {} missed",
        i.pid, i.law, i.since_tick, i.ticks, i.missed
    );
}

fn print_handover(h: &HandoverInfo, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(h).unwrap_or_default());
        return;
    }
    println!(
        "pid {} is live from tick {} ({}); pid {} is the shadow",
        h.live_pid, h.tick, h.reason, h.shadow_pid
    );
}

/// The status lines of the shadow and the hand-overs, for `cellctl status`.
pub fn status_lines(s: &CellStatus) -> Vec<String> {
    let mut lines = Vec::new();
    if let Some(i) = &s.shadow {
        lines.push(format!(
            "  shadow      pid {} {} ({})   ticks {}  missed {}   |shadow - applied| max [{:.4} {:.4} {:.4}] mean [{:.4} {:.4} {:.4}] A",
            i.pid,
            i.state,
            i.law,
            i.ticks,
            i.missed,
            i.diff_max_a[0],
            i.diff_max_a[1],
            i.diff_max_a[2],
            i.diff_mean_a[0],
            i.diff_mean_a[1],
            i.diff_mean_a[2],
        ));
    }
    let h = &s.handover;
    if h.handovers + h.rollbacks > 0 || !h.shadow_end.is_empty() || h.foreign_commands > 0 {
        let mut line = format!("  handovers   {}  rollbacks {}", h.handovers, h.rollbacks);
        if h.handovers + h.rollbacks > 0 {
            line += &format!("   last at tick {} ({})", h.tick, h.reason);
        }
        if !h.shadow_end.is_empty() {
            line += &format!("   last shadow: {}", h.shadow_end);
        }
        if h.foreign_commands > 0 {
            line += &format!(
                "   refused {} commands of pid {} (neither live nor shadow)",
                h.foreign_commands, h.foreign_pid
            );
        }
        lines.push(line);
    }
    lines
}
