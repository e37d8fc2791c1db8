//! The one preprocessing of forceact, called by `host build` on a whole recording
//! ([`align_episode`], batch) and by `policy run` on live rings ([`StreamAligner`],
//! streaming). Both give bit-identical observations for the same samples (a test).
//!
//! # Conventions
//!
//! * **Clock.** Every sample carries one `t_ns` in a single clock: MCAP `log_time` when
//!   reading a recording, the monotonic arrival stamp on live rings. Nothing else is used.
//!   The two differ by the session's one wall offset, and only differences of stamps and
//!   their order enter the computation, so a runner on the rings gets the numbers the
//!   dataset holds.
//! * **F/T smoothing** ([`FtWindow`]): a causal moving average. The smoothed value *at an
//!   F/T sample* `s_k` is the plain mean of the window of raw samples ending at `s_k`:
//!   either the last `n` samples ([`FtWindow::Samples`]) or the samples with
//!   `t_k - t_i < window` ([`FtWindow::Seconds`]; the sample exactly `window` old is
//!   out, so 50 ms at 800 Hz is 40 samples). At the start of a recording the window holds
//!   what there is. The sum runs oldest to newest in `f64` and is divided by the count, in
//!   both APIs, so the numbers are equal to the last bit. The default is
//!   `Seconds(0.05)`: rate-independent (the sensor may run at 800 Hz or 7 kHz).
//! * **Sampling at a frame** (zero-order hold, causal): at each left-camera frame time
//!   `t_L`, the wrench is the smoothed value at the last F/T sample with `t <= t_L`, and
//!   each arm's joints are its last `JointState` with `t <= t_L`. No interpolation: a live
//!   runner has no later sample to interpolate with, and the dataset must hold what the
//!   runner will see. A left frame before the first F/T sample or the first joint sample
//!   of an arm the observation holds ([`Arms`]) is dropped (counted as `warmup`).
//! * **Stereo pairing**: the right frame nearest in time to `t_L` (ties: the earlier one),
//!   if `|t_R - t_L| <= tolerance`; otherwise the left frame is dropped (counted as
//!   `unpaired`). Right frames paired with no left frame are counted as `unused_right`.
//! * **Observation**: `[I_left, I_right]`, `qpos` in R^14 (PSM1 joints 1-6 and jaw, then
//!   PSM2 the same), `qvel` in R^14 (the same messages' velocities), `wrench` in R^6
//!   (fx, fy, fz, tx, ty, tz).
//! * **Action** (batch only, [`ACTION_CONVENTION`]): the follower's measured joints
//!   `qpos` sampled (as above) at the *next left-camera frame* of the stream, whether or
//!   not that frame is itself kept; the last left frame has no next one and is dropped
//!   (counted as `no_action`).
//!
//! # Streaming
//!
//! [`StreamAligner`] takes samples of all streams **merged in non-decreasing `t_ns`**
//! (the caller merges its rings by stamp). A left frame is held until a later sample
//! proves that nothing at or before `t_L` can still arrive and that its stereo partner is
//! decided (a right frame at or after `t_L`, or any sample later than `t_L + tolerance`);
//! [`StreamAligner::finish`] decides what is left.

use std::collections::VecDeque;

use crate::samples::PSM_JOINTS;

/// Joints of both arms: PSM1 then PSM2.
pub const QPOS_DIM: usize = 2 * PSM_JOINTS;
/// fx, fy, fz, tx, ty, tz.
pub const WRENCH_DIM: usize = 6;

/// The action convention written into dataset metadata.
pub const ACTION_CONVENTION: &str = "action[k] = follower measured joints (of each arm the dataset holds, PSM1 first: 1-6 + jaw) \
sampled (last sample at or before) at the left-camera frame after frame k; the last frame is dropped";
/// The observation convention written into dataset metadata.
pub const OBSERVATION_CONVENTION: &str = "at each left-camera frame time t: joints = last JointState of each arm \
with stamp <= t; wrench = causal moving average of the raw F/T ending at the last F/T sample with stamp <= t; \
right image = nearest right frame within the stereo tolerance";

/// The F/T averaging window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FtWindow {
    /// The last `n` raw samples (`n >= 1`).
    Samples(usize),
    /// The raw samples less than this many seconds older than the newest one.
    Seconds(f64),
}

