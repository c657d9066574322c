//! Reading a recording back, also one cut short by a crash.
//!
//! Messages are streamed chunk by chunk (`mcap::MessageStream`), never all held:
//! a minute of telemetry is ~460 MB of payload. A file without its summary
//! (the logger was killed) is read up to the last complete chunk and reported
//! as truncated instead of failing.

use crate::ctypes::{CtypesSchema, ENCODING};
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
}

/// The whole file in memory (compressed: about a tenth of its payload).
pub fn load(file: &Path) -> Result<Vec<u8>> {
    std::fs::read(file).with_context(|| format!("reading {}", file.display()))
}

/// Calls `f` for every message in file order. Stops quietly at a truncation.
pub fn for_each_message(
    buf: &[u8],
    mut f: impl FnMut(&mcap::Message) -> Result<()>,
) -> Result<ReadInfo> {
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
                f(&m)?;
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
    /// The schema of a message's channel; `None` for a channel of another encoding.
    pub fn of(&mut self, m: &mcap::Message) -> Result<Option<&CtypesSchema>> {
        let entry = match self.by_channel.entry(m.channel.id) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(v) => v.insert(match &m.channel.schema {
                Some(s) if s.encoding == ENCODING && m.channel.message_encoding == ENCODING => {
                    Some(
                        CtypesSchema::parse(&s.data)
                            .with_context(|| format!("schema of channel {}", m.channel.topic))?,
                    )
                }
                _ => None,
            }),
        };
        Ok(entry.as_ref())
    }
}
