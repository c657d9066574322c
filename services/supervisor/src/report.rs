//! What the supervisor says about the cell: the status `cellctl status`
//! shows, a job's report, and the state it publishes.

use super::*;

impl Supervisor {
    pub(super) fn job_report(&self, job_id: u64) -> Option<JobReport> {
        if let Some(r) = self.reports.get(&job_id) {
            return Some(r.clone());
        }
        if let Some(run) = self.running.as_ref().filter(|r| r.planned.job_id == job_id) {
            return Some(JobReport {
                job_id,
                state: self.machine.state,
                finished: false,
                progress: run.recorder.progress,
                total: run.recorder.total,
                summary: None,
                error: None,
            });
        }
        self.starting
            .as_ref()
            .filter(|s| s.planned.job_id == job_id)
            .map(|s| JobReport {
                job_id,
                state: self.machine.state,
                finished: false,
                progress: 0,
                total: s.planned.samples.len() as u64,
                summary: None,
                error: None,
            })
    }

    pub(super) fn status(&self) -> CellStatus {
        let h = self.health();
        let hal = self.hal.as_ref().map(|(s, _)| *s).unwrap_or_default();
        let ctl = self.ctl.as_ref().map(|(s, _)| *s).unwrap_or_default();
        CellStatus {
            state: self.machine.state,
            reason: self.machine.reason.clone(),
            clock: self.clock().filter(|_| h.hal_alive),
            controller: Law::try_from(ctl.law).ok().filter(|_| h.controller_alive),
            tick: hal.tick.max(ctl.tick),
            domain: ipc::domain().unwrap_or_default(),
            config: self.config_file.clone(),
            processes: Processes {
                hal: h.hal_alive,
                controller: h.controller_alive,
                supervisor: true,
            },
            hal: HalInfo {
                alive: h.hal_alive,
                drives_enabled: h.drives_enabled,
                fault: hal.fault,
                fault_text: channels::Fault::describe_code(hal.fault).into(),
                late_commands: hal.late_commands,
                missed_commands: hal.missed_commands,
                rejected_commands: hal.rejected_commands,
                clamped_commands: hal.clamped_commands,
                late_ticks: hal.late_ticks,
                fault_tick: hal.fault_tick,
                last_command_tick: hal.last_command_tick,
                current_a: hal.current_a,
                i2t_fraction: hal.i2t_fraction,
                slips: u64::from(hal.slips),
                slipped_ticks: hal.slipped_ticks,
                held_ticks: hal.held_ticks,
                longest_miss_run_ticks: hal.longest_miss_run_ticks,
                watchdog_timeout_ns: hal.watchdog_timeout_ns,
                miss_runs: hal.miss_runs,
                lateness_hist: hal.lateness_hist,
                watchdog_trip_wall_ns: hal.fault_wall_ns,
                last_command_wall_ns: hal.last_command_wall_ns,
                heap_allocations: hal.heap_allocations,
                pooled_allocations: hal.pooled_allocations,
            },
            loop_total: (&ctl.total).into(),
            loop_last_s: (&ctl.last_s).into(),
            hal_loop: (&hal.total).into(),
            job_id: self
                .running
                .as_ref()
                .map_or(ctl.job_id, |r| r.planned.job_id),
            platform_m: self.last_x_m,
            reference_rejected: ctl.ref_rejected,
            requests_rejected: self.requests_rejected,
            telemetry_lost: ctl.telemetry_lost,
            loop_allocations: ctl.loop_allocations,
            transport_allocations: ctl.transport_allocations,
            pooled_allocations: ctl.pooled_allocations,
            loop_sched: cell_shared::rt::Applied {
                cpu: ctl.loop_cpu,
                nice: ctl.loop_nice,
                fifo: ctl.fifo,
                slice_us: ctl.slice_us,
            }
            .text(),
            liveness: self.liveness(),
            privileges: self.privileges(),
            readers: self.readers.list(cell_shared::rt::now_ns()),
            shadow: self.shadow_info(),
            handover: self.handover_info(),
        }
    }

    pub(super) fn liveness(&self) -> Liveness {
        let now = cell_shared::rt::now_ns();
        let ms = |ns: u64| ns as f64 * 1e-6;
        let age = |t: &Instant| t.elapsed().as_secs_f64() * 1e3;
        Liveness {
            hal_pulse_age_ms: self.pulse.silent_ns(Side::Hal, now).map(ms),
            controller_pulse_age_ms: self.pulse.silent_ns(Side::Controller, now).map(ms),
            hal_status_age_ms: self.hal.as_ref().map(|(_, t)| age(t)),
            controller_status_age_ms: self.ctl.as_ref().map(|(_, t)| age(t)),
            late_statuses: self.late_statuses.iter().sum(),
        }
    }

    /// What the realtime cell asked for and did not get (see
    /// `privileges::gaps`).
    pub(super) fn privileges(&self) -> Vec<String> {
        if self.clock() != Some(ClockMode::Realtime) {
            return Vec::new();
        }
        let hal = self.hal.as_ref().map(|(s, _)| s);
        let ctl = self.ctl.as_ref().map(|(s, _)| s);
        cell_shared::privileges::gaps(
            &self.cfg.realtime,
            &[
                (Process::Hal, hal.map(|h| (h.fifo, h.group_nice))),
                (Process::Controller, ctl.map(|c| (c.fifo, c.group_nice))),
                (Process::Supervisor, Some((0, cell_shared::group::code()))),
            ],
        )
    }

    pub(super) fn publish_state(&mut self) {
        if self.last_state_pub.elapsed() < STATE_PERIOD {
            return;
        }
        self.last_state_pub = Instant::now();
        let ctl = self.ctl.as_ref().map(|(s, _)| *s).unwrap_or_default();
        let (job_id, sent, total) = self.running.as_ref().map_or((ctl.job_id, 0, 0), |r| {
            (
                r.planned.job_id,
                r.sent as u64,
                r.planned.samples.len() as u64,
            )
        });
        let s = SupervisorState {
            tick: ctl.tick,
            time_ns: ctl.time_ns,
            wall_ns: cell_shared::rt::now_ns(),
            pid: std::process::id(),
            state: self.machine.state.code(),
            job_id,
            sent,
            total,
        };
        let _ = self.ports.state.send_copy(s);
    }
}
