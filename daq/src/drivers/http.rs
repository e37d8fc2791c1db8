//! A tiny blocking HTTP/1.0 `GET` over a `TcpStream`, enough for a device's
//! configuration page (`netftapi2.xml`). HTTP/1.0 without keep-alive means the server
//! closes the connection after the body, so "read to the end" is the framing; no
//! chunked encoding can occur. One request at start-up does not justify an HTTP crate.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Largest response accepted (a configuration page is a few kB).
pub const MAX_RESPONSE: usize = 1 << 20;

/// `GET path` from `addr`; returns the status code and the body. Every step (connect,
/// each read, each write) is bounded by `timeout`, and the whole exchange by
/// `4 × timeout`.
pub fn get(addr: SocketAddr, path: &str, timeout: Duration) -> Result<(u16, Vec<u8>), String> {
    let deadline = Instant::now() + timeout * 4;
    let mut s = TcpStream::connect_timeout(&addr, timeout)
        .map_err(|e| format!("connect to {addr}: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .and_then(|_| s.set_write_timeout(Some(timeout)))
        .map_err(|e| format!("socket timeouts: {e}"))?;
    let req = format!(
        "GET {path} HTTP/1.0\r\nHost: {}\r\nConnection: close\r\nAccept: */*\r\n\r\n",
        addr.ip()
    );
    s.write_all(req.as_bytes())
        .map_err(|e| format!("send request: {e}"))?;
    let mut buf = Vec::with_capacity(8192);
    let mut chunk = [0u8; 4096];
    loop {
        if Instant::now() > deadline {
            return Err(format!("response took longer than {:?}", timeout * 4));
        }
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => {
                buf.extend_from_slice(&chunk[..n]);
                if buf.len() > MAX_RESPONSE {
                    return Err(format!("response larger than {MAX_RESPONSE} bytes"));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(format!("read response: {e}")),
        }
    }
    parse_response(&buf)
}

/// Splits a raw HTTP/1.x response into status and body.
pub fn parse_response(buf: &[u8]) -> Result<(u16, Vec<u8>), String> {
    let end = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .map(|p| (p, p + 4))
        .or_else(|| {
            buf.windows(2)
                .position(|w| w == b"\n\n")
                .map(|p| (p, p + 2))
        })
        .ok_or_else(|| "no end of HTTP headers in the response".to_string())?;
    let head = std::str::from_utf8(&buf[..end.0]).map_err(|_| "headers are not text")?;
    let status_line = head.lines().next().unwrap_or("");
    let mut parts = status_line.split_whitespace();
    let proto = parts.next().unwrap_or("");
    if !proto.starts_with("HTTP/") {
        return Err(format!("not an HTTP response: {status_line:?}"));
    }
    let code: u16 = parts
        .next()
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("bad status line {status_line:?}"))?;
    Ok((code, buf[end.1..].to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_status_and_body() {
        let (c, b) =
            parse_response(b"HTTP/1.0 200 OK\r\nContent-Type: text/xml\r\n\r\n<a/>").unwrap();
        assert_eq!(c, 200);
        assert_eq!(b, b"<a/>");
        let (c, b) = parse_response(b"HTTP/1.1 404 Not Found\n\nnope").unwrap();
        assert_eq!(c, 404);
        assert_eq!(b, b"nope");
        assert!(parse_response(b"garbage").is_err());
        assert!(parse_response(b"SMTP 200\r\n\r\n").is_err());
    }
}
