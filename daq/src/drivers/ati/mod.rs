//! ATI F/T sensors, whatever the transport: the part the three drivers share.
//!
//! - [`rdt`]: Net F/T (and Ethernet Axia) over UDP, the RDT protocol.
//! - [`can`]: the NETCANOEM board over CAN (SocketCAN, or cannelloni over UDP).
//! - [`serial`]: the stand-alone F/T controller's ASCII protocol over RS-232.
//!
//! Each transport is a sans-io codec (pure parsing and encoding, no threads) and a thin
//! driver thread around it. What they share lives here: one counter set
//! ([`AtiStats`], a superset of what each transport counts; the recorder and the monitor
//! read it), one error type ([`AtiError`]), the host tare ([`Tare`]), the requests from
//! other threads ([`Control`]: bias, clear bias, stop), the thread lifecycle
//! ([`Lifecycle`]: start, `is_running`, stop and join, also on drop) and the one handle
//! the rig holds whatever the transport ([`AtiDriver`]).
//!
//! Hot paths (receive → stamp → parse → push) neither allocate, lock nor log: counters
//! are atomics written by the driver thread only, requests are one atomic load.

pub mod calibration;
pub mod can;
pub mod rdt;
pub mod serial;

pub use calibration::{
    force_unit_to_newton, torque_unit_to_newton_metre, Calibration, CalibrationSource,
};

use super::DriverError;
use crate::ring::Producer;
use schemas::WrenchSample;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Counters of one sensor, readable from any thread (all `Relaxed` loads). Only the
/// driver thread writes them. Every transport fills the common ones (`records`,
/// `malformed`, `foreign`, `recv_errors`, `restarts`, `biases`, `status`,
/// `status_nonzero`, `last_arrival_ns`, `bias`); the others are 0 where a transport has
/// no such thing.
#[derive(Debug, Default)]
pub struct AtiStats {
    /// RDT: datagrams accepted from the sensor (any length).
    pub datagrams: AtomicU64,
    /// Samples pushed into the ring (records, CAN readings, ASCII lines).
    pub records: AtomicU64,
    /// Samples the device did not deliver: RDT records missing from the stream (gaps in
    /// `rdt_sequence`), CAN polls left unanswered (= `timeouts`); serial has no way to
    /// tell.
    pub lost: AtomicU64,
    /// RDT: records with the same `rdt_sequence` as the previous one (dropped).
    pub duplicates: AtomicU64,
    /// RDT: records older than the last accepted one that were not missing or are too
    /// old to place (dropped).
    pub out_of_order: AtomicU64,
    /// RDT: records that arrived after a later one, within the tracker's window, and
    /// were kept (pushed in arrival order, stamped on arrival; no longer counted lost).
    pub late: AtomicU64,
    /// RDT: records whose forward jump the sensor could not have produced (dropped).
    pub implausible: AtomicU64,
    /// RDT: times the tracker re-synchronised onto a new sequence.
    pub resyncs: AtomicU64,
    /// Input that does not parse: RDT datagrams whose length is not a multiple of 36
    /// bytes, CAN gauge replies of the wrong length or order, serial lines that are not
    /// records (dropped).
    pub malformed: AtomicU64,
    /// Input from elsewhere: RDT datagrams from another address, CAN frames of other ids
    /// or opcodes, cannelloni datagrams from another peer (dropped).
    pub foreign: AtomicU64,
    /// Receive errors other than timeouts.
    pub recv_errors: AtomicU64,
    /// RDT: start requests sent (the first included).
    pub starts: AtomicU64,
    /// Restarts after a stall (RDT, serial).
    pub restarts: AtomicU64,
    /// Bias requests carried out (tares completed, or RDT sensor biases sent).
    pub biases: AtomicU64,
    /// Status word of the latest sample (RDT status, CAN status, serial error field).
    pub status: AtomicU32,
    /// Samples with a nonzero status word.
    pub status_nonzero: AtomicU64,
    /// RDT: times the status word changed.
    pub status_changes: AtomicU64,
    /// RDT: `rdt_sequence` / `ft_sequence` of the latest accepted record.
    pub last_rdt_sequence: AtomicU32,
    pub last_ft_sequence: AtomicU32,
    /// Arrival stamp of the latest sample, ns monotonic.
    pub last_arrival_ns: AtomicU64,
    /// Host bias currently subtracted (f64 bits), N and N·m.
    pub bias: [AtomicU64; 6],
    /// CAN: gauge requests sent.
    pub requests: AtomicU64,
    /// CAN: samples pushed (the CAN driver's name for `records`, kept equal to it).
    pub samples: AtomicU64,
    /// CAN: polls whose two replies did not both come within the reply timeout.
    pub timeouts: AtomicU64,
    /// CAN: requests that could not be sent.
    pub send_errors: AtomicU64,
    /// Serial: lines that were not chatter (blank, `QS` echo, prompt).
    pub lines: AtomicU64,
    /// Serial: lines longer than the line buffer (also counted malformed).
    pub overlong: AtomicU64,
    /// Serial: records whose error field was not 0 (= `status_nonzero`).
    pub errors_reported: AtomicU64,
    /// Serial: bytes read.
    pub bytes: AtomicU64,
}

