//! Typed subscribers behind one type-erased interface, and channel selection.
//!
//! iceoryx2 checks the payload type when a port opens a service, so a subscriber
//! needs the Rust type of each channel. The contract's channel list is fixed, so
//! one macro line per `Spec` maps a service name to a generic `open::<T>`, and a
//! test checks that the table covers `channels::all()`.
//!
//! The logger only ever *opens* services (never `open_or_create`): a logger
//! must not bring a channel into being, and it keeps no service of a stopped cell
//! alive beyond its own ports. It takes the largest buffer the service allows,
//! so it rides out stalls of seconds on telemetry (4096 blocks = 4 s).
//!
//! The loop channels (`cell/hal/feedback`, `cell/controller/command`) are not
//! recordable: they are published from the 20 kHz threads, and a new subscriber
//! makes the publisher's next `send()` set the connection up (tens of us), which
//! would cost the loop a cycle. Their content is in the telemetry blocks.

use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels::{self, ChannelInfo, Spec};
use cell_shared::ipc::{CellNode, Sub};
use cell_shared::schema::Payload;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use std::fmt::Debug;

/// Channels published from a real-time loop thread: never subscribed.
pub const LOOP_CHANNELS: [&str; 2] = [channels::FEEDBACK.name, channels::COMMAND.name];

/// Channels no reader records either: the reference history carries the
/// reference's own blocks again, and its few subscriber slots are the
/// shadow controllers'.
pub const NOT_RECORDED: [&str; 1] = [channels::REFERENCE_HISTORY.name];

/// A subscriber that hands out the raw bytes of each sample.
pub trait Tap {
    fn info(&self) -> &ChannelInfo;
    /// Samples the subscriber holds before safe overflow drops the oldest.
    fn buffer(&self) -> usize;
    /// Copies every waiting sample out through `out`; returns how many.
    fn drain(&mut self, out: &mut dyn FnMut(&[u8])) -> Result<usize>;
}

struct Typed<T: Payload + Debug + ZeroCopySend> {
    sub: Sub<T>,
    info: ChannelInfo,
    buffer: usize,
}

impl<T: Payload + Debug + ZeroCopySend> Tap for Typed<T> {
    fn info(&self) -> &ChannelInfo {
        &self.info
    }

    fn buffer(&self) -> usize {
        self.buffer
    }

    fn drain(&mut self, out: &mut dyn FnMut(&[u8])) -> Result<usize> {
        let mut n = 0;
        while let Some(s) = self
            .sub
            .receive()
            .map_err(|e| anyhow!("receiving on {}: {e:?}", self.info.name))?
        {
            let p: &T = s.payload();
            // SAFETY: payloads are #[repr(C)] plain data whose schema covers every
            // byte (explicit `_pad` fields, tested in cell-shared), so all
            // `size_of::<T>()` bytes are initialised; the slice lives as long as `s`.
            let bytes = unsafe {
                core::slice::from_raw_parts(p as *const T as *const u8, core::mem::size_of::<T>())
            };
            out(bytes);
            n += 1;
        }
        Ok(n)
    }
}

/// A channel whose subscriber slots are all taken: the cell runs, but this
/// reader cannot join it until another leaves.
#[derive(Debug, thiserror::Error)]
#[error("the cell runs, but all {max} subscriber slots of {channel} are taken by other readers (its max_subscribers in the channel table, shared/src/channels/mod.rs; `cellctl services` counts them): stop a logger, view or bridge and retry")]
pub struct Full {
    pub channel: &'static str,
    pub max: usize,
}

fn open<T: Payload + Debug + ZeroCopySend>(
    node: &CellNode,
    spec: &Spec<T>,
) -> Result<Box<dyn Tap>> {
    let name =
        ServiceName::new(spec.name).map_err(|e| anyhow!("service name {}: {e:?}", spec.name))?;
    let factory = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .open()
        .map_err(|e| anyhow!("opening {}: {e:?}", spec.name))?;
    let buffer = factory.static_config().subscriber_max_buffer_size();
    let sub = factory
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| match e {
            SubscriberCreateError::ExceedsMaxSupportedSubscribers => anyhow::Error::new(Full {
                channel: spec.name,
                max: factory.static_config().max_subscribers(),
            }),
            e => anyhow!("subscribing to {}: {e:?}", spec.name),
        })?;
    Ok(Box::new(Typed {
        sub,
        info: spec.info(),
        buffer,
    }))
}

macro_rules! tap_table {
    ($($spec:ident),* $(,)?) => {
        /// Subscribes to the live contract channel `name`; `None` for a name the
        /// contract does not have.
        pub fn open_tap(node: &CellNode, name: &str) -> Option<Result<Box<dyn Tap>>> {
            $( if name == channels::$spec.name { return Some(open(node, &channels::$spec)); } )*
            None
        }
        #[cfg(test)]
        const TABLE: &[&str] = &[$(channels::$spec.name),*];
    };
}

