//! From an ordered point set to a constant-speed reference (the paper's section IV).
//!
//! Three stages, each a pure function of its input:
//!
//! 1. **Resolution enhancement** ([`enhance`], IV-A). Per axis, a 3-point window
//!    slides along the points; the quadratic through the window, parameterised by
//!    the point index, gives the midpoint between the window's first two points.
//!    The last window also gives the midpoint between its last two. One pass
//!    turns N points into 2N-1 and keeps every original point bit for bit; after
//!    k passes there are `2^k (N-1) + 1`. The midpoint rule is
//!    `(3 P_i + 6 P_{i+1} - P_{i+2}) / 8` (and its mirror at the end), so data
//!    sampled from a quadratic in the index is reproduced exactly. [`passes_for`]
//!    picks k so the fine spacing falls below a quarter of the resampling
//!    distance: then the fine polyline's chord error (`kappa h^2 / 8`) is far
//!    below a nanometre, and the resampled points see a smooth curve.
//!
//! 2. **Constant speed** ([`resample_constant_speed`], IV-B). With `R = V_T T_s`,
//!    walk the fine curve from the last accepted sample to the first fine point
//!    farther than R, then solve `|P - P_last| = R` exactly on the segment
//!    between that point and its predecessor (a quadratic in the segment
//!    parameter, solved in a cancellation-free form). Every pair of consecutive
//!    samples is R apart to rounding; the curve's end point closes the list.
//!
//! 3. **Derivatives** ([`SampledPath`]). The reference velocity and acceleration
//!    are not taken as plain central differences of the samples: the enhanced
//!    curve is only C^1 (its midpoint rule is a one-sided interpolatory
//!    subdivision scheme), and its polyline turns a little at every fine point,
//!    so second differences over 4 um carry noise that would shake the
//!    Frenet-Serret frame the contour controller is built on (measured on the
//!    default spiral at 8 cm/s: plain central differences put |a| within -8 %
//!    to +16 % of the true V^2 kappa, jumping by 15 % from one sample to the
//!    next). Instead a local least-squares quadratic (a Savitzky-Golay fit, the
//!    paper's "time based spline approximation") over the constant-speed
//!    samples within [`FIT_HALF_WINDOW_M`] of each sample gives the unit
//!    tangent `T(s)` and the curvature vector `K(s)` (made orthogonal to `T`);
//!    on the same spiral |a| stays within -0.6 % to +0.7 % of V^2 kappa and
//!    changes by at most 0.06 % per sample. What remains is the enhanced
//!    curve's own ripple at the input point spacing, which the positions carry
//!    too. Because the samples are equally spaced in arc length, fitting in arc
//!    length is fitting in time.
//!    Then for any speed profile `s(t)` along the curve
//!    `v = s' T`, `a = s'' T + s'^2 K`: at constant feed `|v|` is exactly the
//!    feed and `a` is normal to `v`, and ramps use the same fields. The fit is
//!    computed on every `stride`-th sample (at most 8 fitted nodes each side)
//!    and interpolated linearly between (the fields vary on a millimetre scale,
//!    the samples are micrometres apart), which keeps a 200 000-sample job
//!    cheap. Where the curve's curvature itself jumps (a straight side meeting
//!    a corner arc) the fit spreads the jump over the window, 0.5 mm, instead
//!    of stepping the acceleration; on a straight stretch `K` is zero and the
//!    Frenet-Serret normal is undefined, which the contour controller handles.
//!
//! Generators for the shipped point sets and the default job ([`spiral`],
//! [`figure_eight`], [`trefoil`], [`rounded_square`]) produce ordinary point
//! sets that go through the same pipeline as a file would.

use nalgebra::Vector3;

/// Enhancement never grows a curve beyond this many points (96 MiB of points).
pub const MAX_FINE_POINTS: usize = 1 << 22;

/// Passes [`passes_for`] may choose at most.
pub const MAX_PASSES: u32 = 20;

/// Half-width of the local fit that gives tangent and curvature [m]. Wide
/// enough to average the fine polyline's vertex kinks over many samples, narrow
/// enough that the neglected quartic term biases the curvature by about
/// `0.07 (W / r)^2`: 5e-4 on a 3 mm radius, 4e-5 on the 10 mm spiral.
pub const FIT_HALF_WINDOW_M: f64 = 250e-6;

/// Nodes on each side of a fitted sample at most; beyond this the fit strides.
const FIT_MAX_HALF_NODES: usize = 8;

