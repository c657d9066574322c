//! Recording live channels to MCAP.
//!
//! Two threads, so that a slow disk or a compression burst never leaves the
//! subscribers undrained:
//!
//! * the *receiver* (`receiver`) owns the iceoryx2 node and subscribers (ports stay on the
//!   thread that made them). Every `POLL` it copies waiting samples out, and every
//!   `RESCAN` it lists the domain's services and subscribes to wanted channels
//!   that have appeared. It only ever receives: a stalled logger loses its oldest
//!   samples through iceoryx2's safe overflow and never blocks a publisher.
//! * the *writer* (the caller's thread) turns them into MCAP messages: log and
//!   publish time from the payload's `time_ns`, sequence from its `tick`, data =
//!   the payload as protobuf (`proto`: telemetry one message per tick), or the
//!   raw bytes with `raw`. It counts losses from the ticks (`gaps`), and draws
//!   the 3-D scene from the telemetry and reference it writes (`drawn`).
//!
//! Between them an in-memory queue (`queue`) absorbs writer stalls up to
//! `QUEUE_LIMIT` bytes (telemetry is about 7.7 MB/s); beyond it the receiver
//! drops samples, which the writer then sees as tick gaps and reports as lost.
//! While a lockstep run goes faster than real time the writer holds the
//! queue back on purpose and writes when the run rests (`pace`).
//!
//! Crash safety (a held lockstep run aside, see `pace`): the mcap crate
//! streams each chunk into the file's buffer
//! (`direct::RecordingFile`, around the page cache), which holds a whole chunk,
//! and fills in the chunk's header when it closes; the file is flushed right
//! after, every `CHUNK_BYTES` of payload or `FLUSH_EVERY`. A killed logger
//! therefore leaves complete chunks followed by at most one partial record and
//! a block of zeros, which MCAP readers read up to the last complete chunk.
//! Each message is copied once on the writer's side, from the batch into that
//! buffer (the crate's own chunk buffer, `disable_seeking`, was a second copy).

use crate::direct::RecordingFile;
use crate::drawn::SceneOut;
use crate::queue::{give_back, top_up, Batch, Event, Inbox, Next, Received, Shared};
use crate::receiver::{receive, Attacher, LocalAttacher};
use anyhow::{anyhow, bail, Context, Result};
use cell_readers::beacon::{Beacon, Figures};
use cell_readers::ctypes::{read_uint, CtypesSchema, ENCODING};
use cell_readers::gaps::GapCounter;
use cell_readers::proto::{self, Layout, Shape};
use cell_shared::channels::{self, ChannelInfo};
use cell_shared::config::Geometry;
use cell_shared::process::Process;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How often the receiver drains its subscribers. Telemetry arrives at 1 kHz in
/// a 2048-block buffer and status at 200 Hz in 256: 10 ms keeps both far from
/// overflow at 100 wake-ups a second of each thread (a context switch each: 5
/// ms cost about 0.3 % of a core more in `logger-bench`). A drain that finds a
/// buffer a quarter full or more is followed by another at once (a lockstep
/// cell publishes many times faster than real time).
pub const POLL: Duration = Duration::from_millis(10);
/// The stderr line that says every channel asked for is being recorded.
pub const ATTACHED_ALL: &str = "cell-logger: all channels attached";
/// How often service discovery looks for channels that appeared.
pub const RESCAN: Duration = Duration::from_millis(500);
/// Payload bytes per MCAP chunk (uncompressed): about 0.13 s of telemetry, small
/// enough that a crash loses little, large enough for lz4 and zstd to work well
/// and for the file's writes to go out in large pieces.
pub const CHUNK_BYTES: usize = 1 << 20;
/// A chunk is closed at least this often, so a crash of a slow recording loses
/// at most this much.
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);
/// zstd level of the chunks with `--compression zstd` (see `open_writer`).
pub const ZSTD_LEVEL: u32 = 1;

/// How the MCAP chunks are compressed (`cell-logger --compression`).
///
/// None by default: the cell's telemetry is mostly changing floats, which lz4
/// shrinks by only about a quarter during a job, and the logger shares the
/// machine with the loops. Uncompressed, the logger takes about a third of
/// lz4's CPU time per job (`cell-bench lockstep` has both side by side).
/// lz4 and zstd (level 1, the smallest files) are for recordings that are
/// kept, or disks that are slower than the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ChunkCompression {
    #[default]
    None,
    Lz4,
    Zstd,
}

