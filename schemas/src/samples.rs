//! Fixed-size ring records, one type per stream.
//!
//! Every record is `#[repr(C)]` plain old data (`bytemuck::Pod`): no pointers, no
//! padding, every bit pattern valid. That is what lets a ring in shared memory hand a
//! sample written by one process to a reader in another without trusting the writer.
//! Codes that are enums in spirit are stored as `u32` and read through accessors that
//! return `Option<Enum>`, so an unknown code is a value the reader can report, not UB.

use bytemuck::{Pod, Zeroable};

/// A record that can travel through a ring.
///
/// `TYPE_ID` goes into the ring header; a reader refuses a ring whose id or element
/// size differs from what it was compiled with. Change the id whenever the layout
/// changes.
pub trait Sample: Pod + Send + Sync + 'static {
    /// Stable identifier of this record type and layout.
    const TYPE_ID: u32;
    /// Human-readable name, used in error messages.
    const NAME: &'static str;

    /// The arrival stamp a rig's latency offset is taken off when the record enters its
    /// ring (`schemas::latency`); `None` for records their producer stamps itself
    /// (commands, episode events), which no device delays.
    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        None
    }
}

// Written beside the joint limits in `psm`; the records are sized by them.
pub use crate::psm::{PSM_JOINTS, PSM_JOINT_NAMES};

/// One 6-axis force/torque reading, in the sensor frame, in N and N·m.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct WrenchSample {
    /// `CLOCK_MONOTONIC` nanoseconds when the datagram (or frame) arrived.
    pub t_mono_ns: u64,
    pub force: [f64; 3],
    pub torque: [f64; 3],
    /// RDT `rdt_sequence` (per stream, from 1); 0 for transports without one.
    pub rdt_sequence: u32,
    /// RDT `ft_sequence` (internal samples since power-up); 0 when not available.
    pub ft_sequence: u32,
    /// The sensor's status word, unchanged.
    pub status: u32,
    /// Records that arrived in the same datagram before this one (buffered RDT).
    pub index_in_datagram: u32,
}

impl Sample for WrenchSample {
    const TYPE_ID: u32 = 0x0001_0001;
    const NAME: &'static str = "WrenchSample";

    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        Some(&mut self.t_mono_ns)
    }
}

/// Which of a PSM's joint streams a [`JointSample`] carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum JointKind {
    /// `measured_js` + `jaw/measured_js`.
    Measured = 1,
    /// `setpoint_js` + `jaw/setpoint_js`.
    Setpoint = 2,
}

/// Seven joints of one PSM (six arm joints and the jaw), as one record.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct JointSample {
    /// `CLOCK_MONOTONIC` nanoseconds when the arm datagram arrived.
    pub t_mono_ns: u64,
    /// The dVRK `Timestamp` of the arm joints, in seconds of the dVRK's clock.
    pub device_time_s: f64,
    /// Radians for revolute joints, metres for the insertion, radians for the jaw.
    pub position: [f64; PSM_JOINTS],
    pub velocity: [f64; PSM_JOINTS],
    pub effort: [f64; PSM_JOINTS],
    /// [`JointKind`] as a code.
    pub kind: u32,
    /// 1 when both the arm and the jaw message said `"Valid": true`.
    pub valid: u32,
}

impl JointSample {
    pub fn kind(&self) -> Option<JointKind> {
        match self.kind {
            1 => Some(JointKind::Measured),
            2 => Some(JointKind::Setpoint),
            _ => None,
        }
    }
}

impl Sample for JointSample {
    const TYPE_ID: u32 = 0x0002_0001;
    const NAME: &'static str = "JointSample";

    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        Some(&mut self.t_mono_ns)
    }
}

/// The dVRK arm's CRTK operating state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum OperatingState {
    Disabled = 1,
    Enabled = 2,
    Paused = 3,
    Fault = 4,
}

impl OperatingState {
    pub fn from_crtk(s: &str) -> Option<Self> {
        match s {
            "DISABLED" => Some(Self::Disabled),
            "ENABLED" => Some(Self::Enabled),
            "PAUSED" => Some(Self::Paused),
            "FAULT" => Some(Self::Fault),
            _ => None,
        }
    }

    pub fn as_crtk(self) -> &'static str {
        match self {
            Self::Disabled => "DISABLED",
            Self::Enabled => "ENABLED",
            Self::Paused => "PAUSED",
            Self::Fault => "FAULT",
        }
    }
}

