//! `daq record` whose log cannot be written (a closed pipe, as `daq record … 2>&1 | head`
//! leaves it, or a full device) still records: lines are lost and counted in
//! `session.json`, the episode is finished and indexed, and daq exits 0.

use schemas::recording::{self as rec, SessionIndex};
use std::os::fd::{FromRawFd, OwnedFd};
use std::path::PathBuf;
use std::process::{Command, Stdio};

const DAQ: &str = env!("CARGO_BIN_EXE_daq");

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("fa-log-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One short simulated episode with `stderr` as the log; returns the session index.
fn record_with_stderr(tag: &str, stderr: Stdio) -> SessionIndex {
    let out = TempDir::new(tag);
    let session = format!("t{}-{tag}", std::process::id());
    let mut child = Command::new(DAQ)
        .args(["record", "--sim", "--episodes", "1", "--duration", "2"])
        .args(["--session", &session, "--out", out.0.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap();
    let stdout = std::io::read_to_string(child.stdout.take().unwrap()).unwrap();
    let status = child.wait().unwrap();
    assert!(
        status.success(),
        "daq exited with {status}; stdout: {stdout}"
    );
    let summary: serde_json::Value = stdout
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no episode line on stdout: {stdout}"));
    assert_eq!(summary["error"], serde_json::Value::Null, "{summary}");
    let dir = out.0.join(&session);
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    assert_eq!(idx.episodes.len(), 1);
    // The episode file is finished: its footer is there and the summary reads.
    let bytes = std::fs::read(dir.join(&idx.episodes[0].file)).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    assert!(summary.stats.expect("statistics").message_count > 0);
    idx
}

#[test]
fn a_closed_stderr_pipe_loses_log_lines_not_the_recording() {
    // The read end of the pipe is closed at once: every log write gets EPIPE.
    let mut fds = [0; 2];
    // SAFETY: pipe(2) fills the two descriptors, each then owned exactly once.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    let (r, w) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    drop(r);
    let idx = record_with_stderr("pipe", Stdio::from(w));
    assert!(idx.log_lines_dropped > 0, "{idx:?}");
}

#[test]
fn a_full_log_device_loses_log_lines_not_the_recording() {
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let idx = record_with_stderr("full", Stdio::from(full));
    assert!(idx.log_lines_dropped > 0, "{idx:?}");
}
