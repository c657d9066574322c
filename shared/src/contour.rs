//! Contour error: the shortest distance from the platform to the reference
//! *curve* (the paper's figure of merit), not to the time-indexed reference point.
//!
//! The curve is the polyline of the constant-speed reference samples (4 um apart
//! at 8 cm/s, so the chord error is far below a nanometre). The nearest segment
//! is tracked incrementally from the previous one, which keeps the cost O(1) per
//! tick on the 20 kHz path; a short look-ahead hops over the small local minima
//! that encoder quantisation produces.

/// Distance from `p` to the segment `a`-`b` [m].
#[inline]
pub fn point_segment_distance(p: &[f64; 3], a: &[f64; 3], b: &[f64; 3]) -> f64 {
    squared_distance(p, a, b).sqrt()
}

/// `point_segment_distance` squared [m^2].
#[inline]
fn squared_distance(p: &[f64; 3], a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
    let along = ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2];
    // The projection's parameter, clamped to the segment: the same value as
    // `(along / len2).clamp(0.0, 1.0)`, dividing only when it falls inside,
    // which it does for one or two of the segments a search looks at.
    let t = if len2 > 0.0 && (along > 0.0 || along.is_nan()) {
        if along >= len2 {
            1.0
        } else {
            along / len2
        }
    } else {
        0.0
    };
    let d = [ap[0] - t * ab[0], ap[1] - t * ab[1], ap[2] - t * ab[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Segments examined beyond the current best before the search stops.
const LOOK_AHEAD: usize = 16;

/// Tracks the nearest segment of a polyline given by index.
#[derive(Debug, Clone, Copy, Default)]
pub struct ContourTracker {
    seg: usize,
}

impl ContourTracker {
    /// Restarts the search at segment `seg`.
    pub fn reset(&mut self, seg: usize) {
        self.seg = seg;
    }

    /// Nearest segment found by the last call.
    pub fn segment(&self) -> usize {
        self.seg
    }

    /// Distance from `p` to the polyline made of points `lo..hi` (absolute
    /// indices, `point(i)` returns point i). `None` with fewer than two points.
    #[inline]
    pub fn distance(
        &mut self,
        p: &[f64; 3],
        lo: usize,
        hi: usize,
        point: impl Fn(usize) -> [f64; 3],
    ) -> Option<f64> {
        if hi < lo + 2 {
            return None;
        }
        let last_seg = hi - 2;
        let squared = |s: usize| squared_distance(p, &point(s), &point(s + 1));
        let mut best = self.seg.clamp(lo, last_seg);
        let mut best_d2 = squared(best);
        let mut best_d = best_d2.sqrt();
        for dir in [1isize, -1] {
            let mut s = best;
            let mut since_better = 0;
            while since_better < LOOK_AHEAD {
                let next = s as isize + dir;
                if next < lo as isize || next > last_seg as isize {
                    break;
                }
                s = next as usize;
                let ds2 = squared(s);
                // The root only where the square may be nearer: sqrt is
                // monotonic, so this picks what comparing distances picks,
                // without a root per segment (66 a tick).
                if ds2 < best_d2 && ds2.sqrt() < best_d {
                    best_d2 = ds2;
                    best_d = ds2.sqrt();
                    best = s;
                    since_better = 0;
                } else {
                    since_better += 1;
                }
            }
        }
        self.seg = best;
        Some(best_d)
    }
}

/// Distance from `p` to a whole polyline, brute force (for tests and reports).
pub fn distance_to_polyline(p: &[f64; 3], pts: &[[f64; 3]]) -> Option<f64> {
    if pts.len() < 2 {
        return None;
    }
    pts.windows(2)
        .map(|w| point_segment_distance(p, &w[0], &w[1]))
        .reduce(f64::min)
}

/// Contour statistics of one run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContourStats {
    pub samples: usize,
    pub mean_m: f64,
    pub max_m: f64,
    /// From the start of the contour section to convergence [s].
    pub convergence_s: f64,
    /// The steady-state band the error converged into [m].
    pub band_m: f64,
}

/// Smallest convergence band [m]: below this the encoder's 0.01 degree steps dominate.
pub const MIN_BAND_M: f64 = 2e-6;

/// How long the error must stay inside the band to count as converged [s].
pub const HOLD_S: f64 = 0.05;

/// Statistics after convergence, with convergence defined as follows.
///
/// The steady-state band is 1.5 times the 99th percentile of the error over the
/// second half of the contour section (at least `MIN_BAND_M`). The run has
/// converged at the first sample from which the error stays inside that band
/// for `HOLD_S` (50 ms); mean and maximum are taken from there to the end, so a
/// later excursion counts in the maximum instead of postponing convergence.
/// `t_s` is the time of each sample [s], `e_m` its contour error [m], both over
/// the contour section.
pub fn contour_stats(t_s: &[f64], e_m: &[f64]) -> Option<ContourStats> {
    let n = e_m.len().min(t_s.len());
    if n < 4 {
        return None;
    }
    let mut tail: Vec<f64> = e_m[n / 2..n].to_vec();
    let rank = ((tail.len() - 1) as f64 * 0.99).round() as usize;
    let (_, &mut p99, _) = tail.select_nth_unstable_by(rank, f64::total_cmp);
    let band = (1.5 * p99).max(MIN_BAND_M);
    let start = converged_at(&t_s[..n], &e_m[..n], band).unwrap_or(n - 1);
    let settled = &e_m[start..n];
    let mean = settled.iter().sum::<f64>() / settled.len() as f64;
    let max = settled.iter().copied().fold(0.0, f64::max);
    Some(ContourStats {
        samples: settled.len(),
        mean_m: mean,
        max_m: max,
        convergence_s: t_s[start.min(n - 1)] - t_s[0],
        band_m: band,
    })
}

/// The steady-state window starts this long after the first constant-feed
/// sample [s], for every controller alike, and ends with the constant feed.
pub const STEADY_AFTER_S: f64 = 0.3;

/// Absolute convergence bands, the same for every controller [m].
pub const BAND_50UM_M: f64 = 50e-6;
pub const BAND_10UM_M: f64 = 10e-6;

/// First sample from which the error stays within `band_m` for `HOLD_S`
/// (or to the end of the section): the convergence rule of `contour_stats`
/// against a band fixed in advance. `None` when the error never gets there.
pub fn converged_at(t_s: &[f64], e_m: &[f64], band_m: f64) -> Option<usize> {
    let n = e_m.len().min(t_s.len());
    let mut inside_since = None;
    for i in 0..n {
        if e_m[i] > band_m {
            inside_since = None;
            continue;
        }
        let first = *inside_since.get_or_insert(i);
        if t_s[i] - t_s[first] >= HOLD_S {
            return Some(first);
        }
    }
    inside_since
}

/// Mean and maximum [m] of `e_m`, NaN when empty.
pub fn mean_max(e_m: &[f64]) -> (f64, f64) {
    if e_m.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = e_m.iter().sum::<f64>() / e_m.len() as f64;
    (mean, e_m.iter().copied().fold(0.0, f64::max))
}

/// The contour section of one job, sample by sample: time [s] (any origin), measured (encoder) and true contour error [m], and
/// whether the sample is at constant feed.
#[derive(Debug, Clone, Default)]
pub struct Section {
    pub t_s: Vec<f64>,
    pub e_m: Vec<f64>,
    pub true_e_m: Vec<f64>,
    pub feed: Vec<bool>,
}

/// A job's contour figures under every definition the cell reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Figures {
    /// Per-controller band (`contour_stats`): mean and max after convergence.
    pub stats: ContourStats,
    /// The true error over the same samples as `stats`.
    pub true_mean_m: f64,
    pub true_max_m: f64,
    /// The steady-state window: `STEADY_AFTER_S` after the constant feed
    /// starts to its end, from the section's start [s]; NaN when the feed is
    /// shorter.
    pub steady_from_s: f64,
    pub steady_to_s: f64,
    pub steady_mean_m: f64,
    pub steady_max_m: f64,
    pub true_steady_mean_m: f64,
    pub true_steady_max_m: f64,
    /// Convergence against the absolute bands, from the section's start [s].
    pub convergence_s_at_50um: Option<f64>,
    pub convergence_s_at_10um: Option<f64>,
}

