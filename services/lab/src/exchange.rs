//! A bare two-process exchange at the loop's rate: the floor this machine
//! allows for the cell's realtime mode, with no cell code in it.
//!
//! One process (the pacer, in the role of the HAL) publishes a sample every
//! period on absolute deadlines; the other (the answerer, in the role of the
//! controller) sends each one back. The pacer counts what the HAL counts:
//! ticks that started late, answers that were not in by the next tick, runs
//! of such misses, and stalls after which it let its schedule slip. Several
//! ways of waiting are measured, because which one is best depends on the
//! machine (`Setup::all`). `cellctl latency` and `cell-bench realtime` run it;
//! the binaries spawn the answering process themselves (`answer`).
//!
//! The services live in a domain of their own, with the loop channels'
//! payloads and QoS (buffer 4, no history, safe overflow).

use cell_shared::channels::{CurrentCommand, HalFeedback};
use cell_shared::doorbell::{Doorbell, Side};
use cell_shared::rt::{self, CpuSet, Sched};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Debug;
use std::time::{Duration, Instant};

const OUT: &str = "exchange/sample";
const BACK: &str = "exchange/answer";
/// `HalFeedback::fault` of the sample that tells the answerer to exit.
const STOP: u32 = u32::MAX;
/// `HalFeedback::tick` of the hello samples sent until the answerer replies.
const HELLO: u64 = u64::MAX;
/// The pacer further behind than this many periods re-anchors (slips), as the HAL does.
const SLIP_AFTER_TICKS: u64 = 2;
/// The sleeping answerer wakes this long before the next sample is due [ns].
const WAKE_EARLY_NS: u64 = 15_000;
/// The sleeping pacer wakes this long before its deadline, then spins [ns].
const PACER_SPIN_NS: u64 = 20_000;

type XPub<T> = Publisher<ipc::Service, T, ()>;
type XSub<T> = Subscriber<ipc::Service, T, ()>;

/// How both sides wait between samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// Busy-poll: each side keeps a CPU of its own.
    #[default]
    Spin,
    /// Sleep until shortly before the next event, then poll.
    SleepThenPoll,
    /// Poll and hand the CPU over (`sched_yield`) between polls.
    Yield,
    /// What the cell's loops do on one CPU: the pacer sleeps until shortly
    /// before its deadline and rings a doorbell after each sample; the
    /// answerer sleeps on the doorbell between samples.
    Bell,
}

/// One way of running the exchange.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Setup {
    pub wait: Wait,
    /// Both processes on one CPU (else one CPU each).
    pub shared_cpu: bool,
    /// SCHED_FIFO priority of both sides, 0 for SCHED_OTHER at nice -20.
    pub fifo: i32,
}

impl Setup {
    /// Every setup worth trying on a machine with two CPUs or more.
    pub fn all() -> Vec<Setup> {
        let mut v = Vec::new();
        for fifo in [0, 50] {
            v.push(Setup {
                wait: Wait::Spin,
                shared_cpu: false,
                fifo,
            });
            v.push(Setup {
                wait: Wait::SleepThenPoll,
                shared_cpu: false,
                fifo,
            });
            v.push(Setup {
                wait: Wait::Yield,
                shared_cpu: true,
                fifo,
            });
            v.push(Setup {
                wait: Wait::Bell,
                shared_cpu: true,
                fifo,
            });
        }
        v
    }

    /// The setup the cell's config asks for.
    pub fn of_config(rt: &cell_shared::config::Realtime) -> Setup {
        let shared_cpu = rt.placement == cell_shared::config::Placement::Shared;
        Setup {
            wait: if shared_cpu { Wait::Bell } else { Wait::Yield },
            shared_cpu,
            fifo: rt.fifo_priority,
        }
    }

