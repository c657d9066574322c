//! cell-lab: the lab around the cell, apart from the operator's tool and
//! from the crate every loop compiles.
//!
//! * `experiment`: the paper's comparison and the hot-swap experiment on a
//!   running cell, `ablation`: each imperfection of a plant alone, each in a
//!   private lockstep cell (`cellctl experiment ...`), with their `plots`;
//!   `paper_table` prints the paper comparison's figures.
//! * `exchange`: the bare 20 kHz exchange between two processes, the
//!   machine's floor for the loops' hand-off; `latency` runs it as `cellctl
//!   latency`, idle or beside the `load`s of a qualification.
//! * `series`: one job's figures as the experiments tabulate them.

pub mod ablation;
pub mod exchange;
pub mod experiment;
pub mod latency;
pub mod load;
mod paper_table;
pub mod plots;
pub mod progress;
pub mod series;
