//! MJPEG over HTTP: IP cameras, mjpg-streamer, the simulator (`sim`'s `/left`, `/right`).
//!
//! One thread per eye: a blocking HTTP/1.1 `GET` over a `std` `TcpStream` with connect,
//! read and write timeouts, then a `multipart/x-mixed-replace` body parsed in place in
//! one buffer allocated at start (`max_frame_bytes` + 64 KiB). Each part's JPEG is kept
//! as it is; its size is read from the SOF marker; it is stamped with
//! `CLOCK_MONOTONIC` right after the read that brought its last byte, and pushed.
//!
//! Framing tolerated:
//! - the boundary from `Content-Type: multipart/x-mixed-replace; boundary=…`, quoted or
//!   not, with or without a leading `--` in the parameter, and delimiter lines with any
//!   number of leading dashes (`--b`, `b`, `----b`);
//! - parts with `Content-Length` (the JPEG is exactly that long; trailing bytes after
//!   EOI up to 8 are tolerated) or without it (the end is found by walking the JPEG's
//!   markers to its EOI, so the frame is stamped when it ends, not when the next
//!   boundary comes);
//! - `X-Timestamp: <seconds>` (mjpg-streamer, the simulator) becomes the frame's device
//!   time.
//!
//! Garbage, truncated parts and parts larger than the pool's slots are counted
//! ([`CameraStats::malformed`], [`CameraStats::oversized`]) and skipped; the parser
//! resynchronises on the next boundary. A stream that ends, fails or goes silent for
//! `stall_timeout` is reconnected with exponential backoff (counted in `reconnects`,
//! `stalls`, `connect_failures`). `Transfer-Encoding: chunked` is refused with a clear
//! message (no MJPEG camera found so far sends it; the request asks for
//! `Connection: close`).

use super::{
    frame_meta, inc, jpeg_size, sleep_unless_stopped, CameraError, CameraStats, CameraThread,
    JpegEnd, JpegScan,
};
use crate::ring::FrameProducer;
use schemas::clock::mono_now_ns;
use schemas::{Eye, FrameEncoding, FrameMeta};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Buffer space beyond the largest frame: headers, boundaries, the next read.
pub const HEADROOM: usize = 64 * 1024;
/// Largest header block accepted (HTTP response or part headers).
pub const MAX_HEADERS: usize = 16 * 1024;
/// Longest boundary (RFC 2046: 70 characters).
pub const MAX_BOUNDARY: usize = 70;

/// One eye's MJPEG stream.
#[derive(Clone, Debug)]
pub struct MjpegHttpConfig {
    /// Which eye this stream is.
    pub eye: Eye,
    /// The camera's HTTP server.
    pub addr: SocketAddr,
    /// The stream's path, e.g. `/left`, `/?action=stream` (mjpg-streamer),
    /// `/axis-cgi/mjpg/video.cgi`.
    pub path: String,
    /// `Host:` header; the address's IP when `None`.
    pub host: Option<String>,
    /// HTTP Basic credentials (user, password), as most IP cameras want.
    pub basic_auth: Option<(String, String)>,
    pub connect_timeout: Duration,
    /// No byte for this long: the stream is taken as stalled and reconnected.
    pub stall_timeout: Duration,
    /// First wait before a reconnection; doubles up to `backoff_max`, and starts again
    /// from `backoff_min` once a frame has arrived.
    pub backoff_min: Duration,
    pub backoff_max: Duration,
}

impl MjpegHttpConfig {
    pub fn new(eye: Eye, addr: SocketAddr, path: impl Into<String>) -> Self {
        MjpegHttpConfig {
            eye,
            addr,
            path: path.into(),
            host: None,
            basic_auth: None,
            connect_timeout: Duration::from_secs(2),
            stall_timeout: Duration::from_secs(2),
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(2),
        }
    }

    /// `http://addr/path` for messages (never the credentials).
    pub fn url(&self) -> String {
        format!("http://{}{}", self.addr, self.path)
    }