    pub fn name(&self) -> String {
        let wait = match self.wait {
            Wait::Spin => "busy-poll",
            Wait::SleepThenPoll => "sleep-then-poll",
            Wait::Yield => "yield",
            Wait::Bell => "sleep-and-doorbell",
        };
        let cpu = if self.shared_cpu {
            "one CPU"
        } else {
            "a CPU each"
        };
        let sched = if self.fifo > 0 {
            format!("SCHED_FIFO {}", self.fifo)
        } else {
            "SCHED_OTHER".to_string()
        };
        format!("{wait}, {cpu}, {sched}")
    }

    /// As command-line words, for the answering process (`parse` reads them).
    pub fn to_arg(&self) -> String {
        let wait = match self.wait {
            Wait::Spin => "spin",
            Wait::SleepThenPoll => "sleep",
            Wait::Yield => "yield",
            Wait::Bell => "bell",
        };
        format!(
            "{wait}:{}:{}",
            if self.shared_cpu {
                "shared"
            } else {
                "separate"
            },
            self.fifo
        )
    }

    pub fn parse(s: &str) -> Result<Setup, String> {
        let bad = || format!("exchange setup '{s}' is not WAIT:CPUS:FIFO");
        let mut it = s.split(':');
        let wait = match it.next() {
            Some("spin") => Wait::Spin,
            Some("sleep") => Wait::SleepThenPoll,
            Some("yield") => Wait::Yield,
            Some("bell") => Wait::Bell,
            _ => return Err(bad()),
        };
        let shared_cpu = match it.next() {
            Some("shared") => true,
            Some("separate") => false,
            _ => return Err(bad()),
        };
        let fifo = it
            .next()
            .and_then(|f| f.parse().ok())
            .filter(|f| (0..=99).contains(f))
            .ok_or_else(bad)?;
        Ok(Setup {
            wait,
            shared_cpu,
            fifo,
        })
    }

    /// The pacer's and the answerer's CPUs: the last allowed CPU, and the one
    /// below it unless they share.
    fn cpus(&self) -> (CpuSet, CpuSet) {
        let allowed = CpuSet::allowed();
        let mut cpus = allowed.cpus().collect::<Vec<_>>();
        let last = cpus.pop().unwrap_or(0);
        let below = if self.shared_cpu {
            last
        } else {
            cpus.pop().unwrap_or(last)
        };
        (CpuSet::one(last), CpuSet::one(below))
    }

    /// The answerer of a doorbell exchange on one CPU runs a SCHED_FIFO
    /// priority above the pacer, as the cell's controller does above its
    /// HAL (`Sched::realtime`): it sleeps between samples, and the pacer's
    /// ring hands it the CPU at once.
    fn sched(&self, cpus: CpuSet, answerer: bool) -> Sched {
        let above = answerer && self.shared_cpu && self.wait == Wait::Bell;
        Sched {
            cpus,
            nice: -20,
            fifo_priority: if above {
                rt::answering_priority(self.fifo)
            } else {
                self.fifo
            },
            slice_ns: 0,
        }
    }
}

use cell_shared::channels::lateness;
pub use cell_shared::channels::miss_runs::{bucket as run_bucket, BUCKETS as RUN_BUCKETS};

/// What the pacer measured; the bench keeps it in its JSON as it is.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Stats {
    pub setup: Setup,
    pub setup_name: String,
    pub seconds: f64,
    pub period_ns: u64,
    pub ticks: u64,
    /// Ticks that started more than a quarter period late.
    pub late_ticks: u64,
    /// Ticks whose previous sample was not answered by then.
    pub missed_all: u64,
    /// Those whose sample went out on time and that did not follow a stall:
    /// what the HAL counts as `missed_commands`.
    pub missed: u64,
    /// Stalls of the pacer beyond `SLIP_AFTER_TICKS` periods, and the ticks
    /// they skipped.
    pub slips: u64,
    pub slipped_ticks: u64,
    /// Runs of consecutive missed answers by length (`RUN_BUCKETS`).
    pub miss_runs: [u64; cell_shared::channels::miss_runs::COUNT],
    pub longest_miss_run_ticks: u64,
    /// Every run of 20 ticks or more, in ticks, in order.
    pub long_runs: Vec<u64>,
    /// Longest stall of the pacer itself [ns].
    pub longest_stall_ns: u64,
    pub lateness_max_ns: u64,
    /// Ticks by lateness (`channels::lateness`).
    pub lateness_hist: [u64; lateness::COUNT],
    pub pacer_cpu_s: f64,
}

