//! The MCAP topic table: every stream's topic name, ROS 2 type, schema and channel
//! metadata, as the `ros2` MCAP profile and rosbag2 expect them.

use std::collections::BTreeMap;

use crate::msgs::{diagnostic_msgs, forceact_msgs, geometry_msgs, sensor_msgs, RosMessage};
use crate::samples::{Arm, Eye, JointKind};

/// MCAP schema `encoding` of every schema here.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// MCAP channel `message_encoding` of every channel here.
pub const MESSAGE_ENCODING: &str = "cdr";
/// MCAP header `profile`.
pub const PROFILE: &str = "ros2";

/// The channel metadata key rosbag2 reads the publishers' QoS profiles from.
pub const QOS_METADATA_KEY: &str = "offered_qos_profiles";

/// `offered_qos_profiles` of every channel: one publisher offering KEEP_LAST 10,
/// RELIABLE, VOLATILE, AUTOMATIC liveliness and infinite deadline, lifespan and lease
/// (RMW_DURATION_INFINITE = 9223372036 s 854775807 ns, what DDS publishers report).
///
/// Format: rosbag2's YAML, a sequence of maps with the keys of
/// `YAML::convert<rclcpp::QoS>::encode` in its order, dumped by yaml-cpp (no trailing
/// newline) — `ros2/rosbag2`, `rosbag2_storage/src/rosbag2_storage/qos.cpp`
/// (`serialize_rclcpp_qos_vector`, called from `rosbag2_storage_mcap/src/mcap_storage.cpp`
/// for the channel metadata). The policies are written as integers (rmw enum values:
/// history KEEP_LAST = 1, reliability RELIABLE = 1, durability VOLATILE = 2, liveliness
/// AUTOMATIC = 1): that is rosbag2 metadata version ≤ 8 (Humble), and every later
/// rosbag2 still reads it (`convert<rclcpp::QoS>::decode` detects integer policies),
/// whereas Humble cannot read the version-9 words ([`QOS_PROFILES_V9`]).
///
/// RELIABLE is the most compatible offer on replay: both reliable and best-effort
/// subscribers match it.
pub const QOS_PROFILES: &str = "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  \
deadline:\n    sec: 9223372036\n    nsec: 854775807\n  \
lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  \
liveliness: 1\n  \
liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  \
avoid_ros_namespace_conventions: false";

/// The same profile as [`QOS_PROFILES`] in the form rosbag2 ≥ Jazzy writes by default
/// (metadata version 9: policies as `rmw_qos_*_policy_to_str` words). Not readable by
/// Humble's rosbag2.
pub const QOS_PROFILES_V9: &str = "- history: keep_last\n  depth: 10\n  reliability: reliable\n  \
durability: volatile\n  \
deadline:\n    sec: 9223372036\n    nsec: 854775807\n  \
lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  \
liveliness: automatic\n  \
liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  \
avoid_ros_namespace_conventions: false";

/// One MCAP channel of a recording.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    AtiWrench,
    AtiStatus,
    Psm1MeasuredJs,
    Psm2MeasuredJs,
    Psm1SetpointJs,
    Psm2SetpointJs,
    Psm1OperatingState,
    Psm2OperatingState,
    CameraLeftCompressed,
    CameraRightCompressed,
    /// Raw frames (`sensor_msgs/msg/Image`), image_transport's base topic of the
    /// compressed one; used instead of it when the source is not JPEG.
    CameraLeftRaw,
    CameraRightRaw,
    Episode,
    Psm1ServoJp,
    Psm2ServoJp,
    Diagnostics,
    /// `measured_cp` (recorded where the transport delivers it: ROS 2).
    Psm1MeasuredCp,
    Psm2MeasuredCp,
}

impl Topic {
    pub const ALL: [Topic; 18] = [
        Topic::AtiWrench,
        Topic::AtiStatus,
        Topic::Psm1MeasuredJs,
        Topic::Psm2MeasuredJs,
        Topic::Psm1SetpointJs,
        Topic::Psm2SetpointJs,
        Topic::Psm1OperatingState,
        Topic::Psm2OperatingState,
        Topic::CameraLeftCompressed,
        Topic::CameraRightCompressed,
        Topic::CameraLeftRaw,
        Topic::CameraRightRaw,
        Topic::Episode,
        Topic::Psm1ServoJp,
        Topic::Psm2ServoJp,
        Topic::Diagnostics,
        Topic::Psm1MeasuredCp,
        Topic::Psm2MeasuredCp,
    ];

