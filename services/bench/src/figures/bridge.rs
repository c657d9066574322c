//! Figure 6, bridge: the cell's telemetry through `cell-bridge` and zenoh on
//! loopback, read back in this process.
//!
//! Per clock (lockstep, realtime), a private cell with a bridge runs a long
//! job while this process holds two readers of the same telemetry: an
//! iceoryx2 subscriber in the cell's domain (the direct path, the best this
//! machine allows) and a zenoh client of the bridge. Both stamp each block
//! when they take it, on one clock, so the bridge's one-way latency is the
//! zenoh stamp less the direct one, block by block. Loss is counted from the
//! ticks the remote reader saw (`GapCounter`, as the logger counts), the
//! bridge's CPU from /proc. In realtime the cell's missed commands and
//! overruns are taken over one window without the bridge and one with it.

use crate::cell::{self, Cell};
use crate::context::Ctx;
use crate::stats::ratio;
use crate::table::{pct, Figure, Row};
use anyhow::{anyhow, Context, Result};
use cell_readers::gaps::GapCounter;
use cell_shared::channels::{self, TelemetryBlock};
use cell_shared::config::ClockMode;
use cell_shared::remote::{self, Remote};
use cell_shared::{ipc, rt};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Goals: latency median and p99 below this [ms], the bridge's CPU at most
/// this share of a core, the realtime counters with the bridge at most this
/// ratio of those without.
pub const LATENCY_GOAL_MS: f64 = 5.0;
pub const CPU_GOAL: f64 = 0.10;
pub const COUNTER_RATIO_GOAL: f64 = 1.2;

/// How often the two readers look for blocks.
const READ_EVERY: Duration = Duration::from_micros(200);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Run {
    pub clock: String,
    pub seconds: f64,
    /// Telemetry blocks the remote reader took, and the ticks they held.
    pub blocks: u64,
    pub ticks: u64,
    /// Ticks the remote reader never got (its `GapCounter`).
    pub lost_ticks: u64,
    /// Blocks the direct reader took (the baseline's count).
    pub direct_blocks: u64,
    pub latency_median_ms: f64,
    pub latency_p99_ms: f64,
    pub latency_max_ms: f64,
    /// Blocks both readers saw (the latency's sample).
    pub matched: u64,
    pub bridge_cpu_share: f64,
    /// Realtime: the cell's counters over a window without the bridge and one
    /// with it (`None` in lockstep).
    pub missed_without: Option<u64>,
    pub missed_with: Option<u64>,
    pub overruns_without: Option<u64>,
    pub overruns_with: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tunnel: Option<Tunnel>,
}

/// The baseline: iceoryx2's own zenoh tunnel relaying the same telemetry
/// service into a second iceoryx2 domain, read there by an iceoryx2
/// subscriber (realtime only, in a window of its own after the bridge's).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Tunnel {
    pub blocks: u64,
    pub ticks: u64,
    pub lost_ticks: u64,
    pub latency_median_ms: f64,
    pub latency_p99_ms: f64,
    pub latency_max_ms: f64,
    /// CPU of the sending and the receiving tunnel, shares of one core.
    pub cpu_share_send: f64,
    pub cpu_share_receive: f64,
    /// Why there are no figures (the tunnel is not installed, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Bridge {
    pub runs: Vec<Run>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Block arrival times [ns, `rt::now_ns`] by first tick, from one reader.
type Arrivals = HashMap<u64, u64>;

/// What a reader saw: arrivals, its loss counter, blocks and ticks taken.
struct Seen {
    arrivals: Arrivals,
    gaps: GapCounter,
    blocks: u64,
    ticks: u64,
}

struct Reader {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Result<Seen>>,
}

impl Reader {
    fn stop(self) -> Result<Seen> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle
            .join()
            .map_err(|_| anyhow!("a bench reader panicked"))?
    }
}

/// Hands each waiting block's bytes to the closure it is given.
type Take = Box<dyn FnMut(&mut dyn FnMut(&[u8])) -> Result<()>>;