impl Stats {
    fn new(setup: Setup, period_ns: u64) -> Stats {
        Stats {
            setup,
            setup_name: setup.name(),
            seconds: 0.0,
            period_ns,
            ticks: 0,
            late_ticks: 0,
            missed_all: 0,
            missed: 0,
            slips: 0,
            slipped_ticks: 0,
            miss_runs: [0; cell_shared::channels::miss_runs::COUNT],
            longest_miss_run_ticks: 0,
            long_runs: Vec::with_capacity(4096),
            longest_stall_ns: 0,
            lateness_max_ns: 0,
            lateness_hist: [0; lateness::COUNT],
            pacer_cpu_s: 0.0,
        }
    }

    pub fn rate(&self, n: u64) -> f64 {
        if self.ticks == 0 {
            f64::NAN
        } else {
            n as f64 / self.ticks as f64
        }
    }

    /// How many times a watchdog of `timeout_ns` would have tripped: runs
    /// of misses at least that long (a stall of the pacer is no one's miss).
    pub fn trips(&self, timeout_ns: u64) -> usize {
        self.long_runs
            .iter()
            .filter(|n| **n * self.period_ns >= timeout_ns)
            .count()
    }

    fn end_run(&mut self, run: u64) {
        if run == 0 {
            return;
        }
        self.miss_runs[run_bucket(run)] += 1;
        self.longest_miss_run_ticks = self.longest_miss_run_ticks.max(run);
        if run >= 20 && self.long_runs.len() < self.long_runs.capacity() {
            self.long_runs.push(run);
        }
    }

    /// Adds another measurement of the same setup.
    pub fn merge(&mut self, o: &Stats) {
        self.seconds += o.seconds;
        self.ticks += o.ticks;
        self.late_ticks += o.late_ticks;
        self.missed_all += o.missed_all;
        self.missed += o.missed;
        self.slips += o.slips;
        self.slipped_ticks += o.slipped_ticks;
        for i in 0..self.miss_runs.len() {
            self.miss_runs[i] += o.miss_runs[i];
        }
        self.longest_miss_run_ticks = self.longest_miss_run_ticks.max(o.longest_miss_run_ticks);
        self.long_runs.extend_from_slice(&o.long_runs);
        self.longest_stall_ns = self.longest_stall_ns.max(o.longest_stall_ns);
        self.lateness_max_ns = self.lateness_max_ns.max(o.lateness_max_ns);
        for i in 0..self.lateness_hist.len() {
            self.lateness_hist[i] += o.lateness_hist[i];
        }
        self.pacer_cpu_s += o.pacer_cpu_s;
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExchangeError {
    #[error("exchange in domain '{domain}': {what}")]
    Ipc { domain: String, what: String },
    #[error("the answering process did not reply within {0:?}")]
    NoAnswer(Duration),
}

fn ipc_err(domain: &str, what: impl std::fmt::Display) -> ExchangeError {
    ExchangeError::Ipc {
        domain: domain.into(),
        what: what.to_string(),
    }
}

fn node(domain: &str, name: &str) -> Result<Node<ipc::Service>, ExchangeError> {
    let cfg = cell_shared::ipc::config(domain).map_err(|e| ipc_err(domain, e))?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| ipc_err(domain, format!("{e:?}")))?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_err(domain, format!("node {name}: {e:?}")))
}

