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
#[cfg(feature = "ros2")]
pub mod dvrk_ros2;
pub mod error;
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
pub use error::SimError;
pub use ports::Ports;
pub use rig::Sim;
