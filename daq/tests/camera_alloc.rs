//! The MJPEG-over-HTTP hot loop does not allocate after warm-up: a counting global
//! allocator watches the whole process while the driver receives hundreds of frames
//! (with and without `Content-Length`) from a test server that writes pre-built bytes.

use daq::drivers::camera::mjpeg_http::{self, MjpegHttpConfig};
use daq::ring::FrameProducer;
use schemas::{Eye, FrameMeta};
use std::alloc::{GlobalAlloc, Layout, System};
use std::io::{Read, Write};
use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

// One test function, so no other test thread allocates while we count.
#[test]
fn mjpeg_hot_loop_does_not_allocate() {
    let (w, h) = (320usize, 240usize);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 253) as u8).collect();
    let mut j = Vec::new();
    assert!(sim::camera::encode_jpeg(&rgb, w, h, 80, &mut j));
    // One block of 20 parts, alternating framing, written again and again; each pass
    // rewrites the parts' fixed-width timestamps in place (time moves on, as a camera's
    // does: a repeated time is a stale frame the driver skips), allocating nothing.
    let mut block = Vec::new();
    let mut stamps = Vec::new();
    for k in 0..20 {
        block.extend_from_slice(b"--frame\r\nContent-Type: image/jpeg\r\n");
        if k % 2 == 0 {
            block.extend_from_slice(format!("Content-Length: {}\r\n", j.len()).as_bytes());
        }
        block.extend_from_slice(b"X-Timestamp: ");
        stamps.push(block.len());
        block.extend_from_slice(format!("{k:010}.5\r\n\r\n").as_bytes());
        block.extend_from_slice(&j);
        block.extend_from_slice(b"\r\n");
    }
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let server = std::thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        let mut req = [0u8; 1024];
        let _ = s.read(&mut req);
        s.write_all(
            b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=frame\r\n\r\n",
        )
        .unwrap();
        // From here on this thread only rewrites digits and writes bytes: no allocation.
        let mut pass = 0u64;
        while !st.load(Ordering::Relaxed) {
            for (k, &at) in stamps.iter().enumerate() {
                let mut t = pass * 20 + k as u64;
                for d in block[at..at + 10].iter_mut().rev() {
                    *d = b'0' + (t % 10) as u8;
                    t /= 10;
                }
            }
            pass += 1;
            if s.write_all(&block).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    });

    let p = FrameProducer::<FrameMeta>::heap(8, 256 * 1024).unwrap();
    let cam = mjpeg_http::start(MjpegHttpConfig::new(Eye::Left, addr, "/stream"), p).unwrap();
    let stats = cam.stats().clone();
    let wait_frames = |n: u64| {
        let t = Instant::now();
        while stats.frames.load(Ordering::Relaxed) < n {
            assert!(t.elapsed() < Duration::from_secs(20), "only {:?}", stats);
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    wait_frames(100);
    let before = ALLOCS.load(Ordering::Relaxed);
    let f0 = stats.frames.load(Ordering::Relaxed);
    wait_frames(f0 + 1000);
    let after = ALLOCS.load(Ordering::Relaxed);
    let f1 = stats.frames.load(Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    let s = cam.stop().unwrap();
    server.join().unwrap();
    assert_eq!(
        after - before,
        0,
        "{} allocations during {} frames",
        after - before,
        f1 - f0
    );
    assert_eq!(s.malformed, 0);
    assert_eq!(s.connects, 1);
    // And the counter does count.
    let before = ALLOCS.load(Ordering::Relaxed);
    let v = std::hint::black_box(Box::new([1u8; 10]));
    assert!(ALLOCS.load(Ordering::Relaxed) > before && v[0] == 1);
}
