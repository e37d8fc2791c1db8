//! ACT in `tch` (libtorch): the model, training with and without the force input,
//! TorchScript import, and the closed-loop runner. This is the only crate of forceact
//! that links libtorch.

pub mod act;
pub mod augment;
pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod device;
pub mod ensemble;
pub mod interp;
pub mod lerobot;
pub mod lerobot_data;
pub mod model;
pub mod parity;
pub mod plot;
pub mod replay;
pub mod rollout;
pub mod runner;
pub mod safety;
pub mod stats;
pub mod train;