/// One `operating_state` message of a PSM.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ArmStateSample {
    pub t_mono_ns: u64,
    /// [`OperatingState`] as a code; 0 when the streamer sent a state we do not know.
    pub state: u32,
    pub is_homed: u32,
    pub is_busy: u32,
    pub valid: u32,
}

impl ArmStateSample {
    pub fn state(&self) -> Option<OperatingState> {
        match self.state {
            1 => Some(OperatingState::Disabled),
            2 => Some(OperatingState::Enabled),
            3 => Some(OperatingState::Paused),
            4 => Some(OperatingState::Fault),
            _ => None,
        }
    }
}

impl Sample for ArmStateSample {
    const TYPE_ID: u32 = 0x0002_0002;
    const NAME: &'static str = "ArmStateSample";

    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        Some(&mut self.t_mono_ns)
    }
}

/// One `measured_cp` of a PSM: the tool tip's pose in the arm's base frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct PoseSample {
    /// `CLOCK_MONOTONIC` nanoseconds when the message arrived.
    pub t_mono_ns: u64,
    /// The message's own stamp, s on the device's clock.
    pub device_time_s: f64,
    /// Tip position, m.
    pub position: [f64; 3],
    /// Orientation as a unit quaternion, `x, y, z, w` (the `.msg` order).
    pub orientation: [f64; 4],
    /// 1 when every value is finite.
    pub valid: u32,
    pub _reserved: u32,
}

impl Sample for PoseSample {
    const TYPE_ID: u32 = 0x0002_0003;
    const NAME: &'static str = "PoseSample";

    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        Some(&mut self.t_mono_ns)
    }
}

/// Which eye of the stereo endoscope a frame comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Eye {
    Left = 0,
    Right = 1,
}

/// How a frame's bytes are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum FrameEncoding {
    /// A complete JPEG file (MJPEG sources keep the camera's own JPEG).
    Jpeg = 1,
    /// Packed 8-bit RGB, row-major, no padding.
    Rgb8 = 2,
    /// Packed YUYV 4:2:2 (the usual raw V4L2 format).
    Yuyv = 3,
}

/// Metadata of one camera frame; the bytes travel beside it in a frame pool slot.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct FrameMeta {
    /// `CLOCK_MONOTONIC` nanoseconds when the whole frame had arrived.
    pub t_mono_ns: u64,
    /// Capture time from the source, nanoseconds on the source's clock; 0 if unknown.
    pub device_time_ns: u64,
    /// Frame counter of this eye, from 0, counted by the driver.
    pub seq: u64,
    pub width: u32,
    pub height: u32,
    /// [`Eye`] as a code.
    pub eye: u32,
    /// [`FrameEncoding`] as a code.
    pub encoding: u32,
}

impl FrameMeta {
    pub fn eye(&self) -> Option<Eye> {
        match self.eye {
            0 => Some(Eye::Left),
            1 => Some(Eye::Right),
            _ => None,
        }
    }

    pub fn encoding(&self) -> Option<FrameEncoding> {
        match self.encoding {
            1 => Some(FrameEncoding::Jpeg),
            2 => Some(FrameEncoding::Rgb8),
            3 => Some(FrameEncoding::Yuyv),
            _ => None,
        }
    }
}

impl Sample for FrameMeta {
    const TYPE_ID: u32 = 0x0003_0001;
    const NAME: &'static str = "FrameMeta";

    fn arrival_stamp_mut(&mut self) -> Option<&mut u64> {
        Some(&mut self.t_mono_ns)
    }
}

/// What the operator (or a pedal, or a script) did to the episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum EpisodeEventKind {
    Start = 1,
    Stop = 2,
    Discard = 3,
    LabelSuccess = 4,
    LabelFailure = 5,
}

impl EpisodeEventKind {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Start),
            2 => Some(Self::Stop),
            3 => Some(Self::Discard),
            4 => Some(Self::LabelSuccess),
            5 => Some(Self::LabelFailure),
            _ => None,
        }
    }

    /// The word written into `/episode` messages and session indexes.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Start => "start",
            Self::Stop => "stop",
            Self::Discard => "discard",
            Self::LabelSuccess => "success",
            Self::LabelFailure => "failure",
        }
    }
}

