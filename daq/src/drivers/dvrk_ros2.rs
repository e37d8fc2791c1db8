//! One dVRK PSM over ROS 2: the CRTK topics `dvrk_ros2` publishes, read and commanded
//! through DDS in pure Rust (`ros2-client` on RustDDS), with no ROS installation.
//!
//! - Subscribed (namespace `/PSM1` by default): `measured_js`, `jaw/measured_js`,
//!   `setpoint_js`, `jaw/setpoint_js` (`sensor_msgs/msg/JointState`) and
//!   `operating_state` (`crtk_msgs/msg/OperatingState`), and `measured_cp`
//!   (`geometry_msgs/msg/PoseStamped`, into its own pose ring). Each sample is stamped on
//!   arrival (RustDDS's reception stamp, taken as its receive thread handles the
//!   datagram, moved onto `CLOCK_MONOTONIC`) and goes through the same decoder as the
//!   streamer's datagrams ([`PsmDecoder::telemetry`]): the jaw joined to its arm, the header stamp kept as the
//!   device time (its offset onto `CLOCK_MONOTONIC` estimated the same way), gaps in it
//!   counted as loss. So the rings are filled exactly as the streamer transport fills
//!   them, and the runner and host cannot tell which transport was used.
//! - A JointState with other joint names (dVRK 2.3's `yaw` … `wrist_yaw`, `jaw`, or
//!   2.2's with `outer_` before them), or arrays of the wrong length, is counted
//!   (`wrong_shape`) and dropped; one with a non-finite position is pushed marked invalid
//!   (`invalid`), as the streamer's `"Valid":false` is.
//! - Published: `servo_jp` + `jaw/servo_jp`, `move_jp` + `jaw/move_jp`
//!   (`sensor_msgs/msg/JointState`) and `hold` (`std_msgs/msg/Empty`), for the commands
//!   that pass the same gate as the streamer's ([`CommandGate`]), and only while the
//!   arm's last `operating_state` was `ENABLED` (else counted `commands_not_enabled`),
//!   and only while no other publisher is on those topics: a second controller
//!   commanding the same arm (a teleoperation node, another recorder's replay) would
//!   interleave its setpoints with ours. Such publishers are looked up in DDS discovery
//!   four times a second (`command_rivals`, logged when it changes); while there is one,
//!   commands are withheld and counted (`commands_contested`).
//! - A publisher of another type on a subscribed topic never matches in DDS, so it would
//!   show only as silence; the same discovery check names it (`wrong_type`, logged with
//!   the topic and both types).
//! - `operating_state` is published by dvrk_ros2 only when it changes, latched; the
//!   driver keeps the last one and puts it in the state ring with each `measured_js`, as
//!   each streamer datagram carries the state.
//! - QoS: subscriptions best effort (they match dvrk_ros2's reliable publishers and any
//!   best-effort one), volatile, keep last, but `operating_state` reliable and transient
//!   local (the latched publisher's last sample reaches a daq started after it);
//!   publishers reliable (they match reliable and best-effort subscriptions), volatile.
//! - A period's topics arrive as one burst: the telemetry thread wakes on the first,
//!   reads them all `BURST` (0.5 ms) later, and reads only the topics that woke it
//!   (fewer wakes of this thread and of RustDDS's; the stamps are the reception's, so
//!   unmoved).
//!
//! RustDDS serialises into a fresh buffer per sample, so unlike the streamer transport
//! this path allocates per message; the cost is measured beside the streamer's in the
//! ROS 2 benchmark.

use super::dvrk::{
    inc, CommandGate, JointStateMsg, OperatingStateMsg, PsmCommands, PsmDecoder, PsmRings,
    PsmStats, Telemetry, Values,
};
use super::{nanos, DriverError};
use crate::ring::Producer;
use ros2_client::dds::rustdds::{mio1, RTPSEntity};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile,
};
use schemas::clock::{mono_now_ns, wall_now_ns};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::crtk_msgs::OperatingState as OperatingStateRos;
use schemas::msgs::geometry_msgs::PoseStamped;
use schemas::msgs::sensor_msgs::JointState;
use schemas::msgs::std_msgs::{Empty, Header};
use schemas::psm::{PSM_JAW, PSM_JOINT_NAMES};
use schemas::{Arm, CommandKind, CommandSample, OperatingState, PoseSample};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Configuration of one PSM over ROS 2.
#[derive(Clone, Debug)]
pub struct Ros2PsmConfig {
    pub arm: Arm,
    /// The arm's ROS namespace, without slashes: `PSM1` (dvrk_ros2's default).
    pub namespace: String,
    /// The DDS domain (`ROS_DOMAIN_ID`; 0 by default).
    pub domain_id: u16,
    /// `measured_js` rate, Hz: what a gap in the header stamps is counted against.
    pub rate_hz: f64,
    /// Silence after which a warning is logged.
    pub stale_after: Duration,
    /// `servo_jp`/`move_jp` older than this (runner stamp) are not sent.
    pub max_command_age: Option<Duration>,
    /// How often the command thread polls the command ring.
    pub command_poll: Duration,
    /// Width of each of the two buckets of the clock-offset minimum.
    pub offset_window: Duration,
}

