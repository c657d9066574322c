//! Figure 5, logger: `logger-bench` records a synthetic 20 kHz cell with the
//! real `cell-logger` against a bare subscriber on the same channels; this
//! reads the CPU shares, counts and file rate off its report. It runs twice,
//! one after the other: the default (protobuf, the 3-D scene drawn) and
//! `--raw` (the payload bytes as they are).

use crate::context::Ctx;
use crate::stats::ratio;
use crate::table::{pct, Figure, Row};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::process::Command;

/// The logger may take this share of one core, losing nothing.
pub const BUDGET_CPU_SHARE: f64 = 0.15;
/// The default format's target: this share of one core, losing nothing.
pub const GOAL_CPU_SHARE: f64 = 0.05;
/// The default recording of a 20 kHz cell, MB a minute, at most.
pub const GOAL_MB_PER_MINUTE: f64 = 300.0;

/// logger-bench's length with `--quick` [s].
pub const QUICK_SECONDS: f64 = 2.0;

/// logger-bench's length when none is given [s].
pub fn default_seconds(quick: bool) -> f64 {
    if quick {
        QUICK_SECONDS
    } else {
        60.0
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Logger {
    pub seconds: f64,
    /// logger-bench's own verdict (its exit status).
    pub pass: bool,
    /// Shares of one core over the whole run (0..1).
    pub logger_cpu_share: Option<f64>,
    pub bare_subscriber_cpu_share: Option<f64>,
    pub logger_cpu_share_after_2s: Option<f64>,
    pub cpu_ratio: Option<f64>,
    pub messages: Option<f64>,
    pub bare_messages: Option<f64>,
    pub lost: Option<f64>,
    pub mcap_mb_per_minute: Option<f64>,
    pub budget_cpu_share: f64,
    /// The same with `cell-logger --raw`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub raw: Option<Box<Logger>>,
    /// Why there are no figures (logger-bench not built).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl Logger {
    pub fn goal_met(&self) -> bool {
        self.within(BUDGET_CPU_SHARE)
    }

    /// At most `share` of one core, nothing lost.
    fn within(&self, share: f64) -> bool {
        self.logger_cpu_share.is_some_and(|s| s <= share) && self.lost == Some(0.0)
    }
}

/// `logger-bench --seconds <seconds>` and the same with `--raw`, from the
/// cell's binary directory.
pub fn measure(ctx: &Ctx, seconds: f64) -> Result<Logger> {
    let mut l = measure_one(ctx, seconds, false)?;
    if l.error.is_none() {
        l.raw = Some(Box::new(measure_one(ctx, seconds, true)?));
    }
    Ok(l)
}

fn measure_one(ctx: &Ctx, seconds: f64, raw: bool) -> Result<Logger> {
    let exe = ctx.bins.join("logger-bench");
    if !exe.exists() {
        return Ok(Logger {
            seconds,
            budget_cpu_share: BUDGET_CPU_SHARE,
            error: Some(format!("{} not found", exe.display())),
            ..Default::default()
        });
    }
    let flag = if raw { " --raw" } else { "" };
    crate::say(&format!("logger: logger-bench --seconds {seconds}{flag}"));
    let out = Command::new(&exe)
        .args(["--seconds", &seconds.to_string()])
        .args(raw.then_some("--raw"))
        .output()
        .with_context(|| format!("running {}", exe.display()))?;
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let pct = |key: &str| -> Vec<f64> {
        text.lines()
            .find(|l| l.contains(key))
            .map(|l| {
                l.split_whitespace()
                    .filter_map(|w| w.strip_suffix('%').and_then(|x| x.parse().ok()))
                    .collect()
            })
            .unwrap_or_default()
    };
    let nums = |key: &str| -> Vec<f64> {
        text.lines()
            .find(|l| l.trim_start().starts_with(key))
            .map(|l| {
                l.split_whitespace()
                    .filter_map(|w| w.parse().ok())
                    .collect()
            })
            .unwrap_or_default()
    };
    let whole = pct("CPU share of one core (whole run)");
    let steady = pct("CPU share of one core (after 2 s)");
    let lost = nums("lost");
    let samples = nums("samples (messages)");
    let mb = text
        .lines()
        .find(|l| l.contains("MCAP bytes per minute"))
        .and_then(|l| l.split_whitespace().rev().nth(1)?.parse::<f64>().ok());
    Ok(Logger {
        seconds,
        pass: out.status.success(),
        logger_cpu_share: whole.first().map(|x| x / 100.0),
        bare_subscriber_cpu_share: whole.get(1).map(|x| x / 100.0),
        logger_cpu_share_after_2s: steady.first().map(|x| x / 100.0),
        cpu_ratio: match (whole.first(), whole.get(1)) {
            (Some(a), Some(b)) => ratio(*a, *b),
            _ => None,
        },
        messages: samples.first().copied(),
        bare_messages: samples.get(1).copied(),
        lost: lost.first().copied(),
        mcap_mb_per_minute: mb,
        budget_cpu_share: BUDGET_CPU_SHARE,
        raw: None,
        error: None,
    })
}

impl Figure for Logger {
    fn rows(&self) -> Vec<Row> {
        let share = |s: Option<f64>| pct(s.unwrap_or(f64::NAN));
        let row = |name: &str, l: &Logger, goal: f64| {
            Row::new(
                name,
                share(l.logger_cpu_share),
                share(l.bare_subscriber_cpu_share),
            )
            .ratio(l.cpu_ratio)
            .goal(format!("<= {:.0} %, 0 lost", goal * 100.0), l.within(goal))
        };
        let mut rows = vec![row(
            "5 logger CPU share, protobuf + scene (base: bare subscriber)",
            self,
            GOAL_CPU_SHARE,
        )];
        rows.extend(self.raw.iter().map(|r| {
            row(
                "5 logger CPU share, --raw (base: bare subscriber)",
                r,
                BUDGET_CPU_SHARE,
            )
        }));
        let mb = |l: &Logger| l.mcap_mb_per_minute;
        let text = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0} MB"));
        let raw_mb = self.raw.as_deref().and_then(mb);
        rows.push(
            Row::new(
                "5 recording a minute, protobuf + scene (base: --raw)",
                text(mb(self)),
                text(raw_mb),
            )
            .ratio(mb(self).and_then(|a| ratio(a, raw_mb?)))
            .goal(
                format!("<= {GOAL_MB_PER_MINUTE:.0} MB"),
                mb(self).is_some_and(|v| v <= GOAL_MB_PER_MINUTE),
            ),
        );
        rows
    }

    fn notes(&self) -> Vec<String> {
        self.error.iter().map(|e| format!("logger: {e}")).collect()
    }
}
