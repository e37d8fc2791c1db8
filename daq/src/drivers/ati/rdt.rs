//! ATI Net F/T (and Ethernet Axia) over UDP: the RDT protocol (`ati_ft.md` §1).
//!
//! One thread per sensor. It sends the start request (real-time 0x0002 or buffered
//! 0x0003), receives datagrams of one or more 36-byte big-endian records, stamps each
//! datagram with [`mono_now_ns`] as soon as `recv` returns (before parsing), converts
//! counts to N and N·m with the calibration, and pushes one [`WrenchSample`] per record.
//! It restarts the stream after a stall, sends stop (0x0000) when it ends (also when the
//! handle is dropped or the thread panics), and counts everything in [`AtiStats`].
//!
//! Sequence accounting (§1.10): `d = (seq - last) as i32` (signed wrapping difference).
//! `d ≥ 1` is accepted and `d − 1` records are counted lost; `d = 0` is a duplicate and
//! `d < 0` out of order (late), both dropped, as the ATI/ROS drivers do, so the ring's
//! `rdt_sequence` only grows and `lost` equals exactly the gaps a reader sees. A forward
//! jump larger than the sensor could have produced in the time since the last record
//! (7 kHz × 2 + 64) is taken as a corrupt record, not as loss; a run of
//! [`RESYNC_RUN`] consecutive rejected records that follow each other re-synchronises
//! the tracker (the sensor restarted its stream).

use super::net::{bind_udp, is_timeout};
use super::{http, nanos, DriverError};
use crate::ring::Producer;
use schemas::clock::mono_now_ns;
use schemas::WrenchSample;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// RDT request header.
pub const RDT_HEADER: u16 = 0x1234;
/// Size of one RDT record.
pub const RECORD_LEN: usize = 36;
/// Largest datagram expected: 40 records (buffered mode maximum).
pub const MAX_RECORDS: usize = 40;
/// Internal rate of the Net F/T (`ft_sequence` counts at it); no RDT stream is faster.
pub const MAX_RATE_HZ: u64 = 7000;
/// Consecutive, mutually consistent rejected records after which the tracker re-syncs.
pub const RESYNC_RUN: u32 = 4;

/// RDT command codes (`ati_ft.md` §1.3).
pub mod command {
    pub const STOP: u16 = 0x0000;
    pub const START_REALTIME: u16 = 0x0002;
    pub const START_BUFFERED: u16 = 0x0003;
    pub const RESET_LATCH: u16 = 0x0041;
    pub const SET_BIAS: u16 = 0x0042;
}

/// The 8-byte big-endian RDT request.
pub fn encode_request(command: u16, sample_count: u32) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&RDT_HEADER.to_be_bytes());
    b[2..4].copy_from_slice(&command.to_be_bytes());
    b[4..8].copy_from_slice(&sample_count.to_be_bytes());
    b
}

/// One decoded RDT record, still in counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RdtRecord {
    pub rdt_sequence: u32,
    pub ft_sequence: u32,
    pub status: u32,
    /// Fx, Fy, Fz, Tx, Ty, Tz in counts.
    pub counts: [i32; 6],
}

/// Decodes a 36-byte record; `None` if `b` is shorter.
#[inline]
pub fn decode_record(b: &[u8]) -> Option<RdtRecord> {
    let b: &[u8; RECORD_LEN] = b.get(..RECORD_LEN)?.try_into().ok()?;
    let u = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    let mut counts = [0i32; 6];
    for (i, c) in counts.iter_mut().enumerate() {
        *c = u(12 + 4 * i) as i32;
    }
    Some(RdtRecord {
        rdt_sequence: u(0),
        ft_sequence: u(4),
        status: u(8),
        counts,
    })
}

