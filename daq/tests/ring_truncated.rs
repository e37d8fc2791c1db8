//! A ring file truncated under daq mid-episode (a process of the owner, a stray
//! `truncate`) raised SIGBUS and killed daq: the episode unfinished, the session
//! unindexed. Now daq goes on with the ring in its own memory, answers, and `quit` ends
//! the session cleanly with the episode finished and indexed, the F/T recorded on after
//! the truncation; a reader that attached
//! from outside is told the ring was truncated (daq/src/ring/tests.rs).

mod common;

use common::{ask, start_sim_session};
use schemas::recording::{self as rec, SessionIndex};
use std::time::Duration;

#[test]
fn daq_survives_its_wrench_ring_truncated_mid_episode() {
    let s = start_sim_session("ring-truncated", |_| {});
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(s.dir.join("rings.json")).unwrap()).unwrap();
    let wrench = rings["rings"]["wrench"].as_str().unwrap().to_owned();
    assert!(ask(&s.sock, "start").starts_with("ok"), "start");
    // Half a second of recording, then the file goes to zero bytes under daq.
    std::thread::sleep(Duration::from_millis(500));
    std::fs::OpenOptions::new()
        .write(true)
        .open(&wrench)
        .unwrap()
        .set_len(0)
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let status = ask(&s.sock, "status");
    assert!(
        status.contains("/ati/wrench"),
        "daq answers after the truncation: {status}"
    );
    assert!(ask(&s.sock, "stop").starts_with("ok"), "stop");
    assert_eq!(ask(&s.sock, "quit"), "ok quitting");
    let mut daq = s.daq;
    let code = daq.0.wait().unwrap();
    assert!(code.success(), "daq ended with {code:?}");
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(s.dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let e = &idx.episodes[0];
    let n = e.messages["/ati/wrench"];
    let want = (e.duration_s * 800.0) as u64;
    println!(
        "{n} wrench messages in {:.2} s (800 Hz: {want}) with the ring truncated at 0.5 s",
        e.duration_s
    );
    // Recorded before and after: the samples published between the recorder's last
    // read and the truncation went with the file (a batch at most); the rest is there.
    // (Until the cursor learned to skip wiped slots, the recorder in about half the runs
    // waited a whole ring lap and recorded nothing after the truncation.)
    assert!(
        n as f64 >= 0.9 * want as f64,
        "the F/T was not recorded on after the truncation: {n} of {want}"
    );
    let scan = daq::recorder::recover::scan(&std::fs::read(s.dir.join(&e.file)).unwrap());
    assert!(!scan.truncated, "the episode's file is finished");
}
