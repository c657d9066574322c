//! A shadow controller beside the live one, and hand-overs between them.
//!
//! The supervisor starts the candidate process (`cellctl shadow start`),
//! names it to the HAL once it runs, and asks the HAL to swap live and
//! shadow (`cellctl handover`); the HAL swaps between two samples and
//! counts. Within `handover.window_ms` after a hand-over the HAL hands back
//! by itself, on missed commands or a command flagged `OVER_BOUND` or
//! `OVER_TRACKING` (the new live controller's contour or tracking error
//! passed its bound), and the supervisor reports it.

use super::serve::reply;
use super::{Supervisor, ACK_TIMEOUT};
use cell_shared::channels::{
    ControllerRole, ControllerStatus, HalRequest, HalRequestKind, HandoverReason, Law,
};
use cell_shared::config::CellConfig;
use cell_shared::ipc::RpcActive;
use cell_shared::rpc::{HandoverInfo, Response, ShadowInfo, ShadowStart};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How long telemetry around a hand-over may wait for the former live
/// controller's last block, which can come after the new one's first.
pub const REORDER_HOLD: Duration = Duration::from_millis(100);
/// A hand-over asked for this recently may still reorder telemetry.
const REORDER_AFTER: Duration = Duration::from_secs(2);

/// The shadow as this supervisor manages it.
#[derive(Default)]
pub struct Shadow {
    /// The candidate process this supervisor started, until it is reaped.
    child: Option<Child>,
    /// The candidate or shadow this supervisor knows of (0 none).
    pid: u32,
    binary: String,
    config: String,
    /// The SHADOW request naming it, once sent.
    named: Option<u64>,
    /// Its own status.
    status: Option<(ControllerStatus, Instant)>,
    pending: Option<PendingHandover>,
    last_swap_request: Option<Instant>,
    /// How the last candidate ended, when this supervisor saw it.
    ended: String,
    /// Swaps seen in the HAL's counters (hand-overs, rollbacks).
    seen: (u64, u64),
}

struct PendingHandover {
    seq: u64,
    reply: Option<RpcActive>,
    since: Instant,
}

impl Drop for Shadow {
    /// A candidate this supervisor started ends with it.
    fn drop(&mut self) {
        if let Some(child) = self.child.as_mut() {
            // SAFETY: a plain signal to our own child.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let _ = child.wait();
        }
    }
}

impl Shadow {
    /// A hand-over was asked for and is not answered yet.
    pub(crate) fn handover_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Telemetry may come out of order: a hand-over was asked for lately.
    pub fn reordering(&self) -> bool {
        self.last_swap_request
            .is_some_and(|t| t.elapsed() < REORDER_AFTER)
    }
}

impl Supervisor {
    /// A controller status, to the live one's place or the shadow's. Before
    /// the HAL has adopted any, the only controller is taken as live.
    pub(crate) fn take_controller_status(&mut self, s: ControllerStatus, now: Instant) {
        match ControllerRole::try_from(s.role) {
            Ok(ControllerRole::Live) => self.ctl = Some((s, now)),
            Ok(ControllerRole::Unowned) if s.live_pid == 0 => self.ctl = Some((s, now)),
            Ok(ControllerRole::Shadow | ControllerRole::Candidate) => {
                self.shadow.status = Some((s, now));
                if self.shadow.pid == 0 {
                    // A shadow this supervisor did not start (it was the
                    // live one before a hand-over).
                    self.shadow.pid = s.pid;
                }
            }
            _ => {}
        }
    }

