//! Bare iceoryx2 exchanges of the loop's two payloads (`HalFeedback`, 144 B,
//! out; `CurrentCommand`, 48 B, back) between this process and a child of the
//! same binary (`cell-bench peer ...`), in a private domain, with the loop
//! channels' QoS (buffer 4, no history, safe overflow). No cell code runs in
//! them: they are the baselines.
//!
//! - ping-pong: both sides busy-poll; one round trip at a time. `Ping` and
//!   `Pong` also run inside the hand-off pair's two processes, in blocks
//!   between the pair's (pair.rs), on services of their own.
//!
//! The realtime baseline, a paced exchange in several ways of waiting, is
//! `cell_lab::exchange` (`cellctl latency` runs it too).

use anyhow::{anyhow, bail, Context, Result};
use cell_shared::channels::{CurrentCommand, HalFeedback};
use cell_shared::ipc as cell_ipc;
use cell_shared::rt;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::fmt::Debug;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const OUT: &str = "bench/feedback";
pub const BACK: &str = "bench/command";
/// `HalFeedback.fault` of the sample that tells the peer to exit.
pub const STOP: u32 = u32::MAX;
/// `HalFeedback.fault` of the sample that hands a peer back to its caller
/// (the pair's controller side, between its blocks).
pub const SWITCH: u32 = u32::MAX - 1;
/// `HalFeedback.tick` of the hello samples sent until the peer answers.
pub const HELLO: u64 = u64::MAX;

pub type RawNode = Node<ipc::Service>;
pub type RawPub<T> = Publisher<ipc::Service, T, ()>;
pub type RawSub<T> = Subscriber<ipc::Service, T, ()>;

/// A node of `domain`, iceoryx2's signal handling off (as in the loop processes).
pub fn node(domain: &str, name: &str) -> Result<RawNode> {
    let cfg = cell_ipc::config(domain)?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| anyhow!("node name {name}: {e:?}"))?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("creating node {name} in domain {domain}: {e:?}"))
}

fn factory<T: Debug + ZeroCopySend>(
    node: &RawNode,
    name: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>> {
    node.service_builder(&ServiceName::new(name).map_err(|e| anyhow!("{e:?}"))?)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(4)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_publishers(2)
        .max_subscribers(4)
        .max_nodes(8)
        .open_or_create()
        .map_err(|e| anyhow!("service {name}: {e:?}"))
}

pub fn publisher<T: Debug + ZeroCopySend>(node: &RawNode, name: &str) -> Result<RawPub<T>> {
    factory::<T>(node, name)?
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .map_err(|e| anyhow!("publisher {name}: {e:?}"))
}

pub fn subscriber<T: Debug + ZeroCopySend>(node: &RawNode, name: &str) -> Result<RawSub<T>> {
    factory::<T>(node, name)?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("subscriber {name}: {e:?}"))
}

#[inline]
fn send<T: Debug + ZeroCopySend + Copy>(p: &RawPub<T>, v: T) {
    if let Ok(s) = p.loan_uninit() {
        let _ = s.write_payload(v).send();
    }
}

/// The peer process: this binary again, `peer <mode>` in `domain`.
pub fn spawn_peer(mode: &str, domain: &str, extra: &[String]) -> Result<Child> {
    let exe = std::env::current_exe().context("own executable")?;
    Command::new(exe)
        .args(["peer", mode, "--domain", domain])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting the peer process")
}

/// The initiating side of the ping-pong: sends a `HalFeedback` and waits for
/// the `CurrentCommand` that answers it, busy-polling.
pub struct Ping {
    tx: RawPub<HalFeedback>,
    rx: RawSub<CurrentCommand>,
    next: u64,
}

impl Ping {
    pub fn open(node: &RawNode) -> Result<Ping> {
        Ok(Ping {
            tx: publisher::<HalFeedback>(node, OUT)?,
            rx: subscriber::<CurrentCommand>(node, BACK)?,
            next: 0,
        })
    }

