//! `host rosbag --dvrk-names`: a copy of a session as a rosbag2 bag under the topic names
//! and types dvrk_ros2 publishes, so a lab's tools written for bags of a dVRK on ROS 2
//! (jhu-dvrk `data_collection`, the Open-H dVRK recorder) find the arms where they look.
//! The mapping is `schemas::dvrk_names`'s, the one daq uses when it records those names
//! itself (`daq record --dvrk-names`).
//!
//! Every other topic (the F/T, the cameras, `/episode`, `/diagnostics`) and every
//! metadata record is copied as it is; log and publish times are kept. dvrk_ros2-named
//! channels a session already has are left out: they are made again from forceact's, so
//! they are not doubled. The copy is a bag, not a forceact session (no session.json):
//! `host build` reads the original.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use schemas::dvrk_names::{
    command_into, operating_state_into, split_joints_into, DvrkCommand, DvrkKind, DvrkTopic,
};
use schemas::msgs::crtk_msgs::OperatingState;
use schemas::msgs::forceact_msgs::{ArmState, CommandSent};
use schemas::msgs::sensor_msgs::JointState;
use schemas::msgs::std_msgs::Empty;
use schemas::topics;
use schemas::Arm;

/// What `export` wrote.
#[derive(Debug)]
pub struct DvrkExport {
    pub out: PathBuf,
    /// The MCAP files written, in order.
    pub files: Vec<String>,
    /// Messages read, and written (a joint state becomes two).
    pub read: u64,
    pub written: u64,
    /// Messages that did not decode as their topic's type: copied as they are.
    pub undecodable: u64,
    /// MCAP files left out, and why (unfinished: `host recover` them first).
    pub skipped: Vec<(String, String)>,
}

/// One output channel: dvrk_ros2's topic name and ROS 2 type.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
struct Out {
    topic: String,
    schema: String,
}

/// Messages one recorded message becomes.
type Mapped = Vec<(Out, Vec<u8>)>;

/// The arm of a forceact topic, and the rest of its name (`/psm1/measured_js` → PSM1,
/// `measured_js`).
fn namespace(topic: &str) -> Option<(Arm, &str)> {
    for (prefix, arm) in [("/psm1/", Arm::Psm1), ("/psm2/", Arm::Psm2)] {
        if let Some(rest) = topic.strip_prefix(prefix) {
            return Some((arm, rest));
        }
    }
    None
}

fn dvrk(arm: Arm, kind: DvrkKind) -> Out {
    let t = DvrkTopic::new(arm, kind);
    Out {
        topic: t.name(),
        schema: t.schema_name().to_owned(),
    }
}

fn cdr<T: serde::Serialize>(m: &T) -> Result<Vec<u8>> {
    let mut v = Vec::new();
    schemas::cdr::encode(m, &mut v).context("encoding")?;
    Ok(v)
}

/// A command as dvrk_ros2's command topics carry it (positions only, as a client sends).
fn command(arm: Arm, m: &CommandSent) -> Result<Option<Mapped>> {
    let (mut a, mut j) = (JointState::default(), JointState::default());
    Ok(match command_into(m, &mut a, &mut j) {
        Some(DvrkCommand::Hold) => Some(vec![(dvrk(arm, DvrkKind::Hold), cdr(&Empty::default())?)]),
        Some(DvrkCommand::Joints { arm: ka, jaw: kj }) => {
            Some(vec![(dvrk(arm, ka), cdr(&a)?), (dvrk(arm, kj), cdr(&j)?)])
        }
        None => None,
    })
}

/// The dvrk_ros2 messages of one recorded message; `None` when it does not decode as its
/// topic's type (then it is copied as it is, under its own name).
fn map(topic: &str, schema: &str, data: &[u8]) -> Result<Option<Mapped>> {
    if DvrkTopic::from_name(topic).is_some() {
        return Ok(Some(Vec::new())); // recorded by daq --dvrk-names: made again below
    }
    let Some((arm, rest)) = namespace(topic) else {
        return Ok(Some(vec![(
            Out {
                topic: topic.to_owned(),
                schema: schema.to_owned(),
            },
            data.to_vec(),
        )]));
    };
    let joints = |ka: DvrkKind, kj: DvrkKind| -> Result<Option<Mapped>> {
        let Ok(m) = schemas::cdr::decode::<JointState>(data) else {
            return Ok(None);
        };
        let (mut a, mut j) = (JointState::default(), JointState::default());
        if !split_joints_into(&m, &mut a, &mut j) {
            return Ok(None);
        }
        Ok(Some(vec![
            (dvrk(arm, ka), cdr(&a)?),
            (dvrk(arm, kj), cdr(&j)?),
        ]))
    };
    match rest {
        "measured_js" => joints(DvrkKind::MeasuredJs, DvrkKind::JawMeasuredJs),
        "setpoint_js" => joints(DvrkKind::SetpointJs, DvrkKind::JawSetpointJs),
        "operating_state" => {
            let Ok(m) = schemas::cdr::decode::<ArmState>(data) else {
                return Ok(None);
            };
            let mut s = OperatingState::default();
            operating_state_into(&m, &mut s);
            Ok(Some(vec![(dvrk(arm, DvrkKind::OperatingState), cdr(&s)?)]))
        }
        "servo_jp" => match schemas::cdr::decode::<CommandSent>(data) {
            Ok(m) => command(arm, &m),
            Err(_) => Ok(None),
        },
        _ => Ok(Some(vec![(
            Out {
                topic: format!("/{}/{rest}", arm.name()),
                schema: schema.to_owned(),
            },
            data.to_vec(),
        )])),
    }
}

