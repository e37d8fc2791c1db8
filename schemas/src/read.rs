//! Reading recordings: one linear pass over the records of an MCAP file (chunks opened
//! one by one), tolerant of unfinished files, with per-channel statistics and the
//! decoded streams the preprocessing needs.
//!
//! The reader of the [`crate::recording`] contract, shared by `host` (inspection,
//! validation, builds, reports) and `policy` (train/serve parity on a recording). Behind
//! the `read` feature (it links `mcap`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::cdr::CdrError;
use crate::msgs::forceact_msgs::EpisodeEvent;
use crate::msgs::geometry_msgs::WrenchStamped;
use crate::msgs::sensor_msgs::{CompressedImage, Image, JointState};
use crate::preprocess::{EpisodeInput, FrameIn, JointsIn, WrenchIn};
use crate::recording as rec;
use crate::{Topic, PSM_JOINTS};
use mcap::records::Record;
use serde::Serialize;
use thiserror::Error;

/// Why a recording, or the inputs of a build, could not be read. Each names its file.
#[derive(Debug, Error)]
pub enum ReadError {
    /// `what` is `cannot read` or `cannot list`.
    #[error("{}: {what}", path.display())]
    Io {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// Reading stopped early (the scan's [`Scan::error`]).
    #[error("{}: {reason}", path.display())]
    Damaged { path: PathBuf, reason: String },
    #[error("{}: unfinished recording (no summary/footer); run `host recover` on it first", path.display())]
    Unfinished { path: PathBuf },
    #[error("{}: no such file or folder", path.display())]
    Missing { path: PathBuf },
    #[error("{}: not a session index", path.display())]
    SessionIndex {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// Why one message did not decode (counted in [`ChannelStats::decode_errors`]).
#[derive(Debug, Error)]
enum MessageError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("{0} positions, expected {PSM_JOINTS}")]
    Joints(usize),
}

/// One channel's statistics.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ChannelStats {
    pub id: u16,
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub count: u64,
    pub bytes: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// Mean rate over the channel's span, Hz.
    pub rate_hz: f64,
    pub max_gap_ns: u64,
    /// Gaps longer than 3x the median period.
    pub gaps: u64,
    /// Messages whose log_time is before the previous one's.
    pub non_monotonic: u64,
    /// Messages whose header stamp differs from log_time (decoded topics only).
    pub stamp_mismatch: u64,
    /// Messages that failed to decode.
    pub decode_errors: u64,
    #[serde(skip)]
    times: Vec<u64>,
}

/// What a pass over a file found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Scan {
    pub path: PathBuf,
    pub size: u64,
    pub profile: String,
    pub library: String,
    pub chunks: u64,
    /// A DataEnd or Footer record was reached: the file was finished.
    pub finished: bool,
    /// Where reading stopped early, if it did.
    pub error: Option<String>,
    pub channels: BTreeMap<u16, ChannelStats>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub attachments: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
}

impl Scan {
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    pub fn channel(&self, topic: Topic) -> Option<&ChannelStats> {
        self.channels.values().find(|c| c.topic == topic.name())
    }

    pub fn meta(&self, record: &str, key: &str) -> Option<&str> {
        self.metadata.get(record)?.get(key).map(|s| s.as_str())
    }

    /// The label: `forceact.episode` metadata, else the last label event.
    pub fn label(&self) -> Option<rec::Label> {
        self.meta(rec::META_EPISODE, rec::KEY_LABEL)
            .and_then(rec::Label::parse)
    }
}

/// A camera frame as recorded: JPEG bytes (`CompressedImage`) or raw pixels (`Image`).
#[derive(Clone, Debug, PartialEq)]
pub enum FrameData {
    Jpeg(Vec<u8>),
    Raw {
        width: u32,
        height: u32,
        /// `rgb8`, `bgr8` or `yuv422_yuy2` (others are refused at build time).
        encoding: String,
        step: u32,
        data: Vec<u8>,
    },
    /// A frame left in its recording ([`Images::InFile`]): the file offset of the chunk
    /// record that holds it, its record's ordinal in the chunk, and whether it is a raw
    /// `Image` (else a `CompressedImage`). [`FrameSource::get`] reads it.
    InFile {
        chunk_at: u64,
        record: u32,
        raw: bool,
    },
}

