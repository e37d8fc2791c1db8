//! LeRobot **v2.1** writer: one parquet file per episode
//! (`data/chunk-{c:03}/episode_{i:06}.parquet`), `meta/info.json`, `meta/tasks.jsonl`,
//! `meta/episodes.jsonl`, `meta/episodes_stats.jsonl` (and a convenience `meta/stats.json`).
//!
//! `--format lerobot-v2.1`, for tools pinned to LeRobot <= 0.3 (such as the Open-H dVRK
//! collection); `--format lerobot` writes v3.0 (`lerobot_v3`). v2.1 keeps one
//! self-contained file per episode, written in parallel. Cameras are `image` features
//! (PNG bytes embedded in the parquet as the HF `Image` struct), which v2.1 allows
//! without video.
//!
//! The LeRobot pass of a build (`write`) runs after the conversion pass, once every
//! episode's index is known: it decodes the frames again and streams them into the
//! episodes' files, then writes the metadata.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use rayon::prelude::*;
use schemas::preprocess::Arms;
use schemas::read::Found;
use serde_json::json;

use super::episode::{prepare, Episode, EpisodeView};
use super::lerobot_features::{
    fsl, hf_features, info_features, numeric_fields, one_size, provenance, vector_rows, vectors,
    CAMERAS, INDEX_COLUMNS,
};
use super::opts::BuildOpts;
use super::stats::Feat;

const CHUNKS_SIZE: usize = 1000;

/// Features whose statistics are kept (name, is image), in column order.
fn stat_features() -> impl Iterator<Item = (&'static str, bool)> {
    CAMERAS
        .iter()
        .map(|c| (*c, true))
        // Names only, which do not depend on the arms.
        .chain(vectors(Arms::Both).map(|(n, _)| (n, false)))
        .chain(INDEX_COLUMNS.iter().map(|(n, _)| (*n, false)))
}

/// Writes the LeRobot dataset of the converted episodes `eps` (in episode order) under
/// `dir`: every episode's parquet file, then `meta/`.
pub(super) fn write(dir: &Path, eps: &[(usize, &Found, &Episode)], opts: &BuildOpts) -> Result<()> {
    let (w, h) = one_size(eps)?;
    let per_ep = write_episodes(dir, eps, (w, h), opts);
    write_meta(dir, eps, per_ep, (w, h), opts)
}

/// Writes every episode's parquet file; returns each one's feature statistics.
fn write_episodes(
    dir: &Path,
    eps: &[(usize, &Found, &Episode)],
    (w, h): (u32, u32),
    opts: &BuildOpts,
) -> Vec<Result<BTreeMap<String, Feat>>> {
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
    eps.par_iter()
        .enumerate()
        .map(|(i, (_, f, e))| {
            let view = EpisodeView::from(*e);
            let p = prepare(&f.path, opts)?;
            anyhow::ensure!(
                p.aligned.observations.len() == e.frames,
                "{}: changed since the first pass",
                f.path.display()
            );
            let mut out = EpisodeWriter::create(dir, i, starts[i], (w, h), opts)?;
            match p.for_each_block(&f.path, opts.resize.is_some(), |row, l, r| {
                out.push(row, l, r, &view)
            }) {
                Ok(()) => out.finish(&view),
                Err(e) => {
                    discard(out);
                    Err(e)
                }
            }
        })
        .collect()
}

