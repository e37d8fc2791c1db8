//! `policy replay`: the replay check. Each recorded demonstration's actions go back
//! through the runner and daq's command path against the simulator, on the tissue pose
//! of that demonstration's seed, and the simulator judges the result. A demonstration
//! that succeeded should succeed again: this proves the runner, daq's command path and
//! the simulator independent of any learning.
//!
//! How the actions are sent: as a [`ChunkPolicy`] ([`ReplayPolicy`]). At each
//! observation it answers, by the time since the replay episode's start, with the
//! demonstration's actions from then on — exactly what `host build` stores as the
//! action (`schemas::preprocess::ACTION_CONVENTION`: the follower's measured joints at
//! the next left-camera frame), time-aligned by the two episodes' starts. A perfect
//! imitation policy would answer the same, so the runner's temporal ensembling, its
//! interpolation to 100 Hz and its safety gate are all exercised, as in a rollout. The
//! clock, not the observation, picks the rows: the observation reaches the policy a
//! few milliseconds after its frame (the merge hold-back and the stereo pairing), far
//! under one 33 ms frame.
//!
//! The seed: episode k of a `daq record --sim` session is seeded `--seed + k`, and daq
//! writes it (with the material and the ranges) into the episode's `forceact.world`
//! metadata. The replay session (`daq record --sim --no-expert`) must be started with
//! the demonstrations' `--seed`, material and ranges; before each replay the world's
//! spec is read back from the simulator (`GET /state` on the `sim_control` endpoint of
//! `rings.json`) and must match the demonstration's. Where demonstrations are missing
//! (a subset), the episodes between are started and discarded at once to reach the next
//! seed; a replay session already past a seed is refused.

use crate::model::ChunkPolicy;
use crate::runner::{run, RunConfig, RunSummary};
use crate::stats::{MeanStd, NormStats};
use anyhow::{bail, Context, Result};
use schemas::clock::mono_now_ns;
use schemas::control::Command;
use schemas::preprocess::{align_episode, PreprocessConfig, QPOS_DIM};
use schemas::recording as rec;
use schemas::sim_api::{EpisodeSpec, Material, Outcome, Ranges};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tch::{Device, Tensor};

pub use crate::rollout::DaqControl;

/// A demonstration's actions, timed from its episode's start.
#[derive(Clone, Debug)]
pub struct Demo {
    pub path: PathBuf,
    pub session: String,
    pub episode: u32,
    /// The simulated world it was recorded in.
    pub seed: u64,
    /// `None` for recordings made before daq wrote `forceact.world`.
    pub material: Option<Material>,
    pub ranges: Option<Ranges>,
    /// The label it was recorded with (the judge's, on the simulated rig).
    pub label: Option<rec::Label>,
    /// Episode length (start to stop), s.
    pub duration_s: f64,
    /// Time of each observation since the episode's start, ns (non-decreasing).
    pub t_ns: Vec<u64>,
    /// The action of each observation (14 joints).
    pub actions: Vec<[f64; QPOS_DIM]>,
}

