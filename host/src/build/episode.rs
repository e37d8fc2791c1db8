//! One episode through the build: read and aligned ([`Prepared`], frames still
//! compressed), its rows without images in memory ([`Episode`]), and the borrowed view of
//! those rows the LeRobot writer takes ([`EpisodeView`]). Both writers (ACT HDF5 and
//! LeRobot) start from these, and decode the frames with [`Prepared::for_each_block`].

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use schemas::latency::{self, Latencies};
use schemas::preprocess::{
    align_episode_with, ActionConvention, AlignStats, AlignedEpisode, Arms, WRENCH_DIM,
};
use schemas::read::{self, FrameData};
use schemas::recording::{self as rec, Label};

use super::decode;
use super::opts::BuildOpts;

/// A converted episode's rows in memory (images are streamed, never held whole); qpos,
/// qvel and action hold the build's arms only ([`Arms::columns`]).
pub(super) struct Episode {
    pub(super) frames: usize,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) qpos: Vec<f32>,
    pub(super) qvel: Vec<f32>,
    pub(super) force: Vec<f32>,
    pub(super) action: Vec<f32>,
    pub(super) t_ns: Vec<u64>,
    pub(super) align: AlignStats,
    pub(super) meta: EpisodeMeta,
}

/// What the recording says of its episode, kept in LeRobot's episode metadata.
#[derive(Clone, Debug, Default)]
pub(super) struct EpisodeMeta {
    pub(super) label: Label,
    /// The judge's verdict (JSON, as recorded), when the episode was judged.
    pub(super) outcome: Option<String>,
    pub(super) tissue: Option<String>,
    pub(super) operator: Option<String>,
    /// Mean rate of each recorded topic, Hz.
    pub(super) rates: Vec<(String, f64)>,
    /// The device latencies the streams were aligned with.
    pub(super) latency: Latencies,
}

/// The borrowed rows of an episode the LeRobot writer takes (images are streamed).
pub struct EpisodeView<'a> {
    pub frames: usize,
    pub qpos: &'a [f32],
    pub qvel: &'a [f32],
    pub force: &'a [f32],
    pub action: &'a [f32],
}

impl<'a> From<&'a Episode> for EpisodeView<'a> {
    fn from(e: &'a Episode) -> Self {
        EpisodeView {
            frames: e.frames,
            qpos: &e.qpos,
            qvel: &e.qvel,
            force: &e.force,
            action: &e.action,
        }
    }
}

/// An episode read and aligned, its frames still compressed.
pub(super) struct Prepared {
    pub(super) aligned: AlignedEpisode<Arc<FrameData>>,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) meta: EpisodeMeta,
}

/// Reads and aligns the recording at `path`; its image size is `opts.resize` or the
/// first left frame's.
pub(super) fn prepare(path: &Path, opts: &BuildOpts) -> Result<Prepared> {
    // Frames stay in the file until their block is decoded (decode::for_each_block).
    let (scan, streams) = read::load_with(path, false, read::Images::InFile)?;
    let arms = opts.preprocess.arms;
    // A stream that stopped (or began late) would become frames with stale joints or
    // images: such an episode is refused, as `host validate` reports it.
    let mut gaps = crate::check::coverage_errors(
        &scan,
        &streams,
        crate::check::Expect::default().coverage_slack_s,
    );
    // So would a stream that the device thinned out (F/T sequence gaps, arm timestamp
    // gaps): the frames would hold samples older than the 50 ms window says.
    gaps.extend(crate::check::device_loss(&scan, opts.max_device_loss).0);
    // An arm left out of the dataset cannot make its frames stale.
    let unused: Vec<&str> = ["/psm1/", "/psm2/"]
        .into_iter()
        .enumerate()
        .filter(|(k, _)| !arms.has(*k))
        .map(|(_, p)| p)
        .collect();
    gaps.retain(|g| !unused.iter().any(|p| g.starts_with(p)));
    if let Some(first) = gaps.first() {
        bail!(
            "{}: {first}{}; not converted (`host validate` lists every stream)",
            path.display(),
            if gaps.len() > 1 {
                format!(" (and {} more)", gaps.len() - 1)
            } else {
                String::new()
            }
        );
    }
    for (what, n) in [
        ("F/T (/ati/wrench)", streams.input.wrench.len()),
        ("left camera", streams.input.left.len()),
        ("right camera", streams.input.right.len()),
    ] {
        if n == 0 {
            bail!("{}: no {what} messages", path.display());
        }
    }
    let joints = [streams.input.psm1.len(), streams.input.psm2.len()];
    missing_arm(path, arms, joints, "joints", "measured_js", "")?;
    // The offsets daq already took off the stamps, and the ones to align with.
    let recorded = match scan.metadata.get(latency::META_LATENCY) {
        Some(m) => {
            Latencies::from_metadata(m).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
        }
        None => Latencies::default(),
    };
    let wanted = recorded.with(&opts.latency);
    let mut streams = streams;
    latency::restamp(&mut streams.input, &recorded, &wanted);
    let meta = EpisodeMeta {
        label: read::label_of(&scan, Some(&streams)),
        outcome: scan
            .meta(rec::META_EPISODE, rec::KEY_OUTCOME)
            .map(str::to_owned),
        tissue: scan
            .meta(rec::META_SESSION, rec::KEY_TISSUE)
            .map(str::to_owned),
        operator: scan
            .meta(rec::META_SESSION, rec::KEY_OPERATOR)
            .map(str::to_owned),
        rates: scan
            .channels
            .values()
            .map(|c| (c.topic.clone(), c.rate_hz))
            .collect(),
        latency: wanted,
    };
    if opts.action == ActionConvention::Setpoint {
        let n = [
            streams.input.psm1_setpoint.len(),
            streams.input.psm2_setpoint.len(),
        ];
        missing_arm(
            path,
            arms,
            n,
            "setpoints",
            "setpoint_js",
            " for --action setpoint",
        )?;
    }
    let aligned = align_episode_with(streams.input, &opts.preprocess, opts.action);
    if aligned.observations.is_empty() {
        bail!(
            "{}: no frames left after alignment ({:?})",
            path.display(),
            aligned.stats
        );
    }
    // The episode's image size: the first left frame's, or the configured one.
    let first = &aligned.observations[0];
    let (width, height) = match opts.resize {
        Some(wh) => wh,
        None => decode::frame_size(
            path,
            &format!("left frame {}", first.left_index),
            &first.left,
        )?,
    };
    Ok(Prepared {
        aligned,
        width,
        height,
        meta,
    })
}

