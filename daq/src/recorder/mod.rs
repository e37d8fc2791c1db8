//! The recorder: one writer thread reads every ring and writes one MCAP per episode.
//!
//! - It never slows a driver: it is one more ring reader. If it falls behind, the ring
//!   tells it how many samples it lost (`lost_before`); those are counted per stream,
//!   shown by the monitor, written to `/diagnostics` and into the episode's
//!   `forceact.episode` metadata as `dropped:<topic>`.
//! - Messages: CDR (`schemas::cdr`) into one reused buffer per message; `log_time` =
//!   `publish_time` = header stamp = arrival stamp mapped onto wall time with the
//!   session's one offset.
//! - Crash safety: the open chunk is closed every `flush_interval_ms` (and the bytes
//!   handed to the kernel), so a crash or `kill -9` loses at most that much; the file is
//!   fsynced when the episode ends.
//! - Every second, while recording: `/diagnostics` (DiagnosticArray: per stream rate,
//!   expected rate, recorder drops, device losses, arrival jitter p50/p99/max).
//! - A write error (a full disk) ends the episode as far as it can: the error is
//!   reported, the file keeps its closed chunks, other episodes are untouched. The
//!   recorder also ends an episode itself when free space falls under `min_free_mib`.

pub mod episode;
pub mod recover;
pub mod stats;

use crate::config::RecorderConfig;
use crate::live::{Live, StreamLive};
use crate::rig::Rig;
use crate::ring::{Reader, Start};
use episode::FileEpisode;
use mcap::records::Metadata;
use schemas::clock::{mono_now_ns, WallOffset};
use schemas::msgs::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use schemas::msgs::forceact_msgs::{AtiStatus, CommandSent};
use schemas::msgs::geometry_msgs::WrenchStamped;
use schemas::msgs::sensor_msgs::JointState;
use schemas::recording as rec;
use schemas::topics::Topic;
use schemas::{Arm, ArmStateSample, CommandSample, EpisodeEvent, JointSample, WrenchSample};
use stats::StreamCounters;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// How long after the stop stamp the recorder keeps reading, so samples stamped before
/// the stop that were still in flight make it into the file; the rig's largest latency
/// offset is added (a frame stamped before the stop arrives that much later).
const STOP_GRACE_NS: u64 = 30_000_000;

/// What the session asks of the recorder.
pub enum Command {
    /// Open `path` and record samples stamped at or after `start_mono_ns`.
    Start {
        episode: u32,
        path: PathBuf,
        start_mono_ns: u64,
        metadata: Vec<Metadata>,
        reply: Sender<Result<(), String>>,
    },
    /// Record samples stamped up to `stop_mono_ns`, then close the file.
    Stop {
        stop_mono_ns: u64,
        label: rec::Label,
        /// More keys for the episode's end record ([`rec::META_EPISODE`]).
        extra: BTreeMap<String, String>,
    },
    Shutdown,
}

/// What the recorder tells the session.
#[derive(Debug)]
pub enum Event {
    /// An episode file was closed (possibly after an error).
    Closed {
        episode: u32,
        file: String,
        start_mono_ns: u64,
        stop_mono_ns: u64,
        messages: BTreeMap<String, u64>,
        /// Wall ns of the file's first and last message.
        log_span_ns: Option<[u64; 2]>,
        dropped: BTreeMap<String, u64>,
        /// Per stream: `[p50, p99, max]` arrival jitter, µs.
        jitter_us: BTreeMap<String, [f64; 3]>,
        /// Device-reported losses during the episode (RDT sequence gaps), per stream.
        device_lost: BTreeMap<String, u64>,
        /// Coverage, duplicates and foreign datagrams, per stream.
        streams: BTreeMap<String, rec::StreamHealth>,
        error: Option<String>,
        /// What ended it (the recorder itself on a write error or low disk).
        ended_by: rec::EndedBy,
    },
}

/// A running recorder thread.
pub struct Recorder {
    tx: Sender<Command>,
    thread: Option<JoinHandle<()>>,
    pub bytes: Arc<AtomicU64>,
}