impl FtWindow {
    /// Parses a window: `40` or `40samples` is samples; `0.05s` or `50ms` is seconds.
    pub fn parse(s: &str) -> Option<FtWindow> {
        let s = s.trim();
        if let Some(v) = s.strip_suffix("ms") {
            let v: f64 = v.trim().parse().ok()?;
            return (v > 0.0).then_some(FtWindow::Seconds(v / 1e3));
        }
        if let Some(v) = s.strip_suffix('s').filter(|v| !v.ends_with("sample")) {
            let v: f64 = v.trim().parse().ok()?;
            return (v > 0.0).then_some(FtWindow::Seconds(v));
        }
        let v = s.strip_suffix("samples").unwrap_or(s);
        let n: usize = v.trim().parse().ok()?;
        (n > 0).then_some(FtWindow::Samples(n))
    }

    /// Human-readable form, as written into dataset metadata.
    pub fn describe(&self) -> String {
        match self {
            FtWindow::Samples(n) => format!("{n} samples"),
            FtWindow::Seconds(s) => format!("{s} s"),
        }
    }

    fn window_ns(s: f64) -> u64 {
        (s * 1e9).round().max(1.0) as u64
    }
}

/// Which arms a dataset's state and action hold (`host build --arms`), and so which a
/// policy trained on it sees and commands. The aligner waits only for these arms'
/// joints: a rig with one PSM aligns with `Psm1` or `Psm2`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Arms {
    /// PSM1 then PSM2: 14 values (the paper's).
    #[default]
    Both,
    /// PSM1 only: 7 values.
    Psm1,
    /// PSM2 only: 7 values.
    Psm2,
}

impl Arms {
    /// The name in dataset metadata and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Arms::Both => "both",
            Arms::Psm1 => "psm1",
            Arms::Psm2 => "psm2",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "both" => Some(Arms::Both),
            "psm1" => Some(Arms::Psm1),
            "psm2" => Some(Arms::Psm2),
            _ => None,
        }
    }

    /// Whether arm slot `arm` (0 = PSM1, 1 = PSM2) is one of these.
    pub fn has(self, arm: usize) -> bool {
        match self {
            Arms::Both => arm < 2,
            Arms::Psm1 => arm == 0,
            Arms::Psm2 => arm == 1,
        }
    }

    /// Values of a state or action row: 7 per arm.
    pub fn dim(self) -> usize {
        self.columns().len()
    }

    /// Where this selection's values sit in a both-arms row of [`QPOS_DIM`] (one
    /// contiguous range, since PSM1 comes first).
    pub fn columns(self) -> std::ops::Range<usize> {
        match self {
            Arms::Both => 0..QPOS_DIM,
            Arms::Psm1 => 0..PSM_JOINTS,
            Arms::Psm2 => PSM_JOINTS..QPOS_DIM,
        }
    }
}

/// Settings of the preprocessing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PreprocessConfig {
    pub ft_window: FtWindow,
    /// Largest |t_right - t_left| of a stereo pair, nanoseconds.
    pub stereo_tolerance_ns: u64,
    /// The arms whose joints an observation needs. An arm left out is not waited for and
    /// its slots in `qpos`/`qvel` (and the action) are 0; writers keep only
    /// [`Arms::columns`].
    pub arms: Arms,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        PreprocessConfig {
            ft_window: FtWindow::Seconds(0.05),
            stereo_tolerance_ns: 10_000_000,
            arms: Arms::Both,
        }
    }
}

/// One raw F/T sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WrenchIn {
    pub t_ns: u64,
    /// fx, fy, fz, tx, ty, tz.
    pub wrench: [f64; WRENCH_DIM],
}

/// One arm's joint sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointsIn {
    pub t_ns: u64,
    pub position: [f64; PSM_JOINTS],
    pub velocity: [f64; PSM_JOINTS],
}

/// Which arm a [`JointsIn`] belongs to (PSM1 fills qpos[0..7], PSM2 qpos[7..14]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArmSlot {
    Psm1,
    Psm2,
}

impl ArmSlot {
    fn idx(self) -> usize {
        match self {
            ArmSlot::Psm1 => 0,
            ArmSlot::Psm2 => 1,
        }
    }
}

