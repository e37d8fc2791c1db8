//! CAN over UDP with the cannelloni tunnel (github.com/mguentner/cannelloni), for a bus
//! that is not on this host (or a machine without SocketCAN/vcan): the codec of its
//! datagrams (sans-io) and a [`CanBus`] on a UDP socket pinned to one peer.
//!
//! Format, version 2, as verified against cannelloni's `doc/udp_format.md`,
//! `cannelloni.h` and `parser.cpp` (`parseFrames`, `buildPacket`): a 5-byte header,
//! `u8 version = 2`, `u8 op_code` (`DATA = 0`; `ACK`, `NACK` exist but are not sent over
//! UDP), `u8 seq_no` (incremented per datagram by the sender, not checked by the
//! receiver), `u16 count` big-endian; then `count` frames, each `u32 can_id` big-endian
//! (Linux `can.h` flags: EFF 0x8000_0000, RTR 0x4000_0000, ERR 0x2000_0000), `u8 len`
//! (bit 0x80 marks CAN FD, followed then by a `u8 flags`), and `len & 0x7F` data bytes,
//! none for an RTR frame. cannelloni drops a datagram with another version or op code,
//! and one whose frames run past its end. Both ends are configured with the other's
//! address (`-R`, `-r`) and their own port (`-l`): the tunnel is pinned to one peer.
//!
//! The board speaks only classic 11-bit data frames: extended, remote, error and FD
//! frames, datagrams from another address and datagrams that do not parse are all
//! handed to the driver as one frame of id [`FOREIGN_ID`], which it counts as foreign
//! and drops.

use super::{CanBus, Frame};
use crate::drivers::ati::AtiError;
use crate::drivers::net::is_timeout;
use crate::drivers::DriverError;
use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

/// The `interface` prefix that selects a cannelloni peer: `udp://ip:port`.
pub const SCHEME: &str = "udp://";
/// Format version.
pub const VERSION: u8 = 2;
/// Op code of a data datagram.
pub const OP_DATA: u8 = 0;
/// Header size, bytes.
pub const HEADER_LEN: usize = 5;
/// Frame header size (can_id + len), bytes.
pub const FRAME_HEADER_LEN: usize = 5;
/// `can_id` flags (`<linux/can.h>`).
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// `len` bit of a CAN FD frame.
pub const CANFD_FRAME: u8 = 0x80;
/// The id a non-classic frame or an unusable datagram is reported under (above any
/// 11-bit id, so no board's base id matches it).
pub const FOREIGN_ID: u16 = 0xFFFF;
/// Largest datagram read (cannelloni's default MTU-sized buffer).
pub const MAX_DATAGRAM: usize = 1500;

/// Why a datagram was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// Shorter than the header.
    Short,
    /// Another format version.
    Version(u8),
    /// Another op code than DATA.
    OpCode(u8),
    /// A frame runs past the end of the datagram.
    Truncated,
}

/// Writes one datagram holding `frames` (classic 11-bit data frames) into `buf`;
/// returns its length, or `None` if `buf` is too small.
pub fn encode(seq_no: u8, frames: &[Frame], buf: &mut [u8]) -> Option<usize> {
    let count = u16::try_from(frames.len()).ok()?;
    let need = HEADER_LEN
        + frames
            .iter()
            .map(|f| FRAME_HEADER_LEN + f.len.min(8) as usize)
            .sum::<usize>();
    if buf.len() < need {
        return None;
    }
    buf[0] = VERSION;
    buf[1] = OP_DATA;
    buf[2] = seq_no;
    buf[3..5].copy_from_slice(&count.to_be_bytes());
    let mut o = HEADER_LEN;
    for f in frames {
        let d = &f.data[..f.len.min(8) as usize];
        buf[o..o + 4].copy_from_slice(&(f.id as u32 & 0x7FF).to_be_bytes());
        buf[o + 4] = d.len() as u8;
        buf[o + 5..o + 5 + d.len()].copy_from_slice(d);
        o += FRAME_HEADER_LEN + d.len();
    }
    Some(o)
}

