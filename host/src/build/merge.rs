//! `host merge`: the LeRobot v3.0 outputs of `host build --shard i/n` (one per batch job)
//! into one dataset, the same bytes a single build of the whole input writes.
//!
//! Every shard's episode carries its index in the whole filtered input
//! (`forceact/input_index`), its label and its exact statistics (cameras: the sum of
//! squared deviations beside mean, min, max and quantiles). The merge reads the episodes
//! back (rows from the data files, each camera's packets from its MP4: no decoding or
//! encoding), puts them in input order, recomputes the splits over the whole set, and
//! hands them to the same writer a build uses.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int64Type};
use schemas::preprocess::Arms;
use schemas::recording::Label;
use serde::Serialize;

use super::episode::{EpisodeMeta, EpisodeView};
use super::lerobot_features::{vectors, CAMERAS};
use super::lerobot_v3::{splits, Incoming, Settings, Writer};
use super::parquet_read::{col, float, floats, int, read_parquet, text};
use super::stats::{Feat, Quant, QUANTILES};
use super::video::{read_clips, Clip};

/// What a merge did.
#[derive(Clone, Debug, Serialize)]
pub struct MergeSummary {
    pub shards: usize,
    pub episodes: usize,
    pub frames: usize,
}

/// One episode of a shard, as its `meta/episodes` row describes it.
struct ShardEpisode {
    shard: usize,
    length: usize,
    from_index: usize,
    data: (usize, usize),
    videos: [((usize, usize), f64); 2],
    input_index: usize,
    source: String,
    meta: EpisodeMeta,
    cameras: [(Feat, Quant); 2],
}

/// A shard's dataset folder: `DIR/lerobot` (a build's output) or `DIR` itself.
fn dataset_dir(d: &Path) -> PathBuf {
    if d.join("lerobot/meta/info.json").exists() {
        d.join("lerobot")
    } else {
        d.to_path_buf()
    }
}

/// The episodes of one shard (`meta/episodes/*/*.parquet`).
fn shard_episodes(dir: &Path, shard: usize) -> Result<Vec<ShardEpisode>> {
    let mut files: Vec<PathBuf> = Vec::new();
    for c in std::fs::read_dir(dir.join("meta/episodes"))? {
        for f in std::fs::read_dir(c?.path())? {
            let p = f?.path();
            if p.extension().is_some_and(|e| e == "parquet") {
                files.push(p);
            }
        }
    }
    files.sort();
    let mut out = Vec::new();
    for f in files {
        for b in read_parquet(&f)? {
            for r in 0..b.num_rows() {
                let e = (|| -> Result<ShardEpisode> {
                    let cam = |k: usize| -> Result<(Feat, Quant)> {
                        let c = CAMERAS[k];
                        let n = floats(&b, &format!("stats/{c}/count"), r)?;
                        let feat = Feat {
                            n: n.first().copied().unwrap_or(0.0) as u64,
                            mean: floats(&b, &format!("stats/{c}/mean"), r)?,
                            m2: floats(&b, &format!("forceact/pixel_m2/{c}"), r)?,
                            min: floats(&b, &format!("stats/{c}/min"), r)?,
                            max: floats(&b, &format!("stats/{c}/max"), r)?,
                        };
                        let q = QUANTILES
                            .iter()
                            .map(|(_, key)| floats(&b, &format!("stats/{c}/{key}"), r))
                            .collect::<Result<Vec<_>>>()?;
                        Ok((feat, Quant(q)))
                    };
                    let video = |k: usize| -> Result<((usize, usize), f64)> {
                        let c = CAMERAS[k];
                        Ok((
                            (
                                int(&b, &format!("videos/{c}/chunk_index"), r)?,
                                int(&b, &format!("videos/{c}/file_index"), r)?,
                            ),
                            float(&b, &format!("videos/{c}/from_timestamp"), r)?,
                        ))
                    };
                    let label = text(&b, "forceact/label", r)?.unwrap_or_default();
                    let rates: BTreeMap<String, f64> = match text(&b, "forceact/rates", r)? {
                        Some(j) => serde_json::from_str(&j)?,
                        None => BTreeMap::new(),
                    };
                    Ok(ShardEpisode {
                        shard,
                        length: int(&b, "length", r)?,
                        from_index: int(&b, "dataset_from_index", r)?,
                        data: (
                            int(&b, "data/chunk_index", r)?,
                            int(&b, "data/file_index", r)?,
                        ),
                        videos: [video(0)?, video(1)?],
                        input_index: int(&b, "forceact/input_index", r)?,
                        source: text(&b, "forceact/source", r)?.unwrap_or_default(),
                        meta: EpisodeMeta {
                            label: Label::parse(&label)
                                .with_context(|| format!("label {label:?}"))?,
                            outcome: text(&b, "forceact/outcome", r)?,
                            tissue: text(&b, "forceact/tissue", r)?,
                            operator: text(&b, "forceact/operator", r)?,
                            rates: rates.into_iter().collect(),
                            latency: match text(&b, "forceact/latency_ns", r)? {
                                Some(j) => serde_json::from_str(&j)
                                    .with_context(|| format!("forceact/latency_ns {j:?}"))?,
                                None => Default::default(),
                            },
                        },
                        cameras: [cam(0)?, cam(1)?],
                    })
                })()
                .with_context(|| format!("{}: episode row {r}", f.display()))?;
                out.push(e);
            }
        }
    }
    Ok(out)
}

