//! `daq record --sim --sim-arms ros2`: the simulated dVRK served as dvrk_ros2 serves it
//! (CRTK topics over DDS), recorded and commanded by daq's ROS 2 transport. The episode
//! is judged as the same seed is over sawSocketStreamer, and the recording has the same
//! streams at the same rates.

use daq::recorder::recover;
use schemas::recording::{self as rec, SessionIndex};
use std::path::Path;
use std::process::{Command, Stdio};

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

/// One sim episode of `seed` over `arms`; the session index and its summary line.
fn record(out: &Path, session: &str, arms: &str, seed: &str) -> (SessionIndex, serde_json::Value) {
    let o = Command::new(DAQ)
        .args(["record", "--sim", "--sim-arms", arms, "--no-camera"])
        .args(["--episodes", "1", "--duration", "8", "--pause", "0"])
        .args(["--seed", seed, "--session", session])
        .args(["--out", out.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "daq --sim-arms {arms} failed: {stderr}");
    let line = String::from_utf8_lossy(&o.stdout)
        .lines()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .expect("a summary line");
    let dir = out.join(session);
    let idx =
        serde_json::from_slice(&std::fs::read(dir.join(rec::SESSION_INDEX)).unwrap()).unwrap();
    (idx, line)
}

#[test]
fn an_episode_over_ros2_is_recorded_and_judged_as_over_the_streamer() {
    let out = tempfile::tempdir().unwrap();
    let pid = std::process::id();
    let mut results = Vec::new();
    for arms in ["ros2", "streamer"] {
        let session = format!("r2{pid}{arms}");
        let (idx, line) = record(out.path(), &session, arms, "5");
        let e = &idx.episodes[0];
        let bytes = std::fs::read(out.path().join(&session).join(&e.file)).unwrap();
        let scan = recover::scan(&bytes);
        assert!(!scan.truncated);
        let counts = scan.counts();
        let dur = (e.stop_ns - e.start_ns) as f64 / 1e9;
        println!("{arms}: {dur:.2} s, label {}, {line}", e.label.as_str());
        for t in [
            "/psm1/measured_js",
            "/psm2/measured_js",
            "/psm1/setpoint_js",
        ] {
            let rate = counts.get(t).copied().unwrap_or(0) as f64 / dur;
            println!("{arms}: {t} {rate:.2} Hz");
            assert!((rate - 100.0).abs() < 2.0, "{arms}: {t} at {rate} Hz");
        }
        let cmds = counts.get("/psm1/servo_jp").copied().unwrap_or(0);
        assert!(
            cmds > 500,
            "{arms}: the expert's commands were not sent: {cmds}"
        );
        // Every joint sample carries its jaw (joined from jaw/measured_js).
        let jaws = scan
            .messages
            .iter()
            .filter(|m| m.topic == "/psm1/measured_js")
            .map(|m| {
                schemas::cdr::decode::<schemas::msgs::sensor_msgs::JointState>(&m.data).unwrap()
            })
            .filter(|j| j.position.len() == 7 && j.position[6].is_finite())
            .count();
        assert!(
            jaws as u64 + 2 >= counts["/psm1/measured_js"],
            "{arms}: only {jaws} joint samples have a jaw"
        );
        results.push((e.label, line["judge"].clone()));
    }
    assert_eq!(
        results[0].0, results[1].0,
        "the two transports' labels: {results:?}"
    );
    assert_eq!(results[0].0, rec::Label::Success, "{results:?}");
}
