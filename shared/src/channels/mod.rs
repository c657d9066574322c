//! The channel contract: every service of the cell, declared once.
//!
//! Each `Spec` names the service, its payload type, rate, publisher, subscribers
//! and QoS. No service name string appears anywhere else in the code base.
//!
//! Real-time channels carry fixed-layout `#[repr(C)]` payloads; every payload
//! starts with `tick` and `time_ns` (cell time = tick * period), because
//! iceoryx2's own header carries neither. The operator RPC is the one channel
//! that carries bincode-encoded messages (see `rpc.rs`).

use crate::process::Process;
use crate::schema::{Field, Payload};
pub use crate::wire::{
    ClockMode, ControllerRequestKind, ControllerRole, Fault, HalRequestKind, HandoverReason, Law,
    LoopState, Refusal, Segment,
};
use core::marker::PhantomData;

mod payloads;
pub use payloads::*;

/// The controller's reference ring; the supervisor never has more in flight.
pub const REF_RING: usize = 1 << 16;
/// Samples kept behind the consumer for contour error look-back.
pub const REF_LOOKBACK: usize = 4096;
/// Reference samples the supervisor may have in flight (sent, not consumed):
/// 1.6 s at 20 kHz, to ride out a stalled supervisor. Half the ring, so that a
/// logger's subscriber buffer (the ring in blocks) still has half its room free
/// right after a job's first burst: about 0.1 s of a lockstep cell at full
/// speed in which the logger may go unscheduled without losing a block.
pub const REF_IN_FLIGHT: usize = REF_RING / 2;

/// Quality of service of a publish-subscribe channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a subscriber can hold before the oldest is overwritten.
    pub buffer: usize,
    /// Samples a late subscriber receives on connect.
    pub history: usize,
    /// true: a full subscriber loses its oldest sample, the publisher never blocks.
    pub safe_overflow: bool,
    pub max_publishers: usize,
    pub max_subscribers: usize,
}

/// Who publishes on a channel: a process, and the thread in it when that is
/// not its main (loop) thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Publisher {
    pub process: Process,
    pub thread: Option<&'static str>,
    /// Other programs that publish on the channel too, each its own samples.
    pub also: &'static [Process],
}

impl Publisher {
    const fn main(process: Process) -> Publisher {
        Publisher {
            process,
            thread: None,
            also: &[],
        }
    }

    const fn thread(process: Process, thread: &'static str) -> Publisher {
        Publisher {
            process,
            thread: Some(thread),
            also: &[],
        }
    }

    /// Every reader program, each publishing for itself.
    const fn readers() -> Publisher {
        Publisher {
            process: Process::Logger,
            thread: None,
            also: &[Process::View, Process::Bridge],
        }
    }

    /// Whether `process` (in `thread`, `None` for its main one) may publish here.
    pub fn admits(&self, process: &str, thread: Option<&str>) -> bool {
        (process == self.process.name() && thread == self.thread)
            || self.also.iter().any(|p| p.name() == process)
    }
}

impl std::fmt::Display for Publisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.thread {
            Some(t) => write!(f, "{} ({t} thread)", self.process)?,
            None => f.write_str(self.process.name())?,
        }
        for p in self.also {
            write!(f, ", {p}")?;
        }
        Ok(())
    }
}

/// A typed channel: the service plus what it carries and who uses it. The
/// processes named here are the ones that open it (`tests/tests/contract.rs`
/// checks them against a running cell).
pub struct Spec<T> {
    pub name: &'static str,
    pub rate: &'static str,
    pub publisher: Publisher,
    pub subscribers: &'static [Process],
    pub qos: Qos,
    _payload: PhantomData<fn() -> T>,
}

impl<T: Payload> Spec<T> {
    const fn new(
        name: &'static str,
        rate: &'static str,
        publisher: Publisher,
        subscribers: &'static [Process],
        qos: Qos,
    ) -> Self {
        Self {
            name,
            rate,
            publisher,
            subscribers,
            qos,
            _payload: PhantomData,
        }
    }

    /// The type-erased description used by `cellctl schema`, the logger and docs.
    pub fn info(&self) -> ChannelInfo {
        ChannelInfo {
            name: self.name,
            type_name: T::TYPE_NAME,
            size: core::mem::size_of::<T>(),
            align: core::mem::align_of::<T>(),
            rate: self.rate,
            publisher: self.publisher,
            subscribers: self.subscribers,
            qos: self.qos,
            fields: T::fields,
        }
    }
}

/// A channel without its payload type: what discovery and schema need.
#[derive(Clone, Copy)]
pub struct ChannelInfo {
    pub name: &'static str,
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub rate: &'static str,
    pub publisher: Publisher,
    pub subscribers: &'static [Process],
    pub qos: Qos,
    pub fields: fn() -> Vec<Field>,
}

