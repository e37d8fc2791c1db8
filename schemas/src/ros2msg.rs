//! `ros2msg` schema texts: the MCAP schema `data` of every message type, in the form
//! rosbag2 writes.
//!
//! The layout is that of rosbag2's `LocalMessageDefinitionSource::get_full_text`
//! (`ros2/rosbag2`, `rosbag2_cpp/src/rosbag2_cpp/message_definitions/
//! local_message_definition_source.cpp`): the top-level `.msg` text, then for each
//! dependency not yet written, depth first, dependencies of one type in sorted order
//! (they are a `std::set`), a newline, a line of 80 `=`, a line `MSG: pkg/Type` (no
//! `/msg/`) and that type's text. Dependencies are the non-primitive field types, with
//! the package of the referring type added to names without one.
//!
//! The standard types' texts are those of `ros2/common_interfaces@c0c0bc5` and
//! `ros2/rcl_interfaces` with comments and blank lines stripped; the project's own types
//! are the `schemas/msg/*.msg` files verbatim, comments included.

/// `builtin_interfaces/msg/Time`.
pub const TIME: &str = "int32 sec\nuint32 nanosec\n";
/// `std_msgs/msg/Header`.
pub const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
/// `geometry_msgs/msg/Vector3`.
pub const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";
/// `geometry_msgs/msg/Wrench`.
pub const WRENCH: &str = "Vector3  force\nVector3  torque\n";
/// `geometry_msgs/msg/WrenchStamped`.
pub const WRENCH_STAMPED: &str = "std_msgs/Header header\nWrench wrench\n";
/// `geometry_msgs/msg/Point`.
pub const POINT: &str = "float64 x\nfloat64 y\nfloat64 z\n";
/// `geometry_msgs/msg/Quaternion`.
pub const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
/// `geometry_msgs/msg/Pose`.
pub const POSE: &str = "Point position\nQuaternion orientation\n";
/// `geometry_msgs/msg/PoseStamped`.
pub const POSE_STAMPED: &str = "std_msgs/Header header\nPose pose\n";
/// `std_msgs/msg/Empty`: no fields in the `.msg`.
pub const EMPTY: &str = "";
/// `crtk_msgs/msg/OperatingState` (`collaborative-robotics/crtk_msgs`), comments
/// stripped.
pub const OPERATING_STATE: &str = "std_msgs/Header header\n\
string          state\n\
bool            is_homed\n\
bool            is_busy\n";
/// `sensor_msgs/msg/JointState`.
pub const JOINT_STATE: &str = "std_msgs/Header header\n\
string[] name\n\
float64[] position\n\
float64[] velocity\n\
float64[] effort\n";
/// `sensor_msgs/msg/CompressedImage`.
pub const COMPRESSED_IMAGE: &str = "std_msgs/Header header\nstring format\nuint8[] data\n";
/// `sensor_msgs/msg/Image`.
pub const IMAGE: &str = "std_msgs/Header header\n\
uint32 height\n\
uint32 width\n\
string encoding\n\
uint8 is_bigendian\n\
uint32 step\n\
uint8[] data\n";
/// `diagnostic_msgs/msg/KeyValue`.
pub const KEY_VALUE: &str = "string key\nstring value\n";
/// `diagnostic_msgs/msg/DiagnosticStatus`.
pub const DIAGNOSTIC_STATUS: &str = "byte OK=0\n\
byte WARN=1\n\
byte ERROR=2\n\
byte STALE=3\n\
byte level\n\
string name\n\
string message\n\
string hardware_id\n\
KeyValue[] values\n";
/// `diagnostic_msgs/msg/DiagnosticArray`.
pub const DIAGNOSTIC_ARRAY: &str = "std_msgs/Header header\nDiagnosticStatus[] status\n";
/// `forceact_msgs/msg/AtiStatus`.
pub const ATI_STATUS: &str = include_str!("../msg/AtiStatus.msg");
/// `forceact_msgs/msg/EpisodeEvent`.
pub const EPISODE_EVENT: &str = include_str!("../msg/EpisodeEvent.msg");
/// `forceact_msgs/msg/ArmState`.
pub const ARM_STATE: &str = include_str!("../msg/ArmState.msg");
/// `forceact_msgs/msg/CommandSent`.
pub const COMMAND_SENT: &str = include_str!("../msg/CommandSent.msg");