/// A copy of [`AtiStats`] at one moment.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct AtiStatsSnapshot {
    pub datagrams: u64,
    pub records: u64,
    pub lost: u64,
    pub duplicates: u64,
    pub out_of_order: u64,
    pub late: u64,
    pub implausible: u64,
    pub resyncs: u64,
    pub malformed: u64,
    pub foreign: u64,
    pub recv_errors: u64,
    pub starts: u64,
    pub restarts: u64,
    pub biases: u64,
    pub status: u32,
    pub status_nonzero: u64,
    pub status_changes: u64,
    pub last_rdt_sequence: u32,
    pub last_ft_sequence: u32,
    pub last_arrival_ns: u64,
    pub bias: [f64; 6],
    pub requests: u64,
    pub samples: u64,
    pub timeouts: u64,
    pub send_errors: u64,
    pub lines: u64,
    pub overlong: u64,
    pub errors_reported: u64,
    pub bytes: u64,
}

impl AtiStats {
    pub fn snapshot(&self) -> AtiStatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        AtiStatsSnapshot {
            datagrams: g(&self.datagrams),
            records: g(&self.records),
            lost: g(&self.lost),
            duplicates: g(&self.duplicates),
            out_of_order: g(&self.out_of_order),
            late: g(&self.late),
            implausible: g(&self.implausible),
            resyncs: g(&self.resyncs),
            malformed: g(&self.malformed),
            foreign: g(&self.foreign),
            recv_errors: g(&self.recv_errors),
            starts: g(&self.starts),
            restarts: g(&self.restarts),
            biases: g(&self.biases),
            status: self.status.load(Ordering::Relaxed),
            status_nonzero: g(&self.status_nonzero),
            status_changes: g(&self.status_changes),
            last_rdt_sequence: self.last_rdt_sequence.load(Ordering::Relaxed),
            last_ft_sequence: self.last_ft_sequence.load(Ordering::Relaxed),
            last_arrival_ns: g(&self.last_arrival_ns),
            bias: std::array::from_fn(|i| f64::from_bits(g(&self.bias[i]))),
            requests: g(&self.requests),
            samples: g(&self.samples),
            timeouts: g(&self.timeouts),
            send_errors: g(&self.send_errors),
            lines: g(&self.lines),
            overlong: g(&self.overlong),
            errors_reported: g(&self.errors_reported),
            bytes: g(&self.bytes),
        }
    }

    /// Publishes the host bias now subtracted (N, N·m).
    pub(crate) fn set_bias(&self, bias: &[f64; 6]) {
        for (a, b) in self.bias.iter().zip(bias) {
            a.store(b.to_bits(), Ordering::Relaxed);
        }
    }

    /// The bookkeeping of one sample pushed into the ring, common to every transport.
    #[inline]
    pub(crate) fn sample_pushed(&self, status: u32, t_ns: u64) {
        inc(&self.records, 1);
        self.status.store(status, Ordering::Relaxed);
        if status != 0 {
            inc(&self.status_nonzero, 1);
        }
        self.last_arrival_ns.store(t_ns, Ordering::Relaxed);
    }
}

#[inline]
pub(crate) fn inc(a: &AtomicU64, n: u64) {
    // Only the driver thread writes: a load + store is enough and cheaper than an RMW.
    a.store(a.load(Ordering::Relaxed).wrapping_add(n), Ordering::Relaxed);
}

