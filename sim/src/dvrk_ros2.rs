//! A dVRK arm as `dvrk_ros2` serves it: CRTK topics over DDS (RustDDS, no ROS
//! installation), the same world behind them as the streamer emulator's.
//!
//! - Published every period (10 ms), in this order: `jaw/measured_js`,
//!   `jaw/setpoint_js`, `measured_js`, `setpoint_js` (`sensor_msgs/msg/JointState`, the
//!   dVRK's joint names) and `measured_cp` (`geometry_msgs/msg/PoseStamped`). The header
//!   stamp is the ROS time (wall clock) of the physics tick the state comes from.
//! - `operating_state` (`crtk_msgs/msg/OperatingState`) as the dVRK publishes it: when
//!   the state, homed or busy flag changes (and once at start), from a latched publisher
//!   (reliable, transient local, keep last 1), so a subscriber that joins later still
//!   gets the current state. cisst-ros bridges the arm's `operating_state` write event
//!   with `AddPublisherFromEventWrite`, whose default is `latch = true`, queue 1.
//! - Subscribed: `servo_jp`, `jaw/servo_jp`, `move_jp`, `jaw/move_jp`
//!   (`sensor_msgs/msg/JointState`; the positions are used, names and the other arrays
//!   ignored as dvrk_ros2 does) and `hold` (`std_msgs/msg/Empty`), drained once per
//!   period. A joint command with too few positions is counted malformed.
//! - QoS as rclcpp's default: reliable, volatile, keep last 10.
//! - Faults: a `silence` / `stall` of the arm's fault key stops its publishers (a dVRK
//!   that went away); other faults are the streamer's (UDP) and do not apply.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use ros2_client::dds::{Publisher, Subscription};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile,
};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::crtk_msgs::OperatingState;
use schemas::msgs::geometry_msgs::{Point, Pose, PoseStamped, Quaternion};
use schemas::msgs::sensor_msgs::JointState;
use schemas::msgs::std_msgs::{Empty, Header};
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};

use crate::config::Ros2ArmConfig;
use crate::error::SimError;
use crate::faults::Injector;
use crate::pace::Ticker;
use crate::shared::Shared;
use crate::world::{ArmCommand, OpState};

fn qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// The QoS of `operating_state`: a latched event publisher (ROS 2's latching is transient
/// local durability).
fn latched_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

struct Pubs {
    jaw_measured: Publisher<JointState>,
    jaw_setpoint: Publisher<JointState>,
    measured: Publisher<JointState>,
    setpoint: Publisher<JointState>,
    state: Publisher<OperatingState>,
    measured_cp: Publisher<PoseStamped>,
}

struct Subs {
    servo_jp: Subscription<JointState>,
    jaw_servo_jp: Subscription<JointState>,
    move_jp: Subscription<JointState>,
    jaw_move_jp: Subscription<JointState>,
    hold: Subscription<Empty>,
}

