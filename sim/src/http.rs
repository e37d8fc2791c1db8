//! A deliberately small HTTP/1.1 server and client on std `TcpListener` / `TcpStream`.
//!
//! Why not a crate: the camera needs long-lived `multipart/x-mixed-replace` responses
//! written frame by frame from its own thread, the ATI page and the control API need a
//! handful of GET/POST routes on loopback. Thread per connection, `Connection: close`,
//! bounded header and body sizes; malformed requests get a 400 and are counted.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crate::error::SimError;

const MAX_HEAD: usize = 16 * 1024;
const MAX_BODY: usize = 256 * 1024;

/// A parsed request.
#[derive(Debug, Clone)]
pub struct Request {
    /// `GET`, `POST`, ...
    pub method: String,
    /// Path without the query.
    pub path: String,
    /// Raw query string (after `?`), may be empty.
    pub query: String,
    /// Body bytes.
    pub body: Vec<u8>,
}

impl Request {
    /// Value of a query parameter.
    pub fn param(&self, key: &str) -> Option<&str> {
        self.query.split('&').find_map(|kv| {
            let mut it = kv.splitn(2, '=');
            (it.next() == Some(key)).then(|| it.next().unwrap_or(""))
        })
    }
}

/// Reads one request. `None` on a malformed or truncated request.
pub fn read_request(stream: &mut TcpStream) -> Option<Request> {
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    let head_end = loop {
        if let Some(p) = find(&buf, b"\r\n\r\n") {
            break p;
        }
        if buf.len() > MAX_HEAD {
            return None;
        }
        let n = stream.read(&mut chunk).ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = std::str::from_utf8(&buf[..head_end]).ok()?;
    let mut lines = head.split("\r\n");
    let mut rl = lines.next()?.split(' ');
    let method = rl.next()?.to_string();
    let target = rl.next()?;
    if !rl.next()?.starts_with("HTTP/1.") {
        return None;
    }
    let mut len = 0usize;
    for l in lines {
        let (k, v) = l.split_once(':')?;
        if k.trim().eq_ignore_ascii_case("content-length") {
            len = v.trim().parse().ok()?;
        }
    }
    if len > MAX_BODY {
        return None;
    }
    let mut body = buf[head_end + 4..].to_vec();
    while body.len() < len {
        let n = stream.read(&mut chunk).ok()?;
        if n == 0 {
            return None;
        }
        body.extend_from_slice(&chunk[..n]);
    }
    body.truncate(len);
    let (path, query) = match target.split_once('?') {
        Some((p, q)) => (p.to_string(), q.to_string()),
        None => (target.to_string(), String::new()),
    };
    Some(Request {
        method,
        path,
        query,
        body,
    })
}

fn find(h: &[u8], n: &[u8]) -> Option<usize> {
    h.windows(n.len()).position(|w| w == n)
}

/// Writes a complete response and closes.
pub fn respond(stream: &mut TcpStream, status: u16, content_type: &str, body: &[u8]) {
    let reason = match status {
        200 => "OK",
        302 => "Found",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        _ => "Error",
    };
    let head = format!(
        "HTTP/1.1 {status} {reason}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    let _ = stream.write_all(head.as_bytes());
    let _ = stream.write_all(body);
    let _ = stream.flush();
}

/// JSON response helper.
pub fn respond_json<T: serde::Serialize>(stream: &mut TcpStream, status: u16, v: &T) {
    let body = serde_json::to_vec(v).unwrap_or_else(|_| b"{}".to_vec());
    respond(stream, status, "application/json", &body);
}

/// Handler type: gets the request and owns the stream (may keep it open).
pub type Handler = Arc<dyn Fn(Request, TcpStream) + Send + Sync>;

/// Serves `listener` until `shutdown`, one thread per connection.
pub fn serve(
    name: &'static str,
    listener: TcpListener,
    shutdown: Arc<AtomicBool>,
    bad: Arc<AtomicU64>,
    handler: Handler,
) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name(format!("{name}-http"))
        .spawn(move || {
            let _ = listener.set_nonblocking(true);
            while !shutdown.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((mut s, _)) => {
                        let _ = s.set_nonblocking(false);
                        let _ = s.set_nodelay(true);
                        let h = handler.clone();
                        let bad = bad.clone();
                        let _ = std::thread::Builder::new()
                            .name(format!("{name}-conn"))
                            .spawn(move || match read_request(&mut s) {
                                Some(r) => h(r, s),
                                None => {
                                    bad.fetch_add(1, Ordering::Relaxed);
                                    respond(&mut s, 400, "text/plain", b"bad request\n");
                                }
                            });
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        })
        .expect("spawn http thread")
}

/// Binds a TCP listener.
pub fn bind(addr: &str) -> Result<TcpListener, SimError> {
    TcpListener::bind(addr).map_err(|e| SimError::io(format!("binding TCP {addr}"), e))
}

/// Minimal client: one request, `Connection: close`, returns (status, body).
pub fn request(
    addr: impl ToSocketAddrs,
    method: &str,
    path: &str,
    body: &[u8],
    timeout: Duration,
) -> Result<(u16, Vec<u8>), SimError> {
    let addr: SocketAddr = addr
        .to_socket_addrs()
        .map_err(|e| SimError::io("resolving", e))?
        .next()
        .ok_or_else(|| SimError::Protocol("no address".into()))?;
    let mut s = TcpStream::connect_timeout(&addr, timeout)
        .map_err(|e| SimError::io(format!("connecting {addr}"), e))?;
    let _ = s.set_read_timeout(Some(timeout));
    let _ = s.set_nodelay(true);
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes())
        .and_then(|_| s.write_all(body))
        .map_err(|e| SimError::io("sending request", e))?;
    let mut out = Vec::new();
    s.read_to_end(&mut out)
        .map_err(|e| SimError::io("reading response", e))?;
    let end = find(&out, b"\r\n\r\n").ok_or_else(|| SimError::Protocol("no header end".into()))?;
    let head = std::str::from_utf8(&out[..end]).map_err(|_| SimError::Protocol("head".into()))?;
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| SimError::Protocol(format!("bad status line {head:?}")))?;
    Ok((status, out[end + 4..].to_vec()))
}
