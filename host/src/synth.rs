//! Synthetic recordings whose every value is a known function of time, written with the
//! `mcap` crate through the schemas types exactly as the recorder writes them (`ros2`
//! profile, cdr messages, `log_time` = header stamp). For tests of `host` and `policy`.
//!
//! Times: `tau` is seconds since the episode start `t0_ns`. Stream `s` has its `i`-th
//! sample at `t0_ns + offset_s + i * period_s` (integer nanoseconds, see [`SynthSpec`]).

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use anyhow::{Context, Result};
use schemas::msgs::builtin_interfaces::Time;
use schemas::msgs::forceact_msgs::EpisodeEvent;
use schemas::msgs::geometry_msgs::{Vector3, Wrench, WrenchStamped};
use schemas::msgs::sensor_msgs::{CompressedImage, Image, JointState};
use schemas::msgs::std_msgs::Header;
use schemas::recording::{self as rec, EpisodeEntry, Label, SessionIndex};
use schemas::{Topic, PSM_JOINT_NAMES};

/// What to write.
#[derive(Clone, Debug)]
pub struct SynthSpec {
    pub session: String,
    pub episode: u32,
    /// Wall ns of the episode start (first F/T sample).
    pub t0_ns: u64,
    pub duration_s: f64,
    pub ft_period_ns: u64,
    pub joint_period_ns: u64,
    pub camera_period_ns: u64,
    /// Offsets of the first PSM1, PSM2, left and right sample after `t0_ns`.
    pub psm1_offset_ns: u64,
    pub psm2_offset_ns: u64,
    pub left_offset_ns: u64,
    pub right_offset_ns: u64,
    /// Right frames whose index is a multiple of this are written late by
    /// `late_right_ns` (to exercise stereo pairing); 0 = none.
    pub late_right_every: usize,
    pub late_right_ns: u64,
    pub width: u32,
    pub height: u32,
    pub label: Label,
    pub tissue: String,
    /// If set, the F/T forces are exactly these (one per F/T sample, torques 0) instead
    /// of [`wrench_at`]; the episode then lasts as long as the values do.
    pub forces: Option<Vec<[f64; 3]>>,
    /// MCAP chunk size target (bytes, uncompressed).
    pub chunk_size: u64,
    /// Streams not written (to test validation).
    pub omit: Vec<Topic>,
    /// Streams that stop this many seconds after the start (a camera or arm lost
    /// mid-episode, to test validation); the others go on to the end.
    pub stop_at_s: Vec<(Topic, f64)>,
    /// Images with a deterministic texture (camera-like JPEG sizes, for benchmarks)
    /// instead of one solid colour.
    pub textured: bool,
    /// Write raw `sensor_msgs/msg/Image` frames in this encoding (`rgb8`, `bgr8`,
    /// `yuv422_yuy2`) on the raw camera topics instead of JPEGs.
    pub raw_encoding: Option<String>,
    /// `device_lost:<topic>` entries of the episode metadata (what daq writes when a
    /// device's samples never arrived); the samples themselves are all written.
    pub device_lost: Vec<(Topic, u64)>,
    /// What ended the episode (written as `ended_by`).
    pub ended_by: rec::EndedBy,
    /// The `forceact.latency` record: the offsets daq would have taken off the stamps
    /// (the stamps written are the spec's times whatever this says).
    pub latency: schemas::latency::Latencies,
    /// Frame `i` shows the picture of frame `i + image_offset` (colour and texture; its
    /// time is unchanged), so that episodes can differ in their images.
    pub image_offset: usize,
    /// The rig file daq would have kept in the file (`forceact.rig`), e.g. one with a
    /// single `[[psm]]`; none is written when `None`.
    pub rig_toml: Option<String>,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            session: "synth".into(),
            episode: 0,
            t0_ns: 1_700_000_000_000_000_000,
            duration_s: 2.0,
            ft_period_ns: 1_250_000,
            joint_period_ns: 10_000_000,
            camera_period_ns: 33_333_333,
            psm1_offset_ns: 400_000,
            psm2_offset_ns: 700_000,
            left_offset_ns: 20_100_000,
            right_offset_ns: 21_300_000,
            late_right_every: 0,
            late_right_ns: 0,
            width: 32,
            height: 24,
            label: Label::Success,
            tissue: "seen".into(),
            forces: None,
            chunk_size: 64 * 1024,
            omit: Vec::new(),
            stop_at_s: Vec::new(),
            textured: false,
            raw_encoding: None,
            device_lost: Vec::new(),
            ended_by: rec::EndedBy::Operator,
            latency: Default::default(),
            image_offset: 0,
            rig_toml: None,
        }
    }
}