impl ChunkCompression {
    fn mcap(self) -> Option<Compression> {
        match self {
            ChunkCompression::Lz4 => Some(Compression::Lz4),
            ChunkCompression::Zstd => Some(Compression::Zstd),
            ChunkCompression::None => None,
        }
    }
}
/// Bytes the writer may fall behind the receiver before samples are dropped.
pub const QUEUE_LIMIT: usize = 512 << 20;

/// What to record and how.
#[derive(Clone)]
pub struct RecordOptions {
    pub domain: String,
    pub channels: Vec<ChannelInfo>,
    pub out: PathBuf,
    /// Stop after this long, counted from the first channel attached.
    pub duration: Option<Duration>,
    /// How long to wait for the first wanted channel to be live.
    pub wait_for_cell: Duration,
    /// Live progress line and attach notices on stderr.
    pub progress: bool,
    pub compression: ChunkCompression,
    /// Payloads as the raw `cell-ctypes` bytes instead of protobuf.
    pub raw: bool,
    /// Draw the 3-D scene (`scene::TOPIC`) with this geometry.
    pub scene: Option<Geometry>,
    /// The cell's config, kept in the recording (metadata `CONFIG_RECORD`)
    /// so that `cellctl replay` needs nothing but the file.
    pub config: Option<cell_shared::config::CellConfig>,
    /// Where the samples come from: this machine's domain, or a cell's
    /// bridge on a zenoh network (`domain` is then the cell's name).
    pub source: Source,
}

/// Where a recording's samples come from.
#[derive(Clone)]
pub enum Source {
    /// The iceoryx2 domain `RecordOptions::domain` on this machine.
    Local,
    /// The cell `RecordOptions::domain` through its `cell-bridge`.
    Remote(Arc<cell_shared::remote::Remote>),
}

/// Per-channel figures of a recording.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ChannelStats {
    pub channel: String,
    pub messages: u64,
    pub bytes: u64,
    /// Samples missed by this logger, in `lost_unit`.
    pub lost: u64,
    pub lost_unit: &'static str,
    /// Telemetry: samples the controller's ring dropped before publishing.
    pub upstream_lost: u64,
    /// Telemetry: ticks the controller never ran (not lost: there was no sample).
    pub skipped: u64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordSummary {
    pub file: PathBuf,
    pub file_bytes: u64,
    pub seconds: f64,
    pub channels: Vec<ChannelStats>,
    /// Samples dropped because the writer fell `QUEUE_LIMIT` behind (also in `lost`).
    pub dropped_in_memory: u64,
    /// Wanted channels that never attached: the recording lacks them.
    pub missing: Vec<String>,
}

impl RecordSummary {
    pub fn messages(&self) -> u64 {
        self.channels.iter().map(|c| c.messages).sum()
    }
    pub fn bytes(&self) -> u64 {
        self.channels.iter().map(|c| c.bytes).sum()
    }
    pub fn lost(&self) -> u64 {
        self.channels.iter().map(|c| c.lost).sum()
    }

    /// One line per channel, then a total: `key=value` so scripts can read it.
    pub fn lines(&self) -> Vec<String> {
        let mut out: Vec<String> = self
            .channels
            .iter()
            .map(|c| {
                let mut upstream = if c.upstream_lost > 0 {
                    format!(" upstream_lost={}", c.upstream_lost)
                } else {
                    String::new()
                };
                if c.skipped > 0 {
                    upstream += &format!(" skipped={} (ticks the controller never ran)", c.skipped);
                }
                format!(
                    "{:<36} samples={} bytes={} lost={} ({}){upstream}",
                    c.channel, c.messages, c.bytes, c.lost, c.lost_unit
                )
            })
            .collect();
        for m in &self.missing {
            out.push(format!("{m:<36} not recorded: it never attached"));
        }
        out.push(format!(
            "{:<36} samples={} bytes={} lost={} file={} file_bytes={} seconds={:.2}",
            "total",
            self.messages(),
            self.bytes(),
            self.lost(),
            self.file.display(),
            self.file_bytes,
            self.seconds
        ));
        out
    }
}

