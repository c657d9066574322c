//! The cell's state machine: idle, approach, run, done, fault.
//!
//! Health comes from what the HAL's and the controller's loops do: their
//! pulse (the doorbell's ring counts, advanced by the loop threads only) and
//! their status channels. A process is taken as dead only when both stop; a
//! status that is merely late (its helper thread starved on a busy machine)
//! is reported as late, never as a death. Any fault or death moves the cell
//! to `fault` with a reason an operator can read; only an explicit enable
//! (`cellctl enable`) leaves it, and only when the cause is gone.

use cell_shared::channels::{Fault, LoopState};
use cell_shared::process::Process;
use cell_shared::rpc::CellState;

/// What became of a process that is not alive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gone {
    /// Nothing from it yet, or nothing known of its pid.
    #[default]
    Silent,
    /// Its pid no longer runs.
    Exited(u32),
    /// Its pid is stopped (SIGSTOP, a debugger).
    Stopped(u32),
    /// Its pid runs but neither its loop nor its status moves.
    Hung(u32),
}

impl Gone {
    fn text(&self, binary: &str) -> String {
        match self {
            Gone::Silent => format!("no loop pulse and no status from {binary}"),
            Gone::Exited(pid) => format!("{binary} (pid {pid}) exited"),
            Gone::Stopped(pid) => {
                format!("{binary} (pid {pid}) was stopped (SIGSTOP or a debugger)")
            }
            Gone::Hung(pid) => format!(
                "{binary} (pid {pid}) ran, but neither its loop nor its status moved for 0.5 s"
            ),
        }
    }
}

/// What the supervisor knows of the other processes right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Health {
    pub hal_alive: bool,
    pub controller_alive: bool,
    /// Why the HAL or the controller is not alive.
    pub hal_gone: Gone,
    pub controller_gone: Gone,
    pub hal_fault: u32,
    pub drives_enabled: bool,
    /// `None` while no controller status has come (or it carried an unknown state).
    pub controller_state: Option<LoopState>,
}

impl Health {
    /// Which loop process is not alive, if one is not.
    pub fn gone(&self) -> Option<String> {
        if !self.hal_alive {
            Some(format!(
                "HAL not running: {}",
                self.hal_gone.text(Process::Hal.name())
            ))
        } else if !self.controller_alive {
            Some(format!(
                "controller not running: {}",
                self.controller_gone.text(Process::Controller.name())
            ))
        } else {
            None
        }
    }

    /// Why the cell cannot run, if it cannot.
    pub fn problem(&self) -> Option<String> {
        if !self.hal_alive {
            Some(format!(
                "HAL not running: {}",
                self.hal_gone.text(Process::Hal.name())
            ))
        } else if self.hal_fault != Fault::None.code() {
            Some(format!(
                "HAL fault: {}",
                Fault::describe_code(self.hal_fault)
            ))
        } else if !self.controller_alive {
            Some(format!(
                "controller not running: {}",
                self.controller_gone.text(Process::Controller.name())
            ))
        } else if self.controller_state == Some(LoopState::HalLost) {
            Some("controller lost the HAL's samples".into())
        } else {
            None
        }
    }
}

#[derive(Debug, Clone)]
pub struct Machine {
    pub state: CellState,
    pub reason: String,
}

impl Default for Machine {
    fn default() -> Self {
        Machine {
            state: CellState::Idle,
            reason: String::new(),
        }
    }
}

impl Machine {
    /// Applies the latest health; returns true when this moved the cell to fault.
    pub fn update(&mut self, h: &Health) -> bool {
        if self.state == CellState::Fault {
            // A process found gone after the fault latched is often its
            // cause (the HAL's watchdog trips long before a stopped
            // controller's status is missed): said once, beside the first.
            if let Some(why) = h.gone() {
                if !self.reason.contains(&why) && !self.reason.contains("; then ") {
                    self.reason = format!("{}; then {why}", self.reason);
                }
            }
            return false;
        }
        match h.problem() {
            Some(why) => {
                self.state = CellState::Fault;
                self.reason = why;
                true
            }
            None => false,
        }
    }

    pub fn can_run(&self, h: &Health) -> Result<(), String> {
        match self.state {
            CellState::Approach | CellState::Run => {
                Err("a job is running; wait for it or `cellctl abort`".into())
            }
            CellState::Fault => Err(format!(
                "cell is in fault ({}); fix it, then `cellctl enable`",
                self.reason
            )),
            _ if !h.drives_enabled => Err("drives are disabled; `cellctl enable` first".into()),
            _ => h.problem().map_or(Ok(()), Err),
        }
    }

