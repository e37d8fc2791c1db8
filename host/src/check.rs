//! `inspect` (what is in a recording) and `validate` (is it what a recording must be).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Result;
use schemas::preprocess::{observations_batch, Arms, PreprocessConfig};
use schemas::recording as rec;
use schemas::Topic;
use serde::Serialize;

use crate::read::{self, Scan};

/// `inspect` as text: a header and a table of channels.
pub fn inspect_text(s: &Scan) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "file:      {} ({} bytes)", s.path.display(), s.size);
    let _ = writeln!(
        o,
        "profile:   {}   library: {}",
        if s.profile.is_empty() {
            "-"
        } else {
            &s.profile
        },
        s.library
    );
    let _ = writeln!(
        o,
        "state:     {}{}",
        if s.finished {
            "finished"
        } else {
            "UNFINISHED (no footer; try `host recover`)"
        },
        s.error
            .as_ref()
            .map(|e| format!("; {e}"))
            .unwrap_or_default()
    );
    let _ = writeln!(
        o,
        "duration:  {:.3} s   chunks: {}   attachments: {}",
        s.duration_s(),
        s.chunks,
        s.attachments
    );
    let _ = writeln!(o);
    let _ = writeln!(
        o,
        "{:<32} {:<36} {:>8} {:>9} {:>11} {:>6} {:>7} {:>10}",
        "topic", "type", "count", "rate Hz", "max gap ms", "gaps", "drops", "bytes"
    );
    for c in s.channels.values() {
        let drops = s
            .meta(rec::META_EPISODE, &format!("dropped:{}", c.topic))
            .unwrap_or("0");
        let _ = writeln!(
            o,
            "{:<32} {:<36} {:>8} {:>9.2} {:>11.2} {:>6} {:>7} {:>10}",
            c.topic,
            c.schema,
            c.count,
            c.rate_hz,
            c.max_gap_ns as f64 * 1e-6,
            c.gaps,
            drops,
            c.bytes
        );
    }
    if !s.metadata.is_empty() {
        let _ = writeln!(o, "\nmetadata:");
        for (name, kv) in &s.metadata {
            let _ = writeln!(o, "  {name}");
            for (k, v) in kv {
                let v = if v.len() > 60 {
                    format!("{}… ({} bytes)", &v[..v.floor_char_boundary(57)], v.len())
                } else {
                    v.clone()
                };
                let _ = writeln!(o, "    {k} = {v}");
            }
        }
    }
    o
}

/// Expected nominal rates and tolerances of `validate`.
#[derive(Clone, Debug)]
pub struct Expect {
    /// F/T rate range, Hz.
    pub ft_hz: (f64, f64),
    pub joint_hz: f64,
    pub camera_hz: f64,
    /// Allowed relative deviation of joint and camera rates.
    pub rate_tolerance: f64,
    /// Largest gap, in nominal periods.
    pub max_gap_periods: f64,
    pub stereo_tolerance_ns: u64,
    /// Smallest share of left frames with a right partner.
    pub min_paired: f64,
    /// Unlabelled episodes are errors (not warnings).
    pub require_label: bool,
    /// How late a required stream may begin after the episode's start, and how early
    /// it may end before its stop, s.
    pub coverage_slack_s: f64,
    /// Largest share of a stream's samples the device may have lost (daq's
    /// `device_lost:<topic>` against what arrived) before the episode fails; any loss
    /// at all is a warning.
    pub max_device_loss: f64,
}

impl Default for Expect {
    fn default() -> Self {
        Expect {
            ft_hz: (100.0, 7500.0),
            joint_hz: 100.0,
            camera_hz: 30.0,
            rate_tolerance: 0.2,
            max_gap_periods: 10.0,
            stereo_tolerance_ns: 10_000_000,
            min_paired: 0.95,
            require_label: false,
            coverage_slack_s: 0.5,
            max_device_loss: 0.02,
        }
    }
}

/// Findings about one file (or a session).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Findings {
    pub path: PathBuf,
    pub errors: Vec<String>,
    pub warnings: Vec<String>,
}

