//! Shared vocabulary of forceact: the fixed-size ring records of every stream, the clock
//! conventions, the ROS 2 messages written to MCAP (CDR-encoded) with their `ros2msg`
//! schema texts, and the topic table.

pub mod clock;
pub mod psm;
pub mod samples;

pub mod cdr;
pub mod control;
pub mod convert;
pub mod dvrk_names;
#[cfg(feature = "frames")]
pub mod frames;
pub mod latency;
#[cfg(feature = "mcap_bounds")]
pub mod mcap_bounds;
pub mod msgs;
pub mod preprocess;
#[cfg(feature = "read")]
pub mod read;
pub mod recording;
pub mod rings;
pub mod ros2msg;
pub mod rosbag2;
pub mod sim_api;
pub mod topics;

pub use samples::*;
pub use topics::Topic;