/// One camera frame; `I` is whatever the caller carries (JPEG bytes, a decoded image, a
/// ring slot handle).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameIn<I> {
    pub t_ns: u64,
    pub image: I,
}

/// One observation, at one left-camera frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation<I> {
    /// Index of the left frame in the left stream (0-based, all frames counted).
    pub left_index: usize,
    pub t_ns: u64,
    pub t_right_ns: u64,
    pub left: I,
    pub right: I,
    pub qpos: [f64; QPOS_DIM],
    pub qvel: [f64; QPOS_DIM],
    pub wrench: [f64; WRENCH_DIM],
}

/// What was dropped, and why.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AlignStats {
    pub left_frames: u64,
    pub right_frames: u64,
    /// Left frames before the first F/T sample or the first joint sample of an arm the
    /// observation needs ([`PreprocessConfig::arms`]).
    pub warmup: u64,
    /// Left frames with no right frame within the tolerance.
    pub unpaired: u64,
    /// Right frames that paired with no kept left frame.
    pub unused_right: u64,
    /// Observations without a following left frame (batch: no action).
    pub no_action: u64,
    /// Observations kept.
    pub kept: u64,
}

/// Mean of a window, oldest to newest: the one arithmetic both APIs use.
fn window_mean<'a>(window: impl Iterator<Item = &'a WrenchIn>) -> [f64; WRENCH_DIM] {
    let mut sum = [0.0f64; WRENCH_DIM];
    let mut n = 0usize;
    for s in window {
        for (a, b) in sum.iter_mut().zip(s.wrench) {
            *a += b;
        }
        n += 1;
    }
    if n > 0 {
        for a in &mut sum {
            *a /= n as f64;
        }
    }
    sum
}

/// First index of the window that ends at `ft[last]`.
fn window_start(ft: &[WrenchIn], last: usize, w: FtWindow) -> usize {
    match w {
        FtWindow::Samples(n) => (last + 1).saturating_sub(n.max(1)),
        FtWindow::Seconds(s) => {
            let w = FtWindow::window_ns(s);
            let t = ft[last].t_ns;
            ft[..=last].partition_point(|x| t - x.t_ns >= w)
        }
    }
}

/// The nearest frame in `rights` (sorted by time) to `t`, ties to the earlier, within
/// `tol`: its index.
fn nearest_within(rights: &[u64], t: u64, tol: u64) -> Option<usize> {
    let i = rights.partition_point(|&r| r < t);
    let after = (i < rights.len()).then(|| (i, rights[i] - t));
    let before = (i > 0).then(|| (i - 1, t - rights[i - 1]));
    let best = match (before, after) {
        (Some(b), Some(a)) => {
            if b.1 <= a.1 {
                b
            } else {
                a
            }
        }
        (Some(b), None) => b,
        (None, Some(a)) => a,
        (None, None) => return None,
    };
    (best.1 <= tol).then_some(best.0)
}

fn joints_into(q: &mut [f64; QPOS_DIM], v: &mut [f64; QPOS_DIM], arm: usize, j: &JointsIn) {
    q[arm * PSM_JOINTS..(arm + 1) * PSM_JOINTS].copy_from_slice(&j.position);
    v[arm * PSM_JOINTS..(arm + 1) * PSM_JOINTS].copy_from_slice(&j.velocity);
}

/// A whole recording's samples. Every stream must be sorted by `t_ns` (a stable sort is
/// applied otherwise: equal stamps keep their order).
#[derive(Clone, Debug)]
pub struct EpisodeInput<I> {
    pub wrench: Vec<WrenchIn>,
    pub psm1: Vec<JointsIn>,
    pub psm2: Vec<JointsIn>,
    pub left: Vec<FrameIn<I>>,
    pub right: Vec<FrameIn<I>>,
    /// The arms' own setpoints (`/psmN/setpoint_js`: the position each is servoing to,
    /// the last `servo_jp` it accepted), for [`ActionConvention::Setpoint`]; empty when
    /// the recording has none.
    pub psm1_setpoint: Vec<JointsIn>,
    pub psm2_setpoint: Vec<JointsIn>,
}