/// The host tare: averages the next `samples` 6-vectors into a bias and subtracts it
/// from every later one (and from the one that completes it). The vectors are in
/// whatever space the transport tares in: N and N·m (RDT, serial) or gauge counts
/// (CAN, where the matrix is applied after the tare).
#[derive(Clone, Copy, Debug, Default)]
pub struct Tare {
    bias: [f64; 6],
    sum: [f64; 6],
    n: u32,
    target: u32,
}

impl Tare {
    /// Averages the next `samples` vectors (at least 1) into the bias.
    pub fn start(&mut self, samples: u32) {
        self.sum = [0.0; 6];
        self.n = 0;
        self.target = samples.max(1);
    }

    /// Stops subtracting (and abandons an average in progress).
    pub fn clear(&mut self) {
        self.bias = [0.0; 6];
        self.target = 0;
    }

    /// The bias now subtracted.
    pub fn bias(&self) -> [f64; 6] {
        self.bias
    }

    /// Adds `v` to an average in progress; true when this vector completed it (the new
    /// bias is then in place).
    #[inline]
    pub fn accumulate(&mut self, v: &[f64; 6]) -> bool {
        if self.target == 0 {
            return false;
        }
        for (s, x) in self.sum.iter_mut().zip(v) {
            *s += x;
        }
        self.n += 1;
        if self.n < self.target {
            return false;
        }
        for k in 0..6 {
            self.bias[k] = self.sum[k] / self.n as f64;
        }
        self.target = 0;
        true
    }

    /// `v − bias`.
    #[inline]
    pub fn subtract(&self, v: &[f64; 6]) -> [f64; 6] {
        std::array::from_fn(|k| v[k] - self.bias[k])
    }

    /// [`Tare::accumulate`] then [`Tare::subtract`]: the tared vector, and whether it
    /// completed a bias.
    #[inline]
    pub fn apply(&mut self, v: &[f64; 6]) -> ([f64; 6], bool) {
        let done = self.accumulate(v);
        (self.subtract(v), done)
    }
}

/// Commands from the handle into the thread (bits of one atomic).
const REQ_BIAS: u32 = 1;
const REQ_UNBIAS: u32 = 2;

/// What other threads ask of a driver thread: one atomic load per loop when nothing is
/// asked.
#[derive(Debug)]
pub struct Control {
    stop: AtomicBool,
    requests: AtomicU32,
    bias_samples: AtomicU32,
}

/// Requests taken by the driver thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Requests {
    /// Stop subtracting the host bias.
    pub unbias: bool,
    /// Tare over this many samples.
    pub bias: Option<u32>,
}

impl Control {
    /// `bias_samples`: how many samples a [`Control::request_bias`] without a count
    /// averages.
    pub fn new(bias_samples: u32) -> Control {
        Control {
            stop: AtomicBool::new(false),
            requests: AtomicU32::new(0),
            bias_samples: AtomicU32::new(bias_samples.max(1)),
        }
    }

    /// Tare over `samples` (or the configured count); returns at once.
    pub fn request_bias(&self, samples: Option<u32>) {
        if let Some(n) = samples {
            self.bias_samples.store(n.max(1), Ordering::Relaxed);
        }
        self.requests.fetch_or(REQ_BIAS, Ordering::Release);
    }

    /// Stop subtracting a host bias.
    pub fn clear_bias(&self) {
        self.requests.fetch_or(REQ_UNBIAS, Ordering::Release);
    }

    /// True once the thread should end.
    #[inline]
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// Takes the pending requests (driver thread).
    #[inline]
    pub fn take(&self) -> Requests {
        if self.requests.load(Ordering::Relaxed) == 0 {
            return Requests::default();
        }
        let r = self.requests.swap(0, Ordering::Acquire);
        Requests {
            unbias: r & REQ_UNBIAS != 0,
            bias: (r & REQ_BIAS != 0).then(|| self.bias_samples.load(Ordering::Relaxed)),
        }
    }
}

/// A driver thread and what it shares with its handle. Dropping it stops and joins the
/// thread (whose exit tells the device to stop streaming).
pub struct Lifecycle {
    device: String,
    stats: Arc<AtiStats>,
    control: Arc<Control>,
    calibration: Calibration,
    thread: Option<JoinHandle<()>>,
}

