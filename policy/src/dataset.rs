//! ACT HDF5 datasets (`episode_N.hdf5`, as `host build` writes them and original ACT
//! reads them), sampled as ACT samples them: a random episode, a random start step,
//! the action chunk from there, zero-padded with a mask past the episode's end; and
//! the trivial predictor every loss is judged against (copy the current joints).

use crate::stats::{ActionFrame, MeanStd, NormStats};
use schemas::preprocess::{ActionConvention, Arms};
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("dataset {dir}: no episode_*.hdf5 files; point --data at the folder `host build --format act` wrote")]
    Empty { dir: PathBuf },
    #[error("dataset {dir}: cannot list it: {source}")]
    List {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {what}: {source}; is this an ACT HDF5 episode?")]
    Hdf5 {
        file: PathBuf,
        what: String,
        #[source]
        source: hdf5::Error,
    },
    #[error("{file}: {0}", file = .1.display())]
    Shape(String, PathBuf),
    #[error("{file}: action attribute {found:?} is not a convention this runner knows (next-measured, setpoint)")]
    Convention { file: PathBuf, found: String },
    #[error("{dir}: episodes of two action conventions ({a} and {b}); build the dataset with one --action")]
    MixedConventions {
        dir: PathBuf,
        a: &'static str,
        b: &'static str,
    },
    #[error("{file}: arms attribute {found:?} is not both, psm1 or psm2")]
    Arms { file: PathBuf, found: String },
    #[error(
        "{dir}: episodes of two arm selections ({a} and {b}); build the dataset with one --arms"
    )]
    MixedArms {
        dir: PathBuf,
        a: &'static str,
        b: &'static str,
    },
}

/// One episode: low-dimensional arrays in memory, images read from the file on demand.
pub struct Episode {
    pub path: PathBuf,
    pub len: usize,
    /// (len × S), (len × S), (len × 6), row-major; S = `arms.dim()` (14 or 7).
    pub qpos: Vec<f32>,
    pub action: Vec<f32>,
    pub force: Vec<f32>,
    file: hdf5::File,
    /// (height, width) of the stored images.
    pub image_hw: (usize, usize),
    /// The file's `action` attribute (`host build --action`); files written before it
    /// existed are next-measured, which they were.
    pub convention: ActionConvention,
    /// The file's `arms` attribute (`host build --arms`); files written before it
    /// existed hold both arms, which they did.
    pub arms: Arms,
}

pub struct ActDataset {
    pub dir: PathBuf,
    pub cameras: Vec<String>,
    pub episodes: Vec<Episode>,
    /// What every episode's action is.
    pub convention: ActionConvention,
    /// Which arms every episode's state and action hold.
    pub arms: Arms,
}

const FORCE: usize = 6;

/// A string attribute of the file's root, `None` when absent.
fn str_attr(file: &hdf5::File, path: &Path, name: &str) -> Result<Option<String>, DatasetError> {
    match file.attr(name) {
        Err(_) => Ok(None),
        Ok(a) => {
            let v: hdf5::types::VarLenUnicode =
                h5(path, &format!("attribute {name}"), a.read_scalar())?;
            Ok(Some(v.as_str().to_owned()))
        }
    }
}

fn h5<T>(file: &Path, what: &str, r: hdf5::Result<T>) -> Result<T, DatasetError> {
    r.map_err(|source| DatasetError::Hdf5 {
        file: file.to_owned(),
        what: what.to_owned(),
        source,
    })
}

