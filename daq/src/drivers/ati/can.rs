//! ATI F/T over CAN: the NETCANOEM / "F/T CAN OEM" board protocol (`ati_ft.md` §2.1),
//! through SocketCAN.
//!
//! The board sends **raw strain gauges**; the host does the maths:
//! `wrench = C · (sg − bias)`, forces divided by counts-per-force and torques by
//! counts-per-torque, then converted from the calibration's units to N and N·m.
//!
//! - CAN ids are 11-bit: `(base_id << 4) | opcode`, base id ≤ 0x7F; replies use the
//!   same base with their own opcode. All fields are **big-endian**.
//! - Read gauges: request opcode 0x0 with no data; two replies: opcode 0x0 (DLC 8:
//!   u16 status, i16 sg0, sg2, sg4) then opcode 0x1 (DLC 6: i16 sg1, sg3, sg5). The
//!   gauge order is interleaved (TRI, griloHBG and KIT's newer driver agree; §2.1).
//! - Read matrix row r: opcode 0x2 with one byte r (0..5 = Fx..Tz); three replies,
//!   opcodes 0x2, 0x3, 0x4, two big-endian f32 each.
//! - Serial number 0x5 (8 ASCII bytes), set active calibration 0x6 (echo), counts per
//!   unit 0x7 (u32 cpf, u32 cpt), unit codes 0x8 (force, torque), firmware 0xF.
//!
//! At start the driver optionally selects the active calibration, then reads serial
//! number, firmware, counts per unit, units and the 6×6 matrix over CAN (or takes a
//! calibration from the rig file), and hands the bus to its thread, which polls the
//! gauges at `poll_hz`: request → both replies (each stamped on arrival; the sample
//! takes the stamp of the frame that completes it) → maths → push. The board is
//! request/response, so the rate is the poll rate; a reply that does not come within
//! `reply_timeout` is counted and the next poll goes out on schedule.
//!
//! Deviation from the notes: the notes give torque unit codes only as "1 = lbf-in …
//! 3 = N·m … 6 = kN·m"; codes 2, 4 and 5 are taken as lbf-ft, N·mm and kgf·cm, the
//! order of ATI's calibration-file torque units. Check them on hardware.

use crate::ring::Producer;
use schemas::clock::mono_now_ns;
use schemas::WrenchSample;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Opcodes of the NETCANOEM protocol.
pub mod opcode {
    pub const READ_SG: u8 = 0x0;
    pub const SG_SECOND: u8 = 0x1;
    pub const READ_MATRIX: u8 = 0x2;
    pub const MATRIX_2: u8 = 0x3;
    pub const MATRIX_3: u8 = 0x4;
    pub const SERIAL: u8 = 0x5;
    pub const SET_CALIBRATION: u8 = 0x6;
    pub const COUNTS: u8 = 0x7;
    pub const UNITS: u8 = 0x8;
    pub const ADC: u8 = 0x9;
    pub const RESET: u8 = 0xC;
    pub const SET_BASE: u8 = 0xD;
    pub const SET_BAUD: u8 = 0xE;
    pub const FIRMWARE: u8 = 0xF;
}

/// Status bit: CAN bus error (the board's own view).
pub const STATUS_CAN_BUS_ERROR: u16 = 0x4000;
/// Status bit: any error.
pub const STATUS_ANY_ERROR: u16 = 0x8000;

/// One classic CAN frame: an 11-bit id and up to 8 data bytes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Frame {
    pub id: u16,
    pub len: u8,
    pub data: [u8; 8],
}

impl Frame {
    pub fn new(id: u16, data: &[u8]) -> Frame {
        let mut d = [0u8; 8];
        let n = data.len().min(8);
        d[..n].copy_from_slice(&data[..n]);
        Frame {
            id,
            len: n as u8,
            data: d,
        }
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }
}

/// The CAN id of `opcode` for a board at `base_id`.
pub fn can_id(base_id: u8, opcode: u8) -> u16 {
    ((base_id as u16 & 0x7F) << 4) | (opcode as u16 & 0xF)
}

/// What the driver needs of a CAN bus: SocketCAN in the lab, a scripted board in tests.
pub trait CanBus: Send + 'static {
    fn send(&mut self, frame: &Frame) -> std::io::Result<()>;
    /// The next frame, or `None` after `timeout` without one.
    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<Frame>>;
}

