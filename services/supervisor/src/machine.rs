//! The cell's state machine: idle, approach, run, done, fault.
//!
//! Health comes from the HAL's and the controller's status channels; a process
//! whose status stops arriving is taken as dead. Any fault or death moves the
//! cell to `fault` with a reason an operator can read; only an explicit enable
//! (`cellctl enable`) leaves it, and only when the cause is gone.

use cell_shared::channels::{fault, LoopState};
use cell_shared::rpc::CellState;

/// What the supervisor knows of the other processes right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Health {
    pub hal_alive: bool,
    pub controller_alive: bool,
    pub hal_fault: u32,
    pub drives_enabled: bool,
    /// `None` while no controller status has come (or it carried an unknown state).
    pub controller_state: Option<LoopState>,
}

impl Health {
    /// Why the cell cannot run, if it cannot.
    pub fn problem(&self) -> Option<String> {
        if !self.hal_alive {
            Some("HAL not running (no status from cell-hal)".into())
        } else if self.hal_fault != fault::NONE {
            Some(format!("HAL fault: {}", fault::describe(self.hal_fault)))
        } else if !self.controller_alive {
            Some("controller not running (no status from cell-controller)".into())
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
        h.hal_fault = fault::NONE; // the enable request clears the HAL's latched fault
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
