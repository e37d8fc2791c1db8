//! Train/serve parity: replays a recording sample by sample, in stamp order with the
//! runner's hold-back, through the runner's streaming front end, and compares every
//! observation with the row `host build` wrote for the same frame. `policy parity`
//! runs this on a user's own recording and dataset.

use crate::runner::{obs_inputs, Frontend, Item, ObsInputs, MERGE_HOLDBACK_NS};
use anyhow::{bail, Context, Result};
use schemas::preprocess::{ArmSlot, FrameIn, PreprocessConfig};
use schemas::read::FrameData;
use std::path::Path;
use std::sync::Arc;

/// The observations the runner would have built from `recording`, live.
pub fn replay(recording: &Path, pre: PreprocessConfig, hw: (u32, u32)) -> Result<Vec<ObsInputs>> {
    let (_, streams) = schemas::read::load(recording, false)?;
    let input = streams.input;
    // Live frames are JPEG as the cameras send them.
    let jpeg = |f: &FrameIn<Arc<FrameData>>| -> Result<FrameIn<Arc<[u8]>>> {
        match &*f.image {
            FrameData::Jpeg(b) => Ok(FrameIn {
                t_ns: f.t_ns,
                image: Arc::from(b.as_slice()),
            }),
            FrameData::Raw { .. } => bail!(
                "{}: raw frames; the runner takes JPEG cameras",
                recording.display()
            ),
            // read::load keeps the frames' bytes; said, not assumed.
            FrameData::InFile { .. } => bail!(
                "{}: a frame was left in the file; read it with FrameSource",
                recording.display()
            ),
        }
    };
    let mut items: Vec<(u64, Item)> = Vec::new();
    items.extend(input.wrench.iter().map(|w| (w.t_ns, Item::Wrench(*w))));
    items.extend(
        input
            .psm1
            .iter()
            .map(|j| (j.t_ns, Item::Joints(ArmSlot::Psm1, *j))),
    );
    items.extend(
        input
            .psm2
            .iter()
            .map(|j| (j.t_ns, Item::Joints(ArmSlot::Psm2, *j))),
    );
    for l in &input.left {
        items.push((l.t_ns, Item::Left(jpeg(l)?)));
    }
    for r in &input.right {
        items.push((r.t_ns, Item::Right(jpeg(r)?)));
    }
    items.sort_by_key(|(t, _)| *t);
    let mut front = Frontend::new(pre);
    let mut obs = Vec::new();
    let mut next_round = 0u64;
    for (t, item) in items {
        front.push(item);
        // A round every 5 ms of recording time, as the runner polls its rings.
        if t >= next_round {
            front.advance(t.saturating_sub(MERGE_HOLDBACK_NS));
            while let Some(o) = front.pop() {
                obs.push(obs_inputs(&o, hw)?);
            }
            next_round = t + 5_000_000;
        }
    }
    front.advance(u64::MAX);
    while let Some(o) = front.pop() {
        obs.push(obs_inputs(&o, hw)?);
    }
    if front.out_of_order() != 0 {
        bail!("{} samples out of stamp order", front.out_of_order());
    }
    Ok(obs)
}

/// How a replay compared with a dataset episode.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ParityReport {
    pub rows: usize,
    pub streamed: usize,
    pub max_qpos_diff: f64,
    pub max_force_diff: f64,
    pub image_mismatches: usize,
}

impl ParityReport {
    /// Joints and wrench within `tol`, every image byte-identical.
    pub fn holds(&self, tol: f64) -> bool {
        self.streamed >= self.rows
            && self.max_qpos_diff <= tol
            && self.max_force_diff <= tol
            && self.image_mismatches == 0
    }
}

/// Replays `recording` and compares it with `episode` (an ACT HDF5 file built from it
/// with the same preprocessing and image size).
pub fn check(
    recording: &Path,
    episode: &Path,
    pre: PreprocessConfig,
    hw: (u32, u32),
) -> Result<ParityReport> {
    let f = hdf5::File::open(episode).with_context(|| format!("opening {}", episode.display()))?;
    let read = |n: &str| -> Result<Vec<f32>> { Ok(f.dataset(n)?.read_raw::<f32>()?) };
    let qpos = read("observations/qpos")?;
    let force = read("observations/force")?;
    let left = f.dataset("observations/images/left")?.read_raw::<u8>()?;
    let right = f.dataset("observations/images/right")?.read_raw::<u8>()?;
    let rows = qpos.len() / 14;
    let obs = replay(recording, pre, hw)?;
    let px = (hw.0 * hw.1 * 3) as usize;
    if left.len() != rows * px {
        bail!(
            "{}: images are not {}x{}; pass the size the dataset was built with",
            episode.display(),
            hw.0,
            hw.1
        );
    }
    let mut rep = ParityReport {
        rows,
        streamed: obs.len(),
        max_qpos_diff: 0.0,
        max_force_diff: 0.0,
        image_mismatches: 0,
    };
    for (k, o) in obs.iter().take(rows).enumerate() {
        for j in 0..14 {
            rep.max_qpos_diff = rep
                .max_qpos_diff
                .max((o.qpos[j] - qpos[k * 14 + j]).abs() as f64);
        }
        for j in 0..6 {
            rep.max_force_diff = rep
                .max_force_diff
                .max((o.force[j] - force[k * 6 + j]).abs() as f64);
        }
        rep.image_mismatches += (o.left.as_raw()[..] != left[k * px..(k + 1) * px]) as usize;
        rep.image_mismatches += (o.right.as_raw()[..] != right[k * px..(k + 1) * px]) as usize;
    }
    Ok(rep)
}