impl<I> Default for EpisodeInput<I> {
    fn default() -> Self {
        EpisodeInput {
            wrench: Vec::new(),
            psm1: Vec::new(),
            psm2: Vec::new(),
            left: Vec::new(),
            right: Vec::new(),
            psm1_setpoint: Vec::new(),
            psm2_setpoint: Vec::new(),
        }
    }
}

/// What a dataset's action is (`host build --action`); also in a trained policy's
/// statistics, so the runner knows what it commands.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionConvention {
    /// The follower's measured joints at the next left-camera frame (the paper's, ACT's
    /// `sim` datasets): [`ACTION_CONVENTION`].
    #[default]
    NextMeasured,
    /// The arms' setpoints (`setpoint_js`, what they were commanded) at the frame itself:
    /// ALOHA's and most dVRK learning projects' convention, [`SETPOINT_CONVENTION`].
    Setpoint,
}

/// The setpoint convention written into dataset metadata.
pub const SETPOINT_CONVENTION: &str =
    "action[k] = the arms' setpoints (setpoint_js: the last servo_jp each \
arm accepted; of each arm the dataset holds, PSM1 first: 1-6 + jaw), last sample at or before left-camera frame k";

impl ActionConvention {
    /// The name in dataset metadata and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            ActionConvention::NextMeasured => "next-measured",
            ActionConvention::Setpoint => "setpoint",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "next-measured" => Some(ActionConvention::NextMeasured),
            "setpoint" => Some(ActionConvention::Setpoint),
            _ => None,
        }
    }

    /// The sentence that says exactly what the action is.
    pub fn describe(self) -> &'static str {
        match self {
            ActionConvention::NextMeasured => ACTION_CONVENTION,
            ActionConvention::Setpoint => SETPOINT_CONVENTION,
        }
    }
}

/// A recording aligned: observation `k` and the action that follows it.
#[derive(Clone, Debug)]
pub struct AlignedEpisode<I> {
    pub observations: Vec<Observation<I>>,
    pub actions: Vec<[f64; QPOS_DIM]>,
    pub stats: AlignStats,
}

/// The batch API: a whole recording to (observation, action) pairs, the action being
/// the next frame's measured joints ([`ActionConvention::NextMeasured`]).
pub fn align_episode<I: Clone>(
    input: EpisodeInput<I>,
    cfg: &PreprocessConfig,
) -> AlignedEpisode<I> {
    align_episode_with(input, cfg, ActionConvention::NextMeasured)
}

/// [`align_episode`] with the action of `action`. A frame without an action (the last
/// one for next-measured; one before the first setpoint of an arm for setpoint) is
/// dropped and counted as `no_action`.
pub fn align_episode_with<I: Clone>(
    mut input: EpisodeInput<I>,
    cfg: &PreprocessConfig,
    action: ActionConvention,
) -> AlignedEpisode<I> {
    input.wrench.sort_by_key(|s| s.t_ns);
    input.psm1.sort_by_key(|s| s.t_ns);
    input.psm2.sort_by_key(|s| s.t_ns);
    input.left.sort_by_key(|s| s.t_ns);
    input.right.sort_by_key(|s| s.t_ns);
    input.psm1_setpoint.sort_by_key(|s| s.t_ns);
    input.psm2_setpoint.sort_by_key(|s| s.t_ns);
    let (obs, mut stats) = observations_batch(&input, cfg);

    // The arms' joints (measured or setpoint) last sampled at or before t.
    let joints_at = |arms: [&Vec<JointsIn>; 2], t: u64| -> Option<[f64; QPOS_DIM]> {
        let mut q = [0.0; QPOS_DIM];
        let mut v = [0.0; QPOS_DIM];
        for (arm, js) in arms.into_iter().enumerate() {
            if !cfg.arms.has(arm) {
                continue;
            }
            let i = js.partition_point(|j| j.t_ns <= t);
            joints_into(&mut q, &mut v, arm, js.get(i.checked_sub(1)?)?);
        }
        Some(q)
    };
    let mut observations = Vec::with_capacity(obs.len());
    let mut actions = Vec::with_capacity(obs.len());
    for o in obs {
        let a = match action {
            ActionConvention::NextMeasured => input
                .left
                .get(o.left_index + 1)
                .and_then(|f| joints_at([&input.psm1, &input.psm2], f.t_ns)),
            ActionConvention::Setpoint => input
                .left
                .get(o.left_index)
                .and_then(|f| joints_at([&input.psm1_setpoint, &input.psm2_setpoint], f.t_ns)),
        };
        match a {
            Some(a) => {
                observations.push(o);
                actions.push(a);
            }
            None => stats.no_action += 1,
        }
    }
    stats.kept = observations.len() as u64;
    AlignedEpisode {
        observations,
        actions,
        stats,
    }
}