impl Ros2PsmConfig {
    pub fn new(arm: Arm) -> Self {
        Ros2PsmConfig {
            arm,
            namespace: arm.name().to_owned(),
            domain_id: 0,
            rate_hz: 100.0,
            stale_after: Duration::from_millis(200),
            max_command_age: Some(Duration::from_millis(100)),
            command_poll: Duration::from_micros(500),
            offset_window: Duration::from_secs(10),
        }
    }

    /// `/PSM1` + `jaw/measured_js` → the ROS name.
    fn name(&self, topic: &str) -> Result<Name, String> {
        let (sub, base) = match topic.rsplit_once('/') {
            Some((sub, base)) => (format!("/{}/{sub}", self.namespace), base),
            None => (format!("/{}", self.namespace), topic),
        };
        Name::new(&sub, base).map_err(|e| format!("{sub}/{base}: not a ROS name ({e:?})"))
    }
}

/// The QoS of the subscriptions: best effort matches reliable and best-effort writers.
fn reader_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 32 })
}

/// The QoS of `operating_state`. dvrk_ros2 publishes it only when the state changes, from
/// a latched publisher (cisst-ros `AddPublisherFromEventWrite`: `latch = true`, queue 1;
/// latching is ROS 2's transient-local durability). So daq asks for the publisher's last
/// sample when they match: a volatile reader would never learn the state of an arm
/// enabled before daq started, and daq would never command it.
fn state_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(5)))
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

/// The QoS of the command publishers: reliable matches reliable and best-effort readers.
fn writer_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(5)))
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 8 })
}

struct Control {
    stop: AtomicBool,
    /// The arm's last operating state as an [`OperatingState`] code (0: none yet).
    state: AtomicU32,
    /// Publishers of other DDS participants on this arm's command topics, last counted.
    rivals: AtomicU32,
}

/// The topics daq publishes commands on; any other publisher on them is a rival.
const COMMAND_TOPICS: [&str; 5] = ["servo_jp", "jaw/servo_jp", "move_jp", "jaw/move_jp", "hold"];

/// How often discovery is asked for rival command publishers.
const RIVAL_CHECK: Duration = Duration::from_millis(250);

type Sub<M> = ros2_client::dds::Subscription<M>;
type Pub<M> = ros2_client::dds::Publisher<M>;

struct Subs {
    measured: Sub<JointState>,
    jaw_measured: Sub<JointState>,
    setpoint: Sub<JointState>,
    jaw_setpoint: Sub<JointState>,
    state: Sub<OperatingStateRos>,
    measured_cp: Sub<PoseStamped>,
}

struct Pubs {
    servo_jp: Pub<JointState>,
    jaw_servo_jp: Pub<JointState>,
    move_jp: Pub<JointState>,
    jaw_move_jp: Pub<JointState>,
    hold: Pub<Empty>,
}

/// A running PSM driver over ROS 2: a telemetry thread, and a command thread when a
/// command path was given. Dropping it stops and joins both.
pub struct Ros2PsmDriver {
    arm: Arm,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
    threads: Vec<JoinHandle<()>>,
}

