//! A loop's timing: period, compute and lateness over windows and in all.

/// Running statistics of one timing figure, O(1) and allocation-free.
#[derive(Debug, Clone, Copy, Default)]
pub struct Running {
    pub n: u64,
    pub sum: f64,
    pub max: f64,
}

impl Running {
    #[inline]
    pub fn add(&mut self, x: f64) {
        self.n += 1;
        self.sum += x;
        if x > self.max {
            self.max = x;
        }
    }
    pub fn mean(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum / self.n as f64
        }
    }
}

/// Period, compute and lateness over a window, with overruns and underruns.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopWindow {
    pub period: Running,
    pub compute: Running,
    pub lateness: Running,
    pub overruns: u64,
    pub underruns: u64,
}

impl LoopWindow {
    #[inline]
    pub fn add(&mut self, period_ns: f64, compute_ns: f64, lateness_ns: f64) {
        if period_ns > 0.0 {
            self.period.add(period_ns);
        }
        self.compute.add(compute_ns);
        self.lateness.add(lateness_ns);
    }

    pub fn to_payload(&self) -> crate::channels::LoopStats {
        crate::channels::LoopStats {
            cycles: self.compute.n,
            period_mean_ns: self.period.mean(),
            period_max_ns: self.period.max,
            compute_mean_ns: self.compute.mean(),
            compute_max_ns: self.compute.max,
            lateness_mean_ns: self.lateness.mean(),
            lateness_max_ns: self.lateness.max,
            overruns: self.overruns,
            underruns: self.underruns,
        }
    }
}

/// Total and last-second windows of a loop, and when its last cycle started.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopTimer {
    pub total: LoopWindow,
    pub current: LoopWindow,
    pub last_s: LoopWindow,
    window_start_ns: u64,
    last_start_ns: Option<u64>,
}

impl LoopTimer {
    /// One cycle that ran from `start_ns` to `end_ns`, `lateness_ns` behind
    /// its due time; its period is the time since the previous cycle's
    /// start (none for the first). Returns that period [ns].
    #[inline]
    pub fn cycle(&mut self, start_ns: u64, end_ns: u64, lateness_ns: u64) -> u64 {
        let period = self
            .last_start_ns
            .map_or(0, |last| start_ns.saturating_sub(last));
        self.last_start_ns = Some(start_ns);
        self.add(
            end_ns,
            period as f64,
            end_ns.saturating_sub(start_ns) as f64,
            lateness_ns as f64,
        );
        period
    }

    /// Forgets the last start: the next cycle has no period (a loop that
    /// was not running in between, e.g. after a clock change).
    pub fn restart(&mut self) {
        self.last_start_ns = None;
    }

    #[inline]
    pub fn add(&mut self, now_ns: u64, period_ns: f64, compute_ns: f64, lateness_ns: f64) {
        self.total.add(period_ns, compute_ns, lateness_ns);
        self.current.add(period_ns, compute_ns, lateness_ns);
        if now_ns.saturating_sub(self.window_start_ns) >= 1_000_000_000 {
            self.last_s = self.current;
            self.current = LoopWindow::default();
            self.window_start_ns = now_ns;
        }
    }
    #[inline]
    pub fn overrun(&mut self) {
        self.total.overruns += 1;
        self.current.overruns += 1;
    }
    #[inline]
    pub fn underrun(&mut self) {
        self.total.underruns += 1;
        self.current.underruns += 1;
    }
    /// The last full second, or the running one before the first second ends.
    pub fn recent(&self) -> &LoopWindow {
        if self.last_s.compute.n > 0 {
            &self.last_s
        } else {
            &self.current
        }
    }
}
