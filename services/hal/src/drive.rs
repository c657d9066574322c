//! One Faulhaber MCBL 3006 S in current mode, as the plant sees it.
//!
//! Decisions:
//! - The current loop is a first-order lag toward the clamped set-point. Over a
//!   tick the set-point is constant, so the lag is solved exactly: a tick hands
//!   the rigid-body integrator a `CurrentSegment` (the analytic current inside
//!   the tick), not a single sample, and the step size never enters the drive's
//!   accuracy.
//! - The set-point is clamped to +-peak_current_a; the drive says when it did.
//!   A non-finite set-point is refused and treated as 0 (the HAL process
//!   decides what fault that is).
//! - I^2 t is a first-order thermal model, `tau dx/dt = i^2 - x`, fed with the
//!   exact mean of i^2 over the tick. Its limit is continuous_current_a^2: a
//!   drive held at the continuous current approaches the limit and never
//!   reaches it, anything above it trips after a time that shrinks with the
//!   overload. Tripping disables the drive and latches `fault` until cleared.
//! - The loop regulates the *measured* current: a measurement error `e` (the
//!   shunt's offset and noise, `sensors`) moves the true current's target to
//!   `set-point - e`.
//! - Disabled: the bridge is off, so no torque, and the measured current
//!   decays to zero with the loop's time constant. The thermal model keeps
//!   running (it cools).

use cell_shared::config::Drive as DriveConfig;

/// The current inside one tick: `i(t) = target + (start - target) exp(-t/tau)`,
/// `0 <= t <= dt`, and whether it makes torque.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurrentSegment {
    pub start_a: f64,
    pub target_a: f64,
    pub time_constant_s: f64,
    /// false when the bridge is off: the current flows through no winding that
    /// produces torque (it only decays).
    pub torque: bool,
}

impl CurrentSegment {
    /// Current at `t_s` into the tick [A].
    pub fn current_at(&self, t_s: f64) -> f64 {
        self.current_with((-t_s / self.time_constant_s).exp())
    }

    /// Current where the lag has decayed to `decay` = exp(-t/tau) [A].
    #[inline]
    pub fn current_with(&self, decay: f64) -> f64 {
        self.target_a + (self.start_a - self.target_a) * decay
    }

    /// Torque-producing current at `t_s` into the tick [A]; 0 when disabled.
    pub fn torque_current_at(&self, t_s: f64) -> f64 {
        if self.torque {
            self.current_at(t_s)
        } else {
            0.0
        }
    }

    /// `torque_current_at` of three segments: one exp for the drives that
    /// share the first one's time constant (the same values) [A].
    #[inline]
    pub fn torque_currents_at(segments: &[CurrentSegment; 3], t_s: f64) -> [f64; 3] {
        let tau = segments[0].time_constant_s;
        let shared = (-t_s / tau).exp();
        segments.map(
            |c| match (c.torque, c.time_constant_s.to_bits() == tau.to_bits()) {
                (false, _) => 0.0,
                (true, true) => c.current_with(shared),
                (true, false) => c.current_at(t_s),
            },
        )
    }

    /// Exact mean of i^2 over the tick whose exponentials `d` holds.
    fn mean_square(&self, d: &TickDecay) -> f64 {
        let (a, b) = (self.target_a, self.start_a - self.target_a);
        a * a + 2.0 * a * b * d.mean + b * b * d.mean_square
    }
}

/// The exponentials of a tick of `dt_s`: the same for every tick of a
/// cell, so they are computed when the tick length changes, not per tick.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TickDecay {
    dt_s: f64,
    /// exp(-dt/tau) of the current loop.
    current: f64,
    /// exp(-dt/tau) of the thermal model.
    i2t: f64,
    /// (1 - e^-x)/x and (1 - e^-2x)/(2x), x = dt/tau: the means of the
    /// lag's decay and of its square over the tick.
    mean: f64,
    mean_square: f64,
}

impl TickDecay {
    fn new(dt_s: f64, time_constant_s: f64, i2t_time_constant_s: f64) -> Self {
        let x = dt_s / time_constant_s;
        // Written to stay exact for small x.
        let over = |x: f64| if x > 0.0 { -(-x).exp_m1() / x } else { 1.0 };
        Self {
            dt_s,
            current: (-dt_s / time_constant_s).exp(),
            i2t: (-dt_s / i2t_time_constant_s).exp(),
            mean: over(x),
            mean_square: over(2.0 * x),
        }
    }
}

/// One current-mode drive.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    decay: TickDecay,
    time_constant_s: f64,
    peak_a: f64,
    i2t_limit_a2: f64,
    i2t_time_constant_s: f64,
    current_a: f64,
    i2t_a2: f64,
    enabled: bool,
    fault: bool,
    clamped: bool,
    rejected: bool,
}

