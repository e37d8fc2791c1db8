//! `build`: recordings to training sets (ACT HDF5 and LeRobot v2.1), through the shared
//! preprocessing in `schemas::preprocess`.
//!
//! Output (under `--out`):
//! * `act/episode_N.hdf5` (N = the episode's index in the filtered, sorted input list, so
//!   shards never collide) and `act/dataset_stats.json` (this shard's statistics);
//! * `lerobot/` a LeRobot v2.1 dataset (episode indices 0.. within this output);
//! * `build_report.json`: every input, converted or why not.
//!
//! Everything written depends only on the inputs and the options (sorted inputs, results
//! gathered in input order, statistics combined sequentially, no times or host names), so
//! the same input gives byte-identical output whatever the thread count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use schemas::preprocess::{
    align_episode, AlignStats, PreprocessConfig, ACTION_CONVENTION, OBSERVATION_CONVENTION,
    QPOS_DIM, WRENCH_DIM,
};
use schemas::recording::Label;
use serde::Serialize;
use serde_json::json;

use crate::jpeg::JpegError;
use crate::read::{self, Found, FrameData};
use schemas::preprocess::AlignedEpisode;
use std::sync::Arc;

/// Which outputs to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Act,
    Lerobot,
    Both,
}

/// Options of a build.
#[derive(Clone, Debug)]
pub struct BuildOpts {
    pub inputs: Vec<PathBuf>,
    pub out: PathBuf,
    pub format: Format,
    pub preprocess: PreprocessConfig,
    /// Resize every image to (width, height); `None` keeps the camera's size.
    pub resize: Option<(u32, u32)>,
    pub success_only: bool,
    pub sessions: Vec<String>,
    pub labels: Vec<Label>,
    /// (i, n): keep the episodes whose index is i modulo n.
    pub shard: Option<(usize, usize)>,
    pub fps: u32,
    pub task: String,
    pub act_sim: bool,
    pub progress: bool,
}

/// One input's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    pub source: PathBuf,
    pub episode_index: Option<usize>,
    pub frames: usize,
    pub align: Option<AlignStats>,
    pub error: Option<String>,
}

/// Running statistics of one feature (Welford), per dimension.
#[derive(Clone, Debug, Default)]
pub struct Feat {
    pub n: u64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl Feat {
    fn new(dim: usize) -> Self {
        Feat {
            n: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
        }
    }

    pub fn push(&mut self, x: &[f64]) {
        self.n += 1;
        let n = self.n as f64;
        for (i, v) in x.iter().enumerate() {
            let d = v - self.mean[i];
            self.mean[i] += d / n;
            self.m2[i] += d * (v - self.mean[i]);
            self.min[i] = self.min[i].min(*v);
            self.max[i] = self.max[i].max(*v);
        }
    }

    /// Chan et al.'s combination (applied in episode order: deterministic).
    pub fn merge(&mut self, o: &Feat) {
        if o.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = o.clone();
            return;
        }
        let (na, nb) = (self.n as f64, o.n as f64);
        let n = na + nb;
        for i in 0..self.mean.len() {
            let d = o.mean[i] - self.mean[i];
            self.mean[i] += d * nb / n;
            self.m2[i] += o.m2[i] + d * d * na * nb / n;
            self.min[i] = self.min[i].min(o.min[i]);
            self.max[i] = self.max[i].max(o.max[i]);
        }
        self.n += o.n;
    }

    pub fn std_pop(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m| (m / (self.n.max(1) as f64)).sqrt())
            .collect()
    }

    pub fn std_sample(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m| (m / ((self.n.max(2) - 1) as f64)).sqrt())
            .collect()
    }

    fn lerobot_json(&self, image: bool) -> serde_json::Value {
        let wrap = |v: Vec<f64>| -> serde_json::Value {
            if image {
                json!(v.iter().map(|x| vec![vec![*x]]).collect::<Vec<_>>())
            } else {
                json!(v)
            }
        };
        json!({
            "min": wrap(self.min.clone()),
            "max": wrap(self.max.clone()),
            "mean": wrap(self.mean.clone()),
            "std": wrap(self.std_pop()),
            "count": [self.n],
        })
    }
}