impl ChannelInfo {
    /// The subscribers as text: "cell-supervisor, cell-logger".
    pub fn subscribers_text(&self) -> String {
        Process::names(self.subscribers, ", ")
    }
}

/// The operator's request-response service: bincode `rpc::Request` and
/// `rpc::Response` as bytes.
pub struct RpcSpec {
    pub name: &'static str,
    pub server: Process,
    pub clients: &'static [Process],
    /// Clients served at once. iceoryx2 0.10 reserves the server's response
    /// memory for all of them (about 1.5 MB each) and cannot drop a live idle
    /// client: `cellctl` holds its slot only while it runs, and abort and
    /// disable do not need one (`stopline`).
    pub max_clients: usize,
    pub max_active_requests_per_client: usize,
    pub max_response_buffer: usize,
    /// The largest encoded request and answer [bytes]. The answers' segment is
    /// fixed-size: with a growing one iceoryx2 0.10 walks every possible
    /// segment each time a client leaves, which cost the supervisor about a
    /// third of a core with `cellctl` polling (measured with perf).
    pub max_request_bytes: usize,
    pub max_response_bytes: usize,
}

pub const RPC: RpcSpec = RpcSpec {
    name: "cell/supervisor/rpc",
    server: Process::Supervisor,
    clients: &[Process::Cellctl],
    max_clients: 32,
    max_active_requests_per_client: 2,
    max_response_buffer: 2,
    max_request_bytes: 16 * 1024,
    max_response_bytes: 64 * 1024,
};

/// The loop channels admit the publishers this table names and no more: a
/// second HAL, a third controller or an impostor beyond them is refused its
/// port, by name (`ipc::IpcError::Taken`).
const RT: Qos = Qos {
    buffer: 4,
    history: 0,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 4,
};
const STATUS: Qos = Qos {
    buffer: 256,
    history: 1,
    safe_overflow: true,
    max_publishers: 2,
    max_subscribers: 16,
};
const REQUEST: Qos = Qos {
    buffer: 16,
    history: 0,
    safe_overflow: true,
    max_publishers: 4,
    max_subscribers: 4,
};