tap_table!(
    FEEDBACK,
    COMMAND,
    REFERENCE,
    REFERENCE_HISTORY,
    TELEMETRY,
    SHADOW_TELEMETRY,
    SNAPSHOT,
    CONTROLLER_STATUS,
    HAL_STATUS,
    HAL_REQUEST,
    CONTROLLER_REQUEST,
    SUPERVISOR_STATE,
    READER_STATUS,
);

/// Every channel a logger may record: the contract less the loop channels (the
/// operator RPC is not in `channels::all()`).
pub fn recordable() -> Vec<ChannelInfo> {
    channels::all()
        .into_iter()
        .filter(|c| !LOOP_CHANNELS.contains(&c.name) && !NOT_RECORDED.contains(&c.name))
        .collect()
}

/// Resolves `--channels`: full names or unambiguous suffixes after a `/`
/// (`telemetry`, `hal/status`). Empty means every recordable channel.
pub fn select(requested: &[String]) -> Result<Vec<ChannelInfo>> {
    let all = recordable();
    if requested.is_empty() {
        return Ok(all);
    }
    let valid = || all.iter().map(|c| c.name).collect::<Vec<_>>().join(", ");
    let mut out: Vec<ChannelInfo> = Vec::new();
    for r in requested {
        let r = r.trim().trim_matches('/');
        if r.is_empty() {
            continue;
        }
        if LOOP_CHANNELS
            .iter()
            .any(|l| *l == r || l.ends_with(&format!("/{r}")))
        {
            bail!(
                "channel '{r}' is published from the 20 kHz loop: subscribing would cost the loop a cycle; \
                 its content is in cell/controller/telemetry (valid channels: {})",
                valid()
            );
        }
        let hits: Vec<&ChannelInfo> = all
            .iter()
            .filter(|c| c.name == r || c.name.ends_with(&format!("/{r}")))
            .collect();
        match hits.as_slice() {
            [one] => {
                if !out.iter().any(|c| c.name == one.name) {
                    out.push(**one);
                }
            }
            [] => bail!("unknown channel '{r}' (valid channels: {})", valid()),
            many => bail!(
                "channel '{r}' is ambiguous: {} (give more of the name)",
                many.iter().map(|c| c.name).collect::<Vec<_>>().join(", ")
            ),
        }
    }
    if out.is_empty() {
        bail!("no channel given (valid channels: {})", valid());
    }
    Ok(out)
}

/// A channel of a remote cell, through its bridge (`remote::channel_key`).
struct Remote {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    info: ChannelInfo,
}

/// Samples a remote tap holds before zenoh makes the bridge wait: 4 s of
/// telemetry.
const REMOTE_BUFFER: usize = 4096;

impl Tap for Remote {
    fn info(&self) -> &ChannelInfo {
        &self.info
    }

    fn buffer(&self) -> usize {
        REMOTE_BUFFER
    }

    fn drain(&mut self, out: &mut dyn FnMut(&[u8])) -> Result<usize> {
        let mut n = 0;
        while let Ok(Some(s)) = self.sub.try_recv() {
            out(&cell_shared::remote::payload(&s));
            n += 1;
        }
        Ok(n)
    }
}

/// Subscribes to channel `info` of the remote cell `cell`.
pub fn open_remote(
    remote: &cell_shared::remote::Remote,
    cell: &str,
    info: &ChannelInfo,
) -> Result<Box<dyn Tap>> {
    let key = cell_shared::remote::channel_key(cell, info.name);
    let sub = remote
        .subscribe(&key, REMOTE_BUFFER)
        .with_context(|| format!("subscribing to {key}"))?;
    Ok(Box::new(Remote { sub, info: *info }))
}

/// A reader's channels, each subscribed to once its service is there (the
/// cell may start after the reader, or restart under it).
pub struct Attach {
    node: CellNode,
    /// In the order asked for; `None` until attached.
    pub taps: Vec<(ChannelInfo, Option<Box<dyn Tap>>)>,
    last_scan: Option<std::time::Instant>,
}

impl Attach {
    /// The node the taps are on, for a reader's other ports (its beacon).
    pub fn node(&self) -> &CellNode {
        &self.node
    }

    /// How often channels not attached yet are looked for.
    pub const RESCAN: std::time::Duration = std::time::Duration::from_millis(500);

    pub fn new(domain: &str, role: &str, wanted: Vec<ChannelInfo>) -> Result<Attach> {
        Ok(Attach {
            node: logger_node(domain, role)?,
            taps: wanted.into_iter().map(|c| (c, None)).collect(),
            last_scan: None,
        })
    }