/// Features whose statistics are kept (name, dimension, is image).
const FEATURES: [(&str, usize, bool); 11] = [
    ("observation.images.left", 3, true),
    ("observation.images.right", 3, true),
    ("observation.state", QPOS_DIM, false),
    ("observation.velocity", QPOS_DIM, false),
    ("observation.force", WRENCH_DIM, false),
    ("action", QPOS_DIM, false),
    ("timestamp", 1, false),
    ("frame_index", 1, false),
    ("episode_index", 1, false),
    ("index", 1, false),
    ("task_index", 1, false),
];

/// A converted episode's rows in memory (images are streamed, never held whole).
struct Episode {
    frames: usize,
    width: u32,
    height: u32,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    force: Vec<f32>,
    action: Vec<f32>,
    t_ns: Vec<u64>,
    align: AlignStats,
}

/// What a build did.
#[derive(Clone, Debug, Serialize)]
pub struct BuildSummary {
    pub converted: usize,
    pub failed: usize,
    pub skipped_by_filter: usize,
    pub frames: usize,
    pub outcomes: Vec<Outcome>,
}

/// Runs a build.
pub fn build(opts: &BuildOpts) -> Result<BuildSummary> {
    let found = read::discover(&opts.inputs)?;
    // Filters (labels may need the file's metadata).
    let keep: Vec<Option<Found>> = found
        .par_iter()
        .map(|f| {
            if !opts.sessions.is_empty() && !opts.sessions.contains(&f.session) {
                return None;
            }
            if opts.success_only || !opts.labels.is_empty() {
                let l = f.index_label.unwrap_or_else(|| quick_label(&f.path));
                if opts.success_only && l != Label::Success {
                    return None;
                }
                if !opts.labels.is_empty() && !opts.labels.contains(&l) {
                    return None;
                }
            }
            Some(f.clone())
        })
        .collect();
    let skipped = keep.iter().filter(|k| k.is_none()).count();
    let selected: Vec<(usize, Found)> = keep
        .into_iter()
        .flatten()
        .enumerate()
        .filter(|(i, _)| opts.shard.is_none_or(|(k, n)| i % n == k))
        .collect();

    let act_dir = opts.out.join("act");
    let lr_dir = opts.out.join("lerobot");
    let want_act = matches!(opts.format, Format::Act | Format::Both);
    let want_lr = matches!(opts.format, Format::Lerobot | Format::Both);
    if want_act {
        std::fs::create_dir_all(&act_dir)
            .with_context(|| format!("{}: cannot create", act_dir.display()))?;
    }
    if want_lr {
        std::fs::create_dir_all(lr_dir.join("meta"))?;
        std::fs::create_dir_all(lr_dir.join("data/chunk-000"))?;
    }

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(selected.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} episodes ({per_sec}, eta {eta}) {msg}",
            )
            .expect("valid template"),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    // Convert (parallel); LeRobot episode indices are assigned afterwards, so the
    // parquet files are written in a second parallel pass over the converted episodes.
    let converted: Vec<(usize, Found, Result<Episode>)> = selected
        .into_par_iter()
        .map(|(idx, f)| {
            let act = want_act.then(|| act_dir.join(format!("episode_{idx}.hdf5")));
            let r = convert(&f.path, opts, act.as_deref());
            bar.inc(1);
            if let Err(e) = &r {
                bar.println(format!("error: {e:#}"));
            }
            (idx, f, r)
        })
        .collect();
    bar.finish_and_clear();

    let mut outcomes = Vec::new();
    let mut ok: Vec<(usize, &Found, &Episode)> = Vec::new();
    for (idx, f, r) in &converted {
        match r {
            Ok(ep) => {
                outcomes.push(Outcome {
                    source: f.path.clone(),
                    episode_index: Some(*idx),
                    frames: ep.frames,
                    align: Some(ep.align),
                    error: None,
                });
                ok.push((*idx, f, ep));
            }
            Err(e) => outcomes.push(Outcome {
                source: f.path.clone(),
                episode_index: None,
                frames: 0,
                align: None,
                error: Some(format!("{e:#}")),
            }),
        }
    }

    if want_act {
        write_act_stats(&act_dir, &ok)?;
    }
    if want_lr {
        write_lerobot(&lr_dir, &ok, opts)?;
    }
    let summary = BuildSummary {
        converted: ok.len(),
        failed: outcomes.iter().filter(|o| o.error.is_some()).count(),
        skipped_by_filter: skipped,
        frames: ok.iter().map(|e| e.2.frames).sum(),
        outcomes,
    };
    std::fs::create_dir_all(&opts.out)?;
    std::fs::write(
        opts.out.join("build_report.json"),
        serde_json::to_vec_pretty(&summary)?,
    )?;
    Ok(summary)
}