    /// Each cycle: reap the candidate, name it once it runs, answer a
    /// hand-over the HAL carried out, count the HAL's own rollbacks.
    pub(crate) fn tend_shadow(&mut self) {
        if let Some(child) = self.shadow.child.as_mut() {
            if let Ok(Some(status)) = child.try_wait() {
                let pid = child.id();
                self.shadow.ended = format!("the candidate (pid {pid}) exited: {status}");
                tracing::warn!("{}", self.shadow.ended);
                self.shadow.child = None;
                if self.shadow.pid == pid {
                    self.forget_shadow();
                }
            }
        }
        let hal = self.hal.as_ref().map(|(h, _)| *h);
        let candidate = self.shadow.status.as_ref().is_some_and(|(s, _)| {
            s.pid == self.shadow.pid && s.role == ControllerRole::Candidate.code()
        });
        if candidate && self.shadow.named.is_none() {
            let pid = self.shadow.pid;
            self.shadow.named = Some(self.shadow_request(HalRequestKind::Shadow, pid, 0));
            tracing::info!(pid, "naming the candidate the shadow");
        }
        let Some(h) = hal else {
            return;
        };
        if h.shadow_pid == 0 && self.shadow.named.is_some_and(|seq| h.ack_seq >= seq) {
            // The HAL dropped it (silent, garbage, stopped).
            if self.shadow.pid != 0 && h.shadow_end_pid == self.shadow.pid {
                self.shadow.ended = format!(
                    "the HAL dropped the shadow (pid {}): {}",
                    h.shadow_end_pid,
                    HandoverReason::try_from(h.shadow_end).map_or("unknown", |r| r.name())
                );
                self.forget_shadow();
            }
        }
        if h.shadow_pid != 0 && h.shadow_pid != self.shadow.pid {
            // After a swap the shadow is the former live controller.
            self.shadow.pid = h.shadow_pid;
            self.shadow.named = Some(h.ack_seq);
            self.shadow.status = None;
        }
        let swaps = (h.handovers, h.rollbacks);
        if swaps.1 > self.shadow.seen.1 {
            let why = HandoverReason::try_from(h.handover_reason).map_or("unknown", |r| r.name());
            tracing::warn!(tick = h.handover_tick, "rolled back: {why}");
            if let Some(run) = self.running.as_mut() {
                run.rollback_reasons.push(why.to_string());
            }
        }
        self.shadow.seen = swaps;
        self.answer_handover(&h);
    }

    fn forget_shadow(&mut self) {
        self.shadow.pid = 0;
        self.shadow.named = None;
        self.shadow.status = None;
    }

    fn answer_handover(&mut self, h: &cell_shared::channels::HalStatus) {
        let Some(p) = self.shadow.pending.as_ref() else {
            return;
        };
        // Done once the HAL swapped and the new live controller says so
        // itself: `cellctl status` right after shows it.
        let reported = self.ctl.as_ref().is_some_and(|(c, _)| c.pid == h.live_pid);
        let response = if h.ack_seq >= p.seq && reported {
            let reason =
                HandoverReason::try_from(h.handover_reason).unwrap_or(HandoverReason::None);
            tracing::info!(
                tick = h.handover_tick,
                live = h.live_pid,
                "handed over ({reason})"
            );
            Response::Handover(self.handover_info())
        } else if p.since.elapsed() > ACK_TIMEOUT {
            Response::Error(
                "the HAL did not carry the hand-over out: the shadow is gone or was replaced"
                    .into(),
            )
        } else {
            return;
        };
        if let Some(PendingHandover {
            reply: Some(req), ..
        }) = self.shadow.pending.take()
        {
            reply(&req, &response);
        }
    }