/// Every known type: (`pkg/msg/Type`, its own definition text).
pub const DEFINITIONS: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", TIME),
    ("std_msgs/msg/Header", HEADER),
    ("geometry_msgs/msg/Vector3", VECTOR3),
    ("geometry_msgs/msg/Wrench", WRENCH),
    ("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED),
    ("geometry_msgs/msg/Point", POINT),
    ("geometry_msgs/msg/Quaternion", QUATERNION),
    ("geometry_msgs/msg/Pose", POSE),
    ("geometry_msgs/msg/PoseStamped", POSE_STAMPED),
    ("std_msgs/msg/Empty", EMPTY),
    ("crtk_msgs/msg/OperatingState", OPERATING_STATE),
    ("sensor_msgs/msg/JointState", JOINT_STATE),
    ("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE),
    ("sensor_msgs/msg/Image", IMAGE),
    ("diagnostic_msgs/msg/KeyValue", KEY_VALUE),
    ("diagnostic_msgs/msg/DiagnosticStatus", DIAGNOSTIC_STATUS),
    ("diagnostic_msgs/msg/DiagnosticArray", DIAGNOSTIC_ARRAY),
    ("forceact_msgs/msg/AtiStatus", ATI_STATUS),
    ("forceact_msgs/msg/EpisodeEvent", EPISODE_EVENT),
    ("forceact_msgs/msg/ArmState", ARM_STATE),
    ("forceact_msgs/msg/CommandSent", COMMAND_SENT),
];

/// The delimiter line rosbag2 writes before each dependency: 80 `=`.
pub const DELIMITER: &str =
    "================================================================================";

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// `(package, type)` of `pkg/msg/Type` or `pkg/Type`.
fn split_name(name: &str) -> Option<(&str, &str)> {
    let mut parts = name.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(p), Some("msg"), Some(t), None) | (Some(p), Some(t), None, None)
            if !p.is_empty() && !t.is_empty() =>
        {
            Some((p, t))
        }
        _ => None,
    }
}

/// The definition text of one type (no dependencies), by `pkg/msg/Type` or `pkg/Type`.
pub fn definition(type_name: &str) -> Option<&'static str> {
    let (pkg, ty) = split_name(type_name)?;
    DEFINITIONS
        .iter()
        .find(|(n, _)| split_name(n) == Some((pkg, ty)))
        .map(|(_, text)| *text)
}

/// Dependencies of a definition as rosbag2 finds them: the first token of each field
/// line, array suffix removed, primitives skipped, `pkg/` added from `package` when
/// missing; sorted and deduplicated. Each is `pkg/Type`.
pub fn dependencies(text: &str, package: &str) -> Vec<String> {
    let mut deps: Vec<String> = text
        .lines()
        .filter_map(|line| {
            let line = line.split('#').next().unwrap_or("").trim();
            let token = line.split_whitespace().next()?;
            // A constant (`byte OK=0`) has a primitive type; the token ends at `[` for
            // arrays (`float64[3]`, `string[<=5]`) and at `<=` for bounded strings.
            let ty = token.split(['[', '<']).next()?;
            if ty.is_empty() || PRIMITIVES.contains(&ty) || line.split_whitespace().nth(1).is_none()
            {
                return None;
            }
            Some(if ty.contains('/') {
                ty.to_owned()
            } else {
                format!("{package}/{ty}")
            })
        })
        .collect();
    deps.sort();
    deps.dedup();
    deps
}

/// The full `ros2msg` schema text of `type_name` (`pkg/msg/Type`; `pkg/Type` works too),
/// with every dependency, transitively, each once; `None` if this crate does not know the
/// type or one of its dependencies.
pub fn schema_text(type_name: &str) -> Option<String> {
    fn append(name: &str, out: &mut String, seen: &mut Vec<String>, depth: u32) -> Option<()> {
        if depth == 0 {
            return None; // a cycle; cannot happen with the definitions above
        }
        let (pkg, _) = split_name(name)?;
        let text = definition(name)?;
        out.push_str(text);
        for dep in dependencies(text, pkg) {
            if seen.contains(&dep) {
                continue;
            }
            seen.push(dep.clone());
            out.push('\n');
            out.push_str(DELIMITER);
            out.push_str("\nMSG: ");
            out.push_str(&dep);
            out.push('\n');
            append(&dep, out, seen, depth - 1)?;
        }
        Some(())
    }
    let mut out = String::new();
    append(type_name, &mut out, &mut Vec::new(), 32)?;
    Some(out)
}

/// [`schema_text`] of a message type.
pub fn schema_text_of<T: crate::msgs::RosMessage>() -> String {
    schema_text(T::TYPE_NAME).expect("every RosMessage type has a definition")
}