    /// Sends hello samples until the peer answers one (it is subscribed and polling).
    pub fn handshake(&self) -> Result<()> {
        let t0 = Instant::now();
        loop {
            send(
                &self.tx,
                HalFeedback {
                    tick: HELLO,
                    ..Default::default()
                },
            );
            let until = Instant::now() + Duration::from_millis(5);
            while Instant::now() < until {
                if let Ok(Some(s)) = self.rx.receive() {
                    if s.tick == HELLO {
                        // Drain the answers to the other hellos.
                        std::thread::sleep(Duration::from_millis(20));
                        while let Ok(Some(_)) = self.rx.receive() {}
                        return Ok(());
                    }
                }
                std::hint::spin_loop();
            }
            if t0.elapsed() > Duration::from_secs(10) {
                bail!("the peer process did not answer within 10 s");
            }
        }
    }

    /// `n` round trips (or until `max_time`, or the first without an answer
    /// within 1 s), the first `skip` not recorded. An answer carries the
    /// peer's time for the round before it, so the first round of a call
    /// gives no figure.
    pub fn rounds(&mut self, n: usize, skip: usize, max_time: Duration, r: &mut PingPong) {
        let t_start = Instant::now();
        // (rtt, out) of the previous round, completed by the next answer's
        // report of the peer's processing time for it.
        let mut prev: Option<(u64, u64)> = None;
        for j in 0..n {
            if t_start.elapsed() > max_time {
                break;
            }
            let i = self.next;
            self.next += 1;
            let t0 = rt::now_ns();
            send(
                &self.tx,
                HalFeedback {
                    tick: i,
                    wall_ns: t0,
                    ..Default::default()
                },
            );
            let mut spins = 0u32;
            let answer = loop {
                if let Ok(Some(s)) = self.rx.receive() {
                    if s.tick == i {
                        break Some(*s);
                    }
                    continue;
                }
                spins = spins.wrapping_add(1);
                if spins.is_multiple_of(100_000) && rt::now_ns() - t0 > 1_000_000_000 {
                    break None;
                }
                std::hint::spin_loop();
            };
            let t1 = rt::now_ns();
            let Some(a) = answer else {
                // Should not happen with safe overflow and buffer 4: the peer
                // is gone or stalled, and waiting on would cost a second a round.
                r.lost += 1;
                break;
            };
            if let Some((rtt, out)) = prev {
                let proc_prev = a.iq_a[0] as u64;
                if j > skip {
                    r.rtt.push(rtt);
                    r.out.push(out);
                    r.handoff.push(rtt.saturating_sub(proc_prev));
                    r.back
                        .push(rtt.saturating_sub(proc_prev).saturating_sub(out));
                }
            }
            prev = Some((t1 - t0, a.time_ns.saturating_sub(t0)));
        }
        r.wall_s += t_start.elapsed().as_secs_f64();
    }

    /// Sends the peer out of `Pong::serve`: `SWITCH` returns to its caller,
    /// `STOP` ends it.
    pub fn release(&self, fault: u32) {
        send(
            &self.tx,
            HalFeedback {
                tick: HELLO - 1,
                fault,
                ..Default::default()
            },
        );
    }
}

