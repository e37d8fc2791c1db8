//! `daq record --sim --sim-arms ros2`: the simulated dVRK served as dvrk_ros2 serves it
//! (CRTK topics over DDS), recorded and commanded by daq's ROS 2 transport. The episode
//! is judged as the same seed is over sawSocketStreamer, and the recording has the same
//! streams at the same rates.

use daq::recorder::recover;
use schemas::msgs::geometry_msgs::WrenchStamped;
use schemas::recording::{self as rec, SessionIndex};
use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Command, Stdio};

const DAQ: &str = env!("CARGO_BIN_EXE_forceact-daq");

/// One sim episode of `seed` over `arms`; the session index and its summary line.
fn record(
    out: &Path,
    session: &str,
    arms: &str,
    seed: &str,
    extra: &[&str],
) -> (SessionIndex, serde_json::Value) {
    let o = Command::new(DAQ)
        .args(["record", "--sim", "--sim-arms", arms, "--no-camera"])
        .args(extra)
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
    // The F/T published too, heard by the real rclpy (when .venv-ros2 is there).
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv-ros2/bin/python");
    let topic = format!("/t{pid}/netft_data");
    let stamps_file = out.path().join("heard_stamps.txt");
    let listener = if py.exists() {
        let mut c = Command::new(&py)
            .arg(root.join("tests/python/ros2_peer.py"))
            .args([
                "--ns",
                "unused",
                "--listen-wrench",
                &topic,
                "--stamps-file",
                stamps_file.to_str().unwrap(),
                "--seconds",
                "40",
            ])
            .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        // It is listening before daq starts.
        let mut first = String::new();
        BufReader::new(c.stdout.as_mut().unwrap())
            .read_line(&mut first)
            .unwrap();
        assert!(first.contains("listening"), "{first}");
        Some(c)
    } else {
        eprintln!("SKIPPED (the F/T part): {} is absent", py.display());
        None
    };
    let mut results = Vec::new();
    let mut recorded_fmax = 0.0;
    let mut recorded_wrench = 0;
    let mut recorded_stamps: Vec<u64> = Vec::new();
    for arms in ["ros2", "streamer"] {
        let session = format!("r2{pid}{arms}");
        let extra: &[&str] = if arms == "ros2" {
            &["--sim-ft-topic", &topic]
        } else {
            &[]
        };
        let (idx, line) = record(out.path(), &session, arms, "5", extra);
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
        if arms == "ros2" {
            recorded_wrench = counts["/ati/wrench"];
            recorded_fmax = scan
                .messages
                .iter()
                .filter(|m| m.topic == "/ati/wrench")
                .map(|m| {
                    let w: WrenchStamped = schemas::cdr::decode(&m.data).unwrap();
                    recorded_stamps.push(w.header.stamp.to_ns());
                    let f = w.wrench.force;
                    (f.x * f.x + f.y * f.y + f.z * f.z).sqrt()
                })
                .fold(0.0, f64::max);
        }
        results.push((e.label, line["judge"].clone()));
    }
    if let Some(mut c) = listener {
        let _ = c.kill();
        let mut rest = String::new();
        c.stdout.take().unwrap().read_to_string(&mut rest).unwrap();
        let _ = c.wait();
        let heard: serde_json::Value = rest
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .expect("the listener's count");
        println!("rclpy heard {heard}; the ros2 episode recorded {recorded_wrench} F/T samples, max |F| {recorded_fmax:.6} N");
        // daq publishes every sample from its start; what it sent before DDS discovery
        // matched this subscriber is not delivered (a volatile reader), so the recorded
        // samples are counted from the first one heard. Its writer keeps the last second
        // of samples for a subscriber that falls behind, and drops rather than stall
        // beyond that: all but 1 % of the rest must arrive, and discovery must have
        // matched within the episode's first tenth.
        let heard_stamps: Vec<u64> = std::fs::read_to_string(&stamps_file)
            .unwrap()
            .lines()
            .map(|l| l.parse().unwrap())
            .collect();
        let first = *heard_stamps.first().expect("the listener heard something");
        let last = *recorded_stamps.last().unwrap();
        let due = recorded_stamps.iter().filter(|&&t| t >= first).count() as u64;
        let got = heard_stamps
            .iter()
            .filter(|&&t| t >= first && t <= last)
            .count() as u64;
        println!("from the first heard stamp on: {got} heard of {due} recorded");
        assert!(
            due * 10 >= recorded_wrench * 9,
            "{due} of {recorded_wrench}"
        );
        assert!(got * 100 >= due * 99, "{heard}: {got} of {due}");
        assert_eq!(heard["frame_id"], "ati_ft");
        let fmax = heard["max_force_n"].as_f64().unwrap();
        // Every recorded sample was published, so the largest force heard is the
        // recorded one (more if the tool pressed harder outside the episode), or its
        // neighbour's, 1.25 ms away, if that one sample was among the dropped.
        assert!(
            fmax >= recorded_fmax * 0.98 && recorded_fmax > 0.3,
            "the heard maximum {fmax} is below the recorded {recorded_fmax}"
        );
    }
    assert_eq!(
        results[0].0, results[1].0,
        "the two transports' labels: {results:?}"
    );
    assert_eq!(results[0].0, rec::Label::Success, "{results:?}");
}
