//! The controller's pure logic: observers, IJC and CC control laws, the
//! reference ring and the per-tick cycle. No iceoryx2 in here.

pub mod cycle;
pub mod law;
pub mod reference;
