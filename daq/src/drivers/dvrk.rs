//! One dVRK PSM through sawSocketStreamer: UDP JSON telemetry in, commands out, through
//! ONE socket (`dvrk.md` §1.3: the streamer sends telemetry to whoever spoke last, so a
//! command from any other socket would steal the stream).
//!
//! - Telemetry (§1.4): one datagram per read command, `{"<name>":{...}}\n`. The driver
//!   reads `measured_js` + `jaw/measured_js` into a 7-joint [`JointSample`] (kind
//!   Measured), `setpoint_js` + `jaw/setpoint_js` likewise (kind Setpoint), and
//!   `operating_state` into an [`ArmStateSample`]. The streamer sends in alphabetical
//!   order, so the jaw of a period arrives before its arm: the arm message is joined
//!   with the latest jaw and pushed. A jaw whose `Timestamp` differs from the arm's is
//!   counted (`jaw_mismatch`). `valid` is 1 only when both said `"Valid":true`.
//!   Missing vectors (`null`) become NaN.
//! - The dVRK `Timestamp` (cisst relative seconds, §1.5) is kept as `device_time_s`;
//!   the offset onto `CLOCK_MONOTONIC` is estimated as the minimum of
//!   `arrival − device_time` over a sliding window (two buckets of `offset_window`) and
//!   published in [`PsmStats::clock_offset_ns`].
//! - JSON is parsed with serde_json from a borrowed `&str` into structs whose arrays are
//!   `heapless::Vec` and whose names are borrowed `&str`: no allocation for a valid
//!   datagram (tested with a counting allocator). The top-level key is matched by hand
//!   first, so unknown and garbage datagrams are rejected without allocating too; only
//!   a known key with a malformed payload makes serde_json build its error.
//! - Commands: a sibling thread owns a `try_clone` of the telemetry socket, polls the
//!   command ring, formats `servo_jp`/`jaw/servo_jp`, `move_jp`/`jaw/move_jp` or `hold`
//!   (§1.7) into a reused stack buffer and sends it to the streamer, then pushes the
//!   command unchanged into the "commands sent" ring.

use super::net::{bind_udp, is_timeout, PeerPin};
use super::{nanos, DriverError};
use crate::ring::{Producer, Reader};
use schemas::clock::mono_now_ns;
use schemas::{
    Arm, ArmStateSample, CommandKind, CommandSample, JointKind, JointSample, OperatingState,
    PSM_JOINTS,
};
use serde::Deserialize;
use std::net::{IpAddr, SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Joints in `measured_js` of a PSM with a tool engaged.
pub const ARM_JOINTS: usize = 6;
/// Largest telemetry datagram accepted (a PSM `measured_js` is ~400 bytes).
pub const MAX_DATAGRAM: usize = 4096;
/// Largest command datagram: the streamer reads into a 1024-byte buffer (§1.3).
pub const MAX_COMMAND: usize = 1000;

/// A JSON array of at most 8 numbers (`null` reads as `None`).
pub type Values = heapless::Vec<f64, 8>;

/// `prmStateJoint` (§1.4), borrowed from the datagram.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct JointStateMsg<'a> {
    #[serde(rename = "Name", borrow, default)]
    pub name: Option<heapless::Vec<&'a str, 8>>,
    #[serde(rename = "Position", default)]
    pub position: Option<Values>,
    #[serde(rename = "Velocity", default)]
    pub velocity: Option<Values>,
    #[serde(rename = "Effort", default)]
    pub effort: Option<Values>,
    #[serde(rename = "Timestamp")]
    pub timestamp: f64,
    #[serde(rename = "Valid")]
    pub valid: bool,
}

/// `prmOperatingState` (§1.4), borrowed from the datagram.
#[derive(Debug, Deserialize, PartialEq)]
pub struct OperatingStateMsg<'a> {
    #[serde(rename = "State", borrow)]
    pub state: &'a str,
    #[serde(rename = "SubState", borrow, default)]
    pub sub_state: Option<&'a str>,
    #[serde(rename = "IsHomed", default)]
    pub is_homed: bool,
    #[serde(rename = "IsBusy", default)]
    pub is_busy: bool,
    #[serde(rename = "Timestamp", default)]
    pub timestamp: f64,
    #[serde(rename = "Valid")]
    pub valid: bool,
}