/// The batch observations (no actions), in left-frame order.
pub fn observations_batch<I: Clone>(
    input: &EpisodeInput<I>,
    cfg: &PreprocessConfig,
) -> (Vec<Observation<I>>, AlignStats) {
    let mut stats = AlignStats {
        left_frames: input.left.len() as u64,
        right_frames: input.right.len() as u64,
        ..AlignStats::default()
    };
    let rights: Vec<u64> = input.right.iter().map(|f| f.t_ns).collect();
    let mut used = vec![false; rights.len()];
    let mut out = Vec::with_capacity(input.left.len());
    'frames: for (li, lf) in input.left.iter().enumerate() {
        let t = lf.t_ns;
        let n_ft = input.wrench.partition_point(|s| s.t_ns <= t);
        if n_ft == 0 {
            stats.warmup += 1;
            continue;
        }
        let last = n_ft - 1;
        let start = window_start(&input.wrench, last, cfg.ft_window);
        let wrench = window_mean(input.wrench[start..=last].iter());
        let mut qpos = [0.0; QPOS_DIM];
        let mut qvel = [0.0; QPOS_DIM];
        for (arm, js) in [&input.psm1, &input.psm2].into_iter().enumerate() {
            if !cfg.arms.has(arm) {
                continue;
            }
            let i = js.partition_point(|j| j.t_ns <= t);
            if i == 0 {
                stats.warmup += 1;
                continue 'frames;
            }
            joints_into(&mut qpos, &mut qvel, arm, &js[i - 1]);
        }
        let Some(ri) = nearest_within(&rights, t, cfg.stereo_tolerance_ns) else {
            stats.unpaired += 1;
            continue;
        };
        used[ri] = true;
        out.push(Observation {
            left_index: li,
            t_ns: t,
            t_right_ns: rights[ri],
            left: lf.image.clone(),
            right: input.right[ri].image.clone(),
            qpos,
            qvel,
            wrench,
        });
    }
    stats.unused_right = used.iter().filter(|u| !**u).count() as u64;
    stats.kept = out.len() as u64;
    (out, stats)
}

/// Joints, joint velocities and smoothed wrench as of a frame time.
type Snapshot = ([f64; QPOS_DIM], [f64; QPOS_DIM], [f64; WRENCH_DIM]);

/// A left frame waiting for later samples.
#[derive(Debug)]
struct Pending<I> {
    left_index: usize,
    t_ns: u64,
    image: I,
    /// Filled when a sample later than `t_ns` arrives (or at finish): joints and wrench
    /// as of `t_ns`; `None` inside means warmup.
    sealed: Option<Option<Snapshot>>,
}

/// The streaming API: feed samples of all streams in non-decreasing `t_ns`, get one
/// [`Observation`] per kept left frame, equal to [`observations_batch`]'s.
#[derive(Debug)]
pub struct StreamAligner<I> {
    cfg: PreprocessConfig,
    window: VecDeque<WrenchIn>,
    joints: [Option<JointsIn>; 2],
    rights: VecDeque<FrameIn<I>>,
    /// Whether each right frame in `rights` was paired.
    rights_used: VecDeque<bool>,
    pending: VecDeque<Pending<I>>,
    ready: VecDeque<Observation<I>>,
    next_left: usize,
    now: u64,
    stats: AlignStats,
    out_of_order: u64,
}

impl<I: Clone> StreamAligner<I> {
    pub fn new(cfg: PreprocessConfig) -> Self {
        StreamAligner {
            cfg,
            window: VecDeque::new(),
            joints: [None, None],
            rights: VecDeque::new(),
            rights_used: VecDeque::new(),
            pending: VecDeque::new(),
            ready: VecDeque::new(),
            next_left: 0,
            now: 0,
            stats: AlignStats::default(),
            out_of_order: 0,
        }
    }

