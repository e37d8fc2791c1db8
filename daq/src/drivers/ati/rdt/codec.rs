//! RDT wire codec (`ati_ft.md` §1), sans-io: the 8-byte request, the 36-byte record,
//! the datagram of records, and the calibration in `netftapi2.xml`. No sockets, no
//! threads, no allocation on the record path.

use crate::drivers::ati::Calibration;
use crate::drivers::ati::CalibrationSource;

/// RDT request header.
pub const RDT_HEADER: u16 = 0x1234;
/// Size of one RDT record.
pub const RECORD_LEN: usize = 36;
/// Largest datagram expected: 40 records (buffered mode maximum).
pub const MAX_RECORDS: usize = 40;
/// Internal rate of the Net F/T (`ft_sequence` counts at it); no RDT stream is faster.
pub const MAX_RATE_HZ: u64 = 7000;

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

impl Calibration {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drivers::ati::{force_unit_to_newton, torque_unit_to_newton_metre};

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
}
