//! ATI F/T over CAN: the NETCANOEM / "F/T CAN OEM" board protocol (`ati_ft.md` §2.1),
//! through SocketCAN (`interface = "can0"`) or a cannelloni CAN-over-UDP tunnel
//! (`interface = "udp://host:port"`, [`cannelloni`]).
//!
//! Files by concern: [`codec`] (ids, frames, gauges, calibration, maths, sans-io),
//! [`cannelloni`] (the tunnel's datagrams and its [`CanBus`]); this file holds the
//! configuration, the bus trait, SocketCAN, the start-up reads and the polling thread.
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

pub mod cannelloni;
pub mod codec;

pub use codec::{
    can_id, force_unit_code, force_unit_name, force_unit_newton, opcode, torque_unit_code,
    torque_unit_name, torque_unit_newton_metre, Assembled, CanCalibration, Frame, GaugeAssembler,
    GaugeConverter, STATUS_ANY_ERROR, STATUS_CAN_BUS_ERROR,
};

// The shared types, also from here.
pub use super::{AtiError, AtiStats, AtiStatsSnapshot};

use super::{inc, CalibrationSource, Control, Lifecycle};
use crate::ring::Producer;
use schemas::clock::mono_now_ns;
use schemas::WrenchSample;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// What the driver needs of a CAN bus: SocketCAN in the lab, a scripted board in tests.
pub trait CanBus: Send + 'static {
    fn send(&mut self, frame: &Frame) -> std::io::Result<()>;
    /// The next frame, or `None` after `timeout` without one.
    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<Frame>>;
}

/// Configuration of one CAN F/T board.
#[derive(Clone, Debug)]
pub struct AtiCanConfig {
    /// SocketCAN interface, e.g. `can0`, or `udp://ip:port`: a cannelloni peer, the
    /// far end of a CAN-over-UDP tunnel (see [`cannelloni`]).
    pub interface: String,
    /// Local address the cannelloni tunnel binds (unused for SocketCAN).
    pub local: SocketAddr,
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
    /// Readings a bias request without a count averages ([`super::AtiDriver`]).
    pub bias_samples: u32,
}

