//! The channels the logger draws from what it records: the 3-D scene and the
//! job's reference path (`cell_readers::scene`), as `foxglove.SceneUpdate`.

use crate::direct::RecordingFile;
use crate::recorder::ChannelStats;
use anyhow::{anyhow, Result};
use cell_readers::ctypes;
use cell_readers::scene::{self, Scene};
use cell_shared::channels::{self, ReferenceBlock, TelemetryBlock};
use cell_shared::config::Geometry;
use foxglove::Encode;
use mcap::records::MessageHeader;
use mcap::Writer;
use std::collections::BTreeMap;

/// A channel drawn from the telemetry, and what it has written.
pub(crate) struct Drawn {
    topic: &'static str,
    id: u16,
    messages: u64,
    bytes: u64,
}

impl Drawn {
    pub(crate) fn add(
        w: &mut Writer<RecordingFile>,
        schema_id: u16,
        topic: &'static str,
    ) -> Result<Drawn> {
        let metadata = BTreeMap::from([(
            "rate".to_string(),
            format!("{} Hz of cell time", 1_000_000_000 / scene::PERIOD_NS),
        )]);
        let id = w.add_channel(
            schema_id,
            topic,
            &foxglove::messages::SceneUpdate::get_message_encoding(),
            &metadata,
        )?;
        Ok(Drawn {
            topic,
            id,
            messages: 0,
            bytes: 0,
        })
    }

    pub(crate) fn write(
        &mut self,
        w: &mut Writer<RecordingFile>,
        update: &foxglove::messages::SceneUpdate,
        time_ns: u64,
        buf: &mut Vec<u8>,
    ) -> Result<usize> {
        buf.clear();
        update
            .encode(buf)
            .map_err(|e| anyhow!("encoding {}: {e}", self.topic))?;
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: self.id,
                sequence: self.messages as u32,
                log_time: time_ns,
                publish_time: time_ns,
            },
            buf,
        )?;
        self.messages += 1;
        self.bytes += buf.len() as u64;
        Ok(buf.len())
    }

    pub(crate) fn stats(&self) -> ChannelStats {
        ChannelStats {
            channel: self.topic.to_string(),
            messages: self.messages,
            bytes: self.bytes,
            lost: 0,
            lost_unit: "drawn from the telemetry",
            upstream_lost: 0,
            skipped: 0,
        }
    }
}

/// The 3-D scene and the reference path channels.
pub(crate) struct SceneOut {
    scene: Scene,
    robot: Drawn,
    path: Drawn,
    buf: Vec<u8>,
}

impl SceneOut {
    pub(crate) fn add(w: &mut Writer<RecordingFile>, geometry: &Geometry) -> Result<SceneOut> {
        let schema = foxglove::messages::SceneUpdate::get_schema()
            .ok_or_else(|| anyhow!("the SDK has no schema for foxglove.SceneUpdate"))?;
        let schema_id = w.add_schema(&schema.name, &schema.encoding, &schema.data)?;
        Ok(SceneOut {
            scene: Scene::new(geometry),
            robot: Drawn::add(w, schema_id, scene::TOPIC)?,
            path: Drawn::add(w, schema_id, scene::PATH_TOPIC)?,
            buf: Vec::new(),
        })
    }

    /// Feeds one raw payload of `topic`; writes the scene when one is due.
    pub(crate) fn feed(
        &mut self,
        w: &mut Writer<RecordingFile>,
        topic: &str,
        data: &[u8],
    ) -> Result<usize> {
        if topic == channels::REFERENCE.name {
            if let Some(b) = ctypes::payload::<ReferenceBlock>(data) {
                self.scene.on_reference(&b);
            }
            return Ok(0);
        }
        if topic != channels::TELEMETRY.name {
            return Ok(0);
        }
        let Some(b) = ctypes::payload::<TelemetryBlock>(data) else {
            return Ok(0);
        };
        let mut written = 0;
        for s in &b.samples[..(b.count as usize).min(b.samples.len())] {
            let Some((update, path)) = self.scene.on_sample(s) else {
                continue;
            };
            written += self.robot.write(w, &update, s.time_ns, &mut self.buf)?;
            if let Some(path) = path {
                written += self.path.write(w, &path, s.time_ns, &mut self.buf)?;
            }
        }
        Ok(written)
    }

    /// What the scene and the path channels wrote.
    pub(crate) fn stats(&self) -> [ChannelStats; 2] {
        [self.robot.stats(), self.path.stats()]
    }
}
