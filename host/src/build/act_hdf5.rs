//! The ACT output: one HDF5 file per episode in the layout of ACT's `record_sim_episodes`
//! (`/observations/{qpos,qvel,force,t_ns,images/left,images/right}`, `/action`, with the
//! conventions as attributes), and `dataset_stats.json` with the statistics ACT's
//! `get_norm_stats` computes. A file appears under its final name only when complete.

use std::path::Path;

use anyhow::Result;
use schemas::preprocess::{OBSERVATION_CONVENTION, QPOS_DIM, WRENCH_DIM};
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

/// Writes episode `ep` (read from `source`, its frames decoded from `p`) to `path`,
/// through `path.hdf5.part` renamed when complete.
pub(super) fn write_act(
    path: &Path,
    ep: &Episode,
    p: &Prepared,
    source: &Path,
    opts: &BuildOpts,
) -> Result<()> {
    let tmp = path.with_extension("hdf5.part");
    let r = (|| -> Result<()> {
        // Objects are created in this order (rows, image datasets, action, then the
        // pixels), which fixes the file's bytes.
        let f = hdf5::File::create(&tmp)?;
        write_attrs(&f, source, opts)?;
        // The device latencies the rows were aligned with, ns per source.
        str_attr(&f, "latency_ns", &serde_json::to_string(&p.meta.latency)?)?;
        let obs = f.create_group("observations")?;
        write_observations(&obs, ep)?;
        let images = image_datasets(&obs, ep)?;
        f.new_dataset_builder()
            .with_data(&rows(&ep.action, ep.frames, QPOS_DIM)?)
            .create("action")?;
        // The images, a block at a time as they are decoded.
        let (h, w) = (ep.height as usize, ep.width as usize);
        p.for_each_block(source, opts.resize.is_some(), |row, l, r| {
            let m = l.len() / (h * w * 3);
            for (ds, px) in [(&images.0, l), (&images.1, r)] {
                let arr = ndarray::ArrayView4::from_shape((m, h, w, 3), px)?;
                ds.write_slice(&arr, ndarray::s![row..row + m, .., .., ..])?;
            }
            Ok(())
        })?;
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

/// The file's attributes: sim flag, conventions, F/T window, source file name.
fn write_attrs(f: &hdf5::File, source: &Path, opts: &BuildOpts) -> Result<()> {
    f.new_attr::<bool>()
        .create("sim")?
        .write_scalar(&opts.act_sim)?;
    str_attr(f, "action_convention", opts.action.describe())?;
    str_attr(f, "action", opts.action.as_str())?;
    str_attr(f, "observation_convention", OBSERVATION_CONVENTION)?;
    str_attr(f, "ft_window", &opts.preprocess.ft_window.describe())?;
    str_attr(
        f,
        "source",
        &source
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    )
}

/// `v` as `n` rows of `d`.
fn rows(v: &[f32], n: usize, d: usize) -> Result<ndarray::Array2<f32>> {
    Ok(ndarray::ArrayView2::from_shape((n, d), v)?.to_owned())
}

/// `/observations/{qpos,qvel,force,t_ns}`.
fn write_observations(obs: &hdf5::Group, ep: &Episode) -> Result<()> {
    let n = ep.frames;
    obs.new_dataset_builder()
        .with_data(&rows(&ep.qpos, n, QPOS_DIM)?)
        .create("qpos")?;
    obs.new_dataset_builder()
        .with_data(&rows(&ep.qvel, n, QPOS_DIM)?)
        .create("qvel")?;
    obs.new_dataset_builder()
        .with_data(&rows(&ep.force, n, WRENCH_DIM)?)
        .create("force")?;
    obs.new_dataset_builder()
        .with_data(&ndarray::ArrayView1::from(&ep.t_ns[..]))
        .create("t_ns")?;
    Ok(())
}

/// `/observations/images/{left,right}`, empty: one chunk per frame, filled as the frames
/// are decoded.
fn image_datasets(obs: &hdf5::Group, ep: &Episode) -> Result<(hdf5::Dataset, hdf5::Dataset)> {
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
pub(super) fn write_act_stats(dir: &Path, eps: &[(usize, &Found, &Episode)]) -> Result<()> {
    let mut q = Feat::new(QPOS_DIM);
    let mut a = Feat::new(QPOS_DIM);
    let mut fo = Feat::new(WRENCH_DIM);
    for (_, _, e) in eps {
        q.merge(&Feat::of_rows(&e.qpos, QPOS_DIM));
        a.merge(&Feat::of_rows(&e.action, QPOS_DIM));
        fo.merge(&Feat::of_rows(&e.force, WRENCH_DIM));
    }
    let clip = |v: Vec<f64>| v.into_iter().map(|x| x.max(1e-2)).collect::<Vec<_>>();
    let stats = json!({
        "note": "ACT get_norm_stats: mean and unbiased std (ddof=1) over all frames of all episodes, std clipped at 1e-2",
        "episodes": eps.len(),
        "frames": q.n,
        "qpos_mean": q.mean, "qpos_std": clip(q.std_sample()),
        "action_mean": a.mean, "action_std": clip(a.std_sample()),
        "force_mean": fo.mean, "force_std": clip(fo.std_sample()),
        "example_qpos": eps.first().map(|e| e.2.qpos[..QPOS_DIM].to_vec()),
    });
    std::fs::write(
        dir.join("dataset_stats.json"),
        serde_json::to_vec_pretty(&stats)?,
    )?;
    Ok(())
}