fn ports<O: Debug + ZeroCopySend, I: Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    domain: &str,
    out: &str,
    back: &str,
) -> Result<(XPub<O>, XSub<I>), ExchangeError> {
    fn factory<T: Debug + ZeroCopySend>(
        node: &Node<ipc::Service>,
        domain: &str,
        name: &str,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
        ExchangeError,
    > {
        node.service_builder(
            &ServiceName::new(name).map_err(|e| ipc_err(domain, format!("{e:?}")))?,
        )
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(4)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_publishers(2)
        .max_subscribers(2)
        .max_nodes(4)
        .open_or_create()
        .map_err(|e| ipc_err(domain, format!("service {name}: {e:?}")))
    }
    let tx = factory::<O>(node, domain, out)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc_err(domain, format!("publisher {out}: {e:?}")))?;
    let rx = factory::<I>(node, domain, back)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc_err(domain, format!("subscriber {back}: {e:?}")))?;
    Ok((tx, rx))
}

#[inline]
fn send<T: Debug + ZeroCopySend>(p: &XPub<T>, v: T) {
    if let Ok(s) = p.loan_uninit() {
        let _ = s.write_payload(v).send();
    }
}

/// The answering side, for `setup`, until the pacer says stop. Run it in a
/// process of its own (the binaries' hidden `answer` subcommands).
pub fn answer(domain: &str, setup: Setup, period_ns: u64) -> Result<(), ExchangeError> {
    let node = node(domain, "exchange-answer")?;
    let (tx, rx) = ports::<CurrentCommand, HalFeedback>(&node, domain, BACK, OUT)?;
    let _ = rt::prepare(true);
    let _ = setup.sched(setup.cpus().1, true).apply();
    let mut next_due_ns = 0u64;
    let mut idle_since = Instant::now();
    let mut bell: Option<Doorbell> = None;
    let mut polls = 0u32;
    loop {
        // Read before looking: a ring after this ends the sleep below.
        let seen = bell.as_ref().map(|b| b.rings(Side::Hal));
        let mut newest = None;
        while let Ok(Some(s)) = rx.receive() {
            newest = Some(*s);
        }
        if let Some(fb) = newest {
            if fb.fault == STOP {
                return Ok(());
            }
            send(
                &tx,
                CurrentCommand {
                    tick: fb.tick,
                    time_ns: fb.time_ns,
                    ..Default::default()
                },
            );
            next_due_ns = if fb.tick == HELLO {
                0
            } else {
                fb.wall_ns + period_ns
            };
            idle_since = Instant::now();
            continue;
        }
        if idle_since.elapsed() > Duration::from_secs(30) {
            return Err(ExchangeError::NoAnswer(Duration::from_secs(30)));
        }
        match setup.wait {
            Wait::Spin => std::hint::spin_loop(),
            Wait::Yield => rt::relax(),
            Wait::Bell => match (&bell, seen) {
                (Some(b), Some(seen)) => b.sleep(Side::Hal, seen, cell_shared::doorbell::SLEEP),
                _ => {
                    // The pacer makes the doorbell once it has an answerer.
                    polls = polls.wrapping_add(1);
                    if polls.is_multiple_of(1000) {
                        bell = Doorbell::open(domain).ok();
                    }
                    rt::relax();
                }
            },
            Wait::SleepThenPoll => {
                // Anchored on the pacer's own publish time, so a late wake-up
                // does not push every later one back.
                let wake = next_due_ns.saturating_sub(WAKE_EARLY_NS);
                if next_due_ns > 0 && rt::now_ns() < wake {
                    rt::sleep_until(wake, 0);
                } else {
                    std::hint::spin_loop();
                }
            }
        }
    }
}