/// Why the CAN driver could not start.
#[derive(Debug, thiserror::Error)]
pub enum AtiCanError {
    #[error(
        "ATI CAN on {interface}: cannot open the SocketCAN interface: {source}; check that it \
         exists (`ip link show {interface}`), that the adapter's kernel module and can_raw are \
         loaded, and bring it up with `ip link set {interface} up type can bitrate 1000000`"
    )]
    Open {
        interface: String,
        #[source]
        source: std::io::Error,
    },
    #[error("ATI CAN on {device}: {what} failed: {source}; check the bus wiring, termination and bitrate")]
    Bus {
        device: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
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
    #[error("ATI CAN on {device}: bad calibration: {msg}; check the active calibration index or give the calibration in the rig file")]
    Calibration { device: String, msg: String },
    #[error("ATI CAN on {device}: invalid configuration: {msg}; fix the rig file")]
    Config { device: String, msg: String },
    #[error("ATI CAN on {device}: cannot start the driver thread: {source}; the system is out of resources")]
    Spawn {
        device: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "ATI CAN on {device}: the driver thread panicked; this is a bug, report it with the log"
    )]
    Panicked { device: String },
}

/// The board's calibration, as read over CAN (or given in the rig file).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CanCalibration {
    /// Rows Fx, Fy, Fz, Tx, Ty, Tz; columns gauges 0..5.
    pub matrix: [[f32; 6]; 6],
    pub counts_per_force: u32,
    pub counts_per_torque: u32,
    /// ATI force unit code: 1 lbf, 2 N, 3 klbf, 4 kN, 5 kgf, 6 gf.
    pub force_unit: u8,
    /// ATI torque unit code: 1 lbf·in, 2 lbf·ft, 3 N·m, 4 N·mm, 5 kgf·cm, 6 kN·m.
    pub torque_unit: u8,
    /// Serial number, as the board reports it (empty when given offline).
    pub serial: String,
    /// Firmware (major, minor, build); zeros when given offline.
    pub firmware: (u8, u8, u16),
}

/// N per unit of an ATI force unit code.
pub fn force_unit_newton(code: u8) -> Option<f64> {
    Some(match code {
        1 => 4.448_221_615_260_5,
        2 => 1.0,
        3 => 4_448.221_615_260_5,
        4 => 1_000.0,
        5 => 9.806_65,
        6 => 0.009_806_65,
        _ => return None,
    })
}

/// N·m per unit of an ATI torque unit code.
pub fn torque_unit_newton_metre(code: u8) -> Option<f64> {
    Some(match code {
        1 => 0.112_984_829_027_616_7,
        2 => 1.355_817_948_331_400_4,
        3 => 1.0,
        4 => 0.001,
        5 => 0.098_066_5,
        6 => 1_000.0,
        _ => return None,
    })
}

impl CanCalibration {
    /// Per-row factors from `C·g` to N (rows 0..2) and N·m (rows 3..5).
    pub fn row_scales(&self) -> Result<[f64; 6], String> {
        if self.counts_per_force == 0 || self.counts_per_torque == 0 {
            return Err(format!(
                "counts per force {} / per torque {} must be positive",
                self.counts_per_force, self.counts_per_torque
            ));
        }
        let f = force_unit_newton(self.force_unit)
            .ok_or_else(|| format!("unknown force unit code {}", self.force_unit))?;
        let t = torque_unit_newton_metre(self.torque_unit)
            .ok_or_else(|| format!("unknown torque unit code {}", self.torque_unit))?;
        if self.matrix.iter().flatten().any(|v| !v.is_finite()) {
            return Err("the matrix holds a non-finite value".into());
        }
        if self.matrix.iter().all(|r| r.iter().all(|&v| v == 0.0)) {
            return Err("the matrix is all zeros (no calibration in this slot?)".into());
        }
        let sf = f / self.counts_per_force as f64;
        let st = t / self.counts_per_torque as f64;
        Ok([sf, sf, sf, st, st, st])
    }
}

/// Joins the two reply frames of a gauge read into one gauge vector.
#[derive(Clone, Copy, Debug, Default)]
pub struct GaugeAssembler {
    first: Option<(u16, [i16; 3])>,
}

/// What one frame did to a [`GaugeAssembler`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Assembled {
    /// The first half; waiting for the second.
    Half,
    /// A complete reading: status and gauges 0..5 in order.
    Gauges { status: u16, sg: [i16; 6] },
    /// Wrong length, or a second half without a first.
    Malformed,
    /// Not a gauge reply (another opcode).
    Other,
}