    /// From a URL `http://[user:password@]host[:port]/path` (the host is resolved
    /// now; port 80 by default).
    pub fn from_url(eye: Eye, url: &str) -> Result<Self, String> {
        use std::net::ToSocketAddrs;
        let rest = url
            .strip_prefix("http://")
            .ok_or_else(|| format!("{url:?}: only http:// URLs are supported"))?;
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, "/"),
        };
        let (auth, hostport) = match authority.rfind('@') {
            Some(i) => (Some(&authority[..i]), &authority[i + 1..]),
            None => (None, authority),
        };
        if hostport.is_empty() {
            return Err(format!("{url:?}: no host"));
        }
        let with_port = if hostport.starts_with('[') {
            if hostport.contains("]:") {
                hostport.to_string()
            } else {
                format!("{hostport}:80")
            }
        } else if hostport.contains(':') {
            hostport.to_string()
        } else {
            format!("{hostport}:80")
        };
        let addr = with_port
            .to_socket_addrs()
            .map_err(|e| format!("{url:?}: cannot resolve {with_port}: {e}"))?
            .next()
            .ok_or_else(|| format!("{url:?}: {with_port} resolves to no address"))?;
        let mut c = MjpegHttpConfig::new(eye, addr, path);
        c.host = Some(hostport.to_string());
        if let Some(a) = auth {
            let (u, p) = a.split_once(':').unwrap_or((a, ""));
            c.basic_auth = Some((u.to_string(), p.to_string()));
        }
        Ok(c)
    }
}

/// Standard base64 (RFC 4648, with padding), for the Basic credentials.
pub fn base64(data: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                out.push(T[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Starts the driver thread of one eye; frames go into `out`, whose slot size bounds
/// the frames accepted. Returns at once: a camera that is not up yet is retried with
/// backoff (watch [`CameraStats::connect_failures`]).
pub fn start(
    cfg: MjpegHttpConfig,
    out: FrameProducer<FrameMeta>,
) -> Result<CameraThread, CameraError> {
    let device = format!("{:?} MJPEG {}", cfg.eye, cfg.url());
    let bad = |msg: &str| CameraError::Config {
        device: device.clone(),
        msg: msg.to_string(),
    };
    if !cfg.path.starts_with('/') || cfg.path.bytes().any(|b| b <= b' ' || b == 0x7F) {
        return Err(bad(
            "the stream path must start with '/' and hold no spaces",
        ));
    }
    if cfg.stall_timeout.is_zero() || cfg.connect_timeout.is_zero() {
        return Err(bad("connect_timeout and stall_timeout must be positive"));
    }
    if cfg.backoff_min.is_zero() || cfg.backoff_max < cfg.backoff_min {
        return Err(bad("backoff_min must be positive and at most backoff_max"));
    }
    let name = match cfg.eye {
        Eye::Left => "cam-mjpeg-left",
        Eye::Right => "cam-mjpeg-right",
    };
    let dev = device.clone();
    CameraThread::spawn(device, name.into(), move |stop, stats| {
        run(cfg, dev, out, stop, stats)
    })
}

/// A multipart boundary, stored without its leading dashes.
#[derive(Clone, Copy)]
pub struct Boundary {
    b: [u8; MAX_BOUNDARY],
    len: usize,
}

impl std::fmt::Debug for Boundary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Boundary({:?})",
            String::from_utf8_lossy(self.as_bytes())
        )
    }
}

impl Boundary {
    /// From a `boundary=` parameter value (quotes and leading dashes removed).
    pub fn new(param: &[u8]) -> Option<Self> {
        let mut v = trim(param);
        if v.len() >= 2 && v[0] == b'"' && v[v.len() - 1] == b'"' {
            v = &v[1..v.len() - 1];
        }
        while let [b'-', rest @ ..] = v {
            v = rest;
        }
        if v.is_empty() || v.len() > MAX_BOUNDARY || v.iter().any(|c| !(b' '..=b'~').contains(c)) {
            return None;
        }
        let mut b = [0u8; MAX_BOUNDARY];
        b[..v.len()].copy_from_slice(v);
        Some(Boundary { b, len: v.len() })
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.b[..self.len]
    }
}

fn trim(mut v: &[u8]) -> &[u8] {
    while let [b' ' | b'\t', rest @ ..] = v {
        v = rest;
    }
    while let [rest @ .., b' ' | b'\t' | b'\r'] = v {
        v = rest;
    }
    v
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || hay.len() < needle.len() {
        return None;
    }
    let first = needle[0];
    let mut i = 0;
    while i + needle.len() <= hay.len() {
        let k = hay[i..=hay.len() - needle.len()]
            .iter()
            .position(|&b| b == first)?;
        i += k;
        if &hay[i..i + needle.len()] == needle {
            return Some(i);
        }
        i += 1;
    }
    None
}

/// End of a header block: (end of the last header line, start of what follows).
fn header_end(d: &[u8]) -> Option<(usize, usize)> {
    let crlf = find(d, b"\r\n\r\n").map(|p| (p, p + 4));
    let lf = find(d, b"\n\n").map(|p| (p, p + 2));
    match (crlf, lf) {
        (Some(a), Some(b)) => Some(if a.0 <= b.0 { a } else { b }),
        (a, b) => a.or(b),
    }
}