/// The pacing side, in the calling thread, for `seconds`, against an
/// answerer already started in `domain`. The calling thread is pinned and
/// scheduled for `setup`; call it from a thread of its own.
pub fn pace(
    domain: &str,
    setup: Setup,
    seconds: f64,
    period_ns: u64,
) -> Result<Stats, ExchangeError> {
    let end = PacerEnd::connect(domain, setup)?;
    let (tx, rx, bell) = (&end.tx, &end.rx, end.bell.as_ref());
    let _ = rt::prepare(true);
    let _ = setup.sched(setup.cpus().0, false).apply();
    let mut st = Stats::new(setup, period_ns);
    let cpu0 = thread_cpu_s();
    let t_start = rt::now_ns();
    let t_end = t_start + (seconds * 1e9) as u64;
    let mut deadline = t_start + period_ns;
    let mut tick = 0u64;
    let mut answered: Option<u64> = None;
    let mut prev_late = false;
    let mut run = 0u64;
    // The tick loop stays whole: everything a tick does is here, in the
    // order it is timed, with nothing between the deadline and the send.
    loop {
        let mut answers = || {
            while let Ok(Some(c)) = rx.receive() {
                answered = Some(c.tick);
            }
            answered
        };
        wait_for(deadline, setup.wait, bell, tick, &mut answers);
        let start = rt::now_ns();
        if start >= t_end {
            break;
        }
        answers();
        let lateness = start.saturating_sub(deadline);
        let late = lateness > period_ns / 4;
        let slipped = lateness > SLIP_AFTER_TICKS * period_ns;
        if slipped {
            st.slips += 1;
            st.slipped_ticks += lateness / period_ns;
            st.longest_stall_ns = st.longest_stall_ns.max(lateness);
            deadline = start;
        }
        if tick > 0 {
            if answered == Some(tick - 1) {
                st.end_run(run);
                run = 0;
            } else {
                st.missed_all += 1;
                run += 1;
                if !prev_late && !slipped {
                    st.missed += 1;
                }
            }
        }
        send(
            tx,
            HalFeedback {
                tick,
                time_ns: tick * period_ns,
                wall_ns: rt::now_ns(),
                ..Default::default()
            },
        );
        if let Some(b) = bell {
            b.ring(Side::Hal);
        }
        st.late_ticks += u64::from(late);
        st.lateness_max_ns = st.lateness_max_ns.max(lateness);
        st.lateness_hist[lateness::bucket(lateness)] += 1;
        prev_late = late;
        tick += 1;
        deadline += period_ns;
    }
    st.end_run(run);
    st.ticks = tick;
    st.seconds = (rt::now_ns() - t_start) as f64 * 1e-9;
    st.pacer_cpu_s = thread_cpu_s() - cpu0;
    end.stop_answerer();
    Ok(st)
}

/// The pacer's end of the exchange. Fields drop bell first, node last.
struct PacerEnd {
    bell: Option<Doorbell>,
    rx: XSub<CurrentCommand>,
    tx: XPub<HalFeedback>,
    _node: Node<ipc::Service>,
}

impl PacerEnd {
    /// The ports (and for `Wait::Bell` the doorbell), once the answerer
    /// answers.
    fn connect(domain: &str, setup: Setup) -> Result<PacerEnd, ExchangeError> {
        let node = node(domain, "exchange-pace")?;
        let (tx, rx) = ports::<HalFeedback, CurrentCommand>(&node, domain, OUT, BACK)?;
        let bell = match setup.wait {
            Wait::Bell => Some(Doorbell::create(domain).map_err(|e| ipc_err(domain, e))?),
            _ => None,
        };
        handshake(&tx, &rx)?;
        Ok(PacerEnd {
            bell,
            rx,
            tx,
            _node: node,
        })
    }

