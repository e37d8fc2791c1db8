//! The ATI CAN and serial hot loops do not allocate after warm-up: a counting global
//! allocator watches the whole process while each driver pushes thousands of samples.
//! The CAN board is a fixed-array mock; the serial controller is a pty whose emulator
//! writes one pre-built block of lines (records and malformed lines) again and again.

use daq::drivers::ati::can::{can_id, opcode, AtiCan, AtiCanConfig, CanBus, CanCalibration, Frame};
use daq::drivers::ati::serial::{AtiSerial, AtiSerialConfig};
use daq::ring::Producer;
use schemas::WrenchSample;
use std::alloc::{GlobalAlloc, Layout, System};
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{FromRawFd, OwnedFd};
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

/// A CAN board answering gauge reads from a fixed array: no allocation.
struct Board {
    q: [Frame; 8],
    head: usize,
    tail: usize,
}

impl CanBus for Board {
    fn send(&mut self, f: &Frame) -> std::io::Result<()> {
        if f.id & 0xF == opcode::READ_SG as u16 {
            let a = Frame::new(can_id(0x7F, 0), &[0, 0, 0, 10, 0, 20, 0, 30]);
            let b = Frame::new(can_id(0x7F, 1), &[0, 11, 0, 21, 0, 31]);
            for fr in [a, b] {
                self.q[self.tail % 8] = fr;
                self.tail += 1;
            }
        }
        Ok(())
    }
    fn recv(&mut self, _: Duration) -> std::io::Result<Option<Frame>> {
        if self.head == self.tail {
            return Ok(None);
        }
        let f = self.q[self.head % 8];
        self.head += 1;
        Ok(Some(f))
    }
}

fn wait(what: &str, f: impl Fn() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(30), "timed out: {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn openpty() -> (File, OwnedFd, String) {
    let (mut m, mut s) = (0, 0);
    // SAFETY: out-pointers to two c_ints; the other arguments may be null.
    let r = unsafe {
        libc::openpty(
            &mut m,
            &mut s,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(r, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: s is an open tty; the buffer is 128 bytes.
    assert_eq!(
        unsafe { libc::ttyname_r(s, name.as_mut_ptr(), name.len()) },
        0
    );
    // SAFETY: NUL-terminated by ttyname_r; the fds are fresh and owned here.
    unsafe {
        let path = std::ffi::CStr::from_ptr(name.as_ptr())
            .to_string_lossy()
            .into_owned();
        (File::from_raw_fd(m), OwnedFd::from_raw_fd(s), path)
    }
}

// One test function, so no other test thread allocates while we count.
#[test]
fn can_and_serial_hot_loops_do_not_allocate() {
    // --- CAN ---
    let mut m = [[0f32; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let mut cfg = AtiCanConfig::new("mock", 0x7F);
    cfg.poll_hz = 5000.0;
    cfg.calibration = Some(CanCalibration {
        matrix: m,
        counts_per_force: 1,
        counts_per_torque: 1,
        force_unit: 2,
        torque_unit: 3,
        serial: String::new(),
        firmware: (0, 0, 0),
    });
    let board = Board {
        q: [Frame::default(); 8],
        head: 0,
        tail: 0,
    };
    let drv = AtiCan::start_on(board, cfg, Producer::<WrenchSample>::heap(1024).unwrap()).unwrap();
    let st = drv.stats().clone();
    wait("CAN warm-up", || st.samples.load(Ordering::Relaxed) >= 200);
    let before = ALLOCS.load(Ordering::Relaxed);
    let n0 = st.samples.load(Ordering::Relaxed);
    wait("CAN samples", || {
        st.samples.load(Ordering::Relaxed) >= n0 + 2000
    });
    let after = ALLOCS.load(Ordering::Relaxed);
    let s = drv.stop().unwrap();
    assert_eq!(after - before, 0, "CAN: {} allocations", after - before);
    assert_eq!(s.malformed, 0);

    // --- serial ---
    let (mut master, _slave, path) = openpty();
    let mut block = Vec::new();
    for k in 0..100 {
        block.extend_from_slice(format!("0, {k}, -{k}, 3, 4, 5, 6\r\n").as_bytes());
        if k % 25 == 0 {
            block.extend_from_slice(b"garbage line\r\n");
        }
    }
    let stop = Arc::new(AtomicBool::new(false));
    let st2 = stop.clone();
    let emu = std::thread::spawn(move || {
        // Until QS: read commands (allocation here is before the measurement).
        let mut seen = Vec::new();
        let mut b = [0u8; 256];
        while !seen.windows(3).any(|w| w == b"QS\r") {
            let n = master.read(&mut b).unwrap();
            seen.extend_from_slice(&b[..n]);
        }
        master.write_all(b"QS\r\n").unwrap();
        // From here on: pre-built bytes only.
        while !st2.load(Ordering::Relaxed) {
            if master.write_all(&block).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    });
    let drv = AtiSerial::start(
        AtiSerialConfig::new(path, 115_200),
        Producer::<WrenchSample>::heap(1024).unwrap(),
    )
    .unwrap();
    let st = drv.stats().clone();
    wait("serial warm-up", || {
        st.records.load(Ordering::Relaxed) >= 500
    });
    let before = ALLOCS.load(Ordering::Relaxed);
    let n0 = st.records.load(Ordering::Relaxed);
    wait("serial records", || {
        st.records.load(Ordering::Relaxed) >= n0 + 5000
    });
    let after = ALLOCS.load(Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    let s = drv.stop().unwrap();
    emu.join().unwrap();
    assert_eq!(after - before, 0, "serial: {} allocations", after - before);
    assert!(s.malformed > 0, "the garbage lines were seen");
}