fn be16(d: &[u8], i: usize) -> i16 {
    i16::from_be_bytes([d[i], d[i + 1]])
}

impl GaugeAssembler {
    /// Drops a pending first half (a new request is going out).
    pub fn reset(&mut self) {
        self.first = None;
    }

    /// Feeds one reply frame of opcode `op`.
    #[inline]
    pub fn feed(&mut self, op: u8, data: &[u8]) -> Assembled {
        match op {
            opcode::READ_SG => {
                if data.len() != 8 {
                    self.first = None;
                    return Assembled::Malformed;
                }
                let status = u16::from_be_bytes([data[0], data[1]]);
                self.first = Some((status, [be16(data, 2), be16(data, 4), be16(data, 6)]));
                Assembled::Half
            }
            opcode::SG_SECOND => {
                let Some((status, [g0, g2, g4])) = self.first.take() else {
                    return Assembled::Malformed;
                };
                if data.len() != 6 {
                    return Assembled::Malformed;
                }
                let (g1, g3, g5) = (be16(data, 0), be16(data, 2), be16(data, 4));
                Assembled::Gauges {
                    status,
                    sg: [g0, g1, g2, g3, g4, g5],
                }
            }
            _ => Assembled::Other,
        }
    }
}

/// Gauges to wrench with the calibration and a host bias (in gauge counts).
#[derive(Clone, Debug)]
pub struct GaugeConverter {
    m: [[f64; 6]; 6],
    bias: [f64; 6],
    bias_sum: [f64; 6],
    bias_n: u32,
    bias_target: u32,
}

impl GaugeConverter {
    pub fn new(cal: &CanCalibration) -> Result<Self, String> {
        let s = cal.row_scales()?;
        let mut m = [[0.0; 6]; 6];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = cal.matrix[i][j] as f64 * s[i];
            }
        }
        Ok(GaugeConverter {
            m,
            bias: [0.0; 6],
            bias_sum: [0.0; 6],
            bias_n: 0,
            bias_target: 0,
        })
    }

    /// Averages the next `samples` gauge vectors into the bias.
    pub fn start_bias(&mut self, samples: u32) {
        self.bias_sum = [0.0; 6];
        self.bias_n = 0;
        self.bias_target = samples.max(1);
    }

    pub fn clear_bias(&mut self) {
        self.bias = [0.0; 6];
        self.bias_target = 0;
    }

    /// The gauge bias now subtracted.
    pub fn bias(&self) -> [f64; 6] {
        self.bias
    }

    /// Returns true when a bias average was completed by this reading.
    #[inline]
    fn accumulate(&mut self, sg: &[i16; 6]) -> bool {
        if self.bias_target == 0 {
            return false;
        }
        for (s, &g) in self.bias_sum.iter_mut().zip(sg) {
            *s += g as f64;
        }
        self.bias_n += 1;
        if self.bias_n < self.bias_target {
            return false;
        }
        for k in 0..6 {
            self.bias[k] = self.bias_sum[k] / self.bias_n as f64;
        }
        self.bias_target = 0;
        true
    }

    /// `[Fx, Fy, Fz, Tx, Ty, Tz]` in N and N·m.
    #[inline]
    pub fn wrench(&self, sg: &[i16; 6]) -> [f64; 6] {
        let mut g = [0.0f64; 6];
        for k in 0..6 {
            g[k] = sg[k] as f64 - self.bias[k];
        }
        let mut w = [0.0f64; 6];
        for (i, row) in self.m.iter().enumerate() {
            w[i] = row.iter().zip(&g).map(|(a, b)| a * b).sum();
        }
        w
    }
}

/// Configuration of one CAN F/T board.
#[derive(Clone, Debug)]
pub struct AtiCanConfig {
    /// SocketCAN interface, e.g. `can0`.
    pub interface: String,
    /// The board's base id (0..=0x7F): 0x7F is the factory default in griloHBG's
    /// driver, 0x20 in KIT's.
    pub base_id: u8,
    /// Gauge polls per second.
    pub poll_hz: f64,
    /// Select this calibration (0..15) before reading it; `None` keeps the active one.
    pub calibration_index: Option<u8>,
    /// Use this calibration instead of reading it over CAN.
    pub calibration: Option<CanCalibration>,
    /// How long to wait for a reply.
    pub reply_timeout: Duration,
    /// Average this many readings into a host bias at start (0 = no bias).
    pub bias_samples_at_start: u32,
}