/// The records of one datagram, or `None` if its length is not a positive multiple of
/// 36 bytes (at most [`MAX_RECORDS`]).
// `is_multiple_of` is newer (1.87) than the workspace's declared Rust 1.85.
#[allow(clippy::manual_is_multiple_of)]
pub fn records(datagram: &[u8]) -> Option<impl Iterator<Item = RdtRecord> + '_> {
    let n = datagram.len();
    if n == 0 || n % RECORD_LEN != 0 || n / RECORD_LEN > MAX_RECORDS {
        return None;
    }
    Some(datagram.chunks_exact(RECORD_LEN).filter_map(decode_record))
}

/// Where a [`Calibration`] came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum CalibrationSource {
    /// Read from the sensor's `netftapi2.xml`.
    Sensor,
    /// Given in the configuration (offline, or the sensor page was unreachable).
    Config,
}

/// Counts-per-unit and units of the sensor's active configuration.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Calibration {
    /// `cfgcpf`: counts per force unit.
    pub counts_per_force: f64,
    /// `cfgcpt`: counts per torque unit.
    pub counts_per_torque: f64,
    /// `scfgfu`, e.g. "N", "lbf".
    pub force_unit: String,
    /// `scfgtu`, e.g. "Nm", "Nmm", "lbf-in".
    pub torque_unit: String,
    pub source: CalibrationSource,
}

impl Calibration {
    /// A calibration given by hand (rig file), in N and N·m by default.
    pub fn offline(counts_per_force: f64, counts_per_torque: f64) -> Self {
        Calibration {
            counts_per_force,
            counts_per_torque,
            force_unit: "N".into(),
            torque_unit: "Nm".into(),
            source: CalibrationSource::Config,
        }
    }

    /// Newtons per count and newton-metres per count; checks that everything is usable.
    pub fn scales(&self) -> Result<(f64, f64), String> {
        for (name, v) in [
            ("counts per force", self.counts_per_force),
            ("counts per torque", self.counts_per_torque),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} is {v}; it must be a positive number"));
            }
        }
        let f = force_unit_to_newton(&self.force_unit)
            .ok_or_else(|| format!("unknown force unit {:?}", self.force_unit))?;
        let t = torque_unit_to_newton_metre(&self.torque_unit)
            .ok_or_else(|| format!("unknown torque unit {:?}", self.torque_unit))?;
        Ok((f / self.counts_per_force, t / self.counts_per_torque))
    }

    /// Reads the active configuration's calibration from a `netftapi2.xml` document.
    pub fn from_netftapi2(xml: &str) -> Result<Self, String> {
        let num = |tag: &str| -> Result<f64, String> {
            let t = xml_tag(xml, tag).ok_or_else(|| format!("no <{tag}> element"))?;
            t.parse::<f64>()
                .map_err(|_| format!("<{tag}> is {t:?}, not a number"))
        };
        let cal = Calibration {
            counts_per_force: num("cfgcpf")?,
            counts_per_torque: num("cfgcpt")?,
            force_unit: xml_tag(xml, "scfgfu")
                .ok_or("no <scfgfu> element")?
                .to_owned(),
            torque_unit: xml_tag(xml, "scfgtu")
                .ok_or("no <scfgtu> element")?
                .to_owned(),
            source: CalibrationSource::Sensor,
        };
        cal.scales()?;
        Ok(cal)
    }
}

/// The trimmed text of the first `<tag>...</tag>` in `xml`.
pub fn xml_tag<'a>(xml: &'a str, tag: &str) -> Option<&'a str> {
    let open = format!("<{tag}>");
    let close = format!("</{tag}>");
    let start = xml.find(&open)? + open.len();
    let len = xml[start..].find(&close)?;
    Some(xml[start..start + len].trim())
}

fn unit_key(u: &str) -> String {
    u.chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .collect::<String>()
        .to_ascii_lowercase()
}

/// Newtons per force unit as the Net F/T names them (`scfgfu`).
pub fn force_unit_to_newton(unit: &str) -> Option<f64> {
    Some(match unit_key(unit).as_str() {
        "n" => 1.0,
        "kn" => 1000.0,
        "lbf" | "lb" => 4.448_221_615_260_5,
        "klbf" => 4_448.221_615_260_5,
        "kgf" | "kg" => 9.806_65,
        "gf" | "g" => 0.009_806_65,
        _ => return None,
    })
}

