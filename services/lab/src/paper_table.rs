//! What `cellctl experiment paper` prints of its runs: every run's figures
//! beside the paper's, CC against IJC per clock and feed, and realtime against
//! lockstep, as a table or as JSON.

use crate::experiment::{Clocks, FEEDS, PAPER_CC, PAPER_IJC};
use crate::series::Run;
use cell_shared::config::Law;
use cell_shared::rpc::JobSummary;
use serde_json::{json, Value};
use std::path::Path;

pub struct Table<'a> {
    runs: &'a [Run],
    clocks: Clocks,
    /// The feeds in increasing order [m/s].
    feeds: [f64; FEEDS.len()],
}

impl<'a> Table<'a> {
    pub fn new(runs: &'a [Run], clocks: Clocks) -> Self {
        let mut feeds = FEEDS;
        feeds.sort_by(f64::total_cmp);
        Table {
            runs,
            clocks,
            feeds,
        }
    }

    fn find(&self, clock: &str, law: &str, feed: f64) -> Option<&'a JobSummary> {
        self.runs
            .iter()
            .find(|r| {
                r.summary.clock == clock
                    && r.summary.controller == law
                    && r.summary.feed_m_s == feed
            })
            .map(|r| &r.summary)
    }

    /// CC's mean and max contour error over IJC's.
    fn cc_over_ijc(&self, clock: &str, feed: f64) -> Option<(f64, f64)> {
        self.cc_over_ijc_of(clock, feed, |s| {
            (s.mean_contour_error_m, s.max_contour_error_m)
        })
    }

    /// The same over the steady window.
    fn steady_cc_over_ijc(&self, clock: &str, feed: f64) -> Option<(f64, f64)> {
        self.cc_over_ijc_of(clock, feed, |s| {
            (s.steady_mean_contour_error_m, s.steady_max_contour_error_m)
        })
    }

    /// CC's (mean, max) over IJC's, both as `figures` reads them.
    fn cc_over_ijc_of(
        &self,
        clock: &str,
        feed: f64,
        figures: impl Fn(&JobSummary) -> (f64, f64),
    ) -> Option<(f64, f64)> {
        let (i, c) = (
            self.find(clock, "ijc", feed)?,
            self.find(clock, "cc", feed)?,
        );
        let ((im, ix), (cm, cx)) = (figures(i), figures(c));
        Some((cm / im, cx / ix))
    }

    /// A law's realtime mean contour error over its lockstep one.
    fn rt_over_lockstep(&self, law: &str, feed: f64) -> Option<f64> {
        let (l, r) = (
            self.find("lockstep", law, feed)?,
            self.find("realtime", law, feed)?,
        );
        Some(r.mean_contour_error_m / l.mean_contour_error_m)
    }

    pub fn json(&self, plant: &str) -> Value {
        let rows: Vec<Value> = self.runs.iter().map(|r| run_json(&r.summary)).collect();
        let mut ratios = Vec::new();
        for clock in self.clocks.names() {
            for &f in &self.feeds {
                if let (Some((m, x)), Some((sm, sx))) = (
                    self.cc_over_ijc(clock, f),
                    self.steady_cc_over_ijc(clock, f),
                ) {
                    ratios.push(json!({
                        "clock": clock, "feed_m_s": f,
                        "cc_over_ijc_mean": m, "cc_over_ijc_max": x,
                        "cc_over_ijc_steady_mean": sm, "cc_over_ijc_steady_max": sx,
                    }));
                }
            }
        }
        let clock_ratios: Vec<Value> = self
            .feeds
            .iter()
            .flat_map(|f| Law::ALL.iter().map(move |law| (law.name(), *f)))
            .filter_map(|(law, f)| {
                self.rt_over_lockstep(law, f).map(
                    |m| json!({"controller": law, "feed_m_s": f, "realtime_over_lockstep_mean": m}),
                )
            })
            .collect();
        json!({
            "plant": plant,
            "steady_after_feed_start_s": cell_shared::contour::STEADY_AFTER_S,
            "runs": rows,
            "ratios": ratios,
            "realtime_over_lockstep": clock_ratios,
            "paper": {
                "ijc": {"mean_contour_error_m": PAPER_IJC.0, "max_contour_error_m": PAPER_IJC.1, "convergence_s": PAPER_IJC.2},
                "cc": {"mean_contour_error_m": PAPER_CC.0, "max_contour_error_m": PAPER_CC.1, "convergence_s": PAPER_CC.2},
                "cc_over_ijc_mean": PAPER_CC.0 / PAPER_IJC.0,
                "cc_over_ijc_max": PAPER_CC.1 / PAPER_IJC.1,
            },
        })
    }

    /// The table for a terminal; `out`: where the plots went.
    pub fn print(&self, plant: &str, out: Option<&Path>) {
        self.print_runs(plant);
        println!();
        self.print_ratios();
        if let Some(dir) = out {
            println!("\nplots and series in {}", dir.display());
        }
    }

    fn print_runs(&self, plant: &str) {
        println!(
            "plant: {plant}. mean/max: after convergence into the controller's own band; \
             steady: from {} s after the constant feed starts to its end, the same window \
             for both; true: the emulator's platform, not the encoders; conv. 50 um: until \
             the error stays within 50 um for 50 ms.",
            cell_shared::contour::STEADY_AFTER_S
        );
        println!(
            "{:<6} {:<9} {:>8} {:>9} {:>9} {:>11} {:>11} {:>12} {:>12} {:>8} {:>9}   {:>10} {:>9} {:>11}",
            "law",
            "clock",
            "feed m/s",
            "mean um",
            "max um",
            "steady mean",
            "steady max",
            "true s. mean",
            "true s. max",
            "conv. s",
            "conv. 50um",
            "paper mean",
            "paper max",
            "paper conv."
        );
        for r in self.runs {
            let s = &r.summary;
            let p = if s.controller == "cc" {
                PAPER_CC
            } else {
                PAPER_IJC
            };
            let paper = if s.feed_m_s == 0.08 {
                format!("{:>10.2} {:>9.2} {:>11.1}", p.0 * 1e6, p.1 * 1e6, p.2)
            } else {
                format!("{:>10} {:>9} {:>11}", "-", "-", "-")
            };
            let at50 = s
                .convergence_s_at_50um
                .map_or("never".to_string(), |t| format!("{t:.4}"));
            println!(
                "{:<6} {:<9} {:>8.3} {:>9.2} {:>9.2} {:>11.2} {:>11.2} {:>12.2} {:>12.2} {:>8.4} {:>9}   {paper}",
                s.controller,
                s.clock,
                s.feed_m_s,
                s.mean_contour_error_m * 1e6,
                s.max_contour_error_m * 1e6,
                s.steady_mean_contour_error_m * 1e6,
                s.steady_max_contour_error_m * 1e6,
                s.true_steady_mean_contour_error_m * 1e6,
                s.true_steady_max_contour_error_m * 1e6,
                s.convergence_s,
                at50,
            );
        }
    }

    fn print_ratios(&self) {
        for clock in self.clocks.names() {
            for &f in &self.feeds {
                let Some((m, x)) = self.cc_over_ijc(clock, f) else {
                    continue;
                };
                let paper = if f == 0.08 {
                    format!(
                        "   (paper: {:.3} mean, {:.3} max)",
                        PAPER_CC.0 / PAPER_IJC.0,
                        PAPER_CC.1 / PAPER_IJC.1
                    )
                } else {
                    String::new()
                };
                let steady = self
                    .steady_cc_over_ijc(clock, f)
                    .map_or(String::new(), |(sm, sx)| {
                        format!("; steady mean {sm:.3}, max {sx:.3}")
                    });
                println!("CC/IJC at {f:.2} m/s ({clock}): mean {m:.3}, max {x:.3}{steady}{paper}");
            }
        }
        if self.clocks != Clocks::Both {
            return;
        }
        println!();
        for &f in &self.feeds {
            if let (Some(i), Some(c)) = (
                self.rt_over_lockstep("ijc", f),
                self.rt_over_lockstep("cc", f),
            ) {
                println!("realtime / lockstep mean at {f:.2} m/s: IJC {i:.3}, CC {c:.3}");
            }
        }
        let realtime = || self.runs.iter().filter(|r| r.summary.clock == "realtime");
        let held: u64 = realtime().map(|r| r.summary.missed_commands).sum();
        let slipped: u64 = realtime().map(|r| r.summary.slipped_ticks).sum();
        println!("realtime runs: {held} missed commands, {slipped} slipped ticks in all");
    }
}

