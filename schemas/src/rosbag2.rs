//! rosbag2's `metadata.yaml` for a folder of recordings, so that `ros2 bag info`,
//! `ros2 bag play` and other rosbag2 readers open a daq session folder as one bag, its
//! episode files being the bag's splits in time order.
//!
//! Written as metadata version 5, the newest that Humble's rosbag2 reads; every later
//! rosbag2 and the `rosbags` reader read it too (`rosbag2_storage/src/rosbag2_storage/
//! metadata_io.cpp` decodes each key from the version that introduced it). The keys
//! are version 5's: no `custom_data` (6), `ros_distro` (8) or `type_description_hash`
//! (7+), which Humble would reject; QoS as the YAML string of [`QOS_PROFILES`].
//! daq writes it after every episode ([`BagFile::from_entry`]); `host rosbag` writes it
//! from the files themselves (after `host recover`, or for older sessions).

use std::collections::BTreeMap;

use thiserror::Error;

use crate::recording::EpisodeEntry;
use crate::topics::{Topic, MESSAGE_ENCODING, QOS_PROFILES};

/// The file rosbag2 looks for in a bag folder.
pub const METADATA_FILE: &str = "metadata.yaml";
/// The metadata version written.
pub const VERSION: u32 = 5;
/// The first line of every `metadata.yaml` forceact writes (a YAML comment): lets a tool
/// tell its own file, which it may replace, from one a ROS recorder wrote.
pub const MARKER: &str = "# rosbag2 metadata written by forceact";

#[derive(Debug, Error, PartialEq)]
pub enum Rosbag2Error {
    #[error("topic {topic} is {first} in one file and {second} in another: not one bag")]
    TypeConflict {
        topic: String,
        first: String,
        second: String,
    },
    #[error("no recordings: a bag needs at least one file")]
    Empty,
}

/// One storage file of the bag.
#[derive(Clone, Debug, PartialEq)]
pub struct BagFile {
    /// Relative to the bag folder.
    pub path: String,
    /// Wall-clock nanoseconds (ROS time) of its first message, and its span.
    pub start_ns: u64,
    pub duration_ns: u64,
    /// Per topic: its ROS 2 type and how many messages the file holds.
    pub topics: BTreeMap<String, (String, u64)>,
}

impl BagFile {
    /// From daq's index entry of a closed episode: its topics are forceact's own and the
    /// dvrk_ros2-named ones daq may record beside them (their types from the topic
    /// tables; a name outside them is left out) and its span is its
    /// messages' (an older index without it: the start and stop events').
    pub fn from_entry(e: &EpisodeEntry) -> BagFile {
        let topics = e
            .messages
            .iter()
            .filter(|(_, n)| **n > 0)
            .filter_map(|(name, &n)| {
                let schema = Topic::from_name(name).map(Topic::schema_name).or_else(|| {
                    crate::dvrk_names::DvrkTopic::from_name(name).map(|t| t.schema_name())
                });
                schema.map(|s| (name.clone(), (s.to_owned(), n)))
            })
            .collect();
        let [start, end] = e.log_span_ns.unwrap_or([e.start_ns, e.stop_ns]);
        BagFile {
            path: e.file.clone(),
            start_ns: start,
            duration_ns: end.saturating_sub(start),
            topics,
        }
    }

    fn message_count(&self) -> u64 {
        self.topics.values().map(|(_, n)| n).sum()
    }
}

