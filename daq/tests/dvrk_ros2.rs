//! The ROS 2 arm driver against a peer node on loopback DDS (a `ros2-client` node of
//! this test playing dvrk_ros2): what it publishes lands in the rings as the streamer's
//! telemetry does, bad samples are counted and dropped, and commands go out only while
//! the arm says ENABLED and no other node publishes on the command topics, exactly as
//! they were put in the command ring.
#![cfg(feature = "ros2")]

use daq::drivers::dvrk::{PsmCommands, PsmRings};
use daq::drivers::dvrk_ros2::{Ros2PsmConfig, Ros2PsmDriver};
use daq::ring::{Producer, Start};
use ros2_client::dds::{Publisher, Subscription};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::crtk_msgs::OperatingState;
use schemas::msgs::sensor_msgs::JointState;
use schemas::msgs::std_msgs::Header;
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};
use schemas::{Arm, CommandKind, CommandSample, JointSample};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

fn js(names: &[&str], pos: &[f64], t_s: f64) -> JointState {
    JointState {
        header: Header {
            stamp: Time::from_ns((t_s * 1e9) as u64),
            frame_id: String::new(),
        },
        name: names.iter().map(|n| n.to_string()).collect(),
        position: pos.to_vec(),
        velocity: vec![0.0; pos.len()],
        effort: vec![0.0; pos.len()],
    }
}

fn state(s: &str) -> OperatingState {
    OperatingState {
        header: Header::default(),
        state: s.into(),
        is_homed: true,
        is_busy: false,
    }
}