/// Newton-metres per torque unit as the Net F/T names them (`scfgtu`).
pub fn torque_unit_to_newton_metre(unit: &str) -> Option<f64> {
    Some(match unit_key(unit).as_str() {
        "nm" => 1.0,
        "nmm" => 0.001,
        "knm" => 1000.0,
        "lbfin" | "lbin" => 0.112_984_829_027_616_7,
        "lbfft" | "lbft" => 1.355_817_948_331_400_4,
        "kgfcm" | "kgcm" => 0.098_066_5,
        "gfcm" | "gcm" => 0.000_098_066_5,
        _ => return None,
    })
}

/// Which start request to send.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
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
    /// Accept datagrams only from the sensor's exact port too (default: IP only, since
    /// the notes do not say from which port the box sends).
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

/// Counters of one sensor, readable from any thread (all `Relaxed` loads).
#[derive(Debug, Default)]
pub struct AtiStats {
    /// Datagrams accepted from the sensor (any length).
    pub datagrams: AtomicU64,
    /// Records pushed into the ring.
    pub records: AtomicU64,
    /// Records missing from the stream (gaps in `rdt_sequence`).
    pub lost: AtomicU64,
    /// Records with the same `rdt_sequence` as the previous one (dropped).
    pub duplicates: AtomicU64,
    /// Records older than the last accepted one (dropped).
    pub out_of_order: AtomicU64,
    /// Records whose forward jump the sensor could not have produced (dropped).
    pub implausible: AtomicU64,
    /// Times the tracker re-synchronised onto a new sequence.
    pub resyncs: AtomicU64,
    /// Datagrams whose length is not a multiple of 36 bytes (dropped).
    pub malformed: AtomicU64,
    /// Datagrams from another address than the sensor (dropped).
    pub foreign: AtomicU64,
    /// Receive errors other than timeouts.
    pub recv_errors: AtomicU64,
    /// Start requests sent (the first included).
    pub starts: AtomicU64,
    /// Restarts after a stall.
    pub restarts: AtomicU64,
    /// Bias requests carried out.
    pub biases: AtomicU64,
    /// Status word of the latest record.
    pub status: AtomicU32,
    /// Records with a nonzero status word.
    pub status_nonzero: AtomicU64,
    /// Times the status word changed.
    pub status_changes: AtomicU64,
    /// `rdt_sequence` / `ft_sequence` of the latest accepted record.
    pub last_rdt_sequence: AtomicU32,
    pub last_ft_sequence: AtomicU32,
    /// Arrival stamp of the latest accepted datagram, ns monotonic.
    pub last_arrival_ns: AtomicU64,
    /// Host bias currently subtracted (f64 bits), N and N·m.
    pub bias: [AtomicU64; 6],
}

/// A copy of [`AtiStats`] at one moment.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct AtiStatsSnapshot {
    pub datagrams: u64,
    pub records: u64,
    pub lost: u64,
    pub duplicates: u64,
    pub out_of_order: u64,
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
        }
    }
}

#[inline]
fn inc(a: &AtomicU64, n: u64) {
    // Only the driver thread writes: a load + store is enough and cheaper than an RMW.
    a.store(a.load(Ordering::Relaxed).wrapping_add(n), Ordering::Relaxed);
}

/// What the sequence tracker made of one record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Accept it; `lost` records are missing before it.
    Accept {
        lost: u32,
    },
    Duplicate,
    OutOfOrder,
    /// A forward jump larger than the elapsed time allows.
    Implausible,
    /// Accept it as the start of a new sequence (after [`RESYNC_RUN`] rejects).
    Resync,
}

/// `rdt_sequence` bookkeeping (`ati_ft.md` §1.10).
#[derive(Clone, Copy, Debug)]
pub struct SeqTracker {
    last: u32,
    last_t_ns: u64,
    run_seq: u32,
    run: u32,
}