/// The decoded streams of a recording (images still encoded).
#[derive(Clone, Debug, Default)]
pub struct Streams {
    pub input: EpisodeInput<Arc<FrameData>>,
    /// (log_time, event word).
    pub events: Vec<(u64, String)>,
    /// Forces (fx, fy, fz) with their times, for reports.
    pub wrench_raw: Vec<WrenchIn>,
    /// What of the camera frames is kept.
    pub images: Images,
}

/// What a reading keeps of the camera frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Images {
    /// Every frame's bytes (builds).
    #[default]
    Keep,
    /// Each frame's time, with an empty image (validation: coverage and stereo pairing
    /// need only the times), so a long recording's frames are not held in memory.
    TimesOnly,
    /// No frames (reports need only the F/T).
    Skip,
    /// Where each frame is in the file ([`FrameData::InFile`]), read again when it is
    /// needed ([`FrameSource`]): a build holds a few frames at a time, not the episode's.
    /// Only [`scan_file`] knows where records are; [`scan`] of a buffer keeps the bytes.
    InFile,
}

/// Reads a whole file into memory.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>, ReadError> {
    std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_owned(),
        what: "cannot read",
        source,
    })
}

struct Decoder<'a> {
    streams: Option<&'a mut Streams>,
    /// The current record's chunk (file offset) and ordinal in it, when reading a file.
    at: Option<(u64, u32)>,
}

/// Passes over `buf`. With `streams`, decodes the known topics into it.
pub fn scan(path: &Path, buf: &[u8], streams: Option<&mut Streams>) -> Scan {
    let mut s = Scan {
        path: path.to_owned(),
        size: buf.len() as u64,
        ..Scan::default()
    };
    let mut dec = Decoder { streams, at: None };
    if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
        s.error = Some("not an MCAP file (no MCAP magic at the start)".into());
        return s;
    }
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    // Nothing past a chunk that lies about its size reaches the decoder.
    let (trusted, distrust) = crate::mcap_bounds::trusted_len(buf);
    let reader = match mcap::read::LinearReader::new_with_options(
        &buf[..trusted],
        mcap::read::Options::IgnoreEndMagic.into(),
    ) {
        Ok(r) => r,
        Err(e) => {
            s.error = Some(format!("cannot start reading: {e}"));
            return s;
        }
    };
    for rec in reader {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                s.error = Some(format!("stopped after {} complete chunks: {e}", s.chunks));
                break;
            }
        };
        match top_record(&mut s, &mut schemas, &mut dec, rec, None) {
            Top::Go => {}
            Top::Stop => break,
            Top::End => {
                // Finished only if the footer and closing magic end the file.
                set_ending(&mut s, crate::mcap_bounds::ending(buf));
                break;
            }
        }
    }
    close(&mut s, distrust);
    s
}

/// A finished file, or why its ending is not one.
fn set_ending(s: &mut Scan, ending: Result<(), String>) {
    match ending {
        Ok(()) => s.finished = true,
        Err(why) => s.error = Some(why),
    }
}

/// The end of a pass: an untrusted record is the error if nothing else was, and the
/// channels' statistics.
fn close(s: &mut Scan, distrust: Option<String>) {
    if let Some(why) = distrust {
        s.error.get_or_insert(why);
    }
    finish_stats(s);
}

/// After a top-level record: read on, stop (the reason is in the scan), or the data
/// section ended (a DataEnd or Footer record).
enum Top {
    Go,
    Stop,
    End,
}

