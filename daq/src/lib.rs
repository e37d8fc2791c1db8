//! forceact acquisition: device drivers, the shared-memory rings they publish into,
//! the MCAP recorder and episode control.

pub mod drivers;
pub mod ring;
