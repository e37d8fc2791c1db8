//! Conventions of a forceact recording, shared by the writer (`daq`) and the readers
//! (`host`, `policy`): file names, MCAP metadata records and the session index.
//!
//! A session is a folder `<root>/<session>/` holding one MCAP per episode,
//! `<session>_ep<NNNN>.mcap`, and `session.json` ([`SessionIndex`]). Each MCAP uses the
//! `ros2` profile (see [`crate::topics`]); message `log_time` and `publish_time` and the
//! message header stamps are the arrival stamp mapped to wall time with the session's
//! [`crate::clock::WallOffset`], which is recorded in [`META_SESSION`].

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Name of the session index file in a session folder.
pub const SESSION_INDEX: &str = "session.json";

/// File name of episode `episode` of `session`.
pub fn episode_file_name(session: &str, episode: u32) -> String {
    format!("{session}_ep{episode:04}.mcap")
}

/// MCAP metadata record: who, what and when. Keys: [`KEY_SESSION`], [`KEY_EPISODE`],
/// [`KEY_OPERATOR`], [`KEY_TISSUE`], [`KEY_SOFTWARE_VERSION`],
/// [`KEY_CLOCK_OFFSET_NS`], [`KEY_CLOCK_UNCERTAINTY_NS`], [`KEY_CLOCK_SOURCE`].
pub const META_SESSION: &str = "forceact.session";
/// MCAP metadata record: the rig file as loaded (key [`KEY_RIG_TOML`]).
pub const META_RIG: &str = "forceact.rig";
/// MCAP metadata record: the F/T calibration in use. Keys: [`KEY_CPF`], [`KEY_CPT`],
/// [`KEY_FORCE_UNITS`], [`KEY_TORQUE_UNITS`], [`KEY_CALIBRATION_SOURCE`].
pub const META_CALIBRATION: &str = "forceact.calibration";
/// MCAP metadata record written when the episode ends: [`KEY_LABEL`],
/// [`KEY_START_NS`], [`KEY_STOP_NS`] (wall ns), per-topic drop counts as
/// `dropped:<topic>` (the recorder fell behind) and `device_lost:<topic>` (the device
/// sent it, daq never received it).
pub const META_EPISODE: &str = "forceact.episode";
/// MCAP metadata record of an episode on a simulated rig: the world it was recorded in
/// ([`crate::sim_api::EpisodeSpec`]). Keys: [`KEY_SEED`], [`KEY_MATERIAL`],
/// [`KEY_RANGES`] (the [`crate::sim_api::Ranges`] as JSON).
pub const META_WORLD: &str = "forceact.world";

pub const KEY_SESSION: &str = "session";
pub const KEY_EPISODE: &str = "episode";
pub const KEY_OPERATOR: &str = "operator";
pub const KEY_TISSUE: &str = "tissue";
pub const KEY_SOFTWARE_VERSION: &str = "software_version";
pub const KEY_CLOCK_OFFSET_NS: &str = "clock_offset_ns";
pub const KEY_CLOCK_UNCERTAINTY_NS: &str = "clock_uncertainty_ns";
/// Value: `CLOCK_MONOTONIC+offset`.
pub const KEY_CLOCK_SOURCE: &str = "clock_source";
pub const KEY_RIG_TOML: &str = "rig_toml";
pub const KEY_CPF: &str = "counts_per_force";
pub const KEY_CPT: &str = "counts_per_torque";
pub const KEY_FORCE_UNITS: &str = "force_units";
pub const KEY_TORQUE_UNITS: &str = "torque_units";
/// Value: `netftapi2.xml`, `rig file`, `can`, `serial`.
pub const KEY_CALIBRATION_SOURCE: &str = "source";
pub const KEY_LABEL: &str = "label";
/// `forceact.episode` key: what ended the episode ([`EndedBy`]).
pub const KEY_ENDED_BY: &str = "ended_by";
pub const KEY_START_NS: &str = "start_ns";
pub const KEY_STOP_NS: &str = "stop_ns";
pub const KEY_SEED: &str = "seed";
pub const KEY_MATERIAL: &str = "material";
pub const KEY_RANGES: &str = "ranges";
/// In [`META_EPISODE`] on a simulated rig: the judge's [`crate::sim_api::Outcome`] as JSON.
pub const KEY_OUTCOME: &str = "outcome";

/// How an episode was labelled by the operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    Success,
    Failure,
    /// Stopped but not (yet) labelled.
    #[default]
    Unlabelled,
    /// Thrown away by the operator; the file is kept but marked so.
    Discarded,
}

