//! ATI NETCANOEM board emulator over a cannelloni CAN-over-UDP tunnel (`ati_ft.md`
//! §2.1; cannelloni's UDP format version 2).
//!
//! The board is request/response: a gauge read (opcode 0x0, no data) is answered with
//! two frames, opcode 0x0 (u16 status, i16 sg0, sg2, sg4) and 0x1 (i16 sg1, sg3, sg5),
//! big-endian, ids `(base << 4) | opcode`. Serial number (0x5), set calibration (0x6,
//! echoed), counts per unit (0x7), unit codes (0x8), matrix rows (0x2 → 0x2, 0x3, 0x4)
//! and firmware (0xF) are answered as the driver's tests' scripted board answers them
//! (`daq/tests/ati_can.rs`: same matrix, counts per unit 1 000 000 / 2 000 000, N and
//! N·m, serial FT24680, firmware 2.7.258).
//!
//! The gauges are the simulated wrench the RDT server sends (plus the same noise
//! model), mapped back through the matrix: `sg = round(C⁻¹ · (w ⊙ cpu))`, so the
//! driver's `C · sg / cpu` gives the wrench to within one gauge count. A gauge outside
//! i16 is clamped and the status word reads 0x8000 (any error).
//!
//! cannelloni datagram: `u8 version = 2, u8 op_code = 0 (DATA), u8 seq_no, u16 count`
//! big-endian, then per frame `u32 can_id` big-endian, `u8 len`, data. The board replies
//! to the address its requests come from (the tunnel's peer), every reply of one request
//! in one datagram. Datagrams that do not parse and frames for other base ids are
//! ignored, as a board on a shared bus ignores others' traffic.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::SensorModel;
use crate::error::SimError;
use crate::shared::Shared;

/// Opcodes of the protocol.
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
    pub const FIRMWARE: u8 = 0xF;
}

/// Counts per force unit the board reports.
pub const COUNTS_PER_FORCE: u32 = 1_000_000;
/// Counts per torque unit.
pub const COUNTS_PER_TORQUE: u32 = 2_000_000;
/// Unit codes: 2 = N, 3 = N·m.
pub const UNITS: [u8; 2] = [2, 3];
/// Serial number (8 bytes, NUL-padded).
pub const SERIAL: &[u8; 8] = b"FT24680\0";
/// Firmware major, minor, build (big-endian u16).
pub const FIRMWARE: [u8; 4] = [2, 7, 0x01, 0x02];
/// Status word when a gauge saturates.
pub const STATUS_ANY_ERROR: u16 = 0x8000;

/// The board's calibration matrix (rows Fx..Tz, columns gauges 0..5): every gauge feeds
/// every axis, not symmetric.
pub fn matrix() -> [[f32; 6]; 6] {
    let mut m = [[0f32; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = if i == j {
                1000.0 + 10.0 * i as f32
            } else {
                (i as f32 - j as f32) * 3.25
            };
        }
    }
    m
}

/// One classic CAN frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Frame {
    /// 11-bit id.
    pub id: u16,
    /// Data length (0..=8).
    pub len: u8,
    /// Data.
    pub data: [u8; 8],
}

impl Frame {
    /// A frame with up to 8 bytes of `data`.
    pub fn new(id: u16, data: &[u8]) -> Frame {
        let n = data.len().min(8);
        let mut d = [0u8; 8];
        d[..n].copy_from_slice(&data[..n]);
        Frame {
            id,
            len: n as u8,
            data: d,
        }
    }

    /// Its data.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }
}

/// cannelloni: one datagram holding `frames`.
pub fn encode_datagram(seq_no: u8, frames: &[Frame]) -> Vec<u8> {
    let mut b = vec![2, 0, seq_no];
    b.extend_from_slice(&(frames.len() as u16).to_be_bytes());
    for f in frames {
        b.extend_from_slice(&(f.id as u32).to_be_bytes());
        b.push(f.len);
        b.extend_from_slice(f.data());
    }
    b
}

/// cannelloni: the classic data frames of a datagram (`None`: not a version-2 DATA
/// datagram, or truncated). Extended, remote, error and FD frames are skipped.
pub fn decode_datagram(b: &[u8]) -> Option<Vec<Frame>> {
    if b.len() < 5 || b[0] != 2 || b[1] != 0 {
        return None;
    }
    let count = u16::from_be_bytes([b[3], b[4]]) as usize;
    let mut o = 5;
    let mut out = Vec::new();
    for _ in 0..count {
        let h = b.get(o..o + 5)?;
        let id = u32::from_be_bytes([h[0], h[1], h[2], h[3]]);
        let fd = h[4] & 0x80 != 0;
        o += 5 + usize::from(fd);
        let len = if id & 0x4000_0000 != 0 {
            0
        } else {
            (h[4] & 0x7F) as usize
        };
        let d = b.get(o..o + len)?;
        o += len;
        if !fd && len <= 8 && id & 0xE000_0000 == 0 {
            out.push(Frame::new((id & 0x7FF) as u16, d));
        }
    }
    Some(out)
}