/// Starts the arm's node and its thread.
pub(crate) fn spawn(shared: Arc<Shared>, rc: &Ros2ArmConfig) -> Result<JoinHandle<()>, SimError> {
    let (arm, key) = crate::dvrk::arm_and_fault_key(&rc.arm, &rc.fault_key)?;
    let ns = format!("/{}", rc.namespace.trim_matches('/'));
    let err = |what: &str, e: String| SimError::Config(format!("ROS 2 {ns}: {what}: {e}"));
    let ctx = Context::with_options(ContextOptions::new().domain_id(rc.domain_id))
        .map_err(|e| err("joining the DDS domain", format!("{e:?}")))?;
    let node_name = format!("dvrk_sim_{}", rc.arm.to_lowercase());
    let mut node = ctx
        .new_node(
            NodeName::new("/", &node_name).map_err(|e| err("node name", format!("{e:?}")))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| err("creating the node", format!("{e:?}")))?;
    let q = qos();
    let name = |topic: &str| -> Result<Name, SimError> {
        let (sub, base) = match topic.rsplit_once('/') {
            Some((sub, base)) => (format!("{ns}/{sub}"), base),
            None => (ns.clone(), topic),
        };
        Name::new(&sub, base).map_err(|e| err(topic, format!("{e:?}")))
    };
    let js = || MessageTypeName::new("sensor_msgs", "JointState");
    let mut publ = |topic: &str| -> Result<Publisher<JointState>, SimError> {
        let t = node
            .create_topic(&name(topic)?, js(), &q)
            .map_err(|e| err(topic, format!("{e:?}")))?;
        node.create_publisher(&t, None)
            .map_err(|e| err(topic, format!("{e:?}")))
    };
    let (jaw_measured, jaw_setpoint) = (publ("jaw/measured_js")?, publ("jaw/setpoint_js")?);
    let (measured, setpoint) = (publ("measured_js")?, publ("setpoint_js")?);
    let t = node
        .create_topic(
            &name("operating_state")?,
            MessageTypeName::new("crtk_msgs", "OperatingState"),
            &latched_qos(),
        )
        .map_err(|e| err("operating_state", format!("{e:?}")))?;
    let state = node
        .create_publisher(&t, None)
        .map_err(|e| err("operating_state", format!("{e:?}")))?;
    let t = node
        .create_topic(
            &name("measured_cp")?,
            MessageTypeName::new("geometry_msgs", "PoseStamped"),
            &q,
        )
        .map_err(|e| err("measured_cp", format!("{e:?}")))?;
    let measured_cp = node
        .create_publisher(&t, None)
        .map_err(|e| err("measured_cp", format!("{e:?}")))?;
    let pubs = Pubs {
        jaw_measured,
        jaw_setpoint,
        measured,
        setpoint,
        state,
        measured_cp,
    };
    let mut sub = |topic: &str| -> Result<Subscription<JointState>, SimError> {
        let t = node
            .create_topic(&name(topic)?, js(), &q)
            .map_err(|e| err(topic, format!("{e:?}")))?;
        node.create_subscription(&t, None)
            .map_err(|e| err(topic, format!("{e:?}")))
    };
    let (servo_jp, jaw_servo_jp) = (sub("servo_jp")?, sub("jaw/servo_jp")?);
    let (move_jp, jaw_move_jp) = (sub("move_jp")?, sub("jaw/move_jp")?);
    let t = node
        .create_topic(
            &name("hold")?,
            MessageTypeName::new("std_msgs", "Empty"),
            &q,
        )
        .map_err(|e| err("hold", format!("{e:?}")))?;
    let hold = node
        .create_subscription(&t, None)
        .map_err(|e| err("hold", format!("{e:?}")))?;
    let subs = Subs {
        servo_jp,
        jaw_servo_jp,
        move_jp,
        jaw_move_jp,
        hold,
    };
    std::thread::Builder::new()
        .name(format!("ros2-{}", rc.arm.to_lowercase()))
        .spawn(move || {
            let _keep = (node, ctx);
            arm_loop(shared, pubs, subs, arm, key)
        })
        .map_err(|e| SimError::io("spawn", e))
}

/// A ROS time `t` seconds after `t0`.
fn stamp(t0: SystemTime, t: f64) -> Time {
    let at = t0 + Duration::from_secs_f64(t.max(0.0));
    let ns = at
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    Time::from_ns(ns)
}

fn joint_state(stamp: Time, names: &[&str], pos: &[f64], vel: &[f64], eff: &[f64]) -> JointState {
    JointState {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        name: names.iter().map(|n| (*n).to_owned()).collect(),
        position: pos.to_vec(),
        velocity: vel.to_vec(),
        effort: eff.to_vec(),
    }
}