impl Ros2PsmDriver {
    /// Joins the DDS domain, creates the topics and starts the threads. The dVRK need
    /// not be running yet: DDS discovery matches it when it appears.
    pub fn start(
        cfg: Ros2PsmConfig,
        rings: PsmRings,
        pose: Producer<PoseSample>,
        commands: Option<PsmCommands>,
    ) -> Result<Self, DriverError> {
        let device = format!(
            "dVRK {} over ROS 2 (/{}, domain {})",
            cfg.arm.name(),
            cfg.namespace,
            cfg.domain_id
        );
        let err = |msg: String| DriverError::Config {
            device: device.clone(),
            msg,
        };
        let ctx = Context::with_options(ContextOptions::new().domain_id(cfg.domain_id))
            .map_err(|e| err(format!("cannot join the DDS domain: {e:?}")))?;
        let node_name = format!(
            "forceact_daq_{}",
            cfg.namespace.to_lowercase().replace('/', "_")
        );
        let mut node = ctx
            .new_node(
                NodeName::new("/", &node_name).map_err(|e| err(format!("{e:?}")))?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(|e| err(format!("cannot create the ROS node: {e:?}")))?;
        let joint_state = || MessageTypeName::new("sensor_msgs", "JointState");
        let (rq, wq) = (reader_qos(), writer_qos());
        let mut sub_js = |topic: &str| -> Result<Sub<JointState>, DriverError> {
            let t = node
                .create_topic(&cfg.name(topic).map_err(err)?, joint_state(), &rq)
                .map_err(|e| err(format!("topic {topic}: {e:?}")))?;
            node.create_subscription(&t, None)
                .map_err(|e| err(format!("subscribing to {topic}: {e:?}")))
        };
        let measured = sub_js("measured_js")?;
        let jaw_measured = sub_js("jaw/measured_js")?;
        let setpoint = sub_js("setpoint_js")?;
        let jaw_setpoint = sub_js("jaw/setpoint_js")?;
        let state_topic = node
            .create_topic(
                &cfg.name("operating_state").map_err(err)?,
                MessageTypeName::new("crtk_msgs", "OperatingState"),
                &state_qos(),
            )
            .map_err(|e| err(format!("topic operating_state: {e:?}")))?;
        let state = node
            .create_subscription(&state_topic, None)
            .map_err(|e| err(format!("subscribing to operating_state: {e:?}")))?;
        let cp_topic = node
            .create_topic(
                &cfg.name("measured_cp").map_err(err)?,
                MessageTypeName::new("geometry_msgs", "PoseStamped"),
                &rq,
            )
            .map_err(|e| err(format!("topic measured_cp: {e:?}")))?;
        let measured_cp = node
            .create_subscription(&cp_topic, None)
            .map_err(|e| err(format!("subscribing to measured_cp: {e:?}")))?;
        let subs = Subs {
            measured,
            jaw_measured,
            setpoint,
            jaw_setpoint,
            state,
            measured_cp,
        };
        let pubs = match &commands {
            None => None,
            Some(_) => {
                let mut pub_js = |topic: &str| -> Result<Pub<JointState>, DriverError> {
                    let t = node
                        .create_topic(&cfg.name(topic).map_err(err)?, joint_state(), &wq)
                        .map_err(|e| err(format!("topic {topic}: {e:?}")))?;
                    node.create_publisher(&t, None)
                        .map_err(|e| err(format!("publishing {topic}: {e:?}")))
                };
                let servo_jp = pub_js("servo_jp")?;
                let jaw_servo_jp = pub_js("jaw/servo_jp")?;
                let move_jp = pub_js("move_jp")?;
                let jaw_move_jp = pub_js("jaw/move_jp")?;
                let hold_topic = node
                    .create_topic(
                        &cfg.name("hold").map_err(err)?,
                        MessageTypeName::new("std_msgs", "Empty"),
                        &wq,
                    )
                    .map_err(|e| err(format!("topic hold: {e:?}")))?;
                let hold = node
                    .create_publisher(&hold_topic, None)
                    .map_err(|e| err(format!("publishing hold: {e:?}")))?;
                Some(Pubs {
                    servo_jp,
                    jaw_servo_jp,
                    move_jp,
                    jaw_move_jp,
                    hold,
                })
            }
        };

        let stats = Arc::new(PsmStats::default());
        let control = Arc::new(Control {
            stop: AtomicBool::new(false),
            state: AtomicU32::new(0),
            rivals: AtomicU32::new(0),
        });
        let spawn_err = |source| DriverError::Spawn {
            device: device.clone(),
            source,
        };
        let mut threads = Vec::new();
        if let (Some(cmds), Some(pubs)) = (commands, pubs) {
            let (cfg, stats, control) = (cfg.clone(), stats.clone(), control.clone());
            threads.push(
                std::thread::Builder::new()
                    .name(format!("ros2-{}-cmd", cfg.arm.name().to_lowercase()))
                    .spawn(move || {
                        super::enter_driver_thread();
                        command_loop(cfg, pubs, cmds, stats, control)
                    })
                    .map_err(spawn_err)?,
            );
        }
        let th = {
            let (cfg, stats, ctl) = (cfg.clone(), stats.clone(), control.clone());
            std::thread::Builder::new()
                .name(format!("ros2-{}", cfg.arm.name().to_lowercase()))
                .spawn(move || {
                    super::enter_driver_thread();
                    // The node and the context live as long as the telemetry thread.
                    let _node = node;
                    telemetry_loop(cfg, &ctx, subs, rings, pose, stats, ctl)
                })
                .map_err(spawn_err)
        };
        match th {
            Ok(t) => threads.push(t),
            Err(e) => {
                control.stop.store(true, Ordering::Release);
                for t in threads.drain(..) {
                    let _ = t.join();
                }
                return Err(e);
            }
        }
        Ok(Ros2PsmDriver {
            arm: cfg.arm,
            stats,
            control,
            threads,
        })
    }

    pub fn stats(&self) -> &Arc<PsmStats> {
        &self.stats
    }

    pub fn is_running(&self) -> bool {
        !self.threads.is_empty() && self.threads.iter().all(|t| !t.is_finished())
    }

    /// Stops and joins the threads.
    pub fn stop(mut self) -> Result<super::dvrk::PsmStatsSnapshot, DriverError> {
        self.shutdown()?;
        Ok(self.stats.snapshot())
    }

    fn shutdown(&mut self) -> Result<(), DriverError> {
        self.control.stop.store(true, Ordering::Release);
        let mut panicked = false;
        for t in self.threads.drain(..) {
            panicked |= t.join().is_err();
        }
        if panicked {
            return Err(DriverError::Panicked {
                device: format!("dVRK {} over ROS 2", self.arm.name()),
            });
        }
        Ok(())
    }
}

impl Drop for Ros2PsmDriver {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// Seconds of a ROS time.
fn seconds(t: Time) -> f64 {
    t.sec as f64 + t.nanosec as f64 * 1e-9
}

/// A ROS array as the decoder's: empty is "not sent" (NaN), more than 8 is no shape.
fn values(v: &[f64]) -> Result<Option<Values>, ()> {
    if v.is_empty() {
        return Ok(None);
    }
    Values::from_slice(v).map(Some).map_err(drop)
}

/// A JointState as the decoder's message, if its names are those expected (dVRK 2.3's,
/// or 2.2's with the `outer_` prefix) or absent.
fn joint_msg<'a>(m: &JointState, names: &[&str]) -> Option<JointStateMsg<'a>> {
    let ours = m
        .name
        .iter()
        .map(|n| n.strip_prefix("outer_").unwrap_or(n))
        .eq(names.iter().copied());
    if !m.name.is_empty() && !ours {
        return None;
    }
    let timestamp = seconds(m.header.stamp);
    Some(JointStateMsg {
        name: None,
        position: values(&m.position).ok()?,
        velocity: values(&m.velocity).ok()?,
        effort: values(&m.effort).ok()?,
        timestamp,
        valid: timestamp > 0.0 && m.position.iter().all(|p| p.is_finite()),
    })
}

/// How long an arm sample waits for the jaw of its period.
const JAW_WAIT: Duration = Duration::from_millis(2);
/// Jaws kept to find an arm sample's own: more than a subscription's history (32), so
/// a jaw topic drained ahead of its arm topic (a starved thread wakes to full queues)
/// still has the jaw of every arm sample queued.
const JAWS_KEPT: usize = 64;

/// The recent jaws of one kind (measured or setpoint) with their arrival stamps, and an
/// arm sample waiting for its jaw: its arrival stamp and when this thread took it (the
/// wait runs from then: a sample can have waited in its queue longer than the wait).
/// Allocated once.
struct Jaws {
    recent: std::collections::VecDeque<(JointStateMsg<'static>, u64)>,
    held: Option<(JointState, u64, u64)>,
}

impl Jaws {
    fn new() -> Self {
        Jaws {
            recent: std::collections::VecDeque::with_capacity(JAWS_KEPT),
            held: None,
        }
    }

