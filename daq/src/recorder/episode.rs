//! One episode's MCAP file: `ros2` profile, `cdr` messages, `ros2msg` schemas from the
//! topic table, zstd chunks compressed on the writer thread, a chunk closed on every
//! [`EpisodeWriter::flush`] so a crash loses at most the open chunk.

use crate::config::RecorderConfig;
use mcap::records::{MessageHeader, Metadata};
use mcap::{McapError, WriteOptions, Writer};
use schemas::dvrk_names::DvrkTopic;
use schemas::topics::{Topic, PROFILE};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Why writing an episode failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error(
        "cannot create {path}: {source}; check that the output folder exists and is writable{hint}"
    )]
    Create {
        path: PathBuf,
        source: std::io::Error,
        hint: &'static str,
    },
    #[error("writing {path} failed: {source}{hint}")]
    Write {
        path: PathBuf,
        source: McapError,
        hint: &'static str,
    },
    #[error("encoding a {topic} message failed: {0}; this is a bug, report it", topic = .1)]
    Encode(schemas::cdr::CdrError, &'static str),
}

/// The hint for an I/O error (a full disk above all).
pub fn io_hint(e: &std::io::Error) -> &'static str {
    if e.raw_os_error() == Some(libc::ENOSPC) || e.raw_os_error() == Some(libc::EDQUOT) {
        "; the disk is full: free space (or point session.output_dir elsewhere) and start \
         a new episode — the episodes before are untouched, and this one is kept up to its \
         last closed chunk (`daq recover` restores it)"
    } else {
        ""
    }
}

fn mcap_hint(e: &McapError) -> &'static str {
    match e {
        McapError::Io(io) => io_hint(io),
        _ => "",
    }
}

/// Counts the bytes that reach the file layer.
pub struct Counting<W> {
    inner: W,
    bytes: Arc<AtomicU64>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// The MCAP write options of a recording.
pub fn write_options(cfg: &RecorderConfig) -> WriteOptions {
    let compression = match cfg.compression.as_str() {
        "none" => None,
        _ => Some(mcap::Compression::Zstd),
    };
    WriteOptions::new()
        .profile(PROFILE)
        .library(format!("forceact-daq/{}", env!("CARGO_PKG_VERSION")))
        .compression(compression)
        .compression_level(cfg.compression_level)
        .compression_threads(cfg.compression_threads)
        .chunk_size(Some(cfg.chunk_size_kib.max(1) * 1024))
}

/// A channel of a recording: one of forceact's topics, or one of the dvrk_ros2-named
/// copies of the arms' streams (`[recorder] dvrk_names`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Forceact(Topic),
    Dvrk(DvrkTopic),
}

/// Channels of both tables.
const CHANNELS: usize = Topic::ALL.len() + DvrkTopic::COUNT;

impl From<Topic> for Channel {
    fn from(t: Topic) -> Channel {
        Channel::Forceact(t)
    }
}

impl From<DvrkTopic> for Channel {
    fn from(t: DvrkTopic) -> Channel {
        Channel::Dvrk(t)
    }
}

impl Channel {
    fn index(self) -> usize {
        match self {
            Channel::Forceact(t) => t as usize,
            Channel::Dvrk(t) => Topic::ALL.len() + t.index(),
        }
    }

    fn of_index(i: usize) -> Channel {
        match Topic::ALL.get(i) {
            Some(t) => Channel::Forceact(*t),
            None => {
                let k = i - Topic::ALL.len();
                let n = schemas::dvrk_names::DvrkKind::ALL.len();
                let arm = [schemas::Arm::Psm1, schemas::Arm::Psm2][k / n];
                Channel::Dvrk(DvrkTopic::new(
                    arm,
                    schemas::dvrk_names::DvrkKind::ALL[k % n],
                ))
            }
        }
    }

    fn name(self) -> String {
        match self {
            Channel::Forceact(t) => t.name().to_owned(),
            Channel::Dvrk(t) => t.name(),
        }
    }

    /// For error messages (no allocation).
    fn label(self) -> &'static str {
        match self {
            Channel::Forceact(t) => t.name(),
            Channel::Dvrk(t) => t.kind.suffix(),
        }
    }
}

/// An open episode file over any seekable writer (a file in daq; a failing writer in
/// the tests).
pub struct EpisodeWriter<W: Write + Seek> {
    path: PathBuf,
    w: Option<Writer<W>>,
    channels: [u16; CHANNELS],
    seq: [u32; CHANNELS],
    pub counts: [u64; CHANNELS],
    /// Smallest and largest `log_time` written (wall ns): the file's span, which the
    /// rings drained after the stop event may extend past it.
    pub log_span: Option<(u64, u64)>,
    buf: Vec<u8>,
    /// The first error; later writes are skipped.
    pub failed: Option<String>,
}

/// The episode file daq writes.
pub type FileEpisode = EpisodeWriter<Counting<BufWriter<File>>>;