    /// At most every `RESCAN`: opens the wanted channels that have appeared;
    /// returns their indexes. A channel that fails to open is tried again.
    pub fn rescan(&mut self) -> Vec<usize> {
        if self.last_scan.is_some_and(|t| t.elapsed() < Self::RESCAN) {
            return Vec::new();
        }
        self.last_scan = Some(std::time::Instant::now());
        let mut attached = Vec::new();
        for (i, (info, tap)) in self.taps.iter_mut().enumerate() {
            if tap.is_none() {
                if let Some(Ok(t)) = open_tap(&self.node, info.name) {
                    *tap = Some(t);
                    attached.push(i);
                }
            }
        }
        attached
    }
}

/// One drain's samples, back to back in a buffer reused from drain to drain.
#[derive(Default)]
pub struct Drained {
    bytes: Vec<u8>,
    ends: Vec<usize>,
    /// The tap's buffer was full: samples may have been dropped before the
    /// first of these.
    pub full: bool,
}

impl Drained {
    /// Takes every waiting sample of `tap`.
    pub fn take(&mut self, tap: &mut dyn Tap) -> Result<()> {
        self.bytes.clear();
        self.ends.clear();
        let n = tap.drain(&mut |b: &[u8]| {
            self.bytes.extend_from_slice(b);
            self.ends.push(self.bytes.len());
        })?;
        self.full = n >= tap.buffer();
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.ends.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    /// The samples in the order they came.
    pub fn samples(&self) -> impl Iterator<Item = &[u8]> {
        let starts = std::iter::once(0).chain(self.ends.iter().copied());
        starts
            .zip(self.ends.iter())
            .map(|(a, &b)| &self.bytes[a..b])
    }
}

/// How the cell's loops run, as its newest HAL and controller status say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Loops {
    /// The CPUs the loops are pinned to (empty in lockstep or when unpinned).
    pub cpus: cell_shared::rt::CpuSet,
    /// A loop runs lockstep: its results do not depend on timing, so a
    /// logger competing with it for a CPU changes its speed only.
    pub lockstep: bool,
    /// A status of the HAL or the controller arrived at all.
    pub seen: bool,
}

