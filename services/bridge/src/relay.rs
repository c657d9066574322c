//! The cell's channels onto zenoh, every sample as it is.
//!
//! One thread drains the logger's taps (subscribers only: nothing here can
//! block a publisher of the cell) every `POLL` and puts each sample on its
//! key (`remote::channel_key`). zenoh's reliable transport pushes back when a
//! remote reader falls behind (congestion control `Block`): the bridge then
//! drains later, and what iceoryx2's safe overflow drops meanwhile shows as
//! tick gaps, here (`Counters::lost`) and at the reader.

use anyhow::{anyhow, Result};
use cell_readers::beacon::{Beacon, Figures};
use cell_readers::gaps::GapCounter;
use cell_readers::taps::{self, Attach, Drained};
use cell_shared::channels;
use cell_shared::channels::ChannelInfo;
use cell_shared::process::Process;
use cell_shared::remote;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// How often the subscribers are drained while samples come: telemetry
/// arrives at 1 kHz, so a block waits at most this long before it is on
/// the network.
const POLL: Duration = Duration::from_millis(1);
/// The longest sleep while little comes (an idle lockstep cell's statuses
/// and idle ticks): every wake-up of an idle cell's bridge costs the host,
/// and 50 ms of the fastest lockstep job is a quarter of the telemetry
/// subscriber's buffer.
const POLL_IDLE: Duration = Duration::from_millis(50);
/// Samples in one pass, over all channels, that count as a flow: fewer
/// (an idle cell's few a second) let the poll slow down.
const FLOW: usize = 4;

/// What the relay has done, per channel, for the bridge's status.
pub struct Counters {
    pub channels: Vec<ChannelInfo>,
    pub attached: Vec<AtomicBool>,
    pub published: Vec<AtomicU64>,
    /// Samples the bridge itself missed (in the channel's unit, see `GapCounter`).
    pub lost: Vec<AtomicU64>,
}

impl Counters {
    pub fn new(channels: Vec<ChannelInfo>) -> Counters {
        let n = channels.len();
        Counters {
            channels,
            attached: (0..n).map(|_| AtomicBool::new(false)).collect(),
            published: (0..n).map(|_| AtomicU64::new(0)).collect(),
            lost: (0..n).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        let per: Vec<serde_json::Value> = self
            .channels
            .iter()
            .enumerate()
            .map(|(i, c)| {
                serde_json::json!({
                    "channel": c.name,
                    "attached": self.attached[i].load(Ordering::Relaxed),
                    "published": self.published[i].load(Ordering::Relaxed),
                    "lost": self.lost[i].load(Ordering::Relaxed),
                })
            })
            .collect();
        serde_json::json!({ "channels": per })
    }
}

/// Relays onto every session until `stop()`; `name` says where (the
/// endpoints it listens on) in the bridge's beacon.
pub fn run(
    sessions: &[&Session],
    domain: &str,
    name: &str,
    counters: &Counters,
    stop: &dyn Fn() -> bool,
) -> Result<()> {
    let mut attach = Attach::new(domain, "cell-bridge", counters.channels.clone())?;
    let mut publishers = Vec::new();
    let mut gaps = Vec::new();
    for c in &counters.channels {
        let on_each = sessions
            .iter()
            .map(|session| {
                session
                    .declare_publisher(remote::channel_key(domain, c.name))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .map_err(|e| anyhow!("zenoh publisher for {}: {e}", c.name))
            })
            .collect::<Result<Vec<_>>>()?;
        publishers.push(on_each);
        gaps.push(GapCounter::for_channel(c));
    }
    let mut drained = Drained::default();
    let mut beacon = None;
    let mut poll = cell_shared::rt::PollSleep::new(POLL, POLL_IDLE);
    while !stop() {
        let mut moved = 0;
        for i in attach.rescan() {
            counters.attached[i].store(true, Ordering::Relaxed);
            eprintln!("cell-bridge: relaying {}", counters.channels[i].name);
        }
        for (i, (_, tap)) in attach.taps.iter_mut().enumerate() {
            let Some(tap) = tap.as_mut() else { continue };
            drained.take(tap.as_mut())?;
            for (k, data) in drained.samples().enumerate() {
                gaps[i].observe(data, k == 0 && drained.full);
                let bytes = ZBytes::from(data.to_vec());
                for p in &publishers[i] {
                    p.put(bytes.clone())
                        .wait()
                        .map_err(|e| anyhow!("zenoh put on {}: {e}", counters.channels[i].name))?;
                }
            }
            moved += drained.len();
            counters.published[i].fetch_add(drained.len() as u64, Ordering::Relaxed);
            counters.lost[i].store(gaps[i].lost, Ordering::Relaxed);
        }
        say(&attach, counters, name, &mut beacon);
        poll.sleep(moved >= FLOW);
    }
    Ok(())
}

/// Tells the cell what the bridge attached and lost (`beacon`), once the
/// cell's channels are there.
fn say(attach: &Attach, counters: &Counters, name: &str, beacon: &mut Option<Option<Beacon>>) {
    let attached = counters
        .attached
        .iter()
        .filter(|a| a.load(Ordering::Relaxed))
        .count() as u32;
    if attached == 0 {
        return;
    }
    let b = beacon.get_or_insert_with(|| {
        Beacon::on(attach.node(), Process::Bridge, name)
            .map_err(|e| {
                eprintln!("cell-bridge: warning: {e:#}; its losses are not in `cellctl status`")
            })
            .ok()
    });
    let Some(b) = b else { return };
    let sum = |v: &[AtomicU64]| v.iter().map(|x| x.load(Ordering::Relaxed)).sum();
    b.tick(|| Figures {
        attached,
        wanted: counters.channels.len() as u32,
        samples: sum(&counters.published),
        lost: sum(&counters.lost),
        telemetry_lost: counters
            .channels
            .iter()
            .position(|c| c.name == channels::TELEMETRY.name)
            .map_or(0, |i| counters.lost[i].load(Ordering::Relaxed)),
    });
}

/// The channels a bridge relays: every channel a logger may record.
pub fn channels() -> Vec<ChannelInfo> {
    taps::recordable()
}