/// What ended an episode. Only an operator's (or a script's) stop leaves a whole
/// episode; the others cut it short where the recorder had to stop writing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndedBy {
    /// `stop`, `discard`, a label, `quit`, a signal, or the end of `--duration`.
    #[default]
    Operator,
    /// Free space fell under `recorder.min_free_mib`.
    LowDisk,
    /// The file could not be written (the disk filled, an I/O error).
    WriteError,
}

impl EndedBy {
    pub fn as_str(self) -> &'static str {
        match self {
            EndedBy::Operator => "operator",
            EndedBy::LowDisk => "low_disk",
            EndedBy::WriteError => "write_error",
        }
    }

    pub fn parse(s: &str) -> Option<EndedBy> {
        [EndedBy::Operator, EndedBy::LowDisk, EndedBy::WriteError]
            .into_iter()
            .find(|e| e.as_str() == s)
    }
}

impl Label {
    pub fn as_str(self) -> &'static str {
        match self {
            Label::Success => "success",
            Label::Failure => "failure",
            Label::Unlabelled => "unlabelled",
            Label::Discarded => "discarded",
        }
    }

    pub fn parse(s: &str) -> Option<Label> {
        match s {
            "success" => Some(Label::Success),
            "failure" => Some(Label::Failure),
            "unlabelled" => Some(Label::Unlabelled),
            "discarded" => Some(Label::Discarded),
            _ => None,
        }
    }
}

/// One episode in a [`SessionIndex`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    pub episode: u32,
    /// File name relative to the session folder.
    pub file: String,
    pub label: Label,
    /// Wall-clock nanoseconds (mapped monotonic) of the start and stop events.
    pub start_ns: u64,
    pub stop_ns: u64,
    pub duration_s: f64,
    /// Messages written per topic name.
    pub messages: BTreeMap<String, u64>,
    /// Wall-clock nanoseconds of the file's first and last message (log_time); samples
    /// drained after the stop event may come a little after `stop_ns`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_span_ns: Option<[u64; 2]>,
    /// Samples the recorder lost per topic name (it fell behind a ring).
    #[serde(default)]
    pub dropped: BTreeMap<String, u64>,
    /// Samples the device sent that never reached daq, per topic name (sequence gaps of
    /// the F/T, `Timestamp` gaps of the arms' `measured_js`).
    #[serde(default)]
    pub device_lost: BTreeMap<String, u64>,
    /// Per stream: how much of the episode it covered, and what daq refused from it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub streams: BTreeMap<String, StreamHealth>,
    /// What ended it: anything but the operator cut it short.
    #[serde(default)]
    pub ended_by: EndedBy,
    /// The simulated rig's judge at the stop: how far the attempt got.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<crate::sim_api::Outcome>,
}

/// One stream over one episode, beside its `messages`, `dropped` and `device_lost`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StreamHealth {
    /// Seconds from the episode's start to its first and last sample; `None` if none
    /// arrived. A stream that stopped early shows it here.
    pub first_s: Option<f64>,
    pub last_s: Option<f64>,
    /// The same measurement received again (same sequence number or `Timestamp`),
    /// dropped and not stored.
    #[serde(default)]
    pub duplicates: u64,
    /// Datagrams from another sender than the pinned device, dropped.
    #[serde(default)]
    pub foreign: u64,
    /// Frames a camera should have sent at its nominal rate by its own clock and did
    /// not (dropped by the grabber or the network, or a source slower than its rate): a
    /// camera has no sequence number for `device_lost` to count.
    #[serde(default)]
    pub skipped: u64,
}

/// `session.json`: what a session holds, rewritten (atomically) after every episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionIndex {
    pub session: String,
    pub operator: String,
    pub tissue: String,
    pub software_version: String,
    /// Wall-clock nanoseconds at session start.
    pub created_ns: u64,
    pub episodes: Vec<EpisodeEntry>,
    /// Log writes daq lost so far (stderr or daq.log unwritable); the recording goes on.
    #[serde(default)]
    pub log_lines_dropped: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_labels() {
        assert_eq!(episode_file_name("s1", 7), "s1_ep0007.mcap");
        for l in [
            Label::Success,
            Label::Failure,
            Label::Unlabelled,
            Label::Discarded,
        ] {
            assert_eq!(Label::parse(l.as_str()), Some(l));
            assert_eq!(
                serde_json::to_string(&l).unwrap(),
                format!("\"{}\"", l.as_str())
            );
        }
        assert_eq!(Label::parse("ok"), None);
    }
}