/// One telemetry datagram, parsed.
#[derive(Debug, PartialEq)]
pub enum Telemetry<'a> {
    MeasuredJs(JointStateMsg<'a>),
    JawMeasuredJs(JointStateMsg<'a>),
    SetpointJs(JointStateMsg<'a>),
    JawSetpointJs(JointStateMsg<'a>),
    OperatingState(OperatingStateMsg<'a>),
}

/// Why a datagram was not used.
#[derive(Debug, PartialEq, Eq, Clone, Copy)]
pub enum ParseError {
    /// Not `{"<key>": ... }` text at all.
    NotAnObject,
    /// A well-formed envelope with a key this driver does not read.
    UnknownKey,
    /// A known key whose payload did not parse.
    BadPayload,
}

/// Splits `{"key":payload}` (surrounding whitespace and the trailing `\n` allowed)
/// into the key and the payload text, without allocating.
pub fn split_envelope(buf: &[u8]) -> Option<(&str, &str)> {
    let s = std::str::from_utf8(buf).ok()?.trim_ascii();
    let inner = s.strip_prefix('{')?.strip_suffix('}')?.trim_ascii();
    let rest = inner.strip_prefix('"')?;
    let end = rest.find('"')?;
    let key = &rest[..end];
    if key.contains('\\') {
        return None;
    }
    let payload = rest[end + 1..].trim_ascii_start().strip_prefix(':')?;
    Some((key, payload.trim_ascii()))
}

/// Parses one telemetry datagram.
pub fn parse_telemetry(buf: &[u8]) -> Result<Telemetry<'_>, ParseError> {
    let (key, payload) = split_envelope(buf).ok_or(ParseError::NotAnObject)?;
    let js = || serde_json::from_str::<JointStateMsg>(payload).map_err(|_| ParseError::BadPayload);
    Ok(match key {
        "measured_js" => Telemetry::MeasuredJs(js()?),
        "jaw/measured_js" => Telemetry::JawMeasuredJs(js()?),
        "setpoint_js" => Telemetry::SetpointJs(js()?),
        "jaw/setpoint_js" => Telemetry::JawSetpointJs(js()?),
        "operating_state" => Telemetry::OperatingState(
            serde_json::from_str(payload).map_err(|_| ParseError::BadPayload)?,
        ),
        _ => return Err(ParseError::UnknownKey),
    })
}

/// Configuration of one PSM.
#[derive(Clone, Debug)]
pub struct PsmConfig {
    pub arm: Arm,
    /// Local address to bind: the streamer file's `"ip"`/`"port"` (48051 for PSM1).
    pub local: SocketAddr,
    /// The dVRK host: telemetry from any other IP is dropped; commands go there.
    pub streamer_ip: IpAddr,
    /// The streamer's source port if known. The real streamer never binds, so it is
    /// normally learned from the telemetry (`None`); when set, only that port is
    /// accepted and commands can leave before the first telemetry arrives.
    pub streamer_port: Option<u16>,
    /// Requested `SO_RCVBUF`.
    pub recv_buffer_bytes: usize,
    /// How often the command thread polls the command ring.
    pub command_poll: Duration,
    /// `servo_jp`/`move_jp` older than this (runner stamp) are not sent (`hold` always
    /// is); `None` sends everything.
    pub max_command_age: Option<Duration>,
    /// Width of each of the two buckets of the clock-offset minimum.
    pub offset_window: Duration,
    /// Telemetry silence after which a warning is logged.
    pub stale_after: Duration,
    /// The streamer's `measured_js` rate (the rig file's `rate_hz`): its period is what
    /// a gap in the device `Timestamp` is measured in.
    pub rate_hz: f64,
}

impl PsmConfig {
    /// Defaults for `arm` bound at `local`, streamer on `streamer_ip`.
    pub fn new(arm: Arm, local: SocketAddr, streamer_ip: IpAddr) -> Self {
        PsmConfig {
            arm,
            local,
            streamer_ip,
            streamer_port: None,
            recv_buffer_bytes: 1 << 20,
            command_poll: Duration::from_micros(500),
            max_command_age: Some(Duration::from_millis(100)),
            offset_window: Duration::from_secs(10),
            stale_after: Duration::from_millis(200),
            rate_hz: 100.0,
        }
    }
}

/// Counters of one arm, readable from any thread.
#[derive(Debug, Default)]
pub struct PsmStats {
    /// Datagrams from the streamer.
    pub datagrams: AtomicU64,
    pub measured: AtomicU64,
    pub setpoint: AtomicU64,
    pub states: AtomicU64,
    /// Pushed samples whose `Valid` (arm or jaw) was false.
    pub invalid: AtomicU64,
    /// Arm messages pushed while no jaw message had arrived yet (jaw = NaN, invalid).
    pub jaw_missing: AtomicU64,
    /// Arm messages whose jaw had another `Timestamp`.
    pub jaw_mismatch: AtomicU64,
    /// Complete arm messages with the `Timestamp` of the last one pushed: the same
    /// measurement again (a duplicated datagram), counted and not pushed.
    pub stale: AtomicU64,
    /// `measured_js` samples the streamer sent that never arrived, from its `Timestamp`
    /// (see [`LossCounter`]), as the F/T driver counts RDT sequence gaps.
    pub lost: AtomicU64,
    /// Datagrams that were not a JSON envelope, or a known key with a bad payload.
    pub malformed: AtomicU64,
    /// Joint vectors of the wrong length (e.g. 7 PID joints with no tool).
    pub wrong_shape: AtomicU64,
    /// Well-formed datagrams with a key this driver does not read.
    pub unknown: AtomicU64,
    /// Datagrams from another address than the streamer (dropped).
    pub foreign: AtomicU64,
    /// `{}` sent to win the telemetry back after a silence (the streamer sends to
    /// whoever spoke last, so one stray datagram to it diverts the stream).
    pub reclaims: AtomicU64,
    pub recv_errors: AtomicU64,
    /// Estimated `t_mono_ns − device_time_ns` (minimum over the window).
    pub clock_offset_ns: AtomicI64,
    /// Port telemetry comes from (0 until the first datagram).
    pub streamer_port: AtomicU32,
    pub last_arrival_ns: AtomicU64,
    /// Commands read from the command ring (any arm).
    pub commands_read: AtomicU64,
    /// Commands sent to the streamer (and pushed into the sent ring).
    pub commands_sent: AtomicU64,
    /// Commands for the other arm (ignored).
    pub commands_other_arm: AtomicU64,
    /// Commands with an unknown kind, unknown arm or a non-finite position (not sent).
    pub commands_rejected: AtomicU64,
    /// `servo_jp` / `move_jp` older than `max_command_age` (not sent).
    pub commands_stale: AtomicU64,
    /// Commands the ring overwrote before this driver read them.
    pub commands_lost: AtomicU64,
    /// Gaps in the runner's `seq`.
    pub command_seq_gaps: AtomicU64,
    /// Commands dropped because no streamer port was known yet (ROS 2: no dVRK
    /// subscribed to the command topic yet).
    pub commands_no_peer: AtomicU64,
    /// Commands not sent because the arm's last operating state was not ENABLED (or
    /// none had arrived): ROS 2 transport.
    pub commands_not_enabled: AtomicU64,
    /// Commands not sent because another node published on the arm's command topics
    /// (ROS 2 transport).
    pub commands_contested: AtomicU64,
    /// Publishers of other nodes on the arm's command topics, last counted (a gauge).
    pub command_rivals: AtomicU64,
    /// Times that count rose: a rival publisher appeared.
    pub command_rival_events: AtomicU64,
    /// Publishers of another type on a topic this driver subscribes, last counted (a
    /// gauge; ROS 2 transport: DDS never delivers them).
    pub wrong_type: AtomicU64,
    pub send_errors: AtomicU64,
}

/// A copy of [`PsmStats`].
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PsmStatsSnapshot {
    pub datagrams: u64,
    pub measured: u64,
    pub setpoint: u64,
    pub states: u64,
    pub invalid: u64,
    pub jaw_missing: u64,
    pub jaw_mismatch: u64,
    pub stale: u64,
    pub lost: u64,
    pub malformed: u64,
    pub wrong_shape: u64,
    pub unknown: u64,
    pub foreign: u64,
    pub reclaims: u64,
    pub recv_errors: u64,
    pub clock_offset_ns: i64,
    pub streamer_port: u32,
    pub last_arrival_ns: u64,
    pub commands_read: u64,
    pub commands_sent: u64,
    pub commands_other_arm: u64,
    pub commands_rejected: u64,
    pub commands_stale: u64,
    pub commands_lost: u64,
    pub command_seq_gaps: u64,
    pub commands_no_peer: u64,
    pub commands_not_enabled: u64,
    pub commands_contested: u64,
    pub command_rivals: u64,
    pub command_rival_events: u64,
    pub wrong_type: u64,
    pub send_errors: u64,
}

impl PsmStats {
    pub fn snapshot(&self) -> PsmStatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        PsmStatsSnapshot {
            datagrams: g(&self.datagrams),
            measured: g(&self.measured),
            setpoint: g(&self.setpoint),
            states: g(&self.states),
            invalid: g(&self.invalid),
            jaw_missing: g(&self.jaw_missing),
            jaw_mismatch: g(&self.jaw_mismatch),
            stale: g(&self.stale),
            lost: g(&self.lost),
            malformed: g(&self.malformed),
            wrong_shape: g(&self.wrong_shape),
            unknown: g(&self.unknown),
            foreign: g(&self.foreign),
            reclaims: g(&self.reclaims),
            recv_errors: g(&self.recv_errors),
            clock_offset_ns: self.clock_offset_ns.load(Ordering::Relaxed),
            streamer_port: self.streamer_port.load(Ordering::Relaxed),
            last_arrival_ns: g(&self.last_arrival_ns),
            commands_read: g(&self.commands_read),
            commands_sent: g(&self.commands_sent),
            commands_other_arm: g(&self.commands_other_arm),
            commands_rejected: g(&self.commands_rejected),
            commands_stale: g(&self.commands_stale),
            commands_lost: g(&self.commands_lost),
            command_seq_gaps: g(&self.command_seq_gaps),
            commands_no_peer: g(&self.commands_no_peer),
            commands_not_enabled: g(&self.commands_not_enabled),
            commands_contested: g(&self.commands_contested),
            command_rivals: g(&self.command_rivals),
            command_rival_events: g(&self.command_rival_events),
            wrong_type: g(&self.wrong_type),
            send_errors: g(&self.send_errors),
        }
    }

    /// A device `Timestamp` (s) mapped onto `CLOCK_MONOTONIC` ns with the current
    /// offset estimate; `None` before the first valid arm message.
    pub fn device_to_mono_ns(&self, device_time_s: f64) -> Option<u64> {
        let off = self.clock_offset_ns.load(Ordering::Relaxed);
        if off == i64::MIN || !device_time_s.is_finite() {
            return None;
        }
        Some(((device_time_s * 1e9) as i64).saturating_add(off).max(0) as u64)
    }
}

#[inline]
pub(crate) fn inc(a: &AtomicU64, n: u64) {
    a.fetch_add(n, Ordering::Relaxed);
}

/// The rings one PSM driver fills.
pub struct PsmRings {
    /// `measured_js` + `jaw/measured_js`.
    pub measured: Producer<JointSample>,
    /// `setpoint_js` + `jaw/setpoint_js`.
    pub setpoint: Producer<JointSample>,
    /// `operating_state`.
    pub state: Producer<ArmStateSample>,
}

/// The command path: what the runner asks for, and the record of what was sent.
pub struct PsmCommands {
    /// The runner's command ring (may carry both arms; others are skipped).
    pub input: Reader<CommandSample>,
    /// Every command forwarded to the streamer, unchanged.
    pub sent: Producer<CommandSample>,
}

#[derive(Clone, Copy, Default)]
struct Jaw {
    present: bool,
    position: f64,
    velocity: f64,
    effort: f64,
    timestamp: f64,
    valid: bool,
}

/// Sliding-window minimum of `arrival − device_time` in two buckets.
#[derive(Clone, Copy, Debug)]
pub struct OffsetEstimator {
    window_ns: u64,
    bucket_start: u64,
    cur: i64,
    prev: i64,
}

impl OffsetEstimator {
    pub fn new(window: Duration) -> Self {
        OffsetEstimator {
            window_ns: nanos(window).max(1),
            bucket_start: 0,
            cur: i64::MAX,
            prev: i64::MAX,
        }
    }

    /// Adds one observation; returns the estimate.
    #[inline]
    pub fn observe(&mut self, arrival_ns: u64, device_time_s: f64) -> i64 {
        if arrival_ns.saturating_sub(self.bucket_start) >= self.window_ns {
            self.prev = self.cur;
            self.cur = i64::MAX;
            self.bucket_start = arrival_ns;
        }
        let d = arrival_ns as i64 - (device_time_s * 1e9) as i64;
        self.cur = self.cur.min(d);
        self.cur.min(self.prev)
    }
}

/// Turns telemetry datagrams into ring samples: the part of the driver between `recv`
/// and `push`, public so it can be tested without a socket.
pub struct PsmDecoder {
    jaw_measured: Jaw,
    jaw_setpoint: Jaw,
    last_measured_ts: f64,
    loss: LossCounter,
    offset: OffsetEstimator,
    stats: Arc<PsmStats>,
}

/// Longest `Timestamp` gap counted as loss, s: beyond it the device clock jumped (a
/// restarted dVRK) rather than samples going missing.
const MAX_LOSS_GAP_S: f64 = 10.0;

/// Samples missing from a stream with a nominal period, from its device timestamps.
/// Each timestamp is put in the slot of the period grid nearest to it (the grid follows
/// the device's clock, so a rate a little off nominal does not drift into loss); the
/// slots skipped are lost. A sample late by more than half a period claims the next
/// slot and looks like a gap, but then the following sample lands in the same slot:
/// the skipped slots are committed only once the next sample confirms them.
#[derive(Clone, Copy, Debug)]
pub struct LossCounter {
    period_s: f64,
    /// The grid time of the last slot filled; NaN before the first sample.
    slot_s: f64,
    /// Slots skipped before the last sample, not yet confirmed.
    pending: u64,
}

impl LossCounter {
    pub fn new(rate_hz: f64) -> Self {
        LossCounter {
            period_s: if rate_hz.is_finite() && rate_hz > 0.0 {
                1.0 / rate_hz
            } else {
                0.01
            },
            slot_s: f64::NAN,
            pending: 0,
        }
    }

    /// The next sample's device time; returns samples now known to be lost.
    pub fn observe(&mut self, t_s: f64) -> u64 {
        let p = self.period_s;
        let ahead = t_s - self.slot_s;
        // First sample, a restart, or a clock jump: the grid starts again here.
        if !ahead.is_finite() || ahead > MAX_LOSS_GAP_S || ahead < -p {
            self.slot_s = t_s;
            self.pending = 0;
            return 0;
        }
        let k = (ahead / p).round();
        let mut lost = 0;
        if k <= 0.0 {
            // The slot already taken: the previous sample was late, one "gap" less.
            self.pending = self.pending.saturating_sub(1);
        } else {
            lost = self.pending;
            self.pending = k as u64 - 1;
            self.slot_s += k * p;
        }
        // Follow the device clock slowly (its rate is not exactly nominal).
        self.slot_s += 0.05 * (t_s - self.slot_s);
        lost
    }
}

fn fill(dst: &mut [f64; PSM_JOINTS], src: &Option<Values>, n: usize) -> bool {
    match src {
        None => {
            dst[..n].fill(f64::NAN);
            true
        }
        Some(v) if v.len() == n => {
            dst[..n].copy_from_slice(v);
            true
        }
        Some(_) => false,
    }
}

fn one(src: &Option<Values>) -> Option<f64> {
    match src {
        None => Some(f64::NAN),
        Some(v) if v.len() == 1 => Some(v[0]),
        Some(_) => None,
    }
}

impl PsmDecoder {
    pub fn new(stats: Arc<PsmStats>, offset_window: Duration) -> Self {
        stats.clock_offset_ns.store(i64::MIN, Ordering::Relaxed);
        PsmDecoder {
            jaw_measured: Jaw::default(),
            jaw_setpoint: Jaw::default(),
            last_measured_ts: f64::NAN,
            loss: LossCounter::new(100.0),
            offset: OffsetEstimator::new(offset_window),
            stats,
        }
    }

    /// Loss is counted against this `measured_js` rate (100 Hz unless told).
    pub fn with_rate_hz(mut self, hz: f64) -> Self {
        self.loss = LossCounter::new(hz);
        self
    }

    /// Handles one datagram from the streamer that arrived at `t_ns`. Never panics,
    /// and does not allocate for any datagram except a known key with a bad payload.
    pub fn datagram(&mut self, buf: &[u8], t_ns: u64, rings: &mut PsmRings) {
        let s = &*self.stats;
        inc(&s.datagrams, 1);
        let msg = match parse_telemetry(buf) {
            Ok(m) => m,
            Err(ParseError::UnknownKey) => return inc(&s.unknown, 1),
            Err(_) => return inc(&s.malformed, 1),
        };
        self.telemetry(msg, t_ns, rings);
    }

    /// Handles one parsed telemetry message that arrived at `t_ns`, from either
    /// transport (a streamer datagram, or a ROS 2 topic sample).
    pub fn telemetry(&mut self, msg: Telemetry, t_ns: u64, rings: &mut PsmRings) {
        let s = &*self.stats;
        s.last_arrival_ns.store(t_ns, Ordering::Relaxed);
        match msg {
            Telemetry::JawMeasuredJs(m) => self.jaw(m, true),
            Telemetry::JawSetpointJs(m) => self.jaw(m, false),
            Telemetry::MeasuredJs(m) => {
                if let Some(j) = self.arm(&m, t_ns, JointKind::Measured) {
                    // A duplicate would be stored as an extra sample (the ring and the
                    // recording would run 8.7 % fast under duplication): dropped.
                    if j.valid == 1 && m.timestamp == self.last_measured_ts {
                        return inc(&s.stale, 1);
                    }
                    if j.valid == 1 {
                        let lost = self.loss.observe(m.timestamp);
                        if lost > 0 {
                            inc(&s.lost, lost);
                        }
                        self.last_measured_ts = m.timestamp;
                    }
                    if m.valid && m.timestamp > 0.0 {
                        let off = self.offset.observe(t_ns, m.timestamp);
                        s.clock_offset_ns.store(off, Ordering::Relaxed);
                    }
                    rings.measured.push(&j);
                    inc(&s.measured, 1);
                }
            }
            Telemetry::SetpointJs(m) => {
                if let Some(j) = self.arm(&m, t_ns, JointKind::Setpoint) {
                    rings.setpoint.push(&j);
                    inc(&s.setpoint, 1);
                }
            }
            Telemetry::OperatingState(m) => {
                let a = ArmStateSample {
                    t_mono_ns: t_ns,
                    state: OperatingState::from_crtk(m.state).map_or(0, |x| x as u32),
                    is_homed: m.is_homed as u32,
                    is_busy: m.is_busy as u32,
                    valid: m.valid as u32,
                };
                rings.state.push(&a);
                inc(&s.states, 1);
                if !m.valid {
                    inc(&s.invalid, 1);
                }
            }
        }
    }

    fn jaw(&mut self, m: JointStateMsg, measured: bool) {
        let (Some(p), Some(v), Some(e)) = (one(&m.position), one(&m.velocity), one(&m.effort))
        else {
            return inc(&self.stats.wrong_shape, 1);
        };
        if m.position.is_none() {
            return inc(&self.stats.wrong_shape, 1);
        }
        let j = Jaw {
            present: true,
            position: p,
            velocity: v,
            effort: e,
            timestamp: m.timestamp,
            valid: m.valid,
        };
        if measured {
            self.jaw_measured = j;
        } else {
            self.jaw_setpoint = j;
        }
    }

    fn arm(&self, m: &JointStateMsg, t_ns: u64, kind: JointKind) -> Option<JointSample> {
        let s = &*self.stats;
        let mut j = JointSample {
            t_mono_ns: t_ns,
            device_time_s: m.timestamp,
            kind: kind as u32,
            ..JointSample::default()
        };
        if m.position.is_none()
            || !fill(&mut j.position, &m.position, ARM_JOINTS)
            || !fill(&mut j.velocity, &m.velocity, ARM_JOINTS)
            || !fill(&mut j.effort, &m.effort, ARM_JOINTS)
        {
            inc(&s.wrong_shape, 1);
            return None;
        }
        let jaw = match kind {
            JointKind::Measured => self.jaw_measured,
            JointKind::Setpoint => self.jaw_setpoint,
        };
        let jaw_ok = if jaw.present {
            if jaw.timestamp != m.timestamp {
                inc(&s.jaw_mismatch, 1);
            }
            j.position[6] = jaw.position;
            j.velocity[6] = jaw.velocity;
            j.effort[6] = jaw.effort;
            jaw.valid
        } else {
            inc(&s.jaw_missing, 1);
            j.position[6] = f64::NAN;
            j.velocity[6] = f64::NAN;
            j.effort[6] = f64::NAN;
            false
        };
        j.valid = (m.valid && jaw_ok) as u32;
        if j.valid == 0 {
            inc(&s.invalid, 1);
        }
        Some(j)
    }
}

/// A `fmt::Write` into a fixed byte buffer (formatting numbers never allocates).
struct BufWriter<'a> {
    buf: &'a mut [u8],
    len: usize,
}

impl std::fmt::Write for BufWriter<'_> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        let end = self.len + s.len();
        if end > self.buf.len() {
            return Err(std::fmt::Error);
        }
        self.buf[self.len..end].copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

/// Formats a command as the streamer expects it (§1.7) into `buf`; returns its length,
/// or `None` if the command has an unknown kind, a non-finite goal, or does not fit.
/// `servo_jp` and `move_jp` carry the jaw in the same datagram
/// (`{"jaw/servo_jp":{"Goal":[j]},"servo_jp":{"Goal":[6]}}`), so arm and jaw goals
/// are dispatched in the same streamer period.
pub fn format_command(c: &CommandSample, buf: &mut [u8]) -> Option<usize> {
    use std::fmt::Write;
    let kind = c.kind()?;
    let name = match kind {
        CommandKind::Hold => {
            let b = br#"{"hold":""}"#;
            buf.get_mut(..b.len())?.copy_from_slice(b);
            return Some(b.len());
        }
        CommandKind::ServoJp => "servo_jp",
        CommandKind::MoveJp => "move_jp",
    };
    if !c.position.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mut w = BufWriter { buf, len: 0 };
    let p = &c.position;
    // `{:?}` of a finite f64 is its shortest round-trip form ("0.1", "1e-7"): valid JSON.
    write!(
        w,
        r#"{{"jaw/{name}":{{"Goal":[{:?}]}},"{name}":{{"Goal":[{:?},{:?},{:?},{:?},{:?},{:?}]}}}}"#,
        p[6], p[0], p[1], p[2], p[3], p[4], p[5]
    )
    .ok()?;
    Some(w.len)
}

struct Control {
    stop: AtomicBool,
}

/// A running PSM driver: a telemetry thread, and a command thread when a command path
/// was given. Dropping it stops and joins both.
pub struct PsmDriver {
    arm: Arm,
    local: SocketAddr,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
    threads: Vec<JoinHandle<()>>,
}

impl PsmDriver {
    /// Binds `cfg.local` and starts the threads. Telemetry need not be flowing yet.
    pub fn start(
        cfg: PsmConfig,
        rings: PsmRings,
        commands: Option<PsmCommands>,
    ) -> Result<Self, DriverError> {
        let device = format!("dVRK {} at {}", cfg.arm.name(), cfg.local);
        let sock = bind_udp(
            &device,
            cfg.local,
            Duration::from_millis(50),
            cfg.recv_buffer_bytes,
        )?;
        let local = sock.local_addr().map_err(|source| DriverError::Socket {
            device: device.clone(),
            what: "local address",
            source,
        })?;
        let stats = Arc::new(PsmStats::default());
        if let Some(p) = cfg.streamer_port {
            stats.streamer_port.store(p as u32, Ordering::Relaxed);
        }
        let control = Arc::new(Control {
            stop: AtomicBool::new(false),
        });
        let spawn_err = |source| DriverError::Spawn {
            device: device.clone(),
            source,
        };
        let mut threads = Vec::new();
        if let Some(cmds) = commands {
            let tx = sock.try_clone().map_err(|source| DriverError::Socket {
                device: device.clone(),
                what: "try_clone",
                source,
            })?;
            let (cfg, stats, control) = (cfg.clone(), stats.clone(), control.clone());
            threads.push(
                std::thread::Builder::new()
                    .name(format!("dvrk-{}-cmd", cfg.arm.name().to_lowercase()))
                    .spawn(move || {
                        super::enter_driver_thread();
                        command_loop(cfg, tx, cmds, stats, control)
                    })
                    .map_err(spawn_err)?,
            );
        }
        {
            let (cfg, stats, ctl) = (cfg.clone(), stats.clone(), control.clone());
            let th = std::thread::Builder::new()
                .name(format!("dvrk-{}", cfg.arm.name().to_lowercase()))
                .spawn(move || {
                    super::enter_driver_thread();
                    telemetry_loop(cfg, sock, rings, stats, ctl)
                })
                .map_err(spawn_err);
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
        }
        Ok(PsmDriver {
            arm: cfg.arm,
            local,
            stats,
            control,
            threads,
        })
    }

    pub fn stats(&self) -> &Arc<PsmStats> {
        &self.stats
    }

    /// The bound address (the port the streamer file must name).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    pub fn is_running(&self) -> bool {
        !self.threads.is_empty() && self.threads.iter().all(|t| !t.is_finished())
    }

    /// Stops and joins the threads.
    pub fn stop(mut self) -> Result<PsmStatsSnapshot, DriverError> {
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
                device: format!("dVRK {} at {}", self.arm.name(), self.local),
            });
        }
        Ok(())
    }
}

