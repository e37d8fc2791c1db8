//! Ring records ([`crate::samples`]) to ROS 2 messages ([`crate::msgs`]).
//!
//! **Header stamps** are the record's `CLOCK_MONOTONIC` arrival stamp mapped onto wall
//! time through the session's one [`WallOffset`] (`WallOffset::to_wall_ns`): the same
//! number the recorder writes as the MCAP `log_time`, so header time and log time of a
//! message agree exactly, and neither ever runs backwards within a session. Device clocks
//! (RDT `ft_sequence`, dVRK `Timestamp`, camera capture time) are not used for stamps.
//!
//! Unknown codes in a record (which only a bug or a newer writer produces) do not lose the
//! message: they become the word `unknown` (`UNKNOWN` for operating states).
//!
//! The `*_into` variants refill an existing message and reuse its allocations, for the
//! high-rate streams; the image conversions borrow the frame bytes.

use crate::clock::WallOffset;
use crate::msgs::builtin_interfaces::Time;
use crate::msgs::diagnostic_msgs::DiagnosticStatus;
use crate::msgs::forceact_msgs::{self, ArmState, AtiStatus, CommandSent};
use crate::msgs::geometry_msgs::{Wrench, WrenchStamped};
use crate::msgs::sensor_msgs::{CompressedImageRef, ImageRef, JointState};
use crate::msgs::std_msgs::{Header, HeaderRef};
use crate::samples::{
    ArmStateSample, CommandKind, CommandSample, EpisodeEvent, FrameEncoding, FrameMeta,
    JointSample, WrenchSample, PSM_JOINT_NAMES,
};

/// The header stamp of a record stamped `t_mono_ns`: wall-mapped, equal to MCAP log_time.
#[inline]
pub fn stamp(t_mono_ns: u64, wall: WallOffset) -> Time {
    Time::from_ns(wall.to_wall_ns(t_mono_ns))
}

fn set_header(header: &mut Header, t_mono_ns: u64, wall: WallOffset, frame_id: &str) {
    header.stamp = stamp(t_mono_ns, wall);
    if header.frame_id != frame_id {
        header.frame_id.clear();
        header.frame_id.push_str(frame_id);
    }
}

fn header(t_mono_ns: u64, wall: WallOffset, frame_id: &str) -> Header {
    Header {
        stamp: stamp(t_mono_ns, wall),
        frame_id: frame_id.to_owned(),
    }
}

/// `/ati/wrench`: force and torque in the sensor frame `frame_id`.
pub fn wrench_stamped(s: &WrenchSample, frame_id: &str, wall: WallOffset) -> WrenchStamped {
    let mut m = WrenchStamped::default();
    wrench_stamped_into(&mut m, s, frame_id, wall);
    m
}

/// [`wrench_stamped`] into an existing message (no allocation once `frame_id` fits).
pub fn wrench_stamped_into(
    m: &mut WrenchStamped,
    s: &WrenchSample,
    frame_id: &str,
    wall: WallOffset,
) {
    set_header(&mut m.header, s.t_mono_ns, wall, frame_id);
    m.wrench = Wrench {
        force: s.force.into(),
        torque: s.torque.into(),
    };
}

/// The driver's cumulative sequence counters, for [`ati_status`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RdtCounters {
    /// Samples missing according to the sequence numbers.
    pub lost: u64,
    /// Samples received more than once.
    pub duplicated: u64,
    /// Samples that arrived after a later one.
    pub out_of_order: u64,
}

/// `/ati/status`: one sample's sequence numbers and status word, with the counters.
pub fn ati_status(
    s: &WrenchSample,
    counters: RdtCounters,
    frame_id: &str,
    wall: WallOffset,
) -> AtiStatus {
    AtiStatus {
        header: header(s.t_mono_ns, wall, frame_id),
        rdt_sequence: s.rdt_sequence,
        ft_sequence: s.ft_sequence,
        status: s.status,
        lost: counters.lost,
        duplicated: counters.duplicated,
        out_of_order: counters.out_of_order,
    }
}

/// `/psmN/measured_js` or `/psmN/setpoint_js`: the 7 joints named [`PSM_JOINT_NAMES`],
/// frame id empty. (The record's `valid` flag and dVRK `Timestamp` have no field in
/// `JointState`.)
pub fn joint_state(s: &JointSample, wall: WallOffset) -> JointState {
    let mut m = JointState::default();
    joint_state_into(&mut m, s, wall);
    m
}

/// [`joint_state`] into an existing message (no allocation after the first fill).
pub fn joint_state_into(m: &mut JointState, s: &JointSample, wall: WallOffset) {
    set_header(&mut m.header, s.t_mono_ns, wall, "");
    if m.name.len() != PSM_JOINT_NAMES.len()
        || m.name.iter().zip(PSM_JOINT_NAMES).any(|(a, b)| a != b)
    {
        m.name.clear();
        m.name
            .extend(PSM_JOINT_NAMES.iter().map(|n| (*n).to_owned()));
    }
    for (dst, src) in [
        (&mut m.position, &s.position),
        (&mut m.velocity, &s.velocity),
        (&mut m.effort, &s.effort),
    ] {
        dst.clear();
        dst.extend_from_slice(src);
    }
}

