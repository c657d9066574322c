//! Every figure in one run (`cell-bench all`): the typed whole that `--save`
//! writes and `cell-bench table` reads back, its table, and the headline
//! object of `--json`.

use crate::context::{self, Ctx};
use crate::figures::criterion::{self, Criterion};
use crate::figures::{
    alloc, bridge, compute, contention, handoff, handover, idle, lockstep, logger, monitor,
    realtime, trajectory,
};
use crate::stats::{or_nan, round1};
use crate::sys::{self, LoadShare, Machine};
use crate::table::{js, Figure, Table};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How `all` runs.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Realtime windows in all and logger-bench length [s] (default 60, `--quick` 4).
    pub seconds: Option<f64>,
    /// Criterion's output directory, to include its estimates.
    pub criterion: Option<PathBuf>,
    /// Wait up to this long for the machine to be under 25 % busy first [s].
    pub wait_quiet_s: f64,
}

/// Everything one `cell-bench all` measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct All {
    pub machine: Machine,
    pub compute: compute::Compute,
    pub trajectory: trajectory::Trajectory,
    pub handoff: handoff::Handoff,
    pub lockstep: lockstep::Lockstep,
    /// Older saved runs have none.
    #[serde(default)]
    pub contention: contention::Contention,
    /// Older saved runs have none.
    #[serde(default)]
    pub idle: idle::Idle,
    pub realtime: realtime::Realtime,
    pub logger: logger::Logger,
    /// Older saved runs have none.
    #[serde(default)]
    pub bridge: bridge::Bridge,
    /// Older saved runs have none.
    #[serde(default)]
    pub monitor: monitor::MonitorCost,
    /// Older saved runs have none.
    #[serde(default)]
    pub handover: handover::Handover,
    /// Older saved runs have none.
    #[serde(default)]
    pub alloc: alloc::Alloc,
    /// Other work on the machine during each figure.
    pub foreign_load: ForeignLoad,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub criterion: Option<Criterion>,
    pub machine_after: MachineAfter,
    /// The whole run, waiting for quiet included [s].
    pub wall_s: f64,
}

/// CPU use during each figure; `compute` covers the trajectory figure too,
/// `lockstep` the hand-off.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ForeignLoad {
    pub compute: LoadShare,
    pub lockstep: LoadShare,
    pub realtime: LoadShare,
    pub logger: LoadShare,
    #[serde(default)]
    pub bridge: LoadShare,
    #[serde(default)]
    pub monitor: LoadShare,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MachineAfter {
    pub loadavg: [f64; 3],
}

impl All {
    /// Waits for a quiet machine, takes the cell lock and measures every
    /// figure in turn, noting the machine's other work during each.
    pub fn measure(ctx: &Ctx, opts: &Options) -> Result<All> {
        let seconds = opts.seconds.unwrap_or(realtime::default_seconds(ctx.quick));
        let t0 = Instant::now();
        let mut waited = 0.0;
        if opts.wait_quiet_s > 0.0 {
            crate::say(&format!(
                "waiting up to {} s for the machine to be quiet",
                opts.wait_quiet_s
            ));
            waited = sys::wait_quiet(Duration::from_secs_f64(opts.wait_quiet_s), 0.25).0;
        }
        let _lock = context::lock()?;
        let mut machine = sys::machine(Duration::from_millis(500));
        machine.waited_for_quiet_s = round1(waited);

        let load = sys::Load::start();
        let compute = compute::measure(ctx, None)?;
        let trajectory = trajectory::measure(ctx)?;
        let alloc = alloc::measure(ctx)?;
        let compute_load = load.stop();

        let load = sys::Load::start();
        let lockstep::WithHandoff { handoff, lockstep } = lockstep::measure_with_handoff(ctx)?;
        let lockstep_load = load.stop();
        // Outside a load window: its busy loops are the figure's own load.
        let contention = contention::measure(ctx)?;
        let idle = idle::measure(ctx, if ctx.quick { 5.0 } else { 20.0 })?;

        let load = sys::Load::start();
        let realtime = realtime::measure(ctx, seconds)?;
        let realtime_load = load.stop();

        let logger_s = if ctx.quick {
            logger::QUICK_SECONDS
        } else {
            seconds
        };
        let load = sys::Load::start();
        let logger = logger::measure(ctx, logger_s)?;
        let logger_load = load.stop();

        let load = sys::Load::start();
        let bridge = bridge::measure(ctx, seconds)?;
        let bridge_load = load.stop();

        // Half a window open, half closed: the realtime loop's counts side by side.
        let load = sys::Load::start();
        let monitor = monitor::measure(ctx, (seconds / 2.0).max(2.0), 1)?;
        let monitor_load = load.stop();
        let handover = handover::measure(ctx)?;

        Ok(All {
            machine,
            compute,
            trajectory,
            handoff,
            lockstep,
            contention,
            idle,
            realtime,
            logger,
            bridge,
            monitor,
            handover,
            alloc,
            foreign_load: ForeignLoad {
                compute: compute_load,
                lockstep: lockstep_load,
                realtime: realtime_load,
                logger: logger_load,
                bridge: bridge_load,
                monitor: monitor_load,
            },
            criterion: opts.criterion.as_deref().map(criterion::read),
            machine_after: MachineAfter {
                loadavg: sys::loadavg(),
            },
            wall_s: round1(t0.elapsed().as_secs_f64()),
        })
    }