impl Lifecycle {
    /// Spawns the driver thread `name` running `body` (which takes the configured
    /// real-time priority first). `device` names the sensor in errors.
    pub fn spawn(
        name: &str,
        device: String,
        stats: Arc<AtiStats>,
        control: Arc<Control>,
        calibration: Calibration,
        body: impl FnOnce(Arc<AtiStats>, Arc<Control>) + Send + 'static,
    ) -> Result<Lifecycle, AtiError> {
        let thread = {
            let (stats, control) = (stats.clone(), control.clone());
            std::thread::Builder::new()
                .name(name.into())
                .spawn(move || {
                    super::enter_driver_thread();
                    body(stats, control)
                })
                .map_err(|source| AtiError::Spawn {
                    device: device.clone(),
                    source,
                })?
        };
        Ok(Lifecycle {
            device,
            stats,
            control,
            calibration,
            thread: Some(thread),
        })
    }

    pub fn stats(&self) -> &Arc<AtiStats> {
        &self.stats
    }

    pub fn control(&self) -> &Control {
        &self.control
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The sensor as errors name it.
    pub fn device(&self) -> &str {
        &self.device
    }

    /// True while the driver thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the thread and waits for it; the final counters.
    pub fn stop(mut self) -> Result<AtiStatsSnapshot, AtiError> {
        self.join()?;
        Ok(self.stats.snapshot())
    }

    fn join(&mut self) -> Result<(), AtiError> {
        self.control.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| AtiError::Panicked {
                device: self.device.clone(),
            })?;
        }
        Ok(())
    }
}

impl Drop for Lifecycle {
    fn drop(&mut self) {
        let _ = self.join();
    }
}

/// Why an ATI driver could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum AtiError {
    /// A UDP socket (RDT, cannelloni) could not be bound, set up or sent on.
    #[error(transparent)]
    Net(#[from] DriverError),
    /// RDT: the calibration page could not be read and none was configured.
    #[error(
        "ATI Net F/T at {sensor}: cannot read the calibration from http://{http}/netftapi2.xml \
         ({reason}); check the sensor's web server address, or give counts_per_force, \
         counts_per_torque and units in the rig file to run offline"
    )]
    HttpCalibration {
        sensor: SocketAddr,
        http: SocketAddr,
        reason: String,
    },
    /// RDT: the sensor accepted the start request but sent nothing.
    #[error(
        "ATI Net F/T at {sensor}: no data for {after:?} after start; check the address, that \
         RDT is enabled (comrdte) and that UDP 49152 is not filtered"
    )]
    NoData { sensor: SocketAddr, after: Duration },
    /// CAN: the SocketCAN interface could not be opened.
    #[error(
        "ATI CAN on {interface}: cannot open the SocketCAN interface: {source}; check that it \
         exists (`ip link show {interface}`), that the adapter's kernel module and can_raw are \
         loaded, and bring it up with `ip link set {interface} up type can bitrate 1000000`"
    )]
    CanOpen {
        interface: String,
        #[source]
        source: std::io::Error,
    },
    /// CAN: a send or receive failed during start-up.
    #[error("ATI CAN on {device}: {what} failed: {source}; check the bus wiring, termination and bitrate")]
    CanBus {
        device: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// CAN: the board did not answer a start-up request.
    #[error(
        "ATI CAN on {device}: no answer to {what} (base id 0x{base_id:02X}) within {timeout:?}; \
         check that the sensor is powered, the base id (DIP/EEPROM setting) and the bitrate"
    )]
    NoAnswer {
        device: String,
        what: &'static str,
        base_id: u8,
        timeout: Duration,
    },
    /// CAN: the calibration read from the board (or given) is unusable.
    #[error("ATI CAN on {device}: bad calibration: {msg}; check the active calibration index or give the calibration in the rig file")]
    CanCalibration { device: String, msg: String },
    /// Serial: the port could not be opened.
    #[error(
        "ATI serial on {port}: cannot open the port: {reason}; check the device path \
         (`ls /dev/ttyUSB* /dev/ttyS*`), that the adapter is plugged in and that this user \
         may open it (group dialout)"
    )]
    SerialOpen { port: String, reason: String },
    /// Serial: a read or write failed during start-up.
    #[error("ATI serial on {port}: {what} failed: {source}; check the cable and the baud rate")]
    SerialIo {
        port: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// Serial: no record after `QS`.
    #[error(
        "ATI serial on {port}: no F/T record within {after:?} of `QS`; check the baud rate \
         (the controller's `CB` setting), the cable (null-modem?) and that the controller is on"
    )]
    SerialNoData { port: String, after: Duration },
    /// The configuration is inconsistent (`device` names the transport and sensor).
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

