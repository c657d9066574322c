//! The emulated hardware: three Faulhaber MCBL 3006 S drives in current mode,
//! their gearmotors, 0.01 degree output-shaft encoders and the delta robot's
//! rigid-body dynamics. Pure logic; `main.rs` connects it to the channels.

pub mod drive;
pub mod dynamics;
pub mod hal;
pub mod owners;
pub mod pacer;
pub mod plant;
pub mod sensors;
