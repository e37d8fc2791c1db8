//! The arms' streams under dvrk_ros2's own topic names and types, so that a lab's tools
//! written for bags of a dVRK on ROS 2 (jhu-dvrk `data_collection`, the Open-H dVRK
//! recorder) find them. daq records them beside forceact's topics (`[recorder]
//! dvrk_names`, `daq record --dvrk-names`); `host rosbag --dvrk-names` writes them into
//! a copy of a session recorded without.
//!
//! | forceact | dvrk_ros2 |
//! |---|---|
//! | `/psmN/measured_js` (7 joints, jaw last) | `/PSMN/measured_js` (6) + `/PSMN/jaw/measured_js` (1) |
//! | `/psmN/setpoint_js` | `/PSMN/setpoint_js` + `/PSMN/jaw/setpoint_js` |
//! | `/psmN/measured_cp` | `/PSMN/measured_cp` (the same `PoseStamped`) |
//! | `/psmN/operating_state` (`forceact_msgs/ArmState`) | `/PSMN/operating_state` (`crtk_msgs/OperatingState`) |
//! | `/psmN/servo_jp` (`forceact_msgs/CommandSent`) | `/PSMN/servo_jp` + `/PSMN/jaw/servo_jp` (`JointState`, positions); `move_jp` likewise; `hold` on `/PSMN/hold` (`std_msgs/Empty`) |
//!
//! The conversions fill messages the caller keeps, so the recorder reuses their buffers
//! (no allocation once the names are in place).

use crate::msgs::crtk_msgs::OperatingState;
use crate::msgs::forceact_msgs::{ArmState, CommandSent};
use crate::msgs::geometry_msgs::PoseStamped;
use crate::msgs::sensor_msgs::JointState;
use crate::msgs::std_msgs::Empty;
use crate::msgs::RosMessage;
use crate::psm::{PSM_JAW, PSM_JOINT_NAMES};
use crate::samples::Arm;

/// One dvrk_ros2 topic of an arm, after `/PSMN/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DvrkKind {
    MeasuredJs,
    JawMeasuredJs,
    SetpointJs,
    JawSetpointJs,
    MeasuredCp,
    OperatingState,
    ServoJp,
    JawServoJp,
    MoveJp,
    JawMoveJp,
    Hold,
}

impl DvrkKind {
    pub const ALL: [DvrkKind; 11] = [
        DvrkKind::MeasuredJs,
        DvrkKind::JawMeasuredJs,
        DvrkKind::SetpointJs,
        DvrkKind::JawSetpointJs,
        DvrkKind::MeasuredCp,
        DvrkKind::OperatingState,
        DvrkKind::ServoJp,
        DvrkKind::JawServoJp,
        DvrkKind::MoveJp,
        DvrkKind::JawMoveJp,
        DvrkKind::Hold,
    ];

    /// The topic after the arm's namespace.
    pub fn suffix(self) -> &'static str {
        match self {
            DvrkKind::MeasuredJs => "measured_js",
            DvrkKind::JawMeasuredJs => "jaw/measured_js",
            DvrkKind::SetpointJs => "setpoint_js",
            DvrkKind::JawSetpointJs => "jaw/setpoint_js",
            DvrkKind::MeasuredCp => "measured_cp",
            DvrkKind::OperatingState => "operating_state",
            DvrkKind::ServoJp => "servo_jp",
            DvrkKind::JawServoJp => "jaw/servo_jp",
            DvrkKind::MoveJp => "move_jp",
            DvrkKind::JawMoveJp => "jaw/move_jp",
            DvrkKind::Hold => "hold",
        }
    }

    /// ROS 2 type, `pkg/msg/Type`.
    pub fn schema_name(self) -> &'static str {
        match self {
            DvrkKind::MeasuredCp => PoseStamped::TYPE_NAME,
            DvrkKind::OperatingState => OperatingState::TYPE_NAME,
            DvrkKind::Hold => Empty::TYPE_NAME,
            _ => JointState::TYPE_NAME,
        }
    }
}

/// A dvrk_ros2 topic: an arm's namespace and a [`DvrkKind`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DvrkTopic {
    pub arm: Arm,
    pub kind: DvrkKind,
}