/// Validates one recording.
pub fn validate_file(path: &Path, ex: &Expect, index_label: Option<rec::Label>) -> Findings {
    let mut f = Findings {
        path: path.to_owned(),
        ..Findings::default()
    };
    // Coverage and stereo pairing need the frames' times, not their bytes.
    let mut st = read::Streams {
        images: read::Images::TimesOnly,
        ..read::Streams::default()
    };
    let s = match read::scan_file(path, Some(&mut st)) {
        Ok(s) => s,
        Err(e) => {
            // Through anyhow, so that the cause (the OS error) is printed too.
            f.errors.push(format!("{:#}", anyhow::Error::from(e)));
            return f;
        }
    };
    if let Some(e) = &s.error {
        f.errors.push(e.clone());
        if s.channels.is_empty() {
            return f;
        }
    }
    if !s.finished {
        f.errors.push(
            "unfinished: the file does not end in a valid footer (run `host recover`)".into(),
        );
    }
    if s.profile != schemas::topics::PROFILE {
        f.warnings.push(format!(
            "profile is {:?}, expected {:?}",
            s.profile,
            schemas::topics::PROFILE
        ));
    }
    check_streams(&mut f, &s, ex);
    f.errors
        .extend(coverage_errors(&s, &st, ex.coverage_slack_s));
    check_channels(&mut f, &s);
    check_metadata(&mut f, &s);
    check_device_loss(&mut f, &s, ex.max_device_loss);
    check_label(&mut f, &s, &st, ex, index_label);
    check_pairing(&mut f, &st, ex);
    f
}

/// The arms of the rig that recorded `s`: the `[[psm]]` tables of the rig file daq keeps
/// in the file (`forceact.rig`). A rig with one PSM records no topic of the other arm,
/// which is then not required. Both when the file does not say (another writer's, or a
/// rig file that cannot be read back).
pub fn rig_arms(s: &Scan) -> Arms {
    let Some(text) = s
        .metadata
        .get(rec::META_RIG)
        .and_then(|m| m.get(rec::KEY_RIG_TOML))
    else {
        return Arms::Both;
    };
    let Ok(rig) = text.parse::<toml::Table>() else {
        return Arms::Both;
    };
    let arms: Vec<&str> = rig
        .get("psm")
        .and_then(|p| p.as_array())
        .map(|a| a.iter().filter_map(|t| t.get("arm")?.as_str()).collect())
        .unwrap_or_default();
    match arms[..] {
        ["PSM1"] => Arms::Psm1,
        ["PSM2"] => Arms::Psm2,
        _ => Arms::Both,
    }
}

/// Every stream a dataset needs is there, at its rate, without long gaps.
fn check_streams(f: &mut Findings, s: &Scan, ex: &Expect) {
    let arms = rig_arms(s);
    let need: [(&str, &[Topic], (f64, f64)); 5] = [
        ("F/T", &[Topic::AtiWrench], ex.ft_hz),
        (
            "PSM1",
            &[Topic::Psm1MeasuredJs],
            band(ex.joint_hz, ex.rate_tolerance),
        ),
        (
            "PSM2",
            &[Topic::Psm2MeasuredJs],
            band(ex.joint_hz, ex.rate_tolerance),
        ),
        (
            "left camera",
            &[Topic::CameraLeftCompressed, Topic::CameraLeftRaw],
            band(ex.camera_hz, ex.rate_tolerance),
        ),
        (
            "right camera",
            &[Topic::CameraRightCompressed, Topic::CameraRightRaw],
            band(ex.camera_hz, ex.rate_tolerance),
        ),
    ];
    for (what, topics, (lo, hi)) in need {
        let arm_of_rig = match topics[0] {
            Topic::Psm1MeasuredJs => arms.has(0),
            Topic::Psm2MeasuredJs => arms.has(1),
            _ => true,
        };
        if !arm_of_rig {
            continue; // a one-PSM rig: the other arm was never there
        }
        // Either topic of a camera may carry it (a writer may register both).
        let present: Vec<_> = topics.iter().filter_map(|t| s.channel(*t)).collect();
        let Some(c) = present.iter().copied().find(|c| c.count > 0) else {
            f.errors.push(format!(
                "missing stream: {what} ({}){}",
                topics
                    .iter()
                    .map(|t| t.name())
                    .collect::<Vec<_>>()
                    .join(" or "),
                if !present.is_empty() {
                    ": the channel has no messages"
                } else {
                    ""
                }
            ));
            continue;
        };
        if c.count < 2 {
            f.errors.push(format!(
                "{}: {} messages, too few for a rate",
                c.topic, c.count
            ));
            continue;
        }
        if c.rate_hz < lo || c.rate_hz > hi {
            f.errors.push(format!(
                "{}: rate {:.2} Hz outside [{lo:.1}, {hi:.1}] Hz",
                c.topic, c.rate_hz
            ));
        }
        let period_ns = 1e9 / c.rate_hz.max(1e-9);
        if c.max_gap_ns as f64 > ex.max_gap_periods * period_ns {
            f.warnings.push(format!(
                "{}: gap of {:.1} ms ({:.0} periods)",
                c.topic,
                c.max_gap_ns as f64 * 1e-6,
                c.max_gap_ns as f64 / period_ns
            ));
        }
    }
}

