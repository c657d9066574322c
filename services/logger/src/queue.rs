//! The queue between the logger's two threads: batches of copied samples,
//! their spare pool, and the writer's inbox, which holds them back while a
//! lockstep run uses the cores (`pace`).

use crate::pace::{self, Pace};
use crate::recorder::NOT_CELL_TIME;
use cell_readers::ctypes::read_uint;
use cell_shared::channels::{self, ChannelInfo, ClockMode, HalStatus};
use std::collections::VecDeque;
use std::mem::offset_of;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// One drain of every subscriber on its way to the writer: the samples back
/// to back in one buffer, which the writer hands back for the next drain (a
/// buffer per sample cost the logger a malloc, a free and fresh pages each).
pub(crate) struct Batch {
    pub(crate) bytes: Vec<u8>,
    pub(crate) samples: Vec<Received>,
}

/// One sample of a `Batch`: `bytes[start..end]`.
pub(crate) struct Received {
    pub(crate) chan: usize,
    /// Samples may have been lost just before this one: the subscriber's buffer
    /// was full when drained, or the queue to the writer was.
    pub(crate) may_follow_loss: bool,
    pub(crate) start: usize,
    pub(crate) end: usize,
}

impl Batch {
    /// A batch with room for a lockstep cell's 10 ms drain (growing it
    /// copies what it holds).
    pub(crate) fn fresh() -> Batch {
        Batch {
            bytes: Vec::with_capacity(BATCH_ROOM),
            samples: Vec::with_capacity(BATCH_ROOM / 1024),
        }
    }

    /// `n` more bytes would outgrow a batch that already holds samples.
    pub(crate) fn full_for(&self, n: usize) -> bool {
        !self.samples.is_empty() && self.bytes.len() + n > self.bytes.capacity()
    }

    pub(crate) fn push(&mut self, chan: usize, may_follow_loss: bool, data: &[u8]) {
        let start = self.bytes.len();
        self.bytes.extend_from_slice(data);
        self.samples.push(Received {
            chan,
            may_follow_loss,
            start,
            end: self.bytes.len(),
        });
    }

    pub(crate) fn clear(&mut self) {
        self.bytes.clear();
        self.samples.clear();
    }
}

/// Emptied batches kept for reuse, up to this much memory; more are freed,
/// so that a realtime writer's stall does not pin its backlog's memory for the
/// rest of the recording. A lockstep cell's logger pages this much in ahead
/// (`top_up`), as much as it may hold: copying a run into fresh memory cost
/// the receiver a page fault per 4 kB, about half of its time during the run.
pub(crate) const SPARE_BYTES: usize = pace::HOLD_LIMIT;
/// The room of a new batch: a 10 ms drain of a lockstep cell at 20x real time
/// is about 1.5 MB.
pub(crate) const BATCH_ROOM: usize = 2 << 20;

pub(crate) enum Event {
    Attached(usize),
    Batch(Batch),
    Warning(String),
    Failed(anyhow::Error),
}

pub(crate) struct Shared {
    pub(crate) stop: AtomicBool,
    pub(crate) queued: AtomicUsize,
    pub(crate) dropped: AtomicU64,
    /// Capacity of the batches waiting for reuse.
    pub(crate) spare_bytes: AtomicUsize,
}

/// What the writer takes next, held back while the cell runs faster than
/// real time (`pace`).
pub(crate) struct Inbox {
    held: VecDeque<Event>,
    pace: Pace,
    /// Per channel: its `time_ns` is cell time.
    cell_time: Vec<bool>,
    /// Where the HAL's status is among the channels, if it is recorded.
    hal_status: Option<usize>,
    /// The cell is a lockstep cell: its HAL says so, or it ran fast.
    lockstep: bool,
}

pub(crate) enum Next {
    Event(Event),
    /// Nothing to write yet: the writer's timers run.
    Idle,
    /// The receiver is gone and nothing is held.
    Gone,
}