/// An error naming the first arm of `arms` with no `what` messages (`counts`: PSM1's and
/// PSM2's on `/psmN/<topic>`), and the `--arms` that the recording's arms would build:
/// a rig with one PSM records no topic of the other.
fn missing_arm(
    path: &Path,
    arms: Arms,
    counts: [usize; 2],
    what: &str,
    topic: &str,
    why: &str,
) -> Result<()> {
    let Some(k) = (0..2).find(|k| arms.has(*k) && counts[*k] == 0) else {
        return Ok(());
    };
    let present = match counts.map(|n| n > 0) {
        [true, false] => Some(Arms::Psm1),
        [false, true] => Some(Arms::Psm2),
        _ => None,
    };
    let hint = match present {
        Some(a) => format!(
            "; the recording has PSM{}'s only: build it with --arms {}",
            2 - k,
            a.as_str()
        ),
        None => String::new(),
    };
    bail!(
        "{}: no PSM{} {what} (/psm{}/{topic}) messages, which --arms {} needs{why}{hint}",
        path.display(),
        k + 1,
        k + 1,
        arms.as_str()
    )
}

impl Prepared {
    /// The episode's rows without images, of the arms `arms` (the aligner's rows hold
    /// both, the one left out as zeros).
    pub(super) fn low_dim(&self, arms: Arms) -> Episode {
        let n = self.aligned.observations.len();
        let (cols, d) = (arms.columns(), arms.dim());
        let mut ep = Episode {
            frames: n,
            width: self.width,
            height: self.height,
            qpos: Vec::with_capacity(n * d),
            qvel: Vec::with_capacity(n * d),
            force: Vec::with_capacity(n * WRENCH_DIM),
            action: Vec::with_capacity(n * d),
            t_ns: Vec::with_capacity(n),
            align: self.aligned.stats,
            meta: self.meta.clone(),
        };
        for (o, a) in self.aligned.observations.iter().zip(&self.aligned.actions) {
            ep.qpos
                .extend(o.qpos[cols.clone()].iter().map(|v| *v as f32));
            ep.qvel
                .extend(o.qvel[cols.clone()].iter().map(|v| *v as f32));
            ep.force.extend(o.wrench.iter().map(|v| *v as f32));
            ep.action.extend(a[cols.clone()].iter().map(|v| *v as f32));
            ep.t_ns.push(o.t_ns);
        }
        ep
    }

    /// Decodes the episode's frames (read from `path`) a block at a time and hands each
    /// block to `sink` in order: (first row, left pixels, right pixels).
    pub(super) fn for_each_block(
        &self,
        path: &Path,
        resize: bool,
        sink: impl FnMut(usize, &[u8], &[u8]) -> Result<()>,
    ) -> Result<()> {
        let size = (self.width, self.height);
        decode::for_each_block(path, &self.aligned.observations, size, resize, sink)
    }
}
