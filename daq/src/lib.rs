//! forceact acquisition: device drivers, the shared-memory rings they publish into,
//! the MCAP recorder and episode control.
//!
//! Under `--cfg loom` (the ring's model check) only the ring is built: everything else
//! needs the shared-memory parts, which loom cannot model.

pub mod ring;

#[cfg(not(loom))]
pub mod cli;
#[cfg(not(loom))]
pub mod config;
#[cfg(not(loom))]
pub mod drivers;
#[cfg(not(loom))]
pub mod live;
#[cfg(not(loom))]
pub mod logging;
#[cfg(not(loom))]
pub mod monitor;
#[cfg(not(loom))]
pub mod recorder;
#[cfg(not(loom))]
pub mod rig;
/// The F/T published to ROS 2 (`[ati] ros2_topic`).
#[cfg(all(not(loom), feature = "ros2"))]
pub mod ros2_wrench;
#[cfg(not(loom))]
pub mod session;
/// The built-in simulated rig (`daq record --sim`).
#[cfg(all(not(loom), feature = "sim"))]
pub mod simulated;