/// A thread that makes its ports with `open` (iceoryx2 ports stay on the
/// thread that made them) and reads blocks until stopped.
fn reader(name: &str, open: impl FnOnce() -> Result<Take> + Send + 'static) -> Result<Reader> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            let mut take = open()?;
            let _ = ready_tx.send(());
            let mut seen = Seen {
                arrivals: Arrivals::with_capacity(1 << 17),
                gaps: GapCounter::for_channel(&channels::TELEMETRY.info()),
                blocks: 0,
                ticks: 0,
            };
            while !s.load(Ordering::Relaxed) {
                take(&mut |bytes: &[u8]| {
                    let now = rt::now_ns();
                    seen.gaps.observe(bytes, false);
                    if let Some(b) = cell_readers::ctypes::payload::<TelemetryBlock>(bytes) {
                        seen.arrivals.insert(b.tick, now);
                        seen.ticks += b.count as u64;
                    }
                    seen.blocks += 1;
                })?;
                std::thread::sleep(READ_EVERY);
            }
            Ok(seen)
        })?;
    ready_rx
        .recv_timeout(Duration::from_secs(10))
        .map_err(|_| anyhow!("the {name} reader did not start"))?;
    Ok(Reader { stop, handle })
}

/// An iceoryx2 subscriber of the telemetry in `domain`: the direct path, or
/// the far side of the tunnel.
fn iceoryx_reader(name: &'static str, domain: &str) -> Result<Reader> {
    let d = domain.to_string();
    reader(name, move || {
        let node = crate::raw::node(&d, name)?;
        let sub = ipc::subscriber::<TelemetryBlock>(&node, &channels::TELEMETRY, Some(2048))?;
        Ok(Box::new(move |out: &mut dyn FnMut(&[u8])| {
            let _keep = &node;
            while let Ok(Some(b)) = sub.receive() {
                let p: &TelemetryBlock = &b;
                // SAFETY: a #[repr(C)] payload whose every byte is initialised
                // (see cell_readers::taps).
                let bytes = unsafe {
                    std::slice::from_raw_parts(
                        p as *const TelemetryBlock as *const u8,
                        std::mem::size_of::<TelemetryBlock>(),
                    )
                };
                out(bytes);
            }
            Ok(())
        }))
    })
}

fn remote_reader(remote: &Remote, domain: &str) -> Result<Reader> {
    let sub = remote.subscribe(&remote::key(domain, "telemetry"), 1 << 14)?;
    reader("bench-remote", move || {
        Ok(Box::new(move |out: &mut dyn FnMut(&[u8])| {
            while let Ok(Some(s)) = sub.try_recv() {
                out(&remote::payload(&s));
            }
            Ok(())
        }))
    })
}

/// One-way latencies [ms] of the blocks both saw, sorted.
fn latencies(far: &Seen, near: &Seen) -> Vec<f64> {
    let mut lat: Vec<f64> = far
        .arrivals
        .iter()
        .filter_map(|(tick, t)| {
            near.arrivals
                .get(tick)
                .map(|n| (*t as f64 - *n as f64) / 1e6)
        })
        .collect();
    lat.sort_by(f64::total_cmp);
    lat
}