/// `(base << 4) | opcode`.
pub fn can_id(base: u8, op: u8) -> u16 {
    ((base as u16 & 0x7F) << 4) | (op as u16 & 0xF)
}

/// Wrench (N, N·m) → gauges, through the inverse of the matrix.
#[derive(Clone, Debug)]
pub struct GaugeModel {
    inv: [[f64; 6]; 6],
}

impl Default for GaugeModel {
    fn default() -> Self {
        let m = matrix();
        let mut a = [[0f64; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = m[i][j] as f64;
            }
        }
        GaugeModel { inv: invert(a) }
    }
}

impl GaugeModel {
    /// The gauges reading `w`, and whether one saturated.
    pub fn gauges(&self, w: &[f64; 6]) -> ([i16; 6], bool) {
        let cpu = [
            COUNTS_PER_FORCE as f64,
            COUNTS_PER_FORCE as f64,
            COUNTS_PER_FORCE as f64,
            COUNTS_PER_TORQUE as f64,
            COUNTS_PER_TORQUE as f64,
            COUNTS_PER_TORQUE as f64,
        ];
        let mut sat = false;
        let mut g = [0i16; 6];
        for i in 0..6 {
            let v: f64 = (0..6).map(|j| self.inv[i][j] * w[j] * cpu[j]).sum();
            let r = v.round();
            if !(i16::MIN as f64..=i16::MAX as f64).contains(&r) {
                sat = true;
            }
            g[i] = r.clamp(i16::MIN as f64, i16::MAX as f64) as i16;
        }
        (g, sat)
    }
}

/// Gauss–Jordan with partial pivoting (the matrix is diagonally dominant).
fn invert(mut a: [[f64; 6]; 6]) -> [[f64; 6]; 6] {
    let mut inv = [[0f64; 6]; 6];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for c in 0..6 {
        let p = (c..6)
            .max_by(|&x, &y| a[x][c].abs().total_cmp(&a[y][c].abs()))
            .unwrap_or(c);
        a.swap(c, p);
        inv.swap(c, p);
        let d = a[c][c];
        for j in 0..6 {
            a[c][j] /= d;
            inv[c][j] /= d;
        }
        for r in 0..6 {
            if r != c {
                let f = a[r][c];
                for j in 0..6 {
                    a[r][j] -= f * a[c][j];
                    inv[r][j] -= f * inv[c][j];
                }
            }
        }
    }
    inv
}

/// The replies of the board at `base` to `req` (empty for other ids or opcodes).
pub fn replies(
    base: u8,
    req: &Frame,
    gauges: impl FnOnce() -> ([i16; 6], u16),
    active_cal: &mut u8,
) -> Vec<Frame> {
    if req.id >> 4 != base as u16 {
        return Vec::new();
    }
    let id = |op| can_id(base, op);
    match (req.id & 0xF) as u8 {
        opcode::READ_SG => {
            let (g, status) = gauges();
            let mut a = status.to_be_bytes().to_vec();
            let mut b = Vec::new();
            for k in [0, 2, 4] {
                a.extend_from_slice(&g[k].to_be_bytes());
            }
            for k in [1, 3, 5] {
                b.extend_from_slice(&g[k].to_be_bytes());
            }
            vec![
                Frame::new(id(opcode::READ_SG), &a),
                Frame::new(id(opcode::SG_SECOND), &b),
            ]
        }
        opcode::READ_MATRIX => {
            let Some(&row) = req.data().first().filter(|&&r| r < 6) else {
                return Vec::new();
            };
            let r = matrix()[row as usize];
            [opcode::READ_MATRIX, opcode::MATRIX_2, opcode::MATRIX_3]
                .into_iter()
                .enumerate()
                .map(|(k, op)| {
                    let mut d = r[2 * k].to_be_bytes().to_vec();
                    d.extend_from_slice(&r[2 * k + 1].to_be_bytes());
                    Frame::new(id(op), &d)
                })
                .collect()
        }
        opcode::SERIAL => vec![Frame::new(id(opcode::SERIAL), SERIAL)],
        opcode::FIRMWARE => vec![Frame::new(id(opcode::FIRMWARE), &FIRMWARE)],
        opcode::COUNTS => {
            let mut d = COUNTS_PER_FORCE.to_be_bytes().to_vec();
            d.extend_from_slice(&COUNTS_PER_TORQUE.to_be_bytes());
            vec![Frame::new(id(opcode::COUNTS), &d)]
        }
        opcode::UNITS => vec![Frame::new(id(opcode::UNITS), &UNITS)],
        opcode::SET_CALIBRATION => match req.data().first() {
            Some(&i) => {
                *active_cal = i;
                vec![Frame::new(id(opcode::SET_CALIBRATION), &[i])]
            }
            None => Vec::new(),
        },
        _ => Vec::new(),
    }
}