/// Header lines of a block, as (name, value) with blanks trimmed.
fn headers(block: &[u8]) -> impl Iterator<Item = (&[u8], &[u8])> {
    block.split(|&b| b == b'\n').filter_map(|line| {
        let c = line.iter().position(|&b| b == b':')?;
        Some((trim(&line[..c]), trim(&line[c + 1..])))
    })
}

fn parse_usize(v: &[u8]) -> Option<usize> {
    std::str::from_utf8(v).ok()?.parse().ok()
}

/// `X-Timestamp: 12.345678` → nanoseconds.
fn parse_seconds_ns(v: &[u8]) -> Option<u64> {
    let s: f64 = std::str::from_utf8(v).ok()?.parse().ok()?;
    (0.0..1.0e10).contains(&s).then(|| (s * 1e9).round() as u64)
}

/// What one step of the [`MultipartParser`] did, on the bytes it was given.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// Nothing more to do until more bytes arrive.
    Need,
    /// The first `n` bytes are done with (boundary line, headers, skipped data).
    Consumed(usize),
    /// A complete JPEG at `off..off + len`; consume `off + len` bytes after using it.
    Frame {
        off: usize,
        len: usize,
        device_time_ns: u64,
    },
    /// A part that is not a usable JPEG; `n` bytes consumed, resynchronising.
    Malformed(usize),
    /// A part larger than the largest frame; `n` bytes consumed, the rest is skipped.
    Oversized(usize),
}

#[derive(Clone, Copy, Debug)]
enum State {
    /// Looking for a delimiter line.
    Seek,
    /// Reading a part's headers.
    Headers,
    /// Reading a part's JPEG.
    Body {
        len: Option<usize>,
        device_time_ns: u64,
        end: JpegEnd,
    },
    /// Dropping an oversized part's remaining bytes.
    Skip { remaining: usize },
}

/// An incremental `multipart/x-mixed-replace` parser working in place on the caller's
/// buffer: `step` is given the unconsumed bytes (the same bytes again, longer, after
/// `Need`) and says what it found. It never allocates, and never asks for more than
/// `max_frame + MAX_HEADERS` unconsumed bytes.
#[derive(Clone, Debug)]
pub struct MultipartParser {
    boundary: Boundary,
    max_frame: usize,
    state: State,
}

impl MultipartParser {
    pub fn new(boundary: Boundary, max_frame: usize) -> Self {
        MultipartParser {
            boundary,
            max_frame,
            state: State::Seek,
        }
    }

    /// True while in the middle of a part (a stream ending here truncated it).
    pub fn in_part(&self) -> bool {
        matches!(self.state, State::Headers | State::Body { .. })
    }

    /// Back to looking for a boundary (a new connection).
    pub fn reset(&mut self) {
        self.state = State::Seek;
    }

    /// Finds a delimiter line: `-*boundary` at the start of a line (or `--boundary`
    /// anywhere), then `\r\n` or
    /// `--` (the closing delimiter). Returns (line start, end of the line) or the
    /// number of bytes that can be dropped while seeking.
    fn seek(&self, d: &[u8]) -> Result<(usize, usize), usize> {
        let b = self.boundary.as_bytes();
        let mut from = 0;
        while let Some(k) = find(&d[from..], b) {
            let p = from + k;
            let mut s = p;
            while s > 0 && d[s - 1] == b'-' {
                s -= 1;
            }
            // At the start of a line, or after "--" (a preamble without a newline).
            let at_line_start = s == 0 || d[s - 1] == b'\n' || p - s >= 2;
            if at_line_start {
                let rest = &d[p + b.len()..];
                match rest.iter().take(256).position(|&c| c == b'\n') {
                    Some(n) => {
                        let line = trim(&rest[..n]);
                        if line.is_empty() || line == b"--" {
                            return Ok((s, p + b.len() + n + 1));
                        }
                    }
                    None if rest.len() < 256 => return Err(s),
                    None => {}
                }
            }
            from = p + 1;
        }
        // Keep a tail that could be the start of a delimiter split across reads.
        Err(d.len().saturating_sub(b.len() + 260))
    }

