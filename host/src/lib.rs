//! `host`: the data engineer's tool for forceact recordings — inspect, validate, recover,
//! build training sets (ACT HDF5, LeRobot v2.1) and report rollouts (the paper's tables and
//! figures). The preprocessing itself lives in `schemas::preprocess`, shared with `policy`.

pub mod build;
pub mod check;
pub mod jpeg;
pub mod lerobot;
pub mod read;
pub mod recover;
pub mod report;
pub mod synth;