/// Every required stream covers the episode, from its start event (else the file's
/// first message) to its stop event (else the last message): a camera that stopped at
/// 4 s of an 18 s episode has a good rate over its own span and must not pass.
/// `host build` refuses an episode with any of these errors.
pub fn coverage_errors(s: &Scan, st: &read::Streams, slack_s: f64) -> Vec<String> {
    let mut errors = Vec::new();
    let event = |w: &str| st.events.iter().find(|e| e.1 == w).map(|e| e.0);
    let stop_event = st.events.iter().rev().find(|e| e.1 == "stop").map(|e| e.0);
    let (Some(start), Some(stop)) = (event("start").or(s.start_ns), stop_event.or(s.end_ns)) else {
        return errors;
    };
    if stop <= start {
        return errors;
    }
    let slack = (slack_s * 1e9) as u64;
    let span_s = (stop - start) as f64 * 1e-9;
    let arms = rig_arms(s);
    for topics in REQUIRED {
        match topics[0] {
            Topic::Psm1MeasuredJs if !arms.has(0) => continue,
            Topic::Psm2MeasuredJs if !arms.has(1) => continue,
            _ => {}
        }
        // A missing stream is check_streams' error.
        let Some(c) = topics
            .iter()
            .find_map(|t| s.channel(*t))
            .filter(|c| c.count > 0)
        else {
            continue;
        };
        let (Some(first), Some(last)) = (c.first_ns, c.last_ns) else {
            continue;
        };
        let (late, early) = (first.saturating_sub(start), stop.saturating_sub(last));
        if late > slack || early > slack {
            errors.push(format!(
                "{}: covers {:.2}-{:.2} s of the {span_s:.2} s episode (allowed: {:.2} s \
                 late or early); the stream began late or stopped",
                c.topic,
                late as f64 * 1e-9,
                (last.min(stop).saturating_sub(start)) as f64 * 1e-9,
                slack_s
            ));
        }
    }
    errors
}

/// The streams a training episode needs (either camera encoding).
const REQUIRED: [&[Topic]; 5] = [
    &[Topic::AtiWrench],
    &[Topic::Psm1MeasuredJs],
    &[Topic::Psm2MeasuredJs],
    &[Topic::CameraLeftCompressed, Topic::CameraLeftRaw],
    &[Topic::CameraRightCompressed, Topic::CameraRightRaw],
];

/// No channel goes back in time, stamps its messages off their log time, or holds
/// messages that do not decode.
fn check_channels(f: &mut Findings, s: &Scan) {
    for c in s.channels.values() {
        if c.non_monotonic > 0 {
            f.errors.push(format!(
                "{}: log_time goes backwards {} times",
                c.topic, c.non_monotonic
            ));
        }
        if c.stamp_mismatch > 0 {
            f.warnings.push(format!(
                "{}: header stamp differs from log_time in {} messages",
                c.topic, c.stamp_mismatch
            ));
        }
        if c.decode_errors > 0 {
            f.errors.push(format!(
                "{}: {} messages do not decode as {}",
                c.topic, c.decode_errors, c.schema
            ));
        }
    }
}