    /// Samples that arrived with a stamp before an earlier-pushed one (they are taken at
    /// the current time instead; a correct merge has none).
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order
    }

    /// Counters so far (`kept` counts emitted observations).
    pub fn stats(&self) -> AlignStats {
        self.stats
    }

    fn advance(&mut self, t: u64) -> u64 {
        let t = if t < self.now {
            self.out_of_order += 1;
            self.now
        } else {
            t
        };
        // Seal every pending frame strictly older than t: nothing at or before it can come.
        for i in 0..self.pending.len() {
            if self.pending[i].t_ns < t && self.pending[i].sealed.is_none() {
                let s = self.snapshot();
                self.pending[i].sealed = Some(s);
            }
        }
        self.now = t;
        t
    }

    fn snapshot(&self) -> Option<Snapshot> {
        if self.window.is_empty() {
            return None;
        }
        let mut q = [0.0; QPOS_DIM];
        let mut v = [0.0; QPOS_DIM];
        for (arm, j) in self.joints.iter().enumerate() {
            if self.cfg.arms.has(arm) {
                joints_into(&mut q, &mut v, arm, j.as_ref()?);
            }
        }
        Some((q, v, window_mean(self.window.iter())))
    }

    /// One raw F/T sample.
    pub fn push_wrench(&mut self, s: WrenchIn) {
        let t = self.advance(s.t_ns);
        self.window.push_back(WrenchIn { t_ns: t, ..s });
        match self.cfg.ft_window {
            FtWindow::Samples(n) => {
                while self.window.len() > n.max(1) {
                    self.window.pop_front();
                }
            }
            FtWindow::Seconds(sec) => {
                let w = FtWindow::window_ns(sec);
                while self.window.front().is_some_and(|x| t - x.t_ns >= w) {
                    self.window.pop_front();
                }
            }
        }
        self.resolve();
    }

    /// One arm's joint sample.
    pub fn push_joints(&mut self, arm: ArmSlot, j: JointsIn) {
        let t = self.advance(j.t_ns);
        self.joints[arm.idx()] = Some(JointsIn { t_ns: t, ..j });
        self.resolve();
    }

    /// One left-camera frame.
    pub fn push_left(&mut self, f: FrameIn<I>) {
        let t = self.advance(f.t_ns);
        self.stats.left_frames += 1;
        self.pending.push_back(Pending {
            left_index: self.next_left,
            t_ns: t,
            image: f.image,
            sealed: None,
        });
        self.next_left += 1;
        self.resolve();
    }

    /// One right-camera frame.
    pub fn push_right(&mut self, f: FrameIn<I>) {
        let t = self.advance(f.t_ns);
        self.stats.right_frames += 1;
        self.rights.push_back(FrameIn { t_ns: t, ..f });
        self.rights_used.push_back(false);
        self.resolve();
    }

    /// Observations ready so far, oldest first.
    pub fn pop(&mut self) -> Option<Observation<I>> {
        self.ready.pop_front()
    }

    /// Ends the stream: decides every waiting frame and returns all observations not yet
    /// popped.
    pub fn finish(&mut self) -> Vec<Observation<I>> {
        for i in 0..self.pending.len() {
            if self.pending[i].sealed.is_none() {
                let s = self.snapshot();
                self.pending[i].sealed = Some(s);
            }
        }
        self.resolve_with(true);
        self.stats.unused_right += self.rights_used.iter().filter(|u| !**u).count() as u64;
        self.rights.clear();
        self.rights_used.clear();
        self.ready.drain(..).collect()
    }

    fn resolve(&mut self) {
        self.resolve_with(false);
    }

    fn resolve_with(&mut self, end: bool) {
        let tol = self.cfg.stereo_tolerance_ns;
        while let Some(p) = self.pending.front() {
            let Some(sealed) = p.sealed else { break };
            let Some((qpos, qvel, wrench)) = sealed else {
                self.stats.warmup += 1;
                self.pending.pop_front();
                continue;
            };
            let decided =
                end || self.now > p.t_ns + tol || self.rights.iter().any(|r| r.t_ns >= p.t_ns);
            if !decided {
                break;
            }
            let p = self.pending.pop_front().expect("front exists");
            let times: Vec<u64> = self.rights.iter().map(|r| r.t_ns).collect();
            match nearest_within(&times, p.t_ns, tol) {
                None => self.stats.unpaired += 1,
                Some(ri) => {
                    self.rights_used[ri] = true;
                    self.stats.kept += 1;
                    self.ready.push_back(Observation {
                        left_index: p.left_index,
                        t_ns: p.t_ns,
                        t_right_ns: times[ri],
                        left: p.image,
                        right: self.rights[ri].image.clone(),
                        qpos,
                        qvel,
                        wrench,
                    });
                }
            }
        }
        // Forget right frames no waiting (or future) left frame can pair with.
        let horizon = self.pending.front().map_or(self.now, |p| p.t_ns);
        while self
            .rights
            .front()
            .is_some_and(|r| r.t_ns.saturating_add(tol) < horizon)
        {
            self.rights.pop_front();
            if !self.rights_used.pop_front().unwrap_or(true) {
                self.stats.unused_right += 1;
            }
        }
    }
}

