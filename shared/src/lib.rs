//! What more than one process of the cell needs: the channel contract, the
//! config types, the delta robot's kinematics, the contour error, the operator
//! RPC and the real-time helpers. No process logic lives here.

pub mod alloc;
pub mod channels;
pub mod config;
pub mod contour;
pub mod doorbell;
pub mod group;
pub mod ipc;
pub mod keeper;
pub mod kinematics;
pub mod locate;
pub mod model;
pub mod privileges;
pub mod process;
#[cfg(feature = "remote")]
pub mod remote;
pub mod rpc;
pub mod rt;
pub mod rtgroup;
pub mod schema;
pub mod status;
pub mod stopline;
pub mod wire;

pub use config::CellConfig;