/// The label of a file from its summary's metadata (cheap), else a full scan.
fn quick_label(path: &Path) -> Label {
    let Ok(buf) = read::read_bytes(path) else {
        return Label::Unlabelled;
    };
    if let Ok(Some(sum)) = mcap::Summary::read(&buf) {
        for mi in &sum.metadata_indexes {
            if mi.name == schemas::recording::META_EPISODE {
                if let Ok(m) = mcap::read::metadata(&buf, mi) {
                    if let Some(l) = m
                        .metadata
                        .get(schemas::recording::KEY_LABEL)
                        .and_then(|l| Label::parse(l))
                    {
                        return l;
                    }
                }
            }
        }
    }
    let mut st = read::Streams::default();
    let s = read::scan(path, &buf, Some(&mut st));
    read::label_of(&s, Some(&st))
}

/// Decodes one recorded JPEG frame and resizes it exactly as `host build` does.
/// `policy run` calls this on live frames, so the policy sees the pixels the dataset
/// holds.
pub fn decode_frame(
    bytes: &[u8],
    resize: Option<(u32, u32)>,
) -> Result<image::RgbImage, JpegError> {
    crate::jpeg::with_decoder(|d| d.decode(bytes, resize))
}

fn frame_size(path: &Path, what: &str, f: &FrameData) -> Result<(u32, u32)> {
    Ok(match f {
        FrameData::Jpeg(b) => crate::jpeg::with_decoder(|d| d.dimensions(b))
            .with_context(|| format!("{}: {what}", path.display()))?,
        FrameData::Raw { width, height, .. } => (*width, *height),
    })
}

/// A raw frame as packed RGB8.
fn raw_to_rgb(
    path: &Path,
    what: &str,
    (w, h, enc, step, data): (u32, u32, &str, u32, &[u8]),
) -> Result<image::RgbImage> {
    let (w, h, step) = (w as usize, h as usize, step as usize);
    let bpp = match enc {
        "rgb8" | "bgr8" => 3,
        "yuv422_yuy2" | "yuyv" => 2,
        _ => bail!(
            "{}: {what} has encoding {enc:?}; rgb8, bgr8 and yuv422_yuy2 are supported",
            path.display()
        ),
    };
    if step < w * bpp || data.len() < step * h.saturating_sub(1) + w * bpp {
        bail!(
            "{}: {what} is {w}x{h} {enc} with step {step} but holds {} bytes",
            path.display(),
            data.len()
        );
    }
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        let row = &data[y * step..y * step + w * bpp];
        let dst = &mut out[y * w * 3..(y + 1) * w * 3];
        match enc {
            "rgb8" => dst.copy_from_slice(row),
            "bgr8" => {
                for (d, s) in dst.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                    d.copy_from_slice(&[s[2], s[1], s[0]]);
                }
            }
            _ => {
                // YUYV (BT.601, limited range): Y0 U Y1 V per two pixels.
                for (x, d) in dst.chunks_exact_mut(3).enumerate() {
                    let p = &row[(x / 2) * 4..(x / 2) * 4 + 4];
                    let yv = if x % 2 == 0 { p[0] } else { p[2] } as f32 - 16.0;
                    let (u, v) = (p[1] as f32 - 128.0, p[3] as f32 - 128.0);
                    let c = |x: f32| x.round().clamp(0.0, 255.0) as u8;
                    d[0] = c(1.164 * yv + 1.596 * v);
                    d[1] = c(1.164 * yv - 0.392 * u - 0.813 * v);
                    d[2] = c(1.164 * yv + 2.017 * u);
                }
            }
        }
    }
    image::RgbImage::from_raw(w as u32, h as u32, out).context("raw frame buffer")
}

