//! ATI stand-alone F/T controller emulator, ASCII command set (`ati_ft.md` §3.2), on a
//! pseudo-terminal: the simulator holds the master side and reports the slave's path
//! (`/dev/pts/N`), which the serial driver opens like `/dev/ttyUSB0`.
//!
//! Commands end with CR. Each command is echoed with CR LF and a `>` prompt; `QS` is
//! echoed as `QS` CR LF and starts the stream, one record per line at the scenario's
//! `ati.rate_hz`: `"<err>, Fx, Fy, Fz, Tx, Ty, Tz\r\n"`, the values in counts
//! (`ati.counts_per_force` / `counts_per_torque`, as the RDT server's), the error field 0,
//! or 3 while a reading exceeds the rated range. A bare CR stops the stream, as the
//! tests' emulator in `daq/tests/ati_serial.rs` does. The values are the simulated
//! wrench the RDT server sends, with the same noise model. A pty has no baud rate: the
//! stream runs at the configured rate whatever the driver sets.
//!
//! The master is non-blocking: when nobody reads the slave, lines are dropped (a real
//! controller's UART does not wait either) and the thread still sees shutdown.

use std::ffi::CStr;
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::{SensorModel, RATED};
use crate::error::SimError;
use crate::shared::Shared;

/// Error field of a record whose reading exceeds the rated range.
pub const ERROR_SATURATED: u32 = 3;

/// A pseudo-terminal: the master (the controller's side) and the slave kept open so
/// the pty lives until the simulator ends.
pub struct Pty {
    /// Master side.
    pub master: File,
    /// Slave side, held open.
    pub slave: OwnedFd,
    /// The slave's path.
    pub path: String,
}