/// F/T value at `tau` seconds: smooth, distinct per axis, and not linear (so that
/// averaging matters).
pub fn wrench_at(tau: f64) -> [f64; 6] {
    [
        0.5 * (2.0 * std::f64::consts::PI * 1.5 * tau).sin(),
        -0.3 + 0.2 * tau,
        1.0 + 0.8 * (3.0 * tau).cos(),
        0.01 * tau * tau,
        -0.02 * (5.0 * tau).sin(),
        0.05,
    ]
}

/// Joint `j` (0..7) of arm `arm` (0 = PSM1, 1 = PSM2) at `tau` seconds.
pub fn joint_at(arm: usize, j: usize, tau: f64) -> f64 {
    let a = arm as f64;
    let jf = j as f64;
    0.1 * (jf + 1.0) * (tau * (0.7 + 0.1 * jf) + a).sin() + 0.01 * jf - 0.5 * a
}

/// How far the setpoint leads the measured joints, seconds (the arm follows it).
pub const SETPOINT_LEAD_S: f64 = 0.2;

/// Setpoint of joint `j` of arm `arm` (`/psmN/setpoint_js`): where [`joint_at`] will be
/// [`SETPOINT_LEAD_S`] later.
pub fn setpoint_at(arm: usize, j: usize, tau: f64) -> f64 {
    joint_at(arm, j, tau + SETPOINT_LEAD_S)
}

/// Joint velocity (the analytic derivative of [`joint_at`]).
pub fn joint_vel_at(arm: usize, j: usize, tau: f64) -> f64 {
    let a = arm as f64;
    let jf = j as f64;
    0.1 * (jf + 1.0) * (0.7 + 0.1 * jf) * (tau * (0.7 + 0.1 * jf) + a).cos()
}

/// The solid colour of frame `index` of an eye (0 = left, 1 = right).
pub fn frame_colour(eye: usize, index: usize) -> [u8; 3] {
    [
        ((index * 8) % 200 + 20) as u8,
        if eye == 0 { 60 } else { 180 },
        ((index * 3) % 100 + 100) as u8,
    ]
}

/// A small JPEG of one colour.
pub fn jpeg(width: u32, height: u32, rgb: [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(width, height, image::Rgb(rgb));
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
        .encode_image(&img)
        .expect("JPEG encoding of an in-memory image");
    out
}

/// A JPEG of a colour with a moving deterministic texture (hash noise and stripes).
pub fn textured_jpeg(width: u32, height: u32, rgb: [u8; 3], frame: usize) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        let h = (x.wrapping_mul(73_856_093)
            ^ y.wrapping_mul(19_349_663)
            ^ (frame as u32).wrapping_mul(83_492_791))
        .wrapping_mul(2_654_435_761)
            >> 27;
        let stripe = ((x + y + frame as u32 * 3) / 8 % 2) as u8 * 40;
        let n = h as u8;
        image::Rgb([
            rgb[0].saturating_add(n).saturating_sub(stripe),
            rgb[1].saturating_add(n / 2),
            rgb[2].saturating_sub(n).saturating_add(stripe),
        ])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(&img)
        .expect("JPEG encoding of an in-memory image");
    out
}

