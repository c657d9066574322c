//! Reading a recording back, also one cut short by a crash.
//!
//! Messages are streamed chunk by chunk (`mcap::MessageStream`), never all held:
//! a minute of telemetry is ~460 MB of payload. A file without its summary
//! (the logger was killed) is read up to the last complete chunk and reported
//! as truncated instead of failing. A protobuf channel of the cell's comes back
//! as its raw payloads (a telemetry tick as a block of one), so every reader
//! reads both kinds of recording the same way.

use crate::ctypes::{CtypesSchema, ENCODING};
use crate::proto::{self, Layout, Shape};
use anyhow::{Context, Result};
use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// What a pass over a file found besides the messages.
#[derive(Debug, Clone, Default)]
pub struct ReadInfo {
    pub messages: u64,
    /// Why reading stopped early, when it did (a crash-cut file).
    pub truncated: Option<String>,
    /// Metadata records by name (the logger writes `cell-logger` at the end).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Message bytes by topic as stored in the file (a protobuf message is
    /// handed over as its larger raw payload).
    pub stored_bytes: BTreeMap<String, u64>,
}

/// The whole file in memory (compressed: about a tenth of its payload).
/// Only a regular file: `/dev/zero` or a FIFO would be read until memory
/// runs out.
pub fn load(file: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(file).with_context(|| format!("reading {}", file.display()))?;
    anyhow::ensure!(
        meta.is_file(),
        "{} is not a regular file (a recording is an MCAP file)",
        file.display()
    );
    std::fs::read(file).with_context(|| format!("reading {}", file.display()))
}

/// The raw layout of a cell channel's messages: from the Schema record of a
/// raw channel, from the metadata of a protobuf one; `None` for another channel.
fn cell_schema(c: &mcap::Channel) -> Result<Option<CtypesSchema>> {
    let parse = |data: &[u8]| {
        CtypesSchema::parse(data)
            .with_context(|| format!("schema of channel {}", c.topic))
            .map(Some)
    };
    match &c.schema {
        Some(s) if s.encoding == ENCODING && c.message_encoding == ENCODING => parse(&s.data),
        _ if c.message_encoding == proto::ENCODING && c.metadata.contains_key(proto::SHAPE_KEY) => {
            let raw = c
                .metadata
                .get("schema")
                .ok_or_else(|| anyhow::anyhow!("channel {} has no raw schema", c.topic))?;
            parse(raw.as_bytes())
        }
        _ => Ok(None),
    }
}

/// The protobuf form of a cell channel written as protobuf, `None` otherwise.
fn proto_layout(c: &mcap::Channel) -> Result<Option<Layout>> {
    let Some(key) = c.metadata.get(proto::SHAPE_KEY) else {
        return Ok(None);
    };
    let shape = Shape::from_key(key).ok_or_else(|| {
        anyhow::anyhow!("channel {}: unknown {} {key}", c.topic, proto::SHAPE_KEY)
    })?;
    let Some(raw) = cell_schema(c)? else {
        return Ok(None);
    };
    Ok(Some(Layout::new(&raw, shape)?))
}

/// Calls `f` for every message in file order, a protobuf one of the cell's as
/// its raw payload. Stops quietly at a truncation.
pub fn for_each_message(
    buf: &[u8],
    mut f: impl FnMut(&mcap::Message) -> Result<()>,
) -> Result<ReadInfo> {
    let mut layouts: HashMap<u16, Option<Layout>> = HashMap::new();
    let mut info = ReadInfo::default();
    // The stream reader takes a bad start for a file cut short at once.
    if !buf.starts_with(mcap::MAGIC) {
        anyhow::bail!("not an MCAP file: it does not start with the MCAP magic bytes");
    }
    let stream =
        mcap::MessageStream::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .context("not an MCAP file")?;
    for m in stream {
        match m {
            Ok(m) => {
                info.messages += 1;
                *info
                    .stored_bytes
                    .entry(m.channel.topic.clone())
                    .or_default() += m.data.len() as u64;
                let layout = match layouts.entry(m.channel.id) {
                    Entry::Occupied(e) => e.into_mut(),
                    Entry::Vacant(v) => v.insert(proto_layout(&m.channel)?),
                };
                match layout {
                    Some(l) => {
                        let raw = l.decode(&m.data).with_context(|| {
                            format!("message {} of {}", m.sequence, m.channel.topic)
                        })?;
                        f(&mcap::Message {
                            data: std::borrow::Cow::Owned(raw),
                            ..m
                        })?;
                    }
                    None => f(&m)?,
                }
            }
            Err(e) => {
                info.truncated = Some(format!("{e}"));
                break;
            }
        }
    }
    if let Ok(Some(summary)) = mcap::Summary::read(buf) {
        for idx in &summary.metadata_indexes {
            if let Ok(m) = mcap::read::metadata(buf, idx) {
                info.metadata.insert(m.name, m.metadata);
            }
        }
    }
    Ok(info)
}

/// Parses each channel's cell-ctypes schema once.
#[derive(Default)]
pub struct Schemas {
    by_channel: HashMap<u16, Option<CtypesSchema>>,
}

impl Schemas {
    /// The raw schema of a message's channel (`for_each_message` hands protobuf
    /// messages over as raw payloads); `None` for a channel not of the cell.
    pub fn of(&mut self, m: &mcap::Message) -> Result<Option<&CtypesSchema>> {
        let entry = match self.by_channel.entry(m.channel.id) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(v) => v.insert(cell_schema(&m.channel)?),
        };
        Ok(entry.as_ref())
    }
}
