//! ROS 2 messages written to MCAP, as serde structs whose field order is exactly the
//! order of the `.msg` definitions (CDR has no field names: order is the format).
//!
//! Standard types follow `ros2/common_interfaces` (`c0c0bc5`) and `ros2/rcl_interfaces`
//! (`builtin_interfaces`); the project's own types are defined in `schemas/msg/*.msg`
//! (package `forceact_msgs`). `uint8[]` fields use `serde_bytes`, so they encode as one
//! length plus one copy instead of one serde call per byte.
//!
//! Every type implements [`RosMessage`], which names its ROS 2 type; the `ros2msg` schema
//! text for that name comes from [`crate::ros2msg::schema_text`].

use serde::{Deserialize, Serialize};

/// A ROS 2 message type.
pub trait RosMessage {
    /// Full ROS 2 type name, `pkg/msg/Type`: the MCAP schema name.
    const TYPE_NAME: &'static str;
}

macro_rules! ros_message {
    ($($ty:ty => $name:literal),* $(,)?) => {
        $(impl RosMessage for $ty {
            const TYPE_NAME: &'static str = $name;
        })*
    };
}

pub mod builtin_interfaces {
    use super::*;

    /// `builtin_interfaces/msg/Time`: ROS time as seconds and nanoseconds.
    #[derive(
        Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
    )]
    pub struct Time {
        pub sec: i32,
        /// In `[0, 1e9)`.
        pub nanosec: u32,
    }

    impl Time {
        /// Splits Unix nanoseconds (see [`crate::clock::ros_time`]).
        #[inline]
        pub fn from_ns(ns: u64) -> Self {
            let (sec, nanosec) = crate::clock::ros_time(ns);
            Self { sec, nanosec }
        }

        /// Nanoseconds again; negative seconds saturate at 0.
        #[inline]
        pub fn to_ns(self) -> u64 {
            (self.sec.max(0) as u64) * 1_000_000_000 + self.nanosec as u64
        }
    }
}

pub mod std_msgs {
    use super::builtin_interfaces::Time;
    use super::*;

    /// `std_msgs/msg/Header`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct Header {
        pub stamp: Time,
        pub frame_id: String,
    }

    /// A [`Header`] that borrows its frame id, for encoding without allocating.
    /// Encodes to the same bytes as [`Header`].
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
    pub struct HeaderRef<'a> {
        pub stamp: Time,
        pub frame_id: &'a str,
    }

    /// `std_msgs/msg/Empty`: the ROS 2 IDL gives an empty message one `uint8` member,
    /// so it is one byte on the wire. The dVRK's `hold`.
    #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct Empty {
        pub structure_needs_at_least_one_member: u8,
    }

    impl HeaderRef<'_> {
        pub fn into_owned(self) -> Header {
            Header {
                stamp: self.stamp,
                frame_id: self.frame_id.to_owned(),
            }
        }
    }
}

pub mod geometry_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `geometry_msgs/msg/Vector3`.
    #[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct Vector3 {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    impl From<[f64; 3]> for Vector3 {
        fn from([x, y, z]: [f64; 3]) -> Self {
            Self { x, y, z }
        }
    }

    /// `geometry_msgs/msg/Wrench`: force in N, torque in N·m.
    #[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct Wrench {
        pub force: Vector3,
        pub torque: Vector3,
    }

    /// `geometry_msgs/msg/WrenchStamped`.
    #[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct WrenchStamped {
        pub header: Header,
        pub wrench: Wrench,
    }

    /// `geometry_msgs/msg/Point`, m.
    #[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct Point {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    /// `geometry_msgs/msg/Quaternion` (`w` last on the wire, as in the `.msg`).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct Quaternion {
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub w: f64,
    }

    impl Default for Quaternion {
        /// The identity rotation (the `.msg` default `w = 1`).
        fn default() -> Self {
            Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }
        }
    }

    /// `geometry_msgs/msg/Pose`.
    #[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct Pose {
        pub position: Point,
        pub orientation: Quaternion,
    }

    /// `geometry_msgs/msg/PoseStamped`: the dVRK's `measured_cp`.
    #[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseStamped {
        pub header: Header,
        pub pose: Pose,
    }
}