    /// The whole table: the figures in order, criterion's rows under
    /// compute and trajectory, the machine above and its load below.
    pub fn table(&self) -> Table {
        let none = Criterion::default();
        let crit = self.criterion.as_ref().unwrap_or(&none);
        let mut rows = self.handoff.rows();
        rows.extend(self.compute.rows());
        rows.extend(crit.cycle_rows());
        rows.push(
            self.lockstep
                .quiet_row(self.handoff.cell.lockstep_tick.median_ns),
        );
        rows.extend(self.lockstep.rows());
        rows.extend(self.contention.rows());
        rows.extend(self.idle.rows());
        rows.extend(self.realtime.rows());
        rows.extend(self.trajectory.rows());
        rows.extend(crit.trajectory_rows());
        rows.extend(self.logger.rows());
        rows.extend(self.bridge.rows());
        rows.extend(self.monitor.rows());
        rows.extend(self.handover.rows());
        rows.extend(self.alloc.rows());
        let mut notes = self.realtime.notes();
        notes.extend(self.handoff.notes());
        notes.extend(self.idle.notes());
        notes.extend(self.logger.notes());
        notes.extend(self.bridge.notes());
        notes.extend(self.monitor.notes());
        notes.extend(self.handover.notes());
        notes.extend(self.alloc.notes());
        let fl = &self.foreign_load;
        notes.push(format!(
            "other work on the machine during the figures (cores busy not counting ours): compute {}, lockstep + hand-off {}, realtime {}, logger {}, bridge {}, monitor {}",
            js(&fl.compute.foreign_cores),
            js(&fl.lockstep.foreign_cores),
            js(&fl.realtime.foreign_cores),
            js(&fl.logger.foreign_cores),
            js(&fl.bridge.foreign_cores),
            js(&fl.monitor.foreign_cores)
        ));
        notes.push(format!(
            "load average at the end {}; whole run {:.0} s",
            js(&self.machine_after.loadavg),
            self.wall_s
        ));
        Table {
            heading: Some(self.machine_line()),
            rows,
            notes,
        }
    }

    /// The table in Markdown, headed by when and on what it ran.
    pub fn markdown(&self) -> String {
        let m = &self.machine;
        let mut t = self.table();
        t.heading = Some(format!(
            "Run of {}, {:.0} s: {} vCPU, kernel {}, {}; load average {} at start, CPU busy {:.0} % before the run.",
            if m.started_utc.is_empty() {
                "an unknown date".to_string()
            } else {
                m.started_utc.replace('T', " ").replace('Z', " UTC")
            },
            self.wall_s,
            m.nproc,
            m.kernel,
            m.cpu,
            js(&m.loadavg),
            m.busy_share_before * 100.0
        ));
        t.markdown()
    }

