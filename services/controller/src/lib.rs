//! The controller's pure logic: observers, IJC and CC control laws, the
//! reference ring and the per-tick cycle. No iceoryx2 in here.

/// Telemetry samples buffered between the loop and the telemetry thread (3.3 s at 20 kHz).
pub const TELEMETRY_RING: usize = 1 << 16;

pub mod cycle;
pub mod law;
pub mod reference;