/// Replays a whole recording through [`StreamAligner`] in merged time order (ties:
/// F/T, PSM1, PSM2, right, left — so a frame sees the samples that share its stamp).
pub fn observations_streamed<I: Clone>(
    input: &EpisodeInput<I>,
    cfg: &PreprocessConfig,
) -> (Vec<Observation<I>>, AlignStats) {
    enum Ev<'a, I> {
        W(&'a WrenchIn),
        J(ArmSlot, &'a JointsIn),
        R(&'a FrameIn<I>),
        L(&'a FrameIn<I>),
    }
    let mut evs: Vec<(u64, u8, Ev<I>)> = Vec::new();
    evs.extend(input.wrench.iter().map(|s| (s.t_ns, 0, Ev::W(s))));
    evs.extend(
        input
            .psm1
            .iter()
            .map(|s| (s.t_ns, 1, Ev::J(ArmSlot::Psm1, s))),
    );
    evs.extend(
        input
            .psm2
            .iter()
            .map(|s| (s.t_ns, 2, Ev::J(ArmSlot::Psm2, s))),
    );
    evs.extend(input.right.iter().map(|s| (s.t_ns, 3, Ev::R(s))));
    evs.extend(input.left.iter().map(|s| (s.t_ns, 4, Ev::L(s))));
    evs.sort_by_key(|e| (e.0, e.1));
    let mut a = StreamAligner::new(*cfg);
    let mut out = Vec::new();
    for (_, _, e) in evs {
        match e {
            Ev::W(s) => a.push_wrench(*s),
            Ev::J(arm, j) => a.push_joints(arm, *j),
            Ev::R(f) => a.push_right(f.clone()),
            Ev::L(f) => a.push_left(f.clone()),
        }
        while let Some(o) = a.pop() {
            out.push(o);
        }
    }
    out.extend(a.finish());
    (out, a.stats())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(jitter: bool) -> EpisodeInput<u32> {
        let mut inp = EpisodeInput::default();
        let ms = 1_000_000u64;
        for i in 0..4000u64 {
            let t = 1_000 * ms + i * 1_250_000 + if jitter { (i * 7919) % 300_000 } else { 0 };
            let x = i as f64;
            inp.wrench.push(WrenchIn {
                t_ns: t,
                wrench: [x.sin(), x * 0.5, (x * 0.1).cos(), 1.0, -x, x * x * 1e-3],
            });
        }
        for i in 0..500u64 {
            let t = 1_003 * ms + i * 10 * ms;
            let mut p = [0.0; 7];
            for (k, v) in p.iter_mut().enumerate() {
                *v = i as f64 * 0.01 + k as f64;
            }
            inp.psm1.push(JointsIn {
                t_ns: t,
                position: p,
                velocity: [0.1; 7],
            });
            inp.psm2.push(JointsIn {
                t_ns: t + 2 * ms,
                position: p.map(|v| -v),
                velocity: [0.2; 7],
            });
        }
        for i in 0..150u64 {
            let t = 1_000 * ms + i * 33_333_333;
            inp.left.push(FrameIn {
                t_ns: t,
                image: i as u32,
            });
            // every 10th right frame is late beyond tolerance
            let dt = if i % 10 == 3 { 15 * ms } else { (i % 3) * ms };
            inp.right.push(FrameIn {
                t_ns: t + dt,
                image: 1000 + i as u32,
            });
        }
        inp
    }

    #[test]
    fn streaming_equals_batch() {
        for jitter in [false, true] {
            for w in [
                FtWindow::Samples(1),
                FtWindow::Samples(40),
                FtWindow::Seconds(0.05),
                FtWindow::Seconds(0.0123),
            ] {
                let cfg = PreprocessConfig {
                    ft_window: w,
                    ..Default::default()
                };
                let inp = input(jitter);
                let (b, bs) = observations_batch(&inp, &cfg);
                let (s, ss) = observations_streamed(&inp, &cfg);
                assert!(!b.is_empty());
                assert_eq!(b, s, "window {w:?}");
                assert_eq!(bs, ss);
                assert!(bs.unpaired >= 14, "{bs:?}");
                assert!(bs.warmup >= 1);
            }
        }
    }

    /// One arm's observations are the both-arms ones with the other arm zeroed, and they
    /// do not wait for the other arm: with PSM2 silent (a one-PSM rig), `Psm1` aligns
    /// the same frames and `Both` none.
    #[test]
    fn one_arm_waits_only_for_its_arm() {
        let both = PreprocessConfig::default();
        let inp = input(true);
        let full = align_episode(inp.clone(), &both);
        for arms in [Arms::Psm1, Arms::Psm2] {
            let cfg = PreprocessConfig { arms, ..both };
            let one = align_episode(inp.clone(), &cfg);
            // PSM2's first sample is 2 ms after PSM1's: different arms, different warmup.
            assert!(!one.observations.is_empty());
            let by_frame = |i: usize| full.observations.iter().position(|o| o.left_index == i);
            for (o, a) in one.observations.iter().zip(&one.actions) {
                let Some(k) = by_frame(o.left_index) else {
                    continue;
                };
                // Kept columns as the both-arms row, the others zero.
                let want = |full: &[f64; QPOS_DIM]| -> [f64; QPOS_DIM] {
                    std::array::from_fn(|c| {
                        if arms.columns().contains(&c) {
                            full[c]
                        } else {
                            0.0
                        }
                    })
                };
                assert_eq!(o.qpos, want(&full.observations[k].qpos));
                assert_eq!(*a, want(&full.actions[k]));
            }
            let (s, _) = observations_streamed(&inp, &cfg);
            assert_eq!(observations_batch(&inp, &cfg).0, s, "{arms:?}");
        }
        let mut one_psm = inp.clone();
        one_psm.psm2.clear();
        let psm1 = PreprocessConfig {
            arms: Arms::Psm1,
            ..both
        };
        let (o1, _) = observations_batch(&one_psm, &psm1);
        assert_eq!(o1, observations_batch(&inp, &psm1).0);
        let (ob, sb) = observations_batch(&one_psm, &both);
        assert!(ob.is_empty());
        assert_eq!(sb.warmup, sb.left_frames);
        assert_eq!(observations_streamed(&one_psm, &psm1).0, o1);
    }

    #[test]
    fn arms_names_and_columns() {
        for a in [Arms::Both, Arms::Psm1, Arms::Psm2] {
            assert_eq!(Arms::parse(a.as_str()), Some(a));
            assert_eq!(a.dim(), a.columns().len());
        }
        assert_eq!(Arms::Psm2.columns(), 7..14);
        assert_eq!(Arms::parse("PSM1"), None);
    }

    #[test]
    fn window_parse() {
        assert_eq!(FtWindow::parse("40"), Some(FtWindow::Samples(40)));
        assert_eq!(FtWindow::parse("40samples"), Some(FtWindow::Samples(40)));
        assert_eq!(FtWindow::parse("0.05s"), Some(FtWindow::Seconds(0.05)));
        assert_eq!(FtWindow::parse("50ms"), Some(FtWindow::Seconds(0.05)));
        assert_eq!(FtWindow::parse("0"), None);
        assert_eq!(FtWindow::parse("x"), None);
    }

    #[test]
    fn nearest_ties_to_earlier() {
        assert_eq!(nearest_within(&[8, 12], 10, 5), Some(0));
        assert_eq!(nearest_within(&[8, 11], 10, 5), Some(1));
        assert_eq!(nearest_within(&[1, 30], 10, 5), None);
        assert_eq!(nearest_within(&[], 10, 5), None);
    }
}