impl Section {
    /// Room for `n` samples, so a job's recording never reallocates.
    pub fn with_capacity(n: usize) -> Section {
        Section {
            t_s: Vec::with_capacity(n),
            e_m: Vec::with_capacity(n),
            true_e_m: Vec::with_capacity(n),
            feed: Vec::with_capacity(n),
        }
    }

    pub fn push(&mut self, t_s: f64, e_m: f64, true_e_m: f64, feed: bool) {
        self.t_s.push(t_s);
        self.e_m.push(e_m);
        self.true_e_m.push(true_e_m);
        self.feed.push(feed);
    }

    pub fn figures(&self) -> Option<Figures> {
        let stats = contour_stats(&self.t_s, &self.e_m)?;
        let n = self.e_m.len();
        let from = n - stats.samples;
        let (true_mean_m, true_max_m) = mean_max(&self.true_e_m[from..n]);
        let feed_start = self.feed.iter().position(|f| *f);
        let feed_end = self.feed.iter().rposition(|f| *f);
        let window = match (feed_start, feed_end) {
            (Some(a), Some(b)) => {
                let t_from = self.t_s[a] + STEADY_AFTER_S;
                let first = (a..=b).find(|&i| self.t_s[i] >= t_from);
                first.map(|f| (f, b + 1))
            }
            _ => None,
        };
        let (steady_from_s, steady_to_s) = window.map_or((f64::NAN, f64::NAN), |(a, b)| {
            (self.t_s[a] - self.t_s[0], self.t_s[b - 1] - self.t_s[0])
        });
        let (steady_mean_m, steady_max_m) =
            window.map_or((f64::NAN, f64::NAN), |(a, b)| mean_max(&self.e_m[a..b]));
        let (true_steady_mean_m, true_steady_max_m) = window
            .map_or((f64::NAN, f64::NAN), |(a, b)| {
                mean_max(&self.true_e_m[a..b])
            });
        let at = |band| converged_at(&self.t_s, &self.e_m, band).map(|i| self.t_s[i] - self.t_s[0]);
        Some(Figures {
            stats,
            true_mean_m,
            true_max_m,
            steady_from_s,
            steady_to_s,
            steady_mean_m,
            steady_max_m,
            true_steady_mean_m,
            true_steady_max_m,
            convergence_s_at_50um: at(BAND_50UM_M),
            convergence_s_at_10um: at(BAND_10UM_M),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(n: usize, r: f64) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                [r * a.cos(), r * a.sin(), 0.0]
            })
            .collect()
    }

