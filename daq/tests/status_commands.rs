//! While a runner's commands flow, `status` (the monitor, the control socket) shows the
//! `servo_jp` stream at the rate daq forwards it; it used to show 0 Hz, so a technician
//! could not tell a runner that was commanding from one that was not.

mod common;

use common::{ask, start_sim_session};
use daq::ring::{Producer, ShmAccess};
use schemas::clock::mono_now_ns;
use schemas::{Arm, CommandKind, CommandSample};
use std::time::Duration;

#[test]
fn status_shows_the_servo_jp_rate_while_commands_flow() {
    let s = start_sim_session("status-cmd", |_| {});
    let rings: serde_json::Value =
        serde_json::from_slice(&std::fs::read(s.dir.join("rings.json")).unwrap()).unwrap();
    let path = rings["commands"].as_str().unwrap().to_owned();
    assert!(ask(&s.sock, "start").starts_with("ok"), "start");
    let mut ring = Producer::<CommandSample>::create(&path, 1 << 12, ShmAccess::default())
        .expect("the runner's ring");
    // 100 Hz for 2.5 s: the status rate window is 1 s, so two whole windows fall inside.
    let mut seen = Vec::new();
    for k in 0..250u64 {
        let mut position = [0.0; schemas::PSM_JOINTS];
        position[2] = 0.12;
        position[6] = 0.3;
        ring.push(&CommandSample {
            t_mono_ns: mono_now_ns(),
            seq: k + 1,
            position,
            arm: Arm::Psm1 as u32,
            kind: CommandKind::ServoJp as u32,
            ..Default::default()
        });
        if k >= 150 && k % 25 == 0 {
            let st: serde_json::Value = serde_json::from_str(&ask(&s.sock, "status")).unwrap();
            let rate = st["streams"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["name"] == "/psm1/servo_jp")
                .map(|x| x["rate_hz"].as_f64().unwrap());
            seen.push(rate);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    println!("/psm1/servo_jp in status: {seen:?}");
    // Sleeps of 10 ms make a little under 100 Hz; a loaded machine, less.
    assert!(
        seen.iter()
            .any(|r| r.is_some_and(|r| (40.0..=110.0).contains(&r))),
        "{seen:?}"
    );
    assert!(ask(&s.sock, "stop").starts_with("ok"));
    assert_eq!(ask(&s.sock, "quit"), "ok quitting");
    drop(ring);
    let mut daq = s.daq;
    assert!(daq.0.wait().unwrap().success());
}
