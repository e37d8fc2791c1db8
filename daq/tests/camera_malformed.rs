//! The MJPEG-over-HTTP driver against a test-side server that misbehaves: garbage,
//! truncated parts, parts beyond `max_frame_bytes`, odd boundaries, streams that end,
//! error statuses. Everything bad is counted and skipped; nothing panics; the driver
//! reconnects.

use daq::drivers::camera::mjpeg_http::{self, MjpegHttpConfig};
use daq::drivers::camera::CameraStats;
use daq::ring::{FrameProducer, Start};
use schemas::{Eye, FrameMeta};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn jpeg(w: usize, h: usize, seed: u8) -> Vec<u8> {
    let rgb: Vec<u8> = (0..w * h * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    let mut out = Vec::new();
    assert!(sim::camera::encode_jpeg(&rgb, w, h, 80, &mut out));
    out
}

/// A huge JPEG (noise compresses badly), larger than the test's 64 KiB slots.
fn huge_jpeg() -> Vec<u8> {
    let (w, h) = (640, 480);
    let mut x = 12345u32;
    let rgb: Vec<u8> = (0..w * h * 3)
        .map(|_| {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            (x >> 24) as u8
        })
        .collect();
    let mut out = Vec::new();
    assert!(sim::camera::encode_jpeg(&rgb, w, h, 95, &mut out));
    assert!(out.len() > 128 * 1024, "{}", out.len());
    out
}

fn part(delim: &str, j: &[u8], with_len: bool) -> Vec<u8> {
    let mut v = format!("{delim}\r\nContent-Type: image/jpeg\r\n").into_bytes();
    if with_len {
        v.extend_from_slice(format!("Content-Length: {}\r\n", j.len()).as_bytes());
    }
    v.extend_from_slice(b"\r\n");
    v.extend_from_slice(j);
    v.extend_from_slice(b"\r\n");
    v
}

fn head(boundary_param: &str) -> Vec<u8> {
    format!(
        "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={boundary_param}\r\n\
         Connection: close\r\n\r\n"
    )
    .into_bytes()
}

/// Serves `responses[k]` to the k-th connection (the last one to every later
/// connection), reading the request first. With `hold`, a connection stays open after
/// its bytes until the server stops.
struct Server {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<usize>>,
}

impl Server {
    fn start(responses: Vec<Vec<u8>>, hold: bool) -> Server {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.set_nonblocking(true).unwrap();
        let addr = l.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut k = 0;
            let mut held: Vec<TcpStream> = Vec::new();
            while !st.load(Ordering::Relaxed) {
                match l.accept() {
                    Ok((mut s, _)) => {
                        s.set_nonblocking(false).unwrap();
                        s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
                        let mut req = [0u8; 2048];
                        let _ = s.read(&mut req);
                        assert!(req.starts_with(b"GET /stream HTTP/1.1\r\n"));
                        let r = &responses[k.min(responses.len() - 1)];
                        let _ = s.write_all(r);
                        k += 1;
                        if hold {
                            held.push(s);
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
            k
        });
        Server {
            addr,
            stop,
            thread: Some(thread),
        }
    }

    fn stop(mut self) -> usize {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

fn config(addr: SocketAddr) -> MjpegHttpConfig {
    let mut c = MjpegHttpConfig::new(Eye::Right, addr, "/stream");
    c.stall_timeout = Duration::from_millis(300);
    c.backoff_min = Duration::from_millis(20);
    c.backoff_max = Duration::from_millis(100);
    c
}

fn wait_for(what: &str, st: &CameraStats, f: impl Fn(&CameraStats) -> bool) {
    let t = Instant::now();
    while !f(st) {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}: {:?}",
            st.snapshot()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn garbage_truncated_and_huge_parts_are_counted_and_skipped() {
    let good = jpeg(320, 240, 3);
    let huge = huge_jpeg();
    // Connection 1: boundary "frame", parts with and without length, then junk.
    let mut c1 = head("frame");
    c1.extend(b"this is a preamble with no newline --");
    c1.extend(part("--frame", &good, true)); // good 1
    c1.extend(b"\x00\x01garbage between parts\xff\xd8\xff\xd9\r\n");
    c1.extend(part("--frame", &good, false)); // good 2
    let mut t = part("--frame", &good, true);
    t.truncate(t.len() - 500); // truncated, length runs into the next part
    c1.extend(t); // malformed 1
    c1.extend(part("--frame", &good, true)); // good 3
    c1.extend(part("--frame", &huge, true)); // oversized 1
    c1.extend(part("--frame", &huge, false)); // oversized 2
    c1.extend(b"--frame\r\nContent-Type: text/plain\r\n\r\nnot an image\r\n"); // malformed 2
    c1.extend(b"--frame\r\nContent-Length: -5\r\n\r\n"); // malformed 3
    c1.extend(part("--frame", &good, false)); // good 4
    let mut t = part("--frame", &good, false);
    t.truncate(t.len() - 300);
    c1.extend(t); // cut off by the end of the stream: malformed 4
                  // Connection 2: parameter "--myb" used literally as the delimiter, LF only.
    let mut c2 = head("\"--myb\"");
    for _ in 0..3 {
        c2.extend(b"--myb\nContent-Type: image/jpeg\n\n");
        c2.extend(&good);
        c2.extend(b"\n");
    }
    // Later connections: a 404, then garbage that is not HTTP, then a good stream.
    let c3 = b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n".to_vec();
    let c4 = b"\xff\xfe\x00 not http at all\r\n\r\n".to_vec();
    let mut c5 = head("frame");
    for _ in 0..2 {
        c5.extend(part("--frame", &good, true));
    }
    let server = Server::start(vec![c1, c2, c3, c4, c5], false);

    let p = FrameProducer::<FrameMeta>::heap(64, 64 * 1024).unwrap();
    let mut r = p.reader(Start::Oldest);
    let cam = mjpeg_http::start(config(server.addr), p).unwrap();
    let st = cam.stats().clone();
    // 4 + 3 + 2 (the last response repeats for every later connection).
    wait_for("frames of five connections", &st, |s| {
        s.frames.load(Ordering::Relaxed) >= 9
    });
    let s = cam.stop().unwrap();
    let conns = server.stop();
    eprintln!("{s:?}, {conns} connections");
    assert!(s.connects >= 3);
    assert!(s.reconnects >= 2);
    assert_eq!(s.connect_failures, 2, "the 404 and the non-HTTP answer");
    assert_eq!(s.oversized, 2);
    // The first six streams: 4 malformed in connection 1; later good streams add none.
    assert_eq!(s.malformed, 4);
    let mut buf = Vec::new();
    let mut n = 0;
    while let Some(f) = r.try_next(&mut buf) {
        assert_eq!(&buf[..f.len], &good[..]);
        assert_eq!((f.meta.width, f.meta.height), (320, 240));
        assert_eq!(f.meta.seq, n);
        n += 1;
    }
    assert_eq!(n, s.frames);
}

#[test]
fn a_silent_server_is_a_stall_and_an_absent_one_a_connect_failure() {
    // Headers, one frame, then silence with the connection open.
    let mut c = head("frame");
    c.extend(part("--frame", &jpeg(64, 48, 1), true));
    let server = Server::start(vec![c], true);
    let p = FrameProducer::<FrameMeta>::heap(8, 64 * 1024).unwrap();
    let cam = mjpeg_http::start(config(server.addr), p).unwrap();
    let st = cam.stats().clone();
    wait_for("two stalls", &st, |s| s.stalls.load(Ordering::Relaxed) >= 2);
    let s = cam.stop().unwrap();
    assert!(
        s.frames >= 2 && s.reconnects >= 1 && s.malformed == 0,
        "{s:?}"
    );
    server.stop();

    // Nobody listens: connection refused, retried with backoff, stop still prompt.
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    drop(l);
    let p = FrameProducer::<FrameMeta>::heap(8, 64 * 1024).unwrap();
    let cam = mjpeg_http::start(config(addr), p).unwrap();
    let st = cam.stats().clone();
    wait_for("connect failures", &st, |s| {
        s.connect_failures.load(Ordering::Relaxed) >= 3
    });
    let t = Instant::now();
    let s = cam.stop().unwrap();
    assert!(t.elapsed() < Duration::from_secs(1));
    assert_eq!((s.frames, s.connects), (0, 0));
}

#[test]
fn bad_configuration_is_refused_with_a_message() {
    let p = FrameProducer::<FrameMeta>::heap(8, 1024).unwrap();
    let mut c = config("127.0.0.1:9".parse().unwrap());
    c.path = "no-slash".into();
    let e = mjpeg_http::start(c, p).err().unwrap().to_string();
    assert!(e.contains("path") && e.contains("rig file"), "{e}");
}

#[test]
fn basic_credentials_are_sent() {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let good = jpeg(32, 24, 5);
    let th = std::thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        let mut req = [0u8; 2048];
        let n = s.read(&mut req).unwrap();
        let text = String::from_utf8_lossy(&req[..n]).into_owned();
        let mut r = head("frame");
        r.extend(part("--frame", &good, true));
        s.write_all(&r).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        text
    });
    let mut c =
        MjpegHttpConfig::from_url(Eye::Left, &format!("http://operator:s3cret@{addr}/stream"))
            .unwrap();
    c.stall_timeout = Duration::from_secs(5);
    let p = FrameProducer::<FrameMeta>::heap(8, 64 * 1024).unwrap();
    let cam = mjpeg_http::start(c, p).unwrap();
    let st = cam.stats().clone();
    wait_for("a frame", &st, |s| s.frames.load(Ordering::Relaxed) >= 1);
    cam.stop().unwrap();
    let req = th.join().unwrap();
    // base64("operator:s3cret")
    assert!(
        req.contains("\r\nAuthorization: Basic b3BlcmF0b3I6czNjcmV0\r\n"),
        "{req}"
    );
    assert!(req.starts_with("GET /stream HTTP/1.1\r\n"), "{req}");
    assert!(req.contains(&format!("\r\nHost: {addr}\r\n")), "{req}");
}