/// (shard, camera, (chunk, file)) of a shard's MP4; its clips not yet written are kept
/// by episode (input index) until their turn.
type VideoKey = (usize, usize, (usize, usize));

/// A data file's numeric rows: each vector feature's values and the `index` column.
struct DataRows {
    vectors: Vec<Vec<f32>>,
    index: Vec<i64>,
}

fn data_rows(path: &Path, arms: Arms) -> Result<DataRows> {
    let vecs = vectors(arms);
    let mut rows = DataRows {
        vectors: vec![Vec::new(); vecs.len()],
        index: Vec::new(),
    };
    for b in read_parquet(path)? {
        for (k, (name, d)) in vecs.iter().enumerate() {
            let l = col(&b, name)?
                .as_fixed_size_list_opt()
                .with_context(|| format!("{}: {name} is not a vector", path.display()))?;
            anyhow::ensure!(
                l.value_length() as usize == *d,
                "{}: {name} has {} values, forceact.arms says {d}",
                path.display(),
                l.value_length()
            );
            let v = l
                .values()
                .as_primitive_opt::<Float32Type>()
                .with_context(|| format!("{}: {name} is not float32", path.display()))?;
            rows.vectors[k].extend(v.values().iter());
        }
        let i = col(&b, "index")?
            .as_primitive_opt::<Int64Type>()
            .context("index is not int64")?;
        rows.index.extend(i.values().iter());
    }
    Ok(rows)
}