    pub fn can_switch(&self, h: &Health) -> Result<(), String> {
        if self.state == CellState::Fault {
            return Err(format!(
                "cell is in fault ({}); a controller switch is refused",
                self.reason
            ));
        }
        if !h.controller_alive {
            return Err("controller not running".into());
        }
        Ok(())
    }

    /// Operator enable: leaves fault when the cause is gone.
    pub fn enable(&mut self, h: &Health) -> Result<(), String> {
        let mut h = *h;
        h.hal_fault = Fault::None.code(); // the enable request clears the HAL's latched fault
        if let Some(p) = h.problem() {
            return Err(format!("cannot enable: {p}"));
        }
        if self.state == CellState::Fault {
            self.state = CellState::Idle;
            self.reason.clear();
        }
        Ok(())
    }

    pub fn job_started(&mut self) {
        self.state = CellState::Approach;
    }

    /// The job's telemetry reached the ramp-in or the contour.
    pub fn job_moving(&mut self) {
        if self.state == CellState::Approach {
            self.state = CellState::Run;
        }
    }

    pub fn job_finished(&mut self) {
        if matches!(self.state, CellState::Approach | CellState::Run) {
            self.state = CellState::Done;
        }
    }

    pub fn job_aborted(&mut self) {
        if matches!(self.state, CellState::Approach | CellState::Run) {
            self.state = CellState::Idle;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn healthy() -> Health {
        Health {
            hal_alive: true,
            controller_alive: true,
            hal_gone: Gone::Silent,
            controller_gone: Gone::Silent,
            hal_fault: 0,
            drives_enabled: true,
            controller_state: Some(LoopState::Running),
        }
    }

    #[test]
    fn fault_latches_until_enable() {
        let mut m = Machine::default();
        m.job_started();
        assert!(m.update(&Health {
            controller_alive: false,
            ..healthy()
        }));
        assert_eq!(m.state, CellState::Fault);
        assert!(m.reason.contains("controller"));
        assert!(!m.update(&healthy()));
        assert_eq!(m.state, CellState::Fault);
        assert!(m.can_run(&healthy()).is_err());
        assert!(m.can_switch(&healthy()).is_err());
        m.enable(&healthy()).unwrap();
        assert_eq!(m.state, CellState::Idle);
    }

    #[test]
    fn a_stopped_process_is_named_with_its_pid() {
        let h = Health {
            controller_alive: false,
            controller_gone: Gone::Stopped(42),
            ..healthy()
        };
        let why = h.problem().unwrap();
        assert!(why.starts_with("controller not running"), "{why}");
        assert!(why.contains("pid 42") && why.contains("stopped"), "{why}");
    }

    #[test]
    fn a_process_found_gone_after_the_fault_is_added_to_its_reason_once() {
        let mut m = Machine::default();
        assert!(m.update(&Health {
            hal_fault: Fault::ControllerTimeout.code(),
            ..healthy()
        }));
        let gone = Health {
            hal_fault: Fault::ControllerTimeout.code(),
            controller_alive: false,
            controller_gone: Gone::Stopped(7),
            ..healthy()
        };
        // The HAL's fault is still the first problem; the controller's is
        // named as what came of it.
        assert!(!m.update(&Health {
            hal_fault: Fault::None.code(),
            ..gone
        }));
        assert!(!m.update(&gone));
        assert!(m.reason.starts_with("HAL fault"), "{}", m.reason);
        assert_eq!(m.reason.matches("pid 7").count(), 1, "{}", m.reason);
    }

    #[test]
    fn refuses_a_second_job() {
        let mut m = Machine::default();
        m.can_run(&healthy()).unwrap();
        m.job_started();
        assert!(m.can_run(&healthy()).unwrap_err().contains("running"));
        m.job_moving();
        m.job_finished();
        assert_eq!(m.state, CellState::Done);
        m.can_run(&healthy()).unwrap();
    }

    #[test]
    fn enable_refused_while_a_process_is_dead() {
        let mut m = Machine::default();
        m.update(&Health {
            hal_alive: false,
            ..healthy()
        });
        assert!(m
            .enable(&Health {
                hal_alive: false,
                ..healthy()
            })
            .is_err());
    }
}
