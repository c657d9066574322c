//! cell-readers: what every reader of a live cell shares, so that the
//! logger, `cell-view`, `cell-bridge` and `cellctl` depend on this library
//! and not on each other.
//!
//! * `taps`: subscribers to the contract's channels behind one type-erased
//!   interface, opened (never created), with safe overflow, off the loops'
//!   CPUs; the two 20 kHz loop channels are refused.
//! * `gaps`: losses counted from the data itself (ticks on telemetry).
//! * `beacon`: a reader's attached channels and losses on
//!   `cell/readers/status`, for `cellctl status` and the monitor.
//! * `ctypes`: the payloads' field table as JSON, for raw-byte readers.
//! * With feature `scene`: `proto` (protobuf descriptors generated from the
//!   field table, which Foxglove decodes as they are) and `scene` (the 3-D
//!   `foxglove.SceneUpdate` drawn from the telemetry and reference).
//! * With feature `recordings`: `read` (an MCAP recording back to raw
//!   payloads, protobuf or raw), `report`, `csv` export and `plots`.

/// The metadata record in which a recording keeps its cell's config (key
/// `toml`), so that `cellctl replay` needs nothing but the file.
pub const CONFIG_RECORD: &str = "cell-config";

pub mod beacon;
pub mod ctypes;
pub mod gaps;
pub mod taps;

#[cfg(feature = "scene")]
pub mod proto;
#[cfg(feature = "scene")]
pub mod scene;

#[cfg(feature = "recordings")]
pub mod csv;
#[cfg(feature = "recordings")]
pub mod plots;
#[cfg(feature = "recordings")]
pub mod read;
#[cfg(feature = "recordings")]
pub mod report;

#[cfg(feature = "recordings")]
pub use csv::export_csv;
#[cfg(feature = "recordings")]
pub use report::report;