impl Demo {
    /// Reads a demonstration. `base_seed`: the `--seed` of the session that recorded it,
    /// for recordings without `forceact.world` metadata (the seed is then base + episode).
    pub fn load(path: &Path, base_seed: Option<u64>) -> Result<Demo> {
        let (scan, streams) = schemas::read::load(path, false)?;
        let meta = |record: &str, key: &str| scan.meta(record, key).map(str::to_owned);
        let episode: u32 = meta(rec::META_SESSION, rec::KEY_EPISODE)
            .and_then(|e| e.parse().ok())
            .with_context(|| format!("{}: no episode number in its metadata", path.display()))?;
        let session = meta(rec::META_SESSION, rec::KEY_SESSION).unwrap_or_default();
        let seed = match meta(rec::META_WORLD, rec::KEY_SEED) {
            Some(s) => s.parse().with_context(|| {
                format!(
                    "{}: forceact.world seed {s:?} is not a number",
                    path.display()
                )
            })?,
            None => match base_seed {
                Some(b) => b + u64::from(episode),
                None => bail!(
                    "{}: no forceact.world metadata (recorded by an older daq); give \
                     --demo-seed, the --seed its session was recorded with",
                    path.display()
                ),
            },
        };
        let material = meta(rec::META_WORLD, rec::KEY_MATERIAL)
            .map(|m| m.parse::<Material>().map_err(anyhow::Error::msg))
            .transpose()
            .with_context(|| format!("{}: forceact.world material", path.display()))?;
        let ranges = meta(rec::META_WORLD, rec::KEY_RANGES)
            .map(|r| serde_json::from_str::<Ranges>(&r))
            .transpose()
            .with_context(|| format!("{}: forceact.world ranges", path.display()))?;
        let ns = |key: &str| -> Result<u64> {
            meta(rec::META_EPISODE, key)
                .and_then(|v| v.parse().ok())
                .with_context(|| {
                    format!(
                        "{}: no {key} in its forceact.episode record",
                        path.display()
                    )
                })
        };
        let (start, stop) = (ns(rec::KEY_START_NS)?, ns(rec::KEY_STOP_NS)?);
        let aligned = align_episode(streams.input, &PreprocessConfig::default());
        if aligned.observations.is_empty() {
            bail!(
                "{}: no observations after alignment ({:?}); a replay needs the cameras",
                path.display(),
                aligned.stats
            );
        }
        Ok(Demo {
            path: path.to_owned(),
            session,
            episode,
            seed,
            material,
            ranges,
            label: scan.label(),
            duration_s: stop.saturating_sub(start) as f64 * 1e-9,
            t_ns: aligned
                .observations
                .iter()
                .map(|o| o.t_ns.saturating_sub(start))
                .collect(),
            actions: aligned.actions,
        })
    }

    /// The index of the observation at `t_ns` after the start: the last at or before it.
    fn index_at(&self, t_ns: u64) -> usize {
        self.t_ns.partition_point(|&t| t <= t_ns).saturating_sub(1)
    }
}

/// The demonstrations among `inputs` (MCAP files, or folders of them such as a session
/// folder), in seed order. Discarded episodes are left out.
pub fn load_demos(inputs: &[PathBuf], base_seed: Option<u64>) -> Result<Vec<Demo>> {
    let found = schemas::read::discover(inputs)?;
    let mut demos = Vec::new();
    for f in found {
        if f.index_label == Some(rec::Label::Discarded) {
            continue;
        }
        let d = Demo::load(&f.path, base_seed)?;
        if d.label == Some(rec::Label::Discarded) {
            continue;
        }
        demos.push(d);
    }
    if demos.is_empty() {
        bail!("no demonstrations in {inputs:?}");
    }
    demos.sort_by_key(|d| d.seed);
    if let Some(w) = demos.windows(2).find(|w| w[0].seed == w[1].seed) {
        bail!(
            "{} and {} have the same seed {}: replay one session at a time",
            w[0].path.display(),
            w[1].path.display(),
            w[0].seed
        );
    }
    Ok(demos)
}

/// A demonstration as a policy: answers with the recorded actions from the time since
/// `t0_ns` on (identity normalisation, so the runner's de-normalisation leaves them as
/// they were recorded).
pub struct ReplayPolicy<'a> {
    demo: &'a Demo,
    chunk: usize,
    t0_ns: u64,
    stats: NormStats,
}

impl<'a> ReplayPolicy<'a> {
    /// Replays `demo` in chunks of `chunk` actions, its time 0 at `t0_ns`
    /// (`CLOCK_MONOTONIC`).
    pub fn new(demo: &'a Demo, chunk: usize, t0_ns: u64) -> Self {
        let id = |n: usize| MeanStd {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        };
        ReplayPolicy {
            demo,
            chunk: chunk.max(1),
            t0_ns,
            stats: NormStats {
                qpos: id(QPOS_DIM),
                action: id(QPOS_DIM),
                force: id(6),
                action_frame: crate::stats::ActionFrame::Absolute,
                convention: schemas::preprocess::ActionConvention::NextMeasured,
                arms: schemas::preprocess::Arms::Both,
            },
        }
    }

    /// The chunk for time `t_ns` after the start: the actions of the observation then and
    /// of the `chunk - 1` after it (the last one repeated past the end: hold there).
    pub fn chunk_at(&self, t_ns: u64) -> Vec<f32> {
        let k = self.demo.index_at(t_ns);
        let last = self.demo.actions.len() - 1;
        (0..self.chunk)
            .flat_map(|i| self.demo.actions[(k + i).min(last)])
            .map(|v| v as f32)
            .collect()
    }
}

