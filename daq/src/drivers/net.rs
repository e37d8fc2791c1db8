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
