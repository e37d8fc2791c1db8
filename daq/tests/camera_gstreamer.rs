//! The GStreamer driver with `videotestsrc` (only with `--features gstreamer`): JPEG and
//! raw YUY2 pipelines deliver every buffer, stamped and sized; a bad pipeline and one
//! without an appsink fail with a message naming the fix.
#![cfg(feature = "gstreamer")]

use daq::drivers::camera::gstreamer::{self as gst_cam, GstConfig};
use daq::ring::{FrameProducer, Start};
use schemas::{Eye, FrameEncoding, FrameMeta};
use std::time::{Duration, Instant};

fn run_to_end(pipeline: &str, eye: Eye) -> Vec<(FrameMeta, Vec<u8>)> {
    let p = FrameProducer::<FrameMeta>::heap(64, 1 << 20).unwrap();
    let mut r = p.reader(Start::Oldest);
    let cam = gst_cam::start(GstConfig::new(eye, pipeline), p).unwrap();
    let t = Instant::now();
    let mut got = Vec::new();
    let mut buf = Vec::new();
    while cam.is_running() {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "pipeline did not end"
        );
        while let Some(f) = r.try_next(&mut buf) {
            got.push((f.meta, buf[..f.len].to_vec()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = cam.stop().unwrap();
    while let Some(f) = r.try_next(&mut buf) {
        got.push((f.meta, buf[..f.len].to_vec()));
    }
    assert_eq!(s.malformed, 0);
    assert_eq!(s.frames as usize, got.len());
    got
}

#[test]
fn videotestsrc_jpeg_frames_are_stamped_and_sized() {
    let got = run_to_end(
        "videotestsrc num-buffers=20 ! video/x-raw,width=320,height=240,framerate=30/1 ! \
         jpegenc ! appsink name=sink",
        Eye::Left,
    );
    assert_eq!(got.len(), 20);
    for (k, (m, b)) in got.iter().enumerate() {
        assert_eq!(m.seq, k as u64);
        assert_eq!(m.encoding(), Some(FrameEncoding::Jpeg));
        assert_eq!((m.width, m.height), (320, 240));
        assert!(b.starts_with(&[0xFF, 0xD8]));
        assert_eq!(m.device_time_ns, k as u64 * 1_000_000_000 / 30);
    }
    assert!(got.windows(2).all(|w| w[1].0.t_mono_ns >= w[0].0.t_mono_ns));
}

#[test]
fn videotestsrc_raw_yuyv() {
    let got = run_to_end(
        "videotestsrc num-buffers=5 ! video/x-raw,format=YUY2,width=64,height=48 ! appsink",
        Eye::Right,
    );
    assert_eq!(got.len(), 5);
    for (m, b) in &got {
        assert_eq!(m.encoding(), Some(FrameEncoding::Yuyv));
        assert_eq!(b.len(), 64 * 48 * 2);
        assert_eq!(m.eye(), Some(Eye::Right));
    }
}

#[test]
fn bad_pipelines_are_clear_errors() {
    let p = FrameProducer::<FrameMeta>::heap(4, 1024).unwrap();
    let e = gst_cam::start(GstConfig::new(Eye::Left, "nosuchelement ! appsink"), p)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("gst-inspect-1.0"), "{e}");
    let p = FrameProducer::<FrameMeta>::heap(4, 1024).unwrap();
    let e = gst_cam::start(GstConfig::new(Eye::Left, "videotestsrc ! fakesink"), p)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("appsink name=sink"), "{e}");
}