impl Recorder {
    /// Attaches readers to every ring of `rig` (at their next sample) and starts the
    /// writer thread.
    pub fn start(
        rig: &Rig,
        cfg: RecorderConfig,
        wall: WallOffset,
        out_dir: PathBuf,
        live: Arc<Mutex<Live>>,
        events: Sender<Event>,
    ) -> std::io::Result<Recorder> {
        let (tx, rx) = std::sync::mpsc::channel();
        let bytes = Arc::new(AtomicU64::new(0));
        let mut inputs = Inputs {
            wrench: None,
            arms: Vec::new(),
            cameras: Vec::new(),
            episode: rig.episode_handle.reader(Start::Next),
        };
        for c in &rig.cameras {
            match crate::ring::FrameReader::open(&c.path, Start::Next) {
                Ok(r) => {
                    let max = r.max_frame_bytes();
                    inputs.cameras.push(CamIn {
                        eye: c.eye,
                        r,
                        buf: Vec::with_capacity(max),
                        c: StreamCounters::new(
                            match c.eye {
                                schemas::Eye::Left => "/camera/left",
                                schemas::Eye::Right => "/camera/right",
                            },
                            c.expected_fps,
                        ),
                        frame_id: c.frame_id.clone(),
                        bad: 0,
                    })
                }
                Err(e) => tracing::error!(
                    "camera {:?}: cannot open its frame pool {}: {e}",
                    c.eye,
                    c.path.display()
                ),
            }
        }
        if let Some(w) = &rig.wrench {
            inputs.wrench = Some(WrenchIn {
                r: w.handle.reader(Start::Next),
                c: StreamCounters::new("/ati/wrench", w.expected_hz),
                stats: w.stats.clone(),
                frame_id: w.frame_id.clone(),
                hw: w.sensor.to_string(),
                msg: WrenchStamped::default(),
                status: AtiStatus::default(),
                last: WrenchSample::default(),
                at_start: DriverCounts::default(),
                spark_next: 0,
            });
        }
        for a in &rig.arms {
            let n = a.arm.name().to_lowercase();
            inputs.arms.push(ArmIn {
                arm: a.arm,
                measured: a.measured.reader(Start::Next),
                setpoint: a.setpoint.reader(Start::Next),
                state: a.state.reader(Start::Next),
                sent: a.sent.reader(Start::Next),
                c_measured: StreamCounters::new(&format!("/{n}/measured_js"), a.expected_hz),
                c_setpoint: StreamCounters::new(&format!("/{n}/setpoint_js"), a.expected_hz),
                c_state: StreamCounters::new(&format!("/{n}/operating_state"), 0.0),
                c_sent: StreamCounters::new(&format!("/{n}/servo_jp"), 0.0),
                pose: a.pose.as_ref().map(|p| p.reader(Start::Next)),
                c_pose: StreamCounters::new(&format!("/{n}/measured_cp"), a.expected_hz),
                pose_msg: schemas::msgs::geometry_msgs::PoseStamped {
                    // dVRK's reference frame of the arm's measured_cp.
                    header: schemas::msgs::std_msgs::Header {
                        frame_id: format!("{}_base", a.arm.name()),
                        ..Default::default()
                    },
                    ..Default::default()
                },
                stats: a.stats.clone(),
                hw: a.endpoint.clone(),
                js: JointState::default(),
                cmd: CommandSent::default(),
                state_msg: Default::default(),
                last: JointSample::default(),
                last_state: ArmStateSample::default(),
                at_start: DriverCounts::default(),
                dvrk: cfg.dvrk_names.then(DvrkMirror::default),
            });
        }
        let stop_grace_ns = STOP_GRACE_NS + rig.latency.max_ns();
        let thread = {
            let bytes = bytes.clone();
            std::thread::Builder::new()
                .name("recorder".into())
                .spawn(move || {
                    let mut w = Worker {
                        cfg,
                        stop_grace_ns,
                        wall,
                        out_dir,
                        inputs,
                        ep: None,
                        bytes,
                        live,
                        events,
                    };
                    w.run(rx)
                })?
        };
        Ok(Recorder {
            tx,
            thread: Some(thread),
            bytes,
        })
    }

    /// Opens an episode file; returns when it is open (or could not be).
    pub fn start_episode(
        &self,
        episode: u32,
        path: PathBuf,
        start_mono_ns: u64,
        metadata: Vec<Metadata>,
    ) -> Result<(), String> {
        let (reply, rx) = std::sync::mpsc::channel();
        self.tx
            .send(Command::Start {
                episode,
                path,
                start_mono_ns,
                metadata,
                reply,
            })
            .map_err(|_| "the recorder thread is gone (see the log)".to_string())?;
        rx.recv_timeout(Duration::from_secs(10))
            .map_err(|_| "the recorder did not answer".to_string())?
    }

    /// Ends the episode at `stop_mono_ns`; an [`Event::Closed`] follows.
    pub fn stop_episode(
        &self,
        stop_mono_ns: u64,
        label: rec::Label,
        extra: BTreeMap<String, String>,
    ) {
        let _ = self.tx.send(Command::Stop {
            stop_mono_ns,
            label,
            extra,
        });
    }

    /// Closes any open episode and joins the thread.
    pub fn shutdown(&mut self) {
        let _ = self.tx.send(Command::Shutdown);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.shutdown();
    }
}

struct WrenchIn {
    r: Reader<WrenchSample>,
    c: StreamCounters,
    stats: Arc<crate::drivers::ati::AtiStats>,
    frame_id: String,
    hw: String,
    msg: WrenchStamped,
    status: AtiStatus,
    last: WrenchSample,
    /// The driver's counts when the episode started.
    at_start: DriverCounts,
    spark_next: u64,
}

/// The monitor's line for an arm's commands: what was sent, and why any were withheld.
fn command_summary(s: &crate::drivers::dvrk::PsmStatsSnapshot) -> String {
    let mut line = format!("sent {}", s.commands_sent);
    if s.command_rivals > 0 {
        line += &format!(
            "  WITHHELD: {} other publisher(s) on the command topics",
            s.command_rivals
        );
    }
    if s.commands_contested > 0 {
        line += &format!("  contested {}", s.commands_contested);
    }
    if s.commands_not_enabled > 0 {
        line += &format!("  not ENABLED {}", s.commands_not_enabled);
    }
    line
}

/// What a driver counted, at one moment: episode figures are differences of two.
#[derive(Clone, Copy, Debug, Default)]
struct DriverCounts {
    lost: u64,
    duplicates: u64,
    foreign: u64,
    /// Commands withheld: the arm was not ENABLED / another node published commands.
    not_enabled: u64,
    contested: u64,
}

impl DriverCounts {
    fn ati(s: &crate::drivers::ati::AtiStats) -> Self {
        DriverCounts {
            lost: s.lost.load(Ordering::Relaxed),
            duplicates: s.duplicates.load(Ordering::Relaxed),
            foreign: s.foreign.load(Ordering::Relaxed),
            not_enabled: 0,
            contested: 0,
        }
    }

