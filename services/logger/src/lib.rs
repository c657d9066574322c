//! cell-logger: records the cell's live channels to MCAP. What it shares
//! with the other readers (subscribing, losses, protobuf, the scene, reading
//! recordings back) is the `cell-readers` library.
//!
//! Decisions, and why:
//!
//! * **Subscribers only, opened, never created.** Attaching or stalling a
//!   logger must never cost a publisher anything beyond iceoryx2's connection
//!   set-up, so the logger never creates a service and uses safe overflow (a slow
//!   logger loses its own oldest samples). It refuses the two channels published
//!   from the 20 kHz loop threads: their connection set-up would land inside a
//!   cycle, and everything in them is also in the telemetry blocks (`taps`).
//! * **Protobuf from the field table, raw bytes on request.** Foxglove,
//!   Lichtblick and the `mcap` readers decode protobuf from the schema in the
//!   file, so by default every channel is protobuf whose descriptor is
//!   generated from the contract's field table (`proto`), telemetry one
//!   message per tick; encoding costs the logger about 2 % of a core more than
//!   copying. `--raw` keeps the payload bytes with the same table as JSON under
//!   the encoding `cell-ctypes` (`ctypes`) for numpy/ctypes readers. Both read
//!   back through `read` as raw payloads, so reports, export and replay take
//!   either kind of file.
//! * **A 3-D scene drawn from what is recorded** (`scene`): `foxglove.SceneUpdate`
//!   at 50 Hz of cell time, from the telemetry and reference, with the SDK's
//!   well-known schema.
//! * **Cell time on the MCAP time axis.** log and publish time are the sample's
//!   own `time_ns` (tick * period), sequence its tick: a lockstep run that ran
//!   faster or slower than real time still has a true time axis. Reference
//!   blocks (job time) and operator requests (no time) keep their own time as
//!   publish time and are logged at the cell time of their arrival.
//! * **Losses from the data** (`gaps`): ticks make them exact on telemetry.
//! * **Crash-safe chunks** (`recorder`): chunks are written whole and flushed.
//! * **Out of a lockstep run's way** (`pace`): while cell time runs faster than
//!   real time the writer holds what arrives, up to 256 MB, and writes it when
//!   the run rests, so that it does not take the cores the loops use.

pub mod direct;
mod drawn;
pub mod pace;
mod queue;
mod receiver;
pub mod recorder;
pub mod synthetic;
