//! The ATI serial driver (F/T controller ASCII protocol) end to end through a
//! pseudo-terminal pair: the driver opens the pty's slave side with `serialport`, a
//! test-side emulator thread on the master side speaks the protocol (echoes commands
//! with a `>` prompt, answers `QS` with its echo and a stream of records, stops on a
//! bare CR) and injects malformed lines, which the driver counts and skips.

use daq::drivers::ati::serial::{AtiSerial, AtiSerialConfig};
use daq::ring::{Producer, Start};
use schemas::WrenchSample;
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Records per `QS`, and a malformed line after every `BAD_EVERY` records.
const N: u64 = 600;
const BAD_EVERY: u64 = 50;
const BAD: [&[u8]; 4] = [
    b"garbage\r\n",
    b"0, 1, 2\r\n",
    b"0, 1, 2, 3, 4, 5, 6, 7\r\n",
    b"0, 1, 2, three, 4, 5, 6\r\n",
];

struct Pty {
    master: File,
    _slave: OwnedFd,
    path: String,
}

fn openpty() -> Pty {
    let (mut m, mut s) = (0, 0);
    // SAFETY: out-pointers to two c_ints; name, termios and winsize may be null.
    let r = unsafe {
        libc::openpty(
            &mut m,
            &mut s,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(r, 0, "openpty: {}", std::io::Error::last_os_error());
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: s is an open tty fd; the buffer is 128 bytes.
    let r = unsafe { libc::ttyname_r(s, name.as_mut_ptr(), name.len()) };
    assert_eq!(r, 0);
    // SAFETY: ttyname_r wrote a NUL-terminated string.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: both fds were just opened and are owned by nobody else.
    unsafe {
        Pty {
            master: File::from_raw_fd(m),
            _slave: OwnedFd::from_raw_fd(s),
            path,
        }
    }
}

#[derive(Default)]
struct Emu {
    commands: Mutex<Vec<String>>,
    records: AtomicU64,
    bad: AtomicU64,
    batches: AtomicU64,
    idle: AtomicBool,
}

fn counts(k: u64) -> [i64; 6] {
    let k = k as i64;
    [k, -k, 2 * k - 300, 1000 + k % 97, -(k % 13), 7]
}

/// The controller: commands end with CR; `QS` streams N records at about 2 kHz.
fn emulator(mut master: File, emu: Arc<Emu>, stop: Arc<AtomicBool>) {
    let fd = master.as_raw_fd();
    let mut cmd = Vec::new();
    let mut streaming = false;
    let mut k = 0u64;
    let mut sent_in_batch = 0u64;
    emu.idle.store(true, Ordering::SeqCst);
    while !stop.load(Ordering::Relaxed) {
        let mut p = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut p, 1, if streaming { 0 } else { 5 }) };
        if r > 0 && p.revents & libc::POLLIN != 0 {
            let mut b = [0u8; 256];
            let n = master.read(&mut b).unwrap_or(0);
            for &c in &b[..n] {
                if c != b'\r' {
                    cmd.push(c);
                    continue;
                }
                let text = String::from_utf8_lossy(&cmd).trim().to_string();
                cmd.clear();
                emu.commands.lock().unwrap().push(text.clone());
                match text.as_str() {
                    "" => {
                        streaming = false;
                        emu.idle.store(true, Ordering::SeqCst);
                    }
                    "QS" => {
                        master.write_all(b"QS\r\n").unwrap();
                        streaming = true;
                        sent_in_batch = 0;
                        emu.batches.fetch_add(1, Ordering::SeqCst);
                        emu.idle.store(false, Ordering::SeqCst);
                    }
                    _ => {
                        master.write_all(format!("{text}\r\n>").as_bytes()).unwrap();
                    }
                }
            }
        }
        if streaming {
            let c = counts(k);
            let err = if k % 100 == 99 { 3 } else { 0 };
            let line = format!(
                "{err}, {}, {}, {}, {}, {}, {}\r\n",
                c[0], c[1], c[2], c[3], c[4], c[5]
            );
            master.write_all(line.as_bytes()).unwrap();
            emu.records.fetch_add(1, Ordering::SeqCst);
            k += 1;
            sent_in_batch += 1;
            if sent_in_batch.is_multiple_of(BAD_EVERY) {
                let bad = BAD[(sent_in_batch / BAD_EVERY) as usize % BAD.len()];
                master.write_all(bad).unwrap();
                emu.bad.fetch_add(1, Ordering::SeqCst);
            }
            if sent_in_batch.is_multiple_of(2 * BAD_EVERY) {
                // A line far too long (garbage on the wire).
                master.write_all(&[b'7'; 400]).unwrap();
                master.write_all(b"\r\n").unwrap();
                emu.bad.fetch_add(1, Ordering::SeqCst);
            }
            if sent_in_batch == N {
                // Go silent (still "streaming" from the driver's view: a stall).
                streaming = false;
                emu.idle.store(true, Ordering::SeqCst);
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

fn wait_for(what: &str, f: impl Fn() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(20), "timed out: {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn end_to_end_through_a_pty_with_malformed_lines_and_a_stall() {
    let pty = openpty();
    let emu = Arc::new(Emu::default());
    let stop = Arc::new(AtomicBool::new(false));
    let th = {
        let (m, e, s) = (pty.master.try_clone().unwrap(), emu.clone(), stop.clone());
        std::thread::spawn(move || emulator(m, e, s))
    };
    let mut cfg = AtiSerialConfig::new(pty.path.clone(), 115_200);
    cfg.counts_per_force = 100.0;
    cfg.counts_per_torque = 1000.0;
    cfg.sample_average = Some(4);
    cfg.stall_timeout = Duration::from_millis(300);
    let p = Producer::<WrenchSample>::heap(4096).unwrap();
    let mut r = p.handle().reader(Start::Oldest);
    let drv = AtiSerial::start(cfg, p).unwrap();
    let st = drv.stats().clone();
    // First batch, a stall, a restart, the second batch.
    wait_for("two batches", || {
        st.records.load(Ordering::Relaxed) >= 2 * N
    });
    wait_for("the driver caught up with an idle emulator", || {
        emu.idle.load(Ordering::SeqCst)
            && st.records.load(Ordering::Relaxed) == emu.records.load(Ordering::SeqCst)
    });
    let s = drv.stop().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    stop.store(true, Ordering::Relaxed);
    th.join().unwrap();
    eprintln!("{s:?}");

    let cmds = emu.commands.lock().unwrap().clone();
    assert_eq!(&cmds[..5], &["", "CD A", "CD R", "CV 3F", "SA 4"]);
    assert_eq!(cmds[5], "QS");
    assert_eq!(cmds.last().unwrap(), "", "stop sends a bare CR");
    let batches = emu.batches.load(Ordering::SeqCst);
    assert!(batches >= 2 && s.restarts >= batches - 1, "{batches} {s:?}");
    assert_eq!(s.records, emu.records.load(Ordering::SeqCst));
    assert_eq!(s.malformed, emu.bad.load(Ordering::SeqCst));
    assert_eq!(s.overlong, batches * N / (2 * BAD_EVERY));
    assert_eq!(s.errors_reported, s.records / 100);

    let mut k = 0u64;
    let mut last_t = 0;
    while let Some(x) = r.try_next() {
        assert_eq!(x.lost_before, 0);
        let w = x.sample;
        let c = counts(k);
        let want = [
            c[0] as f64 / 100.0,
            c[1] as f64 / 100.0,
            c[2] as f64 / 100.0,
            c[3] as f64 / 1000.0,
            c[4] as f64 / 1000.0,
            c[5] as f64 / 1000.0,
        ];
        let got = [
            w.force[0],
            w.force[1],
            w.force[2],
            w.torque[0],
            w.torque[1],
            w.torque[2],
        ];
        for i in 0..6 {
            assert!((got[i] - want[i]).abs() < 1e-12, "record {k} axis {i}");
        }
        assert_eq!(w.status, if k % 100 == 99 { 3 } else { 0 });
        assert!(w.t_mono_ns >= last_t && w.t_mono_ns > 0);
        last_t = w.t_mono_ns;
        k += 1;
    }
    assert_eq!(k, s.records);
}

#[test]
fn a_silent_controller_and_a_missing_port_are_clear_errors() {
    let pty = openpty();
    let mut cfg = AtiSerialConfig::new(pty.path.clone(), 19_200);
    cfg.first_data_timeout = Duration::from_millis(300);
    let e = AtiSerial::start(cfg, Producer::heap(64).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains(&pty.path) && e.contains("baud"), "{e}");

    let e = AtiSerial::start(
        AtiSerialConfig::new("/dev/ttyUSB99", 115_200),
        Producer::heap(64).unwrap(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("/dev/ttyUSB99") && e.contains("ls /dev/ttyUSB"),
        "{e}"
    );
    let mut cfg = AtiSerialConfig::new("/dev/null", 115_200);
    cfg.counts_per_force = -1.0;
    let e = AtiSerial::start(cfg, Producer::heap(64).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("rig file"), "{e}");
}