impl Drop for PsmDriver {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

fn telemetry_loop(
    cfg: PsmConfig,
    sock: UdpSocket,
    mut rings: PsmRings,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
) {
    let mut dec = PsmDecoder::new(stats.clone(), cfg.offset_window).with_rate_hz(cfg.rate_hz);
    let mut buf = [0u8; MAX_DATAGRAM];
    let mut next_report = mono_now_ns() + 1_000_000_000;
    let mut reported = stats.snapshot();
    let mut silent_logged = false;
    // The streamer's port is pinned at its first datagram; another port of its IP is
    // taken only after `stale_after` of silence (the dVRK restarted), so a local
    // process cannot feed telemetry or draw the commands to itself.
    let stale_ns = nanos(cfg.stale_after);
    let mut pin = PeerPin::new(cfg.streamer_ip, cfg.streamer_port, cfg.stale_after);
    let mut last_reclaim = 0u64;
    // Doubles after each unanswered `{}` (a streamer that is gone is not hammered), back
    // to the silence time once telemetry returns.
    let mut reclaim_every = stale_ns;
    let max_reclaim_every = stale_ns.max(5_000_000_000);
    let mut repins = 0;
    while !control.stop.load(Ordering::Relaxed) {
        let now = match sock.recv_from(&mut buf) {
            Ok((n, from)) => {
                let t = mono_now_ns();
                if pin.accept(from, t) {
                    stats
                        .streamer_port
                        .store(from.port() as u32, Ordering::Relaxed);
                    dec.datagram(&buf[..n], t, &mut rings);
                } else {
                    inc(&stats.foreign, 1);
                }
                t
            }
            Err(e) => {
                if !is_timeout(&e) {
                    inc(&stats.recv_errors, 1);
                }
                mono_now_ns()
            }
        };
        rings.measured.beat(now);
        rings.setpoint.beat(now);
        rings.state.beat(now);
        // A streamer heard before and silent now may be sending to whoever wrote to it
        // last (§1.3): `{}` (no command in it) makes this socket its destination again.
        if let Some(peer) = pin.peer().filter(|_| pin.last_ns() > 0) {
            if now.saturating_sub(pin.last_ns()) <= stale_ns {
                reclaim_every = stale_ns;
            } else if now.saturating_sub(last_reclaim) > reclaim_every {
                if last_reclaim > pin.last_ns() {
                    // The previous `{}` went unanswered.
                    reclaim_every = (reclaim_every * 2).min(max_reclaim_every);
                }
                last_reclaim = now;
                if sock.send_to(b"{}", peer).is_ok() {
                    inc(&stats.reclaims, 1);
                }
            }
        }
        if now >= next_report {
            next_report = now + 1_000_000_000;
            if pin.repins() > repins {
                repins = pin.repins();
                tracing::warn!(arm = cfg.arm.name(), from = ?pin.peer(),
                    "dVRK: the streamer's port was silent; now receiving from this one");
            }
            let s = stats.snapshot();
            report(&cfg, &reported, &s, now, &mut silent_logged);
            reported = s;
        }
    }
    tracing::info!(arm = cfg.arm.name(), stats = ?stats.snapshot(), "dVRK driver stopped");
}

fn report(
    cfg: &PsmConfig,
    a: &PsmStatsSnapshot,
    b: &PsmStatsSnapshot,
    now: u64,
    silent_logged: &mut bool,
) {
    let arm = cfg.arm.name();
    let silent = now.saturating_sub(b.last_arrival_ns);
    if silent > nanos(cfg.stale_after) {
        if !*silent_logged {
            *silent_logged = true;
            tracing::warn!(arm, local = %cfg.local, streamer = %cfg.streamer_ip,
                "dVRK: no telemetry; check that sawSocketStreamer sends to this address and port");
        }
    } else {
        *silent_logged = false;
    }
    let bad = |x: u64, y: u64| y > x;
    if bad(a.malformed, b.malformed)
        || bad(a.unknown, b.unknown)
        || bad(a.foreign, b.foreign)
        || bad(a.wrong_shape, b.wrong_shape)
    {
        tracing::warn!(
            arm,
            malformed = b.malformed - a.malformed,
            unknown = b.unknown - a.unknown,
            foreign = b.foreign - a.foreign,
            wrong_shape = b.wrong_shape - a.wrong_shape,
            "dVRK: datagrams dropped in the last second"
        );
    }
    if bad(a.commands_rejected, b.commands_rejected)
        || bad(a.commands_stale, b.commands_stale)
        || bad(a.commands_no_peer, b.commands_no_peer)
        || bad(a.send_errors, b.send_errors)
    {
        tracing::warn!(
            arm,
            rejected = b.commands_rejected - a.commands_rejected,
            stale = b.commands_stale - a.commands_stale,
            no_peer = b.commands_no_peer - a.commands_no_peer,
            send_errors = b.send_errors - a.send_errors,
            "dVRK: commands not sent in the last second"
        );
    }
}

/// The checks every command read from the runner's ring passes before it is sent to
/// the arm, whatever the transport: counted sequence gaps, this arm's only, a known
/// kind, not stale.
pub(crate) struct CommandGate {
    arm: Arm,
    max_age_ns: Option<u64>,
    last_seq: Option<u64>,
}

impl CommandGate {
    pub(crate) fn new(arm: Arm, max_age: Option<Duration>) -> Self {
        CommandGate {
            arm,
            max_age_ns: max_age.map(nanos),
            last_seq: None,
        }
    }