    pub fn step(&mut self, d: &[u8]) -> Step {
        match self.state {
            State::Seek => match self.seek(d) {
                Ok((_, end)) => {
                    self.state = State::Headers;
                    Step::Consumed(end)
                }
                Err(0) => Step::Need,
                Err(n) => Step::Consumed(n),
            },
            State::Headers => {
                // Empty header block: the blank line right after the delimiter.
                let end = if d.starts_with(b"\r\n") {
                    Some((0, 2))
                } else if d.starts_with(b"\n") {
                    Some((0, 1))
                } else {
                    header_end(&d[..d.len().min(MAX_HEADERS)])
                };
                let Some((hend, body)) = end else {
                    if d.len() >= MAX_HEADERS {
                        self.state = State::Seek;
                        return Step::Malformed(0);
                    }
                    return Step::Need;
                };
                let mut len = None;
                let mut device_time_ns = 0;
                for (k, v) in headers(&d[..hend]) {
                    if k.eq_ignore_ascii_case(b"content-length") {
                        match parse_usize(v) {
                            Some(n) if n > 0 => len = Some(n),
                            _ => {
                                self.state = State::Seek;
                                return Step::Malformed(body);
                            }
                        }
                    } else if k.eq_ignore_ascii_case(b"x-timestamp") {
                        device_time_ns = parse_seconds_ns(v).unwrap_or(0);
                    }
                }
                match len {
                    Some(n) if n > self.max_frame => {
                        self.state = State::Skip { remaining: n };
                        Step::Oversized(body)
                    }
                    _ => {
                        self.state = State::Body {
                            len,
                            device_time_ns,
                            end: JpegEnd::new(),
                        };
                        Step::Consumed(body)
                    }
                }
            }
            State::Body {
                len: Some(n),
                device_time_ns,
                ..
            } => {
                if d.len() < n {
                    return Step::Need;
                }
                let part = &d[..n];
                // EOI at the end, allowing a few trailing bytes (CRLF counted in).
                let tail = n.saturating_sub(10);
                let eoi = part[tail..]
                    .windows(2)
                    .rposition(|w| w == [0xFF, 0xD9])
                    .map(|p| tail + p + 2);
                match eoi {
                    Some(jlen) if part.starts_with(&[0xFF, 0xD8]) => {
                        self.state = State::Seek;
                        Step::Frame {
                            off: 0,
                            len: jlen,
                            device_time_ns,
                        }
                    }
                    _ => {
                        // Truncated or garbage: the next boundary may be inside these
                        // `n` bytes, so consume nothing and let Seek find it.
                        self.state = State::Seek;
                        Step::Malformed(0)
                    }
                }
            }
            State::Body {
                len: None,
                device_time_ns,
                mut end,
            } => {
                // Tolerate blank lines between the headers and the JPEG.
                let skip = d.iter().take_while(|&&b| b == b'\r' || b == b'\n').count();
                if skip > 64 {
                    self.state = State::Seek;
                    return Step::Malformed(skip);
                }
                if skip == d.len() {
                    return Step::Need;
                }
                if skip > 0 {
                    return Step::Consumed(skip);
                }
                let r = end.scan(d);
                match r {
                    JpegScan::End(len) if len <= self.max_frame => {
                        self.state = State::Seek;
                        Step::Frame {
                            off: 0,
                            len,
                            device_time_ns,
                        }
                    }
                    JpegScan::End(len) => {
                        self.state = State::Seek;
                        Step::Oversized(len)
                    }
                    JpegScan::Invalid => {
                        self.state = State::Seek;
                        Step::Malformed(0)
                    }
                    JpegScan::Need if d.len() > self.max_frame => {
                        self.state = State::Seek;
                        Step::Oversized(d.len())
                    }
                    JpegScan::Need => {
                        self.state = State::Body {
                            len: None,
                            device_time_ns,
                            end,
                        };
                        Step::Need
                    }
                }
            }
            State::Skip { remaining } => {
                if d.is_empty() {
                    return Step::Need;
                }
                let n = remaining.min(d.len());
                self.state = if n == remaining {
                    State::Seek
                } else {
                    State::Skip {
                        remaining: remaining - n,
                    }
                };
                Step::Consumed(n)
            }
        }
    }
}

