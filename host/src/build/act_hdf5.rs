//! The ACT output: one HDF5 file per episode in the layout of ACT's `record_sim_episodes`
//! (`/observations/{qpos,qvel,force,t_ns,images/left,images/right}`, `/action`, with the
//! conventions as attributes), and `dataset_stats.json` with the statistics ACT's
//! `get_norm_stats` computes. A file appears under its final name only when complete.

use std::path::Path;

use anyhow::Result;
use schemas::latency::Latencies;
use schemas::preprocess::{Arms, OBSERVATION_CONVENTION, WRENCH_DIM};
use schemas::read::Found;
use serde_json::json;

use super::episode::{Episode, Prepared};
use super::opts::BuildOpts;
use super::stats::Feat;

fn str_attr(loc: &hdf5::Location, name: &str, v: &str) -> Result<()> {
    let v: hdf5::types::VarLenUnicode = v.parse().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    loc.new_attr::<hdf5::types::VarLenUnicode>()
        .create(name)?
        .write_scalar(&v)?;
    Ok(())
}

/// An ACT episode without its images: what the file's datasets hold, from a build
/// ([`Episode`]) or from `host convert` (rows read back from a LeRobot dataset).
pub(super) struct ActRows<'a> {
    pub(super) frames: usize,
    pub(super) width: u32,
    pub(super) height: u32,
    /// `frames × d`, `frames × d`, `frames × 6`, `frames × d`, row-major, `d` the
    /// values of [`ActAttrs::arms`] (14 or 7).
    pub(super) qpos: &'a [f32],
    pub(super) qvel: &'a [f32],
    pub(super) force: &'a [f32],
    pub(super) action: &'a [f32],
    /// One stamp per frame (`/observations/t_ns`).
    pub(super) t_ns: &'a [u64],
}

impl<'a> From<&'a Episode> for ActRows<'a> {
    fn from(e: &'a Episode) -> Self {
        ActRows {
            frames: e.frames,
            width: e.width,
            height: e.height,
            qpos: &e.qpos,
            qvel: &e.qvel,
            force: &e.force,
            action: &e.action,
            t_ns: &e.t_ns,
        }
    }
}