fn quantile(sorted: &[f64], p: f64) -> f64 {
    sorted
        .get(((sorted.len() as f64 - 1.0) * p).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// The tunnel's binary: `$CELL_TUNNEL_BIN`, else where scripts/bench.sh
/// installs it (`target/tools/bin`, beside the cell's binaries).
fn tunnel_bin(ctx: &Ctx) -> std::path::PathBuf {
    std::env::var_os("CELL_TUNNEL_BIN")
        .map(Into::into)
        .unwrap_or_else(|| ctx.bins.join("../tools/bin/iox2-link-tunnel-zenoh"))
}

/// One side of the tunnel: it reads `./config/iceoryx2.toml` from its
/// working directory (it has no flag for it) and a zenoh config.
fn tunnel_side(dir: &std::path::Path, domain: &str, zenoh: &str, qos: bool) -> Result<()> {
    std::fs::create_dir_all(dir.join("config"))?;
    let mut iox = format!(
        "[global]\nroot-path = \"{}/\"\nprefix = \"{}\"\n",
        ipc::root_dir().display(),
        ipc::prefix(domain)
    );
    if qos {
        // The receiving side creates the mirrored service with its defaults:
        // the telemetry's own QoS (`cell_shared::channels`), or our subscriber is refused.
        let q = channels::TELEMETRY.qos;
        iox.push_str(&format!(
            "[defaults.publish-subscribe]\nmax-subscribers = {}\nmax-publishers = {}\nmax-nodes = 14\n\
             subscriber-max-buffer-size = {}\npublisher-history-size = {}\nenable-safe-overflow = {}\n",
            q.max_subscribers, q.max_publishers, q.buffer, q.history, q.safe_overflow
        ));
    }
    std::fs::write(dir.join("config/iceoryx2.toml"), iox)?;
    std::fs::write(dir.join("zenoh.json5"), zenoh)?;
    Ok(())
}

fn measure_tunnel(ctx: &Ctx, cell: &Cell, window: Duration) -> Result<Tunnel> {
    let exe = tunnel_bin(ctx);
    if !exe.exists() {
        return Ok(Tunnel {
            error: Some(format!(
                "{} not found (scripts/bench.sh installs it: cargo install iceoryx2-integrations-zenoh-link-tunnel-cli)",
                exe.display()
            )),
            ..Default::default()
        });
    }
    let far_domain = format!("{}tb", cell.domain);
    let [mut send, mut receive] = start_tunnel(&exe, cell, &far_domain)?;
    let result = tunnel_window(&cell.domain, &far_domain, [send.id(), receive.id()], window);
    for c in [&mut send, &mut receive] {
        let _ = c.kill();
        let _ = c.wait();
    }
    ipc::remove_domain(&far_domain);
    result.or_else(|e| {
        Ok(Tunnel {
            error: Some(format!("{e:#}")),
            ..Default::default()
        })
    })
}

/// The tunnel's two sides over loopback TCP, relaying the cell's telemetry
/// into `far_domain`: [sending, receiving].
fn start_tunnel(
    exe: &std::path::Path,
    cell: &Cell,
    far_domain: &str,
) -> Result<[std::process::Child; 2]> {
    let port = free_port()?;
    let root = cell.dir.join("tunnel");
    let zenoh = |listen: &str, connect: &str| {
        format!(
            "{{ mode: \"peer\", listen: {{ endpoints: [{listen}] }}, connect: {{ endpoints: [{connect}] }}, \
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }} }}"
        )
    };
    let ep = format!("\"tcp/127.0.0.1:{port}\"");
    tunnel_side(&root.join("send"), &cell.domain, &zenoh(&ep, ""), false)?;
    tunnel_side(&root.join("receive"), far_domain, &zenoh("", &ep), true)?;
    let spawn = |side: &str, extra: &[&str]| -> Result<std::process::Child> {
        let log = std::fs::File::create(root.join(format!("{side}.log")))?;
        Ok(std::process::Command::new(exe)
            .current_dir(root.join(side))
            .args([
                "-z",
                "zenoh.json5",
                "--poll",
                "1",
                "-a",
                channels::TELEMETRY.name,
            ])
            .args(extra)
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()?)
    };
    let send = spawn("send", &[])?;
    // Without --poll the receiving side stopped delivering in tests here.
    let receive = spawn("receive", &["--reactive"])?;
    Ok([send, receive])
}

/// Telemetry read directly in `domain` and through the tunnel in
/// `far_domain` for `window`, with the CPU of the tunnel's sides `pids`.
fn tunnel_window(
    domain: &str,
    far_domain: &str,
    pids: [u32; 2],
    window: Duration,
) -> Result<Tunnel> {
    let t0 = Instant::now();
    let far = loop {
        match iceoryx_reader("bench-tunnel", far_domain) {
            Ok(r) => break r,
            Err(_) if t0.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(200))
            }
            Err(e) => return Err(e.context("the tunnel's mirrored service never appeared")),
        }
    };
    let near = iceoryx_reader("bench-direct", domain)?;
    let cpu = || pids.map(|p| crate::sys::proc_cpu_s(p).unwrap_or(f64::NAN));
    let c0 = cpu();
    let w0 = Instant::now();
    std::thread::sleep(window);
    let wall = w0.elapsed().as_secs_f64();
    let c1 = cpu();
    let near = near.stop()?;
    let far = far.stop()?;
    let lat = Latency::of(&far, &near);
    Ok(Tunnel {
        blocks: far.blocks,
        ticks: far.ticks,
        lost_ticks: far.gaps.lost,
        latency_median_ms: lat.median_ms,
        latency_p99_ms: lat.p99_ms,
        latency_max_ms: lat.max_ms,
        cpu_share_send: (c1[0] - c0[0]) / wall,
        cpu_share_receive: (c1[1] - c0[1]) / wall,
        error: None,
    })
}