    /// `cellctl shadow start`: the candidate process, started now; it
    /// becomes the shadow once it runs (`tend_shadow`).
    pub(crate) fn shadow_start(&mut self, r: ShadowStart) -> Result<ShadowInfo, String> {
        let h = self.health();
        if !h.hal_alive || !h.controller_alive {
            return Err(
                "the HAL and a live controller must run to try a shadow beside them".into(),
            );
        }
        if self.shadow.pid != 0 || self.hal.as_ref().is_some_and(|(h, _)| h.shadow_pid != 0) {
            return Err(format!(
                "a shadow runs already (pid {}): `cellctl shadow stop` ends it",
                self.shadow.pid
            ));
        }
        let law: Option<Law> = r.law.as_deref().map(str::parse).transpose()?;
        let binary = match r.binary {
            Some(b) => PathBuf::from(b),
            None => sibling("cell-controller")?,
        };
        check_binary(&binary)?;
        let config = r.config.unwrap_or_else(|| self.config_file.clone());
        CellConfig::load(Path::new(&config)).map_err(|e| format!("the candidate's config: {e}"))?;
        let mut cmd = Command::new(&binary);
        cmd.arg("--shadow").arg("--config").arg(&config);
        if let Some(l) = law {
            cmd.arg("--controller").arg(l.name());
        }
        // SAFETY: async-signal-safe calls only, between fork and exec.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                unbind_from_the_supervisor();
                Ok(())
            });
        }
        let child = cmd
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| format!("starting {}: {e}", binary.display()))?;
        let pid = child.id();
        tracing::info!(pid, binary = %binary.display(), "candidate controller started");
        let sh = &mut self.shadow;
        sh.child = Some(child);
        sh.pid = pid;
        sh.binary = binary.display().to_string();
        sh.config = config;
        sh.named = None;
        sh.status = None;
        sh.ended.clear();
        Ok(self
            .shadow_info()
            .unwrap_or_else(|| unreachable!("just started")))
    }

    /// `cellctl shadow stop`: the HAL forgets the shadow, its process is
    /// asked to stop.
    pub(crate) fn shadow_stop(&mut self) -> Result<String, String> {
        let hal_shadow = self.hal.as_ref().map_or(0, |(h, _)| h.shadow_pid);
        let pid = if hal_shadow != 0 {
            hal_shadow
        } else {
            self.shadow.pid
        };
        if pid == 0 {
            return Err("no shadow runs".into());
        }
        self.shadow_request(HalRequestKind::Shadow, 0, 0);
        // SAFETY: a plain signal to a process of ours that the HAL named.
        unsafe { libc::kill(pid as i32, libc::SIGTERM) };
        self.shadow.ended = format!("stopped by the operator (pid {pid})");
        self.forget_shadow();
        Ok(format!("shadow (pid {pid}) stopped"))
    }

    /// `cellctl handover [--rollback]`, `can_hand_over` first: asks the HAL
    /// to swap; the answer goes out once it did (`answer_handover`).
    pub(crate) fn handover(&mut self, rollback: bool, req: RpcActive) {
        let h = self.hal.as_ref().map(|(h, _)| *h).unwrap_or_default();
        let reason = match rollback {
            true => HandoverReason::Rollback,
            false => HandoverReason::Operator,
        };
        let seq = self.shadow_request(HalRequestKind::Handover, h.shadow_pid, reason.code());
        self.shadow.pending = Some(PendingHandover {
            seq,
            reply: Some(req),
            since: Instant::now(),
        });
    }

    pub(crate) fn can_hand_over(&self, rollback: bool) -> Result<(), String> {
        let Some((h, _)) = self.hal.as_ref() else {
            return Err("the HAL is not running".into());
        };
        if h.shadow_pid == 0 {
            return Err("no shadow to hand over to: `cellctl shadow start` starts one".into());
        }
        // A candidate answers only once it has taken the live state up:
        // the HAL counting its answers says so (the former live controller
        // after a hand-over answers from its first tick as the shadow).
        if h.shadow_ticks == 0 {
            return Err(format!(
                "the shadow (pid {}) has not taken up the live state yet",
                h.shadow_pid
            ));
        }
        if rollback && h.handovers == 0 {
            return Err("nothing to roll back: no hand-over yet".into());
        }
        if self.shadow.pending.is_some() {
            return Err("a hand-over is in progress".into());
        }
        Ok(())
    }

    /// The HAL's hand-overs and rollbacks so far.
    pub(crate) fn shadow_swaps(&self) -> (u64, u64) {
        self.hal
            .as_ref()
            .map_or((0, 0), |(h, _)| (h.handovers, h.rollbacks))
    }

    fn shadow_request(&mut self, kind: HalRequestKind, pid: u32, reason: u32) -> u64 {
        if kind == HalRequestKind::Handover {
            self.shadow.last_swap_request = Some(Instant::now());
        }
        self.send_hal(HalRequest {
            kind: kind.code(),
            pid,
            reason,
            ..HalRequest::default()
        })
    }

    pub(crate) fn shadow_reordering(&self) -> bool {
        self.shadow.reordering()
    }

    /// The shadow for `cellctl status`; `None` without one.
    pub(crate) fn shadow_info(&self) -> Option<ShadowInfo> {
        let h = self.hal.as_ref().map(|(h, _)| *h).unwrap_or_default();
        let pid = if h.shadow_pid != 0 {
            h.shadow_pid
        } else {
            self.shadow.pid
        };
        if pid == 0 {
            return None;
        }
        let own = self
            .shadow
            .status
            .as_ref()
            .map(|(s, _)| s)
            .filter(|s| s.pid == pid);
        let computing =
            h.shadow_pid == pid && own.is_some_and(|s| s.role == ControllerRole::Shadow.code());
        let n = h.shadow_compared.max(1) as f64;
        let ours = pid == self.shadow.pid && self.shadow.child.is_some();
        Some(ShadowInfo {
            pid,
            state: if computing { "shadow" } else { "candidate" }.into(),
            law: own
                .and_then(|s| Law::try_from(s.law).ok())
                .map_or("none", Law::name)
                .into(),
            binary: if ours {
                self.shadow.binary.clone()
            } else {
                String::new()
            },
            config: if ours {
                self.shadow.config.clone()
            } else {
                String::new()
            },
            since_tick: h.shadow_since_tick,
            ticks: if computing { h.shadow_ticks } else { 0 },
            missed: if computing { h.shadow_missed } else { 0 },
            compared: if computing { h.shadow_compared } else { 0 },
            diff_max_a: h.shadow_diff_max_a,
            diff_mean_a: h.shadow_diff_sum_a.map(|x| x / n),
        })
    }

    pub(crate) fn handover_info(&self) -> HandoverInfo {
        let h = self.hal.as_ref().map(|(h, _)| *h).unwrap_or_default();
        let name = |code: u32| HandoverReason::try_from(code).map_or("unknown", |r| r.name());
        HandoverInfo {
            tick: h.handover_tick,
            asked_tick: h.handover_asked_tick,
            trigger_tick: h.handover_trigger_tick,
            live_pid: h.live_pid,
            shadow_pid: h.shadow_pid,
            handovers: h.handovers,
            rollbacks: h.rollbacks,
            reason: if h.handovers + h.rollbacks == 0 {
                String::new()
            } else {
                name(h.handover_reason).into()
            },
            shadow_end: if !self.shadow.ended.is_empty() {
                self.shadow.ended.clone()
            } else if h.shadow_end_pid != 0 {
                format!("pid {}: {}", h.shadow_end_pid, name(h.shadow_end))
            } else {
                String::new()
            },
            foreign_commands: h.foreign_commands,
            foreign_pid: h.foreign_pid,
        }
    }
}

/// The candidate must not inherit the supervisor's place: it keeps off the
/// loops' CPU at a helper's nice, and a shadow runs on that CPU beside the
/// live loop. Every CPU and nice 0, from which the candidate places itself.
fn unbind_from_the_supervisor() {
    // SAFETY: plain syscalls on this (forked) process with a valid set.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for cpu in 0..libc::CPU_SETSIZE as usize {
            libc::CPU_SET(cpu, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        libc::setpriority(libc::PRIO_PROCESS, 0, 0);
    }
}

/// A program beside this one's binary.
fn sibling(name: &str) -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("finding this binary: {e}"))?;
    Ok(exe.with_file_name(name))
}

/// Refuses what cannot be a controller binary, by name.
fn check_binary(path: &Path) -> Result<(), String> {
    use std::os::unix::fs::PermissionsExt;
    let meta = std::fs::metadata(path)
        .map_err(|e| format!("the candidate binary {}: {e}", path.display()))?;
    if !meta.is_file() {
        return Err(format!(
            "the candidate binary {} is not a file",
            path.display()
        ));
    }
    if meta.permissions().mode() & 0o111 == 0 {
        return Err(format!(
            "the candidate binary {} is not executable",
            path.display()
        ));
    }
    Ok(())
}