/// Calls `f` with every frame of `datagram`, in order (a non-classic frame as one of id
/// [`FOREIGN_ID`]); the frame count. Frames before a truncation are delivered, as
/// cannelloni does. Never allocates, never panics on any input.
pub fn decode(datagram: &[u8], mut f: impl FnMut(Frame)) -> Result<usize, DecodeError> {
    let [version, op, _seq, c0, c1, ..] = *datagram else {
        return Err(DecodeError::Short);
    };
    if version != VERSION {
        return Err(DecodeError::Version(version));
    }
    if op != OP_DATA {
        return Err(DecodeError::OpCode(op));
    }
    let count = u16::from_be_bytes([c0, c1]) as usize;
    let mut o = HEADER_LEN;
    for _ in 0..count {
        let Some(h) = datagram.get(o..o + FRAME_HEADER_LEN) else {
            return Err(DecodeError::Truncated);
        };
        let id = u32::from_be_bytes([h[0], h[1], h[2], h[3]]);
        let len_byte = h[4];
        o += FRAME_HEADER_LEN;
        let fd = len_byte & CANFD_FRAME != 0;
        if fd {
            o += 1; // flags
        }
        let len = if id & CAN_RTR_FLAG != 0 {
            0
        } else {
            (len_byte & !CANFD_FRAME) as usize
        };
        let Some(data) = datagram.get(o..o + len) else {
            return Err(DecodeError::Truncated);
        };
        o += len;
        let classic = !fd && len <= 8 && id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG) == 0;
        if classic {
            f(Frame::new((id & 0x7FF) as u16, data));
        } else {
            f(Frame {
                id: FOREIGN_ID,
                ..Frame::default()
            });
        }
    }
    Ok(count)
}

/// Frames of one datagram waiting to be handed out (a fixed queue: no allocation).
const QUEUE: usize = 64;

/// A cannelloni tunnel end as a [`CanBus`]: sends each frame in its own datagram to the
/// peer, receives the peer's datagrams (anything from elsewhere is reported as one
/// foreign frame).
pub struct UdpCanBus {
    sock: UdpSocket,
    peer: SocketAddr,
    seq_no: u8,
    timeout: Duration,
    queue: [Frame; QUEUE],
    head: usize,
    len: usize,
    buf: [u8; MAX_DATAGRAM],
}

impl UdpCanBus {
    /// Binds `local` and pins the tunnel to `peer`.
    pub fn open(local: SocketAddr, peer: SocketAddr) -> Result<Self, AtiError> {
        let device = format!("ATI CAN over cannelloni to {peer}");
        let timeout = Duration::from_millis(20);
        // No receive-buffer request: the board is request/response, a few frames in flight.
        let sock = crate::drivers::net::bind_udp(&device, local, timeout, 0)?;
        sock.connect(peer).map_err(|source| DriverError::Socket {
            device,
            what: "connect",
            source,
        })?;
        Ok(UdpCanBus {
            sock,
            peer,
            seq_no: 0,
            timeout,
            queue: [Frame::default(); QUEUE],
            head: 0,
            len: 0,
            buf: [0; MAX_DATAGRAM],
        })
    }

    /// The local address (the peer sends here).
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.sock.local_addr()
    }

    fn foreign() -> Frame {
        Frame {
            id: FOREIGN_ID,
            ..Frame::default()
        }
    }
}