/// A raw frame of one colour; rows padded by 4 bytes to exercise `step`.
pub fn raw_image(header: Header, width: u32, height: u32, encoding: &str, rgb: [u8; 3]) -> Image {
    let [r, g, b] = rgb.map(|c| c as f64);
    let px: Vec<u8> = match encoding {
        "rgb8" => rgb.to_vec(),
        "bgr8" => vec![rgb[2], rgb[1], rgb[0]],
        "yuv422_yuy2" => {
            let y = (16.0 + 0.257 * r + 0.504 * g + 0.098 * b).round() as u8;
            let u = (128.0 - 0.148 * r - 0.291 * g + 0.439 * b).round() as u8;
            let v = (128.0 + 0.439 * r - 0.368 * g - 0.071 * b).round() as u8;
            vec![y, u, y, v]
        }
        other => panic!("synth: unsupported raw encoding {other}"),
    };
    let row_bytes = match encoding {
        "yuv422_yuy2" => width as usize * 2,
        _ => width as usize * 3,
    };
    let step = row_bytes + 4;
    let mut data = Vec::with_capacity(step * height as usize);
    for _ in 0..height {
        let mut row: Vec<u8> = px.iter().copied().cycle().take(row_bytes).collect();
        row.extend_from_slice(&[0xAA; 4]);
        data.extend_from_slice(&row);
    }
    Image {
        header,
        height,
        width,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: step as u32,
        data,
    }
}

/// The times (wall ns) of each stream of a spec.
pub struct SynthTimes {
    pub ft: Vec<u64>,
    pub psm1: Vec<u64>,
    pub psm2: Vec<u64>,
    pub left: Vec<u64>,
    pub right: Vec<u64>,
    pub stop_ns: u64,
}

impl SynthSpec {
    fn end_ns(&self) -> u64 {
        match &self.forces {
            Some(f) => self.t0_ns + f.len() as u64 * self.ft_period_ns,
            None => self.t0_ns + (self.duration_s * 1e9) as u64,
        }
    }

    /// Seconds since start of a wall time.
    pub fn tau(&self, t_ns: u64) -> f64 {
        (t_ns - self.t0_ns) as f64 * 1e-9
    }

    pub fn times(&self) -> SynthTimes {
        let end = self.end_ns();
        let grid = |off: u64, per: u64| -> Vec<u64> {
            (0..)
                .map(|i| self.t0_ns + off + i * per)
                .take_while(|t| *t < end)
                .collect()
        };
        let left = grid(self.left_offset_ns, self.camera_period_ns);
        let mut right = grid(self.right_offset_ns, self.camera_period_ns);
        if self.late_right_every > 0 {
            for (i, t) in right.iter_mut().enumerate() {
                if i % self.late_right_every == 0 {
                    *t += self.late_right_ns;
                }
            }
        }
        let mut t = SynthTimes {
            ft: grid(0, self.ft_period_ns),
            psm1: grid(self.psm1_offset_ns, self.joint_period_ns),
            psm2: grid(self.psm2_offset_ns, self.joint_period_ns),
            left,
            right,
            stop_ns: end,
        };
        for &(topic, s) in &self.stop_at_s {
            let cut = self.t0_ns + (s * 1e9) as u64;
            let v = match topic {
                Topic::AtiWrench => &mut t.ft,
                Topic::Psm1MeasuredJs => &mut t.psm1,
                Topic::Psm2MeasuredJs => &mut t.psm2,
                Topic::CameraLeftCompressed | Topic::CameraLeftRaw => &mut t.left,
                Topic::CameraRightCompressed | Topic::CameraRightRaw => &mut t.right,
                _ => continue,
            };
            v.retain(|x| *x < cut);
        }
        t
    }
}

fn header(t: u64, frame: &str) -> Header {
    Header {
        stamp: Time::from_ns(t),
        frame_id: frame.into(),
    }
}

/// Writes one episode to `path`; returns its session-index entry.
pub fn write_episode(path: &Path, spec: &SynthSpec) -> Result<EpisodeEntry> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let entry = write_episode_to(BufWriter::new(f), spec)?;
    Ok(EpisodeEntry {
        file: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        ..entry
    })
}