/// Decodes a frame into `out` (RGB8, `size`), resizing if `resize` and the size differs;
/// without `resize` a frame of another size is an error.
fn decode_into(
    path: &Path,
    what: &str,
    frame: &FrameData,
    size: (u32, u32),
    resize: bool,
    out: &mut [u8],
) -> Result<()> {
    match frame {
        FrameData::Jpeg(bytes) => {
            crate::jpeg::with_decoder(|d| d.decode_into(bytes, size, resize, out))
                .with_context(|| format!("{}: {what}", path.display()))
        }
        FrameData::Raw {
            width,
            height,
            encoding,
            step,
            data,
        } => {
            let dims = (*width, *height);
            if dims != size && !resize {
                return Err(JpegError::Size {
                    got: dims,
                    want: size,
                })
                .with_context(|| format!("{}: {what}", path.display()));
            }
            let img = raw_to_rgb(path, what, (*width, *height, encoding, *step, data))?;
            if dims == size {
                out.copy_from_slice(img.as_raw());
                Ok(())
            } else {
                crate::jpeg::with_decoder(|d| d.resize(img.as_raw(), dims, out, size))
                    .with_context(|| format!("{}: {what}", path.display()))
            }
        }
    }
}

/// Frames decoded per block. Memory stays at 2 × BLOCK frames per episode in flight
/// whatever the episode's length (a 10-minute 640×480 episode is 33 GB of pixels), and a
/// block is enough work to spread over the cores.
const BLOCK: usize = 32;

/// An episode read and aligned, its frames still compressed.
struct Prepared {
    aligned: AlignedEpisode<Arc<FrameData>>,
    width: u32,
    height: u32,
}

fn prepare(path: &Path, opts: &BuildOpts) -> Result<Prepared> {
    let (_scan, streams) = read::load(path, false)?;
    for (what, n) in [
        ("F/T (/ati/wrench)", streams.input.wrench.len()),
        ("PSM1 joints", streams.input.psm1.len()),
        ("PSM2 joints", streams.input.psm2.len()),
        ("left camera", streams.input.left.len()),
        ("right camera", streams.input.right.len()),
    ] {
        if n == 0 {
            bail!("{}: no {what} messages", path.display());
        }
    }
    let aligned = align_episode(streams.input, &opts.preprocess);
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
        None => frame_size(
            path,
            &format!("left frame {}", first.left_index),
            &first.left,
        )?,
    };
    Ok(Prepared {
        aligned,
        width,
        height,
    })
}

/// The episode's rows without images.
fn low_dim(p: &Prepared) -> Episode {
    let n = p.aligned.observations.len();
    let mut ep = Episode {
        frames: n,
        width: p.width,
        height: p.height,
        qpos: Vec::with_capacity(n * QPOS_DIM),
        qvel: Vec::with_capacity(n * QPOS_DIM),
        force: Vec::with_capacity(n * WRENCH_DIM),
        action: Vec::with_capacity(n * QPOS_DIM),
        t_ns: Vec::with_capacity(n),
        align: p.aligned.stats,
    };
    for (o, a) in p.aligned.observations.iter().zip(&p.aligned.actions) {
        ep.qpos.extend(o.qpos.iter().map(|v| *v as f32));
        ep.qvel.extend(o.qvel.iter().map(|v| *v as f32));
        ep.force.extend(o.wrench.iter().map(|v| *v as f32));
        ep.action.extend(a.iter().map(|v| *v as f32));
        ep.t_ns.push(o.t_ns);
    }
    ep
}

/// Decodes the episode's frames block by block (in parallel within a block) into reused
/// buffers and hands each block to `sink` in order: (first row, left pixels, right pixels).
fn for_each_block(
    path: &Path,
    p: &Prepared,
    resize: bool,
    mut sink: impl FnMut(usize, &[u8], &[u8]) -> Result<()>,
) -> Result<()> {
    let size = (p.width, p.height);
    let px = p.width as usize * p.height as usize * 3;
    let obs = &p.aligned.observations;
    let mut left = vec![0u8; BLOCK.min(obs.len()) * px];
    let mut right = left.clone();
    for (b, block) in obs.chunks(BLOCK).enumerate() {
        let (l, r) = (
            &mut left[..block.len() * px],
            &mut right[..block.len() * px],
        );
        l.par_chunks_mut(px)
            .zip(r.par_chunks_mut(px))
            .zip(block.par_iter())
            .try_for_each(|((l, r), o)| -> Result<()> {
                let left = format!("left frame {}", o.left_index);
                decode_into(path, &left, &o.left, size, resize, l)?;
                let right = format!("right frame at {} ns", o.t_right_ns);
                decode_into(path, &right, &o.right, size, resize, r)
            })?;
        sink(b * BLOCK, l, r)?;
    }
    Ok(())
}