    /// Tells the answerer to stop, a few times over.
    fn stop_answerer(&self) {
        for _ in 0..5 {
            send(
                &self.tx,
                HalFeedback {
                    fault: STOP,
                    ..Default::default()
                },
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Sends hello samples until the answerer replies to one.
fn handshake(tx: &XPub<HalFeedback>, rx: &XSub<CurrentCommand>) -> Result<(), ExchangeError> {
    let limit = Duration::from_secs(10);
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        send(
            tx,
            HalFeedback {
                tick: HELLO,
                ..Default::default()
            },
        );
        std::thread::sleep(Duration::from_millis(2));
        while let Ok(Some(c)) = rx.receive() {
            if c.tick == HELLO {
                return Ok(());
            }
        }
    }
    Err(ExchangeError::NoAnswer(limit))
}

/// Waits for the deadline of tick `tick` (`answers` drains the answers
/// and says the newest answered tick).
#[inline]
fn wait_for(
    deadline_ns: u64,
    wait: Wait,
    bell: Option<&Doorbell>,
    tick: u64,
    answers: &mut impl FnMut() -> Option<u64>,
) {
    match wait {
        Wait::Bell => loop {
            // As the HAL: sleep to `PACER_SPIN_NS` before the deadline, then
            // spin if the answerer has answered and sleeps, else hand it the CPU.
            let now = rt::now_ns();
            if deadline_ns.saturating_sub(now) > PACER_SPIN_NS {
                rt::sleep_until(deadline_ns - PACER_SPIN_NS, 0);
            } else if tick == 0
                || (answers() == Some(tick - 1) && bell.is_some_and(|b| b.awaited(Side::Hal)))
            {
                std::hint::spin_loop();
            } else {
                rt::relax();
            }
            if rt::now_ns() >= deadline_ns {
                break;
            }
        },
        Wait::Spin => {
            while rt::now_ns() < deadline_ns {
                std::hint::spin_loop();
            }
        }
        Wait::SleepThenPoll => rt::sleep_until(deadline_ns, PACER_SPIN_NS),
        Wait::Yield => loop {
            rt::relax();
            if rt::now_ns() >= deadline_ns {
                break;
            }
        },
    }
}

/// CPU time of the calling thread [s].
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; the thread CPU-time clock always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// One setup measured: an answering process (this executable run with the
/// subcommand `answerer`, which calls [`answer`]), the pacer in a thread of
/// ours, the domain removed afterwards.
pub fn measure(
    domain: &str,
    setup: Setup,
    seconds: f64,
    period_ns: u64,
    answerer: &[&str],
) -> anyhow::Result<Stats> {
    use anyhow::Context;
    let exe = std::env::current_exe().context("finding our own executable")?;
    let mut child = std::process::Command::new(exe)
        .args(answerer)
        .args(["--domain", domain, "--setup", &setup.to_arg()])
        .args(["--period-ns", &period_ns.to_string()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .context("starting the exchange's answering process")?;
    let pacer_domain = domain.to_string();
    let pacer = std::thread::Builder::new()
        .name("exchange-pacer".into())
        .spawn(move || pace(&pacer_domain, setup, seconds, period_ns))
        .context("starting the pacer thread")?;
    let result = pacer
        .join()
        .map_err(|_| anyhow::anyhow!("the pacer thread panicked"));
    let t0 = Instant::now();
    while child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    cell_shared::ipc::remove_domain(domain);
    Ok(result??)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn setups_round_trip_through_their_argument() {
        for s in Setup::all() {
            assert_eq!(Setup::parse(&s.to_arg()), Ok(s));
        }
        assert!(Setup::parse("nap:shared:0").is_err());
        assert!(Setup::parse("yield:shared:100").is_err());
    }

    #[test]
    fn runs_land_in_their_buckets() {
        assert_eq!(run_bucket(1), 0);
        assert_eq!(run_bucket(3), 1);
        assert_eq!(run_bucket(7), 2);
        assert_eq!(run_bucket(19), 3);
        assert_eq!(run_bucket(20), 4);
        assert_eq!(run_bucket(5000), 5);
        let mut s = Stats::new(Setup::all()[0], 50_000);
        s.end_run(150);
        s.end_run(30);
        assert_eq!(s.trips(5_000_000), 1, "150 ticks = 7.5 ms");
        assert_eq!(s.trips(1_000_000), 2);
    }
}