impl AtiCanConfig {
    pub fn new(interface: impl Into<String>, base_id: u8) -> Self {
        AtiCanConfig {
            interface: interface.into(),
            base_id,
            poll_hz: 1000.0,
            calibration_index: None,
            calibration: None,
            reply_timeout: Duration::from_millis(20),
            bias_samples_at_start: 0,
        }
    }
}

/// Live counters of a CAN F/T driver (only its thread writes them).
#[derive(Debug, Default)]
pub struct AtiCanStats {
    pub requests: AtomicU64,
    pub samples: AtomicU64,
    /// Polls whose two replies did not both come within the reply timeout.
    pub timeouts: AtomicU64,
    /// Gauge replies of the wrong length or out of order.
    pub malformed: AtomicU64,
    /// Frames from other ids (another board, or other opcodes).
    pub foreign: AtomicU64,
    pub send_errors: AtomicU64,
    pub recv_errors: AtomicU64,
    /// Samples whose status word was not 0.
    pub status_nonzero: AtomicU64,
    pub status: AtomicU32,
    pub biases: AtomicU64,
    pub last_arrival_ns: AtomicU64,
}

impl AtiCanStats {
    pub fn snapshot(&self) -> AtiCanStatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        AtiCanStatsSnapshot {
            requests: g(&self.requests),
            samples: g(&self.samples),
            timeouts: g(&self.timeouts),
            malformed: g(&self.malformed),
            foreign: g(&self.foreign),
            send_errors: g(&self.send_errors),
            recv_errors: g(&self.recv_errors),
            status_nonzero: g(&self.status_nonzero),
            status: self.status.load(Ordering::Relaxed),
            biases: g(&self.biases),
            last_arrival_ns: g(&self.last_arrival_ns),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct AtiCanStatsSnapshot {
    pub requests: u64,
    pub samples: u64,
    pub timeouts: u64,
    pub malformed: u64,
    pub foreign: u64,
    pub send_errors: u64,
    pub recv_errors: u64,
    pub status_nonzero: u64,
    pub status: u32,
    pub biases: u64,
    pub last_arrival_ns: u64,
}

#[inline]
fn inc(a: &AtomicU64, n: u64) {
    a.store(a.load(Ordering::Relaxed).wrapping_add(n), Ordering::Relaxed);
}

/// Sends `req` and collects the replies with opcodes `ops` (in any order), retrying
/// the request up to three times. Start-up only.
fn transact<B: CanBus>(
    bus: &mut B,
    device: &str,
    base: u8,
    req: Frame,
    ops: &[u8],
    what: &'static str,
    timeout: Duration,
) -> Result<Vec<[u8; 8]>, AtiCanError> {
    let bus_err = |what, source| AtiCanError::Bus {
        device: device.to_string(),
        what,
        source,
    };
    for _ in 0..3 {
        bus.send(&req).map_err(|e| bus_err("send", e))?;
        let mut got: Vec<Option<[u8; 8]>> = vec![None; ops.len()];
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let now = std::time::Instant::now();
            if now >= deadline {
                break;
            }
            let Some(f) = bus
                .recv(deadline - now)
                .map_err(|e| bus_err("receive", e))?
            else {
                break;
            };
            if f.id >> 4 != base as u16 {
                continue;
            }
            let op = (f.id & 0xF) as u8;
            if let Some(k) = ops.iter().position(|&o| o == op) {
                got[k] = Some(f.data);
                if got.iter().all(Option::is_some) {
                    return Ok(got.into_iter().map(|g| g.unwrap_or_default()).collect());
                }
            }
        }
    }
    Err(AtiCanError::NoAnswer {
        device: device.to_string(),
        what,
        base_id: base,
        timeout: timeout * 3,
    })
}

/// Reads the active calibration (after selecting `index`, if given) over the bus.
pub fn read_calibration<B: CanBus>(
    bus: &mut B,
    device: &str,
    base: u8,
    index: Option<u8>,
    timeout: Duration,
) -> Result<CanCalibration, AtiCanError> {
    let t = timeout.max(Duration::from_millis(50));
    let id = |op| can_id(base, op);
    if let Some(i) = index {
        if i > 15 {
            return Err(AtiCanError::Config {
                device: device.into(),
                msg: format!("calibration index {i} is not in 0..=15"),
            });
        }
        let r = transact(
            bus,
            device,
            base,
            Frame::new(id(opcode::SET_CALIBRATION), &[i]),
            &[opcode::SET_CALIBRATION],
            "set active calibration",
            t,
        )?;
        if r[0][0] != i {
            return Err(AtiCanError::Calibration {
                device: device.into(),
                msg: format!("asked for calibration {i}, the board echoed {}", r[0][0]),
            });
        }
    }
    let r = transact(
        bus,
        device,
        base,
        Frame::new(id(opcode::SERIAL), &[]),
        &[opcode::SERIAL],
        "read serial number",
        t,
    )?;
    let serial = String::from_utf8_lossy(&r[0])
        .trim_end_matches(['\0', ' '])
        .to_string();
    let r = transact(
        bus,
        device,
        base,
        Frame::new(id(opcode::FIRMWARE), &[]),
        &[opcode::FIRMWARE],
        "read firmware version",
        t,
    )?;
    let firmware = (r[0][0], r[0][1], u16::from_be_bytes([r[0][2], r[0][3]]));
    let r = transact(
        bus,
        device,
        base,
        Frame::new(id(opcode::COUNTS), &[]),
        &[opcode::COUNTS],
        "read counts per unit",
        t,
    )?;
    let cpf = u32::from_be_bytes([r[0][0], r[0][1], r[0][2], r[0][3]]);
    let cpt = u32::from_be_bytes([r[0][4], r[0][5], r[0][6], r[0][7]]);
    let r = transact(
        bus,
        device,
        base,
        Frame::new(id(opcode::UNITS), &[]),
        &[opcode::UNITS],
        "read unit codes",
        t,
    )?;
    let (force_unit, torque_unit) = (r[0][0], r[0][1]);
    let mut matrix = [[0f32; 6]; 6];
    for (row, m) in matrix.iter_mut().enumerate() {
        let r = transact(
            bus,
            device,
            base,
            Frame::new(id(opcode::READ_MATRIX), &[row as u8]),
            &[opcode::READ_MATRIX, opcode::MATRIX_2, opcode::MATRIX_3],
            "read calibration matrix",
            t,
        )?;
        for (k, d) in r.iter().enumerate() {
            m[2 * k] = f32::from_be_bytes([d[0], d[1], d[2], d[3]]);
            m[2 * k + 1] = f32::from_be_bytes([d[4], d[5], d[6], d[7]]);
        }
    }
    let cal = CanCalibration {
        matrix,
        counts_per_force: cpf,
        counts_per_torque: cpt,
        force_unit,
        torque_unit,
        serial,
        firmware,
    };
    cal.row_scales().map_err(|msg| AtiCanError::Calibration {
        device: device.into(),
        msg,
    })?;
    Ok(cal)
}

/// SocketCAN as a [`CanBus`], with kernel filters for the board's 16 ids.
pub struct SocketCanBus {
    sock: socketcan::CanSocket,
    timeout: Duration,
}

impl SocketCanBus {
    /// Opens `interface` and accepts only standard frames of `base_id`.
    pub fn open(interface: &str, base_id: u8) -> Result<Self, AtiCanError> {
        use socketcan::{Socket, SocketOptions};
        let open_err = |source| AtiCanError::Open {
            interface: interface.to_string(),
            source,
        };
        let sock = socketcan::CanSocket::open(interface).map_err(open_err)?;
        // id & mask == filter id: the base id in bits 4..10, any opcode.
        let f = socketcan::CanFilter::new((base_id as u32 & 0x7F) << 4, 0x7F0);
        sock.set_filters(&[f]).map_err(open_err)?;
        let timeout = Duration::from_millis(20);
        sock.set_read_timeout(timeout).map_err(open_err)?;
        Ok(SocketCanBus { sock, timeout })
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &Frame) -> std::io::Result<()> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let id = StandardId::new(frame.id).ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "CAN id above 0x7FF")
        })?;
        let f = socketcan::CanFrame::new(id, frame.data()).ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "CAN data above 8 bytes")
        })?;
        self.sock.write_frame(&f)
    }

    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<Frame>> {
        use socketcan::{EmbeddedFrame, Frame as _, Socket};
        if timeout != self.timeout {
            self.sock
                .set_read_timeout(timeout.max(Duration::from_micros(100)))?;
            self.timeout = timeout;
        }
        match self.sock.read_frame() {
            Ok(f) => {
                if f.is_extended() || f.is_remote_frame() || f.is_error_frame() {
                    // Filtered by the kernel in practice; mark as foreign (id 0xFFFF).
                    return Ok(Some(Frame {
                        id: 0xFFFF,
                        ..Frame::default()
                    }));
                }
                Ok(Some(Frame::new(f.raw_id() as u16, f.data())))
            }
            Err(e) if super::net::is_timeout(&e) => Ok(None),
            Err(e) => Err(e),
        }
    }
}