    fn add(&mut self, m: JointStateMsg<'static>, t: u64) {
        if self.recent.len() == JAWS_KEPT {
            self.recent.pop_front();
        }
        self.recent.push_back((m, t));
    }

    fn newest_stamp(&self) -> f64 {
        self.recent
            .back()
            .map_or(f64::NEG_INFINITY, |(m, _)| m.timestamp)
    }

    /// The jaw of stamp `t`, else the one nearest to it.
    fn for_stamp(&self, t: f64) -> Option<(JointStateMsg<'static>, u64)> {
        self.recent
            .iter()
            .rev()
            .min_by(|(a, _), (b, _)| (a.timestamp - t).abs().total_cmp(&(b.timestamp - t).abs()))
            .map(|(m, a)| (m.clone(), *a))
    }
}

/// The next sample of `sub` and its arrival stamp, while `pending` (its topic woke the
/// poll and is not yet drained). The queue found empty clears `pending`; a sample that
/// does not deserialise is counted and ends this round with `pending` kept, so the next
/// round (soon: see the poll's wait) reads on. Why the flag: each `take` is two or three
/// syscalls on RustDDS's notification socket, so reading only the topics that woke the
/// poll, instead of all six at each wake, is most of the thread's cost (measured).
fn take<M: serde::de::DeserializeOwned + 'static>(
    sub: &Sub<M>,
    pending: &mut bool,
    stats: &PsmStats,
) -> Option<(M, u64)> {
    if !*pending {
        return None;
    }
    match sub.take() {
        Ok(Some((m, info))) => {
            inc(&stats.datagrams, 1);
            Some((
                m,
                arrival_ns(info.received_timestamp().map(|t| t.to_nanos())),
            ))
        }
        Ok(None) => {
            *pending = false;
            None
        }
        Err(_) => {
            inc(&stats.malformed, 1);
            None
        }
    }
}

/// The longest a sample is believed to have waited in its queue; an older reception
/// stamp means the wall clock stepped since, and the take time stands instead.
const MAX_QUEUED: u64 = 2_000_000_000;

/// A sample's arrival stamp (`CLOCK_MONOTONIC` ns) from RustDDS's reception stamp (Unix
/// ns, taken by the participant's receive thread as the datagram is handled): the take
/// time less the time the sample waited. So the stamp is the arrival, however late the
/// telemetry thread reads the queue (it waits for a period's burst, below).
fn arrival_ns(received_unix_ns: Option<i64>) -> u64 {
    let (mono, wall) = (mono_now_ns(), wall_now_ns());
    let waited = received_unix_ns.map(|r| i128::from(wall) - i128::from(r));
    match waited {
        Some(w) if (0..=i128::from(MAX_QUEUED)).contains(&w) => mono.saturating_sub(w as u64),
        _ => mono,
    }
}

/// An `operating_state` as the decoder's message.
fn state_msg(m: &OperatingStateRos) -> OperatingStateMsg<'_> {
    OperatingStateMsg {
        state: &m.state,
        sub_state: None,
        is_homed: m.is_homed,
        is_busy: m.is_busy,
        timestamp: seconds(m.header.stamp),
        valid: true,
    }
}

/// A `measured_cp` as the pose ring's sample.
fn pose_sample(m: &PoseStamped, t_ns: u64) -> PoseSample {
    let (p, q) = (m.pose.position, m.pose.orientation);
    let position = [p.x, p.y, p.z];
    let orientation = [q.x, q.y, q.z, q.w];
    let finite = position.iter().chain(&orientation).all(|v| v.is_finite());
    PoseSample {
        t_mono_ns: t_ns,
        device_time_s: seconds(m.header.stamp),
        position,
        orientation,
        valid: finite as u32,
        _reserved: 0,
    }
}

/// The subscribed topics, one poll token each.
const TOPICS: usize = 6;

/// How long after a period's first sample the telemetry thread reads the queues: longer
/// than a burst of the arm's topics takes to arrive (about 0.1 ms on loopback), short
/// beside the 10 ms period. It delays the samples' reaching the rings, not their stamps.
const BURST: Duration = Duration::from_micros(500);

/// Marks the topics whose notification is among `events` as to be read.
fn mark_pending(events: &mio1::Events, pending: &mut [bool; TOPICS]) {
    for e in events.iter() {
        if let Some(p) = pending.get_mut(e.token().0) {
            *p = true;
        }
    }
}

fn telemetry_loop(
    cfg: Ros2PsmConfig,
    ctx: &Context,
    subs: Subs,
    mut rings: PsmRings,
    mut pose: Producer<PoseSample>,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
) {
    let mut dec = PsmDecoder::new(stats.clone(), cfg.offset_window).with_rate_hz(cfg.rate_hz);
    let mut subs = subs;
    let mut poll = match mio1::Poll::new() {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(arm = cfg.arm.name(), "ROS 2: cannot create the poller: {e}");
            return;
        }
    };
    let readable = mio1::Interest::READABLE;
    let reg = poll.registry();
    // The tokens index `pending` below.
    let registered = [
        reg.register(&mut subs.measured, mio1::Token(0), readable),
        reg.register(&mut subs.jaw_measured, mio1::Token(1), readable),
        reg.register(&mut subs.setpoint, mio1::Token(2), readable),
        reg.register(&mut subs.jaw_setpoint, mio1::Token(3), readable),
        reg.register(&mut subs.state, mio1::Token(4), readable),
        reg.register(&mut subs.measured_cp, mio1::Token(5), readable),
    ];
    if let Some(Err(e)) = registered.into_iter().find(|r| r.is_err()) {
        tracing::error!(
            arm = cfg.arm.name(),
            "ROS 2: cannot wait on the topics: {e}"
        );
        return;
    }
    let mut events = mio1::Events::with_capacity(16);
    let arm_names = &PSM_JOINT_NAMES[..PSM_JAW];
    let jaw_names = &PSM_JOINT_NAMES[PSM_JAW..];
    let stale_ns = nanos(cfg.stale_after);
    let mut next_report = mono_now_ns() + 1_000_000_000;
    let mut next_rival_check = 0u64;
    let discovery = Discovery::new(&cfg.namespace);
    let mut wrong_types_seen = 0usize;
    let mut silent_logged = false;
    // Per kind (measured, setpoint): the recent jaws, and an arm sample waiting for its.
    let mut jaws = [Jaws::new(), Jaws::new()];
    // Per poll token: the topic woke the poll and its queue is not known to be empty.
    // All set at first, so samples queued before the registration are read.
    let mut pending = [true; TOPICS];
    // The arm's last operating state (dvrk_ros2 publishes it on change only).
    let mut last_state: Option<OperatingStateRos> = None;
    let mut state_t = 0u64;
    while !control.stop.load(Ordering::Relaxed) {
        // While an arm sample waits for its jaw, or a queue is left unread, wake again soon.
        let wait = if jaws.iter().any(|j| j.held.is_some()) || pending.iter().any(|&p| p) {
            JAW_WAIT
        } else {
            Duration::from_millis(50)
        };
        if poll.poll(&mut events, Some(wait)).is_err() {
            inc(&stats.recv_errors, 1);
        }
        let woken = !events.is_empty();
        mark_pending(&events, &mut pending);
        // The arm publishes a period's topics as one burst: let the rest of it land
        // before reading, so the period costs two wakes instead of one per topic (in
        // this thread and in RustDDS's, which otherwise wakes it for every sample). The
        // stamps are the reception's (`arrival_ns`), so waiting moves none of them.
        if woken && !BURST.is_zero() {
            std::thread::sleep(BURST);
            if poll.poll(&mut events, Some(Duration::ZERO)).is_err() {
                inc(&stats.recv_errors, 1);
            }
            mark_pending(&events, &mut pending);
        }
        let [p_measured, p_jaw_measured, p_setpoint, p_jaw_setpoint, p_state, p_cp] = &mut pending;
        // The state is published only when it changes: it goes to the ring when it
        // arrives and again with each measured sample below (as the streamer's datagrams
        // carry it), so the ring is the same whichever transport fills it. Its stamps
        // never go back: a repeat is stamped no earlier than the state's own arrival
        // (it may have come after this period's joints). The command gate sees it at
        // once.
        while let Some((m, t)) = take(&subs.state, p_state, &stats) {
            let code = OperatingState::from_crtk(&m.state).map_or(0, |s| s as u32);
            control.state.store(code, Ordering::Release);
            state_t = state_t.max(t);
            dec.telemetry(
                Telemetry::OperatingState(state_msg(&m)),
                state_t,
                &mut rings,
            );
            last_state = Some(m);
        }
        // An arm sample joins the jaw of its own period (the same header stamp). Over
        // DDS the two topics need not arrive in the order they were sent, nor together:
        // the recent jaws are kept by stamp, an arm sample takes the one of its stamp,
        // and one whose jaw is not in yet waits for it up to JAW_WAIT (keeping its own
        // arrival stamp), then goes with the nearest jaw there is (counted
        // `jaw_mismatch` by the decoder).
        for (k, (jaw_sub, jaw_pending, arm_sub, arm_pending)) in [
            (
                &subs.jaw_measured,
                p_jaw_measured,
                &subs.measured,
                p_measured,
            ),
            (
                &subs.jaw_setpoint,
                p_jaw_setpoint,
                &subs.setpoint,
                p_setpoint,
            ),
        ]
        .into_iter()
        .enumerate()
        {
            let measured = k == 0;
            let j = &mut jaws[k];
            while let Some((m, t)) = take(jaw_sub, jaw_pending, &stats) {
                match joint_msg(&m, jaw_names) {
                    Some(msg) => j.add(msg, t),
                    None => inc(&stats.wrong_shape, 1),
                }
            }
            let mut push = |m: &JointState, t: u64, j: &Jaws, dec: &mut PsmDecoder| {
                let Some(arm) = joint_msg(m, arm_names) else {
                    return inc(&stats.wrong_shape, 1);
                };
                if let Some((jaw, jt)) = j.for_stamp(arm.timestamp) {
                    let jaw = if measured {
                        Telemetry::JawMeasuredJs(jaw)
                    } else {
                        Telemetry::JawSetpointJs(jaw)
                    };
                    dec.telemetry(jaw, jt, &mut rings);
                }
                let arm = if measured {
                    Telemetry::MeasuredJs(arm)
                } else {
                    Telemetry::SetpointJs(arm)
                };
                dec.telemetry(arm, t, &mut rings);
                if let (true, Some(m)) = (measured, &last_state) {
                    state_t = state_t.max(t);
                    dec.telemetry(Telemetry::OperatingState(state_msg(m)), state_t, &mut rings);
                }
            };
            let now = mono_now_ns();
            if let Some((m, t, since)) = j.held.take() {
                if j.newest_stamp() >= seconds(m.header.stamp)
                    || now.saturating_sub(since) >= nanos(JAW_WAIT)
                {
                    push(&m, t, j, &mut dec);
                } else {
                    j.held = Some((m, t, since));
                }
            }
            while let Some((m, t)) = take(arm_sub, arm_pending, &stats) {
                // A newer arm sample: the one waiting goes with the jaws there are.
                if let Some((h, ht, _)) = j.held.take() {
                    push(&h, ht, j, &mut dec);
                }
                if j.newest_stamp() >= seconds(m.header.stamp) {
                    push(&m, t, j, &mut dec);
                } else {
                    j.held = Some((m, t, now));
                }
            }
        }
        while let Some((m, t)) = take(&subs.measured_cp, p_cp, &stats) {
            let p = pose_sample(&m, t);
            if p.valid == 0 {
                inc(&stats.invalid, 1);
            }
            pose.push(&p);
        }
        let now = mono_now_ns();
        pose.beat(now);
        rings.measured.beat(now);
        rings.setpoint.beat(now);
        rings.state.beat(now);
        if now >= next_rival_check {
            next_rival_check = now + nanos(RIVAL_CHECK);
            check_discovery(
                ctx,
                &discovery,
                &cfg,
                &stats,
                &control,
                &mut wrong_types_seen,
            );
        }
        if now >= next_report {
            next_report = now + 1_000_000_000;
            let last = stats.last_arrival_ns.load(Ordering::Relaxed);
            if now.saturating_sub(last) > stale_ns {
                if !silent_logged {
                    silent_logged = true;
                    tracing::warn!(arm = cfg.arm.name(), namespace = %cfg.namespace,
                        domain = cfg.domain_id,
                        "dVRK over ROS 2: nothing on /{}/measured_js; is dvrk_ros2 running \
                         in this domain?", cfg.namespace);
                }
            } else {
                silent_logged = false;
            }
        }
    }
    tracing::info!(arm = cfg.arm.name(), stats = ?stats.snapshot(), "dVRK ROS 2 driver stopped");
}

