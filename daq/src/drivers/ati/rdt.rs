//! ATI Net F/T (and Ethernet Axia) over UDP: the RDT protocol (`ati_ft.md` §1).
//!
//! One thread per sensor. It sends the start request (real-time 0x0002 or buffered
//! 0x0003), receives datagrams of one or more 36-byte big-endian records, stamps each
//! datagram with [`mono_now_ns`] as soon as `recv` returns (before parsing), converts
//! counts to N and N·m with the calibration, and pushes one [`WrenchSample`] per record.
//! It restarts the stream after a stall, sends stop (0x0000) when it ends (also when the
//! handle is dropped or the thread panics), and counts everything in [`AtiStats`].
//!
//! Files by concern: [`codec`] (request, record, datagram, `netftapi2.xml`), [`seq`]
//! (sequence tracker), [`decoder`] (datagram to samples); this file holds the
//! configuration and the transport (socket, handshake, thread).
//!
//! Sequence accounting (§1.10): `d = (seq - last) as i32` (signed wrapping difference).
//! `d ≥ 1` is accepted and `d − 1` records are counted lost; `d = 0` is a duplicate and
//! `d < 0` out of order (late), both dropped, as the ATI/ROS drivers do, so the ring's
//! `rdt_sequence` only grows and `lost` equals exactly the gaps a reader sees. A forward
//! jump larger than the sensor could have produced in the time since the last record
//! (7 kHz × 2 + 64) is taken as a corrupt record, not as loss; a run of
//! [`RESYNC_RUN`] consecutive rejected records that follow each other re-synchronises
//! the tracker (the sensor restarted its stream).

pub mod codec;
pub mod decoder;
pub mod seq;

pub use codec::{
    command, decode_record, encode_request, records, xml_tag, RdtRecord, MAX_RATE_HZ, MAX_RECORDS,
    RDT_HEADER, RECORD_LEN,
};
pub use decoder::RdtDecoder;
pub use seq::{SeqTracker, SeqVerdict, RESYNC_RUN};

// The shared types, also under their old home.
pub use super::{force_unit_to_newton, torque_unit_to_newton_metre};
pub use super::{AtiError, AtiStats, AtiStatsSnapshot, Calibration, CalibrationSource};

use super::{inc, Control, Lifecycle};
use crate::drivers::http;
use crate::drivers::net::{bind_udp, is_timeout, PeerPin};
use crate::drivers::{nanos, DriverError};
use crate::ring::Producer;
use schemas::clock::mono_now_ns;
use schemas::WrenchSample;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::time::Duration;

/// Which start request to send.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StreamMode {
    /// 0x0002: one record per datagram.
    RealTime,
    /// 0x0003: `comrdtbsiz` records per datagram.
    Buffered,
}

/// What "bias" (tare) means for this driver.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BiasMode {
    /// The host averages the next `samples` records and subtracts the mean from every
    /// later one; the sensor is untouched and the offset is visible in [`AtiStats`].
    Host { samples: u32 },
    /// Send RDT 0x0042 (set software bias): the sensor tares itself.
    Sensor,
}

/// Configuration of one Net F/T.
#[derive(Clone, Debug)]
pub struct AtiConfig {
    /// The sensor's RDT address (port 49152 on the real box).
    pub sensor: SocketAddr,
    /// Local address to bind (`0.0.0.0:0` for any interface, ephemeral port).
    pub local: SocketAddr,
    /// The sensor's web server for `/netftapi2.xml`; `None` to run offline.
    pub http: Option<SocketAddr>,
    /// Calibration to use offline, or when the sensor page cannot be read.
    pub calibration: Option<Calibration>,
    pub mode: StreamMode,
    pub bias: BiasMode,
    /// No data for this long → send start again.
    pub stall_timeout: Duration,
    /// `start` fails if no datagram arrives within this time.
    pub first_data_timeout: Duration,
    /// Bound on each step of the HTTP exchange.
    pub http_timeout: Duration,
    /// Requested `SO_RCVBUF` (the socket must absorb bursts while the thread is not
    /// scheduled: 4 MiB holds ~80 s at 800 Hz).
    pub recv_buffer_bytes: usize,
    /// Accept datagrams only from the sensor's exact port (default: the first port the
    /// sensor's IP answers from is pinned, since the notes do not say from which port
    /// the box sends; another port is taken only after `stall_timeout` of silence).
    pub check_source_port: bool,
}