const REQ_BIAS: u32 = 1;
const REQ_UNBIAS: u32 = 2;

struct Control {
    stop: AtomicBool,
    requests: AtomicU32,
    bias_samples: AtomicU32,
}

/// A running CAN F/T driver. Dropping it stops and joins the thread.
pub struct AtiCan {
    device: String,
    stats: Arc<AtiCanStats>,
    control: Arc<Control>,
    calibration: CanCalibration,
    thread: Option<JoinHandle<()>>,
}

impl AtiCan {
    /// Opens the SocketCAN interface and starts (see [`AtiCan::start_on`]).
    pub fn start(cfg: AtiCanConfig, out: Producer<WrenchSample>) -> Result<Self, AtiCanError> {
        check_config(&cfg)?;
        let bus = SocketCanBus::open(&cfg.interface, cfg.base_id)?;
        Self::start_on(bus, cfg, out)
    }

    /// Reads (or takes) the calibration over `bus` and starts the polling thread.
    pub fn start_on<B: CanBus>(
        mut bus: B,
        cfg: AtiCanConfig,
        out: Producer<WrenchSample>,
    ) -> Result<Self, AtiCanError> {
        check_config(&cfg)?;
        let device = format!("{} (base 0x{:02X})", cfg.interface, cfg.base_id);
        let calibration = match &cfg.calibration {
            Some(c) => c.clone(),
            None => read_calibration(
                &mut bus,
                &device,
                cfg.base_id,
                cfg.calibration_index,
                cfg.reply_timeout,
            )?,
        };
        let mut conv =
            GaugeConverter::new(&calibration).map_err(|msg| AtiCanError::Calibration {
                device: device.clone(),
                msg,
            })?;
        if cfg.bias_samples_at_start > 0 {
            conv.start_bias(cfg.bias_samples_at_start);
        }
        let stats = Arc::new(AtiCanStats::default());
        let control = Arc::new(Control {
            stop: AtomicBool::new(false),
            requests: AtomicU32::new(0),
            bias_samples: AtomicU32::new(100),
        });
        out.beat(mono_now_ns());
        let thread = {
            let (stats, control) = (stats.clone(), control.clone());
            std::thread::Builder::new()
                .name("ati-can".into())
                .spawn(move || {
                    super::enter_driver_thread();
                    run(bus, cfg, conv, out, stats, control)
                })
                .map_err(|source| AtiCanError::Spawn {
                    device: device.clone(),
                    source,
                })?
        };
        Ok(AtiCan {
            device,
            stats,
            control,
            calibration,
            thread: Some(thread),
        })
    }

