//! `policy run`: the closed loop on daq's rings.
//!
//! Two threads:
//! - **inference**: merges the wrench, joint and camera rings by stamp into the same
//!   [`schemas::preprocess::StreamAligner`] that `host build` uses for datasets, and at
//!   each left-camera observation runs the policy, blends its chunk by temporal
//!   ensembling (or executes chunks open-loop), and publishes the target;
//! - **control**: at the command rate, interpolates towards the newest target, passes
//!   the goal through the [`SafetyGate`] and produces [`CommandSample`]s into the
//!   command ring that daq forwards to the dVRK through its telemetry sockets (the
//!   one-socket rule of dvrk.md §1.3). Everything it sends is recorded by daq.

use crate::ensemble::TemporalEnsembler;
use crate::interp::Interpolator;
use crate::model::ChunkPolicy;
use crate::safety::{HoldReason, Inputs, SafetyConfig, SafetyGate, Verdict};
use anyhow::{bail, Context, Result};
use daq::ring::{FrameReader, Producer, ProducerStatus, Reader, ShmAccess, Start};
use schemas::clock::mono_now_ns;
use schemas::preprocess::{
    ArmSlot, Arms, FrameIn, JointsIn, Observation, PreprocessConfig, StreamAligner, WrenchIn,
};
use schemas::rings::Stream;
use schemas::{Arm, CommandKind, CommandSample, FrameMeta, JointSample, WrenchSample, PSM_JOINTS};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tch::{Kind, Tensor};

/// The rings the runner reads and the one it writes, named as daq's rig names them
/// (`schemas::rings`).
pub mod streams {
    use schemas::rings::{ArmStream, Stream};
    use schemas::{Arm, Eye};
    pub const WRENCH: Stream = Stream::Wrench;
    pub const PSM1_MEASURED: Stream = Stream::Arm(Arm::Psm1, ArmStream::Measured);
    pub const PSM2_MEASURED: Stream = Stream::Arm(Arm::Psm2, ArmStream::Measured);
    pub const PSM1_SETPOINT: Stream = Stream::Arm(Arm::Psm1, ArmStream::Setpoint);
    pub const PSM2_SETPOINT: Stream = Stream::Arm(Arm::Psm2, ArmStream::Setpoint);
    pub const LEFT: Stream = Stream::Camera(Eye::Left);
    pub const RIGHT: Stream = Stream::Camera(Eye::Right);
    pub const COMMANDS: Stream = Stream::Commands;
}

/// How chunks become actions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Execution {
    /// Query at every observation and blend (ACT's temporal ensembling, k).
    Ensemble { k: f64 },
    /// Execute the first `steps` rows of each chunk open-loop, then query again (0 or
    /// more than the chunk: the whole chunk). LeRobot's ACT `n_action_steps`.
    Chunks { steps: usize },
}

#[derive(Clone, Debug)]
pub struct RunConfig {
    pub ring_dir: PathBuf,
    pub session: String,
    pub execution: Execution,
    /// `servo_jp` rate, Hz.
    pub command_hz: f64,
    /// Expected camera rate: the policy period the interpolator ramps over.
    pub camera_hz: f64,
    pub image_hw: (u32, u32),
    pub preprocess: PreprocessConfig,
    pub safety: SafetyConfig,
    /// Stop after this many observations (0 = until interrupted or held).
    pub max_steps: u64,
    /// Give up if the rings have not all delivered within this time.
    pub warmup_timeout: Duration,
    /// Late control ticks in a row tolerated before holding (`set_grace` derives it from
    /// the gate's stale grace: a loop late for longer than that cannot keep its rate).
    pub deadline_grace: u32,
    /// Start only from setpoints stamped at or after this (`CLOCK_MONOTONIC` ns): a
    /// rollout begun right after a simulator reset must not start from the previous
    /// episode's pose.
    pub not_before_ns: u64,
    /// `SCHED_FIFO` priority of the control thread (1–99; 0 = the normal scheduler). If
    /// the process may not raise it (no `CAP_SYS_NICE` / `LimitRTPRIO`), the run goes on
    /// under the normal scheduler with a warning.
    pub rt_priority: i32,
}