/// Binds the board's cannelloni socket and starts its thread; returns its address.
pub(crate) fn spawn(shared: Arc<Shared>) -> Result<(JoinHandle<()>, SocketAddr), SimError> {
    let cfg = &shared.scenario.ati;
    let sock = UdpSocket::bind(&cfg.can_addr)
        .map_err(|e| SimError::io(format!("binding ATI CAN (cannelloni) {}", cfg.can_addr), e))?;
    let addr = sock
        .local_addr()
        .map_err(|e| SimError::io("local addr", e))?;
    let _ = sock.set_read_timeout(Some(Duration::from_millis(50)));
    let t = std::thread::Builder::new()
        .name("sim-ati-can".into())
        .spawn(move || board_loop(shared, sock))
        .map_err(|e| SimError::io("spawn", e))?;
    Ok((t, addr))
}

fn board_loop(shared: Arc<Shared>, sock: UdpSocket) {
    crate::pace::enter_device_thread(shared.scenario.rt_priority);
    let cfg = shared.scenario.ati.clone();
    let base = cfg.can_base_id;
    let mut model = SensorModel::new(&cfg);
    let gm = GaugeModel::default();
    let mut active_cal = 0u8;
    let mut seq = 0u8;
    let mut last = Instant::now();
    let mut rx = [0u8; 1500];
    while !shared.shutdown.load(Ordering::Relaxed) {
        let Ok((n, from)) = sock.recv_from(&mut rx) else {
            continue;
        };
        let Some(frames) = decode_datagram(&rx[..n]) else {
            tracing::debug!(len = n, %from, "malformed cannelloni datagram ignored");
            continue;
        };
        let mut out = Vec::new();
        for f in &frames {
            out.extend(replies(
                base,
                f,
                || {
                    let now = Instant::now();
                    let dt = now.duration_since(last).as_secs_f64();
                    last = now;
                    let v = model.sample(&shared.wrench(), dt);
                    let (g, sat) = gm.gauges(&v);
                    (g, if sat { STATUS_ANY_ERROR } else { 0 })
                },
                &mut active_cal,
            ));
        }
        if !out.is_empty() {
            let _ = sock.send_to(&encode_datagram(seq, &out), from);
            seq = seq.wrapping_add(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauges_map_back_to_the_wrench() {
        let gm = GaugeModel::default();
        let w = [1.5, -2.0, -4.9, 0.01, -0.02, 0.003];
        let (g, sat) = gm.gauges(&w);
        assert!(!sat);
        let m = matrix();
        for i in 0..6 {
            let cpu = if i < 3 { 1e6 } else { 2e6 };
            let back: f64 = (0..6).map(|j| m[i][j] as f64 * g[j] as f64).sum::<f64>() / cpu;
            // Rounding each gauge to a count: at most ~(row sum)/cpu.
            assert!((back - w[i]).abs() < 1.1e-3, "{i}: {back} vs {}", w[i]);
        }
        assert!(gm.gauges(&[100.0, 0.0, 0.0, 0.0, 0.0, 0.0]).1);
    }

    #[test]
    fn cannelloni_round_trip_and_replies() {
        let req = Frame::new(can_id(0x7F, opcode::READ_SG), &[]);
        let d = encode_datagram(3, &[req]);
        assert_eq!(d, vec![2, 0, 3, 0, 1, 0, 0, 0x07, 0xF0, 0]);
        assert_eq!(decode_datagram(&d), Some(vec![req]));
        assert_eq!(decode_datagram(&d[..8]), None);
        assert_eq!(decode_datagram(&[1, 0, 0, 0, 0]), None);
        let mut cal = 0;
        let r = replies(0x7F, &req, || ([1, 2, 3, 4, 5, 6], 0), &mut cal);
        assert_eq!(r[0].data(), &[0, 0, 0, 1, 0, 3, 0, 5]);
        assert_eq!(r[1].data(), &[0, 2, 0, 4, 0, 6]);
        let other = Frame::new(can_id(0x20, opcode::READ_SG), &[]);
        assert!(replies(0x7F, &other, || ([0; 6], 0), &mut cal).is_empty());
        let set = Frame::new(can_id(0x7F, opcode::SET_CALIBRATION), &[3]);
        assert_eq!(
            replies(0x7F, &set, || ([0; 6], 0), &mut cal)[0].data(),
            &[3]
        );
        assert_eq!(cal, 3);
    }
}