    fn machine_line(&self) -> String {
        let m = &self.machine;
        let busy = if m.other_busy_processes.is_empty() {
            String::new()
        } else {
            format!(
                " (busy: {})",
                m.other_busy_processes
                    .iter()
                    .map(|p| format!("{} pid {} {:.0} %", p.name, p.pid, p.core_share * 100.0))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        format!(
            "cell-bench: {} vCPU, kernel {}, {}; load average {} at start, CPU busy {:.0} % before the run (after waiting {} s for quiet){busy}",
            m.nproc,
            m.kernel,
            m.cpu,
            js(&m.loadavg),
            m.busy_share_before * 100.0,
            js(&m.waited_for_quiet_s),
        )
    }
}

/// The one JSON object of `all --json`: the ratios and headline figures
/// first, everything measured under `details`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Headline {
    #[serde(deserialize_with = "or_nan")]
    pub handoff_ratio: f64,
    pub handoff_pooled_ratio: Option<f64>,
    pub handoff_p99_ratio: Option<f64>,
    /// The pair's (the cell's code) hand-off.
    pub handoff_cell_median_ns: f64,
    pub handoff_cell_p99_ns: f64,
    pub handoff_cell_out_leg_ratio: Option<f64>,
    pub handoff_raw_median_ns: f64,
    pub handoff_raw_p99_ns: f64,
    pub lockstep_tick_median_ns: f64,
    pub ijc_mean_ns: f64,
    pub ijc_p99_ns: f64,
    pub cc_mean_ns: f64,
    pub cc_p99_ns: f64,
    pub empty_cycle_p99_ns: f64,
    pub plant_step_median_ns: f64,
    pub cc_over_ijc_p99: Option<f64>,
    pub lockstep_speed_x: f64,
    pub lockstep_speed_nolog_x: f64,
    pub lockstep_logger_ratio: Option<f64>,
    pub lockstep_fresh_logger_x: f64,
    pub lockstep_fresh_logger_ratio: Option<f64>,
    pub lockstep_end_to_end_x: f64,
    pub lockstep_end_to_end_nolog_x: f64,
    /// Doorbell over spin-and-yield on a quiet machine.
    pub lockstep_quiet_wait_ratio: Option<f64>,
    /// Lockstep speed with the doorbell and 1 or 2 busy processes beside the cell.
    #[serde(deserialize_with = "or_nan")]
    pub lockstep_one_busy_x: f64,
    #[serde(deserialize_with = "or_nan")]
    pub lockstep_two_busy_x: f64,
    #[serde(deserialize_with = "or_nan")]
    pub lockstep_one_busy_spin_x: f64,
    #[serde(deserialize_with = "or_nan")]
    pub lockstep_two_busy_spin_x: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_cell_missed_rate: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_cell_late_tick_rate: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_bare_missed_rate: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_bare_late_tick_rate: f64,
    pub realtime_best_bare_setup: String,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_missed_ratio: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_late_ratio: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_logger_missed_ratio: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_logger_late_ratio: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_logger_overrun_ratio: f64,
    pub realtime_jobs_done: u64,
    pub realtime_jobs_failed: usize,
    #[serde(deserialize_with = "or_nan")]
    pub realtime_drives_off_max_ms: f64,
    pub trajectory_10s_job_ms: f64,
    pub logger_cpu_share: Option<f64>,
    pub logger_bare_cpu_share: Option<f64>,
    pub logger_lost: Option<f64>,
    pub goals: Goals,
    pub machine: Machine,
    pub foreign_load_cores: ForeignCores,
    pub wall_s: f64,
    pub details: All,
}

/// Whether each goal was met, from the figures' own goal checks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Goals {
    pub handoff_median_ratio_le_1_25: bool,
    pub cc_p99_le_2000_ns: bool,
    pub lockstep_speed_ge_10x: bool,
    pub lockstep_quiet_wait_ratio_ge_0_95: bool,
    pub lockstep_one_busy_ge_2x: bool,
    pub lockstep_two_busy_ge_1x: bool,
    pub realtime_missed_ratio_le_1_5: bool,
    pub realtime_late_ratio_le_1_5: bool,
    pub realtime_logger_ratios_le_1_2: bool,
    pub realtime_jobs_19_of_20: bool,
    pub realtime_drives_off_le_10_ms: bool,
}