/// The episode events and the metadata records, and the recorder's drops.
fn check_metadata(f: &mut Findings, s: &Scan) {
    if s.channel(Topic::Episode).is_none() {
        f.warnings.push("no /episode events".into());
    }
    if !s.metadata.contains_key(rec::META_SESSION) {
        f.warnings
            .push(format!("no {} metadata record", rec::META_SESSION));
    }
    match s.meta(rec::META_EPISODE, rec::KEY_ENDED_BY) {
        None => {}
        Some(e) => match rec::EndedBy::parse(e) {
            Some(rec::EndedBy::Operator) => {}
            Some(by) => f.warnings.push(format!(
                "the recorder ended this episode itself ({}): it is cut short there",
                by.as_str()
            )),
            None => f
                .errors
                .push(format!("ended_by {e:?} is not a known cause")),
        },
    }
    if let Some(m) = s.metadata.get(rec::META_EPISODE) {
        for (k, v) in m {
            if let Some(topic) = k.strip_prefix("dropped:") {
                if v.parse::<u64>().unwrap_or(0) > 0 {
                    f.warnings
                        .push(format!("{topic}: the recorder dropped {v} samples"));
                }
            }
        }
    }
}

/// What daq counted as sent by a device and never received, against what arrived.
fn check_device_loss(f: &mut Findings, s: &Scan, max_share: f64) {
    let (errors, warnings) = device_loss(s, max_share);
    f.errors.extend(errors);
    f.warnings.extend(warnings);
    f.warnings.extend(refused(s));
}

/// Messages of `topic`, or of the image topic under a camera's eye (`/camera/left`).
fn received(s: &Scan, topic: &str) -> u64 {
    s.channels
        .values()
        .find(|c| {
            c.topic == topic
                || c.topic
                    .strip_prefix(topic)
                    .is_some_and(|rest| rest.starts_with('/'))
        })
        .map_or(0, |c| c.count)
}

/// What daq counted and dropped during the episode (`duplicates:` and `foreign:`
/// metadata), and the frames a camera's clock skipped (`skipped:`; a camera slower
/// than its rate also fails the rate check): warnings, worth seeing.
fn refused(s: &Scan) -> Vec<String> {
    let Some(m) = s.metadata.get(rec::META_EPISODE) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for (k, v) in m {
        let n = v.parse::<u64>().unwrap_or(0);
        if n == 0 {
            continue;
        }
        if let Some(topic) = k.strip_prefix("duplicates:") {
            out.push(format!("{topic}: {n} duplicated samples dropped by daq"));
        } else if let Some(topic) = k.strip_prefix("foreign:") {
            out.push(format!(
                "{topic}: {n} datagrams from another sender than the device dropped by daq"
            ));
        } else if let Some(topic) = k.strip_prefix("skipped:") {
            let got = received(s, topic);
            out.push(format!(
                "{topic}: the camera's clock skipped {n} frames ({:.1} % of the {} it \
                 should have sent)",
                n as f64 * 100.0 / (n + got).max(1) as f64,
                n + got
            ));
        }
    }
    out
}

/// Streams whose device lost more than `max_share` of what it sent (errors), and the
/// smaller losses (warnings), from the episode's `device_lost:` metadata.
pub fn device_loss(s: &Scan, max_share: f64) -> (Vec<String>, Vec<String>) {
    let (mut errors, mut warnings) = (Vec::new(), Vec::new());
    let Some(m) = s.metadata.get(rec::META_EPISODE) else {
        return (errors, warnings);
    };
    for (k, v) in m {
        let Some(topic) = k.strip_prefix("device_lost:") else {
            continue;
        };
        let lost = v.parse::<u64>().unwrap_or(0);
        if lost == 0 {
            continue;
        }
        let got = received(s, topic);
        let share = lost as f64 / (lost + got) as f64;
        let line = format!(
            "{topic}: the device lost {lost} samples ({:.2} % of what it sent)",
            share * 100.0
        );
        if share > max_share {
            errors.push(format!("{line}, more than {:.1} %", max_share * 100.0));
        } else {
            warnings.push(line);
        }
    }
    (errors, warnings)
}