/// One enhancement pass in place: the first `n` points of `buf` become the
/// first 2n-1, originals kept exactly. Works from the end backwards, so each
/// original is read before its slot is overwritten (slot 2i >= i); the two
/// originals ahead of the window are carried in locals.
fn enhance_in_place(buf: &mut [Vector3<f64>], n: usize) {
    if n < 2 || buf.len() < 2 * n - 1 {
        return;
    }
    let (mut b, mut c) = (buf[n - 2], buf[n - 1]);
    buf[2 * n - 2] = c;
    if n == 2 {
        // No 3-point window exists: the quadratic degenerates to the chord.
        buf[1] = (b + c) * 0.5;
        buf[0] = b;
        return;
    }
    // Last window (n-3, n-2, n-1): its second midpoint, at n - 3/2.
    buf[2 * n - 3] = (c * 3.0 + b * 6.0 - buf[n - 3]) * 0.125;
    buf[2 * n - 4] = b;
    for i in (0..n - 2).rev() {
        // Quadratic through indices i, i+1, i+2, evaluated at i + 1/2.
        let a = buf[i];
        buf[2 * i + 1] = (a * 3.0 + b * 6.0 - c) * 0.125;
        buf[2 * i] = a;
        c = b;
        b = a;
    }
}

/// Point count after `passes` enhancement passes of `n` points, if it fits `usize`.
pub fn enhanced_len(n: usize, passes: u32) -> Option<usize> {
    if n < 2 {
        return Some(n);
    }
    1usize
        .checked_shl(passes)?
        .checked_mul(n - 1)?
        .checked_add(1)
}

/// The paper's resolution enhancement, `passes` times.
///
/// Passes that would grow the curve beyond [`MAX_FINE_POINTS`] are not applied
/// (so a bad argument cannot exhaust memory); [`passes_for`] never asks for them.
pub fn enhance(points: &[Vector3<f64>], passes: u32) -> Vec<Vector3<f64>> {
    let mut applied = 0;
    while applied < passes
        && enhanced_len(points.len(), applied + 1).is_some_and(|n| n <= MAX_FINE_POINTS)
    {
        applied += 1;
    }
    if applied == 0 || points.len() < 2 {
        return points.to_vec();
    }
    // One buffer of the final size, refined in place: no reallocation, and
    // half the memory of a ping-pong pair.
    let size = enhanced_len(points.len(), applied).unwrap_or(points.len());
    let mut buf = vec![Vector3::zeros(); size];
    buf[..points.len()].copy_from_slice(points);
    let mut n = points.len();
    for _ in 0..applied {
        enhance_in_place(&mut buf, n);
        n = 2 * n - 1;
    }
    buf
}

/// Passes that bring the largest spacing of `points` below `spacing_m / 4`,
/// at most [`MAX_PASSES`] and never beyond [`MAX_FINE_POINTS`] points.
/// Each pass roughly halves the spacing. Returns 0 for fewer than two points
/// or a spacing that is not positive and finite.
pub fn passes_for(points: &[Vector3<f64>], spacing_m: f64) -> u32 {
    if points.len() < 2 || !(spacing_m.is_finite() && spacing_m > 0.0) {
        return 0;
    }
    let widest = points
        .windows(2)
        .map(|w| (w[1] - w[0]).norm())
        .fold(0.0, f64::max);
    if !widest.is_finite() {
        return 0;
    }
    let target = spacing_m / 4.0;
    let mut k = 0;
    while widest / f64::from(1u32 << k) >= target
        && k < MAX_PASSES
        && enhanced_len(points.len(), k + 1).is_some_and(|n| n <= MAX_FINE_POINTS)
    {
        k += 1;
    }
    k
}

/// Largest root in [0, 1] of |w + u d|^2 = r^2 with |w| <= r < |w + d|:
/// where the segment from (relative) start `w` along `d` crosses the sphere.
fn sphere_crossing(w: &Vector3<f64>, d: &Vector3<f64>, r: f64) -> f64 {
    let a = d.norm_squared();
    let b = 2.0 * d.dot(w);
    let c = w.norm_squared() - r * r; // <= 0: the start is inside the sphere
    let disc = (b * b - 4.0 * a * c).max(0.0).sqrt();
    // Avoid subtracting nearly equal numbers: the two forms are algebraically equal.
    let u = if b >= 0.0 {
        -2.0 * c / (b + disc)
    } else {
        (-b + disc) / (2.0 * a)
    };
    if u.is_finite() {
        u.clamp(0.0, 1.0)
    } else {
        1.0
    }
}

