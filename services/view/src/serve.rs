//! Reading the cell and handing it to the WebSocket server.
//!
//! One thread does both: every `POLL` it drains its subscribers (the logger's
//! taps, so nothing here can block a publisher of the cell) and logs what a
//! viewer needs to the SDK's channels. Logging never blocks either: the SDK
//! queues each client's messages (`BACKLOG`) and drops the oldest when a client
//! falls behind, so a slow or vanished client costs the reading nothing. What
//! the view itself missed of the cell is counted from the ticks, as the
//! logger does.

use anyhow::{anyhow, Result};
use cell_readers::beacon::{Beacon, Figures};
use cell_readers::ctypes::{self, CtypesSchema};
use cell_readers::gaps::GapCounter;
use cell_readers::proto::{self, Layout};
use cell_readers::scene::{self, Scene};
use cell_readers::taps::{Attach, Drained};
use cell_shared::channels::{self, ChannelInfo, ReferenceBlock, TelemetryBlock};
use cell_shared::config::Geometry;
use cell_shared::process::Process;
use foxglove::messages::SceneUpdate;
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// How often the subscribers are drained (as the logger's).
const POLL: Duration = Duration::from_millis(5);
/// Messages queued per client before the oldest are dropped: 2 s of
/// telemetry at the default rate.
const BACKLOG: usize = 4096;
/// The loop's tick rate.
const TICK_HZ: f64 = 20_000.0;

/// What a viewer sees of one cell channel.
struct Served {
    info: ChannelInfo,
    layout: Layout,
    channel: Arc<RawChannel>,
    gaps: GapCounter,
    messages: u64,
}

/// The 3-D scene and its two channels: robot and trail, reference path.
struct Drawing {
    scene: Scene,
    robot: foxglove::Channel<SceneUpdate>,
    path: foxglove::Channel<SceneUpdate>,
}

pub struct Server {
    handle: foxglove::WebSocketServerHandle,
    address: SocketAddr,
    context: Arc<Context>,
    served: Vec<Served>,
    scene: Option<Drawing>,
    /// Serve one telemetry tick in this many.
    every: u64,
}

/// The channels a viewer gets: telemetry, status, state, and the reference
/// (for the scene's path; cheap: bursts at job start).
fn wanted() -> [ChannelInfo; 5] {
    [
        channels::TELEMETRY.info(),
        channels::CONTROLLER_STATUS.info(),
        channels::HAL_STATUS.info(),
        channels::SUPERVISOR_STATE.info(),
        channels::REFERENCE.info(),
    ]
}

impl Server {
    pub fn start(
        listen: SocketAddr,
        domain: &str,
        rate_hz: f64,
        geometry: Option<&Geometry>,
    ) -> Result<Server> {
        let context = Context::new();
        let handle = foxglove::WebSocketServer::new()
            .name(format!("cell-view {domain}"))
            .bind(listen.ip().to_string(), listen.port())
            .message_backlog_size(BACKLOG)
            .context(&context)
            .start_blocking()
            .map_err(|e| anyhow!("{e}"))?;
        let address = SocketAddr::new(listen.ip(), handle.port());
        let mut served = Vec::new();
        for info in wanted() {
            let layout = Layout::for_channel(&info)?;
            let channel = ChannelBuilder::new(info.name)
                .message_encoding(proto::ENCODING)
                .schema(Schema::new(
                    layout.message_name.clone(),
                    proto::ENCODING,
                    layout.descriptor.clone(),
                ))
                .add_metadata(proto::SHAPE_KEY, layout.shape.key())
                .add_metadata("schema", &CtypesSchema::of(&info).to_json())
                .context(&context)
                .build_raw()
                .map_err(|e| anyhow!("channel {}: {e}", info.name))?;
            served.push(Served {
                gaps: GapCounter::for_channel(&info),
                info,
                layout,
                channel,
                messages: 0,
            });
        }
        let scene = geometry.map(|g| Drawing {
            scene: Scene::new(g),
            robot: ChannelBuilder::new(scene::TOPIC)
                .context(&context)
                .build::<SceneUpdate>(),
            path: ChannelBuilder::new(scene::PATH_TOPIC)
                .context(&context)
                .build::<SceneUpdate>(),
        });
        Ok(Server {
            handle,
            address,
            context,
            served,
            scene,
            every: (TICK_HZ / rate_hz).round().max(1.0) as u64,
        })
    }

    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Tells the cell what this view attached and lost (`beacon`), once
    /// the cell's channels are there: before, there is no cell to tell.
    fn say(&self, attach: &Attach, beacon: &mut Option<Option<Beacon>>) {
        let attached = attach.taps.iter().filter(|(_, t)| t.is_some()).count() as u32;
        if attached == 0 {
            return;
        }
        let b = beacon.get_or_insert_with(|| {
            let name = format!("ws://{}", self.address);
            Beacon::on(attach.node(), Process::View, &name)
                .map_err(|e| {
                    eprintln!("cell-view: warning: {e:#}; its losses are not in `cellctl status`")
                })
                .ok()
        });
        if let Some(b) = b {
            let telemetry = |s: &&Served| s.info.name == channels::TELEMETRY.name;
            b.tick(|| Figures {
                attached,
                wanted: self.served.len() as u32,
                samples: self.served.iter().map(|s| s.messages).sum(),
                lost: self.served.iter().map(|s| s.gaps.lost).sum(),
                telemetry_lost: self
                    .served
                    .iter()
                    .filter(telemetry)
                    .map(|s| s.gaps.lost)
                    .sum(),
            });
        }
    }