    pub fn stats(&self) -> &Arc<AtiCanStats> {
        &self.stats
    }

    /// The calibration in use (for the recording's metadata).
    pub fn calibration(&self) -> &CanCalibration {
        &self.calibration
    }

    /// Averages the next `samples` readings into a host bias (tare); returns at once.
    pub fn request_bias(&self, samples: u32) {
        self.control
            .bias_samples
            .store(samples.max(1), Ordering::Relaxed);
        self.control.requests.fetch_or(REQ_BIAS, Ordering::Release);
    }

    pub fn clear_bias(&self) {
        self.control
            .requests
            .fetch_or(REQ_UNBIAS, Ordering::Release);
    }

    /// Stops the thread and waits for it.
    pub fn stop(mut self) -> Result<AtiCanStatsSnapshot, AtiCanError> {
        self.join()?;
        Ok(self.stats.snapshot())
    }

    fn join(&mut self) -> Result<(), AtiCanError> {
        self.control.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| AtiCanError::Panicked {
                device: self.device.clone(),
            })?;
        }
        Ok(())
    }
}

impl Drop for AtiCan {
    fn drop(&mut self) {
        let _ = self.join();
    }
}

fn check_config(cfg: &AtiCanConfig) -> Result<(), AtiCanError> {
    let bad = |msg: String| AtiCanError::Config {
        device: cfg.interface.clone(),
        msg,
    };
    if cfg.base_id > 0x7F {
        return Err(bad(format!("base id 0x{:X} is above 0x7F", cfg.base_id)));
    }
    if !(cfg.poll_hz.is_finite() && cfg.poll_hz > 0.0 && cfg.poll_hz <= 10_000.0) {
        return Err(bad(format!("poll_hz {} is not in (0, 10000]", cfg.poll_hz)));
    }
    if cfg.reply_timeout.is_zero() {
        return Err(bad("reply_timeout must be positive".into()));
    }
    if cfg.interface.is_empty() || cfg.interface.len() > 15 {
        return Err(bad(format!(
            "interface name {:?} must have 1 to 15 characters",
            cfg.interface
        )));
    }
    Ok(())
}

