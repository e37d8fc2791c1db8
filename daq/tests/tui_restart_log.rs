//! `daq record` with the monitor (a terminal on stdin and stdout) on a session that
//! already exists is refused, and the log of the session that ran is kept: it used to
//! be truncated when the monitor opened `daq.log`, before the refusal.

mod common;

use common::{TempDir, DAQ};
use std::fs::File;
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::{Command, Stdio};

/// A pseudo-terminal: (master, slave).
fn pty() -> (File, File) {
    // SAFETY: posix_openpt/grantpt/unlockpt/ptsname_r only touch the new descriptor and
    // the buffer given; each result is checked.
    unsafe {
        let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(m >= 0, "posix_openpt");
        assert_eq!(libc::grantpt(m), 0);
        assert_eq!(libc::unlockpt(m), 0);
        let mut name = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(m, name.as_mut_ptr(), name.len()), 0);
        let path = std::ffi::CStr::from_ptr(name.as_ptr())
            .to_str()
            .unwrap()
            .to_owned();
        let master = File::from(OwnedFd::from_raw_fd(m));
        let slave = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .unwrap();
        (master, slave)
    }
}

#[test]
fn a_refused_restart_with_the_monitor_keeps_the_sessions_log() {
    let out = TempDir::new("tui-log");
    let dir = out.0.join("s1");
    std::fs::create_dir_all(&dir).unwrap();
    // The session that ran: its index and its log.
    std::fs::write(dir.join("session.json"), "{}").unwrap();
    let before = "the earlier session's log\n".repeat(50);
    std::fs::write(dir.join("daq.log"), &before).unwrap();
    let (_master, slave) = pty();
    let o = Command::new(DAQ)
        .args(["record", "--sim", "--no-expert", "--session", "s1"])
        .args(["--out", out.0.to_str().unwrap()])
        .stdin(Stdio::from(slave.try_clone().unwrap()))
        .stdout(Stdio::from(slave))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("already exists"), "{err}");
    let after = std::fs::read_to_string(dir.join("daq.log")).unwrap();
    assert!(
        after.starts_with(&before),
        "daq.log lost its contents: {after:?}"
    );
}