/// Records until `stop()` returns true or the duration is over, then finishes
/// the file. Fails when no wanted channel is live within `wait_for_cell`.
pub fn record(opts: &RecordOptions, stop: &dyn Fn() -> bool) -> Result<RecordSummary> {
    if opts.channels.is_empty() {
        bail!("no channel to record");
    }
    let shared = Arc::new(Shared {
        stop: AtomicBool::new(false),
        queued: AtomicUsize::new(0),
        dropped: AtomicU64::new(0),
        spare_bytes: AtomicUsize::new(0),
    });
    let (tx, rx) = mpsc::channel::<Event>();
    let (spare_tx, spare_rx) = mpsc::channel::<Batch>();
    let receiver = {
        let (domain, wanted, shared) = (opts.domain.clone(), opts.channels.clone(), shared.clone());
        let source = opts.source.clone();
        std::thread::Builder::new()
            .name("logger-rx".into())
            .spawn(move || {
                let attach = match source {
                    Source::Local => LocalAttacher::new(&domain, wanted.len()).map(Attacher::Local),
                    Source::Remote(r) => Ok(Attacher::Remote(r, domain.clone(), false)),
                };
                let received = attach.and_then(|a| receive(a, &wanted, &tx, &spare_rx, &shared));
                if let Err(e) = received {
                    let _ = tx.send(Event::Failed(e));
                }
            })
            .context("starting the receiver thread")?
    };
    let result = write(opts, &rx, &spare_tx, &shared, stop);
    shared.stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    result
}

/// Channels whose `time_ns` is not cell time (see `write`).
pub const NOT_CELL_TIME: [&str; 4] = [
    channels::REFERENCE.name,
    channels::HAL_REQUEST.name,
    channels::CONTROLLER_REQUEST.name,
    channels::READER_STATUS.name,
];

struct Chan {
    info: ChannelInfo,
    id: u16,
    /// The protobuf form; `None` writes the raw bytes.
    proto: Option<Layout>,
    /// `time_ns` is cell time (tick * period).
    cell_time: bool,
    gaps: GapCounter,
    messages: u64,
    bytes: u64,
}

struct Progress {
    enabled: bool,
    last: Option<Instant>,
}

impl Progress {
    /// A line that stays, on a terminal or not (scripts wait for the last
    /// attach line, `ATTACHED_ALL`, to know the recording has begun).
    fn say(&mut self, line: &str) {
        if self.enabled {
            eprintln!("\r\x1b[K{line}");
        } else {
            eprintln!("{line}");
        }
    }
    /// `held`: bytes waiting while the cell runs faster than real time.
    fn tick(
        &mut self,
        chans: &[Option<Chan>],
        started: Instant,
        held: impl Fn() -> usize,
        force: bool,
    ) {
        if !self.enabled
            || (!force
                && self
                    .last
                    .is_some_and(|t| t.elapsed() < Duration::from_millis(500)))
        {
            return;
        }
        self.last = Some(Instant::now());
        let live: Vec<&Chan> = chans.iter().flatten().collect();
        let samples: u64 = live.iter().map(|c| c.messages).sum();
        let bytes: u64 = live.iter().map(|c| c.bytes).sum();
        let lost: u64 = live.iter().map(|c| c.gaps.lost).sum();
        let held = match held() {
            0 => String::new(),
            n => format!("  holding {:.1} MB (lockstep run)", n as f64 / 1e6),
        };
        eprint!(
            "\r\x1b[K{:7.1} s  {} channels  {samples} samples  {:.1} MB  lost {lost}{held}",
            started.elapsed().as_secs_f64(),
            live.len(),
            bytes as f64 / 1e6
        );
        let _ = std::io::stderr().flush();
    }
}

/// The logger's beacon (`cell_readers::beacon`), for a cell on this machine
/// only: a remote cell's readers are its own host's to tell. Without one the
/// recording goes on.
fn open_beacon(opts: &RecordOptions) -> Option<Beacon> {
    if !matches!(opts.source, Source::Local) {
        return None;
    }
    let name = opts.out.display().to_string();
    Beacon::open(&opts.domain, Process::Logger, &name)
        .map_err(|e| {
            eprintln!("cell-logger: warning: {e:#}; its losses are not in `cellctl status`")
        })
        .ok()
}

