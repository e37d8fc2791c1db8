//! MJPEG conformance: parse the multipart stream with a plain TcpStream and decode
//! frames with an independent JPEG decoder.

mod common;
use common::*;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use sim::render::{default_eye, Renderer};
use sim::world::{EpisodeSpec, JudgeConfig, World, WorldConfig};

fn camera_sim() -> (sim::Sim, SocketAddr, SocketAddr) {
    let mut s = bare();
    s.camera.enabled = true;
    let sim = start(s);
    let p = sim.ports().clone();
    (sim, p.camera.unwrap(), p.control.unwrap())
}

struct Mjpeg {
    r: BufReader<TcpStream>,
    boundary: String,
}

impl Mjpeg {
    fn open(addr: SocketAddr, path: &str) -> Mjpeg {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut r = BufReader::new(s);
        let mut status = String::new();
        r.read_line(&mut status).unwrap();
        assert!(status.starts_with("HTTP/1.1 200"), "{status}");
        let mut boundary = None;
        loop {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            let l = l.trim_end();
            if l.is_empty() {
                break;
            }
            if let Some(v) = l.strip_prefix("Content-Type: ") {
                assert!(v.starts_with("multipart/x-mixed-replace"), "{v}");
                boundary = Some(v.split("boundary=").nth(1).unwrap().to_string());
            }
        }
        Mjpeg {
            r,
            boundary: boundary.expect("boundary"),
        }
    }

    /// Next part: (headers, body). Returns None on timeout.
    fn part(&mut self) -> Option<(Vec<String>, Vec<u8>)> {
        let mut l = String::new();
        // Skip blank lines between parts.
        loop {
            l.clear();
            if self.r.read_line(&mut l).ok()? == 0 {
                return None;
            }
            if !l.trim().is_empty() {
                break;
            }
        }
        assert_eq!(l.trim_end(), format!("--{}", self.boundary));
        let mut headers = Vec::new();
        let mut len = None;
        loop {
            let mut h = String::new();
            self.r.read_line(&mut h).ok()?;
            let h = h.trim_end().to_string();
            if h.is_empty() {
                break;
            }
            if let Some(v) = h.strip_prefix("Content-Length: ") {
                len = Some(v.parse::<usize>().unwrap());
            }
            headers.push(h);
        }
        let mut body = vec![0u8; len.expect("Content-Length")];
        self.r.read_exact(&mut body).ok()?;
        Some((headers, body))
    }
}

fn decode(jpeg: &[u8]) -> (u16, u16, Vec<u8>) {
    let mut d = jpeg_decoder::Decoder::new(jpeg);
    let px = d.decode().expect("valid JPEG");
    let info = d.info().unwrap();
    (info.width, info.height, px)
}

#[test]
fn left_and_right_streams_decode() {
    let (_sim, cam, _) = camera_sim();
    let mut left = Mjpeg::open(cam, "/left");
    let mut right = Mjpeg::open(cam, "/right");
    let mut last_t = -1.0;
    for _ in 0..3 {
        let (h, body) = left.part().expect("left frame");
        assert!(h.iter().any(|x| x == "Content-Type: image/jpeg"));
        let t: f64 = h
            .iter()
            .find_map(|x| x.strip_prefix("X-Timestamp: "))
            .unwrap()
            .parse()
            .unwrap();
        assert!(t > last_t);
        last_t = t;
        let (w, hh, px) = decode(&body);
        assert_eq!((w, hh), (640, 480));
        assert_eq!(px.len(), 640 * 480 * 3);
    }
    let (_, lb) = left.part().unwrap();
    let (_, rb) = right.part().unwrap();
    let (_, _, l) = decode(&lb);
    let (_, _, r) = decode(&rb);
    let differ = l
        .iter()
        .zip(&r)
        .filter(|(a, b)| a.abs_diff(**b) > 40)
        .count();
    assert!(
        differ > 500,
        "the two eyes see from different viewpoints ({differ})"
    );
}

