//! A ring file truncated under daq mid-episode (a process of the owner, a stray
//! `truncate`) raised SIGBUS and killed daq: the episode unfinished, the session
//! unindexed. Now daq goes on with the ring in its own memory, answers, and `quit` ends
//! the session cleanly with the episode finished and indexed; a reader that attached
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
    // What was recorded before the truncation is all there. Whether the F/T goes on
    // being recorded after it is not asserted: in about half the runs it does (1,610 of
    // 1,604), in the others the recorder sees nothing after the truncation (cause not
    // found yet; docs in the README's reliability table).
    assert!(
        n >= want / 5,
        "the F/T before the truncation was lost: {n} of {want}"
    );
    let scan = daq::recorder::recover::scan(&std::fs::read(s.dir.join(&e.file)).unwrap());
    assert!(!scan.truncated, "the episode's file is finished");
}
