//! Device drivers: one thread per device, each stamping a sample on arrival with
//! `CLOCK_MONOTONIC` ([`schemas::clock::mono_now_ns`]), parsing it and pushing it into
//! its ring. The hot loop (receive → stamp → parse → push) does not allocate, lock or
//! log; counters live in atomics ([`ati::AtiStats`], [`dvrk::PsmStats`]) that any
//! thread can read, and warnings are logged from a once-a-second path.
//!
//! - [`ati`]: ATI F/T sensors — Net F/T over UDP (RDT, calibration from
//!   `netftapi2.xml`), the NETCANOEM board over CAN, the F/T controller over serial —
//!   behind one [`ati::AtiDriver`].
//! - [`dvrk`]: one dVRK PSM through sawSocketStreamer (UDP JSON), telemetry in and
//!   commands out through the same socket.

pub mod ati;
pub mod camera;
pub mod dvrk;
#[cfg(feature = "ros2")]
pub mod dvrk_ros2;
pub mod http;
pub(crate) mod net;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::time::Duration;

/// `SCHED_FIFO` priority of driver threads started from now on (0: normal scheduler).
static DRIVER_PRIORITY: AtomicI32 = AtomicI32::new(0);
static PRIORITY_REFUSED: AtomicBool = AtomicBool::new(false);

/// Sets the `SCHED_FIFO` priority (1–99; 0 = the normal scheduler) that driver threads
/// take when they start. Drivers block on their device between samples, so a real-time
/// driver costs nothing idle and is not starved by the recorder, the simulator or a
/// policy's inference on a loaded machine (stale F/T or joints make the runner hold).
pub fn set_driver_priority(priority: i32) {
    DRIVER_PRIORITY.store(priority.clamp(0, 99), Ordering::Relaxed);
}

/// First thing in every driver thread: take the configured priority. A refusal (no
/// `CAP_SYS_NICE`, no `LimitRTPRIO`) is logged once and the driver runs normally.
pub(crate) fn enter_driver_thread() {
    let p = DRIVER_PRIORITY.load(Ordering::Relaxed);
    if p == 0 {
        return;
    }
    if let Err(e) = schemas::clock::set_thread_realtime(p) {
        if !PRIORITY_REFUSED.swap(true, Ordering::Relaxed) {
            tracing::warn!(
                "driver threads stay on the normal scheduler: SCHED_FIFO {p} refused ({e}); \
                 grant CAP_SYS_NICE or LimitRTPRIO, or set session.rt_priority = 0"
            );
        }
    }
}

/// Why a driver could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// The local UDP address could not be bound.
    #[error(
        "{device}: cannot bind UDP {addr}: {source}; check that the address belongs to this \
         host and that no other program (another daq?) uses the port"
    )]
    Bind {
        device: String,
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    /// A socket option or operation failed.
    #[error("{device}: socket {what} failed: {source}; check the network configuration")]
    Socket {
        device: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// A request to the device could not be sent.
    #[error(
        "{device}: cannot send to {addr}: {source}; check the address and that the route \
         to the device is up"
    )]
    Send {
        device: String,
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    /// The configuration is inconsistent.
    #[error("{device}: invalid configuration: {msg}; fix the rig file")]
    Config { device: String, msg: String },
    /// The driver thread could not be started.
    #[error("{device}: cannot start the driver thread: {source}; the system is out of resources")]
    Spawn {
        device: String,
        #[source]
        source: std::io::Error,
    },
    /// The driver thread panicked (a bug: please report it with the log).
    #[error("{device}: the driver thread panicked; this is a bug, report it with the log")]
    Panicked { device: String },
}

/// A time span as whole nanoseconds (saturating).
pub(crate) fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}
