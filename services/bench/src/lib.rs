//! The cell's performance figures, each measured side by side with its
//! baseline in the same run. `cell-bench` (src/main.rs) runs them and prints
//! the table or one JSON object; `scripts/bench.sh` is the one command.
//!
//! - [`figures`]: one module per figure, each measuring into a typed result
//!   that gives its table rows; [`all`]: every figure in one run, the saved
//!   details and the `--json` headline; [`table`]: the rows as text or Markdown;
//! - [`context`]: the binaries, config and domains every figure uses;
//! - [`compute`]: the controller's `Cycle::step` replayed on a recorded
//!   closed-loop run of the default job (IJC, CC, and an empty cycle);
//! - [`pair`]: the lockstep hand-off with the HAL's and controller's own code,
//!   instrumented per tick;
//! - [`raw`]: bare iceoryx2 exchanges of the loop's payloads between this
//!   process and a child of it (the ping-pong and the paced 20 kHz exchange);
//! - [`cell`]: the real binaries in a private domain, driven with `cellctl`;
//! - [`sys`]: the machine-wide cell lock, CPU shares, machine facts.

pub mod all;
pub mod cell;
pub mod compute;
pub mod context;
pub mod figures;
pub mod pair;
pub mod raw;
pub mod stats;
pub mod sys;
pub mod table;

/// A progress line on stderr.
pub fn say(msg: &str) {
    eprintln!("cell-bench: {msg}");
}
