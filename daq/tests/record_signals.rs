//! SIGTERM (`systemctl stop`), SIGINT (Ctrl-C without the monitor) and SIGHUP (a lost
//! terminal) end `daq record` as `quit` does: the open episode is finished and indexed,
//! the control socket and the session's rings are removed, and daq exits 0.

mod common;

use common::ask;
use schemas::recording::{self as rec, SessionIndex};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One daq at a time: three simulated rigs at once would starve a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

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
    let mut s = common::start_sim_session(tag, |_| {});
    let (session, dir, sock) = (s.session.clone(), s.dir.clone(), s.sock.clone());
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
    assert_eq!(unsafe { libc::kill(s.daq.0.id() as i32, sig) }, 0);
    let status = s.daq.0.wait().unwrap();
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