/// The episode's label: present, a label, the same as in session.json.
fn check_label(
    f: &mut Findings,
    s: &Scan,
    st: &read::Streams,
    ex: &Expect,
    index_label: Option<rec::Label>,
) {
    let label = read::label_of(s, Some(st));
    match s.meta(rec::META_EPISODE, rec::KEY_LABEL) {
        Some(l) if rec::Label::parse(l).is_none() => {
            f.errors.push(format!("label {l:?} is not a label"))
        }
        None => f.warnings.push(format!(
            "no {} metadata record with a label",
            rec::META_EPISODE
        )),
        _ => {}
    }
    if let Some(il) = index_label {
        if il != label {
            f.errors.push(format!(
                "label in session.json ({}) differs from the file's ({})",
                il.as_str(),
                label.as_str()
            ));
        }
    }
    if label == rec::Label::Unlabelled {
        let m = "episode is unlabelled".to_string();
        if ex.require_label {
            f.errors.push(m);
        } else {
            f.warnings.push(m);
        }
    }
}

/// Enough left frames have a right frame within the tolerance.
fn check_pairing(f: &mut Findings, st: &read::Streams, ex: &Expect) {
    if !st.input.left.is_empty() && !st.input.right.is_empty() {
        let cfg = PreprocessConfig {
            stereo_tolerance_ns: ex.stereo_tolerance_ns,
            ..PreprocessConfig::default()
        };
        let (_, stats) = observations_batch(&st.input, &cfg);
        let considered = stats.left_frames - stats.warmup;
        if considered > 0 {
            let share = 1.0 - stats.unpaired as f64 / considered as f64;
            if share < ex.min_paired {
                f.errors.push(format!(
                    "stereo pairing: {} of {} left frames have no right frame within {:.1} ms",
                    stats.unpaired,
                    considered,
                    ex.stereo_tolerance_ns as f64 * 1e-6
                ));
            } else if stats.unpaired > 0 {
                f.warnings.push(format!(
                    "stereo pairing: {} of {considered} left frames unpaired",
                    stats.unpaired
                ));
            }
        }
    }
}

fn band(nominal: f64, tol: f64) -> (f64, f64) {
    (nominal * (1.0 - tol), nominal * (1.0 + tol))
}

/// Validates files and folders. A session folder's `session.json` is checked too: every
/// listed file exists and every file is listed.
pub fn validate_paths(inputs: &[PathBuf], ex: &Expect) -> Result<Vec<Findings>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let idx = p.join(rec::SESSION_INDEX);
            if idx.exists() {
                let mut f = Findings {
                    path: idx.clone(),
                    ..Findings::default()
                };
                match std::fs::read(&idx)
                    .map_err(anyhow::Error::from)
                    .and_then(|b| Ok(serde_json::from_slice::<rec::SessionIndex>(&b)?))
                {
                    Ok(si) => {
                        for ep in &si.episodes {
                            if !p.join(&ep.file).exists() {
                                f.errors.push(format!(
                                    "episode {} lists {}, which does not exist",
                                    ep.episode, ep.file
                                ));
                            }
                        }
                        if let Ok(rd) = std::fs::read_dir(p) {
                            let mut names: Vec<String> = rd
                                .filter_map(|e| e.ok())
                                .map(|e| e.file_name().to_string_lossy().into_owned())
                                .filter(|n| n.ends_with(".mcap"))
                                .collect();
                            names.sort();
                            for n in names {
                                if !si.episodes.iter().any(|e| e.file == n) {
                                    f.warnings.push(format!("{n} is not in session.json"));
                                }
                            }
                        }
                    }
                    Err(e) => f.errors.push(format!("not a session index: {e:#}")),
                }
                out.push(f);
            }
        }
    }
    for found in read::discover(inputs)? {
        out.push(validate_file(&found.path, ex, found.index_label));
    }
    Ok(out)
}