    /// The command and its kind if it is to be sent; otherwise counted and `None`.
    pub(crate) fn admit(
        &mut self,
        r: crate::ring::Received<CommandSample>,
        stats: &PsmStats,
    ) -> Option<(CommandSample, CommandKind)> {
        inc(&stats.commands_read, 1);
        if r.lost_before > 0 {
            inc(&stats.commands_lost, r.lost_before);
        }
        let c = r.sample;
        // The producer numbers the ring's commands for both arms in one sequence: a gap
        // is judged over all of them, before the other arm's are passed over (judged
        // per arm, every command of a two-arm runner looked like a gap).
        if let Some(prev) = self.last_seq {
            if c.seq > prev.wrapping_add(1) {
                inc(&stats.command_seq_gaps, c.seq - prev - 1);
            }
        }
        self.last_seq = Some(c.seq);
        match c.arm() {
            Some(a) if a == self.arm => {}
            Some(_) => {
                inc(&stats.commands_other_arm, 1);
                return None;
            }
            None => {
                inc(&stats.commands_rejected, 1);
                return None;
            }
        }
        let Some(kind) = c.kind() else {
            inc(&stats.commands_rejected, 1);
            return None;
        };
        if kind != CommandKind::Hold {
            if let Some(age) = self.max_age_ns {
                if mono_now_ns().saturating_sub(c.t_mono_ns) > age {
                    inc(&stats.commands_stale, 1);
                    return None;
                }
            }
        }
        Some((c, kind))
    }
}

fn command_loop(
    cfg: PsmConfig,
    sock: UdpSocket,
    mut cmds: PsmCommands,
    stats: Arc<PsmStats>,
    control: Arc<Control>,
) {
    let mut buf = [0u8; MAX_COMMAND];
    let mut gate = CommandGate::new(cfg.arm, cfg.max_command_age);
    while !control.stop.load(Ordering::Relaxed) {
        while let Some(r) = cmds.input.try_next() {
            let Some((c, _)) = gate.admit(r, &stats) else {
                continue;
            };
            let Some(n) = format_command(&c, &mut buf) else {
                inc(&stats.commands_rejected, 1);
                continue;
            };
            let port = stats.streamer_port.load(Ordering::Relaxed);
            if port == 0 {
                inc(&stats.commands_no_peer, 1);
                continue;
            }
            let dest = SocketAddr::new(cfg.streamer_ip, port as u16);
            match sock.send_to(&buf[..n], dest) {
                Ok(_) => {
                    cmds.sent.push(&c);
                    inc(&stats.commands_sent, 1);
                }
                Err(_) => inc(&stats.send_errors, 1),
            }
        }
        let now = mono_now_ns();
        cmds.sent.beat(now);
        std::thread::sleep(cfg.command_poll);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ring::Start;

    const MEASURED: &str = r#"{"measured_js":{"AutomaticTimestamp":false,"Effort":[0.012,-0.34,1.9,0.002,0.004,-0.001],"Name":["yaw","pitch","insertion","roll","wrist_pitch","wrist_yaw"],"Position":[0.1021,-0.2113,0.1204,0.0132,0.0457,-0.0519],"Timestamp":1834.5531427,"Valid":true,"Velocity":[0.0004,-0.0011,0.0000,0.0021,0.0,-0.0006]}}"#;
    const JAW: &str = r#"{"jaw/measured_js":{"AutomaticTimestamp":false,"Effort":[0.021],"Name":["jaw"],"Position":[0.52],"Timestamp":1834.5531427,"Valid":true,"Velocity":[0.0]}}"#;
    const JAW_SP: &str = r#"{"jaw/setpoint_js":{"AutomaticTimestamp":false,"Effort":[0.0],"Name":["jaw"],"Position":[0.5],"Timestamp":1834.55,"Valid":true,"Velocity":null}}"#;
    const STATE: &str = r#"{"operating_state":{"AutomaticTimestamp":true,"IsBusy":false,"IsHomed":true,"State":"ENABLED","SubState":"HOMED","Timestamp":8.3746,"Valid":true}}"#;

    fn rings() -> PsmRings {
        PsmRings {
            measured: Producer::heap(64).unwrap(),
            setpoint: Producer::heap(64).unwrap(),
            state: Producer::heap(64).unwrap(),
        }
    }

    #[test]
    fn parses_the_documented_examples() {
        let line = format!("{MEASURED}\n");
        let Telemetry::MeasuredJs(m) = parse_telemetry(line.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(m.position.as_deref().unwrap()[2], 0.1204);
        assert_eq!(m.name.as_ref().unwrap()[5], "wrist_yaw");
        assert_eq!(m.timestamp, 1834.5531427);
        assert!(m.valid);
        let Telemetry::JawSetpointJs(j) = parse_telemetry(JAW_SP.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(j.velocity, None);
        let Telemetry::OperatingState(s) = parse_telemetry(STATE.as_bytes()).unwrap() else {
            panic!()
        };
        assert_eq!(
            (s.state, s.sub_state, s.is_homed, s.is_busy),
            ("ENABLED", Some("HOMED"), true, false)
        );
    }

    #[test]
    fn rejects_malformed_and_unknown() {
        use ParseError::*;
        let cases: &[(&[u8], ParseError)] = &[
            (b"", NotAnObject),
            (b"garbage", NotAnObject),
            (b"[1,2,3]", NotAnObject),
            (b"{}", NotAnObject),
            (b"{\"measured_js\"}", NotAnObject),
            (b"\xff\xfe{\"a\":1}", NotAnObject),
            (br#"{"setpoint_cp":{"Position":{}}}"#, UnknownKey),
            (br#"{"hold":""}"#, UnknownKey),
            (
                br#"{"measured_js":{"Position":[1,2],"Valid":true}}"#,
                BadPayload,
            ),
            (
                br#"{"measured_js":{"Position":"x","Timestamp":1,"Valid":true}}"#,
                BadPayload,
            ),
            (
                br#"{"measured_js":{"Position":[1,2,3,4,5,6,7,8,9],"Timestamp":1,"Valid":true}}"#,
                BadPayload,
            ),
            (
                br#"{"measured_js":{"Position":[1],"Timestamp":1,"Valid":true},"x":1}"#,
                BadPayload,
            ),
            (
                br#"{"operating_state":{"State":3,"Valid":true}}"#,
                BadPayload,
            ),
            (
                br#"{"measured_js":{"Position":[1],"Timestamp":1,"Valid":tru"#,
                NotAnObject,
            ),
        ];
        for (buf, want) in cases {
            assert_eq!(
                parse_telemetry(buf).err(),
                Some(*want),
                "{}",
                String::from_utf8_lossy(buf)
            );
        }
    }

    #[test]
    fn timestamp_gaps_count_as_device_loss() {
        let stats = Arc::new(PsmStats::default());
        let mut d = PsmDecoder::new(stats.clone(), Duration::from_secs(10)).with_rate_hz(100.0);
        let mut r = rings();
        let mut send = |tick: u64| {
            let ts = 1834.5 + tick as f64 * 0.01;
            let jaw = JAW.replace("1834.5531427", &ts.to_string());
            let arm = MEASURED.replace("1834.5531427", &ts.to_string());
            d.datagram(jaw.as_bytes(), tick, &mut r);
            d.datagram(arm.as_bytes(), tick, &mut r);
        };
        // Ticks 0-9, then 3 missing (10-12), then 13-19, a duplicate of 19, 6 missing
        // (20-25), then a restart 1000 s on (a clock jump, not loss).
        for t in (0..10).chain(13..20) {
            send(t);
        }
        send(19);
        send(26);
        send(27);
        send(100_026);
        send(100_027);
        let s = stats.snapshot();
        assert_eq!(s.lost, 3 + 6, "{s:?}");
        assert_eq!(s.stale, 1, "the duplicate is stale, not lost: {s:?}");
        assert_eq!(s.measured, 21, "{s:?}");
    }

    #[test]
    fn late_samples_and_a_rate_off_nominal_are_not_loss() {
        // 100 Hz nominal, the device at 100.5 Hz, every 7th sample 6 ms late (more than
        // half a period), over 60 s; then every 10th sample missing for 10 s.
        let mut c = LossCounter::new(100.0);
        let p = 1.0 / 100.5;
        let mut lost = 0;
        for i in 0..6000u64 {
            let late = if i % 7 == 3 { 0.006 } else { 0.0 };
            lost += c.observe(i as f64 * p + late);
        }
        assert_eq!(lost, 0, "jitter and drift counted as loss");
        for i in 6000..7000u64 {
            if i % 10 != 5 {
                lost += c.observe(i as f64 * p);
            }
        }
        assert_eq!(lost, 100);
    }

    #[test]
    fn joins_arm_and_jaw() {
        let stats = Arc::new(PsmStats::default());
        let mut d = PsmDecoder::new(stats.clone(), Duration::from_secs(10));
        let mut r = rings();
        let mut m = r.measured.handle().reader(Start::Oldest);
        let mut st = r.state.handle().reader(Start::Oldest);
        // Arm before any jaw: pushed, invalid, jaw NaN.
        d.datagram(MEASURED.as_bytes(), 100, &mut r);
        let a = m.try_next().unwrap().sample;
        assert!(a.position[6].is_nan());
        assert_eq!(a.valid, 0);
        d.datagram(JAW.as_bytes(), 2_000_000_000_000, &mut r);
        d.datagram(MEASURED.as_bytes(), 2_000_000_000_100, &mut r);
        let b = m.try_next().unwrap().sample;
        assert_eq!(b.kind(), Some(JointKind::Measured));
        assert_eq!(
            b.position,
            [0.1021, -0.2113, 0.1204, 0.0132, 0.0457, -0.0519, 0.52]
        );
        assert_eq!(b.effort[6], 0.021);
        assert_eq!(b.valid, 1);
        assert_eq!(b.device_time_s, 1834.5531427);
        assert_eq!(b.t_mono_ns, 2_000_000_000_100);
        // The same complete measurement again (a duplicated datagram): not pushed.
        d.datagram(MEASURED.as_bytes(), 2_000_000_000_200, &mut r);
        assert!(m.try_next().is_none(), "a duplicate reached the ring");
        d.datagram(STATE.as_bytes(), 3, &mut r);
        let s = st.try_next().unwrap().sample;
        assert_eq!(
            (s.state(), s.is_homed, s.valid),
            (Some(OperatingState::Enabled), 1, 1)
        );
        d.datagram(b"nonsense", 4, &mut r);
        d.datagram(br#"{"measured_cp":{}}"#, 4, &mut r);
        d.datagram(
            br#"{"measured_js":{"Position":[1,2,3,4,5,6,7],"Timestamp":1,"Valid":true}}"#,
            4,
            &mut r,
        );
        let x = stats.snapshot();
        assert_eq!(
            (
                x.measured,
                x.states,
                x.jaw_missing,
                x.malformed,
                x.unknown,
                x.wrong_shape
            ),
            (2, 1, 1, 1, 1, 1)
        );
        assert_eq!(x.stale, 1, "the same Timestamp twice");
        // Offset: minimum of arrival − device time.
        let want = 100i64 - (1834.5531427f64 * 1e9) as i64;
        assert_eq!(x.clock_offset_ns, want);
        assert_eq!(stats.device_to_mono_ns(1834.5531427), Some(100));
    }

    #[test]
    fn offset_window_forgets() {
        let mut o = OffsetEstimator::new(Duration::from_secs(1));
        let s = 1_000_000_000u64;
        assert_eq!(o.observe(10 * s, 1.0), 9 * s as i64);
        assert_eq!(
            o.observe(10 * s + 1, 1.0),
            9 * s as i64,
            "the minimum is kept"
        );
        // Two windows later the old minimum is gone.
        o.observe(11 * s + 100, 1.0 + 1e-3);
        assert_eq!(o.observe(12 * s + 200, 3.0), 9 * s as i64 + 200);
    }

    #[test]
    fn formats_commands() {
        let mut buf = [0u8; MAX_COMMAND];
        let mut c = CommandSample {
            arm: Arm::Psm1 as u32,
            kind: CommandKind::ServoJp as u32,
            position: [0.1031, -0.2102, 0.1206, 0.014, 0.0461, -0.0515, 0.45],
            ..Default::default()
        };
        let n = format_command(&c, &mut buf).unwrap();
        let s = std::str::from_utf8(&buf[..n]).unwrap();
        assert_eq!(
            s,
            r#"{"jaw/servo_jp":{"Goal":[0.45]},"servo_jp":{"Goal":[0.1031,-0.2102,0.1206,0.014,0.0461,-0.0515]}}"#
        );
        let v: serde_json::Value = serde_json::from_str(s).unwrap();
        assert_eq!(v["servo_jp"]["Goal"][2], 0.1206);
        c.kind = CommandKind::MoveJp as u32;
        c.position = [0.0, 0.0, 0.12, 0.0, 0.0, 1e-7, 0.0];
        let n = format_command(&c, &mut buf).unwrap();
        let s = std::str::from_utf8(&buf[..n]).unwrap();
        assert_eq!(
            s,
            r#"{"jaw/move_jp":{"Goal":[0.0]},"move_jp":{"Goal":[0.0,0.0,0.12,0.0,0.0,1e-7]}}"#
        );
        serde_json::from_str::<serde_json::Value>(s).unwrap();
        c.kind = CommandKind::Hold as u32;
        c.position[0] = f64::NAN;
        let n = format_command(&c, &mut buf).unwrap();
        assert_eq!(&buf[..n], br#"{"hold":""}"#);
        c.kind = CommandKind::ServoJp as u32;
        assert_eq!(format_command(&c, &mut buf), None, "NaN goal refused");
        c.position[0] = f64::INFINITY;
        assert_eq!(format_command(&c, &mut buf), None);
        c.position[0] = 0.0;
        c.kind = 99;
        assert_eq!(format_command(&c, &mut buf), None);
        c.kind = CommandKind::ServoJp as u32;
        c.position = [-1.234_567_890_123_456_7e-300; 7];
        assert_eq!(format_command(&c, &mut buf[..40]), None, "does not fit");
        assert!(format_command(&c, &mut buf).unwrap() < MAX_COMMAND);
    }
}
