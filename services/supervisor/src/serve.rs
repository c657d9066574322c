//! The operator's requests: the RPC and the stop line, planning a job and
//! starting it, law switches and clock changes, each answered when it took
//! effect.

use super::*;

impl Supervisor {
    pub(super) fn answer_switches(&mut self) {
        let ctl = self.ctl.as_ref().map(|(c, _)| *c);
        let mut i = 0;
        while i < self.switches.len() {
            let p = &self.switches[i];
            let response = match ctl {
                Some(c) if c.ack_seq >= p.seq => Some(if c.ack_ok != 0 && c.law == p.law.code() {
                    Response::Switched {
                        controller: p.law.name().into(),
                        tick: c.switch_tick,
                    }
                } else if c.ack_seq > p.seq {
                    // The controller answers the newest request only: a later
                    // switch reached it first.
                    let by = self
                        .switches
                        .iter()
                        .find(|q| q.seq == c.ack_seq)
                        .map_or("a later request".to_string(), |q| {
                            format!("a switch to {} (request {})", q.law.name(), q.seq)
                        });
                    Response::Error(format!(
                        "the switch to {} (request {}) was superseded by {by} before it took effect; the law is {}",
                        p.law.name(),
                        p.seq,
                        Law::try_from(c.law).map_or("unknown", |l| l.name())
                    ))
                } else {
                    Response::Error(format!(
                        "the controller refused the switch to {}",
                        p.law.name()
                    ))
                }),
                _ if p.since.elapsed() > ACK_TIMEOUT => Some(Response::Error(
                    "the controller did not confirm the switch in time".into(),
                )),
                _ => None,
            };
            match response {
                Some(r) => {
                    let p = self.switches.swap_remove(i);
                    reply(&p.reply, &r);
                }
                None => i += 1,
            }
        }
    }

    pub(super) fn answer_clock_change(&mut self) {
        let Some(p) = self.clock_change.as_ref() else {
            return;
        };
        let hal = self.hal.as_ref().map(|(h, _)| *h);
        let response = match hal {
            Some(h) if h.ack_seq >= p.seq && h.clock == p.clock.code() => {
                Response::Done(format!("clock is {} from tick {}", p.clock.name(), h.tick))
            }
            _ if p.since.elapsed() > ACK_TIMEOUT => {
                Response::Error("the HAL did not confirm the clock change in time".into())
            }
            _ => return,
        };
        if let Some(p) = self.clock_change.take() {
            reply(&p.reply, &response);
        }
    }

    /// Ends the wait for an enable once the HAL has carried it out (its
    /// latched fault stays in its status until then), and answers the
    /// operator who asked with the drives' state as the HAL reports it.
    pub(super) fn answer_enable(&mut self) {
        let Some(e) = self.enabling.as_ref() else {
            return;
        };
        let hal = self.hal.as_ref().map(|(h, _)| *h);
        let response = match hal {
            Some(h) if h.ack_seq >= e.seq && h.drives_enabled != 0 => {
                Response::Done("drives enabled; the controller holds the current position".into())
            }
            Some(h) if h.ack_seq >= e.seq => Response::Error(format!(
                "the HAL kept the drives off: {}",
                channels::Fault::describe_code(h.fault)
            )),
            _ if e.since.elapsed() > ACK_TIMEOUT => {
                Response::Error("the HAL did not confirm the enable in time".into())
            }
            _ => return,
        };
        if let Some(e) = self.enabling.take() {
            reply(&e.reply, &response);
        }
    }

    pub(super) fn change_clock(&mut self, name: &str) -> Result<(u64, ClockMode), String> {
        let clock: ClockMode = name.parse()?;
        if self.starting.is_some() || self.running.is_some() {
            return Err(
                "a job is running: the clock changes between jobs (`cellctl abort` stops it)"
                    .into(),
            );
        }
        if self.clock_change.is_some() {
            return Err("a clock change is already in progress".into());
        }
        if !self.health().hal_alive {
            return Err("the HAL is not running".into());
        }
        Ok((self.hal_request_clock(clock), clock))
    }

