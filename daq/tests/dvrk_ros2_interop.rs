//! daq's ROS 2 transport against an independent ROS 2 implementation: the real rclpy
//! with Fast DDS (PyPI's ros-* wheels, `.venv-ros2` from scripts/setup) plays dvrk_ros2
//! (tests/python/ros2_peer.py). It publishes JointState at 100 Hz on the CRTK topics;
//! daq's rings get every sample, values intact, no gap on loopback; daq publishes
//! servo_jp / jaw/servo_jp and the peer receives exactly what was put in the command
//! ring. crtk_msgs has no wheel, so the ENABLED state comes from a ros2-client node of
//! this test.
#![cfg(feature = "ros2")]

use daq::drivers::dvrk::{PsmCommands, PsmRings};
use daq::drivers::dvrk_ros2::{Ros2PsmConfig, Ros2PsmDriver};
use daq::ring::{Producer, Start};
use ros2_client::dds::Publisher;
use ros2_client::{Context, MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use schemas::msgs::crtk_msgs::OperatingState;
use schemas::msgs::std_msgs::Header;
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};
use schemas::{Arm, CommandKind, CommandSample, JointSample};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const RATE: f64 = 100.0;
const SECONDS: f64 = 4.0;
const COMMANDS: u64 = 40;

#[test]
fn rclpy_publishes_what_daq_records_and_receives_what_daq_sends() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let py = root.join(".venv-ros2/bin/python");
    if !py.exists() {
        eprintln!(
            "SKIPPED: {} is absent (scripts/setup makes it with rclpy from PyPI)",
            py.display()
        );
        return;
    }
    let ns = format!("i{}/PSM1", std::process::id());

    // daq's side.
    let measured_ring = Producer::<JointSample>::heap(4096).unwrap();
    let mut m_reader = measured_ring.handle().reader(Start::Oldest);
    let rings = PsmRings {
        measured: measured_ring,
        setpoint: Producer::heap(4096).unwrap(),
        state: Producer::heap(64).unwrap(),
    };
    let mut cmd_ring = Producer::<CommandSample>::heap(256).unwrap();
    let cmds = PsmCommands {
        input: cmd_ring.handle().reader(Start::Next),
        sent: Producer::heap(256).unwrap(),
    };
    let mut cfg = Ros2PsmConfig::new(Arm::Psm1);
    cfg.namespace = ns.clone();
    let drv = Ros2PsmDriver::start(cfg, rings, Some(cmds)).unwrap();

    // The arm's state, ENABLED, from a node of this test.
    let ctx = Context::new().unwrap();
    let mut node = ctx
        .new_node(
            NodeName::new("/", "arm_state").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let topic = node
        .create_topic(
            &Name::new(&format!("/{ns}"), "operating_state").unwrap(),
            MessageTypeName::new("crtk_msgs", "OperatingState"),
            &QosProfile::publisher_default(),
        )
        .unwrap();
    let state: Publisher<OperatingState> = node.create_publisher(&topic, None).unwrap();

    let mut peer = Command::new(&py)
        .arg(root.join("tests/python/ros2_peer.py"))
        .args(["--ns", &ns, "--rate", &RATE.to_string()])
        .args(["--seconds", &SECONDS.to_string()])
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let out = peer.stdout.take().unwrap();
    let lines = std::thread::spawn(move || {
        BufReader::new(out)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<_>>()
    });

    // Record the stream; once 100 samples are in and the state says ENABLED, send the
    // commands, one per period.
    let mut got: Vec<JointSample> = Vec::new();
    let mut sent: Vec<[f64; 7]> = Vec::new();
    let end = Instant::now() + Duration::from_secs_f64(SECONDS + 20.0);
    let mut next_cmd = Instant::now();
    while Instant::now() < end && peer.try_wait().unwrap().is_none() {
        while let Some(r) = m_reader.try_next() {
            got.push(r.sample);
        }
        let enabled = drv
            .stats()
            .states
            .load(std::sync::atomic::Ordering::Relaxed)
            > 0;
        if !enabled || got.len() < 10 {
            let _ = state.publish(OperatingState {
                header: Header::default(),
                state: "ENABLED".into(),
                is_homed: true,
                is_busy: false,
            });
        }
        if enabled
            && got.len() >= 100
            && (sent.len() as u64) < COMMANDS
            && Instant::now() >= next_cmd
        {
            let k = sent.len() as f64;
            let position = [
                0.01 * k,
                -0.02,
                0.1 + 1e-3 * k,
                0.3,
                -0.4,
                0.5,
                0.25 + 1e-3 * k,
            ];
            cmd_ring.push(&CommandSample {
                t_mono_ns: schemas::clock::mono_now_ns(),
                seq: sent.len() as u64 + 1,
                position,
                arm: Arm::Psm1 as u32,
                kind: CommandKind::ServoJp as u32,
                ..Default::default()
            });
            sent.push(position);
            next_cmd += Duration::from_millis(10);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let status = peer.wait().unwrap();
    let lines = lines.join().unwrap();
    while let Some(r) = m_reader.try_next() {
        got.push(r.sample);
    }
    let stats = drv.stop().unwrap();
    assert!(status.success(), "the rclpy peer failed: {lines:?}");

    // Every sample the peer published after daq's first, in order, values intact.
    let published: u64 = lines
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find_map(|v| v["published"].as_u64())
        .expect("the peer's count");
    assert!(
        !got.is_empty(),
        "daq got nothing from the peer: {lines:?} {stats:?}"
    );
    let ks: Vec<u64> = got
        .iter()
        .map(|s| ((s.device_time_s - 1000.0) * RATE).round() as u64)
        .collect();
    let first = ks[0];
    println!(
        "peer published {published}; daq got {} (k {first}..{}), stats {stats:?}",
        got.len(),
        ks.last().unwrap()
    );
    assert_eq!(
        ks,
        (first..first + ks.len() as u64).collect::<Vec<_>>(),
        "gaps or repeats in the recorded stream"
    );
    assert_eq!(
        first + ks.len() as u64,
        published,
        "the last samples are missing"
    );
    assert!(first < 20, "{first} samples lost before daq's first");
    for (s, k) in got.iter().zip(&ks) {
        for i in 0..PSM_JAW {
            assert!((s.position[i] - (*k as f64 * 1e-4 + i as f64)).abs() < 1e-12);
        }
        assert!(
            (s.position[PSM_JAW] - *k as f64 * 1e-4).abs() < 1e-12,
            "jaw of {k}"
        );
        assert_eq!(s.valid, 1);
    }
    assert_eq!(stats.lost, 0);
    assert_eq!(stats.wrong_shape, 0);

    // The peer received exactly the commands, in order, with dvrk_ros2's names.
    let recv: Vec<serde_json::Value> = lines
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["topic"].is_string())
        .collect();
    let positions = |topic: &str| -> Vec<Vec<f64>> {
        recv.iter()
            .filter(|v| v["topic"] == topic)
            .map(|v| {
                let bits: Vec<u64> = serde_json::from_value(v["position_bits"].clone()).unwrap();
                bits.into_iter().map(f64::from_bits).collect()
            })
            .collect()
    };
    assert_eq!(sent.len() as u64, COMMANDS, "not every command was sent");
    let arm: Vec<Vec<f64>> = sent.iter().map(|p| p[..PSM_JAW].to_vec()).collect();
    let jaw: Vec<Vec<f64>> = sent.iter().map(|p| vec![p[PSM_JAW]]).collect();
    assert_eq!(positions("servo_jp"), arm);
    assert_eq!(positions("jaw/servo_jp"), jaw);
    let names: Vec<String> = serde_json::from_value(
        recv.iter().find(|v| v["topic"] == "servo_jp").unwrap()["name"].clone(),
    )
    .unwrap();
    assert_eq!(names, PSM_JOINT_NAMES[..PSM_JAW].to_vec());
    assert_eq!(stats.commands_sent, COMMANDS);
}