/// What a run did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RunSummary {
    pub observations: u64,
    /// Observations passed over because a newer one was already waiting.
    pub skipped_observations: u64,
    pub commands: u64,
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Ticks passed over after a late wake: the loop resumes on the period's grid instead
    /// of firing the missed ticks back to back.
    pub ticks_skipped: u64,
    /// Ticks that sent nothing because a stream was late (the gate waited).
    pub waits: u64,
    pub clamped: u64,
    pub held: Option<String>,
    pub inference_ms_p50: f64,
    pub inference_ms_p99: f64,
    pub inference_ms_max: f64,
}

fn path(cfg: &RunConfig, stream: Stream) -> PathBuf {
    stream.path(&cfg.ring_dir, &cfg.session)
}

/// Attaches to a daq ring, waiting up to the warm-up time for daq to create it (a
/// runner started right after `daq record` finds its rings appearing one by one).
fn open<T: schemas::Sample>(cfg: &RunConfig, stream: Stream) -> Result<Reader<T>> {
    retry(cfg, stream, |p| Reader::open(p, Start::Next))
}

fn open_frames(cfg: &RunConfig, stream: Stream) -> Result<FrameReader<FrameMeta>> {
    retry(cfg, stream, |p| FrameReader::open(p, Start::Next))
}