/// The DDS names (ROS 2's `rt/` prefix) of the arm's topics, for the discovery check.
struct Discovery {
    /// Topics daq publishes commands on: any other publisher there is a rival.
    commands: Vec<String>,
    /// Topics daq subscribes, with the DDS type each must have.
    subscribed: Vec<(String, String)>,
}

impl Discovery {
    fn new(namespace: &str) -> Self {
        let dds = |t: &str| format!("rt/{namespace}/{t}");
        let js = MessageTypeName::new("sensor_msgs", "JointState").dds_msg_type();
        let subscribed = [
            ("measured_js", js.clone()),
            ("jaw/measured_js", js.clone()),
            ("setpoint_js", js.clone()),
            ("jaw/setpoint_js", js),
            (
                "operating_state",
                MessageTypeName::new("crtk_msgs", "OperatingState").dds_msg_type(),
            ),
            (
                "measured_cp",
                MessageTypeName::new("geometry_msgs", "PoseStamped").dds_msg_type(),
            ),
        ];
        Discovery {
            commands: COMMAND_TOPICS.iter().map(|t| dds(t)).collect(),
            subscribed: subscribed.into_iter().map(|(t, ty)| (dds(t), ty)).collect(),
        }
    }
}

/// What DDS discovery says of other participants' writers on the arm's topics:
/// publishers on its command topics (rivals: into `control.rivals` and the
/// `command_rivals` gauge, logged when they change) and publishers of another type on
/// a topic daq subscribes (which DDS never matches, so they would show only as silence:
/// the `wrong_type` gauge, logged by topic and type when their number rises). RustDDS's
/// list of discovered writers holds this participant's own too (measured: 5, ours), so
/// they are told apart by their GUID prefix, which is the participant's.
fn check_discovery(
    ctx: &Context,
    topics: &Discovery,
    cfg: &Ros2PsmConfig,
    stats: &PsmStats,
    control: &Control,
    wrong_types_seen: &mut usize,
) {
    let dp = ctx.domain_participant();
    let own = dp.guid().prefix;
    let writers = dp.discovered_writers();
    let others = || {
        writers
            .iter()
            .filter(|w| w.writer_proxy.remote_writer_guid.prefix != own)
    };
    let n = others()
        .filter(|w| {
            topics
                .commands
                .contains(&w.publication_topic_data.topic_name)
        })
        .count();
    let n = u32::try_from(n).unwrap_or(u32::MAX);
    let before = control.rivals.swap(n, Ordering::AcqRel);
    stats.command_rivals.store(u64::from(n), Ordering::Relaxed);
    if n > before {
        inc(&stats.command_rival_events, 1);
        tracing::error!(
            arm = cfg.arm.name(),
            publishers = n,
            "dVRK over ROS 2: another node publishes on /{}/servo_jp (or move_jp, hold); \
             daq withholds its commands while it does",
            cfg.namespace
        );
    } else if n < before && n == 0 {
        tracing::warn!(
            arm = cfg.arm.name(),
            "dVRK over ROS 2: no other publisher on /{}'s command topics any more",
            cfg.namespace
        );
    }
    let wrong: Vec<_> = others()
        .filter_map(|w| {
            let t = &w.publication_topic_data;
            topics
                .subscribed
                .iter()
                .find(|(name, ty)| *name == t.topic_name && *ty != t.type_name)
                .map(|(name, ty)| (name, ty, &t.type_name))
        })
        .collect();
    stats
        .wrong_type
        .store(wrong.len() as u64, Ordering::Relaxed);
    if wrong.len() > *wrong_types_seen {
        for (topic, want, got) in &wrong {
            tracing::error!(
                arm = cfg.arm.name(),
                "dVRK over ROS 2: {} is published as {got}, not {want}; DDS will not deliver \
                 it to daq",
                topic.trim_start_matches("rt")
            );
        }
    }
    *wrong_types_seen = wrong.len();
}

