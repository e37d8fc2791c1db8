//! `sim`: a rig simulator that serves, on loopback, the bytes the lab hardware serves.
//!
//! - [`ati`]: ATI Net F/T — RDT over UDP and the `netftapi2.xml` calibration page.
//! - [`dvrk`]: one sawSocketStreamer per PSM — JSON telemetry out, `servo_jp` & co. in.
//! - [`camera`]: stereo MJPEG over HTTP, rendered by [`render`].
//! - [`world`]: the deterministic tissue-retraction world behind them.
//! - [`expert`]: a scripted expert that drives the rig like teleoperation.
//! - [`control`]: the loopback HTTP/JSON control and judge endpoint.
//! - [`faults`]: seeded per-device fault injection.
//! - [`shared`]: the state every thread shares; [`ports`]: the bound addresses;
//!   [`pace`]: absolute-deadline sleeping.
//!
//! Start everything with [`rig::Sim::start`]; it returns the bound ports.

// Numeric code indexes several parallel fixed-size arrays per joint / axis.
#![allow(clippy::needless_range_loop)]

pub mod ati;
pub mod camera;
pub mod config;
pub mod control;
pub mod dvrk;
pub mod expert;
pub mod faults;
pub mod http;
pub mod pace;
pub mod ports;
pub mod render;
pub mod rig;
pub mod shared;
pub(crate) mod vec3;
pub mod world;

pub use config::Scenario;
pub use ports::Ports;
pub use rig::Sim;

/// Errors of the simulator library.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A socket or file operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The scenario is invalid.
    #[error("invalid scenario: {0}")]
    Config(String),
    /// A protocol exchange failed (client side: expert, tests).
    #[error("protocol: {0}")]
    Protocol(String),
    /// A deadline passed.
    #[error("timed out: {0}")]
    Timeout(String),
}

impl SimError {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> SimError {
        SimError::Io {
            what: what.into(),
            source,
        }
    }
}