/// Reads, aligns and decodes one recording, writing its ACT file when `act` is given
/// (otherwise every frame is still decoded, so an episode that converts here converts in
/// the LeRobot pass too). Returns the rows without images.
fn convert(path: &Path, opts: &BuildOpts, act: Option<&Path>) -> Result<Episode> {
    let p = prepare(path, opts)?;
    let ep = low_dim(&p);
    match act {
        Some(out) => write_act(out, &ep, &p, path, opts)?,
        None => for_each_block(path, &p, opts.resize.is_some(), |_, _, _| Ok(()))?,
    }
    Ok(ep)
}

fn str_attr(loc: &hdf5::Location, name: &str, v: &str) -> Result<()> {
    let v: hdf5::types::VarLenUnicode = v.parse().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    loc.new_attr::<hdf5::types::VarLenUnicode>()
        .create(name)?
        .write_scalar(&v)?;
    Ok(())
}

fn write_act(
    path: &Path,
    ep: &Episode,
    p: &Prepared,
    source: &Path,
    opts: &BuildOpts,
) -> Result<()> {
    let tmp = path.with_extension("hdf5.part");
    let r = (|| -> Result<()> {
        let f = hdf5::File::create(&tmp)?;
        f.new_attr::<bool>()
            .create("sim")?
            .write_scalar(&opts.act_sim)?;
        str_attr(&f, "action_convention", ACTION_CONVENTION)?;
        str_attr(&f, "observation_convention", OBSERVATION_CONVENTION)?;
        str_attr(&f, "ft_window", &opts.preprocess.ft_window.describe())?;
        str_attr(
            &f,
            "source",
            &source
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        )?;
        let n = ep.frames;
        let obs = f.create_group("observations")?;
        let a2 =
            |v: &[f32], d: usize| ndarray::ArrayView2::from_shape((n, d), v).map(|a| a.to_owned());
        obs.new_dataset_builder()
            .with_data(&a2(&ep.qpos, QPOS_DIM)?)
            .create("qpos")?;
        obs.new_dataset_builder()
            .with_data(&a2(&ep.qvel, QPOS_DIM)?)
            .create("qvel")?;
        obs.new_dataset_builder()
            .with_data(&a2(&ep.force, WRENCH_DIM)?)
            .create("force")?;
        obs.new_dataset_builder()
            .with_data(&ndarray::ArrayView1::from(&ep.t_ns[..]))
            .create("t_ns")?;
        let imgs = obs.create_group("images")?;
        let (h, w) = (ep.height as usize, ep.width as usize);
        let image_ds = |name: &str| {
            imgs.new_dataset::<u8>()
                .shape((n, h, w, 3))
                .chunk((1, h, w, 3))
                // Whole chunks are written once: straight to the file, not via the cache.
                .chunk_cache(0, 0, 1.0)
                .create(name)
        };
        let (left, right) = (image_ds("left")?, image_ds("right")?);
        f.new_dataset_builder()
            .with_data(&a2(&ep.action, QPOS_DIM)?)
            .create("action")?;
        // The images, a block at a time as they are decoded.
        for_each_block(source, p, opts.resize.is_some(), |row, l, r| {
            let m = l.len() / (h * w * 3);
            for (ds, px) in [(&left, l), (&right, r)] {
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

fn feat_of(v: &[f32], d: usize) -> Feat {
    let mut f = Feat::new(d);
    let mut x = vec![0.0; d];
    for row in v.chunks_exact(d) {
        for (a, b) in x.iter_mut().zip(row) {
            *a = *b as f64;
        }
        f.push(&x);
    }
    f
}

fn write_act_stats(dir: &Path, eps: &[(usize, &Found, &Episode)]) -> Result<()> {
    let mut q = Feat::new(QPOS_DIM);
    let mut a = Feat::new(QPOS_DIM);
    let mut fo = Feat::new(WRENCH_DIM);
    for (_, _, e) in eps {
        q.merge(&feat_of(&e.qpos, QPOS_DIM));
        a.merge(&feat_of(&e.action, QPOS_DIM));
        fo.merge(&feat_of(&e.force, WRENCH_DIM));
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

fn write_lerobot(dir: &Path, eps: &[(usize, &Found, &Episode)], opts: &BuildOpts) -> Result<()> {
    let (w, h) = eps.first().map_or((0, 0), |e| (e.2.width, e.2.height));
    for (_, f, e) in eps {
        if (e.width, e.height) != (w, h) {
            bail!(
                "{}: frames are {}x{}, other episodes {}x{}: LeRobot needs one size (use --resize)",
                f.path.display(),
                e.width,
                e.height,
                w,
                h
            );
        }
    }
    let starts: Vec<usize> = eps
        .iter()
        .scan(0usize, |acc, e| {
            let s = *acc;
            *acc += e.2.frames;
            Some(s)
        })
        .collect();
    // Indices are final (every episode here decoded in the first pass), so the episodes
    // are read and decoded again, in parallel, and streamed into their parquet files.
    let per_ep: Vec<Result<BTreeMap<String, Feat>>> = eps
        .par_iter()
        .enumerate()
        .map(|(i, (_, f, e))| {
            let view = EpisodeView::from(*e);
            let p = prepare(&f.path, opts)?;
            anyhow::ensure!(
                p.aligned.observations.len() == e.frames,
                "{}: changed since the first pass",
                f.path.display()
            );
            let mut out = crate::lerobot::EpisodeWriter::create(dir, i, starts[i], (w, h), opts)?;
            match for_each_block(&f.path, &p, opts.resize.is_some(), |row, l, r| {
                out.push(row, l, r, &view)
            }) {
                Ok(()) => out.finish(&view),
                Err(e) => {
                    crate::lerobot::discard(out);
                    Err(e)
                }
            }
        })
        .collect();
    let mut total = BTreeMap::<String, Feat>::new();
    let mut ep_lines = String::new();
    let mut stat_lines = String::new();
    for (i, r) in per_ep.into_iter().enumerate() {
        let st = r?;
        ep_lines += &serde_json::to_string(&json!({
            "episode_index": i, "tasks": [opts.task], "length": eps[i].2.frames,
        }))?;
        ep_lines.push('\n');
        let mut m = serde_json::Map::new();
        for (name, _, image) in FEATURES {
            m.insert(name.into(), st[name].lerobot_json(image));
        }
        stat_lines += &serde_json::to_string(&json!({"episode_index": i, "stats": m}))?;
        stat_lines.push('\n');
        for (k, v) in st {
            total.entry(k).or_default().merge(&v);
        }
    }
    let n_frames: usize = eps.iter().map(|e| e.2.frames).sum();
    let meta = dir.join("meta");
    std::fs::write(meta.join("episodes.jsonl"), ep_lines)?;
    std::fs::write(meta.join("episodes_stats.jsonl"), stat_lines)?;
    std::fs::write(
        meta.join("tasks.jsonl"),
        serde_json::to_string(&json!({"task_index": 0, "task": opts.task}))? + "\n",
    )?;
    let mut stats = serde_json::Map::new();
    for (name, _, image) in FEATURES {
        if let Some(f) = total.get(name) {
            stats.insert(name.into(), f.lerobot_json(image));
        }
    }
    std::fs::write(meta.join("stats.json"), serde_json::to_vec_pretty(&stats)?)?;
    let info = crate::lerobot::info_json(eps.len(), n_frames, w, h, opts);
    std::fs::write(meta.join("info.json"), serde_json::to_vec_pretty(&info)?)?;
    Ok(())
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

pub(crate) fn new_feat(d: usize) -> Feat {
    Feat::new(d)
}

pub(crate) fn features() -> &'static [(&'static str, usize, bool)] {
    &FEATURES
}

pub(crate) fn feat_from(v: &[f32], d: usize) -> Feat {
    feat_of(v, d)
}
