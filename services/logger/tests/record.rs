//! End-to-end: the real `cell-logger` binary records a synthetic cell published
//! from this test process, in a domain of its own; the file is read back with
//! the mcap crate and through `report` and `export_csv`. The file-format checks
//! here are of `--raw` (the payload bytes); the protobuf default is decoded by
//! a stock decoder in `tests/tests/foxglove.rs`.
//!
//! Tests take the machine-wide lock of the cell tests (`tests/lib.rs`): a
//! spinning lockstep cell on the second core would make the publisher late and
//! the timing figures meaningless.

use cell_logger::synthetic::{self, Published, SynthOptions};
use cell_readers::ctypes::{CtypesSchema, ENCODING};
use cell_readers::taps;
use cell_shared::channels;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Lock(#[allow(dead_code)] File);

fn lock() -> Lock {
    let f =
        File::create(std::env::temp_dir().join("microfactory-cell-tests.lock")).expect("lock file");
    // SAFETY: flock on a valid descriptor; blocks until the other test's cell is gone.
    unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX) };
    Lock(f)
}

/// A domain and a scratch directory, removed when dropped.
struct Domain {
    name: String,
    dir: PathBuf,
}

impl Domain {
    fn new(tag: &str) -> Domain {
        let name = format!("lg{}{tag}", std::process::id());
        let dir = std::env::temp_dir().join(format!("cell-logger-test-{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Domain { name, dir }
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        let down = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/down.sh");
        let ran = Command::new("bash")
            .arg(&down)
            .arg("--quiet")
            .env("CELL_DOMAIN", &self.name)
            .env("CELL_RUN_DIR", &self.dir)
            .status()
            .is_ok_and(|s| s.success());
        if !ran {
            cell_shared::ipc::remove_domain(&self.name);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn logger(d: &Domain, args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_cell-logger"))
        .args(args)
        .env("CELL_DOMAIN", &d.name)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cell-logger starts")
}

fn signal(c: &Child, sig: i32) {
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(c.id() as i32, sig) };
}

fn finish(c: Child, timeout: Duration) -> Output {
    let t0 = Instant::now();
    let mut c = c;
    while c.try_wait().unwrap().is_none() {
        if t0.elapsed() > timeout {
            let _ = c.kill();
            panic!("cell-logger did not finish within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    c.wait_with_output().unwrap()
}

fn publisher(
    d: &Domain,
    opts: SynthOptions,
) -> (Arc<AtomicBool>, std::thread::JoinHandle<Published>) {
    let _ = d;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    (
        stop,
        std::thread::spawn(move || {
            synthetic::publish(&opts, &s).expect("synthetic cell publishes")
        }),
    )
}

/// Starts the logger first (it must wait for the cell, and pick up the
/// reference and request channels that appear a second later still), then a
/// synthetic cell of 3000 blocks with a law switch at block 1000; returns what
/// was published and the logger's output once stopped.
fn record_synthetic_cell(d: &Domain, out: &Path) -> (Published, Output) {
    let child = logger(
        d,
        &[
            "--out",
            out.to_str().unwrap(),
            "--duration",
            "60",
            "--wait",
            "10",
            "--raw",
            "--no-scene",
        ],
    );
    std::thread::sleep(Duration::from_millis(500));
    let (stop, pubh) = publisher(
        d,
        SynthOptions {
            domain: d.name.clone(),
            blocks: Some(3_000),
            seconds: Some(30.0),
            switch_at_block: Some(1_000),
            wait_for_subscribers: true,
            late_channels: Duration::from_secs(1),
        },
    );
    let published = pubh.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, libc::SIGINT);
    let o = finish(child, Duration::from_secs(20));
    stop.store(true, Ordering::Relaxed);
    (published, o)
}

/// The logger exits cleanly, quietly off a terminal, and its summary has a
/// line per channel with every published sample and nothing lost.
fn assert_logger_summary_counts_everything(o: &Output, published: &Published) {
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "cell-logger failed: {}\n{stdout}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Not a terminal: no progress line.
    assert!(
        !String::from_utf8_lossy(&o.stderr).contains("samples"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(published.telemetry_blocks, 3_000);
    assert!(
        published.reference_blocks > 100
            && published.hal_requests + published.controller_requests >= 1,
        "{published:?}"
    );

    // The summary lines: one per channel, nothing lost.
    for (name, n) in published.by_channel() {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("no line for {name}:\n{stdout}"));
        assert!(
            line.contains(&format!("samples={n} ")),
            "{line} (published {n})"
        );
        assert!(line.contains("lost=0 "), "{line}");
    }
}

/// The recordable channels a synthetic cell opens, sorted.
fn expected_topics() -> Vec<&'static str> {
    // A shadow's channels exist only where a controller runs: not here.
    let unopened = [
        cell_shared::channels::SHADOW_TELEMETRY.name,
        cell_shared::channels::SNAPSHOT.name,
    ];
    let mut expected: Vec<&str> = taps::recordable()
        .iter()
        .map(|c| c.name)
        .filter(|n| !unopened.contains(n))
        .collect();
    expected.sort();
    expected
}

/// The file's summary section, with the mcap crate and no code of ours:
/// the expected channels, uncompressed chunks, every message counted, and a
/// ctypes schema per channel. Returns the channel id of each topic.
fn assert_mcap_summary(
    buf: &[u8],
    published: &Published,
    expected: &[&str],
) -> BTreeMap<String, u16> {
    let summary = mcap::Summary::read(buf)
        .unwrap()
        .expect("finished file has a summary");
    let topics: BTreeMap<String, u16> = summary
        .channels
        .values()
        .map(|c| (c.topic.clone(), c.id))
        .collect();
    assert_eq!(
        topics.keys().map(String::as_str).collect::<Vec<_>>(),
        expected
    );
    // Uncompressed chunks unless asked otherwise.
    assert!(!summary.chunk_indexes.is_empty());
    for c in &summary.chunk_indexes {
        assert_eq!(c.compression, "", "chunk at {}", c.chunk_start_offset);
    }
    let stats = summary.stats.as_ref().expect("statistics");
    for (name, n) in published.by_channel() {
        assert_eq!(
            stats
                .channel_message_counts
                .get(&topics[name])
                .copied()
                .unwrap_or(0),
            n,
            "{name}"
        );
    }
    for c in summary.channels.values() {
        let schema = c.schema.as_ref().expect("every channel has a schema");
        assert_eq!(
            (schema.encoding.as_str(), c.message_encoding.as_str()),
            (ENCODING, ENCODING)
        );
        let s = CtypesSchema::parse(&schema.data).unwrap();
        let info = channels::all()
            .into_iter()
            .find(|i| i.name == c.topic)
            .unwrap();
        assert_eq!((s.type_name.as_str(), s.size), (info.type_name, info.size));
        assert_eq!(
            c.metadata["schema"].as_bytes(),
            &schema.data[..],
            "metadata carries the same schema"
        );
    }
    topics
}

/// Each message's sequence and times agree with its payload's tick and time;
/// telemetry is consecutive and logged at its own time.
fn assert_message_times(buf: &[u8], topics: &BTreeMap<String, u16>) {
    let mut next_tick = None;
    let tm = topics[channels::TELEMETRY.name];
    for m in mcap::MessageStream::new(buf).unwrap() {
        let m = m.unwrap();
        let tick = u64::from_le_bytes(m.data[0..8].try_into().unwrap());
        let time_ns = u64::from_le_bytes(m.data[8..16].try_into().unwrap());
        assert_eq!(m.sequence, tick as u32, "{}", m.channel.topic);
        assert_eq!(m.publish_time, time_ns);
        if m.channel.id == tm {
            assert_eq!(m.log_time, time_ns);
            if let Some(n) = next_tick {
                assert_eq!(tick, n, "telemetry ticks are consecutive");
            }
            next_tick = Some(tick + 20);
        } else if m.channel.topic == channels::REFERENCE.name {
            // Job time in the payload, cell time of arrival on the time axis.
            assert!(m.log_time >= 1_000 * synthetic::TICK_NS, "{}", m.log_time);
        }
    }
}

/// report: two segments (the law switched at block 1000), stats, plots.
fn assert_report(d: &Domain, out: &Path, published: &Published) -> cell_readers::report::Report {
    let plots = d.dir.join("plots");
    let r = cell_readers::report(out, Some(&plots)).unwrap();
    assert!(r.truncated.is_none(), "{r:#?}");
    let tm = r.telemetry.as_ref().unwrap();
    assert_eq!((tm.samples, tm.lost_ticks), (60_000, Some(0)));
    let seg = &r.segments;
    assert_eq!(
        seg.iter()
            .map(|s| s.controller.as_str())
            .collect::<Vec<_>>(),
        ["ijc", "cc"],
        "{r:#?}"
    );
    assert_eq!(seg[0].samples, 20_000);
    for s in seg {
        let c = s.contour.as_ref().unwrap();
        assert!(
            c.mean_um > 3.0 && c.mean_um < 8.0 && c.max_um >= c.mean_um && c.max_um < 10.0,
            "{s:#?}"
        );
    }
    assert!(
        seg[0].contour.as_ref().unwrap().convergence_s > 0.05,
        "the first segment starts with a decaying error"
    );
    let t = r.timing.as_ref().unwrap();
    assert_eq!(t.overruns, published.overruns);
    let period = t.period_ns.unwrap();
    assert!((period.mean - 50_000.0).abs() < 500.0, "{t:#?}");
    assert_eq!(period.max, 120_000);
    assert!(
        r.channels.iter().all(|c| c.lost.unwrap_or(0) == 0),
        "{r:#?}"
    );
    assert_eq!(r.plots.len(), 4, "{r:#?}");
    for p in &r.plots {
        assert!(std::fs::metadata(p).unwrap().len() > 10_000, "{p}");
    }
    r
}

/// What --json prints reads back as a report (floats to within their last
/// digit: serde_json's parser is not round-trip exact).
fn assert_report_json_reads_back(r: &cell_readers::report::Report) {
    let json = serde_json::to_string(r).unwrap();
    let back: cell_readers::report::Report = serde_json::from_str(&json).unwrap();
    assert_eq!(
        (&back.channels, &back.telemetry),
        (&r.channels, &r.telemetry)
    );
    assert_eq!(back.segments.len(), r.segments.len());
}

/// CSV: one file per channel, one row per telemetry sample.
fn assert_csv_export(d: &Domain, out: &Path, channels: usize) {
    let csv = cell_readers::export_csv(out, &d.dir.join("csv")).unwrap();
    assert_eq!(csv.len(), channels);
    let tm_csv = csv
        .iter()
        .find(|p| p.ends_with("cell_controller_telemetry.csv"))
        .unwrap();
    let text = std::fs::read_to_string(tm_csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(header.contains(&"x_m[2]") && header.contains(&"contour_error_m"));
    assert_eq!(lines.count(), 60_000);
}

/// Copies the recording and its plots to `CELL_LOGGER_KEEP`, when set, for a
/// look by hand.
fn keep_if_asked(out: &Path, r: &cell_readers::report::Report) {
    if let Some(keep) = std::env::var_os("CELL_LOGGER_KEEP") {
        let keep = PathBuf::from(keep);
        std::fs::create_dir_all(&keep).unwrap();
        std::fs::copy(out, keep.join("rec.mcap")).unwrap();
        for p in &r.plots {
            let p = Path::new(p);
            std::fs::copy(p, keep.join(p.file_name().unwrap())).unwrap();
        }
    }
}

#[test]
fn records_every_sample_and_reads_back() {
    let _l = lock();
    let d = Domain::new("a");
    let out = d.dir.join("rec.mcap");
    let (published, o) = record_synthetic_cell(&d, &out);
    assert_logger_summary_counts_everything(&o, &published);

    let buf = std::fs::read(&out).unwrap();
    let expected = expected_topics();
    let topics = assert_mcap_summary(&buf, &published, &expected);
    assert_message_times(&buf, &topics);

    let r = assert_report(&d, &out, &published);
    assert_report_json_reads_back(&r);
    assert_csv_export(&d, &out, expected.len());
    keep_if_asked(&out, &r);
}

#[test]
fn a_killed_logger_leaves_a_readable_file() {
    let _l = lock();
    let d = Domain::new("k");
    let out = d.dir.join("cut.mcap");
    let (stop, pubh) = publisher(
        &d,
        SynthOptions {
            domain: d.name.clone(),
            blocks: None,
            seconds: Some(20.0),
            switch_at_block: None,
            wait_for_subscribers: false,
            late_channels: Duration::ZERO,
        },
    );
    std::thread::sleep(Duration::from_millis(300));
    let child = logger(
        &d,
        &[
            "--out",
            out.to_str().unwrap(),
            "--channels",
            "telemetry,controller/status",
            "--compression",
            "zstd",
        ],
    );
    // Killed once it has written several chunks, however long its start
    // took (a process started beside a realtime cell's FIFO loops may wait
    // a second or two for a CPU).
    let deadline = std::time::Instant::now() + Duration::from_secs(15);
    let written = || std::fs::metadata(&out).map_or(0, |m| m.len());
    while written() < 4_000_000 && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    signal(&child, libc::SIGKILL);
    let _ = finish(child, Duration::from_secs(5));
    stop.store(true, Ordering::Relaxed);
    let _ = pubh.join();

    let buf = std::fs::read(&out).unwrap();
    assert!(
        mcap::Summary::read(&buf)
            .map(|s| s.is_none())
            .unwrap_or(true),
        "a killed logger wrote no summary"
    );
    // --compression zstd: every complete chunk says so.
    let mut chunks = 0;
    for r in
        mcap::read::LinearReader::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .unwrap()
    {
        let Ok(r) = r else { break };
        if let mcap::records::Record::Chunk { header, .. } = r {
            assert_eq!(header.compression, "zstd");
            chunks += 1;
        }
    }
    assert!(chunks > 0, "no complete chunk");
    let mut n = 0;
    let mut topics = std::collections::BTreeSet::new();
    for m in mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
        .unwrap()
    {
        let Ok(m) = m else { break };
        topics.insert(m.channel.topic.clone());
        n += 1;
    }
    // Chunks close every 1 MiB (~0.13 s of telemetry) or 1 s: all but the
    // last of what it wrote is there.
    assert!(n > 500, "only {n} messages readable");
    assert!(topics.contains(channels::TELEMETRY.name), "{topics:?}");
    let r = cell_readers::report(&out, None).unwrap();
    let tm = r.telemetry.as_ref().unwrap();
    assert!(tm.samples > 10_000, "{r:#?}");
    assert_eq!(tm.lost_ticks, Some(0));
}

#[test]
fn lz4_chunks_hold_every_sample() {
    let _l = lock();
    let d = Domain::new("z");
    let out = d.dir.join("lz4.mcap");
    let (stop, pubh) = publisher(
        &d,
        SynthOptions {
            domain: d.name.clone(),
            blocks: Some(1_000),
            seconds: Some(30.0),
            switch_at_block: None,
            wait_for_subscribers: true,
            late_channels: Duration::ZERO,
        },
    );
    let child = logger(
        &d,
        &[
            "--out",
            out.to_str().unwrap(),
            "--compression",
            "lz4",
            "--raw",
            "--no-scene",
        ],
    );
    let published = pubh.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, libc::SIGINT);
    let o = finish(child, Duration::from_secs(20));
    stop.store(true, Ordering::Relaxed);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let buf = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().expect("summary");
    assert!(!summary.chunk_indexes.is_empty());
    for c in &summary.chunk_indexes {
        assert_eq!(c.compression, "lz4", "chunk at {}", c.chunk_start_offset);
    }
    let mut telemetry = 0;
    for m in mcap::MessageStream::new(&buf).unwrap() {
        if m.unwrap().channel.topic == channels::TELEMETRY.name {
            telemetry += 1;
        }
    }
    assert_eq!(telemetry, published.telemetry_blocks);
    assert_eq!(published.telemetry_blocks, 1_000);
}

#[test]
fn no_cell_is_a_plain_error_naming_the_domain() {
    let d = Domain::new("n");
    let t0 = Instant::now();
    let o = finish(
        logger(
            &d,
            &[
                "--out",
                d.dir.join("x.mcap").to_str().unwrap(),
                "--wait",
                "0.5",
            ],
        ),
        Duration::from_secs(10),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(
        err.contains(&format!("no cell in domain '{}'", d.name)),
        "{err}"
    );
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert!(
        !d.dir.join("x.mcap").exists(),
        "no empty file is left behind"
    );
}

#[test]
fn an_unknown_channel_lists_the_valid_ones() {
    let d = Domain::new("u");
    let o = finish(
        logger(&d, &["--channels", "telemetry,bogus"]),
        Duration::from_secs(10),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("unknown channel 'bogus'") && err.contains("cell/controller/telemetry"),
        "{err}"
    );
}