/// CRTK's messages (`collaborative-robotics/crtk_msgs`).
pub mod crtk_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `crtk_msgs/msg/OperatingState`: `state` is `DISABLED`, `ENABLED`, `PAUSED` or
    /// `FAULT`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct OperatingState {
        pub header: Header,
        pub state: String,
        pub is_homed: bool,
        pub is_busy: bool,
    }
}

pub mod sensor_msgs {
    use super::std_msgs::{Header, HeaderRef};
    use super::*;

    /// `sensor_msgs/msg/JointState`. Arrays are either empty or as long as `name`.
    #[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct JointState {
        pub header: Header,
        pub name: Vec<String>,
        /// rad or m.
        pub position: Vec<f64>,
        /// rad/s or m/s.
        pub velocity: Vec<f64>,
        /// N·m or N.
        pub effort: Vec<f64>,
    }

    /// `sensor_msgs/msg/CompressedImage`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct CompressedImage {
        pub header: Header,
        /// `jpeg` or `png` (image_transport also writes e.g. `rgb8; jpeg compressed bgr8`).
        pub format: String,
        #[serde(with = "serde_bytes")]
        pub data: Vec<u8>,
    }

    /// `sensor_msgs/msg/Image`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct Image {
        pub header: Header,
        /// Rows.
        pub height: u32,
        /// Columns.
        pub width: u32,
        /// Pixel encoding, e.g. `rgb8`, `yuv422_yuy2`.
        pub encoding: String,
        pub is_bigendian: u8,
        /// Bytes per row.
        pub step: u32,
        #[serde(with = "serde_bytes")]
        pub data: Vec<u8>,
    }

    /// A [`CompressedImage`] that borrows its bytes (a frame pool slot): encode it without
    /// copying the frame first. Encodes to the same bytes as [`CompressedImage`].
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
    pub struct CompressedImageRef<'a> {
        pub header: HeaderRef<'a>,
        pub format: &'a str,
        #[serde(with = "serde_bytes")]
        pub data: &'a [u8],
    }

    /// An [`Image`] that borrows its bytes. Encodes to the same bytes as [`Image`].
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
    pub struct ImageRef<'a> {
        pub header: HeaderRef<'a>,
        pub height: u32,
        pub width: u32,
        pub encoding: &'a str,
        pub is_bigendian: u8,
        pub step: u32,
        #[serde(with = "serde_bytes")]
        pub data: &'a [u8],
    }

    impl CompressedImageRef<'_> {
        pub fn into_owned(self) -> CompressedImage {
            CompressedImage {
                header: self.header.into_owned(),
                format: self.format.to_owned(),
                data: self.data.to_vec(),
            }
        }
    }

    impl ImageRef<'_> {
        pub fn into_owned(self) -> Image {
            Image {
                header: self.header.into_owned(),
                height: self.height,
                width: self.width,
                encoding: self.encoding.to_owned(),
                is_bigendian: self.is_bigendian,
                step: self.step,
                data: self.data.to_vec(),
            }
        }
    }
}

pub mod diagnostic_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `diagnostic_msgs/msg/KeyValue`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct KeyValue {
        pub key: String,
        pub value: String,
    }

    impl KeyValue {
        pub fn new(key: impl Into<String>, value: impl ToString) -> Self {
            Self {
                key: key.into(),
                value: value.to_string(),
            }
        }
    }

    /// `diagnostic_msgs/msg/DiagnosticStatus`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct DiagnosticStatus {
        /// One of [`Self::OK`], [`Self::WARN`], [`Self::ERROR`], [`Self::STALE`].
        pub level: u8,
        pub name: String,
        pub message: String,
        pub hardware_id: String,
        pub values: Vec<KeyValue>,
    }

    impl DiagnosticStatus {
        pub const OK: u8 = 0;
        pub const WARN: u8 = 1;
        pub const ERROR: u8 = 2;
        pub const STALE: u8 = 3;
    }

    /// `diagnostic_msgs/msg/DiagnosticArray`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct DiagnosticArray {
        pub header: Header,
        pub status: Vec<DiagnosticStatus>,
    }
}