/// One-way latencies [ms] of the blocks both readers saw.
struct Latency {
    median_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    matched: u64,
}

impl Latency {
    fn of(far: &Seen, near: &Seen) -> Latency {
        let lat = latencies(far, near);
        Latency {
            median_ms: quantile(&lat, 0.5),
            p99_ms: quantile(&lat, 0.99),
            max_ms: lat.last().copied().unwrap_or(f64::NAN),
            matched: lat.len() as u64,
        }
    }
}

fn counters(cell: &Cell) -> Result<(u64, u64)> {
    let s = cell.status()?;
    Ok((s.hal.missed_commands, s.loop_total.overruns))
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

fn measure_clock(ctx: &Ctx, clock: &str, seconds: f64) -> Result<Run> {
    let port = free_port()?;
    let mut cell = start_cell(ctx, clock, port, seconds)?;
    let window = Duration::from_secs_f64(seconds);
    let realtime = clock == "realtime";
    let without = if realtime {
        crate::say(&format!("bridge: realtime, {seconds} s without the bridge"));
        let a = counters(&cell)?;
        std::thread::sleep(window);
        let b = counters(&cell)?;
        Some((b.0 - a.0, b.1 - a.1))
    } else {
        None
    };
    let pid = cell.spawn("cell-bridge", &[])?;
    let remote = connect(&format!("tcp/127.0.0.1:{port}"), &cell.domain)?;
    crate::say(&format!("bridge: {clock}, {seconds} s with the bridge"));
    let with = bridge_window(&cell, &remote, pid, window)?;
    let tunnel = if realtime {
        cell.signal("cell-bridge", libc::SIGTERM);
        crate::say(&format!(
            "bridge: realtime, {seconds} s through the iceoryx2 zenoh tunnel"
        ));
        Some(measure_tunnel(ctx, &cell, window)?)
    } else {
        None
    };
    let _ = cell.cellctl(&["abort"]);
    cell.stop();
    let _ = std::fs::remove_dir_all(overlay_dir(&cell.domain));
    let lat = Latency::of(&with.far, &with.near);
    Ok(Run {
        clock: clock.into(),
        seconds: with.wall,
        blocks: with.far.blocks,
        ticks: with.far.ticks,
        lost_ticks: with.far.gaps.lost,
        direct_blocks: with.near.blocks,
        latency_median_ms: lat.median_ms,
        latency_p99_ms: lat.p99_ms,
        latency_max_ms: lat.max_ms,
        matched: lat.matched,
        bridge_cpu_share: with.cpu_s / with.wall,
        missed_without: without.map(|w| w.0),
        missed_with: realtime.then_some(with.counters.0),
        overruns_without: without.map(|w| w.1),
        overruns_with: realtime.then_some(with.counters.1),
        tunnel,
    })
}

/// The cell with the bridge configured on `port`, running a job that
/// outlasts the windows.
fn start_cell(ctx: &Ctx, clock: &str, port: u16, seconds: f64) -> Result<Cell> {
    let domain = ctx.domain(&format!("br{}", &clock[..2]));
    let config = cell::overlay_config(
        &ctx.config_path,
        &overlay_dir(&domain),
        "bridge.toml",
        &format!(
            "[bridge]\nlisten = [\"tcp/127.0.0.1:{port}\"]\nloopback_tcp = true\nallow_control = false\n{}",
            // The job ends long before the window in lockstep; the figure is
            // the bridge at the cell's full tick rate, not at its idle rest.
            if clock == "lockstep" { "\n[cell]\nlockstep_idle_hz = 0.0\n" } else { "" }
        ),
    )?;
    let clock_mode: ClockMode = clock.parse().map_err(anyhow::Error::msg)?;
    let cell = cell::start(&ctx.bins, &config, &domain, clock_mode)?;
    // The default spiral at a slow feed (realtime: 2 x window; lockstep runs
    // it many times faster).
    let feed = (0.28 / (2.5 * seconds)).clamp(0.0005, 0.08);
    let _ = cell.cellctl(&["run", "--feed", &format!("{feed:.5}")])?;
    Ok(cell)
}

/// Where the cell of `domain` keeps its config with the bridge's section.
fn overlay_dir(domain: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("cell-bench-{domain}-config"))
}