fn stop_peer(ping: &Ping, mut child: Child) {
    for _ in 0..5 {
        ping.release(STOP);
        std::thread::sleep(Duration::from_millis(5));
    }
    let t0 = Instant::now();
    while child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Per-round figures of the ping-pong [ns].
#[derive(Debug, Default)]
pub struct PingPong {
    /// Send of the 88 B sample to receipt of the 48 B answer.
    pub rtt: Vec<u64>,
    /// `rtt` minus the peer's own receive-to-sent time: the hand-off alone.
    pub handoff: Vec<u64>,
    /// Send to the peer's receipt.
    pub out: Vec<u64>,
    /// The peer's send completed to our receipt.
    pub back: Vec<u64>,
    /// Rounds with no answer within 1 s (each ends its call).
    pub lost: usize,
    pub peer_cpu_s: f64,
    pub own_cpu_s: f64,
    pub wall_s: f64,
}

impl PingPong {
    /// Appends another run's round trips (rounds of one figure).
    pub fn extend(&mut self, other: PingPong) {
        self.rtt.extend(other.rtt);
        self.handoff.extend(other.handoff);
        self.out.extend(other.out);
        self.back.extend(other.back);
        self.lost += other.lost;
        self.peer_cpu_s += other.peer_cpu_s;
        self.own_cpu_s += other.own_cpu_s;
        self.wall_s += other.wall_s;
    }
}

/// `rounds` measured round trips after `warmup` unmeasured ones (or until
/// `max_time`), with a peer process of its own.
pub fn ping_pong(
    domain: &str,
    rounds: usize,
    warmup: usize,
    max_time: Duration,
    poll: &str,
) -> Result<PingPong> {
    let node = node(domain, "bench-ping")?;
    let mut ping = Ping::open(&node)?;
    let child = spawn_peer("pong", domain, &["--poll".into(), poll.into()])?;
    let pid = child.id();
    let result = (|| -> Result<PingPong> {
        ping.handshake()?;
        let mut r = PingPong {
            rtt: Vec::with_capacity(rounds),
            handoff: Vec::with_capacity(rounds),
            out: Vec::with_capacity(rounds),
            back: Vec::with_capacity(rounds),
            ..Default::default()
        };
        let peer0 = crate::sys::proc_cpu_s(pid).unwrap_or(0.0);
        let own0 = crate::sys::thread_cpu_s();
        ping.rounds(rounds + warmup + 1, warmup, max_time, &mut r);
        if r.lost > 0 {
            bail!(
                "the pong process stopped answering after {} round trips",
                r.rtt.len()
            );
        }
        r.peer_cpu_s = crate::sys::proc_cpu_s(pid).unwrap_or(0.0) - peer0;
        r.own_cpu_s = crate::sys::thread_cpu_s() - own0;
        Ok(r)
    })();
    stop_peer(&ping, child);
    drop((ping, node));
    cell_shared::ipc::remove_domain(domain);
    result
}

/// How `Pong::serve` ended.
#[derive(Debug, PartialEq, Eq)]
pub enum Served {
    Stopped,
    Switched,
}

/// The answering side of the ping-pong.
pub struct Pong {
    rx: RawSub<HalFeedback>,
    tx: RawPub<CurrentCommand>,
    backoff: bool,
    /// Receive to sent of the last answer [ns], reported with the next one.
    proc_prev: u64,
}

impl Pong {
    /// `poll`: `spin` (busy poll) or `backoff` (the cell's `rt::backoff`).
    pub fn open(node: &RawNode, poll: &str) -> Result<Pong> {
        let backoff = match poll {
            "spin" => false,
            "backoff" => true,
            other => bail!("--poll {other}: use spin or backoff"),
        };
        Ok(Pong {
            rx: subscriber::<HalFeedback>(node, OUT)?,
            tx: publisher::<CurrentCommand>(node, BACK)?,
            backoff,
            proc_prev: 0,
        })
    }

    /// Answers every sample until `STOP` or `SWITCH` arrives.
    pub fn serve(&mut self) -> Result<Served> {
        let mut last_seen = Instant::now();
        let mut spins = 0u32;
        loop {
            match self.rx.receive() {
                Ok(Some(sample)) => {
                    // Copied out and released first, as the controller does:
                    // the release is part of the hand-off on both sides.
                    let s = *sample;
                    drop(sample);
                    let t_rx = rt::now_ns();
                    match s.fault {
                        STOP => return Ok(Served::Stopped),
                        SWITCH => return Ok(Served::Switched),
                        _ => {}
                    }
                    send(
                        &self.tx,
                        CurrentCommand {
                            tick: s.tick,
                            time_ns: t_rx,
                            iq_a: [self.proc_prev as f64, 0.0, 0.0],
                            flags: 0,
                            epoch: 0,
                            ..Default::default()
                        },
                    );
                    self.proc_prev = rt::now_ns() - t_rx;
                    spins = 0;
                    last_seen = Instant::now();
                }
                _ => {
                    spins = spins.wrapping_add(1);
                    if self.backoff {
                        rt::backoff(spins);
                    } else {
                        std::hint::spin_loop();
                    }
                    if spins.is_multiple_of(65_536) && last_seen.elapsed() > Duration::from_secs(10)
                    {
                        bail!("no sample for 10 s; the bench went away");
                    }
                }
            }
        }
    }
}

/// The answering side of the ping-pong (runs in the child process).
pub fn pong(domain: &str, poll: &str) -> Result<()> {
    let node = node(domain, "bench-pong")?;
    let mut pong = Pong::open(&node, poll)?;
    while pong.serve()? == Served::Switched {}
    Ok(())
}