/// The project's own messages; definitions (with units) in `schemas/msg/*.msg`.
pub mod forceact_msgs {
    use super::std_msgs::Header;
    use super::*;

    /// `forceact_msgs/msg/AtiStatus`: sequence numbers and status word of one wrench
    /// sample, plus the driver's cumulative counters.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct AtiStatus {
        pub header: Header,
        pub rdt_sequence: u32,
        pub ft_sequence: u32,
        pub status: u32,
        pub lost: u64,
        pub duplicated: u64,
        pub out_of_order: u64,
    }

    /// `forceact_msgs/msg/EpisodeEvent`: `event` is `start`, `stop`, `discard`,
    /// `success` or `failure`.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct EpisodeEvent {
        pub header: Header,
        pub episode: u32,
        pub event: String,
    }

    /// `forceact_msgs/msg/ArmState`: `arm` is `PSM1`/`PSM2`, `operating_state` a CRTK
    /// state word.
    #[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct ArmState {
        pub header: Header,
        pub arm: String,
        pub operating_state: String,
        pub is_homed: bool,
        pub is_busy: bool,
    }

    /// `forceact_msgs/msg/CommandSent`: `command` is `servo_jp`, `move_jp` or `hold`.
    #[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
    pub struct CommandSent {
        pub header: Header,
        pub arm: String,
        pub command: String,
        pub seq: u64,
        pub position: Vec<f64>,
        pub inference_ns: u64,
        pub deadline_misses: u32,
    }
}

ros_message! {
    builtin_interfaces::Time => "builtin_interfaces/msg/Time",
    std_msgs::Header => "std_msgs/msg/Header",
    std_msgs::HeaderRef<'_> => "std_msgs/msg/Header",
    geometry_msgs::Vector3 => "geometry_msgs/msg/Vector3",
    geometry_msgs::Wrench => "geometry_msgs/msg/Wrench",
    geometry_msgs::WrenchStamped => "geometry_msgs/msg/WrenchStamped",
    geometry_msgs::Point => "geometry_msgs/msg/Point",
    geometry_msgs::Quaternion => "geometry_msgs/msg/Quaternion",
    geometry_msgs::Pose => "geometry_msgs/msg/Pose",
    geometry_msgs::PoseStamped => "geometry_msgs/msg/PoseStamped",
    std_msgs::Empty => "std_msgs/msg/Empty",
    crtk_msgs::OperatingState => "crtk_msgs/msg/OperatingState",
    sensor_msgs::JointState => "sensor_msgs/msg/JointState",
    sensor_msgs::CompressedImage => "sensor_msgs/msg/CompressedImage",
    sensor_msgs::CompressedImageRef<'_> => "sensor_msgs/msg/CompressedImage",
    sensor_msgs::Image => "sensor_msgs/msg/Image",
    sensor_msgs::ImageRef<'_> => "sensor_msgs/msg/Image",
    diagnostic_msgs::KeyValue => "diagnostic_msgs/msg/KeyValue",
    diagnostic_msgs::DiagnosticStatus => "diagnostic_msgs/msg/DiagnosticStatus",
    diagnostic_msgs::DiagnosticArray => "diagnostic_msgs/msg/DiagnosticArray",
    forceact_msgs::AtiStatus => "forceact_msgs/msg/AtiStatus",
    forceact_msgs::EpisodeEvent => "forceact_msgs/msg/EpisodeEvent",
    forceact_msgs::ArmState => "forceact_msgs/msg/ArmState",
    forceact_msgs::CommandSent => "forceact_msgs/msg/CommandSent",
}