/// The status line and `Content-Type` of a response, checked for an MJPEG stream.
/// Returns the boundary and where the body starts.
pub fn parse_response_head(d: &[u8]) -> Result<Option<(Boundary, usize)>, String> {
    let Some((hend, body)) = header_end(&d[..d.len().min(MAX_HEADERS)]) else {
        if d.len() >= MAX_HEADERS {
            return Err(format!("no end of HTTP headers in {MAX_HEADERS} bytes"));
        }
        return Ok(None);
    };
    let head = &d[..hend];
    let status = head.split(|&b| b == b'\n').next().unwrap_or(b"");
    let status_s = String::from_utf8_lossy(trim(status)).into_owned();
    let mut it = status_s.split_whitespace();
    let proto = it.next().unwrap_or("");
    if !proto.starts_with("HTTP/") {
        return Err(format!("not an HTTP response: {status_s:?}"));
    }
    let code: u16 = it
        .next()
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("bad status line {status_s:?}"))?;
    if code != 200 {
        return Err(format!("HTTP status {code} ({status_s})"));
    }
    let mut boundary = None;
    let mut ctype = None;
    for (k, v) in headers(head) {
        if k.eq_ignore_ascii_case(b"transfer-encoding") && !v.eq_ignore_ascii_case(b"identity") {
            return Err(format!(
                "Transfer-Encoding {} is not supported",
                String::from_utf8_lossy(v)
            ));
        }
        if k.eq_ignore_ascii_case(b"content-type") {
            ctype = Some(String::from_utf8_lossy(v).into_owned());
            let lower = v.to_ascii_lowercase();
            if !lower.starts_with(b"multipart/") {
                continue;
            }
            for param in v.split(|&b| b == b';').skip(1) {
                let param = trim(param);
                if param.len() > 9 && param[..9].eq_ignore_ascii_case(b"boundary=") {
                    boundary = Boundary::new(&param[9..]);
                }
            }
        }
    }
    match (boundary, ctype) {
        (Some(b), _) => Ok(Some((b, body))),
        (None, Some(t)) => Err(format!(
            "Content-Type {t:?} is not multipart/x-mixed-replace with a boundary (is this the \
             stream path and not a single-image one?)"
        )),
        (None, None) => Err("no Content-Type in the response".into()),
    }
}

/// Why a connection's stream loop ended.
enum End {
    Stop,
    Eof,
    Stall,
    Error(std::io::Error),
}

fn connect(
    cfg: &MjpegHttpConfig,
    buf: &mut [u8],
) -> Result<(TcpStream, Boundary, usize, usize), String> {
    let mut s = TcpStream::connect_timeout(&cfg.addr, cfg.connect_timeout)
        .map_err(|e| format!("connect: {e}"))?;
    let poll = cfg.stall_timeout.min(Duration::from_millis(100));
    s.set_read_timeout(Some(poll))
        .and_then(|_| s.set_write_timeout(Some(cfg.connect_timeout)))
        .and_then(|_| s.set_nodelay(true))
        .map_err(|e| format!("socket options: {e}"))?;
    let host = cfg
        .host
        .clone()
        .unwrap_or_else(|| cfg.addr.ip().to_string());
    let auth = match &cfg.basic_auth {
        Some((u, p)) => format!(
            "Authorization: Basic {}\r\n",
            base64(format!("{u}:{p}").as_bytes())
        ),
        None => String::new(),
    };
    let req = format!(
        "GET {} HTTP/1.1\r\nHost: {host}\r\n{auth}User-Agent: forceact-daq\r\nAccept: \
         multipart/x-mixed-replace, */*\r\nConnection: close\r\n\r\n",
        cfg.path
    );
    s.write_all(req.as_bytes())
        .map_err(|e| format!("send request: {e}"))?;
    let deadline = Instant::now() + cfg.connect_timeout;
    let mut hi = 0;
    loop {
        if let Some((b, body)) = parse_response_head(&buf[..hi])? {
            return Ok((s, b, body, hi));
        }
        if Instant::now() > deadline {
            return Err(format!(
                "no complete response header within {:?}",
                cfg.connect_timeout
            ));
        }
        match s.read(&mut buf[hi..]) {
            Ok(0) => return Err("the server closed the connection before the headers".into()),
            Ok(n) => hi += n,
            Err(e) if super::super::net::is_timeout(&e) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(format!("read response: {e}")),
        }
    }
}