    fn psm(s: &crate::drivers::dvrk::PsmStats) -> Self {
        DriverCounts {
            lost: s.lost.load(Ordering::Relaxed),
            duplicates: s.stale.load(Ordering::Relaxed),
            foreign: s.foreign.load(Ordering::Relaxed),
            not_enabled: s.commands_not_enabled.load(Ordering::Relaxed),
            contested: s.commands_contested.load(Ordering::Relaxed),
        }
    }

    fn since(self, start: DriverCounts) -> DriverCounts {
        DriverCounts {
            lost: self.lost.saturating_sub(start.lost),
            duplicates: self.duplicates.saturating_sub(start.duplicates),
            foreign: self.foreign.saturating_sub(start.foreign),
            not_enabled: self.not_enabled.saturating_sub(start.not_enabled),
            contested: self.contested.saturating_sub(start.contested),
        }
    }
}

struct ArmIn {
    arm: Arm,
    measured: Reader<JointSample>,
    setpoint: Reader<JointSample>,
    state: Reader<ArmStateSample>,
    sent: Reader<CommandSample>,
    c_measured: StreamCounters,
    c_setpoint: StreamCounters,
    c_state: StreamCounters,
    c_sent: StreamCounters,
    /// `measured_cp`, where the transport delivers it.
    pose: Option<Reader<schemas::PoseSample>>,
    c_pose: StreamCounters,
    pose_msg: schemas::msgs::geometry_msgs::PoseStamped,
    stats: Arc<crate::drivers::dvrk::PsmStats>,
    hw: String,
    js: JointState,
    cmd: CommandSent,
    state_msg: schemas::msgs::forceact_msgs::ArmState,
    last: JointSample,
    last_state: ArmStateSample,
    /// The driver's counts when the episode started.
    at_start: DriverCounts,
    /// The dvrk_ros2-named copies' messages, when they are recorded
    /// (`[recorder] dvrk_names`).
    dvrk: Option<DvrkMirror>,
}

/// Messages of an arm's dvrk_ros2-named copies, kept so that their buffers are reused.
#[derive(Default)]
struct DvrkMirror {
    arm: JointState,
    jaw: JointState,
    state: schemas::msgs::crtk_msgs::OperatingState,
    hold: schemas::msgs::std_msgs::Empty,
}

impl DvrkMirror {
    /// A joint state (measured or setpoint) as the arm's and the jaw's messages.
    fn joints<W: std::io::Write + std::io::Seek>(
        &mut self,
        w: &mut episode::EpisodeWriter<W>,
        arm: Arm,
        kind: schemas::JointKind,
        log_time: u64,
        js: &JointState,
    ) {
        use schemas::dvrk_names::{split_joints_into, DvrkKind, DvrkTopic};
        if !split_joints_into(js, &mut self.arm, &mut self.jaw) {
            return;
        }
        let (a, j) = match kind {
            schemas::JointKind::Measured => (DvrkKind::MeasuredJs, DvrkKind::JawMeasuredJs),
            schemas::JointKind::Setpoint => (DvrkKind::SetpointJs, DvrkKind::JawSetpointJs),
        };
        let _ = w.write(DvrkTopic::new(arm, a), log_time, &self.arm);
        let _ = w.write(DvrkTopic::new(arm, j), log_time, &self.jaw);
    }

    /// A command as dvrk_ros2's command topics carry it.
    fn command<W: std::io::Write + std::io::Seek>(
        &mut self,
        w: &mut episode::EpisodeWriter<W>,
        arm: Arm,
        log_time: u64,
        c: &CommandSent,
    ) {
        use schemas::dvrk_names::{command_into, DvrkCommand, DvrkKind, DvrkTopic};
        match command_into(c, &mut self.arm, &mut self.jaw) {
            Some(DvrkCommand::Joints { arm: a, jaw: j }) => {
                let _ = w.write(DvrkTopic::new(arm, a), log_time, &self.arm);
                let _ = w.write(DvrkTopic::new(arm, j), log_time, &self.jaw);
            }
            Some(DvrkCommand::Hold) => {
                let _ = w.write(DvrkTopic::new(arm, DvrkKind::Hold), log_time, &self.hold);
            }
            None => {}
        }
    }
}

struct CamIn {
    eye: schemas::Eye,
    r: crate::ring::FrameReader<schemas::FrameMeta>,
    buf: Vec<u8>,
    c: StreamCounters,
    frame_id: String,
    bad: u64,
}

struct Inputs {
    wrench: Option<WrenchIn>,
    arms: Vec<ArmIn>,
    cameras: Vec<CamIn>,
    episode: Reader<EpisodeEvent>,
}

struct Open {
    episode: u32,
    w: FileEpisode,
    start: u64,
    stop: Option<(u64, rec::Label)>,
    /// More keys for the end record, given at the stop.
    extra: BTreeMap<String, String>,
    ended_by: rec::EndedBy,
}

struct Worker {
    cfg: RecorderConfig,
    /// [`STOP_GRACE_NS`] plus the rig's largest latency offset.
    stop_grace_ns: u64,
    wall: WallOffset,
    out_dir: PathBuf,
    inputs: Inputs,
    ep: Option<Open>,
    bytes: Arc<AtomicU64>,
    live: Arc<Mutex<Live>>,
    events: Sender<Event>,
}

/// Whether a sample stamped `t` belongs to the open episode.
#[inline]
fn in_episode(ep: &Option<Open>, t: u64) -> bool {
    match ep {
        Some(o) => t >= o.start && o.stop.is_none_or(|(s, _)| t <= s) && o.w.failed.is_none(),
        None => false,
    }
}

/// At most this many samples per ring per pass, so one busy ring cannot starve the
/// others.
const BATCH: usize = 4096;