/// The bridge at `endpoint`, once it answers a status call for `domain`.
fn connect(endpoint: &str, domain: &str) -> Result<Remote> {
    let t0 = Instant::now();
    loop {
        if let Ok(r) = Remote::connect(endpoint, None, None) {
            if r.call(
                domain,
                &cell_shared::rpc::Request::Status,
                Duration::from_secs(2),
            )
            .is_ok()
            {
                return Ok(r);
            }
        }
        if t0.elapsed() > Duration::from_secs(20) {
            return Err(anyhow!("the bridge did not answer at {endpoint}"));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One window with the bridge: both readers, the bridge's CPU, the cell's counters.
struct BridgeWindow {
    near: Seen,
    far: Seen,
    wall: f64,
    /// The bridge's CPU time over the window [s].
    cpu_s: f64,
    /// Missed commands and overruns over the window.
    counters: (u64, u64),
}

fn bridge_window(cell: &Cell, remote: &Remote, pid: u32, window: Duration) -> Result<BridgeWindow> {
    let direct = iceoryx_reader("bench-direct", &cell.domain)?;
    let far = remote_reader(remote, &cell.domain)?;
    let c0 = counters(cell)?;
    let cpu0 = crate::sys::proc_cpu_s(pid).unwrap_or(f64::NAN);
    let w0 = Instant::now();
    std::thread::sleep(window);
    let wall = w0.elapsed().as_secs_f64();
    let cpu1 = crate::sys::proc_cpu_s(pid).unwrap_or(f64::NAN);
    let c1 = counters(cell)?;
    Ok(BridgeWindow {
        near: direct.stop()?,
        far: far.stop()?,
        wall,
        cpu_s: cpu1 - cpu0,
        counters: (c1.0 - c0.0, c1.1 - c0.1),
    })
}

pub fn measure(ctx: &Ctx, seconds: f64) -> Result<Bridge> {
    if !ctx.bins.join("cell-bridge").exists() {
        return Ok(Bridge {
            runs: Vec::new(),
            error: Some(format!(
                "{} not found",
                ctx.bins.join("cell-bridge").display()
            )),
        });
    }
    let mut runs = Vec::new();
    for clock in ["lockstep", "realtime"] {
        runs.push(measure_clock(ctx, clock, seconds).with_context(|| format!("bridge, {clock}"))?);
    }
    Ok(Bridge { runs, error: None })
}

/// Counter ratio with the bridge over without; 1 when both are 0.
fn counter_ratio(with: Option<u64>, without: Option<u64>) -> Option<f64> {
    match (with?, without?) {
        (0, 0) => Some(1.0),
        (w, o) => ratio(w as f64, o as f64),
    }
}

impl Run {
    fn counters_met(&self) -> bool {
        let ok = |w: Option<u64>, o: Option<u64>| {
            // Within the ratio, or within one event of the window without.
            match (w, o) {
                (Some(w), Some(o)) => {
                    w as f64 <= (o as f64 * COUNTER_RATIO_GOAL).max(o as f64 + 1.0)
                }
                _ => true,
            }
        };
        ok(self.missed_with, self.missed_without) && ok(self.overruns_with, self.overruns_without)
    }
}

impl Figure for Bridge {
    fn rows(&self) -> Vec<Row> {
        let mut rows = Vec::new();
        for r in &self.runs {
            let realtime = r.clock == "realtime";
            let tunnel = r.tunnel.as_ref().filter(|t| t.error.is_none());
            let base = |f: &dyn Fn(&Tunnel) -> String| tunnel.map_or("-".to_string(), f);
            rows.push(
                Row::new(
                    format!(
                        "6 bridge {}: telemetry ticks lost over zenoh (base: iceoryx2 tunnel)",
                        r.clock
                    ),
                    format!("{} of {}", r.lost_ticks, r.ticks),
                    base(&|t| format!("{} of {}", t.lost_ticks, t.ticks)),
                )
                .goal("0 lost", r.lost_ticks == 0 && r.blocks > 0),
            );
            let latency = Row::new(
                format!(
                    "  {} one-way latency median / p99 (after a direct iceoryx2 reader)",
                    r.clock
                ),
                format!("{:.2} / {:.2} ms", r.latency_median_ms, r.latency_p99_ms),
                base(&|t| format!("{:.2} / {:.2} ms", t.latency_median_ms, t.latency_p99_ms)),
            );
            let cpu = Row::new(
                format!(
                    "  {} bridge CPU share of one core (base: tunnel, both ends)",
                    r.clock
                ),
                pct(r.bridge_cpu_share),
                base(&|t| pct(t.cpu_share_send + t.cpu_share_receive)),
            );
            if realtime {
                rows.push(latency.goal(
                    "< 5 ms",
                    r.latency_median_ms < LATENCY_GOAL_MS && r.latency_p99_ms < LATENCY_GOAL_MS,
                ));
                rows.push(cpu.goal("<= 10 %", r.bridge_cpu_share <= CPU_GOAL));
            } else {
                // Lockstep runs many times faster than 20 kHz: the goals are
                // the realtime cell's; these rows show the bridge's headroom.
                rows.push(latency);
                rows.push(cpu);
            }
            if let (Some(mw), Some(mo)) = (r.missed_with, r.missed_without) {
                rows.push(
                    Row::new(
                        "  realtime missed commands / overruns with the bridge (base: without)",
                        format!("{mw} / {}", r.overruns_with.unwrap_or(0)),
                        format!("{mo} / {}", r.overruns_without.unwrap_or(0)),
                    )
                    .ratio(counter_ratio(r.missed_with, r.missed_without))
                    .goal("<= 1.2x", r.counters_met()),
                );
            }
        }
        rows
    }

    fn notes(&self) -> Vec<String> {
        let mut n: Vec<String> = self.error.iter().map(|e| format!("bridge: {e}")).collect();
        for r in &self.runs {
            n.push(format!(
                "bridge {}: {:.1} s, {} ticks ({:.1} kHz), {} blocks remote / {} direct, latency from {} blocks seen by both, max {:.2} ms",
                r.clock,
                r.seconds,
                r.ticks,
                r.ticks as f64 / r.seconds / 1e3,
                r.blocks,
                r.direct_blocks,
                r.matched,
                r.latency_max_ms
            ));
            if let Some(t) = &r.tunnel {
                match &t.error {
                    Some(e) => n.push(format!("bridge baseline: {e}")),
                    None => n.push(format!(
                        "bridge baseline (iceoryx2 zenoh tunnel, --poll 1): {} blocks, max {:.2} ms, CPU send {} receive {}",
                        t.blocks,
                        t.latency_max_ms,
                        pct(t.cpu_share_send),
                        pct(t.cpu_share_receive)
                    )),
                }
            }
        }
        n
    }
}