/// Merges the v3.0 datasets under `shards` into `out/lerobot`.
pub fn merge(shards: &[PathBuf], out: &Path) -> Result<MergeSummary> {
    if shards.is_empty() {
        bail!("no shards to merge");
    }
    let dirs: Vec<PathBuf> = shards.iter().map(|d| dataset_dir(d)).collect();
    // The settings of the first shard holding episodes, and that shard.
    let mut settings: Option<(Settings, usize)> = None;
    let mut episodes = Vec::new();
    for (k, d) in dirs.iter().enumerate() {
        let info: serde_json::Value = serde_json::from_slice(
            &std::fs::read(d.join("meta/info.json"))
                .with_context(|| format!("{}: no meta/info.json", d.display()))?,
        )?;
        if info["codebase_version"] != "v3.0" {
            bail!(
                "{}: codebase_version {} (host merge takes LeRobot v3.0 shards)",
                d.display(),
                info["codebase_version"]
            );
        }
        // A shard all of whose episodes failed to convert holds none (and no frame size).
        if info["total_episodes"].as_u64() == Some(0) {
            continue;
        }
        let task = read_parquet(&d.join("meta/tasks.parquet"))?
            .first()
            .and_then(|b| text(b, "task", 0).ok().flatten())
            .with_context(|| format!("{}: no task in meta/tasks.parquet", d.display()))?;
        let s = Settings::from_info(&info, task).with_context(|| format!("{}", d.display()))?;
        match &settings {
            None => settings = Some((s, k)),
            // Named apart: the rows would not even have one width.
            Some((first, at)) if first.arms != s.arms => bail!(
                "{}: built with --arms {}, {} with --arms {} (shards of one dataset hold the same arms)",
                d.display(),
                s.arms.as_str(),
                dirs[*at].display(),
                first.arms.as_str()
            ),
            Some((first, at)) if *first != s => bail!(
                "{}: built with other settings than {} (fps, size, task, preprocessing, video, validation share and licence must agree)",
                d.display(),
                dirs[*at].display()
            ),
            Some(_) => {}
        }
        episodes.extend(shard_episodes(d, k).with_context(|| format!("{}", d.display()))?);
    }
    let (settings, _) = settings.context("no shard holds an episode")?;
    episodes.sort_by_key(|e| e.input_index);
    for w in episodes.windows(2) {
        if w[0].input_index == w[1].input_index {
            bail!(
                "episode {} of the input is in {} and {} (the same shard twice?)",
                w[0].input_index,
                dirs[w[0].shard].display(),
                dirs[w[1].shard].display()
            );
        }
    }
    let labels: Vec<Label> = episodes.iter().map(|e| e.meta.label).collect();
    let split = splits(&labels, settings.validation());
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    order.sort_by_key(|k| (split[*k], *k));

    let (fps, arms) = (settings.fps, settings.arms);
    let vecs = vectors(arms);
    let lr = out.join("lerobot");
    if lr.exists() {
        bail!("{}: exists; merge writes a new dataset", lr.display());
    }
    let mut w = Writer::new(&lr, settings);
    // Data files and videos are read once each, when their first episode comes.
    let mut data: BTreeMap<(usize, (usize, usize)), DataRows> = BTreeMap::new();
    let mut videos: BTreeMap<VideoKey, BTreeMap<usize, Clip>> = BTreeMap::new();
    let frames: usize = episodes.iter().map(|e| e.length).sum();
    for k in order {
        let e = &episodes[k];
        let d = &dirs[e.shard];
        let rows = match data.entry((e.shard, e.data)) {
            std::collections::btree_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::btree_map::Entry::Vacant(v) => v.insert(data_rows(
                &d.join(format!(
                    "data/chunk-{:03}/file-{:03}.parquet",
                    e.data.0, e.data.1
                )),
                arms,
            )?),
        };
        let rows = &*rows;
        let first = rows
            .index
            .iter()
            .position(|i| *i as usize == e.from_index)
            .with_context(|| {
                format!("{}: no row {} in its data file", d.display(), e.from_index)
            })?;
        let n = e.length;
        let slice = |j: usize| -> &[f32] {
            let dim = vecs[j].1;
            &rows.vectors[j][first * dim..(first + n) * dim]
        };
        let view = EpisodeView {
            frames: n,
            qpos: slice(0),
            qvel: slice(1),
            force: slice(2),
            action: slice(4),
        };
        let mut clips = Vec::new();
        for (c, cam) in CAMERAS.iter().enumerate() {
            let at = e.videos[c].0;
            let vkey = (e.shard, c, at);
            if let std::collections::btree_map::Entry::Vacant(slot) = videos.entry(vkey) {
                // Every episode of this file, in file order.
                let mut in_file: Vec<&ShardEpisode> = episodes
                    .iter()
                    .filter(|x| x.shard == e.shard && x.videos[c].0 == at)
                    .collect();
                in_file.sort_by(|a, b| a.videos[c].1.total_cmp(&b.videos[c].1));
                let spans: Vec<(usize, usize)> = in_file
                    .iter()
                    .map(|x| ((x.videos[c].1 * fps as f64).round() as usize, x.length))
                    .collect();
                let p = d.join(format!(
                    "videos/{cam}/chunk-{:03}/file-{:03}.mp4",
                    at.0, at.1
                ));
                let read = read_clips(&p, fps, &spans)?;
                slot.insert(in_file.iter().map(|x| x.input_index).zip(read).collect());
            }
            let clip = videos
                .get_mut(&vkey)
                .and_then(|v| v.remove(&e.input_index))
                .context("an episode's clip taken twice")?;
            clips.push(clip);
        }
        let [c0, c1]: [Clip; 2] = clips
            .try_into()
            .map_err(|_| anyhow::anyhow!("two cameras"))?;
        w.append(Incoming {
            input_index: e.input_index,
            source: e.source.clone(),
            rows: view,
            meta: e.meta.clone(),
            clips: [c0, c1],
            cameras: e.cameras.clone(),
            split: split[k],
        })?;
    }
    w.finish()?;
    Ok(MergeSummary {
        shards: dirs.len(),
        episodes: episodes.len(),
        frames,
    })
}
