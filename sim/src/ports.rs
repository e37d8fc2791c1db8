//! The addresses the rig serves on (reported by `Sim::ports` and `GET /ports`).

use std::net::SocketAddr;

use serde::Serialize;

/// Addresses the rig is serving on.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Ports {
    /// ATI RDT (UDP).
    pub ati_rdt: Option<SocketAddr>,
    /// ATI HTTP (`/netftapi2.xml`).
    pub ati_http: Option<SocketAddr>,
    /// ATI NETCANOEM board over cannelloni (UDP), when `ati.can_addr` is set.
    pub ati_can: Option<SocketAddr>,
    /// ATI F/T controller's pseudo-terminal (its slave path), when `ati.serial`.
    pub ati_serial: Option<String>,
    /// dVRK streamers.
    pub streamers: Vec<StreamerPort>,
    /// Camera HTTP (`/left`, `/right`).
    pub camera: Option<SocketAddr>,
    /// Control HTTP.
    pub control: Option<SocketAddr>,
}

impl Ports {
    /// The streamer with this name.
    pub fn streamer(&self, name: &str) -> Option<&StreamerPort> {
        self.streamers.iter().find(|s| s.name == name)
    }
}

/// One streamer's addresses.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StreamerPort {
    /// Component name.
    pub name: String,
    /// Arm.
    pub arm: String,
    /// The streamer's own (source) address: send commands here.
    pub local: SocketAddr,
    /// Initial telemetry destination.
    pub dest: SocketAddr,
}