impl ChunkPolicy for ReplayPolicy<'_> {
    fn predict(
        &self,
        _images: &Tensor,
        qpos: &Tensor,
        _force: &Tensor,
    ) -> Result<Tensor, tch::TchError> {
        let b = qpos.size().first().copied().unwrap_or(1);
        let rows = self.chunk_at(mono_now_ns().saturating_sub(self.t0_ns));
        Ok(Tensor::from_slice(&rows)
            .view([1, self.chunk as i64, QPOS_DIM as i64])
            .repeat([b, 1, 1]))
    }

    fn stats(&self) -> &NormStats {
        &self.stats
    }

    fn device(&self) -> Device {
        Device::Cpu
    }
}

/// How the replays run.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    /// The replay session's folder (`<out>/<session>` of `daq record --sim --no-expert`).
    pub session_dir: PathBuf,
    /// Seconds run past each demonstration's length (the replayed arm trails the
    /// recorded one by its tracking lag; the last action is held).
    pub margin_s: f64,
    /// Chunk length the replay answers with (the temporal ensembler's window).
    pub chunk: usize,
}

/// One replay's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReplayResult {
    pub replay: u32,
    /// The demonstration replayed.
    pub demo: String,
    pub demo_episode: u32,
    pub seed: u64,
    /// The demonstration's recorded label.
    pub demo_label: Option<String>,
    /// The replay's episode in the replay session, and its file.
    pub episode: Option<u32>,
    pub file: Option<String>,
    pub success: bool,
    pub seconds: f64,
    /// daq's reply to `stop`, as text.
    pub daq: String,
    /// The simulator's judge at the stop.
    pub outcome: Option<Outcome>,
    pub runner: RunSummary,
}

/// The simulator's world spec now (`GET /state` on the session's `sim_control`).
fn world_spec(control: SocketAddr) -> Result<EpisodeSpec> {
    let mut s = TcpStream::connect_timeout(&control, Duration::from_secs(2))
        .with_context(|| format!("connecting to the simulator's control endpoint {control}"))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(
        s,
        "GET /state HTTP/1.1\r\nHost: {control}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )?;
    let mut reply = Vec::new();
    s.read_to_end(&mut reply)?;
    let body = reply
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .map(|i| &reply[i + 4..])
        .context("the simulator's GET /state reply has no body")?;
    #[derive(serde::Deserialize)]
    struct State {
        episode: EpisodeSpec,
    }
    let st: State =
        serde_json::from_slice(body).context("the simulator's GET /state is not its state")?;
    Ok(st.episode)
}

/// The replay session's simulator control endpoint, from its `rings.json`.
fn sim_control(session_dir: &Path) -> Result<SocketAddr> {
    let p = session_dir.join("rings.json");
    let v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?,
    )
    .with_context(|| format!("{} is not valid", p.display()))?;
    v["sim_control"]
        .as_str()
        .and_then(|s| s.parse().ok())
        .with_context(|| {
            format!(
                "{} names no simulator: replay against `daq record --sim --no-expert`",
                p.display()
            )
        })
}

/// Starts the replay session's episode seeded `demo.seed` (discarding the episodes of
/// seeds before it) and returns the start's reply and time.
fn start_at_seed(
    ctl: &DaqControl,
    control: SocketAddr,
    demo: &Demo,
) -> Result<(schemas::control::Reply, u64)> {
    loop {
        ctl.wait_idle(Duration::from_secs(60))?;
        let started = ctl.request(Command::Start)?;
        let t0 = mono_now_ns();
        if !started.ok {
            bail!("daq refused to start a replay: {}", started.message);
        }
        let spec = world_spec(control)?;
        let mismatch = if spec.seed > demo.seed {
            Some(format!(
                "the replay session is at seed {}, past the demonstration's seed {}",
                spec.seed, demo.seed
            ))
        } else if demo.material.is_some_and(|m| m != spec.material) {
            Some(format!(
                "the replay session's material is {}, the demonstration's {}",
                spec.material,
                demo.material.unwrap_or_default()
            ))
        } else if demo.ranges.as_ref().is_some_and(|r| *r != spec.ranges) {
            Some(format!(
                "the replay session's ranges are {:?}, the demonstration's {:?}",
                spec.ranges, demo.ranges
            ))
        } else {
            None
        };
        if let Some(why) = mismatch {
            ctl.request(Command::Discard)?;
            bail!(
                "{}: {why}; start the replay session as `daq record --sim --no-expert \
                 --seed <the demonstrations' --seed>` with their --sim-material and ranges",
                demo.path.display()
            );
        }
        if spec.seed == demo.seed {
            return Ok((started, t0));
        }
        // A seed without a demonstration: skip it.
        let r = ctl.request(Command::Discard)?;
        tracing::info!("seed {} has no demonstration: {}", spec.seed, r.message);
    }
}

