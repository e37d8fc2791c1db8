//! The runner's command ring truncated under daq's relay (a stray `truncate`, a process
//! of the owner): the relay used to stay on the dead mapping (private zeros since the
//! SIGBUS guard replaced it) and never attach to the next runner's ring, so every later
//! command was silently dropped. Now it leaves the truncated ring, and the next runner's
//! commands reach the arm and the recording.

mod common;

use common::{ask, start_sim_session};
use daq::ring::{Producer, ShmAccess};
use schemas::clock::mono_now_ns;
use schemas::msgs::forceact_msgs::CommandSent;
use schemas::recording::{self as rec, SessionIndex};
use schemas::{Arm, CommandKind, CommandSample};
use std::time::Duration;

/// `n` servo_jp commands for PSM1 at home, 100 Hz (a runner's pace), numbered from `seq0`.
fn run(ring: &mut Producer<CommandSample>, seq0: u64, n: u64) {
    for k in 0..n {
        let mut position = [0.0; schemas::PSM_JOINTS];
        position[2] = 0.12;
        position[6] = 0.3;
        ring.push(&CommandSample {
            t_mono_ns: mono_now_ns(),
            seq: seq0 + k,
            position,
            arm: Arm::Psm1 as u32,
            kind: CommandKind::ServoJp as u32,
            ..Default::default()
        });
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn the_next_runner_is_relayed_after_the_command_ring_was_truncated() {
    let s = start_sim_session("cmd-truncated", |_| {});
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(s.dir.join("rings.json")).unwrap()).unwrap();
    let path = rings["commands"].as_str().unwrap().to_owned();
    assert!(ask(&s.sock, "start").starts_with("ok"), "start");

    let mut first = Producer::<CommandSample>::create(&path, 1 << 12, ShmAccess::default())
        .expect("the first runner's ring");
    run(&mut first, 1, 50);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(0)
        .unwrap();
    // The first runner goes (its own mapping survives the truncation: the guard is in
    // this process too); a second one starts on the same path.
    drop(first);
    let mut second = Producer::<CommandSample>::create(&path, 1 << 12, ShmAccess::default())
        .expect("the second runner's ring");
    run(&mut second, 1001, 100);

    assert!(ask(&s.sock, "stop").starts_with("ok"), "stop");
    assert_eq!(ask(&s.sock, "quit"), "ok quitting");
    drop(second);
    let mut daq = s.daq;
    assert!(daq.0.wait().unwrap().success());
    let idx: SessionIndex =
        serde_json::from_slice(&std::fs::read(s.dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    let scan =
        daq::recorder::recover::scan(&std::fs::read(s.dir.join(&idx.episodes[0].file)).unwrap());
    let seqs: Vec<u64> = scan
        .messages
        .iter()
        .filter(|m| m.topic == "/psm1/servo_jp")
        .map(|m| schemas::cdr::decode::<CommandSent>(&m.data).unwrap().seq)
        .collect();
    let (before, after) = (
        seqs.iter().filter(|&&q| q < 1000).count(),
        seqs.iter().filter(|&&q| q > 1000).count(),
    );
    println!("{before} commands of the first runner, {after} of the second recorded");
    assert!(before > 25, "the first runner's commands: {before} of 50");
    // The relay notices the dead ring within ~30 ms and looks for a new one every 100 ms:
    // most of the second runner's 1 s of commands must get through.
    assert!(after > 60, "the second runner's commands: {after} of 100");
}