/// Writes one episode to any seekable writer.
pub fn write_episode_to<W: Write + Seek>(w: W, spec: &SynthSpec) -> Result<EpisodeEntry> {
    let mut out = Out::create(w, spec)?;
    let times = spec.times();
    let mut buf = Vec::new();
    for (t, kind, i) in merged(spec, &times) {
        buf.clear();
        let topic = encode_sample(spec, t, kind, i, &mut buf)?;
        if spec.omit.contains(&topic) {
            continue;
        }
        out.write(topic, t, &buf)?;
    }
    // Label event after stop, as the operator presses a key.
    if matches!(spec.label, Label::Success | Label::Failure) {
        buf.clear();
        let m = EpisodeEvent {
            header: header(times.stop_ns + 1, ""),
            episode: spec.episode,
            event: spec.label.as_str().into(),
        };
        schemas::cdr::encode(&m, &mut buf)?;
        out.write(Topic::Episode, times.stop_ns + 1, &buf)?;
    }
    out.mcap.write_metadata(&mcap::records::Metadata {
        name: rec::META_EPISODE.into(),
        metadata: BTreeMap::from([
            (rec::KEY_LABEL.into(), spec.label.as_str().into()),
            (rec::KEY_START_NS.into(), spec.t0_ns.to_string()),
            (rec::KEY_STOP_NS.into(), times.stop_ns.to_string()),
            (rec::KEY_ENDED_BY.into(), spec.ended_by.as_str().into()),
        ])
        .into_iter()
        .chain(
            spec.device_lost
                .iter()
                .map(|(t, n)| (format!("device_lost:{}", t.name()), n.to_string())),
        )
        .collect(),
    })?;
    out.mcap.finish()?;
    Ok(EpisodeEntry {
        episode: spec.episode,
        file: String::new(),
        label: spec.label,
        start_ns: spec.t0_ns,
        stop_ns: times.stop_ns,
        duration_s: (times.stop_ns - spec.t0_ns) as f64 * 1e-9,
        messages: out.counts,
        log_span_ns: None,
        dropped: BTreeMap::new(),
        device_lost: spec
            .device_lost
            .iter()
            .map(|(t, n)| (t.name().to_owned(), *n))
            .collect(),
        streams: BTreeMap::new(),
        ended_by: spec.ended_by,
        outcome: None,
    })
}

/// An episode's MCAP being written: its channels, their sequence numbers and message
/// counts.
struct Out<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    chans: BTreeMap<Topic, u16>,
    seq: BTreeMap<u16, u32>,
    counts: BTreeMap<String, u64>,
}

impl<W: Write + Seek> Out<W> {
    /// Starts the file: every topic's schema and channel, and the session metadata.
    fn create(w: W, spec: &SynthSpec) -> Result<Self> {
        let opts = mcap::WriteOptions::new()
            .profile(schemas::topics::PROFILE)
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .chunk_size(Some(spec.chunk_size));
        let mut out = opts.create(w)?;
        let mut chans = BTreeMap::new();
        for t in [
            Topic::AtiWrench,
            Topic::Psm1MeasuredJs,
            Topic::Psm2MeasuredJs,
            Topic::Psm1SetpointJs,
            Topic::Psm2SetpointJs,
            Topic::CameraLeftCompressed,
            Topic::CameraRightCompressed,
            Topic::CameraLeftRaw,
            Topic::CameraRightRaw,
            Topic::Episode,
        ] {
            let sid = out.add_schema(
                t.schema_name(),
                t.schema_encoding(),
                t.schema_text().as_bytes(),
            )?;
            let cid =
                out.add_channel(sid, t.name(), t.message_encoding(), &t.channel_metadata())?;
            chans.insert(t, cid);
        }
        let offset = 1_000_000_000i64;
        out.write_metadata(&mcap::records::Metadata {
            name: rec::META_SESSION.into(),
            metadata: BTreeMap::from([
                (rec::KEY_SESSION.into(), spec.session.clone()),
                (rec::KEY_EPISODE.into(), spec.episode.to_string()),
                (rec::KEY_OPERATOR.into(), "synth".into()),
                (rec::KEY_TISSUE.into(), spec.tissue.clone()),
                (rec::KEY_SOFTWARE_VERSION.into(), "host-synth".into()),
                (rec::KEY_CLOCK_OFFSET_NS.into(), offset.to_string()),
                (rec::KEY_CLOCK_UNCERTAINTY_NS.into(), "100".into()),
                (
                    rec::KEY_CLOCK_SOURCE.into(),
                    "CLOCK_MONOTONIC+offset".into(),
                ),
            ]),
        })?;
        out.write_metadata(&mcap::records::Metadata {
            name: schemas::latency::META_LATENCY.into(),
            metadata: spec.latency.to_metadata(),
        })?;
        if let Some(rig) = &spec.rig_toml {
            out.write_metadata(&mcap::records::Metadata {
                name: rec::META_RIG.into(),
                metadata: BTreeMap::from([(rec::KEY_RIG_TOML.into(), rig.clone())]),
            })?;
        }
        Ok(Out {
            mcap: out,
            chans,
            seq: BTreeMap::new(),
            counts: BTreeMap::new(),
        })
    }