fn run<B: CanBus>(
    mut bus: B,
    cfg: AtiCanConfig,
    mut conv: GaugeConverter,
    mut out: Producer<WrenchSample>,
    stats: Arc<AtiCanStats>,
    control: Arc<Control>,
) {
    let s = &*stats;
    let period = super::nanos(Duration::from_secs_f64(1.0 / cfg.poll_hz));
    let reply_ns = super::nanos(cfg.reply_timeout).min(period.max(1_000_000));
    let req = Frame::new(can_id(cfg.base_id, opcode::READ_SG), &[]);
    let mut asm = GaugeAssembler::default();
    let mut next = mono_now_ns();
    while !control.stop.load(Ordering::Acquire) {
        let reqs = control.requests.swap(0, Ordering::Acquire);
        if reqs & REQ_UNBIAS != 0 {
            conv.clear_bias();
        }
        if reqs & REQ_BIAS != 0 {
            conv.start_bias(control.bias_samples.load(Ordering::Relaxed));
        }
        let t_req = mono_now_ns();
        out.beat(t_req);
        asm.reset();
        inc(&s.requests, 1);
        if bus.send(&req).is_err() {
            inc(&s.send_errors, 1);
        }
        let deadline = t_req + reply_ns;
        let mut done = false;
        while !done {
            let now = mono_now_ns();
            if now >= deadline {
                break;
            }
            let f = match bus.recv(Duration::from_nanos(deadline - now)) {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(_) => {
                    inc(&s.recv_errors, 1);
                    break;
                }
            };
            let t = mono_now_ns();
            if f.id >> 4 != cfg.base_id as u16 {
                inc(&s.foreign, 1);
                continue;
            }
            match asm.feed((f.id & 0xF) as u8, f.data()) {
                Assembled::Half => {}
                Assembled::Other => inc(&s.foreign, 1),
                Assembled::Malformed => inc(&s.malformed, 1),
                Assembled::Gauges { status, sg } => {
                    if conv.accumulate(&sg) {
                        inc(&s.biases, 1);
                    }
                    let w = conv.wrench(&sg);
                    out.push(&WrenchSample {
                        t_mono_ns: t,
                        force: [w[0], w[1], w[2]],
                        torque: [w[3], w[4], w[5]],
                        rdt_sequence: 0,
                        ft_sequence: 0,
                        status: status as u32,
                        index_in_datagram: 0,
                    });
                    inc(&s.samples, 1);
                    s.status.store(status as u32, Ordering::Relaxed);
                    if status != 0 {
                        inc(&s.status_nonzero, 1);
                    }
                    s.last_arrival_ns.store(t, Ordering::Relaxed);
                    done = true;
                }
            }
        }
        if !done {
            inc(&s.timeouts, 1);
        }
        next += period;
        let now = mono_now_ns();
        if next + 4 * period < now {
            // Far behind (a stall): start the schedule again rather than burst.
            next = now;
        } else if next > now {
            std::thread::sleep(Duration::from_nanos(next - now));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_and_frames() {
        assert_eq!(can_id(0x7F, opcode::READ_SG), 0x7F0);
        assert_eq!(can_id(0x20, opcode::SG_SECOND), 0x201);
        assert_eq!(can_id(0x20, opcode::FIRMWARE), 0x20F);
        let f = Frame::new(0x123, &[1, 2, 3]);
        assert_eq!(f.data(), &[1, 2, 3]);
        assert_eq!(Frame::new(1, &[0; 12]).len, 8);
    }

    #[test]
    fn gauge_frames_are_interleaved_big_endian() {
        let mut a = GaugeAssembler::default();
        // status 0x8001, sg0 = 1, sg2 = -2, sg4 = 0x1234
        let f0 = [0x80, 0x01, 0x00, 0x01, 0xFF, 0xFE, 0x12, 0x34];
        // sg1 = 256, sg3 = -32768, sg5 = 32767
        let f1 = [0x01, 0x00, 0x80, 0x00, 0x7F, 0xFF];
        assert_eq!(a.feed(0, &f0), Assembled::Half);
        assert_eq!(
            a.feed(1, &f1),
            Assembled::Gauges {
                status: 0x8001,
                sg: [1, 256, -2, -32768, 0x1234, 32767]
            }
        );
        // A second half alone, a short first half, a long second half.
        assert_eq!(a.feed(1, &f1), Assembled::Malformed);
        assert_eq!(a.feed(0, &f0[..7]), Assembled::Malformed);
        assert_eq!(a.feed(1, &f1), Assembled::Malformed);
        assert_eq!(a.feed(0, &f0), Assembled::Half);
        assert_eq!(a.feed(1, &[0; 8]), Assembled::Malformed);
        assert_eq!(a.feed(7, &[0; 8]), Assembled::Other);
    }

    fn cal() -> CanCalibration {
        let mut m = [[0f32; 6]; 6];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 2.0;
            row[(i + 1) % 6] = -0.5;
        }
        CanCalibration {
            matrix: m,
            counts_per_force: 100,
            counts_per_torque: 1000,
            force_unit: 2,
            torque_unit: 3,
            serial: "FT12345".into(),
            firmware: (1, 2, 3),
        }
    }

    #[test]
    fn maths_by_hand() {
        let c = GaugeConverter::new(&cal()).unwrap();
        let sg = [100, 200, -300, 400, 1000, -2000];
        let w = c.wrench(&sg);
        // Fx = (2·100 − 0.5·200) / 100 = 1.0; Fz = (2·(−300) − 0.5·400)/100 = −8.0
        // Tx = (2·400 − 0.5·1000)/1000 = 0.3; Tz = (2·(−2000) − 0.5·100)/1000 = −4.05
        let expect = [1.0, 5.5, -8.0, 0.3, 3.0, -4.05];
        for k in 0..6 {
            assert!(
                (w[k] - expect[k]).abs() < 1e-12,
                "{k}: {} vs {}",
                w[k],
                expect[k]
            );
        }
        // Units: lbf and lbf·in scale the result.
        let mut c2 = cal();
        c2.force_unit = 1;
        c2.torque_unit = 1;
        let w2 = GaugeConverter::new(&c2).unwrap().wrench(&sg);
        assert!((w2[0] - 4.4482216152605).abs() < 1e-9);
        assert!((w2[3] - 0.3 * 0.1129848290276167).abs() < 1e-12);
    }

    #[test]
    fn host_bias_on_gauges() {
        let mut c = GaugeConverter::new(&cal()).unwrap();
        c.start_bias(2);
        assert!(!c.accumulate(&[10, 20, 30, 40, 50, 60]));
        assert!(c.accumulate(&[30, 40, 50, 60, 70, 80]));
        assert_eq!(c.bias(), [20.0, 30.0, 40.0, 50.0, 60.0, 70.0]);
        let w = c.wrench(&[20, 30, 40, 50, 60, 70]);
        assert!(w.iter().all(|v| v.abs() < 1e-12));
        c.clear_bias();
        assert_eq!(c.bias(), [0.0; 6]);
    }

    #[test]
    fn bad_calibrations_are_refused() {
        let mut c = cal();
        c.counts_per_force = 0;
        assert!(c.row_scales().unwrap_err().contains("counts"));
        let mut c = cal();
        c.force_unit = 9;
        assert!(c.row_scales().unwrap_err().contains("force unit"));
        let mut c = cal();
        c.matrix = [[0.0; 6]; 6];
        assert!(c.row_scales().unwrap_err().contains("zeros"));
        let mut c = cal();
        c.matrix[2][2] = f32::NAN;
        assert!(c.row_scales().is_err());
    }
}