impl Episode {
    fn open(path: &Path, cameras: &[String]) -> Result<Self, DatasetError> {
        let file = h5(path, "open", hdf5::File::open(path))?;
        let read = |name: &str, dim: usize| -> Result<Vec<f32>, DatasetError> {
            let ds = h5(path, name, file.dataset(name))?;
            let shape = ds.shape();
            if shape.len() != 2 || shape[1] != dim {
                return Err(DatasetError::Shape(
                    format!("{name} has shape {shape:?}, expected (T, {dim})"),
                    path.to_owned(),
                ));
            }
            h5(path, name, ds.read_raw::<f32>())
        };
        let arms = match str_attr(&file, path, "arms")? {
            None => Arms::Both,
            Some(v) => Arms::parse(&v).ok_or_else(|| DatasetError::Arms {
                file: path.to_owned(),
                found: v,
            })?,
        };
        let state = arms.dim();
        let qpos = read("observations/qpos", state)?;
        let action = read("action", state)?;
        let force = read("observations/force", FORCE)?;
        let len = qpos.len() / state;
        if action.len() / state != len || force.len() / FORCE != len {
            return Err(DatasetError::Shape(
                "qpos, action and force differ in length".into(),
                path.to_owned(),
            ));
        }
        let mut image_hw = None;
        for cam in cameras {
            let name = format!("observations/images/{cam}");
            let ds = h5(path, &name, file.dataset(&name))?;
            let s = ds.shape();
            if s.len() != 4 || s[0] != len || s[3] != 3 {
                return Err(DatasetError::Shape(
                    format!("{name} has shape {s:?}, expected ({len}, H, W, 3)"),
                    path.to_owned(),
                ));
            }
            if image_hw.is_some_and(|hw| hw != (s[1], s[2])) {
                return Err(DatasetError::Shape(
                    "cameras differ in size".into(),
                    path.to_owned(),
                ));
            }
            image_hw = Some((s[1], s[2]));
        }
        let convention = match str_attr(&file, path, "action")? {
            None => ActionConvention::NextMeasured,
            Some(v) => ActionConvention::parse(&v).ok_or_else(|| DatasetError::Convention {
                file: path.to_owned(),
                found: v,
            })?,
        };
        Ok(Episode {
            path: path.to_owned(),
            len,
            qpos,
            action,
            force,
            file,
            image_hw: image_hw.unwrap_or((0, 0)),
            convention,
            arms,
        })
    }

    /// Camera `cam`'s frame `t` as (3, H, W) floats in [0, 1].
    pub fn image(&self, cam: &str, t: usize) -> Result<Tensor, DatasetError> {
        let name = format!("observations/images/{cam}");
        let ds = h5(&self.path, &name, self.file.dataset(&name))?;
        let (h, w) = self.image_hw;
        let frame: ndarray::Array3<u8> =
            h5(&self.path, &name, ds.read_slice(ndarray::s![t, .., .., ..]))?;
        let bytes = frame.as_standard_layout();
        let raw = bytes.as_slice().expect("standard layout is contiguous");
        Ok(Tensor::from_slice(raw)
            .view([h as i64, w as i64, 3])
            .permute([2, 0, 1])
            .to_kind(Kind::Float)
            / 255.0)
    }
}

impl ActDataset {
    /// Opens every `episode_<n>.hdf5` in `dir` (sorted by n). `cameras`: the image
    /// keys to read, e.g. `["left", "right"]`.
    pub fn open(dir: &Path, cameras: &[String]) -> Result<Self, DatasetError> {
        let rd = std::fs::read_dir(dir).map_err(|source| DatasetError::List {
            dir: dir.to_owned(),
            source,
        })?;
        let mut files: Vec<(u64, PathBuf)> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let n = name
                    .strip_prefix("episode_")?
                    .strip_suffix(".hdf5")?
                    .parse()
                    .ok()?;
                Some((n, e.path()))
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(DatasetError::Empty {
                dir: dir.to_owned(),
            });
        }
        let episodes = files
            .iter()
            .map(|(_, p)| Episode::open(p, cameras))
            .collect::<Result<Vec<_>, _>>()?;
        let convention = episodes[0].convention;
        if let Some(e) = episodes.iter().find(|e| e.convention != convention) {
            return Err(DatasetError::MixedConventions {
                dir: dir.to_owned(),
                a: convention.as_str(),
                b: e.convention.as_str(),
            });
        }
        let arms = episodes[0].arms;
        if let Some(e) = episodes.iter().find(|e| e.arms != arms) {
            return Err(DatasetError::MixedArms {
                dir: dir.to_owned(),
                a: arms.as_str(),
                b: e.arms.as_str(),
            });
        }
        Ok(ActDataset {
            dir: dir.to_owned(),
            cameras: cameras.to_vec(),
            episodes,
            convention,
            arms,
        })
    }

    /// Statistics over every episode and step (ACT computes them over all episodes);
    /// relative actions over every (step, chunk offset) pair a training chunk holds.
    pub fn stats(&self, frame: ActionFrame, chunk: usize) -> NormStats {
        let state = self.arms.dim();
        let cat = |f: fn(&Episode) -> &Vec<f32>| -> Vec<f32> {
            self.episodes
                .iter()
                .flat_map(|e| f(e).iter().copied())
                .collect()
        };
        let action = match frame {
            ActionFrame::Absolute => MeanStd::of(&cat(|e| &e.action), state),
            ActionFrame::Relative => MeanStd::of_values(state, || {
                self.episodes.iter().flat_map(move |e| {
                    (0..e.len).flat_map(move |t| {
                        let q = &e.qpos[t * state..][..state];
                        (t..e.len.min(t + chunk)).flat_map(move |u| {
                            e.action[u * state..][..state]
                                .iter()
                                .zip(q)
                                .map(|(a, q)| a - q)
                        })
                    })
                })
            }),
        };
        NormStats {
            qpos: MeanStd::of(&cat(|e| &e.qpos), state),
            action,
            force: MeanStd::of(&cat(|e| &e.force), FORCE),
            action_frame: frame,
            convention: self.convention,
            arms: self.arms,
        }
    }
}

