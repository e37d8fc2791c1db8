//! Socket helpers shared by the UDP drivers.

use super::DriverError;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::time::Duration;

/// Binds `addr`, sets a read timeout and asks for a receive buffer of `rcvbuf` bytes
/// (the kernel may grant less; that is not an error).
pub(crate) fn bind_udp(
    device: &str,
    addr: SocketAddr,
    read_timeout: Duration,
    rcvbuf: usize,
) -> Result<UdpSocket, DriverError> {
    let sock = UdpSocket::bind(addr).map_err(|source| DriverError::Bind {
        device: device.to_owned(),
        addr,
        source,
    })?;
    sock.set_read_timeout(Some(read_timeout.max(Duration::from_micros(100))))
        .map_err(|source| DriverError::Socket {
            device: device.to_owned(),
            what: "read timeout",
            source,
        })?;
    if rcvbuf > 0 {
        let v: libc::c_int = rcvbuf.min(i32::MAX as usize) as libc::c_int;
        // SAFETY: a valid socket fd and a pointer to a c_int of the stated size.
        unsafe {
            libc::setsockopt(
                sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&v as *const libc::c_int).cast(),
                size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
    Ok(sock)
}

/// True for the errors a read timeout produces.
pub(crate) fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

/// Which sender a UDP driver listens to (neither the ATI box nor sawSocketStreamer
/// authenticates, so this is what keeps a local process from feeding or diverting a
/// stream). Datagrams must come from the device's IP; the first one pins its port (or
/// the configured port is the only one); any other source is foreign, counted and
/// dropped. A new port is taken only after the pinned sender has been silent for
/// `repin_after_ns`: a device that restarts sends from a new ephemeral port, a forger
/// beside a live device gets nothing.
#[derive(Clone, Debug)]
pub struct PeerPin {
    ip: std::net::IpAddr,
    fixed_port: Option<u16>,
    pinned: Option<u16>,
    last_ns: u64,
    repin_after_ns: u64,
    repins: u64,
}

impl PeerPin {
    pub fn new(ip: std::net::IpAddr, fixed_port: Option<u16>, repin_after: Duration) -> Self {
        PeerPin {
            ip,
            fixed_port,
            pinned: fixed_port,
            last_ns: 0,
            repin_after_ns: repin_after.as_nanos().min(u64::MAX as u128) as u64,
            repins: 0,
        }
    }

    /// Whether the datagram from `from` at `now_ns` is the device's; updates the pin.
    pub fn accept(&mut self, from: SocketAddr, now_ns: u64) -> bool {
        if from.ip() != self.ip {
            return false;
        }
        let ok = match (self.fixed_port, self.pinned) {
            (Some(p), _) => from.port() == p,
            (None, Some(p)) if p == from.port() => true,
            (None, Some(_)) if now_ns.saturating_sub(self.last_ns) > self.repin_after_ns => {
                self.repins += 1;
                true
            }
            (None, Some(_)) => false,
            (None, None) => true,
        };
        if ok {
            self.pinned = Some(from.port());
            self.last_ns = now_ns;
        }
        ok
    }

    /// The device's address as pinned (where replies and commands go), if known.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.pinned.map(|p| SocketAddr::new(self.ip, p))
    }

    /// When the pinned sender was last heard (0: never).
    pub fn last_ns(&self) -> u64 {
        self.last_ns
    }

    /// Times the pin moved to a new port after a silence.
    pub fn repins(&self) -> u64 {
        self.repins
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_first_sender_is_pinned_and_a_second_one_is_foreign_while_it_talks() {
        let dev: SocketAddr = "10.0.0.5:40000".parse().unwrap();
        let forger: SocketAddr = "10.0.0.5:40001".parse().unwrap();
        let other_ip: SocketAddr = "10.0.0.6:40000".parse().unwrap();
        let mut p = PeerPin::new(dev.ip(), None, Duration::from_millis(100));
        assert!(p.accept(dev, 10 * MS));
        assert_eq!(p.peer(), Some(dev));
        for i in 0..50 {
            // The forger interleaved with the device, however fast: never accepted.
            assert!(!p.accept(forger, 11 * MS + i * MS));
            assert!(p.accept(dev, 11 * MS + i * MS));
        }
        assert!(!p.accept(other_ip, 70 * MS));
        // The device silent for 100 ms: still pinned at exactly the limit...
        assert!(!p.accept(forger, 160 * MS));
        // ...and after it, the new port is taken (the device restarted).
        assert!(p.accept(forger, 161 * MS));
        assert_eq!((p.peer(), p.repins()), (Some(forger), 1));
        assert!(!p.accept(dev, 162 * MS));
    }

    #[test]
    fn a_configured_port_is_the_only_one() {
        let dev: SocketAddr = "10.0.0.5:49152".parse().unwrap();
        let mut p = PeerPin::new(dev.ip(), Some(49152), Duration::from_millis(1));
        assert_eq!(p.peer(), Some(dev), "known before any datagram");
        assert!(!p.accept("10.0.0.5:50000".parse().unwrap(), 0));
        assert!(!p.accept("10.0.0.5:50000".parse().unwrap(), 10_000 * MS));
        assert!(p.accept(dev, 10_001 * MS));
        assert_eq!(p.repins(), 0);
    }
}
