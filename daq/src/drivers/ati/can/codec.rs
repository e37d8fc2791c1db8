//! NETCANOEM wire codec (`ati_ft.md` §2.1), sans-io: CAN ids and opcodes, the frame,
//! joining the two gauge replies, the board's calibration and unit codes, and the
//! gauges-to-wrench maths with the host tare (in gauge counts). No bus, no threads.

use crate::drivers::ati::{Calibration, CalibrationSource, Tare};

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

/// The name of an ATI force unit code, as [`crate::drivers::ati::force_unit_to_newton`]
/// reads it.
pub fn force_unit_name(code: u8) -> Option<&'static str> {
    Some(match code {
        1 => "lbf",
        2 => "N",
        3 => "klbf",
        4 => "kN",
        5 => "kgf",
        6 => "gf",
        _ => return None,
    })
}

/// The name of an ATI torque unit code.
pub fn torque_unit_name(code: u8) -> Option<&'static str> {
    Some(match code {
        1 => "lbf-in",
        2 => "lbf-ft",
        3 => "Nm",
        4 => "Nmm",
        5 => "kgf-cm",
        6 => "kNm",
        _ => return None,
    })
}

/// The force unit code of a unit name (`N`, `lbf`, ...), for a calibration given in the
/// rig file.
pub fn force_unit_code(name: &str) -> Option<u8> {
    let f = crate::drivers::ati::force_unit_to_newton(name)?;
    (1..=6).find(|&c| force_unit_newton(c) == Some(f))
}

/// The torque unit code of a unit name (`Nm`, `lbf-in`, ...).
pub fn torque_unit_code(name: &str) -> Option<u8> {
    let t = crate::drivers::ati::torque_unit_to_newton_metre(name)?;
    (1..=6).find(|&c| torque_unit_newton_metre(c) == Some(t))
}

impl CanCalibration {
    /// The summary the recording's metadata carries (`source`: where it came from).
    pub fn summary(&self, source: CalibrationSource) -> Calibration {
        Calibration {
            counts_per_force: self.counts_per_force as f64,
            counts_per_torque: self.counts_per_torque as f64,
            force_unit: force_unit_name(self.force_unit).unwrap_or("?").into(),
            torque_unit: torque_unit_name(self.torque_unit).unwrap_or("?").into(),
            source,
        }
    }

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
    tare: Tare,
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
            tare: Tare::default(),
        })
    }

    /// Averages the next `samples` gauge vectors into the bias.
    pub fn start_bias(&mut self, samples: u32) {
        self.tare.start(samples);
    }

    pub fn clear_bias(&mut self) {
        self.tare.clear();
    }

    /// The gauge bias now subtracted.
    pub fn bias(&self) -> [f64; 6] {
        self.tare.bias()
    }

    /// The bias as a wrench (N, N·m): what the stats publish.
    pub fn bias_wrench(&self) -> [f64; 6] {
        self.apply(&self.tare.bias())
    }

    /// Returns true when a bias average was completed by this reading.
    #[inline]
    pub(crate) fn accumulate(&mut self, sg: &[i16; 6]) -> bool {
        self.tare.accumulate(&sg.map(f64::from))
    }

    /// The matrix (with the unit scales) applied to a gauge vector.
    #[inline]
    fn apply(&self, g: &[f64; 6]) -> [f64; 6] {
        let mut w = [0.0f64; 6];
        for (i, row) in self.m.iter().enumerate() {
            w[i] = row.iter().zip(g).map(|(a, b)| a * b).sum();
        }
        w
    }

    /// `[Fx, Fy, Fz, Tx, Ty, Tz]` in N and N·m.
    #[inline]
    pub fn wrench(&self, sg: &[i16; 6]) -> [f64; 6] {
        self.apply(&self.tare.subtract(&sg.map(f64::from)))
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

    #[test]
    fn unit_codes_and_names_agree() {
        for c in 1..=6 {
            assert_eq!(force_unit_code(force_unit_name(c).unwrap()), Some(c));
            assert_eq!(torque_unit_code(torque_unit_name(c).unwrap()), Some(c));
        }
        assert_eq!(force_unit_code("furlong"), None);
        let s = cal().summary(CalibrationSource::Board);
        assert_eq!((s.force_unit.as_str(), s.torque_unit.as_str()), ("N", "Nm"));
        assert_eq!(s.counts_per_force, 100.0);
    }
}