impl SeqTracker {
    /// A tracker for a stream that starts now: the sensor numbers it from 1, so records
    /// missing at its start are counted lost too.
    pub fn new_stream(t_ns: u64) -> Self {
        SeqTracker {
            last: 0,
            last_t_ns: t_ns,
            run_seq: 0,
            run: 0,
        }
    }

    /// Judges `seq` arriving at `t_ns`.
    #[inline]
    pub fn check(&mut self, seq: u32, t_ns: u64) -> SeqVerdict {
        let d = seq.wrapping_sub(self.last) as i32;
        let elapsed = t_ns.saturating_sub(self.last_t_ns);
        // Twice the fastest rate, plus slack for a burst from the socket buffer.
        let plausible = 64 + elapsed / (1_000_000_000 / (2 * MAX_RATE_HZ));
        if d >= 1 && (d as u64) <= plausible {
            self.last = seq;
            self.last_t_ns = t_ns;
            self.run = 0;
            return SeqVerdict::Accept {
                lost: (d - 1) as u32,
            };
        }
        // Rejected: is it part of a consistent run (a restarted stream)?
        if self.run > 0 && seq == self.run_seq.wrapping_add(1) {
            self.run += 1;
        } else {
            self.run = 1;
        }
        self.run_seq = seq;
        if self.run >= RESYNC_RUN {
            self.last = seq;
            self.last_t_ns = t_ns;
            self.run = 0;
            return SeqVerdict::Resync;
        }
        match d {
            0 => SeqVerdict::Duplicate,
            d if d < 0 => SeqVerdict::OutOfOrder,
            _ => SeqVerdict::Implausible,
        }
    }
}

/// Turns datagrams into [`WrenchSample`]s: the part of the driver between `recv` and
/// `push`, public so it can be tested (and measured) without a socket.
pub struct RdtDecoder {
    scale_force: f64,
    scale_torque: f64,
    tracker: SeqTracker,
    bias: [f64; 6],
    bias_sum: [f64; 6],
    bias_n: u32,
    bias_target: u32,
    last_status: u32,
    stats: Arc<AtiStats>,
}

impl RdtDecoder {
    pub fn new(cal: &Calibration, stats: Arc<AtiStats>, t_ns: u64) -> Result<Self, String> {
        let (scale_force, scale_torque) = cal.scales()?;
        Ok(RdtDecoder {
            scale_force,
            scale_torque,
            tracker: SeqTracker::new_stream(t_ns),
            bias: [0.0; 6],
            bias_sum: [0.0; 6],
            bias_n: 0,
            bias_target: 0,
            last_status: 0,
            stats,
        })
    }

    /// A new stream was requested at `t_ns` (its sequence restarts at 1).
    pub fn new_stream(&mut self, t_ns: u64) {
        self.tracker = SeqTracker::new_stream(t_ns);
    }

    /// Averages the next `samples` records into the host bias.
    pub fn start_host_bias(&mut self, samples: u32) {
        self.bias_sum = [0.0; 6];
        self.bias_n = 0;
        self.bias_target = samples.max(1);
    }

    /// The bias currently subtracted.
    pub fn bias(&self) -> [f64; 6] {
        self.bias
    }