/// Which transport to start, with its configuration.
#[derive(Clone, Debug)]
pub enum TransportConfig {
    Rdt(rdt::AtiConfig),
    Can(can::AtiCanConfig),
    Serial(serial::AtiSerialConfig),
}

/// A running ATI driver, whatever the transport: what the rig holds. Dropping it stops
/// the stream and joins the thread.
pub struct AtiDriver {
    core: Lifecycle,
    endpoint: String,
}

impl AtiDriver {
    /// Starts the transport `cfg` names, pushing every sample into `out`.
    pub fn start(cfg: TransportConfig, out: Producer<WrenchSample>) -> Result<Self, AtiError> {
        Ok(match cfg {
            TransportConfig::Rdt(c) => rdt::AtiRdt::start(c, out)?.into(),
            TransportConfig::Can(c) => can::AtiCan::start(c, out)?.into(),
            TransportConfig::Serial(c) => serial::AtiSerial::start(c, out)?.into(),
        })
    }

    /// Live counters.
    pub fn stats(&self) -> &Arc<AtiStats> {
        self.core.stats()
    }

    /// The calibration in use (for the recording's metadata).
    pub fn calibration(&self) -> &Calibration {
        self.core.calibration()
    }

    /// Where the sensor is: its RDT address, CAN interface and base id, or serial port.
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// Tare on the next samples (the configured count, or the sensor's own bias for
    /// RDT `BiasMode::Sensor`); returns at once.
    pub fn request_bias(&self) {
        self.core.control().request_bias(None);
    }

    /// Stop subtracting a host bias.
    pub fn clear_bias(&self) {
        self.core.control().clear_bias();
    }

    /// True while the driver thread runs.
    pub fn is_running(&self) -> bool {
        self.core.is_running()
    }

    /// Stops the stream and joins the thread.
    pub fn stop(self) -> Result<AtiStatsSnapshot, AtiError> {
        self.core.stop()
    }
}

impl From<rdt::AtiRdt> for AtiDriver {
    fn from(d: rdt::AtiRdt) -> Self {
        let (core, sensor) = d.into_parts();
        AtiDriver {
            core,
            endpoint: sensor.to_string(),
        }
    }
}

impl From<can::AtiCan> for AtiDriver {
    fn from(d: can::AtiCan) -> Self {
        let (core, endpoint) = d.into_parts();
        AtiDriver { core, endpoint }
    }
}

impl From<serial::AtiSerial> for AtiDriver {
    fn from(d: serial::AtiSerial) -> Self {
        let (core, endpoint) = d.into_parts();
        AtiDriver { core, endpoint }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tare_averages_then_subtracts() {
        let mut t = Tare::default();
        assert_eq!(t.apply(&[1.0; 6]), ([1.0; 6], false));
        t.start(2);
        assert!(!t.accumulate(&[10.0, 20.0, 30.0, 40.0, 50.0, 60.0]));
        let (v, done) = t.apply(&[30.0, 40.0, 50.0, 60.0, 70.0, 80.0]);
        assert!(done);
        assert_eq!(t.bias(), [20.0, 30.0, 40.0, 50.0, 60.0, 70.0]);
        assert_eq!(v, [10.0; 6]);
        t.clear();
        assert_eq!(t.bias(), [0.0; 6]);
    }

    #[test]
    fn control_requests_are_taken_once() {
        let c = Control::new(100);
        assert_eq!(c.take(), Requests::default());
        c.request_bias(None);
        c.clear_bias();
        assert_eq!(
            c.take(),
            Requests {
                unbias: true,
                bias: Some(100)
            }
        );
        assert_eq!(c.take(), Requests::default());
        c.request_bias(Some(5));
        assert_eq!(c.take().bias, Some(5));
        assert!(!c.stopping());
    }
}
