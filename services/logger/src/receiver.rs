//! The logger's receiver thread: it owns the iceoryx2 node and subscribers
//! (ports stay on the thread that made them), copies waiting samples out into
//! batches for the writer, and subscribes to wanted channels as they appear.

use crate::queue::{next_batch, Batch, Event, Shared};
use crate::recorder::{POLL, QUEUE_LIMIT, RESCAN};
use anyhow::{anyhow, Result};
use cell_readers::taps::{logger_node, open_tap, Tap};
use cell_shared::channels::ChannelInfo;
use cell_shared::ipc;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The receiver's way to its channels.
pub(crate) enum Attacher {
    Local(LocalAttacher),
    /// The remote, the cell's name, and whether its channels are subscribed.
    Remote(Arc<cell_shared::remote::Remote>, String, bool),
}

/// Service discovery in a local domain.
pub(crate) struct LocalAttacher {
    domain: String,
    node: ipc::CellNode,
    warned: Vec<bool>,
}

impl LocalAttacher {
    pub(crate) fn new(domain: &str, n: usize) -> Result<LocalAttacher> {
        Ok(LocalAttacher {
            domain: domain.to_string(),
            node: logger_node(domain, "cell-logger")?,
            warned: vec![false; n],
        })
    }

    /// Subscribes to wanted channels that have appeared.
    pub(crate) fn scan(
        &mut self,
        wanted: &[ChannelInfo],
        taps: &mut [Option<Box<dyn Tap>>],
        tx: &mpsc::Sender<Event>,
    ) -> Result<()> {
        let live =
            ipc::list_services(&self.domain).map_err(|e| anyhow!("service discovery: {e}"))?;
        for (i, c) in wanted.iter().enumerate() {
            // A service whose nodes are all gone belongs to a dead cell.
            let is_live = live
                .iter()
                .any(|s| s.name == c.name && s.pattern == "publish_subscribe" && s.nodes > 0);
            if taps[i].is_some() || !is_live {
                continue;
            }
            match open_tap(&self.node, c.name) {
                Some(Ok(t)) => {
                    taps[i] = Some(t);
                    let _ = tx.send(Event::Attached(i));
                }
                Some(Err(e)) if e.is::<cell_readers::taps::Full>() => {
                    let _ = tx.send(Event::Failed(e));
                }
                Some(Err(e)) if !self.warned[i] => {
                    self.warned[i] = true;
                    let _ = tx.send(Event::Warning(format!("{e:#} (retrying)")));
                }
                _ => {}
            }
        }
        Ok(())
    }
}

impl Attacher {
    pub(crate) fn scan(
        &mut self,
        wanted: &[ChannelInfo],
        taps: &mut [Option<Box<dyn Tap>>],
        tx: &mpsc::Sender<Event>,
    ) -> Result<()> {
        match self {
            Attacher::Local(local) => local.scan(wanted, taps, tx),
            Attacher::Remote(_, _, true) => Ok(()),
            Attacher::Remote(remote, cell, subscribed) => {
                // Subscribed first, then asked: the answer comes back over the
                // same route, after the subscriptions reached the bridge.
                let mut opened = Vec::with_capacity(wanted.len());
                for c in wanted {
                    opened.push(cell_readers::taps::open_remote(remote, cell, c)?);
                }
                match remote.call(
                    cell,
                    &cell_shared::rpc::Request::Status,
                    Duration::from_secs(2),
                ) {
                    Ok(_) => {}
                    Err(cell_shared::remote::RemoteError::NoCell { .. }) => return Ok(()),
                    Err(e) => return Err(e.into()),
                }
                for (i, t) in opened.into_iter().enumerate() {
                    taps[i] = Some(t);
                    let _ = tx.send(Event::Attached(i));
                }
                *subscribed = true;
                Ok(())
            }
        }
    }
}

pub(crate) fn receive(
    mut attach: Attacher,
    wanted: &[ChannelInfo],
    tx: &mpsc::Sender<Event>,
    spare: &mpsc::Receiver<Batch>,
    shared: &Shared,
) -> Result<()> {
    let mut taps: Vec<Option<Box<dyn Tap>>> = wanted.iter().map(|_| None).collect();
    let mut dropped_before = vec![false; wanted.len()];
    let mut last_scan: Option<Instant> = None;
    let mut unused: Option<Batch> = None;
    loop {
        let stopping = shared.stop.load(Ordering::Relaxed);
        if !stopping && last_scan.is_none_or(|t| t.elapsed() >= RESCAN) {
            last_scan = Some(Instant::now());
            attach.scan(wanted, &mut taps, tx)?;
        }
        let mut batch = unused.take().unwrap_or_else(|| next_batch(spare, shared));
        let mut busy = false;
        let mut gone = false;
        for (i, t) in taps.iter_mut().enumerate() {
            let Some(t) = t else { continue };
            let mut first = batch.samples.len();
            let mut mark = std::mem::take(&mut dropped_before[i]);
            let n = t.drain(&mut |b: &[u8]| {
                if shared.queued.load(Ordering::Relaxed) >= QUEUE_LIMIT {
                    shared.dropped.fetch_add(1, Ordering::Relaxed);
                    mark = true;
                    return;
                }
                if batch.full_for(b.len()) {
                    // Sent on rather than grown: a job's reference burst would
                    // otherwise copy into fresh memory, megabytes of it.
                    let full = std::mem::replace(&mut batch, next_batch(spare, shared));
                    gone |= tx.send(Event::Batch(full)).is_err();
                    first = 0;
                }
                shared.queued.fetch_add(b.len(), Ordering::Relaxed);
                batch.push(i, mark, b);
                mark = false;
            })?;
            dropped_before[i] = mark;
            busy |= n > 0 && n >= t.buffer().div_ceil(4);
            // Fewer samples than the buffer holds: it never filled, so safe
            // overflow dropped nothing since the last drain. (After a batch
            // was sent on mid-drain, the mark goes on this batch's first
            // sample of the channel, later than the loss but never missed.)
            if n >= t.buffer() && batch.samples.len() > first {
                batch.samples[first].may_follow_loss = true;
            }
        }
        if gone {
            return Ok(());
        }
        if batch.samples.is_empty() {
            unused = Some(batch);
        } else if tx.send(Event::Batch(batch)).is_err() {
            return Ok(());
        }
        // The drain above ran after the stop request: what was published up to
        // the stop is in the file.
        if stopping {
            return Ok(());
        }
        if !busy {
            std::thread::sleep(POLL);
        }
    }
}