/// Opens a pty pair (raw mode is left to whoever opens the slave: the driver's
/// `serialport` sets it).
pub fn openpty() -> Result<Pty, SimError> {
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
    if r != 0 {
        return Err(SimError::io("openpty", std::io::Error::last_os_error()));
    }
    // SAFETY: both fds were just opened and are owned by nobody else.
    let (master, slave) = unsafe { (File::from_raw_fd(m), OwnedFd::from_raw_fd(s)) };
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: s is an open tty fd; the buffer is 128 bytes.
    let r = unsafe { libc::ttyname_r(slave.as_raw_fd(), name.as_mut_ptr(), name.len()) };
    if r != 0 {
        return Err(SimError::io(
            "ttyname_r",
            std::io::Error::from_raw_os_error(r),
        ));
    }
    // SAFETY: ttyname_r wrote a NUL-terminated string into the buffer.
    let path = unsafe { CStr::from_ptr(name.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: fcntl on an fd we own.
    unsafe {
        let fl = libc::fcntl(master.as_raw_fd(), libc::F_GETFL);
        libc::fcntl(master.as_raw_fd(), libc::F_SETFL, fl | libc::O_NONBLOCK);
    }
    Ok(Pty {
        master,
        slave,
        path,
    })
}

/// One record line for `v` (N, N·m) in counts.
pub fn record_line(v: &[f64; 6], cpf: f64, cpt: f64) -> String {
    let err = if (0..6).any(|i| v[i].abs() > RATED[i]) {
        ERROR_SATURATED
    } else {
        0
    };
    let c: Vec<i64> = (0..6)
        .map(|i| (v[i] * if i < 3 { cpf } else { cpt }).round() as i64)
        .collect();
    format!(
        "{err}, {}, {}, {}, {}, {}, {}\r\n",
        c[0], c[1], c[2], c[3], c[4], c[5]
    )
}

/// What the controller does with one command line (without its CR).
#[derive(Debug, PartialEq, Eq)]
pub enum Reply {
    /// Stop streaming (a bare CR).
    Stop,
    /// Echo `QS` and stream.
    Stream,
    /// Echo the command and prompt.
    Echo(String),
}

/// The controller's answer to `line`.
pub fn command(line: &[u8]) -> Reply {
    let text = String::from_utf8_lossy(line).trim().to_string();
    match text.as_str() {
        "" => Reply::Stop,
        t if t.eq_ignore_ascii_case("QS") => Reply::Stream,
        _ => Reply::Echo(text),
    }
}

/// Opens the pty and starts the controller thread; returns the slave's path.
pub(crate) fn spawn(shared: Arc<Shared>) -> Result<(JoinHandle<()>, String), SimError> {
    let pty = openpty()?;
    let path = pty.path.clone();
    let t = std::thread::Builder::new()
        .name("sim-ati-serial".into())
        .spawn(move || controller_loop(shared, pty))
        .map_err(|e| SimError::io("spawn", e))?;
    Ok((t, path))
}

fn write_all(master: &mut File, b: &[u8]) {
    // Non-blocking: a full pty buffer (nobody reading) drops the rest of the line.
    let _ = master.write(b);
}

fn controller_loop(shared: Arc<Shared>, pty: Pty) {
    crate::pace::enter_device_thread(shared.scenario.rt_priority);
    let cfg = shared.scenario.ati.clone();
    let (cpf, cpt) = (cfg.counts_per_force as f64, cfg.counts_per_torque as f64);
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz.clamp(1.0, 10_000.0));
    let mut model = SensorModel::new(&cfg);
    let mut master = pty.master;
    let _slave = pty.slave;
    let mut cmd = Vec::new();
    let mut streaming = false;
    let mut next = Instant::now();
    let mut last = Instant::now();
    let mut b = [0u8; 256];
    while !shared.shutdown.load(Ordering::Relaxed) {
        match master.read(&mut b) {
            Ok(n) => {
                for &c in &b[..n] {
                    if c != b'\r' {
                        if c != b'\n' && cmd.len() < 256 {
                            cmd.push(c);
                        }
                        continue;
                    }
                    match command(&cmd) {
                        Reply::Stop => streaming = false,
                        Reply::Stream => {
                            write_all(&mut master, b"QS\r\n");
                            streaming = true;
                            next = Instant::now();
                        }
                        Reply::Echo(t) => write_all(&mut master, format!("{t}\r\n>").as_bytes()),
                    }
                    cmd.clear();
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            // EIO while no slave is open cannot happen (ours stays open); anything else:
            // back off and keep serving.
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
        let now = Instant::now();
        if streaming {
            let mut burst = 0;
            while next <= now && burst < 100 {
                let dt = next.saturating_duration_since(last).as_secs_f64();
                last = next.max(last);
                let v = model.sample(&shared.wrench(), dt);
                write_all(&mut master, record_line(&v, cpf, cpt).as_bytes());
                next += period;
                burst += 1;
            }
            if next + 4 * period < now {
                // Far behind (suspended): a fresh schedule, no burst.
                next = now;
            }
            let wait = next.saturating_duration_since(Instant::now());
            std::thread::sleep(wait.min(Duration::from_millis(2)));
        } else {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_and_commands() {
        let l = record_line(&[1.5, -2.0, 0.0, 0.001, 0.0, -0.0005], 1e6, 1e6);
        assert_eq!(l, "0, 1500000, -2000000, 0, 1000, 0, -500\r\n");
        assert!(record_line(&[100.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0, 1.0).starts_with("3, "));
        assert_eq!(command(b""), Reply::Stop);
        assert_eq!(command(b" QS"), Reply::Stream);
        assert_eq!(command(b"CD A"), Reply::Echo("CD A".into()));
    }

    #[test]
    fn a_pty_pair_carries_bytes() {
        let mut p = openpty().unwrap();
        assert!(p.path.starts_with("/dev/"), "{}", p.path);
        let mut slave = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&p.path)
            .unwrap();
        slave.write_all(b"QS\r").unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut got = Vec::new();
        let mut b = [0u8; 16];
        while !got.ends_with(b"QS\r") && Instant::now() < deadline {
            if let Ok(n) = p.master.read(&mut b) {
                got.extend_from_slice(&b[..n]);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(got.ends_with(b"QS\r"), "{got:?}");
    }
}