impl DvrkTopic {
    /// How many there are (both arms), for tables indexed by [`DvrkTopic::index`].
    pub const COUNT: usize = 2 * DvrkKind::ALL.len();

    pub fn new(arm: Arm, kind: DvrkKind) -> DvrkTopic {
        DvrkTopic { arm, kind }
    }

    /// A dense index in `0..COUNT`.
    pub fn index(self) -> usize {
        let a = match self.arm {
            Arm::Psm1 => 0,
            Arm::Psm2 => 1,
        };
        a * DvrkKind::ALL.len() + self.kind as usize
    }

    /// `/PSM1/measured_js`, …
    pub fn name(self) -> String {
        format!("/{}/{}", self.arm.name(), self.kind.suffix())
    }

    pub fn schema_name(self) -> &'static str {
        self.kind.schema_name()
    }

    /// The topic with this name.
    pub fn from_name(name: &str) -> Option<DvrkTopic> {
        let rest = name.strip_prefix('/')?;
        let (ns, suffix) = rest.split_once('/')?;
        let arm = [Arm::Psm1, Arm::Psm2]
            .into_iter()
            .find(|a| a.name() == ns)?;
        let kind = DvrkKind::ALL.into_iter().find(|k| k.suffix() == suffix)?;
        Some(DvrkTopic { arm, kind })
    }
}

/// `array[range]` into `out` when the array is as long as the joint names, else empty
/// (ROS allows empty velocity and effort).
fn part_into(v: &[f64], n: usize, r: std::ops::Range<usize>, out: &mut Vec<f64>) {
    out.clear();
    if v.len() == n {
        out.extend_from_slice(&v[r]);
    }
}

/// Sets `names` to `want` unless it already is (the recorder's steady state: no
/// allocation).
fn names_into<S: AsRef<str>>(names: &mut Vec<String>, want: &[S]) {
    let same = names.len() == want.len() && names.iter().zip(want).all(|(a, b)| a == b.as_ref());
    if !same {
        names.clear();
        names.extend(want.iter().map(|s| s.as_ref().to_owned()));
    }
}

/// A 7-joint state as dvrk_ros2's arm (6 joints) and jaw (1) messages; `false` (and
/// nothing written) when it does not have the 7 joints of [`PSM_JOINT_NAMES`].
pub fn split_joints_into(m: &JointState, arm: &mut JointState, jaw: &mut JointState) -> bool {
    let n = m.name.len();
    if n != PSM_JOINT_NAMES.len() || m.position.len() != n {
        return false;
    }
    for (out, r) in [(arm, 0..PSM_JAW), (jaw, PSM_JAW..n)] {
        out.header.clone_from(&m.header);
        names_into(&mut out.name, &m.name[r.clone()]);
        part_into(&m.position, n, r.clone(), &mut out.position);
        part_into(&m.velocity, n, r.clone(), &mut out.velocity);
        part_into(&m.effort, n, r, &mut out.effort);
    }
    true
}

/// forceact's arm state as CRTK's `OperatingState`.
pub fn operating_state_into(m: &ArmState, out: &mut OperatingState) {
    out.header.clone_from(&m.header);
    out.state.clone_from(&m.operating_state);
    out.is_homed = m.is_homed;
    out.is_busy = m.is_busy;
}

/// What a recorded command is on dvrk_ros2's topics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DvrkCommand {
    /// `servo_jp` + `jaw/servo_jp`, or `move_jp` + `jaw/move_jp`: the arm and jaw
    /// messages were filled.
    Joints { arm: DvrkKind, jaw: DvrkKind },
    /// `hold` (`std_msgs/Empty`).
    Hold,
}

