//! Stereo camera: MJPEG over HTTP, one stream per eye on one port.
//!
//! - `GET /left`, `GET /right`: `multipart/x-mixed-replace; boundary=frame`, each part
//!   `--frame\r\nContent-Type: image/jpeg\r\nContent-Length: N\r\nX-Timestamp: <s>\r\n\r\n`
//!   followed by the JPEG and `\r\n`. `X-Timestamp` is seconds since the emulator started.
//! - `GET /left.jpg`, `GET /right.jpg`: the next single frame.
//!
//! Frames are rendered at `fps` with absolute deadlines, both eyes from the same world
//! snapshot, and only while someone is watching.

use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

use crate::error::SimError;
use crate::faults::Injector;
use crate::http::{self, Request};
use crate::pace::sleep_until;
use crate::render::{default_eye, Renderer};
use crate::shared::Shared;

/// MJPEG boundary string.
pub const BOUNDARY: &str = "frame";

#[derive(Default)]
struct Frames {
    seq: u64,
    t: f64,
    jpeg: [Arc<Vec<u8>>; 2],
}

struct Cam {
    frames: Mutex<Frames>,
    cv: Condvar,
    watchers: AtomicUsize,
}

pub(crate) fn spawn(shared: Arc<Shared>) -> Result<(Vec<JoinHandle<()>>, SocketAddr), SimError> {
    let cfg = shared.scenario.camera.clone();
    let listener = http::bind(&cfg.addr)?;
    let addr = listener
        .local_addr()
        .map_err(|e| SimError::io("local addr", e))?;
    let cam = Arc::new(Cam {
        frames: Mutex::new(Frames::default()),
        cv: Condvar::new(),
        watchers: AtomicUsize::new(0),
    });
    let mut threads = Vec::new();
    {
        let shared = shared.clone();
        let cam = cam.clone();
        threads.push(
            std::thread::Builder::new()
                .name("camera-render".into())
                .spawn(move || render_loop(shared, cam))
                .map_err(|e| SimError::io("spawn", e))?,
        );
    }
    let sh = shared.clone();
    let handler: http::Handler = Arc::new(move |req: Request, s: TcpStream| {
        serve_client(&sh, &cam, req, s);
    });
    threads.push(http::serve(
        "camera",
        listener,
        shared.shutdown.clone(),
        shared.stats.http_malformed.clone(),
        handler,
    ));
    Ok((threads, addr))
}

/// Encodes an RGB buffer as baseline JPEG (4:2:0).
pub fn encode_jpeg(rgb: &[u8], w: usize, h: usize, quality: u8, out: &mut Vec<u8>) -> bool {
    out.clear();
    let mut enc = Encoder::new(&mut *out, quality.clamp(1, 100));
    enc.set_sampling_factor(SamplingFactor::R_4_2_0);
    enc.encode(rgb, w as u16, h as u16, ColorType::Rgb).is_ok()
}

fn render_loop(shared: Arc<Shared>, cam: Arc<Cam>) {
    let cfg = shared.scenario.camera.clone();
    let fps = if cfg.fps.is_finite() {
        cfg.fps.clamp(0.1, 240.0)
    } else {
        30.0
    };
    let period = Duration::from_secs_f64(1.0 / fps);
    let eye = default_eye();
    let b = cfg.baseline_mm * 1e-3 / 2.0;
    let mut eyes = [
        Renderer::new(cfg.width, cfg.height, cfg.hfov_deg, eye.shifted(-b)),
        Renderer::new(cfg.width, cfg.height, cfg.hfov_deg, eye.shifted(b)),
    ];
    let mut inj = Injector::new("camera");
    let mut t0 = Instant::now();
    let mut k: u32 = 0;
    while !shared.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        inj.refresh(&shared.faults, now);
        let watching = cam.watchers.load(Ordering::Relaxed) > 0;
        if watching && !inj.silent(now) && !inj.drop_frame() {
            let (rs, t) = {
                let s = shared.slot();
                (
                    s.world.render_state(),
                    s.episode_start
                        .saturating_duration_since(shared.start)
                        .as_secs_f64()
                        + s.world.time(),
                )
            };
            let mut jpeg: [Vec<u8>; 2] =
                [Vec::with_capacity(64 * 1024), Vec::with_capacity(64 * 1024)];
            let mut ok = true;
            for (i, r) in eyes.iter_mut().enumerate() {
                r.render(&rs);
                let (w, h) = r.size();
                ok &= encode_jpeg(&r.rgb, w, h, cfg.quality, &mut jpeg[i]);
            }
            if ok {
                let [l, r] = jpeg;
                let mut f = cam.frames.lock().unwrap_or_else(|e| e.into_inner());
                f.seq += 1;
                f.t = t;
                f.jpeg = [Arc::new(l), Arc::new(r)];
                drop(f);
                cam.cv.notify_all();
                shared.stats.camera_frames.fetch_add(1, Ordering::Relaxed);
            }
        }
        k += 1;
        let mut next = t0 + period * k;
        let now = Instant::now();
        if next + period * 5 < now {
            t0 = now;
            k = 0;
            next = now;
        }
        sleep_until(next);
    }
    cam.cv.notify_all();
}