impl CanBus for UdpCanBus {
    fn send(&mut self, frame: &Frame) -> std::io::Result<()> {
        let mut b = [0u8; HEADER_LEN + FRAME_HEADER_LEN + 8];
        let n = encode(self.seq_no, std::slice::from_ref(frame), &mut b).ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "CAN frame too long")
        })?;
        self.seq_no = self.seq_no.wrapping_add(1);
        self.sock.send(&b[..n]).map(|_| ())
    }

    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<Frame>> {
        if self.len > 0 {
            let f = self.queue[self.head];
            self.head += 1;
            self.len -= 1;
            return Ok(Some(f));
        }
        if timeout != self.timeout {
            self.sock
                .set_read_timeout(Some(timeout.max(Duration::from_micros(100))))?;
            self.timeout = timeout;
        }
        // A connected UDP socket already drops datagrams from other addresses in the
        // kernel; the check below stays for sockets the kernel did not filter.
        let (n, from) = match self.sock.recv_from(&mut self.buf) {
            Ok(x) => x,
            Err(e) if is_timeout(&e) => return Ok(None),
            Err(e) => return Err(e),
        };
        if from != self.peer {
            return Ok(Some(Self::foreign()));
        }
        let (queue, len) = (&mut self.queue, &mut self.len);
        let mut overflow = false;
        let r = decode(&self.buf[..n], |f| {
            if *len < QUEUE {
                queue[*len] = f;
                *len += 1;
            } else {
                overflow = true;
            }
        });
        self.head = 0;
        if r.is_err() || overflow {
            // What came before the fault is delivered; the fault is one foreign frame.
            if self.len < QUEUE {
                self.queue[self.len] = Self::foreign();
                self.len += 1;
            }
        }
        if self.len == 0 {
            // An empty datagram (count 0): nothing to hand out.
            return Ok(None);
        }
        let f = self.queue[0];
        self.head = 1;
        self.len -= 1;
        Ok(Some(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagram_bytes_match_the_format() {
        let f = Frame::new(0x7F0, &[]);
        let g = Frame::new(0x201, &[1, 2, 3]);
        let mut b = [0u8; 64];
        let n = encode(9, &[f, g], &mut b).unwrap();
        assert_eq!(
            &b[..n],
            &[2, 0, 9, 0, 2, 0, 0, 0x07, 0xF0, 0, 0, 0, 0x02, 0x01, 3, 1, 2, 3]
        );
        let mut got = Vec::new();
        assert_eq!(decode(&b[..n], |x| got.push(x)), Ok(2));
        assert_eq!(got, vec![f, g]);
        assert!(encode(0, &[g], &mut b[..10]).is_none());
    }

    #[test]
    fn bad_datagrams_are_refused_not_panicked_on() {
        let mut seen = 0;
        let mut count = |_: Frame| seen += 1;
        assert_eq!(decode(&[2, 0, 0, 0], &mut count), Err(DecodeError::Short));
        assert_eq!(
            decode(&[1, 0, 0, 0, 0], &mut count),
            Err(DecodeError::Version(1))
        );
        assert_eq!(
            decode(&[2, 1, 0, 0, 0], &mut count),
            Err(DecodeError::OpCode(1))
        );
        assert_eq!(
            decode(&[2, 0, 0, 0, 1, 0, 0, 1, 0, 8, 1, 2], &mut count),
            Err(DecodeError::Truncated)
        );
        assert_eq!(decode(&[2, 0, 0, 0, 0], &mut count), Ok(0));
        assert_eq!(seen, 0);
        // Extended, remote and FD frames come out as one foreign frame each.
        let mut b = vec![2, 0, 0, 0, 3];
        b.extend_from_slice(&(0x8000_0123u32).to_be_bytes());
        b.extend_from_slice(&[1, 0xAA]);
        b.extend_from_slice(&(0x4000_0123u32).to_be_bytes());
        b.push(4);
        b.extend_from_slice(&(0x0000_0123u32).to_be_bytes());
        b.extend_from_slice(&[0x80 | 2, 0x01, 7, 7]);
        let mut ids = Vec::new();
        assert_eq!(decode(&b, |f| ids.push(f.id)), Ok(3));
        assert_eq!(ids, vec![FOREIGN_ID; 3]);
        let mut x: u32 = 0x1234_5678;
        for n in 0..600 {
            let d: Vec<u8> = (0..n % 40)
                .map(|i| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    if i == 0 {
                        2
                    } else if i == 1 {
                        0
                    } else {
                        x as u8
                    }
                })
                .collect();
            let _ = decode(&d, |_| {});
        }
    }

    #[test]
    fn the_bus_is_pinned_to_its_peer() {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut bus =
            UdpCanBus::open("127.0.0.1:0".parse().unwrap(), peer.local_addr().unwrap()).unwrap();
        let me = bus.local_addr().unwrap();
        bus.send(&Frame::new(0x7F0, &[])).unwrap();
        let mut b = [0u8; 64];
        let n = peer.recv(&mut b).unwrap();
        assert_eq!(&b[..n], &[2, 0, 0, 0, 1, 0, 0, 0x07, 0xF0, 0]);
        // Two frames in one datagram, then a stranger's datagram.
        let n = encode(
            0,
            &[Frame::new(0x7F0, &[0; 8]), Frame::new(0x7F1, &[0; 6])],
            &mut b,
        )
        .unwrap();
        peer.send_to(&b[..n], me).unwrap();
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(&b[..n], me).unwrap();
        let t = Duration::from_millis(500);
        assert_eq!(bus.recv(t).unwrap().unwrap().id, 0x7F0);
        assert_eq!(bus.recv(t).unwrap().unwrap().id, 0x7F1);
        // The kernel filters the stranger on the connected socket: nothing more.
        let next = bus.recv(Duration::from_millis(50)).unwrap();
        assert!(next.is_none_or(|f| f.id == FOREIGN_ID), "{next:?}");
        peer.send_to(&[9, 9, 9], me).unwrap();
        assert_eq!(bus.recv(t).unwrap().unwrap().id, FOREIGN_ID);
    }
}