/// `chunk_at`: the record's offset in the file, when reading a file (frames can then be
/// left there, [`Images::InFile`]).
fn top_record(
    s: &mut Scan,
    schemas: &mut BTreeMap<u16, String>,
    dec: &mut Decoder,
    rec: Record,
    chunk_at: Option<u64>,
) -> Top {
    match rec {
        Record::Chunk { header, data } => {
            let inner = match mcap::read::ChunkReader::new(header, &data) {
                Ok(r) => r,
                Err(e) => {
                    s.error = Some(format!("chunk {}: {e}", s.chunks));
                    return Top::Stop;
                }
            };
            for (i, r) in inner.enumerate() {
                match r {
                    Ok(r) => {
                        dec.at = chunk_at.map(|c| (c, i as u32));
                        on_record(s, schemas, dec, r);
                        dec.at = None;
                    }
                    Err(e) => {
                        s.error = Some(format!("chunk {} is damaged: {e}", s.chunks));
                        return Top::Stop;
                    }
                }
            }
            s.chunks += 1;
            Top::Go
        }
        Record::DataEnd(_) | Record::Footer(_) => Top::End,
        r => {
            on_record(s, schemas, dec, r);
            Top::Go
        }
    }
}

/// [`scan`] reading the file itself, one top-level record at a time: memory holds one
/// record (a chunk: daq writes 1 MiB ones; at most [`MAX_CHUNK_BYTES`] are believed)
/// and what `streams` keeps, however long the recording. The same checks as [`scan`]'s
/// ([`crate::mcap_bounds`]) are made on each record before it is parsed, so the two
/// find the same (`host/tests/fuzz_mcap.rs` compares them); an attachment is counted
/// and skipped, not read.
///
/// [`MAX_CHUNK_BYTES`]: crate::mcap_bounds::MAX_CHUNK_BYTES
pub fn scan_file(path: &Path, streams: Option<&mut Streams>) -> Result<Scan, ReadError> {
    use std::io::Read;
    const OP_CHUNK: u8 = 0x06;
    const OP_ATTACHMENT: u8 = 0x09;
    const OP_DATA_END: u8 = 0x0F;
    let io = |source| ReadError::Io {
        path: path.to_owned(),
        what: "cannot read",
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    let mut f = std::io::BufReader::with_capacity(1 << 16, file);
    let mut s = Scan {
        path: path.to_owned(),
        size,
        ..Scan::default()
    };
    let mut dec = Decoder { streams, at: None };
    let mut magic = [0u8; 8];
    if size < 8 || f.read_exact(&mut magic).is_err() || magic != *mcap::MAGIC {
        s.error = Some("not an MCAP file (no MCAP magic at the start)".into());
        return Ok(s);
    }
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut distrust = None;
    let mut body = Vec::new();
    let mut pos = 8u64;
    while pos < size {
        let eof = || {
            format!(
                "stopped after {} complete chunks: {}",
                s.chunks,
                mcap::McapError::UnexpectedEof
            )
        };
        if size - pos < 9 {
            s.error = Some(eof());
            break;
        }
        let mut head = [0u8; 9];
        f.read_exact(&mut head).map_err(io)?;
        let op = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or_default());
        let left = size - pos - 9;
        if len > left {
            if op == OP_DATA_END {
                // As the library says it (its length limit is the file's size).
                s.error = Some(if len > size {
                    let e = mcap::McapError::RecordTooLarge { opcode: op, len };
                    format!("stopped after {} complete chunks: {e}", s.chunks)
                } else {
                    eof()
                });
            } else {
                // Cut off (a crash's open chunk) or lying: nothing is allocated for it.
                distrust = Some(format!(
                    "record at byte {pos} declares {len} bytes, {} are left (cut off)",
                    size - pos
                ));
            }
            break;
        }
        if op == OP_ATTACHMENT {
            s.attachments += 1;
            f.seek_relative(len as i64).map_err(io)?;
            pos += 9 + len;
            continue;
        }
        body.clear();
        body.resize(len as usize, 0);
        f.read_exact(&mut body).map_err(io)?;
        if op == OP_CHUNK {
            if let Some(reason) = crate::mcap_bounds::chunk_problem(&body) {
                distrust = Some(format!("chunk at byte {pos}: {reason}"));
                break;
            }
        }
        let at = pos;
        pos += 9 + len;
        let rec = match mcap::parse_record(op, &body) {
            Ok(r) => r,
            Err(e) => {
                s.error = Some(format!("stopped after {} complete chunks: {e}", s.chunks));
                break;
            }
        };
        match top_record(&mut s, &mut schemas, &mut dec, rec, Some(at)) {
            Top::Go => {}
            Top::Stop => break,
            Top::End => {
                // The summary and footer follow: read them to check how the file ends.
                let mut tail = Vec::new();
                f.read_to_end(&mut tail).map_err(io)?;
                set_ending(&mut s, crate::mcap_bounds::ending_of(&magic, &tail, pos));
                break;
            }
        }
    }
    close(&mut s, distrust);
    Ok(s)
}