fn retry<R>(
    cfg: &RunConfig,
    stream: Stream,
    f: impl Fn(&Path) -> Result<R, daq::ring::RingError>,
) -> Result<R> {
    let p = path(cfg, stream);
    let deadline = std::time::Instant::now() + cfg.warmup_timeout;
    loop {
        match f(&p) {
            Ok(r) => return Ok(r),
            Err(e) if std::time::Instant::now() >= deadline => {
                return Err(e).with_context(|| {
                    format!(
                        "attaching to daq's {stream} stream (session {}); start `daq record` first, with that session name",
                        cfg.session
                    )
                })
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// The newest target the inference thread produced (14 joints), as a ring record.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Target {
    /// Stamp of the observation it answers.
    t_obs_ns: u64,
    t_made_ns: u64,
    inference_ns: u64,
    goal: [f64; 2 * PSM_JOINTS],
    /// 1 if the model output was not finite.
    non_finite: u32,
    _pad: u32,
}

impl schemas::Sample for Target {
    const TYPE_ID: u32 = 0x0100_0001;
    const NAME: &'static str = "RunnerTarget";
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Runs the loop until `stop` is set, `max_steps` observations were answered, or the
/// safety gate holds.
pub fn run(
    policy: &dyn ChunkPolicy,
    chunk: usize,
    cfg: &RunConfig,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    // The arms observed and commanded are the policy's (its dataset's `--arms`).
    let cfg = &RunConfig {
        preprocess: PreprocessConfig {
            arms: policy.stats().arms,
            ..cfg.preprocess
        },
        ..cfg.clone()
    };
    let mut rings = Rings {
        wrench: open::<WrenchSample>(cfg, streams::WRENCH)?,
        arms: open_arms(cfg, MEASURED)?,
        left: open_frames(cfg, streams::LEFT)?,
        right: open_frames(cfg, streams::RIGHT)?,
    };
    let commands =
        Producer::<CommandSample>::create(path(cfg, streams::COMMANDS), 1024, ShmAccess::default())
            .context("creating the command ring (is another runner active on this session?)")?;

    // Start where the arms are commanded to be now (dVRK examples seed from setpoint_js).
    let start = wait_start(cfg)?;
    let targets = Producer::<Target>::heap(16)?;
    let target_reader = targets.handle();
    let last_frame_ns = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));

    let summary = std::thread::scope(|s| -> Result<RunSummary> {
        let control = {
            let last_frame_ns = last_frame_ns.clone();
            let done = done.clone();
            let cfg = cfg.clone();
            s.spawn(move || {
                let r = control_loop(
                    &cfg,
                    commands,
                    target_reader.reader(Start::Next),
                    start,
                    &last_frame_ns,
                    &done,
                    stop,
                );
                // However the control loop ends (a hold, an error), inference stops too.
                done.store(true, Ordering::Release);
                r
            })
        };
        let inf = inference_loop(
            policy,
            chunk,
            cfg,
            &mut rings,
            targets,
            &last_frame_ns,
            &done,
            stop,
        );
        done.store(true, Ordering::Release);
        let ctl = control
            .join()
            .map_err(|_| anyhow::anyhow!("control thread panicked"))??;
        let (observations, mut lat, skipped) = inf?;
        lat.sort_by(|a, b| a.total_cmp(b));
        Ok(RunSummary {
            observations,
            skipped_observations: skipped,
            inference_ms_p50: percentile(&lat, 0.5),
            inference_ms_p99: percentile(&lat, 0.99),
            inference_ms_max: lat.last().copied().unwrap_or(f64::NAN),
            ..ctl
        })
    })?;
    Ok(summary)
}

/// The measured and setpoint joint rings of PSM1 and PSM2.
const MEASURED: [Stream; 2] = [streams::PSM1_MEASURED, streams::PSM2_MEASURED];
const SETPOINT: [Stream; 2] = [streams::PSM1_SETPOINT, streams::PSM2_SETPOINT];

/// The joint rings of the arms the policy drives (`preprocess.arms`); an arm it does not
/// drive is not attached to, so a rig with one PSM serves a one-arm policy.
fn open_arms(cfg: &RunConfig, streams: [Stream; 2]) -> Result<[Option<Reader<JointSample>>; 2]> {
    let arms = cfg.preprocess.arms;
    let open_if = |k: usize| -> Result<Option<Reader<JointSample>>> {
        arms.has(k).then(|| open(cfg, streams[k])).transpose()
    };
    Ok([open_if(0)?, open_if(1)?])
}

/// Where the driven arms are commanded to be now; an arm not driven reads as zeros, which
/// nothing sends.
fn wait_start(cfg: &RunConfig) -> Result<[[f64; PSM_JOINTS]; 2]> {
    let sp = open_arms(cfg, SETPOINT)?;
    let deadline = std::time::Instant::now() + cfg.warmup_timeout;
    loop {
        let now: Vec<Option<[f64; PSM_JOINTS]>> = sp
            .iter()
            .map(|r| match r {
                None => Some([0.0; PSM_JOINTS]),
                Some(r) => r
                    .latest()
                    .filter(|s| s.t_mono_ns >= cfg.not_before_ns)
                    .filter(|s| s.position.iter().all(|v| v.is_finite()))
                    .map(|s| s.position),
            })
            .collect();
        if let [Some(a), Some(b)] = now[..] {
            return Ok([a, b]);
        }
        if std::time::Instant::now() > deadline {
            bail!(
                "no setpoint_js from {} within {:?}; are the PSMs enabled and streaming?",
                match cfg.preprocess.arms {
                    Arms::Both => "both arms",
                    Arms::Psm1 => "PSM1",
                    Arms::Psm2 => "PSM2",
                },
                cfg.warmup_timeout
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The rings the inference thread reads.
struct Rings {
    wrench: Reader<WrenchSample>,
    /// PSM1, PSM2: `None` for an arm the policy does not drive.
    arms: [Option<Reader<JointSample>>; 2],
    left: FrameReader<FrameMeta>,
    right: FrameReader<FrameMeta>,
}

/// One sample of any stream, for merging by stamp.
pub enum Item {
    Wrench(WrenchIn),
    Joints(ArmSlot, JointsIn),
    Left(FrameIn<Arc<[u8]>>),
    Right(FrameIn<Arc<[u8]>>),
}

impl Item {
    fn t(&self) -> u64 {
        match self {
            Item::Wrench(w) => w.t_ns,
            Item::Joints(_, j) => j.t_ns,
            Item::Left(f) | Item::Right(f) => f.t_ns,
        }
    }
}

/// Samples this recent are held back one round: another driver thread may still be
/// pushing an older stamp (arrival stamp → push takes microseconds).
pub const MERGE_HOLDBACK_NS: u64 = 2_000_000;

/// The runner's streaming preprocessing: samples of every stream in, merged by stamp,
/// through the same aligner `host build` uses, observations out.
pub struct Frontend {
    aligner: StreamAligner<Arc<[u8]>>,
    pending: Vec<Item>,
}

impl Frontend {
    pub fn new(cfg: PreprocessConfig) -> Self {
        Frontend {
            aligner: StreamAligner::new(cfg),
            pending: Vec::new(),
        }
    }

    pub fn push(&mut self, item: Item) {
        self.pending.push(item);
    }

    /// Feeds the aligner every pending sample stamped at or before `horizon_ns`, in
    /// stamp order (stable for equal stamps).
    pub fn advance(&mut self, horizon_ns: u64) {
        self.pending.sort_by_key(|i| i.t());
        let cut = self.pending.partition_point(|i| i.t() <= horizon_ns);
        for item in self.pending.drain(..cut) {
            match item {
                Item::Wrench(w) => self.aligner.push_wrench(w),
                Item::Joints(a, j) => self.aligner.push_joints(a, j),
                Item::Left(f) => self.aligner.push_left(f),
                Item::Right(f) => self.aligner.push_right(f),
            }
        }
    }

    pub fn pop(&mut self) -> Option<Observation<Arc<[u8]>>> {
        self.aligner.pop()
    }

    /// Samples the aligner saw out of stamp order (should stay 0).
    pub fn out_of_order(&self) -> u64 {
        self.aligner.out_of_order()
    }
}

/// An observation as the model's inputs, before normalisation: what a dataset row holds.
pub struct ObsInputs {
    pub qpos: [f32; 14],
    pub force: [f32; 6],
    pub left: image::RgbImage,
    pub right: image::RgbImage,
}

/// Converts an observation as `host build` writes a dataset row (f32 joints and wrench,
/// images decoded and resized by the same function).
pub fn obs_inputs(obs: &Observation<Arc<[u8]>>, hw: (u32, u32)) -> Result<ObsInputs> {
    Ok(ObsInputs {
        qpos: std::array::from_fn(|i| obs.qpos[i] as f32),
        force: std::array::from_fn(|i| obs.wrench[i] as f32),
        left: schemas::frames::decode_frame(&obs.left, Some(hw))
            .context("left frame is not a JPEG")?,
        right: schemas::frames::decode_frame(&obs.right, Some(hw))
            .context("right frame is not a JPEG")?,
    })
}

fn image_tensor(img: &image::RgbImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::from_slice(img.as_raw())
        .view([h as i64, w as i64, 3])
        .permute([2, 0, 1])
        .to_kind(Kind::Float)
        / 255.0
}

#[allow(clippy::too_many_arguments)]
fn inference_loop(
    policy: &dyn ChunkPolicy,
    chunk: usize,
    cfg: &RunConfig,
    rings: &mut Rings,
    mut targets: Producer<Target>,
    last_frame_ns: &AtomicU64,
    done: &AtomicBool,
    stop: &AtomicBool,
) -> Result<(u64, Vec<f64>, u64)> {
    let mut front = Frontend::new(cfg.preprocess);
    let mut chunker = Chunker::new(chunk, cfg.execution);
    let mut latencies = Vec::new();
    let mut buf = Vec::new();
    let mut skipped = 0u64;
    while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Acquire) {
        drain_rings(&mut front, rings, &mut buf, last_frame_ns);
        front.advance(mono_now_ns().saturating_sub(MERGE_HOLDBACK_NS));
        // Answer only the newest observation: a backlog (inference slower than the
        // camera) is skipped, not queued, so the policy always sees the present. The
        // ensembler blends what it has; skipped frames are counted.
        let mut newest = None;
        while let Some(obs) = front.pop() {
            if newest.replace(obs).is_some() {
                skipped += 1;
            }
        }
        let Some(obs) = newest else {
            for (name, status) in [
                (
                    "F/T",
                    rings.wrench.producer_status(mono_now_ns(), 2_000_000_000),
                ),
                (
                    "camera",
                    rings.left.producer_status(mono_now_ns(), 2_000_000_000),
                ),
            ] {
                match status {
                    ProducerStatus::Closed => {
                        bail!("daq closed the {name} ring: the recording session ended")
                    }
                    ProducerStatus::Truncated => bail!(
                        "the {name} ring's file was truncated under this runner (by another \
                         process of this user); nothing more can arrive through it"
                    ),
                    ProducerStatus::Live | ProducerStatus::Stalled { .. } => {}
                }
            }
            std::thread::sleep(Duration::from_micros(500));
            continue;
        };
        let t0 = mono_now_ns();
        if chunker.needs_query() {
            chunker.open = query(policy, &obs, cfg.image_hw)?;
        }
        let goal = chunker.goal(obs.left_index as u64);
        let made = mono_now_ns();
        latencies.push((made - t0) as f64 / 1e6);
        targets.push(&Target {
            t_obs_ns: obs.t_ns,
            t_made_ns: made,
            inference_ns: made - t0,
            goal,
            non_finite: goal.iter().any(|v| !v.is_finite()) as u32,
            _pad: 0,
        });
        targets.beat(made);
        chunker.step += 1;
        if cfg.max_steps > 0 && chunker.step >= cfg.max_steps {
            break;
        }
    }
    Ok((chunker.step, latencies, skipped))
}

/// Feeds everything new on the rings into the front end.
fn drain_rings(
    front: &mut Frontend,
    rings: &mut Rings,
    buf: &mut Vec<u8>,
    last_frame_ns: &AtomicU64,
) {
    while let Some(r) = rings.wrench.try_next() {
        let s = r.sample;
        let w = [
            s.force[0],
            s.force[1],
            s.force[2],
            s.torque[0],
            s.torque[1],
            s.torque[2],
        ];
        front.push(Item::Wrench(WrenchIn {
            t_ns: s.t_mono_ns,
            wrench: w,
        }));
    }
    for (reader, arm) in rings.arms.iter_mut().zip([ArmSlot::Psm1, ArmSlot::Psm2]) {
        let Some(reader) = reader else { continue };
        while let Some(r) = reader.try_next() {
            let s = r.sample;
            front.push(Item::Joints(
                arm,
                JointsIn {
                    t_ns: s.t_mono_ns,
                    position: s.position,
                    velocity: s.velocity,
                },
            ));
        }
    }
    while let Some(f) = rings.left.try_next(buf) {
        last_frame_ns.store(f.meta.t_mono_ns, Ordering::Relaxed);
        front.push(Item::Left(FrameIn {
            t_ns: f.meta.t_mono_ns,
            image: Arc::from(buf.as_slice()),
        }));
    }
    while let Some(f) = rings.right.try_next(buf) {
        front.push(Item::Right(FrameIn {
            t_ns: f.meta.t_mono_ns,
            image: Arc::from(buf.as_slice()),
        }));
    }
}

/// One query of the policy: the observation normalised in, the chunk denormalised out
/// (`chunk × 14` joint goals, row-major).
fn query(
    policy: &dyn ChunkPolicy,
    obs: &Observation<Arc<[u8]>>,
    hw: (u32, u32),
) -> Result<Vec<f64>> {
    let inp = obs_inputs(obs, hw)?;
    let images =
        Tensor::stack(&[image_tensor(&inp.left), image_tensor(&inp.right)], 0).unsqueeze(0);
    let a = crate::model::predict_goals(policy, &images, &inp.qpos, &inp.force)
        .context("running the policy")?;
    Ok(a.iter().map(|v| *v as f64).collect())
}

/// How chunks become one goal per observation: temporal ensembling, or the open chunk
/// executed step by step.
struct Chunker {
    chunk: usize,
    /// Rows of each open chunk executed before the next query.
    execute: usize,
    ensembler: Option<TemporalEnsembler>,
    /// The newest chunk the policy answered.
    open: Vec<f64>,
    /// Observations answered.
    step: u64,
}

impl Chunker {
    fn new(chunk: usize, execution: Execution) -> Chunker {
        Chunker {
            chunk,
            execute: match execution {
                Execution::Chunks { steps } if steps > 0 => steps.min(chunk),
                _ => chunk,
            },
            ensembler: match execution {
                Execution::Ensemble { k } => Some(TemporalEnsembler::new(chunk, 2 * PSM_JOINTS, k)),
                Execution::Chunks { .. } => None,
            },
            open: Vec::new(),
            step: 0,
        }
    }

    /// Whether this observation needs a new chunk.
    fn needs_query(&self) -> bool {
        match &self.ensembler {
            Some(_) => true,
            None => self.step.is_multiple_of(self.execute as u64),
        }
    }

    /// The goal for the observation of camera frame `frame`.
    fn goal(&mut self, frame: u64) -> [f64; 2 * PSM_JOINTS] {
        let mut goal = [0f64; 2 * PSM_JOINTS];
        match &mut self.ensembler {
            // Steps are camera frames, so skipped frames leave gaps the ensembler
            // skips (ACT's t is the control step; here that is the frame index).
            Some(e) => e.step(frame, &self.open[..self.chunk * 14], &mut goal),
            None => {
                let k = (self.step % self.execute as u64) as usize;
                goal.copy_from_slice(&self.open[k * 14..(k + 1) * 14]);
            }
        }
        goal
    }
}

fn command(
    arm: Arm,
    kind: CommandKind,
    goal: &[f64],
    seq: u64,
    inference_ns: u64,
    misses: u32,
) -> CommandSample {
    let mut position = [0.0; PSM_JOINTS];
    position.copy_from_slice(goal);
    CommandSample {
        t_mono_ns: mono_now_ns(),
        seq,
        position,
        arm: arm as u32,
        kind: kind as u32,
        inference_ns,
        deadline_misses: misses,
        _reserved: 0,
    }
}

fn control_loop(
    cfg: &RunConfig,
    mut commands: Producer<CommandSample>,
    targets: Reader<Target>,
    start: [[f64; PSM_JOINTS]; 2],
    last_frame_ns: &AtomicU64,
    done: &AtomicBool,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    let wrench = open::<WrenchSample>(cfg, streams::WRENCH)?;
    let joints = open_arms(cfg, MEASURED)?;
    let driven = cfg.preprocess.arms;
    if cfg.rt_priority > 0 {
        // On a loaded machine the 100 Hz tick then preempts inference, image decoding and
        // the recorder.
        if let Err(e) = schemas::clock::set_thread_realtime(cfg.rt_priority) {
            tracing::warn!(
                "control thread stays on the normal scheduler: SCHED_FIFO {} refused ({e}); \
                 grant CAP_SYS_NICE or LimitRTPRIO, or pass --rt-priority 0",
                cfg.rt_priority
            );
        }
    }
    let period_ns = (1e9 / cfg.command_hz) as u64;
    let mut gates = [
        SafetyGate::new(cfg.safety.clone(), Some(start[0])),
        SafetyGate::new(cfg.safety.clone(), Some(start[1])),
    ];
    for g in &mut gates {
        g.deadline_grace = cfg.deadline_grace;
    }
    let mut follow = TargetFollower::new(start, (1e9 / cfg.camera_hz) as u64);
    let mut out = CommandOut {
        commands: &mut commands,
        seq: 0,
        misses_since: 0,
    };
    let t_start = mono_now_ns();
    let mut sum = RunSummary::default();
    let mut tick = 0u64;
    while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Acquire) {
        tick += 1;
        let late_ms = wait_tick(t_start + tick * period_ns, period_ns);
        let now = mono_now_ns();
        if late_ms > 0.0 {
            sum.deadline_misses += 1;
            out.misses_since += 1;
            // One stall is one miss: the ticks it swallowed are gone, and firing them now
            // would send a burst of commands and count the same stall again and again.
            let behind = (now - t_start) / period_ns;
            if behind > tick {
                sum.ticks_skipped += behind - tick;
                tick = behind;
            }
        }
        sum.ticks += 1;
        out.commands.beat(now);
        follow.take(&targets, now);
        let Some(goal) = follow.goal(now) else {
            continue; // no target yet: nothing to command, the arm holds its setpoint
        };
        let inputs = gate_inputs(
            (&wrench, &joints),
            last_frame_ns,
            follow.target_made_ns,
            late_ms,
            now,
        );
        for (k, arm) in [Arm::Psm1, Arm::Psm2].into_iter().enumerate() {
            if !driven.has(k) {
                continue; // a one-arm policy commands nothing to the other arm
            }
            let mut g7 = [0.0; 7];
            g7.copy_from_slice(&goal[k * 7..(k + 1) * 7]);
            match gates[k].check(&g7, &inputs) {
                Verdict::Move { goal, limited } => {
                    sum.clamped += limited as u64;
                    out.send(arm, CommandKind::ServoJp, &goal, follow.last_inference);
                    sum.commands += 1;
                }
                Verdict::Wait { .. } => sum.waits += 1,
                Verdict::Hold { reason, first } => {
                    if first {
                        out.send(arm, CommandKind::Hold, &[0.0; 7], follow.last_inference);
                        sum.commands += 1;
                        sum.held.get_or_insert_with(|| describe(arm, reason));
                    }
                }
            }
        }
        out.misses_since = 0;
        let all_held = (0..2).all(|k| !driven.has(k) || gates[k].held().is_some());
        if sum.held.is_some() && all_held {
            break;
        }
    }
    Ok(sum)
}

/// Sleeps until `deadline`; returns how late the tick woke, ms, when that is more than
/// a fifth of a period (a missed deadline), else 0.
fn wait_tick(deadline: u64, period_ns: u64) -> f64 {
    let now = mono_now_ns();
    if now < deadline {
        std::thread::sleep(Duration::from_nanos(deadline - now));
    }
    let now = mono_now_ns();
    if now > deadline + period_ns / 5 {
        (now - deadline) as f64 / 1e6
    } else {
        0.0
    }
}

/// The command ring and what every command carries.
struct CommandOut<'a> {
    commands: &'a mut Producer<CommandSample>,
    seq: u64,
    /// Deadlines missed since the last tick that commanded.
    misses_since: u32,
}

impl CommandOut<'_> {
    fn send(&mut self, arm: Arm, kind: CommandKind, goal: &[f64], inference_ns: u64) {
        self.commands.push(&command(
            arm,
            kind,
            goal,
            self.seq,
            inference_ns,
            self.misses_since,
        ));
        self.seq += 1;
    }
}

/// The newest policy target, and the interpolation from the previous one towards it
/// over one policy period.
struct TargetFollower {
    start: [[f64; PSM_JOINTS]; 2],
    policy_period_ns: u64,
    interp: Option<Interpolator<14>>,
    last_target_obs: u64,
    last_inference: u64,
    target_made_ns: u64,
}

impl TargetFollower {
    fn new(start: [[f64; PSM_JOINTS]; 2], policy_period_ns: u64) -> TargetFollower {
        TargetFollower {
            start,
            policy_period_ns,
            interp: None,
            last_target_obs: 0,
            last_inference: 0,
            target_made_ns: 0,
        }
    }

    /// Retargets on a new target (a non-finite one becomes NaN goals: the gate holds).
    fn take(&mut self, targets: &Reader<Target>, now: u64) {
        let Some(t) = targets.latest() else { return };
        if t.t_obs_ns != self.last_target_obs {
            self.last_target_obs = t.t_obs_ns;
            self.last_inference = t.inference_ns;
            let flat = if t.non_finite != 0 {
                [f64::NAN; 14]
            } else {
                t.goal
            };
            match &mut self.interp {
                Some(i) => i.retarget(flat, now),
                None => {
                    let mut from = [0.0; 14];
                    from[..7].copy_from_slice(&self.start[0]);
                    from[7..].copy_from_slice(&self.start[1]);
                    let mut i = Interpolator::new(from, now, self.policy_period_ns);
                    i.retarget(flat, now);
                    self.interp = Some(i);
                }
            }
        }
        self.target_made_ns = t.t_made_ns;
    }

    /// Both arms' goals now, once there has been a target.
    fn goal(&self, now: u64) -> Option<[f64; 14]> {
        self.interp.as_ref().map(|i| i.at(now))
    }
}

/// What the safety gate judges a tick by: the age of every input and the force.
fn gate_inputs(
    (wrench, joints): (&Reader<WrenchSample>, &[Option<Reader<JointSample>>; 2]),
    last_frame_ns: &AtomicU64,
    target_made_ns: u64,
    late_ms: f64,
    now: u64,
) -> Inputs {
    let age_ms = |t: u64| {
        if t == 0 {
            f64::INFINITY
        } else {
            now.saturating_sub(t) as f64 / 1e6
        }
    };
    let w = wrench.latest();
    let force_n = w.map_or(f64::INFINITY, |w| {
        (w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt()
    });
    // The oldest of the driven arms' newest samples (0, never, if one has none).
    let joints_t = joints
        .iter()
        .flatten()
        .map(|r| r.latest().map_or(0, |j| j.t_mono_ns))
        .min()
        .unwrap_or(0);
    Inputs {
        joints_age_ms: age_ms(joints_t),
        camera_age_ms: age_ms(last_frame_ns.load(Ordering::Relaxed)),
        force_age_ms: age_ms(w.map_or(0, |w| w.t_mono_ns)),
        target_age_ms: age_ms(target_made_ns),
        force_n,
        late_ms,
    }
}

fn describe(arm: Arm, r: HoldReason) -> String {
    format!("{}: {r}", arm.name())
}

/// Default config for a session on this machine's ring folder.
pub fn default_config(session: &str, ring_dir: &Path, image_hw: (u32, u32)) -> RunConfig {
    RunConfig {
        ring_dir: ring_dir.to_owned(),
        session: session.to_owned(),
        execution: Execution::Ensemble { k: 0.01 },
        command_hz: 100.0,
        camera_hz: 30.0,
        image_hw,
        preprocess: PreprocessConfig::default(),
        safety: SafetyConfig::default(),
        max_steps: 0,
        warmup_timeout: Duration::from_secs(10),
        deadline_grace: 10,
        not_before_ns: 0,
        rt_priority: 0,
    }
}

/// How long a late stream or a late control loop is tolerated before the gate holds,
/// ms (`--stale-grace`): streams past their age limit by up to this make the gate wait,
/// and this many ms of late ticks in a row (at `cfg.command_hz`) are let through.
/// Stalls of the whole machine come in clusters — on the 2-core VM pauses of 13–68 ms,
/// several within half a second, every 120 s (docs/experiment/replay.md) — so a grace
/// of two ticks ended rollouts that no sensor or arm had failed.
pub fn set_grace(cfg: &mut RunConfig, grace_ms: f64) {
    cfg.safety.stale_grace_ms = grace_ms;
    cfg.deadline_grace = (grace_ms.max(0.0) * cfg.command_hz / 1000.0).ceil() as u32;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_execute_their_first_rows_then_query_again() {
        // A chunk of 4 rows whose values are the row number; execute 2 of them.
        let mut c = Chunker::new(4, Execution::Chunks { steps: 2 });
        let mut rows = Vec::new();
        for step in 0..6u64 {
            if c.needs_query() {
                c.open = (0..4).flat_map(|r| [r as f64; 14]).collect();
                rows.push(-1.0);
            }
            rows.push(c.goal(step)[0]);
            c.step += 1;
        }
        assert_eq!(rows, [-1.0, 0.0, 1.0, -1.0, 0.0, 1.0, -1.0, 0.0, 1.0]);
        // 0 (or more than the chunk) executes the whole chunk.
        for steps in [0, 9] {
            let c = Chunker::new(4, Execution::Chunks { steps });
            assert_eq!(c.execute, 4);
        }
    }
}