impl Inbox {
    /// The inbox of a recording of `channels`.
    pub(crate) fn new(channels: &[ChannelInfo]) -> Inbox {
        Inbox {
            held: VecDeque::new(),
            hal_status: channels
                .iter()
                .position(|c| c.name == channels::HAL_STATUS.name),
            lockstep: false,
            pace: Pace::default(),
            cell_time: channels
                .iter()
                .map(|c| !NOT_CELL_TIME.contains(&c.name))
                .collect(),
        }
    }

    /// The next event to write, in arrival order; `Idle` at least every
    /// 50 ms. `may_hold` is false once stopping: then all is written.
    pub(crate) fn next(
        &mut self,
        rx: &mpsc::Receiver<Event>,
        may_hold: bool,
        queued: usize,
    ) -> Next {
        let mut gone = false;
        loop {
            match rx.try_recv() {
                Ok(ev) => self.arrived(ev),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    gone = true;
                    break;
                }
            }
        }
        let now = Instant::now();
        let hold = may_hold && self.pace.holds(now, queued);
        self.lockstep |= hold;
        if !hold {
            if let Some(ev) = self.held.pop_front() {
                return Next::Event(ev);
            }
        }
        if gone {
            return if self.held.is_empty() {
                Next::Gone
            } else {
                Next::Idle
            };
        }
        let wait = if hold {
            pace::RECHECK
        } else {
            Duration::from_millis(50)
        };
        match rx.recv_timeout(wait) {
            Ok(ev) => {
                self.arrived(ev);
                match hold {
                    true => Next::Idle,
                    false => self.held.pop_front().map_or(Next::Idle, Next::Event),
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                self.pace.rested();
                Next::Idle
            }
            Err(mpsc::RecvTimeoutError::Disconnected) if self.held.is_empty() => Next::Gone,
            Err(mpsc::RecvTimeoutError::Disconnected) => Next::Idle,
        }
    }

    /// Bytes of the samples held.
    pub(crate) fn held_bytes(&self) -> usize {
        let batch = |e: &Event| match e {
            Event::Batch(b) => b.bytes.len(),
            _ => 0,
        };
        self.held.iter().map(batch).sum()
    }

    /// Nothing held and not holding: the writer keeps up.
    pub(crate) fn caught_up(&self) -> bool {
        self.held.is_empty() && !self.pace.fast(Instant::now())
    }

    /// A lockstep cell: the writer pages its hold's memory in ahead (`top_up`).
    pub(crate) fn lockstep(&self) -> bool {
        self.lockstep
    }

    pub(crate) fn arrived(&mut self, ev: Event) {
        if let Event::Batch(b) = &ev {
            let latest = b
                .samples
                .iter()
                .rev()
                .find(|r| self.cell_time.get(r.chan).copied().unwrap_or(false));
            if let Some(r) = latest {
                let time_ns = read_uint(&b.bytes[r.start..r.end], 8, 8).unwrap_or(0);
                self.pace.saw(Instant::now(), time_ns);
            }
            if !self.lockstep {
                let status = b
                    .samples
                    .iter()
                    .rev()
                    .find(|r| Some(r.chan) == self.hal_status);
                let clock = status.and_then(|r| {
                    read_uint(&b.bytes[r.start..r.end], offset_of!(HalStatus, clock), 4)
                });
                self.lockstep = clock == Some(u64::from(ClockMode::Lockstep.code()));
            }
        }
        self.held.push_back(ev);
    }
}

/// Returns a written batch to the spare pool, or frees it when the pool is full.
pub(crate) fn give_back(spare: &mpsc::Sender<Batch>, shared: &Shared, mut batch: Batch) {
    batch.clear();
    let room = batch.bytes.capacity();
    if shared.spare_bytes.load(Ordering::Relaxed) + room <= SPARE_BYTES {
        shared.spare_bytes.fetch_add(room, Ordering::Relaxed);
        let _ = spare.send(batch);
    }
}

/// A spare batch, or a new one.
pub(crate) fn next_batch(spare: &mpsc::Receiver<Batch>, shared: &Shared) -> Batch {
    match spare.try_recv() {
        Ok(b) => {
            let room = b.bytes.capacity();
            shared.spare_bytes.fetch_sub(room, Ordering::Relaxed);
            b
        }
        Err(_) => Batch::fresh(),
    }
}