/// What the beacon says: the channels attached and their losses so far.
fn figures(chans: &[Option<Chan>]) -> Figures {
    let live = || chans.iter().flatten();
    Figures {
        attached: live().count() as u32,
        wanted: chans.len() as u32,
        samples: live().map(|c| c.messages).sum(),
        lost: live().map(|c| c.gaps.lost).sum(),
        telemetry_lost: live()
            .filter(|c| c.info.name == channels::TELEMETRY.name)
            .map(|c| c.gaps.lost)
            .sum(),
    }
}

/// The progress line is for people: only when stderr is a terminal.
pub fn stderr_is_terminal() -> bool {
    std::io::stderr().is_terminal()
}

fn open_writer(path: &Path, compression: ChunkCompression) -> Result<Writer<RecordingFile>> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // A typo in a path must not leave a tree of directories behind.
        anyhow::ensure!(
            dir.is_dir(),
            "--out {}: the directory {} does not exist (cell-logger creates no directories)",
            path.display(),
            dir.display()
        );
    }
    let file = RecordingFile::create(path, true)
        .with_context(|| format!("creating {}", path.display()))?;
    if !file.is_direct() {
        eprintln!(
            "cell-logger: the file system of {} refuses O_DIRECT; writing through the page cache \
             (more CPU time per byte)",
            path.display()
        );
    }
    WriteOptions::new()
        .compression(compression.mcap())
        // One thread; zstd at level 1: compression is most of the logger's CPU
        // time, and level 3 (zstd's default) costs about twice as much for
        // ~10 % smaller files. The level is zstd's only (lz4 runs its fast mode).
        .compression_level(match compression {
            ChunkCompression::Zstd => ZSTD_LEVEL,
            _ => 0,
        })
        .compression_threads(0)
        // Chunks are closed by `write()` below (size or age) and streamed into
        // the file's buffer: see the module comment on crash safety.
        .chunk_size(None)
        .disable_seeking(false)
        // Each chunk keeps its CRC; the one over the whole data section would
        // be a second pass over every byte (0 = not computed, as MCAP allows).
        .calculate_data_section_crc(false)
        .library(format!("cell-logger {}", env!("CARGO_PKG_VERSION")))
        .create(file)
        .with_context(|| format!("starting MCAP file {}", path.display()))
}

/// Closes the open chunk and flushes the file (see the module comment).
fn close_chunk(
    w: &mut Writer<RecordingFile>,
    out: &Path,
    pending: &mut usize,
    last_flush: &mut Instant,
) -> Result<()> {
    w.flush()
        .with_context(|| format!("writing {}", out.display()))?;
    *pending = 0;
    *last_flush = Instant::now();
    Ok(())
}

/// How a channel is written: protobuf (telemetry one message per tick, blocks
/// of reference whole) or the raw bytes.
fn layout_of(info: &ChannelInfo, raw: bool) -> Result<Option<Layout>> {
    if raw {
        return Ok(None);
    }
    Ok(Some(Layout::for_channel(info)?))
}

