//! forceact acquisition: device drivers, the shared-memory rings they publish into,
//! the MCAP recorder and episode control.

pub mod cli;
pub mod config;
pub mod drivers;
pub mod monitor;
pub mod recorder;
pub mod rig;
pub mod ring;
pub mod session;