    /// Handles one datagram that arrived at `t_ns` from the sensor; returns the number
    /// of samples pushed. Never allocates, never panics on any input.
    // Six axes in parallel arrays (counts, scale, bias, sums): indexing is clearer.
    #[allow(clippy::needless_range_loop)]
    #[inline]
    pub fn datagram(&mut self, buf: &[u8], t_ns: u64, out: &mut Producer<WrenchSample>) -> u32 {
        let s = &*self.stats;
        inc(&s.datagrams, 1);
        let Some(recs) = records(buf) else {
            inc(&s.malformed, 1);
            return 0;
        };
        let mut pushed = 0;
        for (i, r) in recs.enumerate() {
            match self.tracker.check(r.rdt_sequence, t_ns) {
                SeqVerdict::Accept { lost } => inc(&s.lost, lost as u64),
                SeqVerdict::Resync => inc(&s.resyncs, 1),
                SeqVerdict::Duplicate => {
                    inc(&s.duplicates, 1);
                    continue;
                }
                SeqVerdict::OutOfOrder => {
                    inc(&s.out_of_order, 1);
                    continue;
                }
                SeqVerdict::Implausible => {
                    inc(&s.implausible, 1);
                    continue;
                }
            }
            let mut v = [0.0f64; 6];
            for k in 0..6 {
                let scale = if k < 3 {
                    self.scale_force
                } else {
                    self.scale_torque
                };
                v[k] = r.counts[k] as f64 * scale;
            }
            if self.bias_target > 0 {
                for k in 0..6 {
                    self.bias_sum[k] += v[k];
                }
                self.bias_n += 1;
                if self.bias_n >= self.bias_target {
                    for k in 0..6 {
                        self.bias[k] = self.bias_sum[k] / self.bias_n as f64;
                        s.bias[k].store(self.bias[k].to_bits(), Ordering::Relaxed);
                    }
                    self.bias_target = 0;
                    inc(&s.biases, 1);
                }
            }
            let sample = WrenchSample {
                t_mono_ns: t_ns,
                force: [
                    v[0] - self.bias[0],
                    v[1] - self.bias[1],
                    v[2] - self.bias[2],
                ],
                torque: [
                    v[3] - self.bias[3],
                    v[4] - self.bias[4],
                    v[5] - self.bias[5],
                ],
                rdt_sequence: r.rdt_sequence,
                ft_sequence: r.ft_sequence,
                status: r.status,
                index_in_datagram: i as u32,
            };
            out.push(&sample);
            pushed += 1;
            if r.status != self.last_status {
                self.last_status = r.status;
                inc(&s.status_changes, 1);
                s.status.store(r.status, Ordering::Relaxed);
            }
            if r.status != 0 {
                inc(&s.status_nonzero, 1);
            }
            s.last_rdt_sequence.store(r.rdt_sequence, Ordering::Relaxed);
            s.last_ft_sequence.store(r.ft_sequence, Ordering::Relaxed);
        }
        if pushed > 0 {
            inc(&s.records, pushed as u64);
            s.last_arrival_ns.store(t_ns, Ordering::Relaxed);
        }
        pushed
    }
}

/// Commands from the handle into the thread (bits of one atomic).
const REQ_BIAS: u32 = 1;
const REQ_UNBIAS: u32 = 2;

struct Control {
    stop: AtomicBool,
    requests: AtomicU32,
}

