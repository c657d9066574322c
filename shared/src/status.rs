//! Status snapshots from a loop to the thread that publishes them: the loop
//! pushes into a lock-free ring at most every `period`, the thread publishes
//! the newest. A subscriber attaching to a status channel then costs that
//! thread the connection set-up, never the loop.

/// How often the loops' status snapshots go out [ns] of wall time: the
/// 200 Hz of the status channels in the channel table.
pub const PERIOD_NS: u64 = 5_000_000;

/// The loop's end: allocation- and lock-free.
pub struct Outbox<T> {
    tx: rtrb::Producer<T>,
    period_ns: u64,
    last_ns: Option<u64>,
}

/// A ring of `capacity` snapshots, one every `period_ns` of wall time.
pub fn outbox<T>(capacity: usize, period_ns: u64) -> (Outbox<T>, rtrb::Consumer<T>) {
    let (tx, rx) = rtrb::RingBuffer::new(capacity);
    (
        Outbox {
            tx,
            period_ns,
            last_ns: None,
        },
        rx,
    )
}

impl<T> Outbox<T> {
    /// A snapshot is due at `now_ns`.
    #[inline]
    pub fn due(&self, now_ns: u64) -> bool {
        self.last_ns
            .is_none_or(|last| now_ns.saturating_sub(last) >= self.period_ns)
    }

    /// The next snapshot goes out whenever it is pushed (an acknowledgement
    /// should not wait for the period).
    #[inline]
    pub fn hurry(&mut self) {
        self.last_ns = None;
    }

    /// Hands `s` to the publishing thread; a full ring (the thread stalled)
    /// drops it: the next one supersedes it anyway.
    #[inline]
    pub fn push(&mut self, now_ns: u64, s: T) {
        self.last_ns = Some(now_ns);
        let _ = self.tx.push(s);
    }
}

/// The newest snapshot waiting, if any (older ones are superseded).
pub fn newest<T>(rx: &mut rtrb::Consumer<T>) -> Option<T> {
    let mut last = None;
    while let Ok(s) = rx.pop() {
        last = Some(s);
    }
    last
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_snapshot_a_period_and_the_newest_wins() {
        let (mut out, mut rx) = outbox::<u32>(4, 1000);
        assert!(out.due(0));
        out.push(0, 1);
        assert!(!out.due(999));
        assert!(out.due(1000));
        out.push(1000, 2);
        out.hurry();
        assert!(out.due(1001));
        assert_eq!(newest(&mut rx), Some(2));
        assert_eq!(newest(&mut rx), None);
    }
}
