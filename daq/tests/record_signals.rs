//! SIGTERM (`systemctl stop`), SIGINT (Ctrl-C without the monitor) and SIGHUP (a lost
//! terminal) end `daq record` as `quit` does: the open episode is finished and indexed,
//! the control socket and the session's rings are removed, and daq exits 0.

use schemas::recording::{self as rec, SessionIndex};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

const DAQ: &str = env!("CARGO_BIN_EXE_daq");

/// One daq at a time: three simulated rigs at once would starve a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

struct Reap(Child);

impl Drop for Reap {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn ask(sock: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    writeln!(s, "{line}").unwrap();
    let mut r = String::new();
    BufReader::new(s).read_line(&mut r).unwrap();
    r.trim().to_owned()
}

fn rings_of(session: &str) -> Vec<String> {
    std::fs::read_dir(daq::ring::default_dir())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&format!("forceact.{session}.")))
        .collect()
}

fn signal_mid_episode_ends_cleanly(sig: i32, tag: &str) {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = TempDir(std::env::temp_dir().join(format!("fa-sig-{tag}-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&out.0);
    let session = format!("t{}-{tag}", std::process::id());
    let mut daq = Reap(
        Command::new(DAQ)
            .args(["record", "--sim", "--no-expert", "--no-tui"])
            .args(["--session", &session, "--out", out.0.to_str().unwrap()])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let dir = out.0.join(&session);
    let sock = dir.join("control.sock");
    let end = Instant::now() + Duration::from_secs(30);
    while !sock.exists() {
        assert!(daq.0.try_wait().unwrap().is_none(), "daq exited early");
        assert!(Instant::now() < end, "no control socket");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        !rings_of(&session).is_empty(),
        "the session's rings exist while it runs"
    );
    assert!(ask(&sock, "start").starts_with("ok started episode 0"));
    // Wait until the episode has a second of data to lose.
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        let st: serde_json::Value = serde_json::from_str(&ask(&sock, "status")).unwrap();
        if st["state"] == "recording" && st["elapsed_s"].as_f64().unwrap_or(0.0) > 1.0 {
            break;
        }
        assert!(Instant::now() < end, "not recording: {st}");
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(daq.0.id() as i32, sig) }, 0);
    let status = daq.0.wait().unwrap();
    assert!(status.success(), "signal {sig}: daq exited with {status}");
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), 1, "the open episode is indexed");
    let bytes = std::fs::read(dir.join(&idx.episodes[0].file)).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished file");
    assert!(summary.stats.expect("statistics").message_count > 100);
    assert!(!sock.exists(), "the control socket is removed");
    assert_eq!(
        rings_of(&session),
        Vec::<String>::new(),
        "the rings are removed"
    );
}

#[test]
fn sigterm_mid_episode_ends_cleanly() {
    signal_mid_episode_ends_cleanly(libc::SIGTERM, "term");
}

#[test]
fn sigint_mid_episode_ends_cleanly() {
    signal_mid_episode_ends_cleanly(libc::SIGINT, "int");
}

#[test]
fn sighup_mid_episode_ends_cleanly() {
    signal_mid_episode_ends_cleanly(libc::SIGHUP, "hup");
}