fn on_record(s: &mut Scan, schemas: &mut BTreeMap<u16, String>, dec: &mut Decoder, r: Record) {
    match r {
        Record::Header(h) => {
            s.profile = h.profile;
            s.library = h.library;
        }
        Record::Schema { header, .. } => {
            schemas.insert(header.id, header.name);
        }
        Record::Channel(c) => {
            let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
            s.channels.entry(c.id).or_insert(ChannelStats {
                id: c.id,
                topic: c.topic,
                schema,
                message_encoding: c.message_encoding,
                ..ChannelStats::default()
            });
        }
        Record::Message { header, data } => {
            let t = header.log_time;
            s.start_ns = Some(s.start_ns.map_or(t, |a| a.min(t)));
            s.end_ns = Some(s.end_ns.map_or(t, |a| a.max(t)));
            let Some(c) = s.channels.get_mut(&header.channel_id) else {
                return;
            };
            c.count += 1;
            c.bytes += data.len() as u64;
            if c.last_ns.is_some_and(|l| t < l) {
                c.non_monotonic += 1;
            }
            c.first_ns.get_or_insert(t);
            c.last_ns = Some(c.last_ns.map_or(t, |l| l.max(t)));
            c.times.push(t);
            if let Some(topic) = Topic::from_name(&c.topic) {
                if c.schema == topic.schema_name() {
                    match decode(topic, t, &data, dec.streams.as_deref_mut(), dec.at) {
                        Ok(Some(stamp)) if stamp != t => c.stamp_mismatch += 1,
                        Ok(_) => {}
                        Err(_) => c.decode_errors += 1,
                    }
                }
            }
        }
        Record::Metadata(m) => {
            s.metadata.insert(m.name, m.metadata);
        }
        Record::Attachment { .. } => s.attachments += 1,
        _ => {}
    }
}

/// Decodes one message; returns its header stamp.
fn decode(
    topic: Topic,
    t: u64,
    data: &[u8],
    streams: Option<&mut Streams>,
    at: Option<(u64, u32)>,
) -> Result<Option<u64>, MessageError> {
    Ok(match topic {
        Topic::AtiWrench => Some(decode_wrench(t, data, streams)?),
        Topic::Psm1MeasuredJs | Topic::Psm2MeasuredJs => {
            Some(decode_joints(topic, t, data, streams)?)
        }
        // Kept for the setpoint action convention. They take no part in the recording
        // checks (stamp None, a bad one is not an error), as before they were decoded:
        // a build with `--action setpoint` finds out if they are missing.
        Topic::Psm1SetpointJs | Topic::Psm2SetpointJs => {
            let _ = decode_joints(topic, t, data, streams);
            None
        }
        Topic::CameraLeftCompressed | Topic::CameraRightCompressed => {
            let m: CompressedImage = crate::cdr::decode(data)?;
            let left = topic == Topic::CameraLeftCompressed;
            push_frame(streams, left, t, FrameData::Jpeg(m.data), at, false);
            Some(m.header.stamp.to_ns())
        }
        Topic::CameraLeftRaw | Topic::CameraRightRaw => {
            let m: Image = crate::cdr::decode(data)?;
            let stamp = m.header.stamp.to_ns();
            let frame = FrameData::Raw {
                width: m.width,
                height: m.height,
                encoding: m.encoding,
                step: m.step,
                data: m.data,
            };
            push_frame(streams, topic == Topic::CameraLeftRaw, t, frame, at, true);
            Some(stamp)
        }
        Topic::Episode => {
            let m: EpisodeEvent = crate::cdr::decode(data)?;
            if let Some(st) = streams {
                st.events.push((t, m.event.clone()));
            }
            Some(m.header.stamp.to_ns())
        }
        _ => None,
    })
}