impl Worker {
    fn run(&mut self, rx: Receiver<Command>) {
        let flush_every = self.cfg.flush_interval_ms * 1_000_000;
        let mut next_flush = mono_now_ns() + flush_every;
        let mut window_start = mono_now_ns();
        let mut next_live = window_start + 100_000_000;
        loop {
            loop {
                match rx.try_recv() {
                    Ok(Command::Start {
                        episode,
                        path,
                        start_mono_ns,
                        metadata,
                        reply,
                    }) => {
                        let r = self.open(episode, path, start_mono_ns, &metadata);
                        let _ = reply.send(r);
                    }
                    Ok(Command::Stop {
                        stop_mono_ns,
                        label,
                        extra,
                    }) => {
                        if let Some(o) = &mut self.ep {
                            o.stop.get_or_insert((stop_mono_ns, label));
                            o.extra = extra;
                        }
                    }
                    Ok(Command::Shutdown) | Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                        if let Some(o) = &mut self.ep {
                            o.stop
                                .get_or_insert((mono_now_ns(), rec::Label::Unlabelled));
                        }
                        self.drain();
                        self.close();
                        return;
                    }
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                }
            }
            let n = self.drain();
            let now = mono_now_ns();
            if now >= next_flush {
                next_flush = now + flush_every;
                if let Some(o) = &mut self.ep {
                    if let Err(e) = o.w.flush() {
                        tracing::error!("{e}");
                    }
                }
            }
            if let Some(o) = &mut self.ep {
                let failed = o.w.failed.is_some();
                if failed && o.stop.is_none() {
                    o.ended_by = rec::EndedBy::WriteError;
                    o.stop = Some((now, rec::Label::Unlabelled));
                }
                if o.stop.is_some_and(|(s, _)| now >= s + self.stop_grace_ns) || failed {
                    self.close();
                }
            }
            if now >= next_live {
                next_live = now + 100_000_000;
                self.update_live();
            }
            if now >= window_start + 1_000_000_000 {
                let secs = (now - window_start) as f64 / 1e9;
                window_start = now;
                self.diagnostics(now);
                self.check_disk(now);
                self.each_counter(|c| c.close_window(secs));
            }
            if n == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }

    fn each_counter(&mut self, mut f: impl FnMut(&mut StreamCounters)) {
        if let Some(w) = &mut self.inputs.wrench {
            f(&mut w.c);
        }
        for a in &mut self.inputs.arms {
            f(&mut a.c_measured);
            f(&mut a.c_setpoint);
            f(&mut a.c_state);
            f(&mut a.c_sent);
            if a.pose.is_some() {
                f(&mut a.c_pose);
            }
        }
        for c in &mut self.inputs.cameras {
            f(&mut c.c);
        }
    }

    /// Channels declared when an episode opens: the streams that always flow. The
    /// others (commands, cameras) appear with their first message.
    fn topics(&self) -> Vec<Topic> {
        let mut t = vec![Topic::Episode, Topic::Diagnostics];
        if self.inputs.wrench.is_some() {
            t.extend([Topic::AtiWrench, Topic::AtiStatus]);
        }
        for a in &self.inputs.arms {
            t.extend([
                Topic::joints(a.arm, schemas::JointKind::Measured),
                Topic::joints(a.arm, schemas::JointKind::Setpoint),
                Topic::operating_state(a.arm),
            ]);
        }
        t
    }

    fn open(
        &mut self,
        episode: u32,
        path: PathBuf,
        start: u64,
        metadata: &[Metadata],
    ) -> Result<(), String> {
        if self.ep.is_some() {
            return Err("an episode is already being recorded".into());
        }
        let topics = self.topics();
        let w = episode::create_file(&path, &self.cfg, &topics, metadata, self.bytes.clone())
            .map_err(|e| e.to_string())?;
        if let Some(wi) = &mut self.inputs.wrench {
            wi.at_start = DriverCounts::ati(&wi.stats);
        }
        for a in &mut self.inputs.arms {
            a.at_start = DriverCounts::psm(&a.stats);
        }
        self.each_counter(|c| c.start_episode());
        self.ep = Some(Open {
            episode,
            w,
            start,
            stop: None,
            extra: BTreeMap::new(),
            ended_by: rec::EndedBy::Operator,
        });
        Ok(())
    }