/// Polls `f` until it gives `Some`, at most `secs` (DDS discovery takes a moment).
fn until<T>(secs: u64, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < end, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The QoS dvrk_ros2 publishes `operating_state` with: a latched event publisher
/// (cisst-ros `AddPublisherFromEventWrite`, `latch = true`, queue 1), published on change.
fn latched() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

/// The QoS of dvrk_ros2's periodic topics and command subscriptions (rclcpp's default).
fn volatile() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// The ROS name of the arm's topic `t` (`jaw/measured_js`, …) under namespace `ns`.
fn topic_name(ns: &str, t: &str) -> Name {
    match t.rsplit_once('/') {
        Some((a, b)) => Name::new(&format!("/{ns}/{a}"), b).unwrap(),
        None => Name::new(&format!("/{ns}"), t).unwrap(),
    }
}

fn joint_state_type() -> MessageTypeName {
    MessageTypeName::new("sensor_msgs", "JointState")
}

/// A DDS participant of its own with one node `name` (another process, as DDS sees it).
fn participant(name: &str) -> (Context, ros2_client::Node) {
    let ctx = Context::new().unwrap();
    let node = ctx
        .new_node(
            NodeName::new("/", name).unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    (ctx, node)
}

#[test]
fn a_dvrk_ros2_peer_fills_the_rings_and_receives_only_enabled_commands() {
    let ns = format!("t{}/PSM1", std::process::id());
    // The peer: dvrk_ros2 as the driver sees it.
    let (_ctx, mut node) = participant("fake_dvrk");
    let qos = volatile();
    let name = |t: &str| topic_name(&ns, t);
    let jst = joint_state_type;
    let mut publ = |t: &str| -> Publisher<JointState> {
        let topic = node.create_topic(&name(t), jst(), &qos).unwrap();
        node.create_publisher(&topic, None).unwrap()
    };
    let measured = publ("measured_js");
    let jaw = publ("jaw/measured_js");
    let st_topic = node
        .create_topic(
            &name("operating_state"),
            MessageTypeName::new("crtk_msgs", "OperatingState"),
            &latched(),
        )
        .unwrap();
    let op: Publisher<OperatingState> = node.create_publisher(&st_topic, None).unwrap();
    let mut subscribe = |t: &str| -> Subscription<JointState> {
        let topic = node.create_topic(&name(t), jst(), &qos).unwrap();
        node.create_subscription(&topic, None).unwrap()
    };
    let servo = subscribe("servo_jp");
    let jaw_servo = subscribe("jaw/servo_jp");

    // The driver, on heap rings.
    let measured_ring = Producer::<JointSample>::heap(1024).unwrap();
    let mut m_reader = measured_ring.handle().reader(Start::Oldest);
    let state_ring = Producer::heap(64).unwrap();
    let mut s_reader = state_ring.handle().reader(Start::Oldest);
    let rings = PsmRings {
        measured: measured_ring,
        setpoint: Producer::heap(1024).unwrap(),
        state: state_ring,
    };
    let mut cmd_ring = Producer::<CommandSample>::heap(64).unwrap();
    let sent = Producer::<CommandSample>::heap(64).unwrap();
    let mut sent_reader = sent.handle().reader(Start::Oldest);
    let cmds = PsmCommands {
        input: cmd_ring.handle().reader(Start::Next),
        sent,
    };
    let mut cfg = Ros2PsmConfig::new(Arm::Psm1);
    cfg.namespace = ns.clone();
    let drv = Ros2PsmDriver::start(cfg, rings, Producer::heap(64).unwrap(), Some(cmds)).unwrap();
    let stats = drv.stats().clone();

    // Discovery: publish until the driver has a sample.
    let arm_names = &PSM_JOINT_NAMES[..PSM_JAW];
    let jaw_names = &PSM_JOINT_NAMES[PSM_JAW..];
    let q = [0.1, -0.2, 0.12, 0.3, -0.4, 0.5];
    let mut t = 100.0;
    let first = until(20, "the first joint sample", || {
        t += 0.01;
        jaw.publish(js(jaw_names, &[0.7], t)).unwrap();
        measured.publish(js(arm_names, &q, t)).unwrap();
        op.publish(state("DISABLED")).unwrap();
        m_reader.try_next()
    });
    assert_eq!(&first.sample.position[..PSM_JAW], &q);
    assert_eq!(first.sample.position[PSM_JAW], 0.7, "joined with its jaw");
    // One of the stamps sent (10 ms apart from 100.01 s).
    let d = first.sample.device_time_s;
    assert!(d > 100.0 && d <= t + 1e-9, "{d}");
    assert!(
        ((d - 100.0) / 0.01 - ((d - 100.0) / 0.01).round()).abs() < 1e-6,
        "{d}"
    );
    while m_reader.try_next().is_some() {}
    until(5, "the DISABLED state", || s_reader.try_next());

    // Wrong names and too many joints: counted, not pushed.
    let wrong = stats.wrong_shape.load(Ordering::Relaxed);
    let bad_names = ["a", "b", "c", "d", "e", "f"];
    measured.publish(js(&bad_names, &q, t + 1.0)).unwrap();
    measured.publish(js(&[], &[0.0; 9], t + 1.01)).unwrap();
    until(5, "two wrong-shape counts", || {
        (stats.wrong_shape.load(Ordering::Relaxed) >= wrong + 2).then_some(())
    });
    // A NaN: pushed, marked invalid.
    measured
        .publish(js(arm_names, &[f64::NAN; 6], t + 1.02))
        .unwrap();
    // Samples of the discovery loop may still be arriving: read up to the NaN one, by
    // its stamp, and check that neither refused sample was among them.
    let mut read = Vec::new();
    let nan = until(5, "the NaN sample", || {
        let r = m_reader.try_next()?;
        read.push(r.sample.device_time_s);
        ((r.sample.device_time_s - (t + 1.02)).abs() < 1e-6).then_some(r)
    });
    assert_eq!(nan.sample.valid, 0, "a NaN position is not a valid sample");
    assert!(
        !read.iter().any(|d| (d - (t + 1.0)).abs() < 0.005),
        "a refused sample was pushed: {read:?}"
    );

    // A command while DISABLED is not sent.
    let mut c = CommandSample {
        t_mono_ns: schemas::clock::mono_now_ns(),
        seq: 1,
        position: [0.01, 0.02, 0.13, 0.04, 0.05, 0.06, 0.5],
        arm: Arm::Psm1 as u32,
        kind: CommandKind::ServoJp as u32,
        ..Default::default()
    };
    cmd_ring.push(&c);
    until(5, "the refused command", || {
        (stats.commands_not_enabled.load(Ordering::Relaxed) == 1).then_some(())
    });
    assert!(sent_reader.try_next().is_none());

    // ENABLED: the next command reaches the peer, exactly.
    until(5, "the ENABLED state", || {
        op.publish(state("ENABLED")).unwrap();
        s_reader
            .try_next()
            .filter(|s| s.sample.state == schemas::OperatingState::Enabled as u32)
    });
    c.seq = 2;
    c.t_mono_ns = schemas::clock::mono_now_ns();
    cmd_ring.push(&c);
    let got = until(10, "servo_jp at the peer", || servo.take().unwrap());
    let got_jaw = until(10, "jaw/servo_jp at the peer", || jaw_servo.take().unwrap());
    assert_eq!(got.0.position, c.position[..PSM_JAW].to_vec());
    assert_eq!(got.0.name, arm_names.to_vec());
    assert_eq!(got_jaw.0.position, vec![c.position[PSM_JAW]]);
    let echoed = until(5, "the sent ring", || sent_reader.try_next());
    assert_eq!(echoed.sample, c);

    // A second node publishing on servo_jp (another participant, as a teleoperation
    // node or another recorder would be): seen in discovery, and daq's commands are
    // withheld, counted, while it is there.
    let (rival_ctx, mut rival_node) = participant("rival_controller");
    let rival_topic = rival_node
        .create_topic(&name("servo_jp"), jst(), &qos)
        .unwrap();
    let rival: Publisher<JointState> = rival_node.create_publisher(&rival_topic, None).unwrap();
    until(20, "the rival publisher counted", || {
        (stats.command_rivals.load(Ordering::Relaxed) == 1).then_some(())
    });
    c.seq = 3;
    c.t_mono_ns = schemas::clock::mono_now_ns();
    cmd_ring.push(&c);
    until(5, "the contested command", || {
        (stats.commands_contested.load(Ordering::Relaxed) == 1).then_some(())
    });
    assert!(
        sent_reader.try_next().is_none(),
        "a contested command was sent"
    );
    assert_eq!(stats.command_rival_events.load(Ordering::Relaxed), 1);
    // A publisher of another type on a subscribed topic (a PoseStamped on measured_js
    // would be the usual slip): DDS never delivers it; discovery names it.
    let wrong_topic = rival_node
        .create_topic(
            &name("jaw/measured_js"),
            MessageTypeName::new("geometry_msgs", "PoseStamped"),
            &qos,
        )
        .unwrap();
    let wrong: Publisher<schemas::msgs::geometry_msgs::PoseStamped> =
        rival_node.create_publisher(&wrong_topic, None).unwrap();
    until(20, "the wrong-typed publisher counted", || {
        (stats.wrong_type.load(Ordering::Relaxed) == 1).then_some(())
    });
    drop(wrong);
    // The rival leaves: commands go out again.
    drop(rival);
    drop(rival_node);
    drop(rival_ctx);
    until(30, "the rival gone from discovery", || {
        (stats.command_rivals.load(Ordering::Relaxed) == 0).then_some(())
    });
    c.seq = 4;
    c.t_mono_ns = schemas::clock::mono_now_ns();
    cmd_ring.push(&c);
    let again = until(5, "the sent ring after the rival left", || {
        sent_reader.try_next()
    });
    assert_eq!(again.sample, c);
    let got = until(10, "servo_jp at the peer again", || servo.take().unwrap());
    assert_eq!(got.0.position, c.position[..PSM_JAW].to_vec());

    let s = drv.stop().unwrap();
    println!("driver stats: {s:?}");
    assert_eq!(s.commands_sent, 2);
    assert_eq!(s.commands_not_enabled, 1);
    assert_eq!(s.commands_contested, 1);
    assert_eq!(
        s.wrong_type, 0,
        "the wrong-typed publisher left with its node"
    );
}

/// dvrk_ros2 publishes the operating state only when it changes. An arm enabled before
/// daq started has published ENABLED once, before daq's reader existed: the driver must
/// still learn it (from the latched publisher's history), put it in the state ring with
/// the arm's samples, and command the arm.
#[test]
fn an_arm_enabled_before_daq_started_is_known_enabled_and_commanded() {
    let ns = format!("late{}/PSM1", std::process::id());
    let (_ctx, mut node) = participant("dvrk_enabled_earlier");
    let qos = volatile();
    let name = |t: &str| topic_name(&ns, t);
    let jst = joint_state_type;
    let st_topic = node
        .create_topic(
            &name("operating_state"),
            MessageTypeName::new("crtk_msgs", "OperatingState"),
            &latched(),
        )
        .unwrap();
    let op: Publisher<OperatingState> = node.create_publisher(&st_topic, None).unwrap();
    // Once, with no reader on the topic yet.
    op.publish(state("ENABLED")).unwrap();
    let mut publ = |t: &str| -> Publisher<JointState> {
        let topic = node.create_topic(&name(t), jst(), &qos).unwrap();
        node.create_publisher(&topic, None).unwrap()
    };
    let measured = publ("measured_js");
    let jaw = publ("jaw/measured_js");
    let servo_topic = node.create_topic(&name("servo_jp"), jst(), &qos).unwrap();
    let servo: Subscription<JointState> = node.create_subscription(&servo_topic, None).unwrap();

    let state_ring = Producer::heap(1024).unwrap();
    let mut s_reader = state_ring.handle().reader(Start::Oldest);
    let rings = PsmRings {
        measured: Producer::heap(1024).unwrap(),
        setpoint: Producer::heap(1024).unwrap(),
        state: state_ring,
    };
    let mut cmd_ring = Producer::<CommandSample>::heap(64).unwrap();
    let cmds = PsmCommands {
        input: cmd_ring.handle().reader(Start::Next),
        sent: Producer::heap(64).unwrap(),
    };
    let mut cfg = Ros2PsmConfig::new(Arm::Psm1);
    cfg.namespace = ns.clone();
    let drv = Ros2PsmDriver::start(cfg, rings, Producer::heap(64).unwrap(), Some(cmds)).unwrap();
    let stats = drv.stats().clone();

    // The arm streams its joints; the state is not published again.
    let (arm_names, jaw_names) = (&PSM_JOINT_NAMES[..PSM_JAW], &PSM_JOINT_NAMES[PSM_JAW..]);
    let mut t = 200.0;
    let mut states = Vec::new();
    until(20, "ENABLED in the state ring", || {
        t += 0.01;
        jaw.publish(js(jaw_names, &[0.3], t)).unwrap();
        measured.publish(js(arm_names, &[0.0; 6], t)).unwrap();
        while let Some(r) = s_reader.try_next() {
            states.push(r.sample);
        }
        (states.len() >= 3).then_some(())
    });
    assert!(
        states
            .iter()
            .all(|s| s.state == schemas::OperatingState::Enabled as u32),
        "{states:?}"
    );
    assert!(
        states.windows(2).all(|w| w[0].t_mono_ns <= w[1].t_mono_ns),
        "state stamps go back: {states:?}"
    );
    let c = CommandSample {
        t_mono_ns: schemas::clock::mono_now_ns(),
        seq: 1,
        position: [0.01, 0.02, 0.13, 0.04, 0.05, 0.06, 0.5],
        arm: Arm::Psm1 as u32,
        kind: CommandKind::ServoJp as u32,
        ..Default::default()
    };
    cmd_ring.push(&c);
    let got = until(10, "servo_jp at the arm", || servo.take().unwrap());
    assert_eq!(got.0.position, c.position[..PSM_JAW].to_vec());
    let s = drv.stop().unwrap();
    assert_eq!(s.commands_not_enabled, 0);
    assert_eq!(stats.commands_sent.load(Ordering::Relaxed), 1);
}