/// The ROS time now (the wall clock), for the commands' headers.
fn ros_now() -> Time {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    Time::from_ns(ns)
}

fn joint_command(names: &[&str], position: &[f64]) -> JointState {
    JointState {
        header: Header {
            stamp: ros_now(),
            frame_id: String::new(),
        },
        name: names.iter().map(|n| (*n).to_owned()).collect(),
        position: position.to_vec(),
        velocity: Vec::new(),
        effort: Vec::new(),
    }
}

fn command_loop(
    cfg: Ros2PsmConfig,
    pubs: Pubs,
    mut cmds: PsmCommands,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
) {
    let mut gate = CommandGate::new(cfg.arm, cfg.max_command_age);
    let arm_names = &PSM_JOINT_NAMES[..PSM_JAW];
    let jaw_names = &PSM_JOINT_NAMES[PSM_JAW..];
    while !control.stop.load(Ordering::Relaxed) {
        while let Some(r) = cmds.input.try_next() {
            let Some((c, kind)) = gate.admit(r, &stats) else {
                continue;
            };
            if control.state.load(Ordering::Acquire) != OperatingState::Enabled as u32 {
                inc(&stats.commands_not_enabled, 1);
                continue;
            }
            if control.rivals.load(Ordering::Acquire) > 0 {
                inc(&stats.commands_contested, 1);
                continue;
            }
            if !send(&pubs, &c, kind, arm_names, jaw_names) {
                inc(&stats.commands_rejected, 1);
                continue;
            }
            cmds.sent.push(&c);
            inc(&stats.commands_sent, 1);
        }
        cmds.sent.beat(mono_now_ns());
        std::thread::sleep(cfg.command_poll);
    }
}