/// The paper's constant-distance resampling: consecutive samples exactly
/// `step_m` apart (to rounding), on the fine polyline, starting at its first
/// point; the curve's end point is appended when it is not already the last
/// sample. A `step_m` that is not positive and finite yields the two end points.
///
/// The output has about `length / step_m` points; callers bound that ratio.
pub fn resample_constant_speed(fine: &[Vector3<f64>], step_m: f64) -> Vec<Vector3<f64>> {
    let Some(&first) = fine.first() else {
        return Vec::new();
    };
    let end = fine[fine.len() - 1];
    if !(step_m.is_finite() && step_m > 0.0) {
        return if end == first {
            vec![first]
        } else {
            vec![first, end]
        };
    }
    // Capacity from chords over every 64th fine point: close to the length, without a sqrt per point.
    let stride = 64;
    let length: f64 = (0..fine.len())
        .step_by(stride)
        .map(|i| (fine[(i + stride).min(fine.len() - 1)] - fine[i]).norm())
        .sum();
    let mut out = Vec::with_capacity((length / step_m).min(MAX_FINE_POINTS as f64) as usize + 2);
    out.push(first);
    let r2 = step_m * step_m;
    let mut last = first;
    // The current segment runs from `seg_start` (a fine point, or the last
    // sample when that lies inside the segment) to fine[j].
    let mut seg_start = first;
    let mut j = 1;
    while j < fine.len() {
        if (fine[j] - last).norm_squared() <= r2 {
            seg_start = fine[j];
            j += 1;
            continue;
        }
        let w = seg_start - last;
        let d = fine[j] - seg_start;
        let u = sphere_crossing(&w, &d, step_m);
        let p = seg_start + d * u;
        out.push(p);
        last = p;
        seg_start = p;
    }
    if end != last {
        out.push(end);
    }
    out
}

/// Constant-speed samples of a curve with its local geometry: unit tangent and
/// curvature vector at every arc length, from a local quadratic fit (see the
/// module comment for why not plain differences).
#[derive(Debug, Clone)]
pub struct SampledPath {
    samples: Vec<Vector3<f64>>,
    step_m: f64,
    length_m: f64,
    /// Samples between fitted nodes.
    stride: usize,
    /// Unit tangent at samples 0, stride, 2 stride, ..., and at the last sample.
    tangent: Vec<Vector3<f64>>,
    /// Curvature vector [1/m], orthogonal to the tangent, at the same nodes.
    curvature: Vec<Vector3<f64>>,
}

impl SampledPath {
    /// Resamples `fine` at `step_m` and fits the geometry. `None` when fewer
    /// than two distinct samples result or the step is not positive and finite.
    pub fn new(fine: &[Vector3<f64>], step_m: f64) -> Option<Self> {
        if !(step_m.is_finite() && step_m > 0.0) {
            return None;
        }
        Self::from_samples(resample_constant_speed(fine, step_m), step_m)
    }

    /// From samples that are already `step_m` apart (the last may be closer).
    pub fn from_samples(samples: Vec<Vector3<f64>>, step_m: f64) -> Option<Self> {
        let n = samples.len();
        if n < 2
            || !(step_m.is_finite() && step_m > 0.0)
            || samples.iter().any(|p| !p.iter().all(|c| c.is_finite()))
        {
            return None;
        }
        let tail = (samples[n - 1] - samples[n - 2]).norm();
        if tail <= 0.0 {
            return None;
        }
        let length_m = (n - 2) as f64 * step_m + tail;
        let half_nodes = ((FIT_HALF_WINDOW_M / step_m).ceil() as usize).max(2);
        let stride = half_nodes.div_ceil(FIT_MAX_HALF_NODES).max(1);
        let mut path = SampledPath {
            samples,
            step_m,
            length_m,
            stride,
            tangent: Vec::new(),
            curvature: Vec::new(),
        };
        path.fit(half_nodes.div_ceil(stride).max(2));
        Some(path)
    }

    /// Arc length of sample `i` [m].
    fn arc_of(&self, i: usize) -> f64 {
        if i + 1 >= self.samples.len() {
            self.length_m
        } else {
            i as f64 * self.step_m
        }
    }

    /// Fits tangent and curvature at every node with `m` window samples (at
    /// the stride's spacing) on each side.
    fn fit(&mut self, m: usize) {
        let n = self.samples.len();
        let nodes: Vec<usize> = (0..n)
            .step_by(self.stride)
            .chain((!(n - 1).is_multiple_of(self.stride)).then_some(n - 1))
            .collect();
        let h = self.stride as f64 * self.step_m;
        // Savitzky-Golay weights for a symmetric window k = -m..m at spacing h:
        // first derivative sum k p_k / (h S2), second 2 sum (k^2 - S2/S0) p_k / (h^2 (S4 - S2^2/S0)).
        let (mut s0, mut s2, mut s4) = (0.0, 0.0, 0.0);
        for k in -(m as i64)..=(m as i64) {
            let k = k as f64;
            s0 += 1.0;
            s2 += k * k;
            s4 += k * k * k * k;
        }
        let d1_den = h * s2;
        let d2_den = h * h * (s4 - s2 * s2 / s0);
        self.tangent.reserve(nodes.len());
        self.curvature.reserve(nodes.len());
        for &i in &nodes {
            let centre = self.samples[i];
            let symmetric = i >= m * self.stride && i + m * self.stride < n - 1;
            let (d1, d2) = if symmetric {
                let mut d1 = Vector3::zeros();
                let mut d2 = Vector3::zeros();
                for k in 1..=m {
                    let ahead = self.samples[i + k * self.stride] - centre;
                    let behind = self.samples[i - k * self.stride] - centre;
                    let kf = k as f64;
                    d1 += (ahead - behind) * kf;
                    d2 += (ahead + behind) * (kf * kf - s2 / s0);
                }
                // The centre term of d2 is (0 - S2/S0) * 0: relative coordinates make it vanish.
                (d1 / d1_den, d2 * (2.0 / d2_den))
            } else {
                self.fit_general(i, m)
            };
            let t = if d1.norm() > 0.0 {
                d1.normalize()
            } else {
                self.chord_direction(i)
            };
            self.tangent.push(t);
            self.curvature.push(d2 - t * d2.dot(&t));
        }
    }