    fn close(&mut self) {
        let Some(mut o) = self.ep.take() else { return };
        let (stop, label) = o.stop.unwrap_or((mono_now_ns(), rec::Label::Unlabelled));
        let mut dropped = BTreeMap::new();
        let mut jitter = BTreeMap::new();
        let mut device_lost = BTreeMap::new();
        let mut meta = BTreeMap::from([
            (rec::KEY_EPISODE.to_owned(), o.episode.to_string()),
            (rec::KEY_LABEL.to_owned(), label.as_str().to_owned()),
            (rec::KEY_ENDED_BY.to_owned(), o.ended_by.as_str().to_owned()),
            (
                rec::KEY_START_NS.to_owned(),
                self.wall.to_wall_ns(o.start).to_string(),
            ),
            (
                rec::KEY_STOP_NS.to_owned(),
                self.wall.to_wall_ns(stop).to_string(),
            ),
        ]);
        let mut put = |c: &StreamCounters| {
            dropped.insert(c.name.clone(), c.episode_lost);
            meta.insert(format!("dropped:{}", c.name), c.episode_lost.to_string());
            if c.jitter_episode.count() > 0 {
                let s = c.jitter_episode.summary();
                jitter.insert(c.name.clone(), s);
                meta.insert(
                    format!("jitter_us:{}", c.name),
                    format!("p50={} p99={} max={}", s[0], s[1], s[2]),
                );
            }
        };
        if let Some(w) = &self.inputs.wrench {
            put(&w.c);
        }
        for a in &self.inputs.arms {
            put(&a.c_measured);
            put(&a.c_setpoint);
            put(&a.c_state);
            put(&a.c_sent);
            if a.pose.is_some() {
                put(&a.c_pose);
            }
        }
        for c in &self.inputs.cameras {
            put(&c.c);
        }
        let mut streams: BTreeMap<String, rec::StreamHealth> = BTreeMap::new();
        let episode_start = o.start;
        let mut cover = |c: &StreamCounters, meta: &mut BTreeMap<String, String>| {
            let rel = |t: u64| (t != 0).then(|| t.saturating_sub(episode_start) as f64 / 1e9);
            let h = streams.entry(c.name.clone()).or_default();
            h.first_s = rel(c.episode_first_t);
            h.last_s = rel(c.episode_last_t);
            meta.insert(
                format!("coverage:{}", c.name),
                match (h.first_s, h.last_s) {
                    (Some(a), Some(b)) => format!("{a:.3}-{b:.3}"),
                    _ => "none".into(),
                },
            );
        };
        if let Some(w) = &self.inputs.wrench {
            cover(&w.c, &mut meta);
        }
        for a in &self.inputs.arms {
            cover(&a.c_measured, &mut meta);
            cover(&a.c_setpoint, &mut meta);
        }
        for c in &self.inputs.cameras {
            cover(&c.c, &mut meta);
        }
        let mut counted = |name: &str, d: DriverCounts, meta: &mut BTreeMap<String, String>| {
            device_lost.insert(name.to_owned(), d.lost);
            let h = streams.entry(name.to_owned()).or_default();
            (h.duplicates, h.foreign) = (d.duplicates, d.foreign);
            meta.insert(format!("device_lost:{name}"), d.lost.to_string());
            meta.insert(format!("duplicates:{name}"), d.duplicates.to_string());
            meta.insert(format!("foreign:{name}"), d.foreign.to_string());
        };
        if let Some(w) = &self.inputs.wrench {
            counted(
                &w.c.name,
                DriverCounts::ati(&w.stats).since(w.at_start),
                &mut meta,
            );
        }
        for a in &self.inputs.arms {
            let d = DriverCounts::psm(&a.stats).since(a.at_start);
            counted(&a.c_measured.name, d, &mut meta);
            // Commands the transport withheld (ROS 2): a reader of the episode sees why
            // the arm did not follow the runner.
            let sent = &a.c_sent.name;
            meta.insert(
                format!("commands_not_enabled:{sent}"),
                d.not_enabled.to_string(),
            );
            meta.insert(
                format!("commands_contested:{sent}"),
                d.contested.to_string(),
            );
        }
        // A camera has no sequence number: what its own clock says it skipped.
        for c in &self.inputs.cameras {
            let n = c.c.episode_skipped();
            streams.entry(c.c.name.clone()).or_default().skipped = n;
            meta.insert(format!("skipped:{}", c.c.name), n.to_string());
        }
        meta.extend(std::mem::take(&mut o.extra));
        let messages = o.w.message_counts();
        let log_span_ns = o.w.log_span.map(|(a, b)| [a, b]);
        let file =
            o.w.path()
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default();
        let error = episode::finish_file(
            o.w,
            &[Metadata {
                name: rec::META_EPISODE.into(),
                metadata: meta,
            }],
        )
        .err();
        if let Some(e) = &error {
            tracing::error!("episode {}: {e}", o.episode);
        }
        let _ = self.events.send(Event::Closed {
            episode: o.episode,
            file,
            start_mono_ns: o.start,
            stop_mono_ns: stop,
            messages,
            log_span_ns,
            dropped,
            jitter_us: jitter,
            device_lost,
            streams,
            error,
            ended_by: o.ended_by,
        });
    }

    /// Reads every ring once (up to [`BATCH`] each); returns samples read.
    fn drain(&mut self) -> usize {
        let wall = self.wall;
        let ep = &mut self.ep;
        let mut n = 0;
        if let Some(wi) = &mut self.inputs.wrench {
            n += drain_wrench(wi, ep, wall);
        }
        for a in &mut self.inputs.arms {
            n += drain_arm(a, ep, wall);
        }
        for cam in &mut self.inputs.cameras {
            n += drain_camera(cam, ep, wall);
        }
        n + drain_events(&mut self.inputs.episode, ep, wall)
    }

    fn stream_live(&self) -> Vec<StreamLive> {
        let mut v = Vec::new();
        if let Some(w) = &self.inputs.wrench {
            let s = w.stats.snapshot();
            let f = w.last.force;
            let mag = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            v.push(StreamLive {
                name: w.c.name.clone(),
                expected_hz: w.c.expected_hz,
                rate_hz: w.c.rate_hz,
                recorder_lost: w.c.lost,
                device_lost: s.lost,
                rejected: s.malformed + s.foreign + s.duplicates + s.out_of_order,
                latest: format!(
                    "|F| {mag:6.3} N  F [{:+.3} {:+.3} {:+.3}]",
                    f[0], f[1], f[2]
                ),
                jitter_us: w.c.jitter_window.summary(),
            });
        }
        for a in &self.inputs.arms {
            let s = a.stats.snapshot();
            let p = a.last.position;
            let state = a
                .last_state
                .state()
                .map_or("?", |st| st.as_crtk())
                .to_owned();
            v.push(StreamLive {
                name: a.c_measured.name.clone(),
                expected_hz: a.c_measured.expected_hz,
                rate_hz: a.c_measured.rate_hz,
                recorder_lost: a.c_measured.lost,
                device_lost: s.lost,
                rejected: s.malformed + s.foreign + s.invalid + s.wrong_shape,
                latest: {
                    let mut l = format!(
                        "{state} q [{:+.2} {:+.2} {:+.3} {:+.2} {:+.2} {:+.2} | {:+.2}]",
                        p[0], p[1], p[2], p[3], p[4], p[5], p[6]
                    );
                    if s.wrong_type > 0 {
                        l += &format!("  WRONG TYPE on {} publisher(s), see log", s.wrong_type);
                    }
                    l
                },
                jitter_us: a.c_measured.jitter_window.summary(),
            });
            if a.c_sent.received > 0 {
                v.push(StreamLive {
                    name: a.c_sent.name.clone(),
                    expected_hz: 0.0,
                    rate_hz: a.c_sent.rate_hz,
                    recorder_lost: a.c_sent.lost,
                    device_lost: s.commands_lost,
                    rejected: s.commands_rejected
                        + s.commands_stale
                        + s.commands_not_enabled
                        + s.commands_contested,
                    latest: command_summary(&s),
                    jitter_us: [0.0; 3],
                });
            }
        }
        v
    }