/// The file's attributes, in the order they are written.
#[derive(Clone, Debug)]
pub(super) struct ActAttrs {
    /// ACT's `sim` flag (`--act-sim`).
    pub(super) sim: bool,
    pub(super) action_convention: String,
    /// The convention's short name (`next-measured`, `setpoint`), what `policy train`
    /// reads.
    pub(super) action: String,
    /// The arms whose joints qpos, qvel and action hold (the `arms` attribute).
    pub(super) arms: Arms,
    pub(super) observation_convention: String,
    pub(super) ft_window: String,
    /// Where the episode came from (a build: the recording's file name).
    pub(super) source: String,
    /// The device latencies the rows were aligned with (JSON, ns per source).
    pub(super) latency_ns: String,
    /// Further string attributes, written last (`host convert` says what its t_ns are).
    pub(super) extra: Vec<(&'static str, String)>,
}

impl ActAttrs {
    /// A build's attributes for the episode read from `source`.
    fn of_build(source: &Path, opts: &BuildOpts, latency: &Latencies) -> Result<Self> {
        Ok(ActAttrs {
            sim: opts.act_sim,
            action_convention: opts.action.describe().into(),
            action: opts.action.as_str().into(),
            arms: opts.preprocess.arms,
            observation_convention: OBSERVATION_CONVENTION.into(),
            ft_window: opts.preprocess.ft_window.describe(),
            source: source
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            latency_ns: serde_json::to_string(latency)?,
            extra: Vec::new(),
        })
    }
}

/// Where an ACT file's images go: blocks of whole frames, in row order, as (first row,
/// left pixels, right pixels), each `rows × height × width × 3` bytes.
pub(super) type ImageSink<'s> = dyn FnMut(usize, &[u8], &[u8]) -> Result<()> + 's;

/// Writes episode `ep` (read from `source`, its frames decoded from `p`) to `path`,
/// through `path.hdf5.part` renamed when complete.
pub(super) fn write_act(
    path: &Path,
    ep: &Episode,
    p: &Prepared,
    source: &Path,
    opts: &BuildOpts,
) -> Result<()> {
    let attrs = ActAttrs::of_build(source, opts, &p.meta.latency)?;
    write_episode(path, &ActRows::from(ep), &attrs, |sink| {
        p.for_each_block(source, opts.resize.is_some(), sink)
    })
}

/// Writes one ACT file at `path` (through `path.hdf5.part`, renamed when complete):
/// `rows` and `attrs`, and the images `images` hands to its sink, which must cover every
/// row in order.
pub(super) fn write_episode(
    path: &Path,
    rows: &ActRows,
    attrs: &ActAttrs,
    images: impl FnOnce(&mut ImageSink) -> Result<()>,
) -> Result<()> {
    let tmp = path.with_extension("hdf5.part");
    let r = (|| -> Result<()> {
        // Objects are created in this order (rows, image datasets, action, then the
        // pixels), which fixes the file's bytes.
        let f = hdf5::File::create(&tmp)?;
        write_attrs(&f, attrs)?;
        let obs = f.create_group("observations")?;
        write_observations(&obs, rows, attrs.arms.dim())?;
        let images_ds = image_datasets(&obs, rows)?;
        f.new_dataset_builder()
            .with_data(&to_rows(rows.action, rows.frames, attrs.arms.dim())?)
            .create("action")?;
        // The images, a block at a time as they are decoded.
        let (h, w) = (rows.height as usize, rows.width as usize);
        let mut next = 0;
        images(&mut |row, l, r| {
            let m = l.len() / (h * w * 3);
            anyhow::ensure!(
                row == next && l.len() == m * h * w * 3 && r.len() == l.len(),
                "image block at row {row} of {} and {} bytes (expected row {next}, {w}x{h} frames)",
                l.len(),
                r.len()
            );
            anyhow::ensure!(
                row + m <= rows.frames,
                "images past the episode's {} rows",
                rows.frames
            );
            for (ds, px) in [(&images_ds.0, l), (&images_ds.1, r)] {
                let arr = ndarray::ArrayView4::from_shape((m, h, w, 3), px)?;
                ds.write_slice(&arr, ndarray::s![row..row + m, .., .., ..])?;
            }
            next = row + m;
            Ok(())
        })?;
        anyhow::ensure!(
            next == rows.frames,
            "images for {next} of {} rows",
            rows.frames
        );
        f.close()?;
        Ok(())
    })();
    if let Err(e) = r {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("{}: writing HDF5", path.display())));
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// The file's attributes: sim flag, conventions, arms, F/T window, source, latencies.
fn write_attrs(f: &hdf5::File, a: &ActAttrs) -> Result<()> {
    f.new_attr::<bool>().create("sim")?.write_scalar(&a.sim)?;
    str_attr(f, "action_convention", &a.action_convention)?;
    str_attr(f, "action", &a.action)?;
    str_attr(f, "arms", a.arms.as_str())?;
    str_attr(f, "observation_convention", &a.observation_convention)?;
    str_attr(f, "ft_window", &a.ft_window)?;
    str_attr(f, "source", &a.source)?;
    str_attr(f, "latency_ns", &a.latency_ns)?;
    for (k, v) in &a.extra {
        str_attr(f, k, v)?;
    }
    Ok(())
}

/// `v` as `n` rows of `d`.
fn to_rows(v: &[f32], n: usize, d: usize) -> Result<ndarray::Array2<f32>> {
    Ok(ndarray::ArrayView2::from_shape((n, d), v)?.to_owned())
}

/// `/observations/{qpos,qvel,force,t_ns}`, qpos and qvel `d` wide.
fn write_observations(obs: &hdf5::Group, ep: &ActRows, d: usize) -> Result<()> {
    let n = ep.frames;
    obs.new_dataset_builder()
        .with_data(&to_rows(ep.qpos, n, d)?)
        .create("qpos")?;
    obs.new_dataset_builder()
        .with_data(&to_rows(ep.qvel, n, d)?)
        .create("qvel")?;
    obs.new_dataset_builder()
        .with_data(&to_rows(ep.force, n, WRENCH_DIM)?)
        .create("force")?;
    anyhow::ensure!(ep.t_ns.len() == n, "{} stamps for {n} rows", ep.t_ns.len());
    obs.new_dataset_builder()
        .with_data(&ndarray::ArrayView1::from(ep.t_ns))
        .create("t_ns")?;
    Ok(())
}

/// `/observations/images/{left,right}`, empty: one chunk per frame, filled as the frames
/// are decoded.
fn image_datasets(obs: &hdf5::Group, ep: &ActRows) -> Result<(hdf5::Dataset, hdf5::Dataset)> {
    let imgs = obs.create_group("images")?;
    let (n, h, w) = (ep.frames, ep.height as usize, ep.width as usize);
    let image_ds = |name: &str| {
        imgs.new_dataset::<u8>()
            .shape((n, h, w, 3))
            .chunk((1, h, w, 3))
            // Whole chunks are written once: straight to the file, not via the cache.
            .chunk_cache(0, 0, 1.0)
            .create(name)
    };
    Ok((image_ds("left")?, image_ds("right")?))
}

/// `dataset_stats.json` of the episodes `eps` (in episode order).
pub(super) fn write_act_stats(
    dir: &Path,
    eps: &[(usize, &Found, &Episode)],
    arms: Arms,
) -> Result<()> {
    let mut s = ActStats::new(arms);
    for (_, _, e) in eps {
        s.add(&ActRows::from(*e));
    }
    s.write(dir)
}

/// The statistics of `dataset_stats.json`, episode by episode (in episode order: the
/// numbers depend on it in their last bits).
pub(super) struct ActStats {
    /// Values of a qpos or action row.
    dim: usize,
    episodes: usize,
    qpos: Feat,
    action: Feat,
    force: Feat,
    example_qpos: Option<Vec<f32>>,
}

impl ActStats {
    /// No episode yet, of rows holding `arms`.
    pub(super) fn new(arms: Arms) -> Self {
        let dim = arms.dim();
        ActStats {
            dim,
            episodes: 0,
            qpos: Feat::new(dim),
            action: Feat::new(dim),
            force: Feat::new(WRENCH_DIM),
            example_qpos: None,
        }
    }

