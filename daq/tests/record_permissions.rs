//! What `daq record` creates belongs to its owner (and the lab's group), whatever the
//! umask: started at umask 000, the session folder is 0750, its files 0640 and the
//! control socket 0600, so no other local user can read a recording or drive a session.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const DAQ: &str = env!("CARGO_BIN_EXE_daq");

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Kills daq if an assertion fails first.
struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
}

fn ask(sock: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s).read_line(&mut r).unwrap();
    r.trim().to_owned()
}

#[test]
fn a_session_started_at_umask_000_is_private_to_owner_and_group() {
    let out = TempDir(std::env::temp_dir().join(format!("fa-perm-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&out.0);
    let session = format!("t{}-perm", std::process::id());
    let mut cmd = Command::new(DAQ);
    cmd.args(["record", "--sim", "--no-expert", "--no-tui"])
        .args(["--session", &session, "--out", out.0.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    // SAFETY: umask(2) is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::umask(0);
            Ok(())
        });
    }
    let mut daq = Reap(cmd.spawn().unwrap());
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    let end = Instant::now() + Duration::from_secs(30);
    while !sock.exists() {
        assert!(daq.0.try_wait().unwrap().is_none(), "daq exited early");
        assert!(Instant::now() < end, "no control socket");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(mode(&sock), 0o600, "control socket");
    assert_eq!(mode(&dir), 0o750, "session folder");
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    assert!(ask(&sock, "stop").starts_with("ok stopped episode 0"));
    assert_eq!(ask(&sock, "quit"), "ok quitting");
    assert!(daq.0.wait().unwrap().success());
    let mut files = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let m = mode(&e.path());
        assert_eq!(m & 0o027, 0, "{}: mode {m:o}", e.path().display());
        files += 1;
    }
    assert!(files >= 3, "session.json, rings.json and the episode");
    assert_eq!(mode(&dir.join("session.json")), 0o640);
}