/// One run's figures as `experiment paper --json` lists them.
fn run_json(s: &JobSummary) -> Value {
    json!({
        "controller": s.controller,
        "clock": s.clock,
        "feed_m_s": s.feed_m_s,
        "mean_contour_error_m": s.mean_contour_error_m,
        "max_contour_error_m": s.max_contour_error_m,
        "convergence_s": s.convergence_s,
        "convergence_band_m": s.convergence_band_m,
        "convergence_s_at_50um": s.convergence_s_at_50um,
        "convergence_s_at_10um": s.convergence_s_at_10um,
        "true_mean_contour_error_m": s.true_mean_contour_error_m,
        "true_max_contour_error_m": s.true_max_contour_error_m,
        "steady_from_s": s.steady_from_s,
        "steady_to_s": s.steady_to_s,
        "steady_mean_contour_error_m": s.steady_mean_contour_error_m,
        "steady_max_contour_error_m": s.steady_max_contour_error_m,
        "true_steady_mean_contour_error_m": s.true_steady_mean_contour_error_m,
        "true_steady_max_contour_error_m": s.true_steady_max_contour_error_m,
        "samples": s.samples,
        "underruns": s.underruns,
        "late_ticks": s.late_ticks,
        "missed_commands": s.missed_commands,
        "slipped_ticks": s.slipped_ticks,
        "longest_miss_run_ticks": s.longest_miss_run_ticks,
    })
}