pub const FEEDBACK: Spec<HalFeedback> = Spec::new(
    "cell/hal/feedback",
    "20 kHz (one per tick)",
    Publisher::main(Process::Hal),
    &[Process::Controller],
    RT,
);
/// Every controller process publishes its answers here, the live one and a
/// shadow beside it; the HAL applies only the live one's, by `pid`
/// (`HalFeedback::live_pid`), and names any other (`HalStatus::foreign_pid`).
/// A third publisher is refused its port.
pub const COMMAND: Spec<CurrentCommand> = Spec::new(
    "cell/controller/command",
    "20 kHz (one per feedback and controller)",
    Publisher::main(Process::Controller),
    &[Process::Hal, Process::Controller],
    Qos {
        max_publishers: 2,
        ..RT
    },
);
pub const REFERENCE: Spec<ReferenceBlock> = Spec::new(
    "cell/supervisor/reference",
    "bursts, at most REF_IN_FLIGHT samples ahead",
    Publisher::main(Process::Supervisor),
    &[Process::Controller, Process::Logger],
    Qos {
        buffer: REF_RING / REF_BLOCK,
        history: 0,
        safe_overflow: true,
        max_publishers: 4,
        max_subscribers: 8,
    },
);
/// The same blocks as `REFERENCE`, with the last ring's worth kept for a
/// subscriber that comes late: a shadow controller rebuilds the live one's
/// reference ring from it.
pub const REFERENCE_HISTORY: Spec<ReferenceBlock> = Spec::new(
    "cell/supervisor/reference_history",
    "as cell/supervisor/reference",
    Publisher::main(Process::Supervisor),
    &[Process::Controller],
    Qos {
        buffer: REF_RING / REF_BLOCK,
        history: REF_RING / REF_BLOCK,
        safe_overflow: true,
        max_publishers: 1,
        max_subscribers: 2,
    },
);
/// The live controller's state at a tick boundary, for the shadow that
/// takes it up.
pub const SNAPSHOT: Spec<ControllerSnapshot> = Spec::new(
    "cell/controller/snapshot",
    "once per shadow start",
    Publisher::thread(Process::Controller, "telemetry"),
    &[Process::Controller, Process::Logger],
    Qos {
        buffer: 4,
        history: 1,
        safe_overflow: true,
        max_publishers: 3,
        max_subscribers: 3,
    },
);
pub const TELEMETRY: Spec<TelemetryBlock> = Spec::new(
    "cell/controller/telemetry",
    "1 kHz blocks of 20 ticks",
    Publisher::thread(Process::Controller, "telemetry"),
    &[Process::Supervisor, Process::Logger, Process::Cellctl],
    // 2048 blocks ride out about 2 s of a subscriber that does not drain;
    // iceoryx2 sizes the publisher's pool for every subscriber's buffer full
    // (8 x 2048 x 8.8 kB), so more would cost memory for no use.
    Qos {
        buffer: 2048,
        history: 0,
        safe_overflow: true,
        max_publishers: 2,
        max_subscribers: 8,
    },
);
/// The shadow's telemetry: what it computed each tick, commands included,
/// beside the live controller's on `TELEMETRY`.
pub const SHADOW_TELEMETRY: Spec<TelemetryBlock> = Spec::new(
    "cell/controller/shadow_telemetry",
    "1 kHz blocks of 20 ticks while a shadow runs",
    Publisher::thread(Process::Controller, "telemetry"),
    &[Process::Logger, Process::Cellctl],
    Qos {
        buffer: 2048,
        history: 0,
        safe_overflow: true,
        max_publishers: 2,
        max_subscribers: 4,
    },
);
/// Every controller process's status, each with its `role`.
pub const CONTROLLER_STATUS: Spec<ControllerStatus> = Spec::new(
    "cell/controller/status",
    "200 Hz wall clock per controller",
    Publisher::thread(Process::Controller, "telemetry"),
    &[Process::Supervisor, Process::Logger, Process::Cellctl],
    Qos {
        max_publishers: 3,
        ..STATUS
    },
);
pub const HAL_STATUS: Spec<HalStatus> = Spec::new(
    "cell/hal/status",
    "200 Hz wall clock",
    Publisher::thread(Process::Hal, "status"),
    &[Process::Supervisor, Process::Logger, Process::Cellctl],
    STATUS,
);
pub const HAL_REQUEST: Spec<HalRequest> = Spec::new(
    "cell/supervisor/hal_request",
    "on operator command",
    Publisher::main(Process::Supervisor),
    &[Process::Hal, Process::Logger],
    REQUEST,
);
pub const CONTROLLER_REQUEST: Spec<ControllerRequest> = Spec::new(
    "cell/supervisor/controller_request",
    "on operator command",
    Publisher::main(Process::Supervisor),
    &[Process::Controller, Process::Logger],
    REQUEST,
);
pub const SUPERVISOR_STATE: Spec<SupervisorState> = Spec::new(
    "cell/supervisor/state",
    "20 Hz wall clock",
    Publisher::main(Process::Supervisor),
    &[Process::Logger, Process::Cellctl],
    STATUS,
);
pub const READER_STATUS: Spec<ReaderStatus> = Spec::new(
    "cell/readers/status",
    "2 Hz wall clock per reader",
    Publisher::readers(),
    &[Process::Supervisor, Process::Logger, Process::Cellctl],
    // Many publishers, each with a few samples a second: a small buffer per
    // subscriber holds several seconds of all of them.
    Qos {
        buffer: 64,
        history: 0,
        safe_overflow: true,
        max_publishers: 16,
        max_subscribers: 8,
    },
);

/// Every publish-subscribe channel of the cell.
pub fn all() -> Vec<ChannelInfo> {
    vec![
        FEEDBACK.info(),
        COMMAND.info(),
        REFERENCE.info(),
        REFERENCE_HISTORY.info(),
        TELEMETRY.info(),
        SHADOW_TELEMETRY.info(),
        SNAPSHOT.info(),
        CONTROLLER_STATUS.info(),
        HAL_STATUS.info(),
        HAL_REQUEST.info(),
        CONTROLLER_REQUEST.info(),
        SUPERVISOR_STATE.info(),
        READER_STATUS.info(),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_payload_starts_with_tick_and_time() {
        for c in all() {
            let f = (c.fields)();
            assert_eq!((f[0].name.as_str(), f[0].offset), ("tick", 0), "{}", c.name);
            assert_eq!(
                (f[1].name.as_str(), f[1].offset),
                ("time_ns", 8),
                "{}",
                c.name
            );
        }
    }

    #[test]
    fn schema_covers_every_byte_once() {
        let widths = |t: &str| match t {
            "u8" | "i8" | "bool" => 1,
            "u16" | "i16" => 2,
            "u32" | "i32" | "f32" => 4,
            _ => 8,
        };
        for c in all() {
            let mut fields = (c.fields)();
            fields.sort_by_key(|f| f.offset);
            let mut end = 0;
            for f in &fields {
                assert_eq!(
                    f.offset, end,
                    "{}: gap or overlap before {}",
                    c.name, f.name
                );
                end = f.offset + widths(f.ty) * f.count;
            }
            assert_eq!(end, c.size, "{}: schema does not cover the payload", c.name);
        }
    }

    #[test]
    fn names_are_unique() {
        let mut names: Vec<_> = all().iter().map(|c| c.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), all().len());
        assert!(!names.contains(&RPC.name));
    }
}