fn arm_loop(shared: Arc<Shared>, pubs: Pubs, subs: Subs, arm: usize, key: &'static str) {
    crate::pace::enter_device_thread(shared.scenario.rt_priority);
    let period = shared.scenario.dvrk.period_s.clamp(0.001, 1.0);
    // The wall clock when the emulator's clock (`shared.start`) read 0.
    let t0 = SystemTime::now() - shared.start.elapsed();
    let mut inj = Injector::new(key);
    let base_frame = format!("PSM{}_base", arm + 1);
    let mut tick = Ticker::new(Duration::from_secs_f64(period));
    let mut last_t = f64::NAN;
    let mut last_state = None;
    while !shared.shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        inj.refresh(&shared.faults, now);
        if !inj.silent(now) {
            drain_commands(&shared, &subs, arm);
            let (ts, snap) = {
                let mut s = shared.slot();
                s.catch_up();
                (s.emulator_time(shared.start), s.world.arm(arm).clone())
            };
            // As the UDP streamer: a wake within the tick of the last one (a burst
            // after a late wake) has nothing new to publish.
            if ts != last_t {
                last_t = ts;
                publish(&pubs, stamp(t0, ts), &snap, &base_frame, &mut last_state);
            }
        }
        tick.wait();
    }
}

/// One period's samples of arm `snap`, all stamped `st`, in the documented order; the
/// operating state only when it differs from `last_state` (what was published last).
fn publish(
    pubs: &Pubs,
    st: Time,
    snap: &crate::world::Arm,
    base_frame: &str,
    last_state: &mut Option<(&'static str, bool, bool)>,
) {
    let arm_names = &PSM_JOINT_NAMES[..PSM_JAW];
    let jaw_names = &PSM_JOINT_NAMES[PSM_JAW..];
    let (state, homed) = match snap.state {
        OpState::Enabled => ("ENABLED", true),
        OpState::Fault => ("FAULT", false),
    };
    let busy = snap.is_busy();
    // A publisher with no reader yet, or a full history, is not an error of the
    // arm: the sample is lost as DDS loses it.
    let _ = pubs.jaw_measured.publish(joint_state(
        st,
        jaw_names,
        &[snap.jaw],
        &[snap.jaw_velocity],
        &[0.0],
    ));
    let _ = pubs.jaw_setpoint.publish(joint_state(
        st,
        jaw_names,
        &[snap.jaw_setpoint],
        &[],
        &[0.0],
    ));
    let _ = pubs.measured.publish(joint_state(
        st,
        arm_names,
        &snap.measured,
        &snap.velocity,
        &snap.effort,
    ));
    let _ = pubs.setpoint.publish(joint_state(
        st,
        arm_names,
        &snap.setpoint,
        &snap.setpoint_velocity,
        &[],
    ));
    let _ = pubs.measured_cp.publish(PoseStamped {
        header: Header {
            stamp: st,
            frame_id: base_frame.to_owned(),
        },
        pose: tip_pose(snap),
    });
    if *last_state == Some((state, homed, busy)) {
        return;
    }
    let sent = pubs.state.publish(OperatingState {
        header: Header {
            stamp: st,
            frame_id: String::new(),
        },
        state: state.into(),
        is_homed: homed,
        is_busy: busy,
    });
    if sent.is_ok() {
        *last_state = Some((state, homed, busy));
    }
}

fn six(p: &[f64]) -> [f64; 6] {
    [p[0], p[1], p[2], p[3], p[4], p[5]]
}

/// The tool tip's pose in the arm's frame (origin at the remote centre of motion): the
/// tool's z axis along the shaft, turned by the roll joint about it.
fn tip_pose(a: &crate::world::Arm) -> Pose {
    let r = a.rcm();
    let p = [a.tip[0] - r[0], a.tip[1] - r[1], a.tip[2] - r[2]];
    let d = crate::world::shaft_direction(a.measured[0], a.measured[1]);
    let [x, y, z, w] = shaft_quaternion(d, a.measured[3]);
    Pose {
        position: Point {
            x: p[0],
            y: p[1],
            z: p[2],
        },
        orientation: Quaternion { x, y, z, w },
    }
}

/// The rotation taking the tool's z axis onto the shaft direction `d` (unit), then
/// turning it by `roll` about the shaft, as an `x, y, z, w` quaternion.
fn shaft_quaternion(d: [f64; 3], roll: f64) -> [f64; 4] {
    // The shortest rotation taking z = (0, 0, 1) onto d: (z × d, 1 + z·d), normalised.
    let (x, y, w) = (-d[1], d[0], 1.0 + d[2]);
    let n = (x * x + y * y + w * w).sqrt();
    let align = if n < 1e-9 {
        [1.0, 0.0, 0.0, 0.0] // d = -z: half a turn about x
    } else {
        [x / n, y / n, 0.0, w / n]
    };
    let (s, c) = (roll / 2.0).sin_cos();
    quat_mul([d[0] * s, d[1] * s, d[2] * s, c], align)
}

/// Hamilton product of two `x, y, z, w` quaternions.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// Applies every command waiting on the arm's command topics.
fn drain_commands(shared: &Shared, subs: &Subs, arm: usize) {
    let mut cmds: Vec<ArmCommand> = Vec::new();
    let mut bad = 0u64;
    for (sub, n, make) in [
        (
            &subs.servo_jp,
            PSM_JAW,
            (|p: &[f64]| ArmCommand::ServoJp(six(p))) as fn(&[f64]) -> ArmCommand,
        ),
        (&subs.move_jp, PSM_JAW, |p: &[f64]| {
            ArmCommand::MoveJp(six(p))
        }),
        (&subs.jaw_servo_jp, 1, |p: &[f64]| {
            ArmCommand::JawServoJp(p[0])
        }),
        (&subs.jaw_move_jp, 1, |p: &[f64]| {
            ArmCommand::JawMoveJp(p[0])
        }),
    ] {
        loop {
            match sub.take() {
                Ok(Some((m, _))) if m.position.len() >= n => cmds.push(make(&m.position)),
                Ok(Some(_)) => bad += 1,
                Err(_) => {
                    bad += 1;
                    break;
                }
                Ok(None) => break,
            }
        }
    }
    while let Ok(Some(_)) = subs.hold.take() {
        cmds.push(ArmCommand::Hold);
    }
    if bad > 0 {
        shared
            .stats
            .dvrk_malformed
            .fetch_add(bad, Ordering::Relaxed);
    }
    if !cmds.is_empty() {
        shared
            .stats
            .dvrk_commands
            .fetch_add(cmds.len() as u64, Ordering::Relaxed);
        let mut s = shared.slot();
        for c in cmds {
            s.world.command(arm, c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `v` turned by the unit quaternion `q`.
    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let c = |q: [f64; 4]| [-q[0], -q[1], -q[2], q[3]];
        let r = quat_mul(quat_mul(q, [v[0], v[1], v[2], 0.0]), c(q));
        [r[0], r[1], r[2]]
    }

    #[test]
    fn the_pose_points_the_tools_z_along_the_shaft() {
        for (yaw, pitch, roll) in [(0.0, 0.0, 0.0), (0.3, -0.2, 0.0), (-0.5, 0.4, 1.2)] {
            let d = crate::world::shaft_direction(yaw, pitch);
            let q = shaft_quaternion(d, roll);
            let n: f64 = q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-12, "not a unit quaternion: {q:?}");
            let z = rotate(q, [0.0, 0.0, 1.0]);
            for i in 0..3 {
                assert!((z[i] - d[i]).abs() < 1e-12, "{yaw} {pitch}: {z:?} vs {d:?}");
            }
        }
        // The roll turns x about the shaft by that angle.
        let d = crate::world::shaft_direction(0.3, -0.2);
        let (x0, x1) = (
            rotate(shaft_quaternion(d, 0.0), [1.0, 0.0, 0.0]),
            rotate(shaft_quaternion(d, 0.7), [1.0, 0.0, 0.0]),
        );
        let dot: f64 = (0..3).map(|i| x0[i] * x1[i]).sum();
        assert!((dot - 0.7_f64.cos()).abs() < 1e-12, "{dot}");
    }
}
