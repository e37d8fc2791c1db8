//! `host`: the data engineer's tool for forceact recordings — inspect, validate, recover,
//! build training sets (ACT HDF5, LeRobot v3.0 and v2.1), convert LeRobot v3.0 back into
//! ACT HDF5, and report rollouts (the paper's tables and figures). The preprocessing
//! itself lives in `schemas::preprocess`, shared with `policy`, and so do the recording
//! reader (`schemas::read`) and the frame decoding (`schemas::frames`).

pub mod build;
pub mod check;
pub mod dvrk_names;
pub mod phases;
/// The recording reader, `schemas::read` (policy reads recordings too); `host::read` is
/// the path the tool's own code and tests use.
pub use schemas::read;
pub mod recover;
pub mod report;
pub mod rosbag;
pub mod synth;