/// `meta/`: episodes, their statistics and the totals, tasks, `info.json`. The first
/// episode whose file failed fails the build.
fn write_meta(
    dir: &Path,
    eps: &[(usize, &Found, &Episode)],
    per_ep: Vec<Result<BTreeMap<String, Feat>>>,
    (w, h): (u32, u32),
    opts: &BuildOpts,
) -> Result<()> {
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
        for (name, image) in stat_features() {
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
    for (name, image) in stat_features() {
        if let Some(f) = total.get(name) {
            stats.insert(name.into(), f.lerobot_json(image));
        }
    }
    std::fs::write(meta.join("stats.json"), serde_json::to_vec_pretty(&stats)?)?;
    let info = info_json(eps.len(), n_frames, w, h, opts);
    std::fs::write(meta.join("info.json"), serde_json::to_vec_pretty(&info)?)?;
    Ok(())
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn schema(arms: Arms) -> Schema {
    let img = |n: &str| Field::new(n, DataType::Struct(image_fields()), true);
    let mut hf = hf_features(arms);
    for c in CAMERAS {
        hf.insert(c.into(), json!({"_type": "Image"}));
    }
    let hf = json!({"info": {"features": hf}}).to_string();
    let mut fields: Vec<Field> = CAMERAS.iter().map(|c| img(c)).collect();
    fields.extend(numeric_fields(arms));
    Schema::new(fields).with_metadata(std::collections::HashMap::from([(
        "huggingface".to_string(),
        hf,
    )]))
}

/// `meta/info.json`.
pub fn info_json(
    episodes: usize,
    frames: usize,
    w: u32,
    h: u32,
    opts: &BuildOpts,
) -> serde_json::Value {
    let img =
        json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
    let mut features = info_features(opts.preprocess.arms);
    for c in CAMERAS {
        features.insert(c.into(), img.clone());
    }
    json!({
        "codebase_version": "v2.1",
        "robot_type": "dvrk",
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "total_videos": 0,
        "total_chunks": episodes.div_ceil(CHUNKS_SIZE).max(1),
        "chunks_size": CHUNKS_SIZE,
        "fps": opts.fps,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": null,
        "features": features,
        "forceact": provenance(opts),
    })
}

fn png(w: u32, h: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut out),
        rgb,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

/// Parquet buffered before a row group is flushed: bounds memory on long episodes.
const ROW_GROUP_BYTES: usize = 64 << 20;

/// Writes episode `i` (global frames from `start`) as its images arrive, a block of rows
/// at a time; [`EpisodeWriter::finish`] returns its feature statistics.
pub struct EpisodeWriter {
    path: std::path::PathBuf,
    tmp: std::path::PathBuf,
    writer: ArrowWriter<std::fs::File>,
    schema: Arc<Schema>,
    i: usize,
    start: usize,
    width: u32,
    height: u32,
    fps: u32,
    arms: Arms,
    images: [Feat; 2],
    rows: usize,
}

impl EpisodeWriter {
    pub fn create(
        dir: &Path,
        i: usize,
        start: usize,
        (width, height): (u32, u32),
        opts: &BuildOpts,
    ) -> Result<Self> {
        let sub = dir.join(format!("data/chunk-{:03}", i / CHUNKS_SIZE));
        std::fs::create_dir_all(&sub)
            .with_context(|| format!("{}: cannot create", sub.display()))?;
        let path = sub.join(format!("episode_{i:06}.parquet"));
        let tmp = path.with_extension("parquet.part");
        let file = std::fs::File::create(&tmp)
            .with_context(|| format!("{}: cannot create", tmp.display()))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_created_by("forceact host".into())
            .build();
        let schema = Arc::new(schema(opts.preprocess.arms));
        let writer = ArrowWriter::try_new(file, schema.clone(), Some(props))?;
        Ok(Self {
            path,
            tmp,
            writer,
            schema,
            i,
            start,
            width,
            height,
            fps: opts.fps,
            arms: opts.preprocess.arms,
            images: [Feat::new(3), Feat::new(3)],
            rows: 0,
        })
    }

    /// Appends rows `row..row + m` of `e`, with their images (m packed RGB8 frames each).
    pub fn push(&mut self, row: usize, left: &[u8], right: &[u8], e: &EpisodeView) -> Result<()> {
        anyhow::ensure!(row == self.rows, "LeRobot rows out of order");
        let px = self.width as usize * self.height as usize * 3;
        let m = left.len() / px;
        let mut cols: Vec<ArrayRef> = Vec::new();
        for (k, data) in [left, right].into_iter().enumerate() {
            cols.push(self.image_column(k, data)?);
        }
        let rows = row..row + m;
        for (v, (_, d)) in vector_rows(e).into_iter().zip(vectors(self.arms)) {
            cols.push(fsl(&v[rows.start * d..rows.end * d], d)?);
        }
        let fps = self.fps as f32;
        cols.push(Arc::new(Float32Array::from_iter_values(
            rows.clone().map(|k| k as f32 / fps),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            rows.clone().map(|k| k as i64),
        )));
        cols.push(Arc::new(Int64Array::from(vec![self.i as i64; m])));
        cols.push(Arc::new(Int64Array::from_iter_values(
            rows.clone().map(|k| (self.start + k) as i64),
        )));
        cols.push(Arc::new(Int64Array::from(vec![0i64; m])));
        debug_assert_eq!(cols.len(), self.schema.fields().len());
        self.writer
            .write(&RecordBatch::try_new(self.schema.clone(), cols)?)?;
        if self.writer.in_progress_size() > ROW_GROUP_BYTES {
            self.writer.flush()?;
        }
        self.rows += m;
        Ok(())
    }

    /// Camera `k`'s column of a block (`data`: its frames, packed RGB8) as PNG, merging
    /// the frames' pixel statistics into the camera's.
    fn image_column(&mut self, k: usize, data: &[u8]) -> Result<ArrayRef> {
        let px = self.width as usize * self.height as usize * 3;
        let frames: Vec<(Vec<u8>, Feat)> = data
            .par_chunks(px)
            .map(|f| Ok((png(self.width, self.height, f)?, Feat::of_pixels(f))))
            .collect::<Result<_>>()?;
        let mut bytes = BinaryBuilder::new();
        let mut paths = StringBuilder::new();
        for (b, st) in &frames {
            bytes.append_value(b);
            paths.append_null();
            self.images[k].merge(st);
        }
        Ok(Arc::new(StructArray::try_new(
            image_fields(),
            vec![Arc::new(bytes.finish()), Arc::new(paths.finish())],
            None,
        )?))
    }

    /// Closes the file and returns the episode's statistics.
    pub fn finish(self, e: &EpisodeView) -> Result<BTreeMap<String, Feat>> {
        anyhow::ensure!(
            self.rows == e.frames,
            "LeRobot episode {} incomplete",
            self.i
        );
        self.writer.close()?;
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("{}: cannot write", self.path.display()))?;
        let n = e.frames;
        let mut st = BTreeMap::new();
        let [l, r] = self.images;
        st.insert("observation.images.left".to_string(), l);
        st.insert("observation.images.right".to_string(), r);
        for (v, (name, d)) in vector_rows(e).into_iter().zip(vectors(self.arms)) {
            st.insert(name.to_string(), Feat::of_rows(v, d));
        }
        let ts: Vec<f32> = (0..n).map(|k| k as f32 / self.fps as f32).collect();
        st.insert("timestamp".into(), Feat::of_rows(&ts, 1));
        // x = base + step * frame for the index columns.
        for (name, base, step) in [
            ("frame_index", 0, 1),
            ("episode_index", self.i, 0),
            ("index", self.start, 1),
            ("task_index", 0, 0),
        ] {
            let mut f = Feat::new(1);
            for k in 0..n {
                f.push(&[(base + step * k) as f64]);
            }
            st.insert(name.into(), f);
        }
        Ok(st)
    }
}

/// Removes a partly written episode (after an error).
pub fn discard(w: EpisodeWriter) {
    let tmp = w.tmp.clone();
    drop(w);
    let _ = std::fs::remove_file(tmp);
}
