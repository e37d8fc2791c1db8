//! Helpers shared by the socket-level tests. Plain std sockets only.
#![allow(dead_code)]

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use sim::{Scenario, Sim};

/// A scenario with every device off and every address ephemeral.
pub fn bare() -> Scenario {
    let mut s = Scenario::ephemeral();
    s.ati.enabled = false;
    s.dvrk.enabled = false;
    s.camera.enabled = false;
    s.control.enabled = true;
    s
}

pub fn start(s: Scenario) -> Sim {
    Sim::start(s).expect("sim starts")
}

pub fn udp(timeout_ms: u64) -> UdpSocket {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    s.set_read_timeout(Some(Duration::from_millis(timeout_ms)))
        .unwrap();
    s
}

/// Receives one datagram (None on timeout).
pub fn recv(s: &UdpSocket, buf: &mut [u8]) -> Option<(usize, SocketAddr)> {
    s.recv_from(buf).ok()
}

/// Drains everything queued, returns the count; stops at the first timeout.
pub fn drain(s: &UdpSocket) -> usize {
    let mut b = [0u8; 4096];
    let mut n = 0;
    while s.recv_from(&mut b).is_ok() {
        n += 1;
    }
    n
}

pub fn get(addr: SocketAddr, path: &str) -> (u16, Vec<u8>) {
    sim::http::request(addr, "GET", path, b"", Duration::from_secs(5)).unwrap()
}

pub fn post(addr: SocketAddr, path: &str, body: &str) -> (u16, Vec<u8>) {
    sim::http::request(addr, "POST", path, body.as_bytes(), Duration::from_secs(5)).unwrap()
}

pub fn json(b: &[u8]) -> serde_json::Value {
    serde_json::from_slice(b).unwrap()
}

pub fn be32(b: &[u8], o: usize) -> u32 {
    u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