impl AtiConfig {
    /// Defaults for a sensor at `sensor` whose web server is on port 80 of the same IP.
    pub fn new(sensor: SocketAddr) -> Self {
        AtiConfig {
            sensor,
            local: SocketAddr::from(([0, 0, 0, 0], 0)),
            http: Some(SocketAddr::new(sensor.ip(), 80)),
            calibration: None,
            mode: StreamMode::RealTime,
            bias: BiasMode::Host { samples: 100 },
            stall_timeout: Duration::from_millis(500),
            first_data_timeout: Duration::from_secs(2),
            http_timeout: Duration::from_secs(1),
            recv_buffer_bytes: 4 << 20,
            check_source_port: false,
        }
    }
}
/// A running Net F/T driver. Dropping it stops the stream and joins the thread.
pub struct AtiRdt {
    core: Lifecycle,
    local: SocketAddr,
    sensor: SocketAddr,
}

/// The socket with the stream started on it; dropping it sends stop.
struct Streaming {
    sock: UdpSocket,
    sensor: SocketAddr,
}

impl Streaming {
    fn send(&self, command: u16, count: u32) -> std::io::Result<()> {
        self.sock
            .send_to(&encode_request(command, count), self.sensor)
            .map(|_| ())
    }
}

impl Drop for Streaming {
    fn drop(&mut self) {
        // Twice: UDP may lose one, and a stream left running would go on flooding.
        let _ = self.send(command::STOP, 0);
        let _ = self.send(command::STOP, 0);
    }
}

const DEVICE: &str = "ATI Net F/T";

