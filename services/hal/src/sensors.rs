//! What the plant's sensors add to the truth: encoder eccentricity and
//! current-measurement noise and offset.
//!
//! Decisions:
//! - The encoder sits on the motor side of the gear-to-arm joint and its
//!   counts are given at the output. Eccentricity of the code disc (or magnet)
//!   on the motor shaft adds `e sin(q + phi)` to the motor angle q = N theta,
//!   once per motor revolution: `(e / N) sin(N theta + phi)` at the output.
//! - Current noise is Gaussian, drawn from a SplitMix64 generator seeded from
//!   the config (never from the clock or the OS), one draw per drive per tick,
//!   so a lockstep run is the same bit for bit and `reset` replays it. The
//!   normal deviates come from Box-Muller (both of each pair used).
//! - Noise and offset are errors of the drive's current measurement, and the
//!   drive closes its current loop on that measurement: it drives the
//!   *measured* current to the set-point, so the true current, which makes the
//!   torque, settles at the set-point minus offset and noise (`drive`). That
//!   is how a shunt's error reaches the robot through a current-mode drive.

use cell_shared::CellConfig;

/// SplitMix64 (Steele, Lea, Flood 2014): small, fast, and its whole state is
/// one integer, so a reset is an assignment.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    seed: u64,
    state: u64,
    spare: Option<f64>,
}

impl Gaussian {
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            state: seed,
            spare: None,
        }
    }

    /// Back to the seed: the same sequence again.
    pub fn reset(&mut self) {
        self.state = self.seed;
        self.spare = None;
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1]: never 0, so its logarithm is finite.
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal deviate.
    pub fn normal(&mut self) -> f64 {
        if let Some(x) = self.spare.take() {
            return x;
        }
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let phi = std::f64::consts::TAU * self.uniform();
        self.spare = Some(r * phi.sin());
        r * phi.cos()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Sensors {
    counts_per_rad: f64,
    /// e / N: eccentricity amplitude at the output [rad]; 0 = none.
    eccentricity_rad: f64,
    gear_ratio: f64,
    phase_rad: f64,
    noise_std_a: f64,
    offset_a: [f64; 3],
    /// Whether the current measurement differs from the truth at all.
    current_error: bool,
    noise: Gaussian,
    /// The last tick's noise sample per drive [A].
    noise_a: [f64; 3],
}

impl Sensors {
    pub fn new(cfg: &CellConfig) -> Self {
        let im = &cfg.imperfections;
        Self {
            counts_per_rad: cfg.encoder.counts_per_rev as f64 / std::f64::consts::TAU,
            eccentricity_rad: im.encoder_eccentricity_rad / cfg.motor.gear_ratio,
            gear_ratio: cfg.motor.gear_ratio,
            phase_rad: im.encoder_eccentricity_phase_rad,
            noise_std_a: im.current_noise_std_a,
            offset_a: im.current_offset_a,
            current_error: im.current_noise_std_a > 0.0 || im.current_offset_a != [0.0; 3],
            noise: Gaussian::new(im.noise_seed),
            noise_a: [0.0; 3],
        }
    }

    /// The generator back to its seed, no sample drawn yet.
    pub fn reset(&mut self) {
        self.noise.reset();
        self.noise_a = [0.0; 3];
    }

    /// Draws the tick's current noise (once per tick, whatever the drives do:
    /// the converter samples whether or not the bridge is on).
    pub fn sample(&mut self) {
        if self.noise_std_a > 0.0 {
            for n in &mut self.noise_a {
                *n = self.noise_std_a * self.noise.normal();
            }
        }
    }

    /// Angle the encoder reports for gear-output angle `theta_rad`, before
    /// quantisation [rad].
    pub fn encoder_angle_rad(&self, theta_rad: f64) -> f64 {
        if self.eccentricity_rad == 0.0 {
            theta_rad
        } else {
            theta_rad + self.eccentricity_rad * (self.gear_ratio * theta_rad + self.phase_rad).sin()
        }
    }

    /// Counts for gear-output angle `theta_rad`, floored to the count below.
    pub fn encoder_counts(&self, theta_rad: f64) -> i64 {
        (self.encoder_angle_rad(theta_rad) * self.counts_per_rad).floor() as i64
    }

    /// Drive `k`'s measurement error this tick, offset plus noise [A].
    pub fn current_error_a(&self, k: usize) -> f64 {
        if self.current_error {
            self.offset_a[k] + self.noise_a[k]
        } else {
            0.0
        }
    }

    /// What drive `k` measures when `true_a` flows [A].
    pub fn measured_current_a(&self, k: usize, true_a: f64) -> f64 {
        // The ideal plant adds nothing, not even 0.0 (which would turn -0.0
        // into 0.0).
        if self.current_error {
            true_a + self.current_error_a(k)
        } else {
            true_a
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_is_standard_and_replays_from_its_seed() {
        let mut g = Gaussian::new(42);
        let n = 200_000;
        let first: Vec<f64> = (0..n).map(|_| g.normal()).collect();
        let mean = first.iter().sum::<f64>() / n as f64;
        let var = first.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        // Standard errors: 1/sqrt(n) = 0.0022 for the mean, sqrt(2/n) = 0.0032
        // for the variance; four of each.
        assert!(mean.abs() < 0.009, "{mean}");
        assert!((var - 1.0).abs() < 0.013, "{var}");
        g.reset();
        let again: Vec<f64> = (0..n).map(|_| g.normal()).collect();
        assert!(first
            .iter()
            .zip(&again)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_ne!(Gaussian::new(43).normal(), first[0]);
    }
}