/// Publishes one command; false when its position is not finite (nothing sent).
fn send(pubs: &Pubs, c: &CommandSample, kind: CommandKind, arm: &[&str], jaw: &[&str]) -> bool {
    let p = &c.position;
    let (joints, gripper) = match kind {
        CommandKind::Hold => {
            return pubs.hold.publish(Empty::default()).is_ok();
        }
        CommandKind::ServoJp => (&pubs.servo_jp, &pubs.jaw_servo_jp),
        CommandKind::MoveJp => (&pubs.move_jp, &pubs.jaw_move_jp),
    };
    if !p[..=PSM_JAW].iter().all(|x| x.is_finite()) {
        return false;
    }
    let a = joints.publish(joint_command(arm, &p[..PSM_JAW])).is_ok();
    let j = gripper
        .publish(joint_command(jaw, &p[PSM_JAW..=PSM_JAW]))
        .is_ok();
    a && j
}

#[cfg(test)]
mod tests {
    use super::*;

    fn js(names: &[&str], pos: &[f64], stamp_s: i32) -> JointState {
        JointState {
            header: Header {
                stamp: Time {
                    sec: stamp_s,
                    nanosec: 500_000_000,
                },
                frame_id: String::new(),
            },
            name: names.iter().map(|s| s.to_string()).collect(),
            position: pos.to_vec(),
            velocity: Vec::new(),
            effort: Vec::new(),
        }
    }