/// A camera frame as the message its encoding calls for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameMessage<'a> {
    /// JPEG: `sensor_msgs/msg/CompressedImage`, format `jpeg`.
    Compressed(CompressedImageRef<'a>),
    /// RGB8 or YUYV: `sensor_msgs/msg/Image`, encoding `rgb8` or `yuv422_yuy2`.
    Raw(ImageRef<'a>),
}

/// Error of [`frame_message`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("unknown frame encoding code {0}")]
    UnknownEncoding(u32),
    #[error("raw frame of {width}x{height} needs {expected} bytes, got {got}")]
    WrongSize {
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
}

/// A frame's message, borrowing `bytes` (the frame pool slot) and `frame_id` (the
/// camera's optical frame). Raw frames must be exactly `width * height * bpp` bytes
/// (packed rows, no padding).
pub fn frame_message<'a>(
    meta: &FrameMeta,
    bytes: &'a [u8],
    frame_id: &'a str,
    wall: WallOffset,
) -> Result<FrameMessage<'a>, FrameError> {
    let header = HeaderRef {
        stamp: stamp(meta.t_mono_ns, wall),
        frame_id,
    };
    let (encoding, bpp) = match meta.encoding() {
        Some(FrameEncoding::Jpeg) => {
            return Ok(FrameMessage::Compressed(CompressedImageRef {
                header,
                format: "jpeg",
                data: bytes,
            }))
        }
        Some(FrameEncoding::Rgb8) => ("rgb8", 3),
        Some(FrameEncoding::Yuyv) => ("yuv422_yuy2", 2),
        None => return Err(FrameError::UnknownEncoding(meta.encoding)),
    };
    let step = meta.width * bpp;
    let expected = step as usize * meta.height as usize;
    if bytes.len() != expected {
        return Err(FrameError::WrongSize {
            width: meta.width,
            height: meta.height,
            expected,
            got: bytes.len(),
        });
    }
    Ok(FrameMessage::Raw(ImageRef {
        header,
        height: meta.height,
        width: meta.width,
        encoding,
        is_bigendian: 0,
        step,
        data: bytes,
    }))
}

/// `/episode`.
pub fn episode_event(e: &EpisodeEvent, wall: WallOffset) -> forceact_msgs::EpisodeEvent {
    forceact_msgs::EpisodeEvent {
        header: header(e.t_mono_ns, wall, ""),
        episode: e.episode,
        event: e.kind().map_or("unknown", |k| k.as_str()).to_owned(),
    }
}

/// `/psmN/operating_state`. The record does not say which arm: the caller does.
pub fn arm_state(s: &ArmStateSample, arm: crate::samples::Arm, wall: WallOffset) -> ArmState {
    ArmState {
        header: header(s.t_mono_ns, wall, ""),
        arm: arm.name().to_owned(),
        operating_state: s.state().map_or("UNKNOWN", |st| st.as_crtk()).to_owned(),
        is_homed: s.is_homed != 0,
        is_busy: s.is_busy != 0,
    }
}

/// The word written for a command kind.
pub fn command_word(kind: Option<CommandKind>) -> &'static str {
    match kind {
        Some(CommandKind::ServoJp) => "servo_jp",
        Some(CommandKind::MoveJp) => "move_jp",
        Some(CommandKind::Hold) => "hold",
        None => "unknown",
    }
}

/// `/psmN/servo_jp`: stamped with the producer's creation time. `position` is the 7 goal
/// positions, empty for `hold`.
pub fn command_sent(c: &CommandSample, wall: WallOffset) -> CommandSent {
    let kind = c.kind();
    CommandSent {
        header: header(c.t_mono_ns, wall, ""),
        arm: c.arm().map_or("unknown", |a| a.name()).to_owned(),
        command: command_word(kind).to_owned(),
        seq: c.seq,
        position: if kind == Some(CommandKind::Hold) {
            Vec::new()
        } else {
            c.position.to_vec()
        },
        inference_ns: c.inference_ns,
        deadline_misses: c.deadline_misses,
    }
}

/// A `DiagnosticStatus` for `/diagnostics` (level: [`DiagnosticStatus::OK`] etc.).
pub fn diagnostic_status(
    level: u8,
    name: &str,
    message: &str,
    hardware_id: &str,
    values: impl IntoIterator<Item = (String, String)>,
) -> DiagnosticStatus {
    DiagnosticStatus {
        level,
        name: name.to_owned(),
        message: message.to_owned(),
        hardware_id: hardware_id.to_owned(),
        values: values
            .into_iter()
            .map(|(key, value)| crate::msgs::diagnostic_msgs::KeyValue { key, value })
            .collect(),
    }
}
