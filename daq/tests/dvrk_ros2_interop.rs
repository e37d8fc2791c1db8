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
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use schemas::msgs::crtk_msgs::OperatingState;
use schemas::msgs::std_msgs::Header;
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};
use schemas::{Arm, CommandKind, CommandSample, JointSample, PoseSample};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const RATE: f64 = 100.0;
const SECONDS: f64 = 4.0;
const COMMANDS: u64 = 40;
/// The position of the probe commands sent until the peer has heard one.
const PROBE: f64 = 9.0;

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
    let pose_ring = Producer::<PoseSample>::heap(4096).unwrap();
    let mut p_reader = pose_ring.handle().reader(Start::Oldest);
    let drv = Ros2PsmDriver::start(cfg, rings, pose_ring, Some(cmds)).unwrap();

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
            // As dvrk_ros2 publishes it: latched (transient local, keep last 1).
            &QosProfile::publisher_default()
                .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1 }),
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
    let (line_tx, line_rx) = std::sync::mpsc::channel::<String>();
    let lines = std::thread::spawn(move || {
        let mut all = Vec::new();
        for l in BufReader::new(out).lines().map_while(Result::ok) {
            let _ = line_tx.send(l.clone());
            all.push(l);
        }
        all
    });

    // Record the stream; once 100 samples are in and the state says ENABLED, send the
    // commands, one per period.
    let mut got: Vec<JointSample> = Vec::new();
    let mut sent: Vec<[f64; 7]> = Vec::new();
    // The peer ends itself; the bound is for a peer that hangs (a loaded machine slows
    // it several times over).
    let end = Instant::now() + Duration::from_secs(180);
    let mut next_cmd = Instant::now();
    // Commands published before the peer's reader has matched daq's writer are lost
    // (volatile, as to a dVRK not yet running): probes go out until the peer has one,
    // then the counted commands.
    let mut peer_has_one = false;
    let mut seq = 0u64;
    while Instant::now() < end && peer.try_wait().unwrap().is_none() {
        peer_has_one |= line_rx.try_iter().any(|l| l.contains("\"servo_jp\""));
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
            let position = if peer_has_one {
                [
                    0.01 * k,
                    -0.02,
                    0.1 + 1e-3 * k,
                    0.3,
                    -0.4,
                    0.5,
                    0.25 + 1e-3 * k,
                ]
            } else {
                [PROBE; 7]
            };
            seq += 1;
            cmd_ring.push(&CommandSample {
                t_mono_ns: schemas::clock::mono_now_ns(),
                seq,
                position,
                arm: Arm::Psm1 as u32,
                kind: CommandKind::ServoJp as u32,
                ..Default::default()
            });
            if peer_has_one {
                sent.push(position);
            }
            next_cmd = Instant::now() + Duration::from_millis(10);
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
    // Each arm sample carries the jaw of its own period, or (when that jaw came more
    // than 2 ms after it) the nearest one there was, and then it is counted as a
    // mismatch. Unloaded, 0 to 3 of 400 are; with training running beside it, up to
    // 18 were (the jaw topic was once drained 16 periods ahead of the arm's: the jaws
    // are kept by stamp for that).
    let mut other_jaw = 0;
    for (s, k) in got.iter().zip(&ks) {
        for i in 0..PSM_JAW {
            assert!((s.position[i] - (*k as f64 * 1e-4 + i as f64)).abs() < 1e-12);
        }
        let jaw_k = (s.position[PSM_JAW] / 1e-4).round() as u64;
        other_jaw += (jaw_k != *k) as u64;
        assert_eq!(s.valid, 1);
    }
    println!("{other_jaw} arm samples with another period's jaw");
    // (jaw_mismatch counts the setpoints' too.)
    assert!(
        other_jaw <= stats.jaw_mismatch,
        "an uncounted other-period jaw"
    );
    assert!(
        other_jaw * 2 < got.len() as u64,
        "{other_jaw}: the join is broken"
    );
    assert_eq!(stats.lost, 0);
    assert_eq!(stats.wrong_shape, 0);
    // measured_cp (PoseStamped) into the pose ring, as sent.
    let mut poses = Vec::new();
    while let Some(r) = p_reader.try_next() {
        poses.push(r.sample);
    }
    assert!(
        poses.len() as u64 + 20 >= published,
        "{} poses",
        poses.len()
    );
    for p in &poses {
        let k = ((p.device_time_s - 1000.0) * RATE).round();
        assert!((p.position[0] - k * 1e-4).abs() < 1e-12, "{p:?}");
        assert_eq!(p.orientation, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(p.valid, 1);
    }

    // The peer received exactly the commands, in order, with dvrk_ros2's names.
    let recv: Vec<serde_json::Value> = lines
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["topic"].is_string())
        .collect();
    let positions = |topic: &str| -> Vec<Vec<f64>> {
        recv.iter()
            .filter(|v| v["topic"] == topic)
            .filter(|v| v["position_bits"][0].as_u64() != Some(PROBE.to_bits()))
            .map(|v| {
                let bits: Vec<u64> = serde_json::from_value(v["position_bits"].clone()).unwrap();
                bits.into_iter().map(f64::from_bits).collect()
            })
            .collect()
    };
    assert_eq!(sent.len() as u64, COMMANDS, "not every command was sent");
    let arm: Vec<Vec<f64>> = sent.iter().map(|p| p[..PSM_JAW].to_vec()).collect();
    let got_arm = positions("servo_jp");
    println!(
        "received {} counted servo_jp: first {:?} last {:?}",
        got_arm.len(),
        got_arm.first(),
        got_arm.last()
    );
    let jaw: Vec<Vec<f64>> = sent.iter().map(|p| vec![p[PSM_JAW]]).collect();
    assert_eq!(positions("servo_jp"), arm);
    assert_eq!(positions("jaw/servo_jp"), jaw);
    let names: Vec<String> = serde_json::from_value(
        recv.iter().find(|v| v["topic"] == "servo_jp").unwrap()["name"].clone(),
    )
    .unwrap();
    assert_eq!(names, PSM_JOINT_NAMES[..PSM_JAW].to_vec());
    let probes = recv.iter().filter(|v| v["topic"] == "servo_jp").count() - COMMANDS as usize;
    println!("{probes} probe commands before the peer's reader had matched");
    assert_eq!(stats.commands_sent, seq);
}