/// One episode event.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct EpisodeEvent {
    pub t_mono_ns: u64,
    /// Episode number within the session, from 0.
    pub episode: u32,
    /// [`EpisodeEventKind`] as a code.
    pub kind: u32,
}

impl EpisodeEvent {
    pub fn kind(&self) -> Option<EpisodeEventKind> {
        EpisodeEventKind::from_code(self.kind)
    }
}

impl Sample for EpisodeEvent {
    const TYPE_ID: u32 = 0x0004_0001;
    const NAME: &'static str = "EpisodeEvent";
}

/// The dVRK command a [`CommandSample`] carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum CommandKind {
    /// `servo_jp` (6 joints) and `jaw/servo_jp` (the 7th).
    ServoJp = 1,
    /// `move_jp` and `jaw/move_jp`: a trajectory to the goal.
    MoveJp = 2,
    /// `hold`: stop where you are.
    Hold = 3,
}

/// Which arm a command is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Arm {
    Psm1 = 1,
    Psm2 = 2,
}

impl Arm {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Psm1),
            2 => Some(Self::Psm2),
            _ => None,
        }
    }

    /// The dVRK arm name, as used in topics (`/psm1/...`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Psm1 => "PSM1",
            Self::Psm2 => "PSM2",
        }
    }
}

/// A command for one PSM, as the runner asked daq to send it and as daq sent it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CommandSample {
    /// When the producer created the command (runner side).
    pub t_mono_ns: u64,
    /// Producer's command counter, so daq can report gaps.
    pub seq: u64,
    /// Goal positions: 6 arm joints then the jaw. Unused for `Hold`.
    pub position: [f64; PSM_JOINTS],
    /// [`Arm`] as a code.
    pub arm: u32,
    /// [`CommandKind`] as a code.
    pub kind: u32,
    /// Inference time that produced this command, nanoseconds (0 if not from a policy).
    pub inference_ns: u64,
    /// Control ticks whose deadline the runner missed since its previous command.
    pub deadline_misses: u32,
    pub _reserved: u32,
}

impl CommandSample {
    pub fn arm(&self) -> Option<Arm> {
        Arm::from_code(self.arm)
    }

    pub fn kind(&self) -> Option<CommandKind> {
        match self.kind {
            1 => Some(CommandKind::ServoJp),
            2 => Some(CommandKind::MoveJp),
            3 => Some(CommandKind::Hold),
            _ => None,
        }
    }
}

impl Sample for CommandSample {
    const TYPE_ID: u32 = 0x0005_0001;
    const NAME: &'static str = "CommandSample";
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids() -> [u32; 8] {
        [
            WrenchSample::TYPE_ID,
            JointSample::TYPE_ID,
            ArmStateSample::TYPE_ID,
            PoseSample::TYPE_ID,
            FrameMeta::TYPE_ID,
            EpisodeEvent::TYPE_ID,
            CommandSample::TYPE_ID,
            0,
        ]
    }

    #[test]
    fn type_ids_are_distinct_and_nonzero() {
        let ids = ids();
        for (i, a) in ids[..7].iter().enumerate() {
            assert_ne!(*a, 0);
            for b in &ids[i + 1..7] {
                assert_ne!(a, b);
            }
        }
    }

    #[test]
    fn records_are_8_byte_aligned_multiples() {
        // The ring copies records as 64-bit words; a size that is not a multiple of 8
        // would still work but waste the tail word, so keep layouts tight.
        for size in [
            size_of::<WrenchSample>(),
            size_of::<JointSample>(),
            size_of::<ArmStateSample>(),
            size_of::<FrameMeta>(),
            size_of::<EpisodeEvent>(),
            size_of::<CommandSample>(),
        ] {
            assert_eq!(size % 8, 0, "size {size}");
        }
    }

    #[test]
    fn unknown_codes_read_as_none() {
        let s = JointSample {
            kind: 9,
            ..Default::default()
        };
        assert_eq!(s.kind(), None);
        let a = ArmStateSample {
            state: 0,
            ..Default::default()
        };
        assert_eq!(a.state(), None);
        assert_eq!(
            OperatingState::from_crtk("ENABLED"),
            Some(OperatingState::Enabled)
        );
        assert_eq!(OperatingState::from_crtk("enabled"), None);
    }
}