impl AtiCanConfig {
    pub fn new(interface: impl Into<String>, base_id: u8) -> Self {
        AtiCanConfig {
            interface: interface.into(),
            local: SocketAddr::from(([0, 0, 0, 0], 0)),
            base_id,
            poll_hz: 1000.0,
            calibration_index: None,
            calibration: None,
            reply_timeout: Duration::from_millis(20),
            bias_samples_at_start: 0,
            bias_samples: 100,
        }
    }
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
) -> Result<Vec<[u8; 8]>, AtiError> {
    let bus_err = |what, source| AtiError::CanBus {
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
    Err(AtiError::NoAnswer {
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
) -> Result<CanCalibration, AtiError> {
    let t = timeout.max(Duration::from_millis(50));
    let id = |op| can_id(base, op);
    if let Some(i) = index {
        if i > 15 {
            return Err(AtiError::Config {
                device: format!("ATI CAN on {device}"),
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
            return Err(AtiError::CanCalibration {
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
    cal.row_scales().map_err(|msg| AtiError::CanCalibration {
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
    pub fn open(interface: &str, base_id: u8) -> Result<Self, AtiError> {
        use socketcan::{Socket, SocketOptions};
        let open_err = |source| AtiError::CanOpen {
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
            Err(e) if crate::drivers::net::is_timeout(&e) => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// A running CAN F/T driver. Dropping it stops and joins the thread.
pub struct AtiCan {
    core: Lifecycle,
    calibration: CanCalibration,
}

impl AtiCan {
    /// Opens the bus `cfg.interface` names (SocketCAN, or a cannelloni peer) and starts
    /// (see [`AtiCan::start_on`]).
    pub fn start(cfg: AtiCanConfig, out: Producer<WrenchSample>) -> Result<Self, AtiError> {
        check_config(&cfg)?;
        match cfg.interface.strip_prefix(cannelloni::SCHEME) {
            Some(peer) => {
                let peer = peer.parse().map_err(|_| AtiError::Config {
                    device: format!("ATI CAN on {}", cfg.interface),
                    msg: "the cannelloni peer must be udp://ip:port".into(),
                })?;
                let bus = cannelloni::UdpCanBus::open(cfg.local, peer)?;
                Self::start_on(bus, cfg, out)
            }
            None => {
                let bus = SocketCanBus::open(&cfg.interface, cfg.base_id)?;
                Self::start_on(bus, cfg, out)
            }
        }
    }

    /// Reads (or takes) the calibration over `bus` and starts the polling thread.
    pub fn start_on<B: CanBus>(
        mut bus: B,
        cfg: AtiCanConfig,
        out: Producer<WrenchSample>,
    ) -> Result<Self, AtiError> {
        check_config(&cfg)?;
        let device = format!("{} (base 0x{:02X})", cfg.interface, cfg.base_id);
        let (calibration, source) = match &cfg.calibration {
            Some(c) => (c.clone(), CalibrationSource::Config),
            None => (
                read_calibration(
                    &mut bus,
                    &device,
                    cfg.base_id,
                    cfg.calibration_index,
                    cfg.reply_timeout,
                )?,
                CalibrationSource::Board,
            ),
        };
        let mut conv =
            GaugeConverter::new(&calibration).map_err(|msg| AtiError::CanCalibration {
                device: device.clone(),
                msg,
            })?;
        if cfg.bias_samples_at_start > 0 {
            conv.start_bias(cfg.bias_samples_at_start);
        }
        out.beat(mono_now_ns());
        let core = Lifecycle::spawn(
            "ati-can",
            format!("ATI CAN on {device}"),
            Arc::new(AtiStats::default()),
            Arc::new(Control::new(cfg.bias_samples)),
            calibration.summary(source),
            move |stats, control| run(bus, cfg, conv, out, stats, control),
        )?;
        Ok(AtiCan { core, calibration })
    }

    pub fn stats(&self) -> &Arc<AtiStats> {
        self.core.stats()
    }

    /// The calibration in use (for the recording's metadata).
    pub fn calibration(&self) -> &CanCalibration {
        &self.calibration
    }

    /// Averages the next `samples` readings into a host bias (tare); returns at once.
    pub fn request_bias(&self, samples: u32) {
        self.core.control().request_bias(Some(samples));
    }

    pub fn clear_bias(&self) {
        self.core.control().clear_bias();
    }

    /// True while the driver thread runs.
    pub fn is_running(&self) -> bool {
        self.core.is_running()
    }

    /// Stops the thread and waits for it.
    pub fn stop(self) -> Result<AtiStatsSnapshot, AtiError> {
        self.core.stop()
    }

    /// The shared lifecycle and where the board is (for [`super::AtiDriver`]).
    pub(super) fn into_parts(self) -> (Lifecycle, String) {
        let endpoint = self
            .core
            .device()
            .trim_start_matches("ATI CAN on ")
            .to_owned();
        (self.core, endpoint)
    }
}

fn check_config(cfg: &AtiCanConfig) -> Result<(), AtiError> {
    let bad = |msg: String| AtiError::Config {
        device: format!("ATI CAN on {}", cfg.interface),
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
    if let Some(peer) = cfg.interface.strip_prefix(cannelloni::SCHEME) {
        if peer.parse::<SocketAddr>().is_err() {
            return Err(bad(format!(
                "{:?}: the cannelloni peer must be udp://ip:port",
                cfg.interface
            )));
        }
    } else if cfg.interface.is_empty() || cfg.interface.len() > 15 {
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
    stats: Arc<AtiStats>,
    control: Arc<Control>,
) {
    let s = &*stats;
    let period = crate::drivers::nanos(Duration::from_secs_f64(1.0 / cfg.poll_hz));
    let reply_ns = crate::drivers::nanos(cfg.reply_timeout).min(period.max(1_000_000));
    let req = Frame::new(can_id(cfg.base_id, opcode::READ_SG), &[]);
    let mut asm = GaugeAssembler::default();
    let mut next = mono_now_ns();
    while !control.stopping() {
        let reqs = control.take();
        if reqs.unbias {
            conv.clear_bias();
            s.set_bias(&conv.bias_wrench());
        }
        if let Some(n) = reqs.bias {
            conv.start_bias(n);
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
                        s.set_bias(&conv.bias_wrench());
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
                    s.sample_pushed(status as u32, t);
                    done = true;
                }
            }
        }
        if !done {
            // A poll without its reading is a sample the device did not deliver.
            inc(&s.timeouts, 1);
            inc(&s.lost, 1);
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