/// Adds spare batches of memory already paged in, up to `SPARE_BYTES`, so
/// that the receiver copies a lockstep run into memory that faults no page.
/// At most `TOP_UP_SLICE` per call, from the writer's loop while it keeps up:
/// a run that starts meanwhile stops it.
pub(crate) fn top_up(spare: &mpsc::Sender<Batch>, shared: &Shared) {
    let t0 = Instant::now();
    while shared.spare_bytes.load(Ordering::Relaxed) + BATCH_ROOM <= SPARE_BYTES
        && t0.elapsed() < TOP_UP_SLICE
    {
        // Written, not only allocated: untouched pages are mapped on first touch.
        let mut batch = Batch::fresh();
        batch.bytes.resize(BATCH_ROOM, 0xA5);
        batch.bytes.clear();
        shared.spare_bytes.fetch_add(BATCH_ROOM, Ordering::Relaxed);
        if spare.send(batch).is_err() {
            return;
        }
    }
}

/// How long one `top_up` call may take.
pub(crate) const TOP_UP_SLICE: Duration = Duration::from_millis(10);

#[cfg(test)]
mod tests {
    use super::*;
    use std::thread::sleep;

    /// A telemetry payload (channel 0) of cell time `time_ns`.
    fn telemetry(tx: &mpsc::Sender<Event>, time_ns: u64) {
        let mut data = vec![0u8; channels::TELEMETRY.info().size];
        data[8..16].copy_from_slice(&time_ns.to_le_bytes());
        let mut b = Batch::fresh();
        b.push(0, false, &data);
        tx.send(Event::Batch(b)).unwrap();
    }

    fn time_of(n: Next) -> Option<u64> {
        match n {
            Next::Event(Event::Batch(b)) => read_uint(&b.bytes, 8, 8),
            _ => None,
        }
    }

    #[test]
    fn a_realtime_stream_is_written_as_it_comes() {
        let mut inbox = Inbox::new(&[channels::TELEMETRY.info()]);
        let (tx, rx) = mpsc::channel();
        let mut t_ns = 0;
        for _ in 0..6 {
            telemetry(&tx, t_ns);
            assert_eq!(time_of(inbox.next(&rx, true, 0)), Some(t_ns));
            sleep(pace::WINDOW);
            // Never more than real time, however late the sleep wakes.
            t_ns += pace::WINDOW.as_nanos() as u64;
        }
        assert!(inbox.caught_up() && !inbox.lockstep());
    }

    #[test]
    fn a_lockstep_run_is_held_in_order_until_the_stop() {
        let mut inbox = Inbox::new(&[channels::TELEMETRY.info()]);
        let (tx, rx) = mpsc::channel();
        // 10 s of cell time per window of wall time: fast even if a sleep
        // here oversleeps by seconds.
        let step_ns = 10_000_000_000;
        telemetry(&tx, 0);
        assert_eq!(time_of(inbox.next(&rx, true, 0)), Some(0));
        sleep(pace::WINDOW);
        telemetry(&tx, step_ns);
        // From the sample that shows the pace on, what arrives is held.
        for k in 2..5 {
            assert!(matches!(inbox.next(&rx, true, 0), Next::Idle), "held");
            telemetry(&tx, k * step_ns);
        }
        assert!(matches!(inbox.next(&rx, true, 0), Next::Idle), "held");
        assert!(inbox.lockstep() && !inbox.caught_up());
        assert_eq!(inbox.held_bytes(), 4 * channels::TELEMETRY.info().size);
        // Past the hold limit it writes again, oldest first.
        assert_eq!(
            time_of(inbox.next(&rx, true, pace::HOLD_LIMIT)),
            Some(step_ns)
        );
        assert_eq!(
            time_of(inbox.next(&rx, true, pace::HOLD_LIMIT)),
            Some(2 * step_ns)
        );
        // A stop writes the rest in order, then the end once the receiver is gone.
        drop(tx);
        assert_eq!(time_of(inbox.next(&rx, false, 0)), Some(3 * step_ns));
        assert_eq!(time_of(inbox.next(&rx, false, 0)), Some(4 * step_ns));
        assert!(matches!(inbox.next(&rx, false, 0), Next::Gone));
    }
}