/// `metadata.yaml` for `files` (any order: they are listed by start time).
pub fn metadata_yaml(files: &[BagFile]) -> Result<String, Rosbag2Error> {
    if files.is_empty() {
        return Err(Rosbag2Error::Empty);
    }
    let mut files: Vec<&BagFile> = files.iter().collect();
    files.sort_by(|a, b| (a.start_ns, &a.path).cmp(&(b.start_ns, &b.path)));
    let mut topics: BTreeMap<&str, (&str, u64)> = BTreeMap::new();
    for f in &files {
        for (name, (ty, n)) in &f.topics {
            let e = topics.entry(name.as_str()).or_insert((ty.as_str(), 0));
            if e.0 != ty.as_str() {
                return Err(Rosbag2Error::TypeConflict {
                    topic: name.clone(),
                    first: e.0.to_owned(),
                    second: ty.clone(),
                });
            }
            e.1 += n;
        }
    }
    let start = files.iter().map(|f| f.start_ns).min().unwrap_or(0);
    let end = files
        .iter()
        .map(|f| f.start_ns + f.duration_ns)
        .max()
        .unwrap_or(start);
    let total: u64 = files.iter().map(|f| f.message_count()).sum();

    let mut y = String::new();
    let mut line = |indent: usize, text: &str| {
        y.push_str(&" ".repeat(indent));
        y.push_str(text);
        y.push('\n');
    };
    line(0, MARKER);
    line(0, "rosbag2_bagfile_information:");
    line(2, &format!("version: {VERSION}"));
    line(2, "storage_identifier: mcap");
    line(2, "duration:");
    line(4, &format!("nanoseconds: {}", end - start));
    line(2, "starting_time:");
    line(4, &format!("nanoseconds_since_epoch: {start}"));
    line(2, &format!("message_count: {total}"));
    line(2, "topics_with_message_count:");
    for (name, (ty, n)) in &topics {
        line(4, "- topic_metadata:");
        line(8, &format!("name: {}", quoted(name)));
        line(8, &format!("type: {}", quoted(ty)));
        line(8, &format!("serialization_format: {MESSAGE_ENCODING}"));
        line(
            8,
            &format!("offered_qos_profiles: {}", quoted(QOS_PROFILES)),
        );
        line(6, &format!("message_count: {n}"));
    }
    line(2, "compression_format: \"\"");
    line(2, "compression_mode: \"\"");
    line(2, "relative_file_paths:");
    for f in &files {
        line(4, &format!("- {}", quoted(&f.path)));
    }
    line(2, "files:");
    for f in &files {
        line(4, &format!("- path: {}", quoted(&f.path)));
        line(6, "starting_time:");
        line(8, &format!("nanoseconds_since_epoch: {}", f.start_ns));
        line(6, "duration:");
        line(8, &format!("nanoseconds: {}", f.duration_ns));
        line(6, &format!("message_count: {}", f.message_count()));
    }
    Ok(y)
}

/// A YAML double-quoted scalar: JSON's string escapes are a subset of YAML's.
fn quoted(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(path: &str, start_ns: u64, topics: &[(&str, &str, u64)]) -> BagFile {
        BagFile {
            path: path.into(),
            start_ns,
            duration_ns: 1_000,
            topics: topics
                .iter()
                .map(|(n, t, c)| (n.to_string(), (t.to_string(), *c)))
                .collect(),
        }
    }

    #[test]
    fn files_are_listed_by_start_and_topics_summed() {
        let js = "sensor_msgs/msg/JointState";
        let y = metadata_yaml(&[
            file("s_ep0001.mcap", 5_000, &[("/psm1/measured_js", js, 7)]),
            file("s_ep0000.mcap", 2_000, &[("/psm1/measured_js", js, 3)]),
        ])
        .unwrap();
        assert!(y.starts_with(MARKER));
        assert!(y.contains("\n  message_count: 10\n"), "{y}");
        assert!(y.contains("      message_count: 10\n"), "{y}");
        assert!(y.contains("nanoseconds: 4000\n"), "{y}"); // 2000 .. 6000
        let first = y.find("- \"s_ep0000.mcap\"").unwrap();
        let second = y.find("- \"s_ep0001.mcap\"").unwrap();
        assert!(first < second);
        assert!(!y.contains("type_description_hash") && !y.contains("custom_data"));
    }

    #[test]
    fn a_topic_of_two_types_is_refused_and_no_files_is_an_error() {
        let e = metadata_yaml(&[
            file("a.mcap", 0, &[("/x", "std_msgs/msg/String", 1)]),
            file("b.mcap", 9, &[("/x", "std_msgs/msg/Int32", 1)]),
        ])
        .unwrap_err();
        assert!(matches!(e, Rosbag2Error::TypeConflict { .. }), "{e}");
        assert_eq!(metadata_yaml(&[]), Err(Rosbag2Error::Empty));
    }

    #[test]
    fn the_qos_string_keeps_its_lines_escaped() {
        let q = quoted(QOS_PROFILES);
        assert!(q.starts_with("\"- history: 1\\n  depth: 10"), "{q}");
        assert!(!q.contains('\n'));
    }
}