    #[test]
    fn a_joint_state_becomes_the_decoders_message_or_is_refused() {
        let arm = &PSM_JOINT_NAMES[..PSM_JAW];
        let m = joint_msg(&js(arm, &[0.1; 6], 12), arm).unwrap();
        assert_eq!(m.timestamp, 12.5);
        assert!(m.valid);
        assert_eq!(m.position.as_deref(), Some(&[0.1; 6][..]));
        assert_eq!(m.velocity, None, "an empty array is 'not sent'");
        // No names is accepted (the order is the convention), and dVRK 2.2's; other
        // names are not.
        assert!(joint_msg(&js(&[], &[0.1; 6], 1), arm).is_some());
        let old: Vec<String> = arm.iter().map(|n| format!("outer_{n}")).collect();
        let old: Vec<&str> = old.iter().map(String::as_str).collect();
        assert!(joint_msg(&js(&old, &[0.1; 6], 1), arm).is_some());
        assert!(joint_msg(&js(&["a", "b", "c", "d", "e", "f"], &[0.1; 6], 1), arm).is_none());
        // Too long for the decoder's arrays: refused, not truncated.
        assert!(joint_msg(&js(&[], &[0.0; 9], 1), arm).is_none());
        // A NaN or no stamp: pushed, marked invalid.
        assert!(!joint_msg(&js(arm, &[f64::NAN; 6], 1), arm).unwrap().valid);
        let mut z = js(arm, &[0.0; 6], 0);
        z.header.stamp = Time::default();
        assert!(!joint_msg(&z, arm).unwrap().valid, "no stamp");
    }

    #[test]
    fn topic_names_are_under_the_arms_namespace() {
        let c = Ros2PsmConfig::new(Arm::Psm2);
        let n = c.name("jaw/servo_jp").unwrap();
        assert_eq!(n.to_string(), "/PSM2/jaw/servo_jp");
        assert_eq!(
            c.name("measured_js").unwrap().to_string(),
            "/PSM2/measured_js"
        );
    }
}