    fn update_live(&mut self) {
        let streams = self.stream_live();
        let force = self.inputs.wrench.as_mut().map(|w| {
            let f = w.last.force;
            (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
        });
        let free = stats::disk_free(&self.out_dir);
        let bytes = self.bytes.load(Ordering::Relaxed);
        let mut l = self.live.lock().unwrap_or_else(|e| e.into_inner());
        l.streams = streams;
        if let Some(f) = force {
            l.push_force(f);
        }
        l.disk_free = free;
        l.bytes_written = bytes;
        l.cameras = self
            .inputs
            .cameras
            .iter()
            .map(|c| (c.c.name.clone(), c.c.rate_hz))
            .collect();
        if let Some(w) = &mut self.inputs.wrench {
            w.spark_next += 1;
        }
    }

    fn diagnostics(&mut self, now: u64) {
        let Some(o) = &mut self.ep else { return };
        if o.w.failed.is_some() || now < o.start {
            return;
        }
        let mut status = Vec::new();
        // The window's own rate: count / 1 s (close_window runs after this).
        let push = |status: &mut Vec<DiagnosticStatus>,
                    c: &StreamCounters,
                    hw: &str,
                    extra: Vec<KeyValue>| {
            let j = c.jitter_window.summary();
            let mut values = vec![
                KeyValue::new("rate_hz", format!("{:.1}", c.window as f64)),
                KeyValue::new("expected_hz", c.expected_hz),
                KeyValue::new("received", c.received),
                KeyValue::new("recorder_lost", c.lost),
                KeyValue::new("recorder_lost_window", c.window_lost),
                KeyValue::new("jitter_p50_us", j[0]),
                KeyValue::new("jitter_p99_us", j[1]),
                KeyValue::new("jitter_max_us", j[2]),
            ];
            values.extend(extra);
            // The window's rate is its count over ~1 s (the window closes after this).
            let rate = c.window as f64;
            let lv = if c.expected_hz > 0.0 && rate == 0.0 {
                DiagnosticStatus::STALE
            } else if c.window_lost > 0 || (c.expected_hz > 0.0 && rate < 0.95 * c.expected_hz) {
                DiagnosticStatus::WARN
            } else {
                DiagnosticStatus::OK
            };
            status.push(DiagnosticStatus {
                level: lv,
                name: format!("daq{}", c.name),
                message: match lv {
                    DiagnosticStatus::OK => "ok".into(),
                    DiagnosticStatus::STALE => "no data".into(),
                    _ => "rate low or samples lost".into(),
                },
                hardware_id: hw.to_owned(),
                values,
            });
        };
        if let Some(w) = &self.inputs.wrench {
            let s = w.stats.snapshot();
            push(
                &mut status,
                &w.c,
                &w.hw,
                vec![
                    KeyValue::new("device_lost", s.lost),
                    KeyValue::new("duplicates", s.duplicates),
                    KeyValue::new("out_of_order", s.out_of_order),
                    KeyValue::new("late", s.late),
                    KeyValue::new("implausible", s.implausible),
                    KeyValue::new("resyncs", s.resyncs),
                    KeyValue::new("malformed", s.malformed),
                    KeyValue::new("foreign", s.foreign),
                    KeyValue::new("restarts", s.restarts),
                    KeyValue::new("status_word", format!("{:#010x}", s.status)),
                ],
            );
        }
        for a in &self.inputs.arms {
            let s = a.stats.snapshot();
            push(
                &mut status,
                &a.c_measured,
                &a.hw,
                vec![
                    KeyValue::new("device_lost", s.lost),
                    KeyValue::new("duplicates", s.stale),
                    KeyValue::new("invalid", s.invalid),
                    KeyValue::new("malformed", s.malformed),
                    KeyValue::new("wrong_shape", s.wrong_shape),
                    KeyValue::new("jaw_mismatch", s.jaw_mismatch),
                    KeyValue::new("wrong_type", s.wrong_type),
                    KeyValue::new("foreign", s.foreign),
                    KeyValue::new("reclaims", s.reclaims),
                    KeyValue::new("clock_offset_ns", s.clock_offset_ns),
                ],
            );
            push(&mut status, &a.c_setpoint, &a.hw, Vec::new());
            push(
                &mut status,
                &a.c_sent,
                &a.hw,
                vec![
                    KeyValue::new("commands_sent", s.commands_sent),
                    KeyValue::new("commands_lost", s.commands_lost),
                    KeyValue::new("commands_rejected", s.commands_rejected),
                    KeyValue::new("commands_stale", s.commands_stale),
                    KeyValue::new("commands_not_enabled", s.commands_not_enabled),
                    KeyValue::new("commands_contested", s.commands_contested),
                    KeyValue::new("command_rivals", s.command_rivals),
                ],
            );
        }
        for c in &self.inputs.cameras {
            push(
                &mut status,
                &c.c,
                "",
                vec![KeyValue::new("undecodable_frames", c.bad)],
            );
        }
        status.push(DiagnosticStatus {
            level: DiagnosticStatus::OK,
            name: "daq/recorder".into(),
            message: "ok".into(),
            hardware_id: String::new(),
            values: vec![
                KeyValue::new("bytes_written", self.bytes.load(Ordering::Relaxed)),
                KeyValue::new(
                    "disk_free_bytes",
                    stats::disk_free(&self.out_dir).unwrap_or(0),
                ),
                KeyValue::new("episode", o.episode),
            ],
        });
        let msg = DiagnosticArray {
            header: schemas::msgs::std_msgs::Header {
                stamp: schemas::convert::stamp(now, self.wall),
                frame_id: String::new(),
            },
            status,
        };
        if let Err(e) =
            o.w.write(Topic::Diagnostics, self.wall.to_wall_ns(now), &msg)
        {
            tracing::error!("{e}");
        }
    }

    fn check_disk(&mut self, now: u64) {
        let Some(o) = &mut self.ep else { return };
        if o.stop.is_some() {
            return;
        }
        if let Some(free) = stats::disk_free(&self.out_dir) {
            if free < self.cfg.min_free_mib.saturating_mul(1 << 20) {
                tracing::error!(
                    "only {} MiB free in {}: episode {} ends now (kept); free space (or \
                     point session.output_dir elsewhere) and start a new episode",
                    free >> 20,
                    self.out_dir.display(),
                    o.episode
                );
                o.ended_by = rec::EndedBy::LowDisk;
                o.stop = Some((now, rec::Label::Unlabelled));
            }
        }
    }
}

/// The F/T ring: counted always, written as `/ati/wrench` and `/ati/status` in an episode.
fn drain_wrench(wi: &mut WrenchIn, ep: &mut Option<Open>, wall: WallOffset) -> usize {
    let mut n = 0;
    let mut prev_t = wi.last.t_mono_ns;
    for _ in 0..BATCH {
        let Some(x) = wi.r.try_next() else { break };
        n += 1;
        let s = x.sample;
        let rec_on = in_episode(ep, s.t_mono_ns);
        // Records of one datagram share their stamp: measure jitter per datagram.
        wi.c.sample(s.t_mono_ns, x.lost_before, rec_on, s.t_mono_ns != prev_t);
        prev_t = s.t_mono_ns;
        wi.last = s;
        if rec_on {
            let o = ep.as_mut().expect("in_episode checked");
            let t = wall.to_wall_ns(s.t_mono_ns);
            schemas::convert::wrench_stamped_into(&mut wi.msg, &s, &wi.frame_id, wall);
            let _ = o.w.write(Topic::AtiWrench, t, &wi.msg);
            let st = &mut wi.status;
            st.header.stamp = wi.msg.header.stamp;
            if st.header.frame_id != wi.frame_id {
                st.header.frame_id.clone_from(&wi.frame_id);
            }
            st.rdt_sequence = s.rdt_sequence;
            st.ft_sequence = s.ft_sequence;
            st.status = s.status;
            st.lost = wi.stats.lost.load(Ordering::Relaxed);
            st.duplicated = wi.stats.duplicates.load(Ordering::Relaxed);
            st.out_of_order = wi.stats.out_of_order.load(Ordering::Relaxed);
            let _ = o.w.write(Topic::AtiStatus, t, &wi.status);
        }
    }
    n
}

/// One arm's rings: joints, operating state and the commands sent.
fn drain_arm(a: &mut ArmIn, ep: &mut Option<Open>, wall: WallOffset) -> usize {
    let mut n = 0;
    for (kind, r, c) in [
        (
            schemas::JointKind::Measured,
            &mut a.measured,
            &mut a.c_measured,
        ),
        (
            schemas::JointKind::Setpoint,
            &mut a.setpoint,
            &mut a.c_setpoint,
        ),
    ] {
        for _ in 0..BATCH {
            let Some(x) = r.try_next() else { break };
            n += 1;
            let s = x.sample;
            let rec_on = in_episode(ep, s.t_mono_ns);
            c.sample(s.t_mono_ns, x.lost_before, rec_on, true);
            if kind == schemas::JointKind::Measured {
                a.last = s;
            }
            if rec_on {
                let o = ep.as_mut().expect("in_episode checked");
                schemas::convert::joint_state_into(&mut a.js, &s, wall);
                let t = wall.to_wall_ns(s.t_mono_ns);
                let _ = o.w.write(Topic::joints(a.arm, kind), t, &a.js);
                if let Some(d) = &mut a.dvrk {
                    d.joints(&mut o.w, a.arm, kind, t, &a.js);
                }
            }
        }
    }
    for _ in 0..BATCH {
        let Some(x) = a.state.try_next() else { break };
        n += 1;
        let s = x.sample;
        let rec_on = in_episode(ep, s.t_mono_ns);
        a.c_state.sample(s.t_mono_ns, x.lost_before, rec_on, false);
        a.last_state = s;
        if rec_on {
            let o = ep.as_mut().expect("in_episode checked");
            let m = &mut a.state_msg;
            m.header.stamp = schemas::convert::stamp(s.t_mono_ns, wall);
            let word = s.state().map_or("UNKNOWN", |st| st.as_crtk());
            if m.operating_state != word {
                m.operating_state.clear();
                m.operating_state.push_str(word);
            }
            if m.arm != a.arm.name() {
                m.arm.clear();
                m.arm.push_str(a.arm.name());
            }
            m.is_homed = s.is_homed != 0;
            m.is_busy = s.is_busy != 0;
            let m = &a.state_msg;
            let t = wall.to_wall_ns(s.t_mono_ns);
            let _ = o.w.write(Topic::operating_state(a.arm), t, m);
            if let Some(d) = &mut a.dvrk {
                schemas::dvrk_names::operating_state_into(m, &mut d.state);
                let topic = schemas::dvrk_names::DvrkTopic::new(
                    a.arm,
                    schemas::dvrk_names::DvrkKind::OperatingState,
                );
                let _ = o.w.write(topic, t, &d.state);
            }
        }
    }
    if let Some(r) = &mut a.pose {
        for _ in 0..BATCH {
            let Some(x) = r.try_next() else { break };
            n += 1;
            let s = x.sample;
            let rec_on = in_episode(ep, s.t_mono_ns);
            a.c_pose.sample(s.t_mono_ns, x.lost_before, rec_on, true);
            if rec_on {
                let o = ep.as_mut().expect("in_episode checked");
                let m = &mut a.pose_msg;
                m.header.stamp = schemas::convert::stamp(s.t_mono_ns, wall);
                let [x, y, z] = s.position;
                m.pose.position = schemas::msgs::geometry_msgs::Point { x, y, z };
                let [x, y, z, w] = s.orientation;
                m.pose.orientation = schemas::msgs::geometry_msgs::Quaternion { x, y, z, w };
                let t = wall.to_wall_ns(s.t_mono_ns);
                let _ = o.w.write(Topic::pose(a.arm), t, &a.pose_msg);
                if a.dvrk.is_some() {
                    let topic = schemas::dvrk_names::DvrkTopic::new(
                        a.arm,
                        schemas::dvrk_names::DvrkKind::MeasuredCp,
                    );
                    let _ = o.w.write(topic, t, &a.pose_msg);
                }
            }
        }
    }
    for _ in 0..BATCH {
        let Some(x) = a.sent.try_next() else { break };
        n += 1;
        let c = x.sample;
        // Commands are stamped by the runner; file them by when daq saw them.
        let t_seen = mono_now_ns();
        let rec_on = in_episode(ep, t_seen);
        a.c_sent.sample(t_seen, x.lost_before, rec_on, false);
        if rec_on {
            let o = ep.as_mut().expect("in_episode checked");
            fill_command(&mut a.cmd, &c, wall);
            let t = wall.to_wall_ns(t_seen);
            let _ = o.w.write(Topic::commands(a.arm), t, &a.cmd);
            if let Some(d) = &mut a.dvrk {
                d.command(&mut o.w, a.arm, t, &a.cmd);
            }
        }
    }
    n
}

/// One camera eye's frame pool.
fn drain_camera(cam: &mut CamIn, ep: &mut Option<Open>, wall: WallOffset) -> usize {
    let mut n = 0;
    // Frames are large: a few per pass keep the other rings flowing.
    for _ in 0..8 {
        let Some(f) = cam.r.try_next(&mut cam.buf) else {
            break;
        };
        n += 1;
        let t = f.meta.t_mono_ns;
        let rec_on = in_episode(ep, t);
        cam.c.sample(t, f.lost_before, rec_on, true);
        cam.c.source_stamp(f.meta.device_time_ns, rec_on);
        if rec_on {
            let o = ep.as_mut().expect("in_episode checked");
            let bytes = &cam.buf[..f.len];
            match schemas::convert::frame_message(&f.meta, bytes, &cam.frame_id, wall) {
                Ok(schemas::convert::FrameMessage::Compressed(m)) => {
                    let _ =
                        o.w.write(Topic::camera(cam.eye, true), wall.to_wall_ns(t), &m);
                }
                Ok(schemas::convert::FrameMessage::Raw(m)) => {
                    let _ =
                        o.w.write(Topic::camera(cam.eye, false), wall.to_wall_ns(t), &m);
                }
                Err(_) => cam.bad += 1,
            }
        }
    }
    n
}

/// Episode events, written when they belong to the open episode.
fn drain_events(r: &mut Reader<EpisodeEvent>, ep: &mut Option<Open>, wall: WallOffset) -> usize {
    let mut n = 0;
    while let Some(x) = r.try_next() {
        n += 1;
        let e = x.sample;
        // Episode events are written when they belong to the open episode, whatever
        // their stamp (a stop event is stamped at the stop).
        if let Some(o) = ep.as_mut() {
            if o.episode == e.episode && o.w.failed.is_none() {
                let m = schemas::convert::episode_event(&e, wall);
                let _ = o.w.write(Topic::Episode, wall.to_wall_ns(e.t_mono_ns), &m);
            }
        }
    }
    n
}

fn fill_command(m: &mut CommandSent, c: &CommandSample, wall: WallOffset) {
    m.header.stamp = schemas::convert::stamp(c.t_mono_ns, wall);
    let arm = c.arm().map_or("unknown", |a| a.name());
    if m.arm != arm {
        m.arm.clear();
        m.arm.push_str(arm);
    }
    let word = schemas::convert::command_word(c.kind());
    if m.command != word {
        m.command.clear();
        m.command.push_str(word);
    }
    m.seq = c.seq;
    m.position.clear();
    if c.kind() != Some(schemas::CommandKind::Hold) {
        m.position.extend_from_slice(&c.position);
    }
    m.inference_ns = c.inference_ns;
    m.deadline_misses = c.deadline_misses;
}