    pub(super) fn add(&mut self, e: &ActRows) {
        self.episodes += 1;
        self.qpos.merge(&Feat::of_rows(e.qpos, self.dim));
        self.action.merge(&Feat::of_rows(e.action, self.dim));
        self.force.merge(&Feat::of_rows(e.force, WRENCH_DIM));
        if self.example_qpos.is_none() {
            self.example_qpos = e.qpos.get(..self.dim).map(<[f32]>::to_vec);
        }
    }

    /// Writes `dir/dataset_stats.json`.
    pub(super) fn write(&self, dir: &Path) -> Result<()> {
        let clip = |v: Vec<f64>| v.into_iter().map(|x| x.max(1e-2)).collect::<Vec<_>>();
        let (q, a, fo) = (&self.qpos, &self.action, &self.force);
        let stats = json!({
            "note": "ACT get_norm_stats: mean and unbiased std (ddof=1) over all frames of all episodes, std clipped at 1e-2",
            "episodes": self.episodes,
            "frames": q.n,
            "qpos_mean": q.mean, "qpos_std": clip(q.std_sample()),
            "action_mean": a.mean, "action_std": clip(a.std_sample()),
            "force_mean": fo.mean, "force_std": clip(fo.std_sample()),
            "example_qpos": self.example_qpos,
        });
        std::fs::write(
            dir.join("dataset_stats.json"),
            serde_json::to_vec_pretty(&stats)?,
        )?;
        Ok(())
    }
}