fn decode_wrench(t: u64, data: &[u8], streams: Option<&mut Streams>) -> Result<u64, MessageError> {
    let m: WrenchStamped = crate::cdr::decode(data)?;
    if let Some(st) = streams {
        let f = m.wrench.force;
        let q = m.wrench.torque;
        let w = WrenchIn {
            t_ns: t,
            wrench: [f.x, f.y, f.z, q.x, q.y, q.z],
        };
        st.input.wrench.push(w);
    }
    Ok(m.header.stamp.to_ns())
}

fn decode_joints(
    topic: Topic,
    t: u64,
    data: &[u8],
    streams: Option<&mut Streams>,
) -> Result<u64, MessageError> {
    let m: JointState = crate::cdr::decode(data)?;
    if m.position.len() != PSM_JOINTS {
        return Err(MessageError::Joints(m.position.len()));
    }
    if let Some(st) = streams {
        let mut j = JointsIn {
            t_ns: t,
            position: [0.0; PSM_JOINTS],
            velocity: [0.0; PSM_JOINTS],
        };
        j.position.copy_from_slice(&m.position);
        if m.velocity.len() == PSM_JOINTS {
            j.velocity.copy_from_slice(&m.velocity);
        }
        match topic {
            Topic::Psm1MeasuredJs => st.input.psm1.push(j),
            Topic::Psm2MeasuredJs => st.input.psm2.push(j),
            Topic::Psm1SetpointJs => st.input.psm1_setpoint.push(j),
            _ => st.input.psm2_setpoint.push(j),
        }
    }
    Ok(m.header.stamp.to_ns())
}

/// Keeps a camera frame, its time, or where it is (`at`: chunk offset, record ordinal),
/// as the caller asked ([`Images`]).
fn push_frame(
    streams: Option<&mut Streams>,
    left: bool,
    t: u64,
    frame: FrameData,
    at: Option<(u64, u32)>,
    raw: bool,
) {
    if let Some(st) = streams.filter(|s| s.images != Images::Skip) {
        let image = match (st.images, at) {
            (Images::TimesOnly, _) => {
                let empty = st.input.left.first().or(st.input.right.first());
                empty.map_or_else(
                    || Arc::new(FrameData::Jpeg(Vec::new())),
                    |f| f.image.clone(),
                )
            }
            (Images::InFile, Some((chunk_at, record))) => Arc::new(FrameData::InFile {
                chunk_at,
                record,
                raw,
            }),
            _ => Arc::new(frame),
        };
        let f = FrameIn { t_ns: t, image };
        if left {
            st.input.left.push(f);
        } else {
            st.input.right.push(f);
        }
    }
}

fn finish_stats(s: &mut Scan) {
    for c in s.channels.values_mut() {
        let mut t = std::mem::take(&mut c.times);
        t.sort_unstable();
        if t.len() >= 2 {
            let span = (t[t.len() - 1] - t[0]) as f64 * 1e-9;
            if span > 0.0 {
                c.rate_hz = (t.len() - 1) as f64 / span;
            }
            let mut d: Vec<u64> = t.windows(2).map(|w| w[1] - w[0]).collect();
            c.max_gap_ns = d.iter().copied().max().unwrap_or(0);
            d.sort_unstable();
            let median = d[d.len() / 2];
            c.gaps = d.iter().filter(|g| **g > 3 * median.max(1)).count() as u64;
        }
    }
}