    /// MCAP channel topic.
    pub fn name(self) -> &'static str {
        match self {
            Topic::AtiWrench => "/ati/wrench",
            Topic::AtiStatus => "/ati/status",
            Topic::Psm1MeasuredJs => "/psm1/measured_js",
            Topic::Psm2MeasuredJs => "/psm2/measured_js",
            Topic::Psm1SetpointJs => "/psm1/setpoint_js",
            Topic::Psm2SetpointJs => "/psm2/setpoint_js",
            Topic::Psm1OperatingState => "/psm1/operating_state",
            Topic::Psm2OperatingState => "/psm2/operating_state",
            Topic::CameraLeftCompressed => "/camera/left/image/compressed",
            Topic::CameraRightCompressed => "/camera/right/image/compressed",
            Topic::CameraLeftRaw => "/camera/left/image",
            Topic::CameraRightRaw => "/camera/right/image",
            Topic::Episode => "/episode",
            Topic::Psm1ServoJp => "/psm1/servo_jp",
            Topic::Psm2ServoJp => "/psm2/servo_jp",
            Topic::Diagnostics => "/diagnostics",
            Topic::Psm1MeasuredCp => "/psm1/measured_cp",
            Topic::Psm2MeasuredCp => "/psm2/measured_cp",
        }
    }

    /// The topic with this MCAP name.
    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }

    /// ROS 2 type, `pkg/msg/Type`: the MCAP schema name.
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::AtiWrench => geometry_msgs::WrenchStamped::TYPE_NAME,
            Topic::AtiStatus => forceact_msgs::AtiStatus::TYPE_NAME,
            Topic::Psm1MeasuredJs
            | Topic::Psm2MeasuredJs
            | Topic::Psm1SetpointJs
            | Topic::Psm2SetpointJs => sensor_msgs::JointState::TYPE_NAME,
            Topic::Psm1OperatingState | Topic::Psm2OperatingState => {
                forceact_msgs::ArmState::TYPE_NAME
            }
            Topic::CameraLeftCompressed | Topic::CameraRightCompressed => {
                sensor_msgs::CompressedImage::TYPE_NAME
            }
            Topic::CameraLeftRaw | Topic::CameraRightRaw => sensor_msgs::Image::TYPE_NAME,
            Topic::Episode => forceact_msgs::EpisodeEvent::TYPE_NAME,
            Topic::Psm1ServoJp | Topic::Psm2ServoJp => forceact_msgs::CommandSent::TYPE_NAME,
            Topic::Diagnostics => diagnostic_msgs::DiagnosticArray::TYPE_NAME,
            Topic::Psm1MeasuredCp | Topic::Psm2MeasuredCp => geometry_msgs::PoseStamped::TYPE_NAME,
        }
    }

    /// Full `ros2msg` schema text (MCAP schema `data`).
    pub fn schema_text(self) -> String {
        crate::ros2msg::schema_text(self.schema_name()).expect("every topic's type is defined")
    }

    /// MCAP schema `encoding`: `ros2msg`.
    pub fn schema_encoding(self) -> &'static str {
        SCHEMA_ENCODING
    }

    /// MCAP channel `message_encoding`: `cdr`.
    pub fn message_encoding(self) -> &'static str {
        MESSAGE_ENCODING
    }

    /// The `offered_qos_profiles` YAML of this channel ([`QOS_PROFILES`]).
    pub fn offered_qos_profiles(self) -> &'static str {
        QOS_PROFILES
    }

    /// MCAP channel metadata: `offered_qos_profiles`. (rosbag2 ≥ Jazzy also writes
    /// `topic_type_hash`, which needs the RIHS01 type-description hash; not written.)
    pub fn channel_metadata(self) -> BTreeMap<String, String> {
        BTreeMap::from([(
            QOS_METADATA_KEY.to_owned(),
            self.offered_qos_profiles().to_owned(),
        )])
    }

    /// The joint-state topic of an arm.
    pub fn joints(arm: Arm, kind: JointKind) -> Topic {
        match (arm, kind) {
            (Arm::Psm1, JointKind::Measured) => Topic::Psm1MeasuredJs,
            (Arm::Psm2, JointKind::Measured) => Topic::Psm2MeasuredJs,
            (Arm::Psm1, JointKind::Setpoint) => Topic::Psm1SetpointJs,
            (Arm::Psm2, JointKind::Setpoint) => Topic::Psm2SetpointJs,
        }
    }

    /// The operating-state topic of an arm.
    pub fn operating_state(arm: Arm) -> Topic {
        match arm {
            Arm::Psm1 => Topic::Psm1OperatingState,
            Arm::Psm2 => Topic::Psm2OperatingState,
        }
    }

    /// The Cartesian pose topic of an arm.
    pub fn pose(arm: Arm) -> Topic {
        match arm {
            Arm::Psm1 => Topic::Psm1MeasuredCp,
            Arm::Psm2 => Topic::Psm2MeasuredCp,
        }
    }

    /// The commands-sent topic of an arm.
    pub fn commands(arm: Arm) -> Topic {
        match arm {
            Arm::Psm1 => Topic::Psm1ServoJp,
            Arm::Psm2 => Topic::Psm2ServoJp,
        }
    }

    /// The image topic of an eye: compressed (JPEG) or raw.
    pub fn camera(eye: Eye, compressed: bool) -> Topic {
        match (eye, compressed) {
            (Eye::Left, true) => Topic::CameraLeftCompressed,
            (Eye::Right, true) => Topic::CameraRightCompressed,
            (Eye::Left, false) => Topic::CameraLeftRaw,
            (Eye::Right, false) => Topic::CameraRightRaw,
        }
    }
}