fn add_channel(
    w: &mut Writer<RecordingFile>,
    info: &ChannelInfo,
    layout: Option<&Layout>,
) -> Result<u16> {
    let schema = CtypesSchema::of(info).to_json();
    let mut metadata: BTreeMap<String, String> = [
        ("type_name", info.type_name.to_string()),
        ("rate", info.rate.to_string()),
        ("publisher", info.publisher.to_string()),
        ("subscribers", info.subscribers_text()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let (schema_id, encoding) = match layout {
        Some(l) => {
            metadata.insert(proto::SHAPE_KEY.into(), l.shape.key().into());
            let id = w.add_schema(&l.message_name, proto::ENCODING, &l.descriptor)?;
            (id, proto::ENCODING)
        }
        None => (
            w.add_schema(info.type_name, ENCODING, schema.as_bytes())?,
            ENCODING,
        ),
    };
    // The raw layout goes along either way: readers of ours turn a protobuf
    // message back into it (`proto::Layout::decode`).
    metadata.insert("schema".into(), schema);
    Ok(w.add_channel(schema_id, info.name, encoding, &metadata)?)
}

/// The writer's loop: takes what the receiver sends until a stop, then
/// finishes the file.
fn write(
    opts: &RecordOptions,
    rx: &mpsc::Receiver<Event>,
    spare: &mpsc::Sender<Batch>,
    shared: &Shared,
    stop: &dyn Fn() -> bool,
) -> Result<RecordSummary> {
    let t0 = Instant::now();
    let mut rec = Recording::new(opts);
    let mut finishing = false;
    let mut inbox = Inbox::new(&opts.channels);
    loop {
        if !finishing {
            let over = rec
                .started
                .is_some_and(|s| opts.duration.is_some_and(|d| s.elapsed() >= d));
            if stop() || over {
                // Let the receiver drain once more, then take what it sent.
                finishing = true;
                shared.stop.store(true, Ordering::Relaxed);
            } else if rec.started.is_none() && t0.elapsed() >= opts.wait_for_cell {
                return Err(no_cell(opts));
            }
        }
        if inbox.lockstep() && !finishing && inbox.caught_up() {
            top_up(spare, shared);
        }
        match inbox.next(rx, !finishing, shared.queued.load(Ordering::Relaxed)) {
            Next::Event(Event::Failed(e)) => {
                return Err(e.context(format!("recording domain '{}'", opts.domain)))
            }
            Next::Event(Event::Warning(w)) => eprintln!("cell-logger: warning: {w}"),
            Next::Event(Event::Attached(i)) => rec.attach(i)?,
            Next::Event(Event::Batch(batch)) => {
                rec.write_batch(&batch, shared)?;
                give_back(spare, shared, batch);
            }
            Next::Idle => {}
            // The receiver is gone: after a stop request that is the end.
            Next::Gone if finishing => break,
            Next::Gone => bail!("the receiver thread ended unexpectedly"),
        }
        rec.keep_up(|| inbox.held_bytes())?;
    }
    rec.finish(shared)
}

/// No wanted channel appeared within `wait_for_cell`.
fn no_cell(opts: &RecordOptions) -> anyhow::Error {
    if let Source::Remote(r) = &opts.source {
        return anyhow!(
            "no cell in domain '{}' answered through a cell-bridge at {} within {:.1} s \
             (`cellctl --remote {} fleet` lists the cells there)",
            opts.domain,
            r.endpoint(),
            opts.wait_for_cell.as_secs_f64(),
            r.endpoint()
        );
    }
    anyhow!(
        "no cell in domain '{}': none of {} appeared within {:.1} s \
         (start the cell with scripts/up.sh, or set CELL_DOMAIN to its domain)",
        opts.domain,
        opts.channels
            .iter()
            .map(|c| c.name)
            .collect::<Vec<_>>()
            .join(", "),
        opts.wait_for_cell.as_secs_f64()
    )
}

/// The file being written and what is known about its channels.
struct Recording<'a> {
    opts: &'a RecordOptions,
    writer: Option<Writer<RecordingFile>>,
    chans: Vec<Option<Chan>>,
    scene: Option<SceneOut>,
    /// The protobuf message being written (reused).
    encoded: Vec<u8>,
    /// When the first channel was attached.
    started: Option<Instant>,
    /// Payload bytes since the last chunk closed.
    pending: usize,
    last_flush: Instant,
    /// The MCAP time axis is cell time. Reference blocks carry *job* time and
    /// operator requests none (0): they are logged at the latest cell time
    /// seen on the other channels (at most one poll behind), and keep their
    /// own time as publish time.
    cell_time_ns: u64,
    beacon: Option<Option<Beacon>>,
    progress: Progress,
}

impl<'a> Recording<'a> {
    fn new(opts: &'a RecordOptions) -> Recording<'a> {
        Recording {
            opts,
            writer: None,
            chans: opts.channels.iter().map(|_| None).collect(),
            scene: None,
            encoded: Vec::new(),
            started: None,
            pending: 0,
            last_flush: Instant::now(),
            cell_time_ns: 0,
            beacon: None,
            progress: Progress {
                enabled: opts.progress,
                last: None,
            },
        }
    }

    /// Channel `i` is live: its schema and channel records, and the file
    /// itself with the first.
    fn attach(&mut self, i: usize) -> Result<()> {
        let opts = self.opts;
        if self.writer.is_none() {
            self.writer = Some(open_writer(&opts.out, opts.compression)?);
            self.started = Some(Instant::now());
        }
        if self.beacon.is_none() {
            self.beacon = Some(open_beacon(opts));
        }
        let w = self.writer.as_mut().expect("opened above");
        let info = opts.channels[i];
        let layout = layout_of(&info, opts.raw)?;
        let id = add_channel(w, &info, layout.as_ref())
            .with_context(|| format!("adding channel {}", info.name))?;
        if let (Some(g), None, true) = (
            &opts.scene,
            &self.scene,
            info.name == channels::TELEMETRY.name,
        ) {
            self.scene = Some(SceneOut::add(w, g).context("adding the 3-D scene")?);
        }
        self.chans[i] = Some(Chan {
            info,
            id,
            proto: layout,
            cell_time: !NOT_CELL_TIME.contains(&info.name),
            gaps: GapCounter::for_channel(&info),
            messages: 0,
            bytes: 0,
        });
        self.progress
            .say(&format!("cell-logger: recording {}", info.name));
        if self.chans.iter().all(Option::is_some) {
            self.progress
                .say(&format!("{ATTACHED_ALL} ({})", self.chans.len()));
        }
        Ok(())
    }

    fn write_batch(&mut self, batch: &Batch, shared: &Shared) -> Result<()> {
        let out = &self.opts.out;
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| anyhow!("samples before any channel was attached"))?;
        for &Received {
            chan,
            may_follow_loss,
            start,
            end,
        } in &batch.samples
        {
            let data = &batch.bytes[start..end];
            shared.queued.fetch_sub(data.len(), Ordering::Relaxed);
            let c = self.chans[chan]
                .as_mut()
                .ok_or_else(|| anyhow!("samples of an unattached channel"))?;
            let time_ns = read_uint(data, 8, 8).unwrap_or(0);
            if c.cell_time {
                self.cell_time_ns = time_ns;
            }
            let written = write_message(w, c, data, time_ns, self.cell_time_ns, &mut self.encoded)
                .with_context(|| format!("writing {}", out.display()))?;
            c.gaps.observe(data, may_follow_loss);
            c.bytes += written as u64;
            self.pending += written;
            if let Some(sc) = self.scene.as_mut() {
                self.pending += sc
                    .feed(w, c.info.name, data)
                    .with_context(|| format!("writing {}", out.display()))?;
            }
            if self.pending >= CHUNK_BYTES {
                // Per message, so a chunk stays within the file's buffer
                // even when a burst (a job's reference) arrives at once.
                close_chunk(w, out, &mut self.pending, &mut self.last_flush)?;
            }
        }
        Ok(())
    }

    /// The periodic work between events: a chunk closed at least every
    /// `FLUSH_EVERY`, the progress line (`held`: bytes held back), the beacon.
    fn keep_up(&mut self, held: impl Fn() -> usize) -> Result<()> {
        if let Some(w) = self.writer.as_mut() {
            if self.pending > 0 && self.last_flush.elapsed() >= FLUSH_EVERY {
                close_chunk(w, &self.opts.out, &mut self.pending, &mut self.last_flush)?;
            }
        }
        if let Some(s) = self.started {
            self.progress.tick(&self.chans, s, held, false);
        }
        if let Some(Some(b)) = self.beacon.as_mut() {
            b.tick(|| figures(&self.chans));
        }
        Ok(())
    }

    /// The summary and config metadata, the summary section, the file closed.
    fn finish(mut self, shared: &Shared) -> Result<RecordSummary> {
        let opts = self.opts;
        let Some(mut w) = self.writer.take() else {
            bail!(
                "stopped before any channel of domain '{}' was live: no file written",
                opts.domain
            )
        };
        if let Some(s) = self.started {
            self.progress.tick(&self.chans, s, || 0, true);
        }
        if let Some(Some(b)) = self.beacon.as_mut() {
            b.publish(figures(&self.chans));
        }
        if self.progress.enabled {
            eprintln!();
        }
        let seconds = self.started.map_or(0.0, |s| s.elapsed().as_secs_f64());
        let stats: Vec<ChannelStats> = self
            .chans
            .iter()
            .flatten()
            .map(|c| ChannelStats {
                channel: c.info.name.to_string(),
                messages: c.messages,
                bytes: c.bytes,
                lost: c.gaps.lost,
                lost_unit: c.gaps.unit(),
                upstream_lost: c.gaps.upstream_lost,
                skipped: c.gaps.skipped,
            })
            .chain(self.scene.iter().flat_map(|sc| sc.stats()))
            .collect();
        let missing: Vec<String> = self
            .chans
            .iter()
            .zip(&opts.channels)
            .filter(|(c, _)| c.is_none())
            .map(|(_, info)| info.name.to_string())
            .collect();
        let dropped = shared.dropped.load(Ordering::Relaxed);
        let mut meta = BTreeMap::new();
        meta.insert("missing".to_string(), missing.join(","));
        meta.insert("domain".to_string(), opts.domain.clone());
        meta.insert("seconds".to_string(), format!("{seconds:.3}"));
        meta.insert("dropped_in_memory".to_string(), dropped.to_string());
        meta.insert("channels".to_string(), serde_json::to_string(&stats)?);
        w.write_metadata(&Metadata {
            name: "cell-logger".into(),
            metadata: meta,
        })?;
        if let Some(cfg) = &opts.config {
            let text = toml::to_string(cfg).context("writing the cell's config as TOML")?;
            w.write_metadata(&Metadata {
                name: cell_readers::CONFIG_RECORD.into(),
                metadata: BTreeMap::from([("toml".to_string(), text)]),
            })?;
        }
        w.finish()
            .with_context(|| format!("finishing {}", opts.out.display()))?;
        w.into_inner()
            .finish()
            .with_context(|| format!("writing {}", opts.out.display()))?;
        let file_bytes = std::fs::metadata(&opts.out).map(|m| m.len()).unwrap_or(0);
        Ok(RecordSummary {
            missing,
            file: opts.out.clone(),
            file_bytes,
            seconds,
            channels: stats,
            dropped_in_memory: dropped,
        })
    }
}

/// Writes one payload of channel `c`, of `time_ns`, as its messages
/// (telemetry: one per tick, at the tick's own time); returns the bytes
/// written.
fn write_message(
    w: &mut Writer<RecordingFile>,
    c: &mut Chan,
    data: &[u8],
    time_ns: u64,
    cell_time_ns: u64,
    encoded: &mut Vec<u8>,
) -> Result<usize> {
    let tick = read_uint(data, 0, 8).unwrap_or(0);
    let mut header = MessageHeader {
        channel_id: c.id,
        // MCAP sequences are 32 bits; ticks wrap after 2.5 days at 20 kHz.
        sequence: tick as u32,
        log_time: if c.cell_time { time_ns } else { cell_time_ns },
        publish_time: time_ns,
    };
    let Some(l) = &c.proto else {
        w.write_to_known_channel(&header, data)?;
        c.messages += 1;
        return Ok(data.len());
    };
    if l.shape != Shape::PerSample {
        encoded.clear();
        l.encode(data, 0, encoded)?;
        w.write_to_known_channel(&header, encoded)?;
        c.messages += 1;
        return Ok(encoded.len());
    }
    let mut n = 0;
    for k in 0..l.count(data) {
        encoded.clear();
        l.encode(data, k, encoded)?;
        let (t, at) = l.sample_stamp(data, k).unwrap_or((tick, time_ns));
        header.sequence = t as u32;
        header.log_time = at;
        header.publish_time = at;
        w.write_to_known_channel(&header, encoded)?;
        c.messages += 1;
        n += encoded.len();
    }
    Ok(n)
}

/// `cell-<domain>-<UTC date>-<time>.mcap` in the working directory.
pub fn default_out(domain: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (y, mo, d) = civil_from_days((secs / 86_400) as i64);
    let s = secs % 86_400;
    PathBuf::from(format!(
        "{domain}-{y:04}{mo:02}{d:02}-{:02}{:02}{:02}.mcap",
        s / 3600,
        s / 60 % 60,
        s % 60
    ))
}

/// Gregorian date of a day count since 1970-01-01 (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }

    #[test]
    fn a_summary_names_the_channels_it_lacks() {
        let s = RecordSummary {
            file: PathBuf::from("x.mcap"),
            file_bytes: 0,
            seconds: 1.0,
            channels: Vec::new(),
            dropped_in_memory: 0,
            missing: vec!["cell/controller/telemetry".into()],
        };
        let lines = s.lines();
        assert!(lines[0].starts_with("cell/controller/telemetry"));
        assert!(lines[0].ends_with("not recorded: it never attached"));
        assert!(lines[1].starts_with("total"));
    }
}