/// Writes the dvrk_ros2-named copy of every finished MCAP file of `dir` into `out` (a new
/// or empty folder), and its rosbag2 `metadata.yaml`.
pub fn export(dir: &Path, out: &Path) -> Result<DvrkExport> {
    if out.exists() && std::fs::read_dir(out)?.next().is_some() {
        bail!("{} is not empty; give a new folder", out.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut rep = DvrkExport {
        out: out.to_owned(),
        files: Vec::new(),
        read: 0,
        written: 0,
        undecodable: 0,
        skipped: Vec::new(),
    };
    rep.skipped = crate::rosbag::finished_mcaps(dir, |name, buf, scan| {
        let tmp = out.join(format!("{name}.tmp"));
        let (read, written, bad) = copy_file(buf, scan, &tmp)?;
        std::fs::rename(&tmp, out.join(name))?;
        rep.read += read;
        rep.written += written;
        rep.undecodable += bad;
        rep.files.push(name.to_owned());
        Ok(None)
    })?;
    if rep.files.is_empty() {
        bail!("{}: no finished MCAP file to export", dir.display());
    }
    crate::rosbag::write_metadata(out, false)?;
    Ok(rep)
}

/// One file: (messages read, written, undecodable).
fn copy_file(buf: &[u8], scan: &crate::read::Scan, to: &Path) -> Result<(u64, u64, u64)> {
    let f = std::fs::File::create(to).with_context(|| format!("cannot create {}", to.display()))?;
    let mut w = mcap::WriteOptions::new()
        .profile(topics::PROFILE)
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .create(BufWriter::new(f))?;
    for (name, metadata) in &scan.metadata {
        w.write_metadata(&mcap::records::Metadata {
            name: name.clone(),
            metadata: metadata.clone(),
        })?;
    }
    let mut chans: BTreeMap<Out, (u16, u32)> = BTreeMap::new();
    let (mut read, mut written, mut bad) = (0, 0, 0);
    for m in mcap::MessageStream::new(buf)? {
        let m = m?;
        read += 1;
        let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
        let msgs = match map(&m.channel.topic, schema, &m.data)? {
            Some(v) => v,
            None => {
                bad += 1;
                vec![(
                    Out {
                        topic: m.channel.topic.clone(),
                        schema: schema.to_owned(),
                    },
                    m.data.to_vec(),
                )]
            }
        };
        for (o, data) in msgs {
            let (id, seq) = match chans.get_mut(&o) {
                Some(c) => c,
                None => {
                    let id = new_channel(&mut w, &o, &m.channel)?;
                    chans.entry(o).or_insert((id, 0))
                }
            };
            *seq += 1;
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: *id,
                    sequence: *seq,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                },
                &data,
            )?;
            written += 1;
        }
    }
    w.finish()?;
    Ok((read, written, bad))
}