    pub(super) fn serve(&mut self) {
        while let Ok(Some(req)) = self.ports.rpc.receive() {
            let decoded = rpc::decode::<Request>(req.payload());
            let response = match decoded {
                Err(e) => {
                    self.requests_rejected += 1;
                    Some(Response::Error(format!("request rejected: {e}")))
                }
                Ok(Request::Switch { controller }) => match self.switch(&controller) {
                    Ok((seq, law)) => {
                        self.switches.push(PendingSwitch {
                            seq,
                            law,
                            reply: req,
                            since: Instant::now(),
                        });
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::Run(r)) => match self.start_planning(r) {
                    Ok(p) => {
                        self.planning = Some((p, req));
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::ShadowStart(r)) => Some(match self.shadow_start(r) {
                    Ok(info) => Response::Shadow(info),
                    Err(e) => Response::Error(e),
                }),
                Ok(Request::ShadowStop) => Some(match self.shadow_stop() {
                    Ok(m) => Response::Done(m),
                    Err(e) => Response::Error(e),
                }),
                // The answer goes out once the HAL swapped (`answer_handover`).
                Ok(Request::Handover { rollback }) => match self.can_hand_over(rollback) {
                    Ok(()) => {
                        self.handover(rollback, req);
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::Clock { clock }) => match self.change_clock(&clock) {
                    Ok((seq, clock)) => {
                        self.clock_change = Some(PendingClock {
                            seq,
                            clock,
                            reply: req,
                            since: Instant::now(),
                        });
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(Request::Enable) => match self.enable() {
                    Ok(seq) => {
                        self.enabling = Some(Enabling {
                            seq,
                            since: Instant::now(),
                            reply: req,
                        });
                        continue;
                    }
                    Err(e) => Some(Response::Error(e)),
                },
                Ok(r) => Some(self.handle(r)),
            };
            if let Some(r) = response {
                reply(&req, &r);
            }
        }
    }

    pub(super) fn handle(&mut self, req: Request) -> Response {
        match req {
            Request::Status => Response::Status(self.status()),
            Request::Run(_) => Response::Error("internal: handled elsewhere".into()),
            Request::Job { job_id } => match self.job_report(job_id) {
                Some(r) => Response::Job(r),
                None => Response::Error(format!("no job {job_id} in this supervisor's memory")),
            },
            Request::Disable => Response::Done(self.disable()),
            Request::Abort => match self.abort() {
                Ok(m) => Response::Done(m),
                Err(e) => Response::Error(e),
            },
            Request::Switch { .. }
            | Request::Enable
            | Request::Clock { .. }
            | Request::ShadowStart(_)
            | Request::ShadowStop
            | Request::Handover { .. } => Response::Error("internal: handled elsewhere".into()),
        }
    }

    /// Sends an enable to the HAL when the state machine allows one; the
    /// request's sequence number.
    fn enable(&mut self) -> Result<u64, String> {
        // One answer waits at a time, as for a clock change: a second
        // request would otherwise leave the first caller unanswered.
        if self.enabling.is_some() {
            return Err("an enable is already in progress".into());
        }
        self.machine.enable(&self.health())?;
        let seq = self.hal_request(HalRequestKind::Enable);
        self.controller_request(ControllerRequestKind::Resync, 0);
        Ok(seq)
    }

    pub(super) fn disable(&mut self) -> String {
        self.fail_job("drives disabled by operator");
        self.machine.job_aborted();
        self.hal_request(HalRequestKind::Disable);
        "drives disabled".into()
    }

    pub(super) fn abort(&mut self) -> Result<String, String> {
        if self.running.is_none() && self.starting.is_none() && self.planning.is_none() {
            return Err("no job is running".into());
        }
        if let Some((p, answer)) = self.planning.take() {
            reply(
                &answer,
                &Response::Error(format!(
                    "job {} aborted by operator while planned",
                    p.job_id
                )),
            );
        }
        self.fail_job("aborted by operator");
        self.machine.job_aborted();
        Ok("job aborted; the controller holds position".into())
    }

    /// Abort and disable from the stop line (`cellctl abort|disable`).
    pub(super) fn serve_stop_line(&mut self) {
        let Some(line) = self.stop_line.take() else {
            return;
        };
        line.poll(|stop| match stop {
            Stop::Abort => self.abort(),
            Stop::Disable => Ok(self.disable()),
        });
        self.stop_line = Some(line);
    }

    pub(super) fn switch(&mut self, name: &str) -> Result<(u64, Law), String> {
        let law: Law = name.parse()?;
        self.machine.can_switch(&self.health())?;
        Ok((
            self.controller_request(ControllerRequestKind::Switch, law.code()),
            law,
        ))
    }

    /// Checks a run request and plans it in a worker thread: a long point
    /// set (or a file that reads slowly) never holds up this loop, and the
    /// answer goes out when the plan is ready (`finish_planning`).
    pub(super) fn start_planning(&mut self, r: RunRequest) -> Result<Planning, String> {
        self.check_can_run()?;
        let law: Option<Law> = r.controller.as_deref().map(str::parse).transpose()?;
        let ctl = self
            .ctl
            .as_ref()
            .map(|(c, _)| *c)
            .ok_or("controller not running")?;
        let lockstep = match self.clock() {
            Some(clock) => clock == ClockMode::Lockstep,
            None => return Err("the HAL has not said which clock it runs".into()),
        };
        let start_m = if lockstep {
            self.cfg.geometry.home_m
        } else {
            self.last_x_m
                .ok_or("no telemetry from the controller yet")?
        };
        let job_id = self.next_job.max(ctl.job_id.saturating_add(1));
        self.next_job = job_id.saturating_add(1);
        let (cfg, delta) = (self.cfg.clone(), self.delta.clone());
        let worker = std::thread::Builder::new()
            .name("planner".into())
            .spawn(move || {
                plan::plan(&cfg, &delta, job_id, &r, start_m, lockstep).map_err(|e| e.to_string())
            })
            .map_err(|e| format!("cannot start the planner: {e}"))?;
        Ok(Planning {
            job_id,
            law,
            worker,
            since: Instant::now(),
        })
    }

    /// Why a job cannot start now, if it cannot.
    pub(super) fn check_can_run(&self) -> Result<(), String> {
        self.machine.can_run(&self.health())?;
        if self.starting.is_some() || self.running.is_some() {
            return Err("a job is starting or running".into());
        }
        if self.planning.is_some() {
            return Err("a job is being planned".into());
        }
        if self.clock_change.is_some() {
            return Err("the clock is changing; try again in a moment".into());
        }
        match self.ctl.as_ref() {
            // The telemetry saw the last job's last sample consumed; a status
            // from before then says nothing about the ring now.
            Some((c, _)) if c.ref_buffered != 0 && c.tick > self.finished_at_tick => {
                Err("the controller still holds reference samples of a previous job".into())
            }
            Some(_) => Ok(()),
            None => Err("controller not running".into()),
        }
    }

    /// Answers the run request being planned once its plan is ready (or has
    /// taken too long), and starts the job.
    pub(super) fn finish_planning(&mut self) {
        let Some((p, _)) = self.planning.as_ref() else {
            return;
        };
        if !p.worker.is_finished() {
            if p.since.elapsed() > PLAN_TIMEOUT {
                let (_, answer) = self.planning.take().unwrap_or_else(|| unreachable!());
                // The worker ends by itself (every input is bounded); its plan
                // is dropped.
                reply(
                    &answer,
                    &Response::Error(format!(
                        "planning the job took longer than {} s; nothing was started",
                        PLAN_TIMEOUT.as_secs()
                    )),
                );
            }
            return;
        }
        let (p, answer) = self.planning.take().unwrap_or_else(|| unreachable!());
        let planned = match p.worker.join() {
            Ok(Ok(planned)) => planned,
            Ok(Err(e)) => return reply(&answer, &Response::Error(e)),
            Err(_) => {
                return reply(
                    &answer,
                    &Response::Error("the planner failed; nothing was started".into()),
                )
            }
        };
        // The cell may have changed while the plan was made.
        let response = match self.check_can_run() {
            Err(e) => Response::Error(format!("{e}; nothing was started")),
            Ok(()) => {
                tracing::info!(
                    job = p.job_id,
                    samples = planned.samples.len(),
                    name = %planned.name,
                    plan_ms = p.since.elapsed().as_secs_f64() * 1e3,
                    "job accepted"
                );
                let response = Response::Started {
                    job_id: p.job_id,
                    samples: planned.samples.len() as u64,
                    notes: planned.notes.clone(),
                };
                self.start(planned, p.law);
                response
            }
        };
        reply(&answer, &response);
    }

    /// Starts a planned job, switching the law first when it asks for another.
    pub(super) fn start(&mut self, planned: Planned, law: Option<Law>) {
        let current = self.ctl.as_ref().map(|(c, _)| c.law);
        match law {
            Some(l) if Some(l.code()) != current => {
                let seq = self.controller_request(ControllerRequestKind::Switch, l.code());
                self.machine.job_started();
                self.starting = Some(Starting {
                    planned,
                    seq,
                    since: Instant::now(),
                });
            }
            _ => self.begin(planned),
        }
    }
}

pub(super) fn reply(req: &RpcActive, r: &Response) {
    match rpc::encode(r) {
        Ok(bytes) => {
            if let Err(e) = ipc::respond(req, &bytes) {
                tracing::warn!("cannot answer an operator request: {e}");
                // Say so rather than leave the caller waiting for its timeout.
                let fallback = Response::Error(format!("the supervisor could not answer: {e}"));
                if let Ok(b) = rpc::encode(&fallback) {
                    let _ = ipc::respond(req, &b);
                }
            }
        }
        Err(e) => tracing::warn!("cannot encode a response: {e}"),
    }
}