impl Drive {
    /// A disabled drive at zero current and cold.
    pub fn new(cfg: &DriveConfig) -> Self {
        Self {
            decay: TickDecay::new(0.0, cfg.current_time_constant_s, cfg.i2t_time_constant_s),
            time_constant_s: cfg.current_time_constant_s,
            peak_a: cfg.peak_current_a,
            i2t_limit_a2: cfg.continuous_current_a * cfg.continuous_current_a,
            i2t_time_constant_s: cfg.i2t_time_constant_s,
            current_a: 0.0,
            i2t_a2: 0.0,
            enabled: false,
            fault: false,
            clamped: false,
            rejected: false,
        }
    }

    /// Advances one tick of `dt_s` with set-point `cmd_a`, while the drive's
    /// current measurement reads `sense_error_a` above the truth; returns the
    /// current inside the tick for the rigid-body integrator.
    pub fn step(&mut self, cmd_a: f64, sense_error_a: f64, dt_s: f64) -> CurrentSegment {
        self.rejected = !cmd_a.is_finite();
        let cmd_a = if self.rejected { 0.0 } else { cmd_a };
        let limited = cmd_a.clamp(-self.peak_a, self.peak_a);
        self.clamped = self.enabled && limited != cmd_a;
        let segment = CurrentSegment {
            start_a: self.current_a,
            // The loop brings the measured current, true plus error, to the
            // set-point.
            target_a: if self.enabled {
                limited - sense_error_a
            } else {
                0.0
            },
            time_constant_s: self.time_constant_s,
            torque: self.enabled,
        };
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return CurrentSegment {
                target_a: segment.start_a,
                ..segment
            };
        }
        if self.decay.dt_s.to_bits() != dt_s.to_bits() {
            self.decay = TickDecay::new(dt_s, self.time_constant_s, self.i2t_time_constant_s);
        }
        let d = self.decay;
        self.current_a = segment.current_with(d.current);
        self.i2t_a2 = self.i2t_a2 * d.i2t + segment.mean_square(&d) * (1.0 - d.i2t);
        if self.i2t_a2 >= self.i2t_limit_a2 {
            self.fault = true;
            self.enabled = false;
        }
        segment
    }

    /// A faulted drive stays off until `clear_fault`.
    pub fn set_enabled(&mut self, on: bool) {
        self.enabled = on && !self.fault;
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The I^2 t limit was reached (latched).
    pub fn fault(&self) -> bool {
        self.fault
    }

    /// Unlatches the fault; the drive stays disabled and the thermal state is
    /// kept (it is physical, not a flag).
    pub fn clear_fault(&mut self) {
        self.fault = false;
    }

    /// Back to zero current, cold, fault cleared; the enable state is kept.
    pub fn reset(&mut self) {
        self.current_a = 0.0;
        self.i2t_a2 = 0.0;
        self.fault = false;
        self.clamped = false;
        self.rejected = false;
    }

    /// Measured current at the end of the last tick [A].
    pub fn current_a(&self) -> f64 {
        self.current_a
    }

    /// Thermal state as a fraction of its limit (1 trips).
    pub fn i2t_fraction(&self) -> f64 {
        self.i2t_a2 / self.i2t_limit_a2
    }

    /// The last set-point exceeded the peak current and was limited.
    pub fn clamped(&self) -> bool {
        self.clamped
    }

    /// The last set-point was not a finite number and was replaced by 0.
    pub fn rejected(&self) -> bool {
        self.rejected
    }

    pub fn peak_current_a(&self) -> f64 {
        self.peak_a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> DriveConfig {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/cell.toml"
        ))
        .unwrap();
        cell_shared::CellConfig::parse(&text, std::path::Path::new("cell.toml"))
            .unwrap()
            .drive
    }

    const DT: f64 = 50e-6;

    fn run(d: &mut Drive, cmd_a: f64, seconds: f64) {
        for _ in 0..(seconds / DT).round() as usize {
            d.step(cmd_a, 0.0, DT);
        }
    }

    #[test]
    fn loop_brings_the_measured_current_to_the_set_point() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        let error_a = 0.004;
        for _ in 0..(20.0 * cfg.current_time_constant_s / DT) as usize {
            d.step(1.0, error_a, DT);
        }
        // What it measures is the set-point; what flows is short by the error.
        assert!(
            (d.current_a() - (1.0 - error_a)).abs() < 1e-6,
            "{}",
            d.current_a()
        );
    }

    #[test]
    fn current_follows_a_first_order_lag() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        let tau = cfg.current_time_constant_s;
        let mut t = 0.0;
        for _ in 0..10 {
            d.step(1.0, 0.0, DT);
            t += DT;
            let want = 1.0 - (-t / tau).exp();
            assert!(
                (d.current_a() - want).abs() < 1e-12,
                "{t}: {} vs {want}",
                d.current_a()
            );
        }
        let seg = d.step(1.0, 0.0, DT);
        assert!((seg.current_at(0.0) - seg.start_a).abs() < 1e-15);
        assert!((seg.current_at(DT) - d.current_a()).abs() < 1e-15);
        assert!(!d.clamped());
    }

    #[test]
    fn set_point_is_clamped_to_the_peak_and_reported() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        let seg = d.step(-10.0, 0.0, DT);
        assert!(d.clamped());
        assert_eq!(seg.target_a, -cfg.peak_current_a);
        run(&mut d, -10.0, 0.002);
        assert!((d.current_a() + cfg.peak_current_a).abs() < 1e-6);
        d.step(0.5, 0.0, DT);
        assert!(!d.clamped());
        d.step(f64::NAN, 0.0, DT);
        assert!(d.rejected() && d.current_a().is_finite());
    }

    #[test]
    fn i2t_trips_under_sustained_overcurrent() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        let i = 2.0 * cfg.continuous_current_a;
        // x(t) = i^2 (1 - exp(-t/tau)) reaches ic^2 at t = -tau ln(1 - ic^2/i^2).
        let expect_s = -cfg.i2t_time_constant_s * (1.0 - 0.25f64).ln();
        let mut t = 0.0;
        while !d.fault() && t < 10.0 {
            d.step(i, 0.0, DT);
            t += DT;
        }
        assert!(d.fault() && !d.enabled());
        // The current lag delays heating by about one current time constant.
        assert!(
            (t - expect_s).abs() < 1e-3,
            "tripped after {t} s, expected {expect_s} s"
        );
        d.set_enabled(true);
        assert!(!d.enabled(), "a faulted drive must not enable");
        // It cools while off.
        let hot = d.i2t_fraction();
        run(&mut d, 0.0, 1.0);
        assert!(d.i2t_fraction() < hot * 0.7 && d.current_a().abs() < 1e-9);
        d.clear_fault();
        d.set_enabled(true);
        assert!(d.enabled());
    }

    #[test]
    fn i2t_does_not_trip_at_continuous_current() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        run(
            &mut d,
            cfg.continuous_current_a,
            10.0 * cfg.i2t_time_constant_s,
        );
        assert!(!d.fault() && d.enabled());
        let f = d.i2t_fraction();
        assert!(f > 0.999 && f < 1.0, "{f}");
        // The peak for a short burst is fine too.
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        run(&mut d, cfg.peak_current_a, 0.05);
        assert!(!d.fault());
    }

    #[test]
    fn disabled_drive_makes_no_torque_and_its_current_decays() {
        let cfg = config();
        let mut d = Drive::new(&cfg);
        d.set_enabled(true);
        run(&mut d, 1.0, 0.001);
        d.set_enabled(false);
        let seg = d.step(1.0, 0.0, DT);
        assert_eq!(seg.torque_current_at(0.0), 0.0);
        assert!(seg.current_at(0.0) > 0.9);
        run(&mut d, 1.0, 0.002);
        assert!(d.current_a().abs() < 1e-8, "{}", d.current_a());
        assert!(!d.clamped());
    }

    #[test]
    fn three_currents_at_once_are_each_one_alone() {
        let seg = |start_a, time_constant_s, torque| CurrentSegment {
            start_a,
            target_a: 0.3,
            time_constant_s,
            torque,
        };
        let sets = [
            [
                seg(1.0, 1e-4, true),
                seg(-2.0, 1e-4, true),
                seg(0.5, 1e-4, true),
            ],
            [
                seg(1.0, 1e-4, true),
                seg(-2.0, 3e-4, true),
                seg(0.5, 1e-4, false),
            ],
        ];
        for segments in sets {
            for t_s in [0.0, DT / 2.0, DT] {
                let one = segments.map(|c| c.torque_current_at(t_s));
                let all = CurrentSegment::torque_currents_at(&segments, t_s);
                assert_eq!(all.map(f64::to_bits), one.map(f64::to_bits), "{t_s}");
            }
        }
    }

    #[test]
    fn mean_square_is_exact() {
        let seg = CurrentSegment {
            start_a: 2.0,
            target_a: -1.0,
            time_constant_s: 1e-4,
            torque: true,
        };
        let n = 100_000;
        let h = DT / n as f64;
        // Simpson's rule on i(t)^2.
        let mut sum = 0.0;
        for k in 0..=n {
            let w = if k == 0 || k == n {
                1.0
            } else if k % 2 == 1 {
                4.0
            } else {
                2.0
            };
            sum += w * seg.current_at(k as f64 * h).powi(2);
        }
        let numeric = sum * h / 3.0 / DT;
        let exact = seg.mean_square(&TickDecay::new(DT, seg.time_constant_s, 1.0));
        assert!((exact - numeric).abs() < 1e-12, "{exact} {numeric}");
    }
}