fn run(
    cfg: MjpegHttpConfig,
    device: String,
    mut out: FrameProducer<FrameMeta>,
    stop: Arc<AtomicBool>,
    stats: Arc<CameraStats>,
) {
    let max_frame = out.max_frame_bytes();
    let cap = max_frame + HEADROOM;
    let mut buf = vec![0u8; cap];
    let mut backoff = cfg.backoff_min;
    let mut seq = 0u64;
    let mut connected_once = false;
    while !stop.load(Ordering::Acquire) {
        out.beat(mono_now_ns());
        let (mut sock, boundary, lo, hi) = match connect(&cfg, &mut buf) {
            Ok(c) => c,
            Err(e) => {
                inc(&stats.connect_failures, 1);
                tracing::warn!("camera {device}: {e}; retrying in {backoff:?}");
                if sleep_unless_stopped(&stop, backoff) {
                    break;
                }
                backoff = (backoff * 2).min(cfg.backoff_max);
                continue;
            }
        };
        inc(&stats.connects, 1);
        if connected_once {
            inc(&stats.reconnects, 1);
        }
        connected_once = true;
        let frames_before = stats.frames.load(Ordering::Relaxed);
        let mut parser = MultipartParser::new(boundary, max_frame);
        let end = stream(
            &cfg,
            &mut sock,
            &mut parser,
            &mut buf,
            lo,
            hi,
            &mut out,
            &stop,
            &stats,
            &mut seq,
        );
        if parser.in_part() && !matches!(end, End::Stop) {
            // The stream ended in the middle of a part: that part is lost.
            inc(&stats.malformed, 1);
        }
        if stats.frames.load(Ordering::Relaxed) > frames_before {
            backoff = cfg.backoff_min;
        }
        match end {
            End::Stop => break,
            End::Eof => tracing::warn!("camera {device}: the stream ended; reconnecting"),
            End::Stall => {
                inc(&stats.stalls, 1);
                tracing::warn!(
                    "camera {device}: no data for {:?}; reconnecting",
                    cfg.stall_timeout
                );
            }
            End::Error(e) => {
                inc(&stats.read_errors, 1);
                tracing::warn!("camera {device}: read failed: {e}; reconnecting");
            }
        }
        drop(sock);
        if sleep_unless_stopped(&stop, backoff) {
            break;
        }
        backoff = (backoff * 2).min(cfg.backoff_max);
    }
}