/// Replays the demonstrations one after another; `on_result` sees each as it ends.
pub fn replays(
    demos: &[Demo],
    base: &RunConfig,
    opts: &ReplayOptions,
    stop: &AtomicBool,
    mut on_result: impl FnMut(&ReplayResult),
) -> Result<Vec<ReplayResult>> {
    if opts.margin_s.is_nan() || opts.margin_s < 0.0 {
        bail!("--margin must be >= 0 s");
    }
    let ctl = DaqControl::connect(&opts.session_dir, Duration::from_secs(60))?;
    let control = sim_control(&opts.session_dir)?;
    let mut out = Vec::new();
    for (i, demo) in demos.iter().enumerate() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let not_before = mono_now_ns();
        let (started, t0) = start_at_seed(&ctl, control, demo)?;
        let seconds = demo.duration_s + opts.margin_s;
        let mut cfg = base.clone();
        cfg.not_before_ns = not_before;
        cfg.max_steps = (seconds * cfg.camera_hz).round().max(1.0) as u64;
        let policy = ReplayPolicy::new(demo, opts.chunk, t0);
        let summary = run(&policy, policy.chunk, &cfg, stop);
        // Whatever the runner did, the episode ends here and is judged.
        let stopped = ctl.request(Command::Stop)?;
        let summary = summary.with_context(|| format!("replay {i}: the runner failed"))?;
        let r = ReplayResult {
            replay: i as u32,
            demo: demo.path.display().to_string(),
            demo_episode: demo.episode,
            seed: demo.seed,
            demo_label: demo.label.map(|l| l.as_str().to_owned()),
            episode: started.episode,
            file: started.file,
            success: stopped.outcome.as_ref().is_some_and(|o| o.success),
            seconds,
            daq: stopped.text(),
            outcome: stopped.outcome,
            runner: summary,
        };
        on_result(&r);
        out.push(r);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo() -> Demo {
        Demo {
            path: PathBuf::from("d.mcap"),
            session: "s".into(),
            episode: 0,
            seed: 7,
            material: None,
            ranges: None,
            label: None,
            duration_s: 0.1,
            // Frames at 0, 33, 66 ms; action k is 10·k in every joint.
            t_ns: vec![0, 33_000_000, 66_000_000],
            actions: (0..3).map(|k| [10.0 * k as f64; QPOS_DIM]).collect(),
        }
    }

    #[test]
    fn chunks_follow_the_clock_and_hold_the_last_action() {
        let d = demo();
        let p = ReplayPolicy::new(&d, 4, 0);
        let first = |c: &[f32]| c.chunks(QPOS_DIM).map(|r| r[0]).collect::<Vec<_>>();
        assert_eq!(first(&p.chunk_at(0)), [0.0, 10.0, 20.0, 20.0]);
        assert_eq!(first(&p.chunk_at(32_999_999)), [0.0, 10.0, 20.0, 20.0]);
        assert_eq!(first(&p.chunk_at(33_000_000)), [10.0, 20.0, 20.0, 20.0]);
        assert_eq!(first(&p.chunk_at(5_000_000_000)), [20.0; 4]);
        // Through the policy interface: (B, chunk, 14), identity statistics.
        let out = p
            .predict(
                &Tensor::zeros([1], tch::kind::FLOAT_CPU),
                &Tensor::zeros([1, 14], tch::kind::FLOAT_CPU),
                &Tensor::zeros([1, 6], tch::kind::FLOAT_CPU),
            )
            .unwrap();
        assert_eq!(out.size(), [1, 4, 14]);
        let mut v = [3.0f32; 14];
        p.stats().action.denormalize(&mut v);
        assert_eq!(v, [3.0; 14]);
    }
}