    /// Writes one encoded message on `topic`'s channel at `t`.
    fn write(&mut self, topic: Topic, t: u64, data: &[u8]) -> Result<()> {
        let cid = self.chans[&topic];
        let s = self.seq.entry(cid).or_insert(0);
        *s += 1;
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: cid,
                sequence: *s,
                log_time: t,
                publish_time: t,
            },
            data,
        )?;
        *self.counts.entry(topic.name().to_owned()).or_default() += 1;
        Ok(())
    }
}

/// Every sample of the episode as (time, kind, index in its stream), merged by time
/// (ties: F/T 0, PSM1 1, PSM2 2, right 3, left 4, events 5: start, stop).
fn merged(spec: &SynthSpec, times: &SynthTimes) -> Vec<(u64, u8, usize)> {
    let mut evs: Vec<(u64, u8, usize)> = Vec::new();
    evs.extend(times.ft.iter().enumerate().map(|(i, t)| (*t, 0, i)));
    evs.extend(times.psm1.iter().enumerate().map(|(i, t)| (*t, 1, i)));
    evs.extend(times.psm2.iter().enumerate().map(|(i, t)| (*t, 2, i)));
    // The arms report their setpoints with their measured joints.
    evs.extend(times.psm1.iter().enumerate().map(|(i, t)| (*t, 6, i)));
    evs.extend(times.psm2.iter().enumerate().map(|(i, t)| (*t, 7, i)));
    evs.extend(times.right.iter().enumerate().map(|(i, t)| (*t, 3, i)));
    evs.extend(times.left.iter().enumerate().map(|(i, t)| (*t, 4, i)));
    evs.push((spec.t0_ns, 5, 0));
    evs.push((times.stop_ns, 5, 1));
    evs.sort();
    evs
}