/// The hot loop of one connection: read, stamp, parse in place, push.
#[allow(clippy::too_many_arguments)]
fn stream(
    cfg: &MjpegHttpConfig,
    sock: &mut TcpStream,
    parser: &mut MultipartParser,
    buf: &mut [u8],
    mut lo: usize,
    mut hi: usize,
    out: &mut FrameProducer<FrameMeta>,
    stop: &AtomicBool,
    stats: &CameraStats,
    seq: &mut u64,
) -> End {
    let cap = buf.len();
    let stall_ns = super::super::nanos(cfg.stall_timeout);
    let mut t_read = mono_now_ns();
    // The newest device time pushed on this connection (a restarted server may start
    // its clock again, so it is not carried over).
    let mut newest_device_ns = 0u64;
    inc(&stats.bytes, hi as u64);
    loop {
        loop {
            match parser.step(&buf[lo..hi]) {
                Step::Need => break,
                Step::Consumed(n) => lo += n,
                Step::Malformed(n) => {
                    inc(&stats.malformed, 1);
                    lo += n;
                }
                Step::Oversized(n) => {
                    inc(&stats.oversized, 1);
                    lo += n;
                }
                Step::Frame {
                    off,
                    len,
                    device_time_ns,
                } => {
                    let jpeg = &buf[lo + off..lo + off + len];
                    // A frame sent again, or after a later one: the video stays in time
                    // order and holds each frame once.
                    let stale = device_time_ns != 0 && device_time_ns <= newest_device_ns;
                    match jpeg_size(jpeg) {
                        Some(_) if stale => inc(&stats.stale, 1),
                        Some((w, h)) => {
                            newest_device_ns = newest_device_ns.max(device_time_ns);
                            let meta = frame_meta(
                                cfg.eye,
                                *seq,
                                t_read,
                                device_time_ns,
                                w,
                                h,
                                FrameEncoding::Jpeg,
                            );
                            if out.push(&meta, jpeg).is_ok() {
                                *seq += 1;
                                stats.frame(t_read, w, h);
                            } else {
                                inc(&stats.oversized, 1);
                            }
                        }
                        None => inc(&stats.malformed, 1),
                    }
                    lo += off + len;
                }
            }
        }
        if lo == hi {
            lo = 0;
            hi = 0;
        } else if cap - hi < HEADROOM / 4 {
            buf.copy_within(lo..hi, 0);
            hi -= lo;
            lo = 0;
        }
        if stop.load(Ordering::Acquire) {
            return End::Stop;
        }
        let now = mono_now_ns();
        out.beat(now);
        match sock.read(&mut buf[hi..]) {
            Ok(0) => return End::Eof,
            Ok(n) => {
                t_read = mono_now_ns();
                hi += n;
                inc(&stats.bytes, n as u64);
            }
            Err(e) if super::super::net::is_timeout(&e) => {
                if mono_now_ns().saturating_sub(t_read) > stall_ns {
                    return End::Stall;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return End::Error(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_jpeg::fake_jpeg;
    use super::*;

    /// Feeds `data` to a parser in chunks of `chunk` bytes, like the driver does, and
    /// returns (frames as (len, device time), malformed, oversized).
    fn run_parser(
        boundary: &str,
        data: &[u8],
        chunk: usize,
        max_frame: usize,
    ) -> (Vec<(usize, u64)>, u64, u64) {
        let mut p = MultipartParser::new(Boundary::new(boundary.as_bytes()).unwrap(), max_frame);
        let mut frames = Vec::new();
        let (mut mal, mut over) = (0, 0);
        let mut buf: Vec<u8> = Vec::new();
        let mut lo = 0;
        let mut fed = 0;
        loop {
            loop {
                match p.step(&buf[lo..]) {
                    Step::Need => {
                        // The parser never holds more than a frame and its headers.
                        assert!(buf.len() - lo <= max_frame + MAX_HEADERS + 512);
                        break;
                    }
                    Step::Consumed(n) => lo += n,
                    Step::Malformed(n) => {
                        mal += 1;
                        lo += n
                    }
                    Step::Oversized(n) => {
                        over += 1;
                        lo += n
                    }
                    Step::Frame {
                        off,
                        len,
                        device_time_ns,
                    } => {
                        let j = &buf[lo + off..lo + off + len];
                        assert_eq!(&j[..2], &[0xFF, 0xD8]);
                        assert_eq!(&j[len - 2..], &[0xFF, 0xD9]);
                        frames.push((len, device_time_ns));
                        lo += off + len;
                    }
                }
            }
            if fed == data.len() {
                break;
            }
            let n = chunk.min(data.len() - fed);
            buf.extend_from_slice(&data[fed..fed + n]);
            fed += n;
        }
        (frames, mal, over)
    }

    fn part(b: &str, j: &[u8], with_len: bool, ts: Option<&str>) -> Vec<u8> {
        let mut v = format!("--{b}\r\nContent-Type: image/jpeg\r\n").into_bytes();
        if with_len {
            v.extend_from_slice(format!("Content-Length: {}\r\n", j.len()).as_bytes());
        }
        if let Some(t) = ts {
            v.extend_from_slice(format!("X-Timestamp: {t}\r\n").as_bytes());
        }
        v.extend_from_slice(b"\r\n");
        v.extend_from_slice(j);
        v.extend_from_slice(b"\r\n");
        v
    }

    #[test]
    fn urls_and_basic_auth() {
        assert_eq!(
            base64(b"Aladdin:open sesame"),
            "QWxhZGRpbjpvcGVuIHNlc2FtZQ=="
        );
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"a"), "YQ==");
        assert_eq!(base64(b"ab"), "YWI=");
        let c = MjpegHttpConfig::from_url(Eye::Left, "http://127.0.0.1:8090/left").unwrap();
        assert_eq!(c.addr, "127.0.0.1:8090".parse().unwrap());
        assert_eq!(c.path, "/left");
        assert!(c.basic_auth.is_none());
        let c = MjpegHttpConfig::from_url(
            Eye::Right,
            "http://root:pa:ss@127.0.0.1/axis-cgi/mjpg/video.cgi?camera=1",
        )
        .unwrap();
        assert_eq!(c.addr.port(), 80);
        assert_eq!(c.path, "/axis-cgi/mjpg/video.cgi?camera=1");
        assert_eq!(
            c.basic_auth,
            Some(("root".to_string(), "pa:ss".to_string()))
        );
        assert!(!c.url().contains("pa:ss"));
        let c = MjpegHttpConfig::from_url(Eye::Left, "http://[::1]:81").unwrap();
        assert_eq!((c.addr.port(), c.path.as_str()), (81, "/"));
        assert!(MjpegHttpConfig::from_url(Eye::Left, "rtsp://x/y").is_err());
        assert!(MjpegHttpConfig::from_url(Eye::Left, "http:///path").is_err());
    }

    #[test]
    fn boundary_parameter_forms() {
        for p in ["frame", "--frame", "\"frame\"", " \"--frame\""] {
            assert_eq!(Boundary::new(p.as_bytes()).unwrap().as_bytes(), b"frame");
        }
        assert!(Boundary::new(b"").is_none());
        assert!(Boundary::new(b"--").is_none());
        assert!(Boundary::new(&[b'x'; 71]).is_none());
    }

    #[test]
    fn response_heads() {
        let h = b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace;boundary=boundarydonotcross\r\n\r\n--bound";
        let (b, body) = parse_response_head(h).unwrap().unwrap();
        assert_eq!(b.as_bytes(), b"boundarydonotcross");
        assert_eq!(&h[body..], b"--bound");
        let h = b"HTTP/1.1 200 OK\r\ncontent-type: Multipart/X-Mixed-Replace; charset=x; BOUNDARY=\"--myboundary\"\r\n\r\n";
        assert_eq!(
            parse_response_head(h).unwrap().unwrap().0.as_bytes(),
            b"myboundary"
        );
        assert!(parse_response_head(b"HTTP/1.1 200 OK\r\nContent-Ty")
            .unwrap()
            .is_none());
        let e = parse_response_head(b"HTTP/1.1 404 Not Found\r\n\r\n").unwrap_err();
        assert!(e.contains("404"), "{e}");
        let e = parse_response_head(b"HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\n\r\n")
            .unwrap_err();
        assert!(e.contains("single-image"), "{e}");
        let e = parse_response_head(
            b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\nContent-Type: multipart/x-mixed-replace; boundary=a\r\n\r\n",
        )
        .unwrap_err();
        assert!(e.contains("chunked"), "{e}");
        assert!(parse_response_head(b"SSH-2.0-OpenSSH\r\n\r\n").is_err());
    }

    #[test]
    fn parts_with_and_without_length_in_any_chunking() {
        let j1 = fake_jpeg(640, 480, 3000);
        let j2 = fake_jpeg(320, 240, 1000);
        let mut s = b"\r\n".to_vec();
        s.extend(part("frame", &j1, true, Some("1.500000")));
        s.extend(part("frame", &j2, false, None));
        s.extend(part("frame", &j1, false, Some("2.25")));
        s.extend(part("frame", &j2, true, None));
        for chunk in [1, 7, 100, 4096, 1 << 20] {
            let (f, mal, over) = run_parser("frame", &s, chunk, 1 << 16);
            assert_eq!(
                f,
                vec![
                    (j1.len(), 1_500_000_000),
                    (j2.len(), 0),
                    (j1.len(), 2_250_000_000),
                    (j2.len(), 0)
                ],
                "chunk {chunk}"
            );
            assert_eq!((mal, over), (0, 0), "chunk {chunk}");
        }
    }

    #[test]
    fn dash_variants_and_lf_only() {
        let j = fake_jpeg(64, 48, 200);
        // Parameter "--myb", delimiter "--myb" (i.e. the parameter literally).
        let mut s = Vec::new();
        for _ in 0..3 {
            s.extend(b"--myb\nContent-Length: ");
            s.extend(j.len().to_string().as_bytes());
            s.extend(b"\n\n");
            s.extend(&j);
            s.extend(b"\n");
        }
        let (f, mal, _) = run_parser("--myb", &s, 33, 1 << 16);
        assert_eq!((f.len(), mal), (3, 0));
        // "----myb" delimiters with boundary "myb", no headers at all.
        let mut s = Vec::new();
        for _ in 0..2 {
            s.extend(b"----myb\r\n\r\n");
            s.extend(&j);
        }
        let (f, mal, _) = run_parser("myb", &s, 5, 1 << 16);
        assert_eq!((f.len(), mal), (2, 0));
    }

    #[test]
    fn garbage_truncated_and_oversized_are_counted_and_skipped() {
        let j = fake_jpeg(64, 48, 500);
        let big = fake_jpeg(64, 48, 40_000);
        let mut s = b"garbage before the first boundary \xff\xd8\xff".to_vec();
        s.extend(part("b", &j, true, None)); // ok 1
                                             // Truncated part, with a length that runs into the next part.
        let mut t = part("b", &j, true, None);
        t.truncate(t.len() - 200);
        s.extend(t);
        s.extend(part("b", &j, true, None)); // ok 2 (recovered)
                                             // Truncated part without length.
        let mut t = part("b", &j, false, None);
        t.truncate(t.len() - 100);
        s.extend(t);
        s.extend(part("b", &j, false, None)); // ok 3
                                              // Garbage parts.
        s.extend(b"--b\r\nContent-Type: text/plain\r\n\r\nhello\r\n");
        s.extend(b"--b\r\nContent-Length: banana\r\n\r\n");
        s.extend(part("b", &j, true, None)); // ok 4
                                             // Oversized, with and without a length.
        s.extend(part("b", &big, true, None));
        s.extend(part("b", &big, false, None));
        s.extend(part("b", &j, false, None)); // ok 5
        for chunk in [3, 1000, 1 << 20] {
            let (f, mal, over) = run_parser("b", &s, chunk, 16 * 1024);
            assert_eq!(f.len(), 5, "chunk {chunk}: {f:?}");
            assert!(f.iter().all(|&(l, _)| l == j.len()));
            assert_eq!(mal, 4, "chunk {chunk}");
            assert_eq!(over, 2, "chunk {chunk}");
        }
    }

    #[test]
    fn pure_garbage_never_accumulates() {
        let mut g = Vec::new();
        let mut x = 1u32;
        for _ in 0..200_000 {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            g.push((x >> 24) as u8);
        }
        let (f, _, _) = run_parser("frame", &g, 4096, 8192);
        assert!(f.is_empty());
    }
}