impl AtiRdt {
    /// Reads the calibration, binds, starts the stream and waits for the first
    /// datagram (at most `first_data_timeout`), then hands the socket to the driver
    /// thread, which pushes every record into `out`.
    pub fn start(cfg: AtiConfig, mut out: Producer<WrenchSample>) -> Result<Self, AtiError> {
        let calibration = read_calibration(&cfg)?;
        let config_err = |msg: String| AtiError::Config {
            device: format!("{DEVICE} at {}", cfg.sensor),
            msg,
        };
        calibration.scales().map_err(config_err)?;
        if cfg.stall_timeout.is_zero() || cfg.first_data_timeout.is_zero() {
            return Err(config_err(
                "stall_timeout and first_data_timeout must be positive".into(),
            ));
        }
        let device = format!("{DEVICE} at {}", cfg.sensor);
        let poll =
            (cfg.stall_timeout / 4).clamp(Duration::from_millis(1), Duration::from_millis(50));
        let sock = bind_udp(&device, cfg.local, poll, cfg.recv_buffer_bytes)?;
        let local = sock.local_addr().map_err(|source| DriverError::Socket {
            device: device.clone(),
            what: "local address",
            source,
        })?;
        let stats = Arc::new(AtiStats::default());
        let now = mono_now_ns();
        let mut dec = RdtDecoder::new(&calibration, stats.clone(), now).map_err(config_err)?;
        let stream = Streaming {
            sock,
            sensor: cfg.sensor,
        };
        let start_cmd = match cfg.mode {
            StreamMode::RealTime => command::START_REALTIME,
            StreamMode::Buffered => command::START_BUFFERED,
        };
        // Handshake: retry the start request (UDP may lose it, §1.10 point 4) until a
        // datagram from the sensor arrives or the deadline passes.
        let mut buf = [0u8; RECORD_LEN * MAX_RECORDS + 1];
        let deadline = now + nanos(cfg.first_data_timeout);
        let retry = nanos(Duration::from_millis(100)).min(nanos(cfg.first_data_timeout));
        let mut next_send = now;
        let mut pin = PeerPin::new(
            cfg.sensor.ip(),
            cfg.check_source_port.then_some(cfg.sensor.port()),
            cfg.stall_timeout,
        );
        loop {
            let now = mono_now_ns();
            if now >= deadline {
                return Err(AtiError::NoData {
                    sensor: cfg.sensor,
                    after: cfg.first_data_timeout,
                });
            }
            if now >= next_send {
                stream
                    .send(start_cmd, 0)
                    .map_err(|source| DriverError::Send {
                        device: device.clone(),
                        addr: cfg.sensor,
                        source,
                    })?;
                inc(&stats.starts, 1);
                dec.new_stream(now);
                next_send = now + retry;
            }
            match stream.sock.recv_from(&mut buf) {
                Ok((n, from)) => {
                    let t = mono_now_ns();
                    if pin.accept(from, t) {
                        dec.datagram(&buf[..n], t, &mut out);
                        break;
                    }
                    inc(&stats.foreign, 1);
                }
                Err(e) if is_timeout(&e) => {}
                // ECONNREFUSED: an ICMP "port unreachable" from a previous send.
                Err(_) => inc(&stats.recv_errors, 1),
            }
        }
        let bias_samples = match cfg.bias {
            BiasMode::Host { samples } => samples,
            BiasMode::Sensor => 1,
        };
        let sensor = cfg.sensor;
        let core = Lifecycle::spawn(
            "ati-rdt",
            device,
            stats,
            Arc::new(Control::new(bias_samples)),
            calibration,
            move |stats, control| run(cfg, stream, pin, dec, out, control, stats, start_cmd),
        )?;
        Ok(AtiRdt {
            core,
            local,
            sensor,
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

    /// The local address the driver receives on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Tare on the next records (see [`BiasMode`]); returns at once.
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

    /// Stops the stream (sends stop) and joins the thread.
    pub fn stop(self) -> Result<AtiStatsSnapshot, AtiError> {
        self.core.stop()
    }

    /// The shared lifecycle and the sensor's address (for [`super::AtiDriver`]).
    pub(super) fn into_parts(self) -> (Lifecycle, SocketAddr) {
        (self.core, self.sensor)
    }
}

fn read_calibration(cfg: &AtiConfig) -> Result<Calibration, AtiError> {
    let Some(http_addr) = cfg.http else {
        return cfg.calibration.clone().ok_or_else(|| AtiError::Config {
            device: format!("{DEVICE} at {}", cfg.sensor),
            msg: "no calibration: give either the sensor's HTTP address or counts per \
                  force/torque"
                .into(),
        });
    };
    let fetched =
        http::get(http_addr, "/netftapi2.xml", cfg.http_timeout).and_then(|(code, body)| {
            if code != 200 {
                return Err(format!("HTTP status {code}"));
            }
            let text = String::from_utf8_lossy(&body);
            Calibration::from_netftapi2(&text)
        });
    match (fetched, &cfg.calibration) {
        (Ok(c), _) => Ok(c),
        (Err(reason), Some(offline)) => {
            tracing::warn!(sensor = %cfg.sensor, %reason, "netftapi2.xml unreadable; using the configured calibration");
            Ok(offline.clone())
        }
        (Err(reason), None) => Err(AtiError::HttpCalibration {
            sensor: cfg.sensor,
            http: http_addr,
            reason,
        }),
    }
}

/// The driver thread.
#[allow(clippy::too_many_arguments)]
fn run(
    cfg: AtiConfig,
    stream: Streaming,
    mut pin: PeerPin,
    mut dec: RdtDecoder,
    mut out: Producer<WrenchSample>,
    control: Arc<Control>,
    stats: Arc<AtiStats>,
    start_cmd: u16,
) {
    let mut buf = [0u8; RECORD_LEN * MAX_RECORDS + 1];
    let stall_ns = nanos(cfg.stall_timeout);
    let mut last_data = mono_now_ns();
    let mut last_start = last_data;
    let mut next_report = last_data + 1_000_000_000;
    let mut reported = stats.snapshot();
    let mut stalled = false;
    let mut repins = pin.repins();
    while !control.stopping() {
        // Hot path: recv → stamp → parse → push.
        let now = match stream.sock.recv_from(&mut buf) {
            Ok((n, from)) => {
                let t = mono_now_ns();
                if pin.accept(from, t) {
                    last_data = t;
                    dec.datagram(&buf[..n], t, &mut out);
                } else {
                    inc(&stats.foreign, 1);
                }
                t
            }
            Err(e) => {
                if !is_timeout(&e) {
                    inc(&stats.recv_errors, 1);
                }
                mono_now_ns()
            }
        };
        out.beat(now);
        // Requests from other threads: one atomic load per datagram.
        let req = control.take();
        if req.unbias {
            dec.clear_host_bias();
        }
        if let Some(samples) = req.bias {
            match cfg.bias {
                BiasMode::Host { .. } => dec.start_host_bias(samples),
                BiasMode::Sensor => {
                    if stream.send(command::SET_BIAS, 1).is_ok() {
                        inc(&stats.biases, 1);
                    }
                }
            }
        }
        // Stall: no data for stall_timeout → start again (at most every stall_timeout).
        if now.saturating_sub(last_data) > stall_ns && now.saturating_sub(last_start) > stall_ns {
            stalled = true;
            if stream.send(start_cmd, 0).is_ok() {
                inc(&stats.starts, 1);
                inc(&stats.restarts, 1);
            }
            dec.new_stream(now);
            last_start = now;
        }
        // Once a second, off the hot path: log what changed.
        if now >= next_report {
            next_report = now + 1_000_000_000;
            if pin.repins() > repins {
                repins = pin.repins();
                tracing::warn!(sensor = %cfg.sensor, from = ?pin.peer(),
                    "ATI Net F/T: the pinned sender was silent; now receiving from this port");
            }
            let s = stats.snapshot();
            report(
                &cfg,
                &reported,
                &s,
                now.saturating_sub(last_data),
                &mut stalled,
            );
            reported = s;
        }
    }
    drop(stream); // sends stop
    tracing::info!(sensor = %cfg.sensor, stats = ?stats.snapshot(), "ATI RDT driver stopped");
}

fn report(
    cfg: &AtiConfig,
    a: &AtiStatsSnapshot,
    b: &AtiStatsSnapshot,
    silent_ns: u64,
    stalled: &mut bool,
) {
    let sensor = cfg.sensor;
    if b.restarts > a.restarts {
        tracing::warn!(%sensor, silent_ms = silent_ns / 1_000_000, restarts = b.restarts,
            "ATI Net F/T: no data; start request sent again");
    } else if *stalled && silent_ns < nanos(cfg.stall_timeout) {
        *stalled = false;
        tracing::info!(%sensor, "ATI Net F/T: data flows again");
    }
    if b.lost > a.lost || b.out_of_order > a.out_of_order || b.duplicates > a.duplicates {
        tracing::warn!(%sensor, lost = b.lost - a.lost, out_of_order = b.out_of_order - a.out_of_order,
            duplicates = b.duplicates - a.duplicates, "ATI Net F/T: records lost or reordered in the last second");
    }
    if b.malformed > a.malformed || b.foreign > a.foreign || b.implausible > a.implausible {
        tracing::warn!(%sensor, malformed = b.malformed - a.malformed, foreign = b.foreign - a.foreign,
            implausible = b.implausible - a.implausible, "ATI Net F/T: datagrams dropped in the last second");
    }
    if b.status_changes > a.status_changes {
        tracing::warn!(%sensor, status = format_args!("{:#010x}", b.status), "ATI Net F/T: status word changed");
    }
}