/// The cell's loops, from the HAL and controller status published within
/// `wait` (nothing pinned, not lockstep, when there is none).
pub fn loops(node: &CellNode, wait: std::time::Duration) -> Loops {
    use cell_shared::channels::{ControllerStatus, HalStatus};
    fn sub<T: Payload + Debug + ZeroCopySend>(node: &CellNode, spec: &Spec<T>) -> Option<Sub<T>> {
        let name = ServiceName::new(spec.name).ok()?;
        let factory = node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .open()
            .ok()?;
        factory.subscriber_builder().create().ok()
    }
    let hal = sub(node, &channels::HAL_STATUS);
    let ctl = sub(node, &channels::CONTROLLER_STATUS);
    let (mut hal_cpu, mut ctl_cpu) = (None, None);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < wait && (hal_cpu.is_none() || ctl_cpu.is_none()) {
        if let Some(Ok(Some(s))) = hal.as_ref().map(|h| h.receive()) {
            let s: &HalStatus = s.payload();
            hal_cpu = Some((s.clock, s.loop_cpu));
        }
        if let Some(Ok(Some(s))) = ctl.as_ref().map(|c| c.receive()) {
            let s: &ControllerStatus = s.payload();
            ctl_cpu = Some((s.clock, s.loop_cpu));
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let seen = [hal_cpu, ctl_cpu].into_iter().flatten();
    Loops {
        seen: seen.clone().next().is_some(),
        cpus: seen
            .clone()
            .filter(|(clock, _)| *clock == channels::ClockMode::Realtime.code())
            .filter_map(|(_, cpu)| usize::try_from(cpu).ok())
            .fold(cell_shared::rt::CpuSet::EMPTY, |set, cpu| set.with(cpu)),
        lockstep: seen
            .clone()
            .any(|(clock, _)| clock == channels::ClockMode::Lockstep.code()),
    }
}

/// A reader's nice value where it shares a CPU with a realtime cell's loops
/// (they are all loop CPUs, or the loops are not pinned): below every thread
/// of the cell.
const NICE_ON_LOOP_CPUS: i32 = 15;
/// Off the loops' CPUs it can take nothing from them. Nice orders threads
/// only inside the reader's own session group, so this mostly yields to
/// what the user runs beside it in that session. At 15 there, one busy
/// process beside the cell starved it into losing telemetry.
const NICE_OFF_LOOP_CPUS: i32 = 10;

/// For a process that reads a cell (a logger, a viewer), before any thread
/// starts (they inherit it): off the CPUs a realtime
/// cell's loops run on, at a low nice value and I/O priority, so that
/// reading costs the loop nothing. Beside a lockstep cell, whose threads
/// run at nice 0 everywhere and as fast as they can, it takes its fair share
/// (a lockstep result does not depend on the loop's speed). Refusals are not
/// fatal: the reader still reads, the loop may then see it.
pub fn keep_out_of_the_loops_way(domain: &str) {
    // Both statuses come at 200 Hz: this returns within milliseconds when a
    // cell runs, and waits the whole second only when none does yet.
    let loops = logger_node(domain, "cell-logger-probe")
        .map(|node| loops(&node, std::time::Duration::from_secs(1)))
        .ok();
    if loops.is_some_and(|l| l.lockstep) {
        return;
    }
    let allowed = cell_shared::rt::CpuSet::allowed();
    // No cell yet: the helpers' level. Lower, a lockstep cell that starts
    // later would starve the reader; a realtime one has its loops at -20.
    let Some(pinned) = loops.filter(|l| l.seen).map(|l| l.cpus) else {
        let _ = cell_shared::rt::set_nice(NICE_OFF_LOOP_CPUS);
        let _ = cell_shared::rt::io_low();
        return;
    };
    let spare = pinned.cpus().fold(allowed, |s, c| s.without(c));
    let (cpus, nice) = if spare.is_empty() || pinned.is_empty() {
        (allowed, NICE_ON_LOOP_CPUS)
    } else {
        (spare, NICE_OFF_LOOP_CPUS)
    };
    let _ = cpus.pin_this_thread();
    let _ = cell_shared::rt::set_nice(nice);
    let _ = cell_shared::rt::io_low();
}

/// An operator's command (`cellctl`) keeps off the CPUs that a realtime
/// cell's loops hold, from before its first iceoryx2 call: the loops leave
/// other threads there a few microseconds of each period, so a command the
/// kernel happens to start on that CPU crawls (hundreds of milliseconds for
/// a `status` beside a busy program, against tens off it). The layout is the
/// one the cell's config here gives (`RoleCpus`, as the cell computes it),
/// read without asking the cell: asking is what would crawl. Nice stays as
/// it is: an operator's command is not background work.
pub fn operator_off_the_loops() {
    let Some((path, _)) = cell_shared::locate::config_file(None, false) else {
        return;
    };
    let Ok(config) = cell_shared::config::CellConfig::load(&path) else {
        return;
    };
    let layout =
        cell_shared::rt::RoleCpus::new(config.realtime.placement, config.realtime.loop_cpu);
    if layout.helpers != layout.all {
        let _ = layout.helpers.pin_this_thread();
    }
}

/// A node of `domain` with iceoryx2's signal handling off (the logger installs
/// its own, see `rt::Shutdown`). The name carries the pid so that several
/// loggers can run at once.
pub fn logger_node(domain: &str, role: &str) -> Result<CellNode> {
    let name = format!("{role}-{}", std::process::id());
    cell_shared::ipc::node_in(domain, &name, false)
        .with_context(|| format!("creating iceoryx2 node '{name}' in domain '{domain}'"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_covers_the_contract() {
        for c in channels::all() {
            assert!(
                TABLE.contains(&c.name),
                "{} has no tap: add it to tap_table!",
                c.name
            );
        }
    }

    #[test]
    fn selection_by_name_and_suffix() {
        let names = |v: Vec<ChannelInfo>| v.iter().map(|c| c.name).collect::<Vec<_>>();
        assert_eq!(
            names(select(&["telemetry".into()]).unwrap()),
            ["cell/controller/telemetry"]
        );
        assert_eq!(
            names(
                select(&[
                    "cell/hal/status".into(),
                    "controller/status".into(),
                    "telemetry".into()
                ])
                .unwrap()
            ),
            [
                "cell/hal/status",
                "cell/controller/status",
                "cell/controller/telemetry"
            ]
        );
        let all = select(&[]).unwrap();
        assert_eq!(
            all.len(),
            channels::all().len() - LOOP_CHANNELS.len() - NOT_RECORDED.len()
        );
        let all = names(all);
        assert!(!all.contains(&channels::FEEDBACK.name));
        assert!(!all.contains(&channels::REFERENCE_HISTORY.name));
        assert!(all.contains(&channels::SHADOW_TELEMETRY.name));
    }

    #[test]
    fn bad_selections_say_why() {
        let e = select(&["nope".into()]).err().expect("refused").to_string();
        assert!(
            e.contains("unknown channel 'nope'") && e.contains("cell/controller/telemetry"),
            "{e}"
        );
        let e = select(&["status".into()])
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("ambiguous"), "{e}");
        let e = select(&["feedback".into()])
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("20 kHz loop"), "{e}");
    }
}