    /// Serves until `stop()`; returns what was served.
    pub fn run(mut self, domain: &str, stop: &dyn Fn() -> bool) -> Result<String> {
        let mut attach = Attach::new(domain, "cell-view", wanted().to_vec())?;
        let mut beacon = None;
        let mut buf = Vec::new();
        let mut drained = Drained::default();
        let mut clients_max = 0;
        while !stop() {
            // Channels not there yet are looked for again: the cell may start later.
            for i in attach.rescan() {
                eprintln!("cell-view: serving {}", self.served[i].info.name);
            }
            for (s, (_, tap)) in self.served.iter_mut().zip(attach.taps.iter_mut()) {
                let Some(tap) = tap.as_mut() else { continue };
                drained.take(tap.as_mut())?;
                for (i, data) in drained.samples().enumerate() {
                    // A full buffer may have dropped samples before the first.
                    s.gaps.observe(data, i == 0 && drained.full);
                    publish(s, data, self.every, &mut buf, &mut self.scene)?;
                }
            }
            clients_max = clients_max.max(self.handle.client_count());
            self.say(&attach, &mut beacon);
            std::thread::sleep(POLL);
        }
        let served = self
            .served
            .iter()
            .map(|s| {
                format!(
                    "{:<36} messages={} lost={} ({})",
                    s.info.name,
                    s.messages,
                    s.gaps.lost,
                    s.gaps.unit()
                )
            })
            .collect::<Vec<_>>()
            .join("\n");
        self.handle.stop().wait_blocking();
        drop(self.context);
        Ok(format!("{served}\nclients at most={clients_max}"))
    }
}

/// Logs one raw payload of `s` (telemetry decimated to one tick in `every`).
fn publish(
    s: &mut Served,
    data: &[u8],
    every: u64,
    buf: &mut Vec<u8>,
    scene: &mut Option<Drawing>,
) -> Result<()> {
    let l = &s.layout;
    if s.info.name == channels::TELEMETRY.name {
        let block: Option<TelemetryBlock> = ctypes::payload(data);
        for k in 0..l.count(data) {
            let (tick, time_ns) = l.sample_stamp(data, k).unwrap_or((0, 0));
            if let (Some(d), Some(b)) = (scene.as_mut(), block.as_ref()) {
                if let Some((update, path)) = d.scene.on_sample(&b.samples[k]) {
                    let meta = || PartialMetadata::with_log_time(time_ns);
                    d.robot.log_with_meta(&update, meta());
                    if let Some(path) = path {
                        d.path.log_with_meta(&path, meta());
                    }
                }
            }
            if !tick.is_multiple_of(every) {
                continue;
            }
            buf.clear();
            l.encode(data, k, buf)?;
            s.channel
                .log_with_meta(buf, PartialMetadata::with_log_time(time_ns));
            s.messages += 1;
        }
        return Ok(());
    }
    if s.info.name == channels::REFERENCE.name {
        if let (Some(d), Some(b)) = (scene.as_mut(), ctypes::payload::<ReferenceBlock>(data)) {
            d.scene.on_reference(&b);
        }
    }
    buf.clear();
    l.encode(data, 0, buf)?;
    let time_ns = ctypes::read_uint(data, 8, 8).unwrap_or(0);
    s.channel
        .log_with_meta(buf, PartialMetadata::with_log_time(time_ns));
    s.messages += 1;
    Ok(())
}