/// A command as dvrk_ros2's command topics carry it (positions only, as a client sends
/// them); `None` for a command of another kind or without the 7 goals.
pub fn command_into(
    m: &CommandSent,
    arm: &mut JointState,
    jaw: &mut JointState,
) -> Option<DvrkCommand> {
    let kinds = match m.command.as_str() {
        "hold" => return Some(DvrkCommand::Hold),
        "servo_jp" => (DvrkKind::ServoJp, DvrkKind::JawServoJp),
        "move_jp" => (DvrkKind::MoveJp, DvrkKind::JawMoveJp),
        _ => return None,
    };
    let n = PSM_JOINT_NAMES.len();
    if m.position.len() != n {
        return None;
    }
    for (out, r) in [(arm, 0..PSM_JAW), (jaw, PSM_JAW..n)] {
        out.header.stamp = m.header.stamp;
        out.header.frame_id.clear();
        names_into(&mut out.name, &PSM_JOINT_NAMES[r.clone()]);
        out.position.clear();
        out.position.extend_from_slice(&m.position[r]);
        out.velocity.clear();
        out.effort.clear();
    }
    Some(DvrkCommand::Joints {
        arm: kinds.0,
        jaw: kinds.1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::builtin_interfaces::Time;
    use crate::msgs::std_msgs::Header;

    fn seven() -> JointState {
        JointState {
            header: Header {
                stamp: Time { sec: 3, nanosec: 4 },
                frame_id: "f".into(),
            },
            name: PSM_JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect(),
            position: (0..7).map(f64::from).collect(),
            velocity: (10..17).map(f64::from).collect(),
            effort: Vec::new(),
        }
    }

    #[test]
    fn names_round_trip_and_index_densely() {
        let mut seen = [false; DvrkTopic::COUNT];
        for arm in [Arm::Psm1, Arm::Psm2] {
            for kind in DvrkKind::ALL {
                let t = DvrkTopic::new(arm, kind);
                assert_eq!(DvrkTopic::from_name(&t.name()), Some(t));
                assert!(!seen[t.index()]);
                seen[t.index()] = true;
            }
        }
        assert_eq!(
            DvrkTopic::new(Arm::Psm2, DvrkKind::JawSetpointJs).name(),
            "/PSM2/jaw/setpoint_js"
        );
        assert_eq!(DvrkTopic::from_name("/psm1/measured_js"), None);
        assert_eq!(DvrkTopic::from_name("/PSM3/measured_js"), None);
        assert_eq!(DvrkTopic::from_name("/PSM1/jaw/hold"), None);
    }

    #[test]
    fn joint_states_split_into_arm_and_jaw() {
        let (mut arm, mut jaw) = (JointState::default(), JointState::default());
        assert!(split_joints_into(&seven(), &mut arm, &mut jaw));
        assert_eq!(arm.name, &PSM_JOINT_NAMES[..6]);
        assert_eq!(arm.position, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(arm.velocity, [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]);
        assert!(arm.effort.is_empty());
        assert_eq!(jaw.name, ["jaw"]);
        assert_eq!(jaw.position, [6.0]);
        assert_eq!(jaw.header, seven().header);
        // Reused messages: the second split leaves nothing of the first.
        let mut s = seven();
        s.velocity.clear();
        s.position[6] = 9.0;
        assert!(split_joints_into(&s, &mut arm, &mut jaw));
        assert!(arm.velocity.is_empty());
        assert_eq!(jaw.position, [9.0]);
        s.position.pop();
        assert!(!split_joints_into(&s, &mut arm, &mut jaw));
    }

    #[test]
    fn commands_take_dvrk_ros2s_topics() {
        let mut c = CommandSent {
            header: seven().header,
            arm: "PSM1".into(),
            command: "move_jp".into(),
            seq: 9,
            position: (0..7).map(f64::from).collect(),
            inference_ns: 0,
            deadline_misses: 0,
        };
        let (mut arm, mut jaw) = (JointState::default(), JointState::default());
        assert_eq!(
            command_into(&c, &mut arm, &mut jaw),
            Some(DvrkCommand::Joints {
                arm: DvrkKind::MoveJp,
                jaw: DvrkKind::JawMoveJp
            })
        );
        assert_eq!(arm.position, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(jaw.name, ["jaw"]);
        assert!(arm.header.frame_id.is_empty());
        c.command = "hold".into();
        c.position.clear();
        assert_eq!(
            command_into(&c, &mut arm, &mut jaw),
            Some(DvrkCommand::Hold)
        );
        c.command = "servo_jp".into();
        assert_eq!(command_into(&c, &mut arm, &mut jaw), None, "no goals");
        c.command = "other".into();
        assert_eq!(command_into(&c, &mut arm, &mut jaw), None);
    }
}