/// Other work during each figure [cores].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ForeignCores {
    #[serde(deserialize_with = "or_nan")]
    pub compute: f64,
    #[serde(deserialize_with = "or_nan")]
    pub lockstep: f64,
    #[serde(deserialize_with = "or_nan")]
    pub realtime: f64,
    #[serde(deserialize_with = "or_nan")]
    pub logger: f64,
}

impl Headline {
    pub fn of(all: All) -> Headline {
        let (h, c, l) = (&all.handoff, &all.compute, &all.lockstep);
        let ct = &all.contention;
        let (r, lg) = (&all.realtime, &all.logger);
        let v = r.verdict();
        let fl = &all.foreign_load;
        Headline {
            handoff_ratio: h.ratio,
            handoff_pooled_ratio: h.ratio_median,
            handoff_p99_ratio: h.ratio_p99,
            handoff_cell_median_ns: h.pair.handoff.median_ns,
            handoff_cell_p99_ns: h.pair.handoff.p99_ns,
            handoff_cell_out_leg_ratio: h.cell_out_leg_ratio_median,
            handoff_raw_median_ns: h.raw.handoff.median_ns,
            handoff_raw_p99_ns: h.raw.handoff.p99_ns,
            lockstep_tick_median_ns: h.cell.lockstep_tick.median_ns,
            ijc_mean_ns: c.ijc.per_step.mean_ns,
            ijc_p99_ns: c.ijc.per_step.p99_ns,
            cc_mean_ns: c.cc.per_step.mean_ns,
            cc_p99_ns: c.cc.per_step.p99_ns,
            empty_cycle_p99_ns: c.empty.per_step.p99_ns,
            plant_step_median_ns: c.plant_step.per_step.median_ns,
            cc_over_ijc_p99: c.cc_over_ijc_p99,
            lockstep_speed_x: l.speed_x_with_logger,
            lockstep_speed_nolog_x: l.speed_x_without_logger,
            lockstep_logger_ratio: l.logger_ratio,
            lockstep_fresh_logger_x: l.speed_x_with_fresh_logger,
            lockstep_fresh_logger_ratio: l.fresh_logger_ratio,
            lockstep_end_to_end_x: l.end_to_end_x_with_logger,
            lockstep_end_to_end_nolog_x: l.end_to_end_x_without_logger,
            lockstep_quiet_wait_ratio: ct.quiet_ratio(),
            lockstep_one_busy_x: ct.load(1).doorbell_x,
            lockstep_two_busy_x: ct.load(2).doorbell_x,
            lockstep_one_busy_spin_x: ct.load(1).spin_x,
            lockstep_two_busy_spin_x: ct.load(2).spin_x,
            realtime_cell_missed_rate: v.cell_missed_rate,
            realtime_cell_late_tick_rate: v.cell_late_rate,
            realtime_bare_missed_rate: v.bare_missed_rate,
            realtime_bare_late_tick_rate: v.bare_late_rate,
            realtime_best_bare_setup: r.best_baseline.clone(),
            realtime_missed_ratio: v.missed_ratio,
            realtime_late_ratio: v.late_ratio,
            realtime_logger_missed_ratio: r.logger_ratios.missed_commands,
            realtime_logger_late_ratio: r.logger_ratios.late_ticks,
            realtime_logger_overrun_ratio: r.logger_ratios.controller_overruns,
            realtime_jobs_done: v.jobs_done,
            realtime_jobs_failed: v.jobs_failed,
            realtime_drives_off_max_ms: v.drives_off_max_ms,
            trajectory_10s_job_ms: all.trajectory.job_10s.median_ms,
            logger_cpu_share: lg.logger_cpu_share,
            logger_bare_cpu_share: lg.bare_subscriber_cpu_share,
            logger_lost: lg.lost,
            goals: Goals {
                handoff_median_ratio_le_1_25: h.goal_met(),
                cc_p99_le_2000_ns: c.goal_met(),
                lockstep_speed_ge_10x: l.goal_met(),
                lockstep_quiet_wait_ratio_ge_0_95: ct.load(0).goal_met(),
                lockstep_one_busy_ge_2x: ct.load(1).goal_met(),
                lockstep_two_busy_ge_1x: ct.load(2).goal_met(),
                realtime_missed_ratio_le_1_5: v.missed_ok,
                realtime_late_ratio_le_1_5: v.late_ok,
                realtime_logger_ratios_le_1_2: v.logger_ok,
                realtime_jobs_19_of_20: v.jobs_ok,
                realtime_drives_off_le_10_ms: v.drives_off_ok,
            },
            machine: all.machine.clone(),
            foreign_load_cores: ForeignCores {
                compute: fl.compute.foreign_cores,
                lockstep: fl.lockstep.foreign_cores,
                realtime: fl.realtime.foreign_cores,
                logger: fl.logger.foreign_cores,
            },
            wall_s: all.wall_s,
            details: all,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::figures::realtime::Window;
    use cell_lab::exchange::Stats;

    /// A run in which nothing could be computed: every ratio and rate NaN.
    fn empty_run() -> All {
        let mut a = All::default();
        a.realtime.best_baseline = "spin".into();
        a.realtime.baselines.push(Stats {
            setup_name: "spin".into(),
            ..Default::default()
        });
        a.realtime.cell = Window {
            ticks: 0.0,
            job_mean_contour_error_m: f64::NAN,
            ..Default::default()
        };
        a.realtime.logger_ratios.missed_commands = f64::INFINITY;
        a.realtime.cell_noise = f64::NAN;
        a.handoff.ratio = f64::INFINITY;
        a.handoff.block_ratio.mean = f64::NAN;
        a.handoff.raw_own_processes.cpu_share.ping = f64::NAN;
        a.machine.busy_share_before = f64::NAN;
        a.foreign_load.logger.foreign_cores = f64::NAN;
        a.lockstep.runs_with_logger.push(Default::default());
        a
    }

    #[test]
    fn the_saved_details_read_back_and_render() {
        let saved = serde_json::to_string_pretty(&empty_run()).unwrap();
        let all: All = serde_json::from_str(&saved).expect("the details read back");
        assert!(all.realtime.cell.job_mean_contour_error_m.is_nan());
        let t = all.table();
        assert!(t.rows.len() > 30, "{}", t.text());
        assert!(t.text().contains("4 realtime cell: missed commands"));
        let md = all.markdown();
        assert!(md.starts_with("Run of an unknown date"), "{md}");
        assert_eq!(
            md.lines().filter(|l| l.starts_with("| ")).count(),
            t.rows.len() + 1
        );
    }

    #[test]
    fn the_headline_has_the_keys_scripts_read() {
        let v = serde_json::to_value(Headline::of(empty_run())).unwrap();
        for k in [
            "handoff_ratio",
            "handoff_pooled_ratio",
            "cc_p99_ns",
            "lockstep_speed_x",
            "lockstep_speed_nolog_x",
            "lockstep_logger_ratio",
            "lockstep_quiet_wait_ratio",
            "lockstep_one_busy_x",
            "lockstep_two_busy_x",
            "realtime_missed_ratio",
            "realtime_late_ratio",
            "realtime_logger_missed_ratio",
            "realtime_logger_late_ratio",
            "realtime_logger_overrun_ratio",
            "realtime_jobs_done",
            "realtime_jobs_failed",
            "realtime_drives_off_max_ms",
            "trajectory_10s_job_ms",
            "logger_cpu_share",
            "logger_lost",
            "goals",
            "machine",
            "foreign_load_cores",
            "wall_s",
            "details",
        ] {
            assert!(v.get(k).is_some(), "{k} missing");
        }
        assert_eq!(v["goals"].as_object().unwrap().len(), 11);
        assert_eq!(v["details"]["handoff"]["raw"]["lost"], 0);
        let back: Headline = serde_json::from_value(v).expect("the headline reads back");
        assert!(!back.goals.realtime_jobs_19_of_20);
    }
}
