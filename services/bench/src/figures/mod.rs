//! One module per figure, each returning a typed result.

pub mod realtime;
