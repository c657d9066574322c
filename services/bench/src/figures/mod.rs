//! One module per figure: each measures with `measure` into a typed result
//! (Serialize + Deserialize, the saved details) and gives its table rows
//! ([`crate::table::Figure`]), goals included.

pub mod alloc;
pub mod bridge;
pub mod busy;
pub mod compute;
pub mod contention;
pub mod criterion;
pub mod handoff;
pub mod handover;
pub mod idle;
pub mod lockstep;
pub mod logger;
pub mod monitor;
pub mod realtime;
pub mod trajectory;