/// One training batch on a device.
pub struct Batch {
    pub images: Tensor,
    pub qpos: Tensor,
    pub force: Tensor,
    pub actions: Tensor,
    pub is_pad: Tensor,
}

/// Builds a batch from (episode, start) pairs: images resized to `hw`, everything
/// normalised with `stats`, chunks of `chunk` actions from `start` on.
pub fn make_batch(
    ds: &ActDataset,
    picks: &[(usize, usize)],
    chunk: usize,
    hw: (i64, i64),
    stats: &NormStats,
    device: Device,
) -> Result<Batch, DatasetError> {
    let state = ds.arms.dim();
    let mut images = Vec::new();
    let mut qpos = Vec::with_capacity(picks.len() * state);
    let mut force = Vec::with_capacity(picks.len() * FORCE);
    let mut actions = vec![0f32; picks.len() * chunk * state];
    let mut is_pad = vec![true; picks.len() * chunk];
    for (b, &(e, t)) in picks.iter().enumerate() {
        let ep = &ds.episodes[e];
        let cams = ds
            .cameras
            .iter()
            .map(|c| ep.image(c, t))
            .collect::<Result<Vec<_>, _>>()?;
        let mut cams = Tensor::stack(&cams, 0);
        if (cams.size()[2], cams.size()[3]) != hw {
            cams = cams.upsample_bilinear2d([hw.0, hw.1], false, None, None);
        }
        images.push(cams);
        let q_raw = &ep.qpos[t * state..][..state];
        let mut q = q_raw.to_vec();
        stats.qpos.normalize(&mut q);
        qpos.extend(q);
        let mut f = ep.force[t * FORCE..][..FORCE].to_vec();
        stats.force.normalize(&mut f);
        force.extend(f);
        let n = (ep.len - t).min(chunk);
        for k in 0..chunk {
            let row = &mut actions[(b * chunk + k) * state..][..state];
            if k < n {
                row.copy_from_slice(&ep.action[(t + k) * state..][..state]);
                is_pad[b * chunk + k] = false;
                stats.action_in(row, q_raw);
            } else {
                // Padded rows are normalised zeros, as ACT (masked out of the loss).
                stats.action.normalize(row);
            }
        }
    }
    let b = picks.len() as i64;
    Ok(Batch {
        images: Tensor::stack(&images, 0).to_device(device),
        qpos: Tensor::from_slice(&qpos)
            .view([b, state as i64])
            .to_device(device),
        force: Tensor::from_slice(&force)
            .view([b, FORCE as i64])
            .to_device(device),
        actions: Tensor::from_slice(&actions)
            .view([b, chunk as i64, state as i64])
            .to_device(device),
        is_pad: Tensor::from_slice(&is_pad)
            .view([b, chunk as i64])
            .to_device(device),
    })
}

/// The L1 of the copy-current-joints predictor on the batch `picks` would give: every
/// action of the chunk = the current qpos. Measured as the model's L1 is (`act_loss`):
/// in the actions' normalised space, padded steps counted as zero, mean over batch ×
/// chunk × joints. Needs no images, so no file is read.
pub fn copy_current_l1(
    ds: &ActDataset,
    picks: &[(usize, usize)],
    chunk: usize,
    stats: &NormStats,
) -> f64 {
    let state = ds.arms.dim();
    let mut sum = 0.0f64;
    for &(e, t) in picks {
        let ep = &ds.episodes[e];
        let q = &ep.qpos[t * state..][..state];
        let mut hold = q.to_vec();
        stats.action_in(&mut hold, q);
        for k in 0..(ep.len - t).min(chunk) {
            let mut a = ep.action[(t + k) * state..][..state].to_vec();
            stats.action_in(&mut a, q);
            sum += hold
                .iter()
                .zip(&a)
                .map(|(h, a)| (h - a).abs() as f64)
                .sum::<f64>();
        }
    }
    sum / (picks.len().max(1) * chunk * state) as f64
}