/// Creates `path` (never overwriting) and opens an episode on it.
pub fn create_file(
    path: &Path,
    cfg: &RecorderConfig,
    topics: &[Topic],
    metadata: &[Metadata],
    bytes: Arc<AtomicU64>,
) -> Result<FileEpisode, WriteError> {
    let file = File::options()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|source| WriteError::Create {
            path: path.to_owned(),
            hint: io_hint(&source),
            source,
        })?;
    let w = Counting {
        inner: BufWriter::with_capacity(256 << 10, file),
        bytes,
    };
    EpisodeWriter::new(path, w, cfg, topics, metadata)
}

impl<W: Write + Seek> EpisodeWriter<W> {
    /// Writes the header, the schemas and channels of `topics` (others are added with
    /// their first message), and `metadata`.
    pub fn new(
        path: &Path,
        w: W,
        cfg: &RecorderConfig,
        topics: &[Topic],
        metadata: &[Metadata],
    ) -> Result<Self, WriteError> {
        let werr = |source: McapError| WriteError::Write {
            path: path.to_owned(),
            hint: mcap_hint(&source),
            source,
        };
        let mut writer = write_options(cfg).create(w).map_err(werr)?;
        let mut channels = [0u16; CHANNELS];
        for &t in topics {
            channels[t as usize] = add_channel(&mut writer, t.into()).map_err(werr)?;
        }
        for m in metadata {
            writer.write_metadata(m).map_err(werr)?;
        }
        Ok(EpisodeWriter {
            path: path.to_owned(),
            w: Some(writer),
            channels,
            seq: [0; CHANNELS],
            counts: [0; CHANNELS],
            log_span: None,
            buf: Vec::with_capacity(4096),
            failed: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn fail(&mut self, e: WriteError) -> WriteError {
        if self.failed.is_none() {
            self.failed = Some(e.to_string());
        }
        e
    }

    /// Encodes `msg` (CDR) and writes it on `topic` at `log_time` (wall ns). After a
    /// failure this does nothing and returns Ok (the failure is in [`Self::failed`]).
    #[inline]
    pub fn write<T: Serialize>(
        &mut self,
        topic: impl Into<Channel>,
        log_time: u64,
        msg: &T,
    ) -> Result<(), WriteError> {
        if self.failed.is_some() {
            return Ok(());
        }
        let topic = topic.into();
        let i = topic.index();
        if let Err(e) = schemas::cdr::encode(msg, &mut self.buf) {
            return Err(self.fail(WriteError::Encode(e, topic.label())));
        }
        let Some(w) = self.w.as_mut() else {
            return Ok(());
        };
        if self.channels[i] == 0 {
            // Channels not declared up front appear with their first message, so a
            // file never has an empty channel (host validate reads one as missing).
            match add_channel(w, topic) {
                Ok(id) => self.channels[i] = id,
                Err(source) => {
                    let e = WriteError::Write {
                        path: self.path.clone(),
                        hint: mcap_hint(&source),
                        source,
                    };
                    return Err(self.fail(e));
                }
            }
        }
        self.seq[i] = self.seq[i].wrapping_add(1);
        let header = MessageHeader {
            channel_id: self.channels[i],
            sequence: self.seq[i],
            log_time,
            publish_time: log_time,
        };
        match w.write_to_known_channel(&header, &self.buf) {
            Ok(()) => {
                self.counts[i] += 1;
                self.log_span = Some(match self.log_span {
                    Some((a, b)) => (a.min(log_time), b.max(log_time)),
                    None => (log_time, log_time),
                });
                Ok(())
            }
            Err(source) => {
                let e = WriteError::Write {
                    path: self.path.clone(),
                    hint: mcap_hint(&source),
                    source,
                };
                Err(self.fail(e))
            }
        }
    }

    /// Closes the open chunk and hands the bytes to the kernel (no fsync).
    pub fn flush(&mut self) -> Result<(), WriteError> {
        if self.failed.is_some() {
            return Ok(());
        }
        let Some(w) = self.w.as_mut() else {
            return Ok(());
        };
        if let Err(source) = w.flush() {
            let e = WriteError::Write {
                path: self.path.clone(),
                hint: mcap_hint(&source),
                source,
            };
            return Err(self.fail(e));
        }
        Ok(())
    }

    /// Writes the closing metadata, the summary and the footer; returns the inner
    /// writer. After an earlier failure, it tries no more writes and returns the
    /// first error.
    pub fn finish(mut self, metadata: &[Metadata]) -> Result<W, String> {
        if let Some(e) = self.failed.take() {
            // Dropping the writer tries to finish and ignores errors: nothing else to do.
            return Err(e);
        }
        let mut w = self
            .w
            .take()
            .ok_or_else(|| "episode already finished".to_string())?;
        let werr = |source: McapError| {
            WriteError::Write {
                path: self.path.clone(),
                hint: mcap_hint(&source),
                source,
            }
            .to_string()
        };
        for m in metadata {
            w.write_metadata(m).map_err(werr)?;
        }
        w.finish().map_err(werr)?;
        Ok(w.into_inner())
    }

    /// Messages written per topic name (topics with none are left out).
    pub fn message_counts(&self) -> BTreeMap<String, u64> {
        (0..CHANNELS)
            .filter(|i| self.counts[*i] > 0)
            .map(|i| (Channel::of_index(i).name(), self.counts[i]))
            .collect()
    }
}

/// Adds `c`'s schema and channel (ids start at 1, so 0 means "not yet"). A dvrk_ros2
/// channel has the schema and channel metadata (QoS) of forceact's own.
fn add_channel<W: Write + Seek>(w: &mut Writer<W>, c: Channel) -> Result<u16, McapError> {
    let schema_name = match c {
        Channel::Forceact(t) => t.schema_name(),
        Channel::Dvrk(t) => t.schema_name(),
    };
    let text = schemas::ros2msg::schema_text(schema_name).expect("every topic's type is defined");
    let schema = w.add_schema(
        schema_name,
        schemas::topics::SCHEMA_ENCODING,
        text.as_bytes(),
    )?;
    let metadata = match c {
        Channel::Forceact(t) => t.channel_metadata(),
        Channel::Dvrk(_) => BTreeMap::from([(
            schemas::topics::QOS_METADATA_KEY.to_owned(),
            schemas::topics::QOS_PROFILES.to_owned(),
        )]),
    };
    w.add_channel(
        schema,
        &c.name(),
        schemas::topics::MESSAGE_ENCODING,
        &metadata,
    )
}

/// Finishes a file episode and fsyncs it.
pub fn finish_file(ep: FileEpisode, metadata: &[Metadata]) -> Result<(), String> {
    let path = ep.path().to_owned();
    let counting = ep.finish(metadata)?;
    let file = counting.inner.into_inner().map_err(|e| {
        format!(
            "writing {}: {}{}",
            path.display(),
            e.error(),
            io_hint(e.error())
        )
    })?;
    file.sync_all()
        .map_err(|e| format!("fsync {}: {e}{}", path.display(), io_hint(&e)))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    /// A writer that fails with ENOSPC once `limit` bytes were written.
    struct Full {
        inner: Cursor<Vec<u8>>,
        limit: usize,
    }

    impl Write for Full {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if self.inner.position() as usize + buf.len() > self.limit {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            self.inner.write(buf)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for Full {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.inner.seek(pos)
        }
    }

    fn wrench(t: u64) -> schemas::msgs::geometry_msgs::WrenchStamped {
        let s = schemas::WrenchSample {
            t_mono_ns: t,
            force: [1.0, 2.0, 3.0],
            ..Default::default()
        };
        schemas::convert::wrench_stamped(
            &s,
            "ati_ft",
            schemas::clock::WallOffset {
                offset_ns: 0,
                uncertainty_ns: 0,
            },
        )
    }

    #[test]
    fn full_disk_is_reported_and_closed_chunks_survive() {
        let cfg = RecorderConfig::default();
        let w = Full {
            inner: Cursor::new(Vec::new()),
            limit: 64 << 10,
        };
        let mut ep =
            EpisodeWriter::new(Path::new("x.mcap"), w, &cfg, &[Topic::AtiWrench], &[]).unwrap();
        let mut err = None;
        let mut flushed_before = 0;
        for i in 0..100_000u64 {
            if let Err(e) = ep.write(Topic::AtiWrench, i * 1_250_000, &wrench(i)) {
                err = Some(e.to_string());
                break;
            }
            if i % 500 == 499 {
                if let Err(e) = ep.flush() {
                    err = Some(e.to_string());
                    break;
                }
                flushed_before = i + 1;
            }
        }
        let err = err.expect("the writer must fail");
        assert!(err.contains("disk is full"), "{err}");
        assert!(ep.failed.is_some());
        // Later writes are skipped, not panics.
        ep.write(Topic::AtiWrench, 0, &wrench(0)).unwrap();
        let Err(e) = ep.finish(&[]) else {
            panic!("finish after a failure must report it")
        };
        assert!(e.contains("disk is full"));
        assert!(flushed_before > 0);
    }

    #[test]
    fn round_trip() {
        let cfg = RecorderConfig::default();
        let mut ep = EpisodeWriter::new(
            Path::new("x.mcap"),
            Cursor::new(Vec::new()),
            &cfg,
            &[Topic::AtiWrench],
            &[Metadata {
                name: "m".into(),
                metadata: BTreeMap::from([("k".into(), "v".into())]),
            }],
        )
        .unwrap();
        for i in 0..1000u64 {
            ep.write(Topic::AtiWrench, i, &wrench(i)).unwrap();
        }
        assert_eq!(ep.message_counts()["/ati/wrench"], 1000);
        let bytes = ep.finish(&[]).unwrap().into_inner();
        let n = mcap::MessageStream::new(&bytes).unwrap().count();
        assert_eq!(n, 1000);
    }
}
