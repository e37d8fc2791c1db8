//! The CAN driver's hot loop over a cannelloni tunnel (UDP) does not allocate after
//! warm-up: a counting global allocator watches the whole process while the driver
//! polls a loopback peer that answers every gauge read with one pre-built datagram
//! (both gauge frames) and, every 50th read, also sends a datagram that does not parse,
//! which the driver counts as foreign.

use daq::drivers::ati::can::cannelloni::{self, UdpCanBus};
use daq::drivers::ati::can::{can_id, AtiCan, AtiCanConfig, CanCalibration, Frame};
use daq::ring::Producer;
use schemas::WrenchSample;
use std::alloc::{GlobalAlloc, Layout, System};
use std::net::UdpSocket;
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

fn wait(what: &str, f: impl Fn() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(30), "timed out: {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn the_cannelloni_hot_loop_does_not_allocate() {
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut m = [[0f32; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let mut cfg = AtiCanConfig::new(format!("udp://{}", peer.local_addr().unwrap()), 0x7F);
    cfg.poll_hz = 2000.0;
    cfg.calibration = Some(CanCalibration {
        matrix: m,
        counts_per_force: 1,
        counts_per_torque: 1,
        force_unit: 2,
        torque_unit: 3,
        serial: String::new(),
        firmware: (0, 0, 0),
    });
    let bus = UdpCanBus::open("127.0.0.1:0".parse().unwrap(), peer.local_addr().unwrap()).unwrap();
    let mut reply = [0u8; 64];
    let n = cannelloni::encode(
        0,
        &[
            Frame::new(can_id(0x7F, 0), &[0, 0, 0, 10, 0, 20, 0, 30]),
            Frame::new(can_id(0x7F, 1), &[0, 11, 0, 21, 0, 31]),
        ],
        &mut reply,
    )
    .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let board = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut b = [0u8; 64];
            let mut reads = 0u64;
            while !stop.load(Ordering::Relaxed) {
                if let Ok((k, from)) = peer.recv_from(&mut b) {
                    // A gauge read: one frame of opcode 0, no data.
                    if b[..k] == [2, 0, b[2], 0, 1, 0, 0, 0x07, 0xF0, 0] {
                        reads += 1;
                        if reads.is_multiple_of(50) {
                            let _ = peer.send_to(&[7, 7, 7], from);
                        }
                        let _ = peer.send_to(&reply[..n], from);
                    }
                }
            }
        })
    };
    let drv = AtiCan::start_on(bus, cfg, Producer::<WrenchSample>::heap(1024).unwrap()).unwrap();
    let st = drv.stats().clone();
    wait("warm-up", || st.samples.load(Ordering::Relaxed) >= 200);
    let before = ALLOCS.load(Ordering::Relaxed);
    let n0 = st.samples.load(Ordering::Relaxed);
    wait("samples", || {
        st.samples.load(Ordering::Relaxed) >= n0 + 1000
    });
    let after = ALLOCS.load(Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    board.join().unwrap();
    let s = drv.stop().unwrap();
    assert_eq!(
        after - before,
        0,
        "cannelloni: {} allocations",
        after - before
    );
    // A reply that arrives after its poll timed out (a loaded machine) leaves its second
    // half orphaned at the next poll, counted as malformed; nothing else may be.
    assert!(s.malformed <= s.timeouts, "{s:?}");
    assert!(s.foreign >= 10, "the garbage datagrams were counted: {s:?}");
    assert_eq!(s.samples, s.records);
}