#[test]
fn single_jpeg_and_camera_stop_fault() {
    let (_sim, cam, control) = camera_sim();
    let (st, body) = get(cam, "/right.jpg");
    assert_eq!(st, 200);
    decode(&body);
    let mut s = Mjpeg::open(cam, "/left");
    s.part().expect("frame before the fault");
    let (st, _) = post(control, "/faults", r#"{"device":"camera","stopped":true}"#);
    assert_eq!(st, 200);
    s.r.get_ref()
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    // At most one frame already in flight, then nothing.
    let mut n = 0;
    while s.part().is_some() {
        n += 1;
        assert!(n <= 2, "camera kept sending");
    }
    let (st, _) = post(control, "/faults", r#"{"device":"camera","stopped":false}"#);
    assert_eq!(st, 200);
    let mut s = Mjpeg::open(cam, "/left");
    s.part().expect("frames again");
}

/// The camera's garbage, duplicate and reorder faults act on the MJPEG parts (they
/// were ignored for the camera): garbage parts that do not decode, frames sent twice,
/// frames sent after a later one; both eyes draw the same faults.
#[test]
fn camera_garbage_duplicate_and_reorder_faults_reach_the_stream() {
    let (_sim, cam, control) = camera_sim();
    let (st, _) = post(
        control,
        "/faults",
        r#"{"device":"camera","garbage":0.3,"duplicate":0.3,"reorder":0.3,"seed":9}"#,
    );
    assert_eq!(st, 200);
    let read = |path: &str| -> Vec<(f64, bool)> {
        let mut m = Mjpeg::open(cam, path);
        (0..40)
            .map(|_| {
                let (h, body) = m.part().expect("a part");
                let t: f64 = h
                    .iter()
                    .find_map(|x| x.strip_prefix("X-Timestamp: "))
                    .unwrap()
                    .parse()
                    .unwrap();
                let jpeg = jpeg_decoder::Decoder::new(&body[..]).decode().is_ok();
                (t, jpeg)
            })
            .collect()
    };
    let left = read("/left");
    let garbage = left.iter().filter(|p| !p.1).count();
    let frames: Vec<f64> = left.iter().filter(|p| p.1).map(|p| p.0).collect();
    let dup = frames.windows(2).filter(|w| w[1] == w[0]).count();
    let back = frames.windows(2).filter(|w| w[1] < w[0]).count();
    println!("40 parts: {garbage} garbage, {dup} repeated, {back} out of order");
    assert!(garbage > 0, "no garbage part");
    assert!(dup > 0, "no duplicated frame");
    assert!(back > 0, "no reordered frame");
}

fn count_target_red(r: &Renderer) -> usize {
    r.rgb
        .chunks_exact(3)
        .filter(|p| p[0] > 90 && p[1] < 40 && p[2] < 45)
        .count()
}

#[test]
fn flap_lift_is_visible_height_only_slightly() {
    let spec = EpisodeSpec::default();
    let w = World::new(&WorldConfig::default(), &spec, &JudgeConfig::default());
    let mut rs = w.render_state();
    let mut r = Renderer::new(640, 480, 40.0, default_eye());
    r.render(&rs);
    let flat = r.rgb.clone();
    let red_flat = count_target_red(&r);
    rs.flap_angle = 70f64.to_radians();
    r.render(&rs);
    let red_lifted = count_target_red(&r);
    assert!(
        red_flat < 50,
        "target hidden under the flat flap ({red_flat})"
    );
    assert!(
        red_lifted > 1000,
        "lifting uncovers the target ({red_lifted})"
    );
    // Height +10 mm: the pad looks a little bigger (closer), nothing more.
    let pad = |r: &Renderer| {
        r.rgb
            .chunks_exact(3)
            .filter(|p| p[0] > 150 && p[0] as i32 - p[1] as i32 > 40 && p[2] > 60)
            .count() as f64
    };
    rs.flap_angle = 0.0;
    r.render(&rs);
    let base = pad(&r);
    rs.pose.height += 0.010;
    r.render(&rs);
    let up = pad(&r);
    assert!(r.rgb != flat, "height changes the image");
    let ratio = up / base;
    assert!(ratio > 1.0 && ratio < 1.2, "pad area ratio {ratio}");
}