/// Reads the frames a reading left in the file ([`Images::InFile`]). The chunk holding a
/// frame is read and decompressed once while the frames asked for come from it (frames
/// are asked for in time order, and a chunk holds many), with the same bounds checks as
/// a reading's.
pub struct FrameSource {
    path: PathBuf,
    file: std::fs::File,
    size: u64,
    /// The chunk last read: its offset and its records' messages by ordinal.
    chunk: Option<(u64, Vec<Option<Vec<u8>>>)>,
}

impl FrameSource {
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let io = |source| ReadError::Io {
            path: path.to_owned(),
            what: "cannot read",
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        let size = file.metadata().map_err(io)?.len();
        Ok(FrameSource {
            path: path.to_owned(),
            file,
            size,
            chunk: None,
        })
    }

    /// `frame` itself, or, if it was left in the file, the frame read from there.
    pub fn get(&mut self, frame: &Arc<FrameData>) -> Result<Arc<FrameData>, ReadError> {
        let FrameData::InFile {
            chunk_at,
            record,
            raw,
        } = **frame
        else {
            return Ok(frame.clone());
        };
        let path = self.path.clone();
        let damaged = |reason: String| ReadError::Damaged {
            path,
            reason: format!(
                "the frame in record {record} of the chunk at byte {chunk_at}: {reason}"
            ),
        };
        if self.chunk.as_ref().map(|c| c.0) != Some(chunk_at) {
            match self.read_chunk(chunk_at) {
                Ok(messages) => self.chunk = Some((chunk_at, messages)),
                Err(why) => return Err(damaged(why)),
            }
        }
        let Some(data) = self
            .chunk
            .as_ref()
            .and_then(|(_, m)| m.get(record as usize))
            .and_then(|m| m.as_deref())
        else {
            return Err(damaged("no such message".into()));
        };
        let frame = if raw {
            let m: Image = crate::cdr::decode(data).map_err(|e| damaged(e.to_string()))?;
            FrameData::Raw {
                width: m.width,
                height: m.height,
                encoding: m.encoding,
                step: m.step,
                data: m.data,
            }
        } else {
            let m: CompressedImage =
                crate::cdr::decode(data).map_err(|e| damaged(e.to_string()))?;
            FrameData::Jpeg(m.data)
        };
        Ok(Arc::new(frame))
    }

    /// The messages of the chunk record at `at`, by record ordinal (None: not a message).
    fn read_chunk(&mut self, at: u64) -> Result<Vec<Option<Vec<u8>>>, String> {
        use std::io::{Read, Seek, SeekFrom};
        let mut head = [0u8; 9];
        self.file
            .seek(SeekFrom::Start(at))
            .and_then(|_| self.file.read_exact(&mut head))
            .map_err(|e| e.to_string())?;
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or_default());
        if head[0] != 0x06 || len > self.size.saturating_sub(at + 9) {
            return Err("not a chunk record (the file changed since it was read?)".into());
        }
        let mut body = vec![0u8; len as usize];
        self.file.read_exact(&mut body).map_err(|e| e.to_string())?;
        if let Some(why) = crate::mcap_bounds::chunk_problem(&body) {
            return Err(why);
        }
        let Record::Chunk { header, data } =
            mcap::parse_record(0x06, &body).map_err(|e| e.to_string())?
        else {
            return Err("not a chunk record".into());
        };
        let reader = mcap::read::ChunkReader::new(header, &data).map_err(|e| e.to_string())?;
        let mut out = Vec::new();
        for r in reader {
            out.push(match r.map_err(|e| e.to_string())? {
                Record::Message { data, .. } => Some(data.into_owned()),
                _ => None,
            });
        }
        Ok(out)
    }
}

/// Reads and decodes a recording completely; an unfinished or damaged file is an error
/// (naming the file) unless `allow_unfinished`.
pub fn load(path: &Path, allow_unfinished: bool) -> Result<(Scan, Streams), ReadError> {
    load_with(path, allow_unfinished, Images::Keep)
}

