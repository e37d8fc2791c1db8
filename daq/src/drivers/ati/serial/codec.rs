//! The F/T controller's ASCII codec, sans-io: the record line, splitting a byte stream
//! into lines in a fixed buffer, chatter (echoes, prompts), and counts to N and N·m
//! with the host tare. Nothing here allocates.

use super::AtiSerialConfig;
use crate::drivers::ati::Tare;

/// Longest line accepted; longer ones are malformed.
pub const MAX_LINE: usize = 160;

/// One ASCII record: the error field and six values (counts).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AsciiRecord {
    pub error: u32,
    pub values: [f64; 6],
}

/// Parses `"<err>, Fx, Fy, Fz, Tx, Ty, Tz"` (commas and/or blanks between fields, CR
/// and blanks around). `None` for anything else. Never allocates.
pub fn parse_record(line: &[u8]) -> Option<AsciiRecord> {
    let s = std::str::from_utf8(line).ok()?;
    let mut it = s
        .split(|c: char| c == ',' || c.is_ascii_whitespace())
        .filter(|f| !f.is_empty());
    let err: u32 = it.next()?.parse().ok()?;
    let mut v = [0f64; 6];
    for x in v.iter_mut() {
        let f: f64 = it.next()?.parse().ok()?;
        if !f.is_finite() {
            return None;
        }
        *x = f;
    }
    if it.next().is_some() {
        return None;
    }
    Some(AsciiRecord {
        error: err,
        values: v,
    })
}

/// Lines of bytes from a serial stream, in a fixed buffer.
#[derive(Debug)]
pub struct LineSplitter {
    buf: [u8; MAX_LINE],
    len: usize,
    overlong: bool,
}

/// One line out of a [`LineSplitter`].
#[derive(Debug, PartialEq)]
pub enum Line<'a> {
    Text(&'a [u8]),
    /// A line longer than [`MAX_LINE`] ended here.
    Overlong,
}

impl Default for LineSplitter {
    fn default() -> Self {
        LineSplitter {
            buf: [0; MAX_LINE],
            len: 0,
            overlong: false,
        }
    }
}

impl LineSplitter {
    /// Feeds bytes; calls `f` for every complete line (without its `\r\n`).
    #[inline]
    pub fn feed(&mut self, data: &[u8], mut f: impl FnMut(Line<'_>)) {
        for &b in data {
            if b == b'\n' {
                if self.overlong {
                    f(Line::Overlong);
                } else {
                    let mut l = &self.buf[..self.len];
                    while let [rest @ .., b'\r'] = l {
                        l = rest;
                    }
                    f(Line::Text(l));
                }
                self.len = 0;
                self.overlong = false;
            } else if self.len < MAX_LINE {
                self.buf[self.len] = b;
                self.len += 1;
            } else {
                self.overlong = true;
            }
        }
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.overlong = false;
    }
}

/// Counts to N / N·m, with a host bias (in N / N·m).
#[derive(Clone, Debug)]
pub struct SerialConverter {
    scale: [f64; 6],
    tare: Tare,
}

impl SerialConverter {
    pub fn new(cfg: &AtiSerialConfig) -> Result<Self, String> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(cfg.counts_per_force)
            && ok(cfg.counts_per_torque)
            && ok(cfg.force_unit_newton)
            && ok(cfg.torque_unit_newton_metre))
        {
            return Err("counts per unit and unit factors must be positive numbers".into());
        }
        let f = cfg.force_unit_newton / cfg.counts_per_force;
        let t = cfg.torque_unit_newton_metre / cfg.counts_per_torque;
        Ok(SerialConverter {
            scale: [f, f, f, t, t, t],
            tare: Tare::default(),
        })
    }

    pub fn start_bias(&mut self, samples: u32) {
        self.tare.start(samples);
    }

    pub fn clear_bias(&mut self) {
        self.tare.clear();
    }

    pub fn bias(&self) -> [f64; 6] {
        self.tare.bias()
    }

    /// Converts one record; the second value is true when it completed a bias.
    #[inline]
    pub fn convert(&mut self, counts: &[f64; 6]) -> ([f64; 6], bool) {
        let w: [f64; 6] = std::array::from_fn(|k| counts[k] * self.scale[k]);
        self.tare.apply(&w)
    }
}

/// True for lines that are the controller talking, not data: blank lines, the `QS`
/// echo, a `>` prompt.
pub fn is_chatter(t: &[u8]) -> bool {
    let t = t.trim_ascii();
    t.is_empty() || t.eq_ignore_ascii_case(b"QS") || t.starts_with(b">")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_in_the_forms_drivers_print() {
        let r = parse_record(b"0, -123, 45, 6789, -1, 0, 32767").unwrap();
        assert_eq!(r.error, 0);
        assert_eq!(r.values, [-123.0, 45.0, 6789.0, -1.0, 0.0, 32767.0]);
        let r = parse_record(b"  2,1,2,3,4,5,6 \r").unwrap();
        assert_eq!(r.error, 2);
        assert!(parse_record(b"0 1.5 2 3 4 5 6").is_some());
        for bad in [
            &b""[..],
            b"QS",
            b">",
            b"0, 1, 2, 3, 4, 5",
            b"0, 1, 2, 3, 4, 5, 6, 7",
            b"x, 1, 2, 3, 4, 5, 6",
            b"0, 1, 2, three, 4, 5, 6",
            b"-1, 1, 2, 3, 4, 5, 6",
            b"0, 1, 2, 3, 4, 5, inf",
            b"\xff\xfe, 1, 2, 3, 4, 5, 6",
        ] {
            assert!(
                parse_record(bad).is_none(),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
    }

    #[test]
    fn lines_across_reads_and_overlong() {
        let mut l = LineSplitter::default();
        let mut got: Vec<String> = Vec::new();
        let mut push = |x: Line<'_>| {
            got.push(match x {
                Line::Text(t) => String::from_utf8_lossy(t).into_owned(),
                Line::Overlong => "<long>".into(),
            })
        };
        l.feed(b"0, 1, 2", &mut push);
        l.feed(b", 3\r\nab\r", &mut push);
        l.feed(b"\n", &mut push);
        l.feed(&[b'x'; 500], &mut push);
        l.feed(b"\nok\n", &mut push);
        assert_eq!(got, vec!["0, 1, 2, 3", "ab", "<long>", "ok"]);
    }

    #[test]
    fn conversion_and_bias() {
        let mut cfg = AtiSerialConfig::new("/dev/null", 115200);
        cfg.counts_per_force = 10.0;
        cfg.counts_per_torque = 100.0;
        cfg.force_unit_newton = 4.448_221_615_260_5;
        let mut c = SerialConverter::new(&cfg).unwrap();
        let (w, _) = c.convert(&[10.0, 20.0, -30.0, 100.0, 0.0, -50.0]);
        assert!((w[0] - 4.448_221_615_260_5).abs() < 1e-12);
        assert!((w[2] + 3.0 * 4.448_221_615_260_5).abs() < 1e-12);
        assert!((w[3] - 1.0).abs() < 1e-12 && (w[5] + 0.5).abs() < 1e-12);
        c.start_bias(2);
        let (_, b1) = c.convert(&[10.0; 6]);
        let (_, b2) = c.convert(&[30.0; 6]);
        assert!(!b1 && b2);
        let (w, _) = c.convert(&[20.0; 6]);
        assert!(w.iter().all(|v| v.abs() < 1e-12));
        cfg.counts_per_torque = 0.0;
        assert!(SerialConverter::new(&cfg).is_err());
    }
}