struct Watch<'a>(&'a Cam);
impl<'a> Watch<'a> {
    fn new(c: &'a Cam) -> Self {
        c.watchers.fetch_add(1, Ordering::Relaxed);
        Watch(c)
    }
}
impl Drop for Watch<'_> {
    fn drop(&mut self) {
        self.0.watchers.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Waits for a frame newer than `last`; `None` on shutdown.
fn next_frame(
    shared: &Shared,
    cam: &Cam,
    last: u64,
    eye: usize,
) -> Option<(u64, f64, Arc<Vec<u8>>)> {
    let mut f = cam.frames.lock().unwrap_or_else(|e| e.into_inner());
    while f.seq <= last {
        if shared.shutdown.load(Ordering::Relaxed) {
            return None;
        }
        f = cam
            .cv
            .wait_timeout(f, Duration::from_millis(200))
            .unwrap_or_else(|e| e.into_inner())
            .0;
    }
    Some((f.seq, f.t, f.jpeg[eye].clone()))
}

fn serve_client(shared: &Shared, cam: &Cam, req: Request, mut s: TcpStream) {
    if req.method != "GET" {
        http::respond(&mut s, 405, "text/plain", b"GET only\n");
        return;
    }
    let (eye, single) = match req.path.as_str() {
        "/left" => (0, false),
        "/right" => (1, false),
        "/left.jpg" => (0, true),
        "/right.jpg" => (1, true),
        "/" => {
            http::respond(
                &mut s,
                200,
                "text/html",
                b"<html><body><img src=\"/left\"> <img src=\"/right\"></body></html>\n",
            );
            return;
        }
        _ => {
            http::respond(&mut s, 404, "text/plain", b"streams: /left /right\n");
            return;
        }
    };
    let _w = Watch::new(cam);
    let mut last = cam.frames.lock().map(|f| f.seq).unwrap_or(0);
    if single {
        if let Some((_, _, j)) = next_frame(shared, cam, last, eye) {
            http::respond(&mut s, 200, "image/jpeg", &j);
        }
        return;
    }
    let head = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={BOUNDARY}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
    );
    if s.write_all(head.as_bytes()).is_err() {
        return;
    }
    let _ = s.set_write_timeout(Some(Duration::from_secs(2)));
    // Each client draws the same faults for the same frames (one seed per device), so
    // a stereo pair stays a pair.
    let mut inj = Injector::new("camera");
    let mut held: Option<(f64, Arc<Vec<u8>>)> = None;
    while let Some((seq, t, j)) = next_frame(shared, cam, last, eye) {
        last = seq;
        inj.refresh(&shared.faults, Instant::now());
        let f = inj.part_faults();
        if f.garbage {
            let g = inj.garbage_bytes();
            if write_part(&mut s, t, &g).is_err() {
                return;
            }
        }
        if f.reorder && held.is_none() {
            held = Some((t, j));
            continue;
        }
        let times = if f.duplicate { 2 } else { 1 };
        for _ in 0..times {
            if write_part(&mut s, t, &j).is_err() {
                return;
            }
        }
        if let Some((ht, hj)) = held.take() {
            if write_part(&mut s, ht, &hj).is_err() {
                return;
            }
        }
    }
}

/// One multipart part: the boundary, its headers (the frame's time as `X-Timestamp`),
/// the body.
fn write_part(s: &mut TcpStream, t: f64, body: &[u8]) -> std::io::Result<()> {
    let head = format!(
        "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nX-Timestamp: {t:.6}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes())?;
    s.write_all(body)?;
    s.write_all(b"\r\n")
}