    /// Least-squares quadratic in arc length through 2m+1 samples near `i`,
    /// shifted to stay inside the curve (its ends): first and second derivative at `i`.
    fn fit_general(&self, i: usize, m: usize) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.samples.len();
        let span = 2 * m * self.stride;
        let lo = if span >= n - 1 {
            0
        } else {
            i.saturating_sub(m * self.stride).min(n - 1 - span)
        };
        let s_i = self.arc_of(i);
        let centre = self.samples[i];
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = nalgebra::Matrix3::<f64>::zeros(); // columns: x, y, z right-hand sides
        let mut idx: Vec<usize> = (lo..=(lo + span).min(n - 1)).step_by(self.stride).collect();
        if *idx.last().unwrap_or(&0) != (lo + span).min(n - 1) {
            idx.push((lo + span).min(n - 1));
        }
        for &k in &idx {
            let ds = self.arc_of(k) - s_i;
            let basis = nalgebra::Vector3::new(1.0, ds, ds * ds);
            ata += basis * basis.transpose();
            atb += basis * (self.samples[k] - centre).transpose();
        }
        match ata.try_inverse() {
            Some(inv) => {
                let c = inv * atb; // rows: c0, c1, c2 per axis
                (c.row(1).transpose(), c.row(2).transpose() * 2.0)
            }
            None => (self.chord_direction(i), Vector3::zeros()),
        }
    }

    /// Direction of the chord through sample `i` (fallback for degenerate fits).
    fn chord_direction(&self, i: usize) -> Vector3<f64> {
        let n = self.samples.len();
        let d = self.samples[(i + 1).min(n - 1)] - self.samples[i.saturating_sub(1)];
        d.try_normalize(0.0).unwrap_or_else(Vector3::x)
    }

    /// The constant-speed samples, `step_m` apart, ending at the curve's end.
    pub fn samples(&self) -> &[Vector3<f64>] {
        &self.samples
    }

    /// Distance between consecutive samples R [m].
    pub fn step_m(&self) -> f64 {
        self.step_m
    }

    /// Arc length of the sampled curve [m].
    pub fn length_m(&self) -> f64 {
        self.length_m
    }

    /// Node index and interpolation weight for sample-space position `x` (in samples).
    fn node_at(&self, x: f64) -> (usize, f64) {
        let nodes = self.tangent.len();
        let pos = x.clamp(0.0, (self.samples.len() - 1) as f64);
        let k = ((pos / self.stride as f64).floor() as usize).min(nodes - 2);
        let lo = (k * self.stride) as f64;
        let hi = ((k + 1) * self.stride).min(self.samples.len() - 1) as f64;
        let w = if hi > lo {
            ((pos - lo) / (hi - lo)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (k, w)
    }

    /// Sample-space position (fractional sample index) of arc length `s`.
    fn sample_pos(&self, s: f64) -> f64 {
        let n = self.samples.len();
        let full = (n - 2) as f64 * self.step_m;
        if s <= full {
            (s / self.step_m).max(0.0)
        } else {
            let tail = self.length_m - full;
            (n - 2) as f64 + ((s - full) / tail).min(1.0)
        }
    }

    /// Point at arc length `s` [m], linear between samples (their chord error is
    /// `kappa R^2 / 8`, a fraction of a nanometre); clamped to the curve.
    pub fn position_at(&self, s: f64) -> Vector3<f64> {
        let x = self.sample_pos(s);
        let i = (x.floor() as usize).min(self.samples.len() - 2);
        let u = (x - i as f64).clamp(0.0, 1.0);
        self.samples[i] + (self.samples[i + 1] - self.samples[i]) * u
    }

    /// Unit tangent and curvature vector [1/m] at arc length `s`.
    pub fn frame_at(&self, s: f64) -> (Vector3<f64>, Vector3<f64>) {
        self.frame_at_sample(self.sample_pos(s))
    }

    /// Unit tangent and curvature vector at sample `i`.
    pub fn frame(&self, i: usize) -> (Vector3<f64>, Vector3<f64>) {
        self.frame_at_sample(i as f64)
    }

    fn frame_at_sample(&self, x: f64) -> (Vector3<f64>, Vector3<f64>) {
        if self.tangent.len() == 1 {
            return (self.tangent[0], self.curvature[0]);
        }
        let (k, w) = self.node_at(x);
        let t = self.tangent[k] * (1.0 - w) + self.tangent[k + 1] * w;
        let t = t.try_normalize(0.0).unwrap_or(self.tangent[k]);
        let c = self.curvature[k] * (1.0 - w) + self.curvature[k + 1] * w;
        (t, c - t * c.dot(&t))
    }

    /// Velocity and acceleration for speed `speed_m_s` and tangential
    /// acceleration `accel_m_s2` along the curve at arc length `s`:
    /// `v = s' T`, `a = s'' T + s'^2 K`.
    pub fn derivatives_at(
        &self,
        s: f64,
        speed_m_s: f64,
        accel_m_s2: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (t, k) = self.frame_at(s);
        (t * speed_m_s, t * accel_m_s2 + k * (speed_m_s * speed_m_s))
    }

    /// Velocity and acceleration at sample `i` travelled at constant `speed_m_s`.
    pub fn derivatives(&self, i: usize, speed_m_s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (t, k) = self.frame(i);
        (t * speed_m_s, k * (speed_m_s * speed_m_s))
    }
}

fn shift(center: &Vector3<f64>, x: f64, y: f64, z: f64) -> Vector3<f64> {
    center + Vector3::new(x, y, z)
}

/// A helix-like spiral: `turns` turns of `radius` about the vertical through
/// `center`, rising `height` from `center.z - height/2` to `center.z + height/2`,
/// starting at `center + (radius, 0, -height/2)`; `n_points` points (at least 2).
pub fn spiral(
    center: Vector3<f64>,
    radius: f64,
    height: f64,
    turns: f64,
    n_points: usize,
) -> Vec<Vector3<f64>> {
    let n = n_points.max(2);
    (0..n)
        .map(|i| {
            let u = i as f64 / (n - 1) as f64;
            let phi = std::f64::consts::TAU * turns * u;
            shift(
                &center,
                radius * phi.cos(),
                radius * phi.sin(),
                height * (u - 0.5),
            )
        })
        .collect()
}

/// The default job's spiral, from the supervisor section of the config
/// (64 points per turn: the enhancement does the rest).
pub fn default_spiral(s: &cell_shared::config::SupervisorSection) -> Vec<Vector3<f64>> {
    let n = (s.spiral_turns * 64.0).ceil().clamp(8.0, 1e6) as usize + 1;
    spiral(
        Vector3::from(s.spiral_center_m),
        s.spiral_radius_m,
        s.spiral_height_m,
        s.spiral_turns,
        n,
    )
}

/// A closed figure-eight, the lemniscate of Gerono `(w sin t, w sin t cos t)`
/// of half-width `w = half_width` in x (and `w / 2` in y), with a z swing
/// `dz cos t` so the two passes through the centre are `2 dz` apart: a space
/// curve without self-intersection. Its tightest turns have radius `w / 4`.
pub fn figure_eight(
    center: Vector3<f64>,
    half_width: f64,
    dz: f64,
    n_points: usize,
) -> Vec<Vector3<f64>> {
    let n = n_points.max(3);
    (0..n)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / (n - 1) as f64;
            shift(
                &center,
                half_width * t.sin(),
                half_width * t.sin() * t.cos(),
                dz * t.cos(),
            )
        })
        .collect()
}

