//! The supervisor's pure logic: point sets to constant-speed references, job
//! assembly and validation, the state machine and job statistics.

pub mod job;
pub mod machine;
pub mod plan;
pub mod points;
pub mod readers;
pub mod stats;
pub mod trajectory;
pub mod validate;