/// A channel for `o`: the schema of its type (from forceact's definitions, else the
/// source channel's own), the source channel's metadata (the QoS rosbag2 reads).
fn new_channel<W: std::io::Write + std::io::Seek>(
    w: &mut mcap::Writer<W>,
    o: &Out,
    src: &mcap::Channel,
) -> Result<u16> {
    let (encoding, text): (String, Vec<u8>) = match schemas::ros2msg::schema_text(&o.schema) {
        Some(t) => (topics::SCHEMA_ENCODING.to_owned(), t.into_bytes()),
        None => match &src.schema {
            Some(s) => (s.encoding.clone(), s.data.to_vec()),
            None => (String::new(), Vec::new()),
        },
    };
    let sid = if o.schema.is_empty() {
        0
    } else {
        w.add_schema(&o.schema, &encoding, &text)?
    };
    let metadata = if src.metadata.is_empty() {
        BTreeMap::from([(
            topics::QOS_METADATA_KEY.to_owned(),
            topics::QOS_PROFILES.to_owned(),
        )])
    } else {
        src.metadata.clone()
    };
    Ok(w.add_channel(sid, &o.topic, &src.message_encoding, &metadata)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use schemas::msgs::builtin_interfaces::Time;
    use schemas::msgs::std_msgs::Header;
    use schemas::msgs::RosMessage;
    use schemas::psm::PSM_JOINT_NAMES;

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
    fn joint_states_split_into_arm_and_jaw_under_the_arms_namespace() {
        let data = cdr(&seven()).unwrap();
        let v = map("/psm2/setpoint_js", JointState::TYPE_NAME, &data)
            .unwrap()
            .unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].0.topic, "/PSM2/setpoint_js");
        assert_eq!(v[1].0.topic, "/PSM2/jaw/setpoint_js");
        let arm: JointState = schemas::cdr::decode(&v[0].1).unwrap();
        let jaw: JointState = schemas::cdr::decode(&v[1].1).unwrap();
        assert_eq!(arm.name, &PSM_JOINT_NAMES[..6]);
        assert_eq!(arm.position, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(arm.velocity, [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]);
        assert!(arm.effort.is_empty());
        assert_eq!(jaw.name, ["jaw"]);
        assert_eq!(jaw.position, [6.0]);
        assert_eq!(jaw.header, seven().header);
    }

    #[test]
    fn commands_and_states_take_dvrk_ros2s_types() {
        let c = CommandSent {
            header: seven().header,
            arm: "PSM1".into(),
            command: "move_jp".into(),
            seq: 9,
            position: (0..7).map(f64::from).collect(),
            inference_ns: 0,
            deadline_misses: 0,
        };
        let v = map("/psm1/servo_jp", CommandSent::TYPE_NAME, &cdr(&c).unwrap())
            .unwrap()
            .unwrap();
        let topics: Vec<_> = v.iter().map(|(o, _)| o.topic.as_str()).collect();
        assert_eq!(topics, ["/PSM1/move_jp", "/PSM1/jaw/move_jp"]);
        let hold = CommandSent {
            command: "hold".into(),
            position: Vec::new(),
            ..c
        };
        let v = map(
            "/psm1/servo_jp",
            CommandSent::TYPE_NAME,
            &cdr(&hold).unwrap(),
        )
        .unwrap()
        .unwrap();
        assert_eq!(v[0].0, dvrk(Arm::Psm1, DvrkKind::Hold));
        assert_eq!(v[0].0.schema, "std_msgs/msg/Empty");
        let s = ArmState {
            header: seven().header,
            arm: "PSM1".into(),
            operating_state: "ENABLED".into(),
            is_homed: true,
            is_busy: false,
        };
        let v = map(
            "/psm1/operating_state",
            ArmState::TYPE_NAME,
            &cdr(&s).unwrap(),
        )
        .unwrap()
        .unwrap();
        let o: OperatingState = schemas::cdr::decode(&v[0].1).unwrap();
        assert_eq!(v[0].0, dvrk(Arm::Psm1, DvrkKind::OperatingState));
        assert_eq!(
            (o.state.as_str(), o.is_homed, o.is_busy),
            ("ENABLED", true, false)
        );
    }

    #[test]
    fn other_topics_and_bad_payloads_are_left_as_they_are() {
        let v = map("/ati/wrench", "geometry_msgs/msg/WrenchStamped", b"xyz")
            .unwrap()
            .unwrap();
        assert_eq!(v[0].0.topic, "/ati/wrench");
        assert_eq!(v[0].1, b"xyz");
        let v = map(
            "/psm1/measured_cp",
            "geometry_msgs/msg/PoseStamped",
            b"pose",
        )
        .unwrap()
        .unwrap();
        assert_eq!(v[0].0.topic, "/PSM1/measured_cp");
        assert_eq!(v[0].0.schema, "geometry_msgs/msg/PoseStamped");
        assert_eq!(v[0].1, b"pose");
        assert!(map("/psm1/measured_js", JointState::TYPE_NAME, b"xyz")
            .unwrap()
            .is_none());
        // A channel daq recorded under dvrk_ros2's name is made again, not copied.
        assert_eq!(
            map("/PSM1/jaw/measured_js", JointState::TYPE_NAME, b"xyz").unwrap(),
            Some(Vec::new())
        );
    }
}