/// A closed trefoil knot, `(sin t + 2 sin 2t, cos t - 2 cos 2t, -sin 3t) * scale`.
pub fn trefoil(center: Vector3<f64>, scale: f64, n_points: usize) -> Vec<Vector3<f64>> {
    let n = n_points.max(3);
    (0..n)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / (n - 1) as f64;
            shift(
                &center,
                scale * (t.sin() + 2.0 * (2.0 * t).sin()),
                scale * (t.cos() - 2.0 * (2.0 * t).cos()),
                -scale * (3.0 * t).sin(),
            )
        })
        .collect()
}

/// A closed square of side `side` with corners rounded to `corner_radius`, in
/// the horizontal plane through `center`, starting in the middle of the +x
/// side; points spaced about `spacing` apart along the outline.
pub fn rounded_square(
    center: Vector3<f64>,
    side: f64,
    corner_radius: f64,
    spacing: f64,
) -> Vec<Vector3<f64>> {
    let h = side / 2.0;
    let rc = corner_radius.clamp(0.0, h);
    let straight = 2.0 * (h - rc);
    let arc = std::f64::consts::FRAC_PI_2 * rc;
    let perimeter = 4.0 * (straight + arc);
    if !(perimeter.is_finite() && perimeter > 0.0 && spacing.is_finite() && spacing > 0.0) {
        return vec![center];
    }
    let n = ((perimeter / spacing).ceil() as usize).clamp(4, 1_000_000);
    let at = |s: f64| -> Vector3<f64> {
        // Walk counter-clockwise from (h, 0): half a side, then per side: arc, side.
        let mut s = s;
        let half = straight / 2.0;
        if s <= half {
            return shift(&center, h, s, 0.0);
        }
        s -= half;
        for q in 0..4 {
            let a0 = std::f64::consts::FRAC_PI_2 * q as f64;
            let (cx, cy) = [
                (h - rc, h - rc),
                (-(h - rc), h - rc),
                (-(h - rc), -(h - rc)),
                (h - rc, -(h - rc)),
            ][q];
            if s <= arc {
                let phi = a0 + if rc > 0.0 { s / rc } else { 0.0 };
                return shift(&center, cx + rc * phi.cos(), cy + rc * phi.sin(), 0.0);
            }
            s -= arc;
            let len = if q == 3 { half } else { straight };
            if s <= len || q == 3 {
                let phi = a0 + std::f64::consts::FRAC_PI_2;
                let (ex, ey) = (cx + rc * phi.cos(), cy + rc * phi.sin());
                let (dx, dy) = (-phi.sin(), phi.cos());
                return shift(&center, ex + dx * s, ey + dy * s, 0.0);
            }
            s -= len;
        }
        shift(&center, h, 0.0, 0.0)
    };
    (0..=n)
        .map(|i| at(perimeter * i as f64 / n as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad(i: f64) -> Vector3<f64> {
        // A quadratic in the index with distinct coefficients per axis.
        Vector3::new(
            0.001 + 0.002 * i - 0.0003 * i * i,
            -0.004 + 0.0001 * i + 0.0005 * i * i,
            -0.05 - 0.001 * i,
        )
    }

    fn helix() -> Vec<Vector3<f64>> {
        spiral(Vector3::new(0.0, 0.0, -0.055), 0.01, 0.02, 3.0, 193)
    }

    #[test]
    fn count_formula_holds() {
        for n in [2usize, 3, 4, 7, 50] {
            let pts: Vec<_> = (0..n).map(|i| quad(i as f64)).collect();
            for k in 0..6u32 {
                let out = enhance(&pts, k);
                assert_eq!(out.len(), (1usize << k) * (n - 1) + 1, "n={n} k={k}");
                assert_eq!(enhanced_len(n, k), Some(out.len()));
            }
        }
        assert_eq!(enhance(&[], 3).len(), 0);
        assert_eq!(enhance(&[quad(0.0)], 3).len(), 1);
    }

    #[test]
    fn original_points_are_kept_exactly() {
        let pts = helix();
        for k in 1..5u32 {
            let out = enhance(&pts, k);
            let step = 1usize << k;
            for (i, p) in pts.iter().enumerate() {
                assert_eq!(out[i * step], *p, "k={k} i={i}");
            }
        }
    }

    #[test]
    fn quadratic_data_is_reproduced_exactly() {
        let pts: Vec<_> = (0..9).map(|i| quad(i as f64)).collect();
        for k in 1..6u32 {
            let out = enhance(&pts, k);
            let scale = f64::from(1u32 << k);
            for (j, p) in out.iter().enumerate() {
                let want = quad(j as f64 / scale);
                assert!((p - want).norm() <= 1e-15, "k={k} j={j}: {p:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn enhancement_refuses_to_exhaust_memory() {
        let pts: Vec<_> = (0..1000).map(|i| quad(i as f64)).collect();
        assert!(enhance(&pts, 60).len() <= MAX_FINE_POINTS);
        let k = passes_for(&pts, 1e-30);
        assert!(enhanced_len(pts.len(), k).unwrap() <= MAX_FINE_POINTS);
    }

    #[test]
    fn passes_bring_spacing_below_a_quarter_step() {
        let pts = helix();
        let r = 4e-6;
        let k = passes_for(&pts, r);
        let fine = enhance(&pts, k);
        let widest = fine
            .windows(2)
            .map(|w| (w[1] - w[0]).norm())
            .fold(0.0, f64::max);
        assert!(widest < r / 4.0, "k={k} widest={widest}");
        assert!(k > 0 && passes_for(&pts, f64::NAN) == 0 && passes_for(&pts[..1], r) == 0);
    }

    #[test]
    fn resampled_samples_are_r_apart() {
        let pts = helix();
        for r in [4e-6, 1e-5, 3.3e-4] {
            let fine = enhance(&pts, passes_for(&pts, r));
            let out = resample_constant_speed(&fine, r);
            assert!(out.len() > 100);
            assert_eq!(out[0], pts[0]);
            assert_eq!(*out.last().unwrap(), *pts.last().unwrap());
            for (i, w) in out[..out.len() - 1].windows(2).enumerate() {
                let d = (w[1] - w[0]).norm();
                assert!(((d - r) / r).abs() < 1e-9, "r={r} pair {i}: {d}");
            }
            let tail = (out[out.len() - 1] - out[out.len() - 2]).norm();
            assert!(tail > 0.0 && tail <= r * (1.0 + 1e-9));
        }
    }

    #[test]
    fn resampling_handles_long_segments_and_duplicates() {
        // A coarse polyline with segments much longer than R and a repeated point.
        let pts = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1e-3, 0.0, 0.0),
            Vector3::new(1e-3, 0.0, 0.0),
            Vector3::new(1e-3, 1e-3, 0.0),
        ];
        let r = 7e-5;
        let out = resample_constant_speed(&pts, r);
        for w in out[..out.len() - 1].windows(2) {
            assert!((((w[1] - w[0]).norm() - r) / r).abs() < 1e-9);
        }
        assert_eq!(resample_constant_speed(&pts, 0.0).len(), 2);
        assert_eq!(resample_constant_speed(&pts, f64::NAN).len(), 2);
        assert!(resample_constant_speed(&[], 1.0).is_empty());
    }

    #[test]
    fn constant_speed_derivatives_have_the_feed_and_the_curvature() {
        let (feed, period) = (0.08, 5e-5);
        let r = feed * period;
        let pts = helix();
        let path = SampledPath::new(&enhance(&pts, passes_for(&pts, r)), r).unwrap();
        // Ideal helix: radius 10 mm, pitch h / turns: curvature rho / (rho^2 + c^2).
        let c = 0.02 / (3.0 * std::f64::consts::TAU);
        let kappa = 0.01 / (0.01f64.powi(2) + c * c);
        let n = path.samples().len();
        let mut worst = 0.0f64;
        for i in (n / 20..n - n / 20).step_by(97) {
            let (v, a) = path.derivatives(i, feed);
            assert!(((v.norm() - feed) / feed).abs() < 1e-12, "|v| at {i}");
            assert!(
                v.dot(&a).abs() < 1e-12 * feed * a.norm().max(1.0),
                "a not normal at {i}"
            );
            worst = worst.max((a.norm() / (feed * feed * kappa) - 1.0).abs());
        }
        assert!(worst < 0.02, "curvature off by {worst}");
    }

    #[test]
    fn derivatives_agree_with_the_samples() {
        // Velocity vs central differences of the samples, acceleration vs
        // differences of the velocity, both on the time base.
        let (feed, period) = (0.08, 5e-5);
        let r = feed * period;
        let pts = helix();
        let path = SampledPath::new(&enhance(&pts, passes_for(&pts, r)), r).unwrap();
        let s = path.samples();
        let a_ref = feed * feed * 100.0;
        for i in (1000..s.len() - 1000).step_by(501) {
            let (v, _) = path.derivatives(i, feed);
            let fd = (s[i + 1] - s[i - 1]) / (2.0 * period);
            assert!((v - fd).norm() < 1e-3 * feed, "v at {i}: {v:?} vs {fd:?}");
            let k = 20;
            let (vp, _) = path.derivatives(i + k, feed);
            let (vm, _) = path.derivatives(i - k, feed);
            let (_, a) = path.derivatives(i, feed);
            let fa = (vp - vm) / (2.0 * k as f64 * period);
            assert!((a - fa).norm() < 0.03 * a_ref, "a at {i}: {a:?} vs {fa:?}");
        }
    }

    #[test]
    fn acceleration_is_continuous_along_the_curve() {
        let (feed, period) = (0.08, 5e-5);
        let r = feed * period;
        let pts = helix();
        let path = SampledPath::new(&enhance(&pts, passes_for(&pts, r)), r).unwrap();
        let a_ref = feed * feed * 100.0;
        let mut prev = path.derivatives(0, feed).1;
        for i in 1..path.samples().len() {
            let a = path.derivatives(i, feed).1;
            assert!(
                (a - prev).norm() < 5e-3 * a_ref,
                "jump at {i}: {}",
                (a - prev).norm()
            );
            prev = a;
        }
    }

    #[test]
    fn generators_stay_in_the_cube() {
        let c = Vector3::new(0.0, 0.0, -0.055);
        let sets = [
            spiral(c, 0.01, 0.02, 3.0, 200),
            figure_eight(c, 0.009, 0.004, 240),
            trefoil(c, 0.003, 300),
            rounded_square(c, 0.016, 0.003, 0.00025),
        ];
        for set in sets {
            assert!(set.len() >= 200);
            for p in set {
                let d = p - c;
                assert!(d.amax() <= 0.010 + 1e-12, "{p:?}");
            }
        }
    }

    #[test]
    fn rounded_square_is_closed_and_evenly_spaced() {
        let c = Vector3::new(0.0, 0.0, -0.055);
        let sq = rounded_square(c, 0.016, 0.003, 0.00025);
        assert!((sq[0] - sq[sq.len() - 1]).norm() < 1e-12);
        let d: Vec<f64> = sq.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
        let (lo, hi) = d
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo > 0.9 * hi, "spacing {lo}..{hi}");
    }

    /// The point sets shipped in `config/paths/`: file name, generator output
    /// (metres) and the file text.
    fn shipped_sets() -> Vec<(&'static str, Vec<Vector3<f64>>, String)> {
        let c = Vector3::new(0.0, 0.0, -0.055);
        let tag = "# Generated by cell-supervisor trajectory::tests::write_shipped_point_sets; inside the 20 mm cube\n# centred at (0, 0, -55) mm.\n";
        let csv = |pts: &[Vector3<f64>]| -> String {
            pts.iter()
                .map(|p| format!("{:.9},{:.9},{:.9}\n", p.x, p.y, p.z))
                .collect()
        };
        let helix = spiral(c, 0.009, 0.018, 3.0, 301);
        let eight = figure_eight(c, 0.009, 0.004, 241);
        let knot = trefoil(c, 0.003, 301);
        let square = rounded_square(c, 0.016, 0.003, 0.00025);
        vec![
            (
                "helix.csv",
                helix.clone(),
                format!("# Helix: 3 turns of radius 9 mm rising 18 mm, 301 points. Metres.\n{tag}x_m,y_m,z_m\n{}", csv(&helix)),
            ),
            (
                "figure8.txt",
                eight.clone(),
                format!(
                    "# Figure-eight (lemniscate of Gerono), 18 mm x 9 mm, z swing +-4 mm, closed, 241 points.\n# Units: MILLIMETRES: run with --units mm.\n# Whitespace-separated x y z, as CAD exports write it.\n{tag}{}",
                    eight.iter().map(|p| format!("{:.6} {:.6} {:.6}\n", p.x * 1e3, p.y * 1e3, p.z * 1e3)).collect::<String>()
                ),
            ),
            (
                "trefoil.csv",
                knot.clone(),
                format!("# Trefoil knot (sin t + 2 sin 2t, cos t - 2 cos 2t, -sin 3t) x 3 mm, closed, 301 points. Metres.\n{tag}{}", csv(&knot)),
            ),
            (
                "rounded_square.csv",
                square.clone(),
                format!(
                    "# Square of side 16 mm with 3 mm corner radii, horizontal at z = -55 mm, closed, {} points. Metres.\n# Its straight sides have no curvature: no Frenet-Serret normal there.\n{tag}x_m,y_m,z_m\n{}",
                    square.len(),
                    csv(&square)
                ),
            ),
        ]
    }

    fn paths_dir() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paths")
    }

    /// Regenerates `config/paths/`: `cargo test -p cell-supervisor --lib write_shipped -- --ignored`.
    #[test]
    #[ignore]
    fn write_shipped_point_sets() {
        std::fs::create_dir_all(paths_dir()).unwrap();
        for (name, _, text) in shipped_sets() {
            std::fs::write(paths_dir().join(name), text).unwrap();
        }
    }

    #[test]
    fn shipped_point_sets_match_their_generators() {
        use crate::points::{load_points, Units};
        for (name, pts, _) in shipped_sets() {
            let units = if name.ends_with(".txt") {
                Units::Millimetres
            } else {
                Units::Metres
            };
            let set = load_points(&paths_dir().join(name), units)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(set.points.len(), pts.len(), "{name}");
            assert!(set.points.len() >= 200, "{name}");
            for (a, b) in set.points.iter().zip(&pts) {
                assert!((a - b).norm() < 2e-9, "{name}: {a:?} vs {b:?}");
                assert!(
                    (a - Vector3::new(0.0, 0.0, -0.055)).amax() <= 0.010,
                    "{name}: {a:?}"
                );
            }
        }
    }

    #[test]
    fn default_spiral_is_the_papers() {
        let text = include_str!("../../../config/cell.toml");
        let c = cell_shared::CellConfig::parse(text, std::path::Path::new("cell.toml")).unwrap();
        let pts = default_spiral(&c.supervisor);
        let centre = Vector3::from(c.supervisor.spiral_center_m);
        assert!(pts.iter().all(|p| (p - centre).amax() <= 0.010 + 1e-12));
        let r = 0.08 * c.period_s();
        let path = SampledPath::new(&enhance(&pts, passes_for(&pts, r)), r).unwrap();
        // 3 turns of 10 mm radius rising 20 mm.
        let want = ((std::f64::consts::TAU * 0.01 * 3.0).powi(2) + 0.02f64.powi(2)).sqrt();
        assert!(
            (path.length_m() - want).abs() < 1e-4 * want,
            "{} vs {want}",
            path.length_m()
        );
    }
}
