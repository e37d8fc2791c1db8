//! One expert episode end to end over real sockets: servo_jp / jaw/servo_jp to the
//! teleop streamer over UDP, the wrench over RDT, the episode and the verdict over the
//! control endpoint.

mod common;
use common::*;

use std::time::Duration;

use sim::expert::{run_expert, ExpertConfig, Feel, NetRig};

#[test]
fn expert_episode_over_sockets() {
    let mut s = bare();
    s.ati.enabled = true;
    s.dvrk.enabled = true; // default streamers, but sending to ports nobody owns is fine
    for st in &mut s.dvrk.streamers {
        st.dest = "127.0.0.1:9".into(); // discard: the expert redirects its streamer
    }
    s.judge.min_hold_s = 1.0;
    let sim = start(s);
    let control = sim.ports().control.unwrap();
    let (st, b) = post(
        control,
        "/episode/start",
        r#"{"seed":11,"material":"unseen"}"#,
    );
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&b));
    assert_eq!(json(&b)["spec"]["material"], "unseen");
    let mut rig = NetRig::connect(control, Feel::Rdt, ["teleopPSM1", "teleopPSM2"]).unwrap();
    assert!(rig.wait_telemetry(0, Duration::from_secs(2)));
    // A brisk but gentle expert so the test takes seconds, not a quarter minute.
    let cfg = ExpertConfig {
        approach_mm_s: [40.0, 50.0],
        hover_mm: [5.0, 6.0],
        descend_mm_s: [3.0, 4.0],
        pause_s: [0.1, 0.2],
        close_s: [0.25, 0.3],
        lift_deg_s: [50.0, 60.0],
        hold_s: [1.3, 1.5],
        ..Default::default()
    };
    let report = run_expert(&mut rig, 11, &cfg).unwrap();
    assert!(report.completed, "{report:?}");
    drop(rig);
    let (_, o) = post(control, "/episode/stop", "");
    let o = json(&o);
    assert_eq!(o["grasped_and_uncovered"], true, "{o}");
    assert_eq!(o["held_without_drop"], true, "{o}");
    assert_eq!(o["not_damaged"], true, "{o}");
    assert_eq!(o["success"], true);
    let (_, o2) = get(control, "/outcome");
    assert_eq!(json(&o2)["ended"], true);
    let (_, st) = get(control, "/stats");
    assert!(json(&st)["dvrk_commands"].as_u64().unwrap() > 100);
}