/// Encodes sample `i` of stream `kind` (see [`merged`]) at `t` into `buf`; returns its
/// topic.
fn encode_sample(spec: &SynthSpec, t: u64, kind: u8, i: usize, buf: &mut Vec<u8>) -> Result<Topic> {
    let tau = spec.tau(t);
    Ok(match kind {
        0 => {
            let (f, tq) = match &spec.forces {
                Some(v) => (v[i], [0.0; 3]),
                None => {
                    let w = wrench_at(tau);
                    ([w[0], w[1], w[2]], [w[3], w[4], w[5]])
                }
            };
            let v3 = |a: [f64; 3]| Vector3 {
                x: a[0],
                y: a[1],
                z: a[2],
            };
            let m = WrenchStamped {
                header: header(t, "ft_sensor"),
                wrench: Wrench {
                    force: v3(f),
                    torque: v3(tq),
                },
            };
            schemas::cdr::encode(&m, buf)?;
            Topic::AtiWrench
        }
        // Measured joints (1, 2) and setpoints (6, 7) of PSM1 and PSM2.
        1 | 2 | 6 | 7 => {
            let setpoint = kind >= 6;
            let arm = ((kind - 1) % 5) as usize;
            let pos = |j| {
                if setpoint {
                    setpoint_at(arm, j, tau)
                } else {
                    joint_at(arm, j, tau)
                }
            };
            let m = JointState {
                header: header(t, ""),
                name: PSM_JOINT_NAMES.iter().map(|s| s.to_string()).collect(),
                position: (0..7).map(pos).collect(),
                velocity: if setpoint {
                    vec![]
                } else {
                    (0..7).map(|j| joint_vel_at(arm, j, tau)).collect()
                },
                effort: if setpoint { vec![] } else { vec![0.0; 7] },
            };
            schemas::cdr::encode(&m, buf)?;
            match (arm, setpoint) {
                (0, false) => Topic::Psm1MeasuredJs,
                (_, false) => Topic::Psm2MeasuredJs,
                (0, true) => Topic::Psm1SetpointJs,
                (_, true) => Topic::Psm2SetpointJs,
            }
        }
        3 | 4 => encode_frame(spec, t, (4 - kind) as usize, i, buf)?,
        _ => {
            let m = EpisodeEvent {
                header: header(t, ""),
                episode: spec.episode,
                event: if i == 0 { "start" } else { "stop" }.into(),
            };
            schemas::cdr::encode(&m, buf)?;
            Topic::Episode
        }
    })
}

/// Encodes frame `i` of camera `eye` (0 left, 1 right), raw or JPEG as `spec` says.
fn encode_frame(
    spec: &SynthSpec,
    t: u64,
    eye: usize,
    i: usize,
    buf: &mut Vec<u8>,
) -> Result<Topic> {
    let frame_id = if eye == 0 { "left" } else { "right" };
    let i = i + spec.image_offset;
    Ok(if let Some(enc) = &spec.raw_encoding {
        let m = raw_image(
            header(t, frame_id),
            spec.width,
            spec.height,
            enc,
            frame_colour(eye, i),
        );
        schemas::cdr::encode(&m, buf)?;
        if eye == 0 {
            Topic::CameraLeftRaw
        } else {
            Topic::CameraRightRaw
        }
    } else {
        let m = CompressedImage {
            header: header(t, frame_id),
            format: "jpeg".into(),
            data: if spec.textured {
                textured_jpeg(spec.width, spec.height, frame_colour(eye, i), i)
            } else {
                jpeg(spec.width, spec.height, frame_colour(eye, i))
            },
        };
        schemas::cdr::encode(&m, buf)?;
        if eye == 0 {
            Topic::CameraLeftCompressed
        } else {
            Topic::CameraRightCompressed
        }
    })
}

/// Writes a session folder `<root>/<session>/` with one file per spec (named by
/// [`rec::episode_file_name`]) and its `session.json`. Returns the folder.
pub fn write_session(
    root: &Path,
    session: &str,
    specs: &[SynthSpec],
) -> Result<std::path::PathBuf> {
    let dir = root.join(session);
    std::fs::create_dir_all(&dir)?;
    let mut episodes = Vec::new();
    for s in specs {
        let s = SynthSpec {
            session: session.into(),
            ..s.clone()
        };
        let path = dir.join(rec::episode_file_name(session, s.episode));
        episodes.push(write_episode(&path, &s)?);
    }
    let idx = SessionIndex {
        session: session.into(),
        operator: "synth".into(),
        tissue: specs.first().map(|s| s.tissue.clone()).unwrap_or_default(),
        software_version: "host-synth".into(),
        created_ns: specs.first().map_or(0, |s| s.t0_ns),
        episodes,
        log_lines_dropped: 0,
    };
    std::fs::write(
        dir.join(rec::SESSION_INDEX),
        serde_json::to_vec_pretty(&idx)?,
    )?;
    Ok(dir)
}