    #[test]
    fn distance_is_to_the_curve_not_the_point() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        assert!((point_segment_distance(&[0.5, 0.2, 0.0], &pts[0], &pts[1]) - 0.2).abs() < 1e-15);
        assert!((point_segment_distance(&[2.0, 0.0, 0.0], &pts[0], &pts[1]) - 1.0).abs() < 1e-15);
    }

    #[test]
    fn tracker_matches_brute_force_along_a_circle() {
        let pts = circle(20_000, 0.01);
        let mut tr = ContourTracker::default();
        for k in 0..19_000usize {
            let a = k as f64 / 20_000.0 * std::f64::consts::TAU - 1e-4;
            let r = 0.01 + 5e-5 * (k as f64 * 0.01).sin();
            let p = [r * a.cos(), r * a.sin(), 1e-5];
            let fast = tr.distance(&p, 0, pts.len(), |i| pts[i]).unwrap();
            let lo = k.saturating_sub(200);
            let slow = distance_to_polyline(&p, &pts[lo..(k + 200).min(pts.len())]).unwrap();
            assert!((fast - slow).abs() < 1e-12, "k={k} fast={fast} slow={slow}");
        }
    }

    /// The search on distances, one root per segment.
    fn search_on_distances(seg: &mut usize, p: &[f64; 3], pts: &[[f64; 3]]) -> f64 {
        let d = |s: usize| point_segment_distance(p, &pts[s], &pts[s + 1]);
        let (mut best, mut best_d) = (*seg, d(*seg));
        for dir in [1isize, -1] {
            let (mut s, mut since_better) = (best, 0);
            while since_better < LOOK_AHEAD {
                let next = s as isize + dir;
                if next < 0 || next > pts.len() as isize - 2 {
                    break;
                }
                s = next as usize;
                if d(s) < best_d {
                    (best, best_d, since_better) = (s, d(s), 0);
                } else {
                    since_better += 1;
                }
            }
        }
        *seg = best;
        best_d
    }

    #[test]
    fn tracker_takes_the_segments_a_search_on_distances_takes() {
        // Points on a 1 um grid: many segments at exactly equal distances.
        let q = |x: f64| (x * 1e6).round() * 1e-6;
        let pts: Vec<[f64; 3]> = circle(4_000, 0.01).iter().map(|p| p.map(q)).collect();
        let (mut tr, mut seg) = (ContourTracker::default(), 0);
        for k in 0..3_900usize {
            let a = k as f64 / 4_000.0 * std::f64::consts::TAU;
            let r = 0.01 + 3e-6 * (k as f64 * 0.37).sin();
            let p = [q(r * a.cos()), q(r * a.sin()), 0.0];
            let fast = tr.distance(&p, 0, pts.len(), |i| pts[i]).unwrap();
            let plain = search_on_distances(&mut seg, &p, &pts);
            assert_eq!(
                (fast.to_bits(), tr.segment()),
                (plain.to_bits(), seg),
                "k={k}"
            );
        }
    }

    #[test]
    fn convergence_from_an_offset() {
        let t: Vec<f64> = (0..10_000).map(|i| i as f64 * 1e-4).collect();
        let e: Vec<f64> = t.iter().map(|t| 1e-3 * (-t / 0.05).exp() + 10e-6).collect();
        let s = contour_stats(&t, &e).unwrap();
        // The band is about 1.5 * 10 um; the decaying part falls inside it at:
        let expected = 0.05 * (1e-3 / (s.band_m - 10e-6)).ln();
        assert!((s.band_m - 15e-6).abs() < 0.1e-6, "{s:?}");
        assert!((s.convergence_s - expected).abs() < 2e-4, "{s:?}");
        assert!(s.max_m <= s.band_m && s.mean_m > 10e-6);
    }

    #[test]
    fn a_late_excursion_counts_in_the_max_not_the_convergence() {
        let t: Vec<f64> = (0..10_000).map(|i| i as f64 * 1e-4).collect();
        let mut e: Vec<f64> = t.iter().map(|t| 1e-3 * (-t / 0.05).exp() + 10e-6).collect();
        e[6000] = 100e-6;
        let s = contour_stats(&t, &e).unwrap();
        assert!(s.convergence_s < 0.3, "{s:?}");
        assert_eq!(s.max_m, 100e-6);
    }

    #[test]
    fn too_short_is_none() {
        assert!(contour_stats(&[0.0], &[1.0]).is_none());
        assert!(distance_to_polyline(&[0.0; 3], &[[0.0; 3]]).is_none());
    }

    #[test]
    fn the_steady_window_and_the_absolute_bands_are_the_same_for_every_run() {
        // 20 kHz: 0.1 s of ramp-in, then constant feed for 1 s. The error
        // decays from 200 um with a 50 ms time constant to a floor of 5 um;
        // the true error is 1 um above the measured one.
        let dt = 5e-5;
        let mut sec = Section::default();
        for i in 0..22_000 {
            let t = i as f64 * dt;
            let e = 5e-6 + 195e-6 * (-t / 0.05).exp();
            sec.push(t + 7.0, e, e + 1e-6, t >= 0.1);
        }
        let f = sec.figures().unwrap();
        // From 0.3 s after the feed starts to its end.
        assert!((f.steady_from_s - 0.4).abs() < 1.5 * dt, "{f:?}");
        assert!((f.steady_to_s - 21_999.0 * dt).abs() < 1e-9, "{f:?}");
        let at = |t: f64| 5e-6 + 195e-6 * (-t / 0.05).exp();
        assert!(
            (f.steady_max_m - at(f.steady_from_s)).abs() < 1e-12,
            "{f:?}"
        );
        assert!((f.true_steady_max_m - f.steady_max_m - 1e-6).abs() < 1e-12);
        assert!((f.true_steady_mean_m - f.steady_mean_m - 1e-6).abs() < 1e-12);
        assert!((f.true_mean_m - f.stats.mean_m - 1e-6).abs() < 1e-12);
        // 50 um is crossed at t = 0.05 ln(195/45), 10 um at 0.05 ln(195/5).
        let t50 = 0.05 * (195.0f64 / 45.0).ln();
        let t10 = 0.05 * (195.0f64 / 5.0).ln();
        assert!(
            (f.convergence_s_at_50um.unwrap() - t50).abs() < 1.5 * dt,
            "{f:?}"
        );
        assert!(
            (f.convergence_s_at_10um.unwrap() - t10).abs() < 1.5 * dt,
            "{f:?}"
        );
        // A floor above a band never converges into it.
        let mut high = Section::default();
        for i in 0..4_000 {
            high.push(i as f64 * dt, 60e-6, 60e-6, true);
        }
        let h = high.figures().unwrap();
        assert_eq!(h.convergence_s_at_50um, None);
        // A feed shorter than the steady-state delay has no window.
        assert!(h.steady_mean_m.is_nan() && h.steady_from_s.is_nan());
    }
}