/// A running Net F/T driver. Dropping it stops the stream and joins the thread.
pub struct AtiRdt {
    stats: Arc<AtiStats>,
    control: Arc<Control>,
    calibration: Calibration,
    local: SocketAddr,
    thread: Option<JoinHandle<()>>,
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
    pub fn start(cfg: AtiConfig, mut out: Producer<WrenchSample>) -> Result<Self, DriverError> {
        let calibration = read_calibration(&cfg)?;
        let config_err = |msg: String| DriverError::Config {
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
        loop {
            let now = mono_now_ns();
            if now >= deadline {
                return Err(DriverError::NoData {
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
                    if accepts(&cfg, from) {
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
        let control = Arc::new(Control {
            stop: AtomicBool::new(false),
            requests: AtomicU32::new(0),
        });
        let th = {
            let control = control.clone();
            let stats = stats.clone();
            let cfg = cfg.clone();
            std::thread::Builder::new()
                .name("ati-rdt".into())
                .spawn(move || {
                    super::enter_driver_thread();
                    run(cfg, stream, dec, out, control, stats, start_cmd)
                })
                .map_err(|source| DriverError::Spawn {
                    device: device.clone(),
                    source,
                })?
        };
        Ok(AtiRdt {
            stats,
            control,
            calibration,
            local,
            thread: Some(th),
            sensor: cfg.sensor,
        })
    }

    /// Live counters.
    pub fn stats(&self) -> &Arc<AtiStats> {
        &self.stats
    }

    /// The calibration in use (for the recording's metadata).
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The local address the driver receives on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Tare on the next records (see [`BiasMode`]); returns at once.
    pub fn request_bias(&self) {
        self.control.requests.fetch_or(REQ_BIAS, Ordering::Release);
    }

    /// Stop subtracting a host bias.
    pub fn clear_bias(&self) {
        self.control
            .requests
            .fetch_or(REQ_UNBIAS, Ordering::Release);
    }

    /// True while the driver thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the stream (sends stop) and joins the thread.
    pub fn stop(mut self) -> Result<AtiStatsSnapshot, DriverError> {
        self.shutdown()?;
        Ok(self.stats.snapshot())
    }

    fn shutdown(&mut self) -> Result<(), DriverError> {
        self.control.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| DriverError::Panicked {
                device: format!("{DEVICE} at {}", self.sensor),
            })?;
        }
        Ok(())
    }
}

impl Drop for AtiRdt {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

fn accepts(cfg: &AtiConfig, from: SocketAddr) -> bool {
    from.ip() == cfg.sensor.ip() && (!cfg.check_source_port || from.port() == cfg.sensor.port())
}

fn read_calibration(cfg: &AtiConfig) -> Result<Calibration, DriverError> {
    let Some(http_addr) = cfg.http else {
        return cfg.calibration.clone().ok_or_else(|| DriverError::Config {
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
        (Err(reason), None) => Err(DriverError::Calibration {
            sensor: cfg.sensor,
            http: http_addr,
            reason,
        }),
    }
}

/// The driver thread.
fn run(
    cfg: AtiConfig,
    stream: Streaming,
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
    while !control.stop.load(Ordering::Relaxed) {
        // Hot path: recv → stamp → parse → push.
        let now = match stream.sock.recv_from(&mut buf) {
            Ok((n, from)) => {
                let t = mono_now_ns();
                if accepts(&cfg, from) {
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
        if control.requests.load(Ordering::Relaxed) != 0 {
            let req = control.requests.swap(0, Ordering::Acquire);
            if req & REQ_UNBIAS != 0 {
                dec.bias = [0.0; 6];
                for b in &stats.bias {
                    b.store(0f64.to_bits(), Ordering::Relaxed);
                }
            }
            if req & REQ_BIAS != 0 {
                match cfg.bias {
                    BiasMode::Host { samples } => dec.start_host_bias(samples),
                    BiasMode::Sensor => {
                        if stream.send(command::SET_BIAS, 1).is_ok() {
                            inc(&stats.biases, 1);
                        }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(seq: u32, counts: [i32; 6], status: u32) -> [u8; RECORD_LEN] {
        let mut b = [0u8; RECORD_LEN];
        b[0..4].copy_from_slice(&seq.to_be_bytes());
        b[4..8].copy_from_slice(&(seq * 8).to_be_bytes());
        b[8..12].copy_from_slice(&status.to_be_bytes());
        for i in 0..6 {
            b[12 + 4 * i..16 + 4 * i].copy_from_slice(&counts[i].to_be_bytes());
        }
        b
    }

    #[test]
    fn request_bytes_match_the_notes() {
        assert_eq!(
            encode_request(command::START_REALTIME, 0),
            [0x12, 0x34, 0, 2, 0, 0, 0, 0]
        );
        assert_eq!(
            encode_request(command::STOP, 0),
            [0x12, 0x34, 0, 0, 0, 0, 0, 0]
        );
        assert_eq!(
            encode_request(command::SET_BIAS, 0x0102_0304),
            [0x12, 0x34, 0, 0x42, 1, 2, 3, 4]
        );
    }

    #[test]
    fn decodes_a_hand_made_record() {
        let bytes: [u8; 36] = [
            0, 0, 0, 7, // rdt_sequence 7
            0, 0, 1, 0, // ft_sequence 256
            0x80, 0x02, 0, 0, // status
            0, 0, 0, 1, // Fx 1
            0xff, 0xff, 0xff, 0xff, // Fy -1
            0, 0x0f, 0x42, 0x40, // Fz 1_000_000
            0x80, 0, 0, 0, // Tx i32::MIN
            0x7f, 0xff, 0xff, 0xff, // Ty i32::MAX
            0, 0, 0, 0, // Tz 0
        ];
        let r = decode_record(&bytes).unwrap();
        assert_eq!(r.rdt_sequence, 7);
        assert_eq!(r.ft_sequence, 256);
        assert_eq!(r.status, 0x8002_0000);
        assert_eq!(r.counts, [1, -1, 1_000_000, i32::MIN, i32::MAX, 0]);
        assert!(decode_record(&bytes[..35]).is_none());
    }

    #[test]
    fn datagram_lengths() {
        let one = rec(1, [0; 6], 0);
        assert_eq!(records(&one).unwrap().count(), 1);
        let many: Vec<u8> = (1..=40).flat_map(|s| rec(s, [0; 6], 0)).collect();
        assert_eq!(records(&many).unwrap().count(), 40);
        let too_many: Vec<u8> = (1..=41).flat_map(|s| rec(s, [0; 6], 0)).collect();
        assert!(records(&too_many).is_none());
        for n in [0usize, 1, 8, 35, 37, 71, 73] {
            assert!(records(&vec![0u8; n]).is_none(), "len {n}");
        }
    }

    #[test]
    fn sequence_accounting() {
        let t0 = 1_000_000_000;
        let ms = 1_000_000;
        let mut t = SeqTracker::new_stream(t0);
        assert_eq!(t.check(1, t0 + ms), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(2, t0 + 2 * ms), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(5, t0 + 3 * ms), SeqVerdict::Accept { lost: 2 });
        assert_eq!(t.check(5, t0 + 3 * ms), SeqVerdict::Duplicate);
        assert_eq!(t.check(4, t0 + 3 * ms), SeqVerdict::OutOfOrder);
        assert_eq!(t.check(6, t0 + 4 * ms), SeqVerdict::Accept { lost: 0 });
        // Random garbage far ahead within a millisecond: not loss.
        assert_eq!(t.check(6 + 1_000_000, t0 + 5 * ms), SeqVerdict::Implausible);
        assert_eq!(t.check(7, t0 + 5 * ms), SeqVerdict::Accept { lost: 0 });
        // A long silence makes a long gap plausible: 10 s at 7 kHz.
        assert_eq!(
            t.check(7 + 70_001, t0 + 10_005 * ms),
            SeqVerdict::Accept { lost: 70_000 }
        );
    }

    #[test]
    fn sequence_wraps_and_resyncs() {
        let mut t = SeqTracker::new_stream(0);
        t.last = u32::MAX - 1;
        assert_eq!(t.check(u32::MAX, 1000), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(0, 2000), SeqVerdict::Accept { lost: 0 });
        assert_eq!(t.check(10, 3000), SeqVerdict::Accept { lost: 9 });
        // The sensor restarts its stream (someone sent start): 1, 2, 3, 4 are "old".
        for s in 1..RESYNC_RUN {
            assert_eq!(t.check(s, 4000), SeqVerdict::OutOfOrder);
        }
        assert_eq!(t.check(RESYNC_RUN, 4000), SeqVerdict::Resync);
        assert_eq!(
            t.check(RESYNC_RUN + 1, 5000),
            SeqVerdict::Accept { lost: 0 }
        );
    }

    #[test]
    fn decoder_scales_biases_and_counts() {
        let cal = Calibration {
            counts_per_force: 1000.0,
            counts_per_torque: 100_000.0,
            force_unit: "N".into(),
            torque_unit: "Nmm".into(),
            source: CalibrationSource::Config,
        };
        let stats = Arc::new(AtiStats::default());
        let mut dec = RdtDecoder::new(&cal, stats.clone(), 0).unwrap();
        let mut p = Producer::<WrenchSample>::heap(64).unwrap();
        let mut r = p.handle().reader(crate::ring::Start::Oldest);
        let c = [1500, -2000, 0, 100_000, 0, -50_000];
        let mut dg = Vec::new();
        dg.extend_from_slice(&rec(1, c, 0));
        dg.extend_from_slice(&rec(3, c, 0x8001_0000));
        assert_eq!(dec.datagram(&dg, 42, &mut p), 2);
        let a = r.try_next().unwrap().sample;
        assert_eq!(a.t_mono_ns, 42);
        assert_eq!(a.force, [1.5, -2.0, 0.0]);
        assert!((a.torque[0] - 0.001).abs() < 1e-15);
        assert!((a.torque[2] + 0.0005).abs() < 1e-15);
        let b = r.try_next().unwrap().sample;
        assert_eq!(
            (b.rdt_sequence, b.index_in_datagram, b.status),
            (3, 1, 0x8001_0000)
        );
        assert_eq!(b.ft_sequence, 24);
        let s = stats.snapshot();
        assert_eq!(
            (s.lost, s.records, s.status_nonzero, s.status_changes),
            (1, 2, 1, 1)
        );
        // Malformed lengths are counted, nothing is pushed.
        assert_eq!(dec.datagram(&dg[..40], 43, &mut p), 0);
        assert_eq!(dec.datagram(&[], 43, &mut p), 0);
        assert_eq!(stats.snapshot().malformed, 2);
        // Host bias over two records.
        dec.start_host_bias(2);
        dec.datagram(&rec(4, c, 0), 44, &mut p);
        dec.datagram(&rec(5, c, 0), 45, &mut p);
        dec.datagram(&rec(6, c, 0), 46, &mut p);
        let last = r.latest().unwrap();
        assert_eq!(last.force, [0.0; 3]);
        assert_eq!(stats.snapshot().bias[0], 1.5);
    }

    #[test]
    fn calibration_from_xml() {
        let xml = "<?xml version=\"1.0\"?><netft><cfgcpf>1000000</cfgcpf><cfgcpt> 1000 </cfgcpt>\
                   <scfgfu>lbf</scfgfu><scfgtu>lbf-in</scfgtu></netft>";
        let c = Calibration::from_netftapi2(xml).unwrap();
        assert_eq!(c.counts_per_force, 1e6);
        assert_eq!(c.counts_per_torque, 1e3);
        let (f, t) = c.scales().unwrap();
        assert!((f - 4.448_221_615_260_5e-6).abs() < 1e-18);
        assert!((t - 0.112_984_829_027_616_7e-3).abs() < 1e-15);
        assert!(Calibration::from_netftapi2("<netft></netft>").is_err());
        assert!(Calibration::from_netftapi2(&xml.replace("lbf-in", "furlong")).is_err());
        assert!(Calibration::from_netftapi2(&xml.replace("1000000", "0")).is_err());
        assert!(Calibration::from_netftapi2(&xml.replace("1000000", "many")).is_err());
        assert_eq!(torque_unit_to_newton_metre("N-m"), Some(1.0));
        assert_eq!(force_unit_to_newton("Klbf"), Some(4_448.221_615_260_5));
    }

    #[test]
    fn garbage_never_panics() {
        let stats = Arc::new(AtiStats::default());
        let mut dec = RdtDecoder::new(&Calibration::offline(1e6, 1e6), stats.clone(), 0).unwrap();
        let mut p = Producer::<WrenchSample>::heap(64).unwrap();
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut buf = [0u8; 1500];
        for i in 0..20_000u64 {
            let n = (i as usize * 7) % 1500;
            for b in &mut buf[..n] {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                *b = x as u8;
            }
            dec.datagram(&buf[..n], i * 1000, &mut p);
        }
        let s = stats.snapshot();
        assert_eq!(s.datagrams, 20_000);
        assert!(s.malformed > 19_000);
    }
}