/// [`load`], keeping of the camera frames what `images` says.
pub fn load_with(
    path: &Path,
    allow_unfinished: bool,
    images: Images,
) -> Result<(Scan, Streams), ReadError> {
    let mut st = Streams {
        images,
        ..Streams::default()
    };
    let scan = scan_file(path, Some(&mut st))?;
    if let Some(e) = &scan.error {
        if !allow_unfinished || scan.channels.is_empty() {
            return Err(ReadError::Damaged {
                path: path.to_owned(),
                reason: e.clone(),
            });
        }
    }
    if !scan.finished && !allow_unfinished {
        return Err(ReadError::Unfinished {
            path: path.to_owned(),
        });
    }
    st.wrench_raw = st.input.wrench.clone();
    Ok((scan, st))
}

/// The label of an episode: session.json entry if given, else the file's metadata, else
/// the last label event.
pub fn label_of(scan: &Scan, streams: Option<&Streams>) -> rec::Label {
    if let Some(l) = scan.label() {
        return l;
    }
    if let Some(st) = streams {
        for (_, e) in st.events.iter().rev() {
            match e.as_str() {
                "success" => return rec::Label::Success,
                "failure" => return rec::Label::Failure,
                "discard" => return rec::Label::Discarded,
                _ => {}
            }
        }
    }
    rec::Label::Unlabelled
}

/// One recording found among the inputs.
#[derive(Clone, Debug)]
pub struct Found {
    pub path: PathBuf,
    /// Session name: the session.json's, else the parent folder's name.
    pub session: String,
    /// Label from session.json, when there is one.
    pub index_label: Option<rec::Label>,
    /// Why the folder's session.json could not be read, when it could not: its files
    /// are still found (their labels then come from the files), and the caller says so.
    pub index_error: Option<String>,
}

/// Expands files and folders (session folders with `session.json`, or any folder of
/// `.mcap` files, searched recursively) into a sorted list of recordings.
pub fn discover(inputs: &[PathBuf]) -> Result<Vec<Found>, ReadError> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            walk(p, &mut out)?;
        } else if p.exists() {
            out.push(Found {
                path: p.clone(),
                session: p
                    .parent()
                    .and_then(|d| d.file_name())
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                index_label: None,
                index_error: None,
            });
        } else {
            return Err(ReadError::Missing { path: p.clone() });
        }
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    out.dedup_by(|a, b| a.path == b.path);
    Ok(out)
}

/// The folder's `session.json`, if it has one.
fn session_index(dir: &Path) -> Result<Option<rec::SessionIndex>, ReadError> {
    let p = dir.join(rec::SESSION_INDEX);
    if !p.exists() {
        return Ok(None);
    }
    let text = read_bytes(&p)?;
    serde_json::from_slice(&text)
        .map(Some)
        .map_err(|source| ReadError::SessionIndex { path: p, source })
}

fn walk(dir: &Path, out: &mut Vec<Found>) -> Result<(), ReadError> {
    // One damaged session.json must not hide every other recording of the inputs.
    let (index, index_error) = match session_index(dir) {
        Ok(i) => (i, None),
        Err(e @ ReadError::SessionIndex { .. }) => (None, Some(e.to_string())),
        Err(e) => return Err(e),
    };
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| ReadError::Io {
            path: dir.to_owned(),
            what: "cannot list",
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    let session = index.as_ref().map_or_else(
        || {
            dir.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        },
        |i| i.session.clone(),
    );
    for e in entries {
        if e.is_dir() {
            walk(&e, out)?;
        } else if e.extension().is_some_and(|x| x == "mcap") {
            let name = e.file_name().map(|n| n.to_string_lossy().into_owned());
            let index_label = index.as_ref().and_then(|i| {
                i.episodes
                    .iter()
                    .find(|ep| Some(&ep.file) == name.as_ref())
                    .map(|ep| ep.label)
            });
            out.push(Found {
                path: e,
                session: session.clone(),
                index_label,
                index_error: index_error.clone(),
            });
        }
    }
    Ok(())
}
