//! LeRobot **v3.0** writer (what LeRobot >= 0.4 reads): many episodes per file.
//!
//! * `data/chunk-{c:03}/file-{f:03}.parquet`: the numeric columns of consecutive
//!   episodes, a new file when one reaches `data_files_size_in_mb`;
//! * `videos/<camera>/chunk-{c:03}/file-{f:03}.mp4`: each camera's episodes one after
//!   another (AV1 by default, LeRobot's encoder settings), a new file at
//!   `video_files_size_in_mb`; an episode starts at its `from_timestamp` in its file;
//! * `meta/episodes/chunk-000/file-000.parquet`: one row per episode (where its rows
//!   and video are, its length, tasks, statistics, and forceact's label, judge verdict,
//!   split and source file);
//! * `meta/tasks.parquet` (a pandas frame indexed by the task string), `meta/stats.json`
//!   (global statistics with quantiles), `meta/info.json`, and a dataset card
//!   `README.md`.
//!
//! Episodes are ordered train, validation, failure (the `splits` of `info.json` are
//! ranges); within a split they keep the input order. Their frames are decoded and
//! encoded in parallel a window at a time, then appended in order, so memory is bounded
//! by the window, not the dataset.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use rayon::prelude::*;
use schemas::preprocess::Arms;
use schemas::read::Found;
use schemas::recording::Label;
use serde_json::json;

use super::episode::{prepare, Episode, EpisodeView};
use super::lerobot_features::{
    fsl, hf_features, info_features, numeric_fields, one_size, provenance, vector_rows, vectors,
    CAMERAS, INDEX_COLUMNS,
};
use super::opts::BuildOpts;
use super::stats::{Feat, PixelHist, Quant, QUANTILES};
use super::video::{Clip, ClipEncoder, Mp4File, PIX_FMT};

/// LeRobot's defaults (`datasets/utils.py`).
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: usize = 100;
const VIDEO_FILE_MB: usize = 200;

/// Which split an episode is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Split {
    Train,
    Validation,
    /// Not labelled success (kept for failure-aware training and analysis).
    Failure,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
            Split::Failure => "failure",
        }
    }
}

/// How a v3.0 dataset was made: what its writer needs besides the episodes. A build takes
/// it from its options; `host merge` from the shards' `info.json` (equal in all).
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Settings {
    pub(super) fps: u32,
    pub(super) task: String,
    pub(super) size: (u32, u32),
    /// The arms of state, velocity and action (also `forceact.arms`).
    pub(super) arms: Arms,
    /// `info.json`'s `forceact` block: preprocessing, video settings, validation share,
    /// licence.
    pub(super) forceact: serde_json::Value,
}

impl Settings {
    fn from_opts(opts: &BuildOpts, size: (u32, u32)) -> Self {
        let mut prov = provenance(opts);
        prov["video"] = opts.video.metadata();
        prov["validation_share"] = json!(opts.validation);
        prov["license"] = json!(opts.license);
        Settings {
            fps: opts.fps,
            task: opts.task.clone(),
            size,
            arms: opts.preprocess.arms,
            forceact: prov,
        }
    }

    /// The settings a dataset's `info.json` records (`task` from `meta/tasks.parquet`).
    pub(super) fn from_info(info: &serde_json::Value, task: String) -> Result<Self> {
        let shape = &info["features"][CAMERAS[0]]["shape"];
        let (h, w) = (shape[0].as_u64(), shape[1].as_u64());
        let (Some(fps), Some(h), Some(w)) = (info["fps"].as_u64(), h, w) else {
            bail!("info.json has no fps or camera shape");
        };
        anyhow::ensure!(
            info["forceact"].is_object(),
            "info.json has no forceact block (not written by host build)"
        );
        // Written before `--arms` existed: both arms.
        let arms = match &info["forceact"]["arms"] {
            serde_json::Value::Null => Arms::Both,
            v => v
                .as_str()
                .and_then(Arms::parse)
                .with_context(|| format!("forceact.arms {v} is not both, psm1 or psm2"))?,
        };
        Ok(Settings {
            fps: fps as u32,
            task,
            size: (w as u32, h as u32),
            arms,
            forceact: info["forceact"].clone(),
        })
    }

    pub(super) fn validation(&self) -> f64 {
        self.forceact["validation_share"].as_f64().unwrap_or(0.0)
    }

    fn text(&self, key: &str) -> String {
        match &self.forceact[key] {
            serde_json::Value::String(s) => s.clone(),
            v => v.to_string(),
        }
    }
}

/// One episode as the writer takes it, from a build (decoded and encoded here) or from a
/// shard (read back by `host merge`).
pub(super) struct Incoming<'a> {
    pub(super) input_index: usize,
    pub(super) source: String,
    pub(super) rows: EpisodeView<'a>,
    pub(super) meta: super::episode::EpisodeMeta,
    pub(super) clips: [Clip; 2],
    /// Each camera's pixel statistics and quantiles.
    pub(super) cameras: [(Feat, Quant); 2],
    pub(super) split: Split,
}

/// The split of each episode (in input order): failures are the episodes not labelled
/// success; of the successes, the last `validation` share (rounded, at least one when
/// the share is positive and there are two or more) is validation.
pub(super) fn splits(labels: &[Label], validation: f64) -> Vec<Split> {
    let ok: Vec<usize> = (0..labels.len())
        .filter(|i| labels[*i] == Label::Success)
        .collect();
    let n_val = if validation > 0.0 && ok.len() >= 2 {
        ((ok.len() as f64 * validation).round() as usize).clamp(1, ok.len() - 1)
    } else {
        0
    };
    let val: BTreeSet<usize> = ok[ok.len() - n_val..].iter().copied().collect();
    (0..labels.len())
        .map(|i| {
            if labels[i] != Label::Success {
                Split::Failure
            } else if val.contains(&i) {
                Split::Validation
            } else {
                Split::Train
            }
        })
        .collect()
}

/// (chunk, file) after `(c, f)` (LeRobot's `update_chunk_file_indices`).
fn next_file((c, f): (usize, usize)) -> (usize, usize) {
    if f + 1 == CHUNKS_SIZE {
        (c + 1, 0)
    } else {
        (c, f + 1)
    }
}

fn chunk_file(dir: &Path, prefix: &str, (c, f): (usize, usize), ext: &str) -> PathBuf {
    dir.join(format!("{prefix}/chunk-{c:03}/file-{f:03}.{ext}"))
}

/// One episode's cameras encoded, with their pixel statistics.
struct Encoded {
    clips: [Clip; 2],
    pixels: [Feat; 2],
    hist: [PixelHist; 2],
}

/// Decodes an episode's frames again and encodes each camera.
fn encode(f: &Found, e: &Episode, (w, h): (u32, u32), opts: &BuildOpts) -> Result<Encoded> {
    let p = prepare(&f.path, opts)?;
    anyhow::ensure!(
        p.aligned.observations.len() == e.frames,
        "{}: changed since the first pass",
        f.path.display()
    );
    let mut enc = [
        ClipEncoder::new(w, h, opts.fps, &opts.video)?,
        ClipEncoder::new(w, h, opts.fps, &opts.video)?,
    ];
    let mut pixels = [Feat::new(3), Feat::new(3)];
    let mut hist = [PixelHist::default(), PixelHist::default()];
    let px = w as usize * h as usize * 3;
    p.for_each_block(&f.path, opts.resize.is_some(), |_, l, r| {
        for (k, data) in [l, r].into_iter().enumerate() {
            for frame in data.chunks_exact(px) {
                enc[k].push(frame)?;
                pixels[k].merge(&Feat::of_pixels(frame));
                hist[k].add(frame);
            }
        }
        Ok(())
    })
    .with_context(|| format!("{}", f.path.display()))?;
    let [l, r] = enc;
    Ok(Encoded {
        clips: [l.finish()?, r.finish()?],
        pixels,
        hist,
    })
}

/// Where one episode went, and its statistics.
struct EpisodeRow {
    index: usize,
    /// The index in the filtered input list (the ACT file `act/episode_<n>.hdf5`).
    input_index: usize,
    length: usize,
    data: (usize, usize),
    from_index: usize,
    videos: [((usize, usize), f64, f64); 2],
    split: Split,
    source: String,
    meta: super::episode::EpisodeMeta,
    stats: BTreeMap<String, (Feat, Quant, bool)>,
}

/// The data file being written.
struct DataFile {
    writer: ArrowWriter<std::fs::File>,
    at: (usize, usize),
    path: PathBuf,
    tmp: PathBuf,
}

pub(super) struct Writer<'a> {
    dir: &'a Path,
    settings: Settings,
    schema: Arc<Schema>,
    data: Option<DataFile>,
    data_at: (usize, usize),
    videos: [Option<(Mp4File, (usize, usize))>; 2],
    video_at: [(usize, usize); 2],
    frames: usize,
    rows: Vec<EpisodeRow>,
}

fn data_schema(arms: Arms) -> Schema {
    let hf = json!({"info": {"features": hf_features(arms)}}).to_string();
    Schema::new(numeric_fields(arms)).with_metadata(std::collections::HashMap::from([(
        "huggingface".to_string(),
        hf,
    )]))
}

fn props() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by("forceact host".into())
        .build()
}

impl<'a> Writer<'a> {
    pub(super) fn new(dir: &'a Path, settings: Settings) -> Self {
        Writer {
            dir,
            schema: Arc::new(data_schema(settings.arms)),
            settings,
            data: None,
            data_at: (0, 0),
            videos: [None, None],
            video_at: [(0, 0); 2],
            frames: 0,
            rows: Vec::new(),
        }
    }

    /// The data file for an episode of `rows` rows: the current one, or a new one when
    /// the current would pass the size limit (LeRobot's rule, from the bytes so far).
    fn data_file(&mut self, rows: usize) -> Result<&mut DataFile> {
        if let Some(d) = &self.data {
            let bytes = d.writer.bytes_written() + d.writer.in_progress_size();
            // ~4 bytes per value of the row, before compression.
            let row_bytes: usize = vectors(self.settings.arms)
                .iter()
                .map(|v| v.1 * 4)
                .sum::<usize>()
                + 36;
            if bytes + rows * row_bytes >= DATA_FILE_MB << 20 {
                self.close_data()?;
                self.data_at = next_file(self.data_at);
            }
        }
        if self.data.is_none() {
            let path = chunk_file(self.dir, "data", self.data_at, "parquet");
            std::fs::create_dir_all(path.parent().expect("in a chunk folder"))?;
            let tmp = path.with_extension("parquet.part");
            let file = std::fs::File::create(&tmp)
                .with_context(|| format!("{}: cannot create", tmp.display()))?;
            let writer = ArrowWriter::try_new(file, self.schema.clone(), Some(props()))?;
            self.data = Some(DataFile {
                writer,
                at: self.data_at,
                path,
                tmp,
            });
        }
        Ok(self.data.as_mut().expect("opened above"))
    }

    fn close_data(&mut self) -> Result<()> {
        if let Some(d) = self.data.take() {
            d.writer.close()?;
            std::fs::rename(&d.tmp, &d.path)
                .with_context(|| format!("{}: cannot write", d.path.display()))?;
        }
        Ok(())
    }

    /// Appends camera `k`'s clip; returns its file and its span in it, seconds.
    fn append_clip(&mut self, k: usize, clip: Clip) -> Result<((usize, usize), f64, f64)> {
        if let Some((f, _)) = &self.videos[k] {
            if f.bytes + clip.bytes >= VIDEO_FILE_MB << 20 {
                let (f, _) = self.videos[k].take().expect("checked");
                f.finish()?;
                self.video_at[k] = next_file(self.video_at[k]);
            }
        }
        if self.videos[k].is_none() {
            let path = chunk_file(
                self.dir,
                &format!("videos/{}", CAMERAS[k]),
                self.video_at[k],
                "mp4",
            );
            self.videos[k] = Some((
                Mp4File::create(&path, &clip, self.settings.fps)?,
                self.video_at[k],
            ));
        }
        let (f, at) = self.videos[k].as_mut().expect("opened above");
        let frames = clip.frames;
        let from = f.append(clip)?;
        Ok((*at, from, from + frames as f64 / self.settings.fps as f64))
    }

    /// Appends one episode (the next index).
    pub(super) fn append(&mut self, ep: Incoming) -> Result<()> {
        let i = self.rows.len();
        let view = &ep.rows;
        let n = view.frames;
        let start = self.frames;
        let fps = self.settings.fps as f32;
        let mut cols: Vec<ArrayRef> = Vec::new();
        let vecs = vectors(self.settings.arms);
        for (v, (_, d)) in vector_rows(view).into_iter().zip(vecs) {
            cols.push(fsl(v, d)?);
        }
        cols.push(Arc::new(Float32Array::from_iter_values(
            (0..n).map(|k| k as f32 / fps),
        )));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (0..n).map(|k| k as i64),
        )));
        cols.push(Arc::new(Int64Array::from(vec![i as i64; n])));
        cols.push(Arc::new(Int64Array::from_iter_values(
            (start..start + n).map(|k| k as i64),
        )));
        cols.push(Arc::new(Int64Array::from(vec![0i64; n])));
        let batch = RecordBatch::try_new(self.schema.clone(), cols)?;
        let d = self.data_file(n)?;
        d.writer.write(&batch)?;
        let data_at = d.at;
        let [c0, c1] = ep.clips;
        let videos = [self.append_clip(0, c0)?, self.append_clip(1, c1)?];
        self.frames += n;

        let mut stats = BTreeMap::new();
        for (cam, (px, q)) in CAMERAS.iter().zip(ep.cameras) {
            stats.insert(cam.to_string(), (px, q, true));
        }
        for (v, (name, d)) in vector_rows(view).into_iter().zip(vecs) {
            stats.insert(
                name.to_string(),
                (Feat::of_rows(v, d), Quant::of_rows(v, d), false),
            );
        }
        // x = base + step * frame for the index columns (timestamp = frame / fps).
        for ((name, _), (base, step)) in INDEX_COLUMNS.iter().zip([
            (0.0, 1.0 / fps as f64),
            (0.0, 1.0),
            (i as f64, 0.0),
            (start as f64, 1.0),
            (0.0, 0.0),
        ]) {
            let x: Vec<f32> = (0..n).map(|k| (base + step * k as f64) as f32).collect();
            let mut feat = Feat::new(1);
            for k in 0..n {
                feat.push(&[base + step * k as f64]);
            }
            stats.insert(name.to_string(), (feat, Quant::of_rows(&x, 1), false));
        }
        self.rows.push(EpisodeRow {
            index: i,
            input_index: ep.input_index,
            length: n,
            data: data_at,
            from_index: start,
            videos,
            split: ep.split,
            source: ep.source,
            meta: ep.meta,
            stats,
        });
        Ok(())
    }

    pub(super) fn finish(mut self) -> Result<()> {
        let (w, h) = self.settings.size;
        self.close_data()?;
        for v in self.videos.iter_mut() {
            if let Some((f, _)) = v.take() {
                f.finish()?;
            }
        }
        let meta = self.dir.join("meta");
        std::fs::create_dir_all(&meta)?;
        write_episodes(
            &chunk_file(self.dir, "meta/episodes", (0, 0), "parquet"),
            &self.rows,
            &self.settings.task,
        )?;
        write_tasks(&meta.join("tasks.parquet"), &self.settings.task)?;
        let stats = global_stats(&self.rows);
        std::fs::write(meta.join("stats.json"), serde_json::to_vec_pretty(&stats)?)?;
        let info = info_json(&self.rows, self.frames, w, h, &self.settings);
        std::fs::write(meta.join("info.json"), serde_json::to_vec_pretty(&info)?)?;
        std::fs::write(
            self.dir.join("README.md"),
            card(&self.rows, &info, &self.settings),
        )?;
        Ok(())
    }
}

/// Writes the LeRobot v3.0 dataset of the converted episodes `eps` (in input order)
/// under `dir`.
pub(super) fn write(dir: &Path, eps: &[(usize, &Found, &Episode)], opts: &BuildOpts) -> Result<()> {
    let (w, h) = one_size(eps)?;
    let labels: Vec<Label> = eps.iter().map(|e| e.2.meta.label).collect();
    let split = splits(&labels, opts.validation);
    let mut order: Vec<usize> = (0..eps.len()).collect();
    order.sort_by_key(|k| (split[*k], *k));
    let mut out = Writer::new(dir, Settings::from_opts(opts, (w, h)));
    // Each worker holds one episode's clips (a few MB a minute at crf 30).
    let window = rayon::current_num_threads().max(1) * 2;
    for win in order.chunks(window) {
        let enc: Vec<Result<Encoded>> = win
            .par_iter()
            .map(|k| encode(eps[*k].1, eps[*k].2, (w, h), opts))
            .collect();
        for (k, r) in win.iter().zip(enc) {
            let (idx, f, e) = eps[*k];
            let enc = r?;
            let [h0, h1] = &enc.hist;
            let [p0, p1] = enc.pixels;
            out.append(Incoming {
                input_index: idx,
                source: f.path.display().to_string(),
                rows: EpisodeView::from(e),
                meta: e.meta.clone(),
                clips: enc.clips,
                cameras: [(p0, Quant::of_hist(h0)), (p1, Quant::of_hist(h1))],
                split: split[*k],
            })?;
        }
    }
    out.finish()
}

/// Per-feature statistics in LeRobot's JSON form (population std; cameras as (3, 1, 1)).
fn stats_json(f: &Feat, q: &Quant, image: bool) -> serde_json::Value {
    let wrap = |v: &[f64]| -> serde_json::Value {
        if image {
            json!(v.iter().map(|x| vec![vec![*x]]).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    };
    let mut m = serde_json::Map::new();
    m.insert("min".into(), wrap(&f.min));
    m.insert("max".into(), wrap(&f.max));
    m.insert("mean".into(), wrap(&f.mean));
    m.insert("std".into(), wrap(&f.std_pop()));
    m.insert("count".into(), json!([f.n]));
    for ((_, key), v) in QUANTILES.iter().zip(&q.0) {
        m.insert((*key).into(), wrap(v));
    }
    serde_json::Value::Object(m)
}

/// `meta/stats.json`: the episodes' statistics combined in episode order.
fn global_stats(rows: &[EpisodeRow]) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    let Some(first) = rows.first() else {
        return serde_json::Value::Object(out);
    };
    for (name, (_, _, image)) in &first.stats {
        let mut total = Feat::default();
        let mut parts = Vec::new();
        for r in rows {
            let (f, q, _) = &r.stats[name];
            total.merge(f);
            parts.push((q, f.n));
        }
        let q = Quant::aggregate(&parts).expect("one episode or more");
        out.insert(name.clone(), stats_json(&total, &q, *image));
    }
    serde_json::Value::Object(out)
}

/// `meta/episodes/chunk-000/file-000.parquet`.
fn write_episodes(path: &Path, rows: &[EpisodeRow], task: &str) -> Result<()> {
    let mut cols: Vec<(String, ArrayRef)> = Vec::new();
    let int = |name: &str, f: &dyn Fn(&EpisodeRow) -> usize| -> (String, ArrayRef) {
        let mut b = Int64Builder::new();
        for r in rows {
            b.append_value(f(r) as i64);
        }
        (name.to_string(), Arc::new(b.finish()) as ArrayRef)
    };
    let float = |name: String, f: &dyn Fn(&EpisodeRow) -> f64| -> (String, ArrayRef) {
        let mut b = Float64Builder::new();
        for r in rows {
            b.append_value(f(r));
        }
        (name, Arc::new(b.finish()) as ArrayRef)
    };
    let text = |name: &str, f: &dyn Fn(&EpisodeRow) -> Option<String>| -> (String, ArrayRef) {
        let mut b = StringBuilder::new();
        for r in rows {
            b.append_option(f(r));
        }
        (name.to_string(), Arc::new(b.finish()) as ArrayRef)
    };
    cols.push(int("episode_index", &|r| r.index));
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for _ in rows {
        tasks.values().append_value(task);
        tasks.append(true);
    }
    cols.push(("tasks".into(), Arc::new(tasks.finish())));
    cols.push(int("length", &|r| r.length));
    cols.push(int("data/chunk_index", &|r| r.data.0));
    cols.push(int("data/file_index", &|r| r.data.1));
    cols.push(int("dataset_from_index", &|r| r.from_index));
    cols.push(int("dataset_to_index", &|r| r.from_index + r.length));
    for (k, cam) in CAMERAS.iter().enumerate() {
        cols.push(int(&format!("videos/{cam}/chunk_index"), &|r| {
            r.videos[k].0 .0
        }));
        cols.push(int(&format!("videos/{cam}/file_index"), &|r| {
            r.videos[k].0 .1
        }));
        cols.push(float(format!("videos/{cam}/from_timestamp"), &|r| {
            r.videos[k].1
        }));
        cols.push(float(format!("videos/{cam}/to_timestamp"), &|r| {
            r.videos[k].2
        }));
    }
    cols.push(int("meta/episodes/chunk_index", &|_| 0));
    cols.push(int("meta/episodes/file_index", &|_| 0));
    // forceact's own columns: what each episode is, so failures are kept, not lost.
    cols.push(text("forceact/split", &|r| Some(r.split.as_str().into())));
    cols.push(text("forceact/label", &|r| {
        Some(r.meta.label.as_str().into())
    }));
    cols.push(text("forceact/outcome", &|r| r.meta.outcome.clone()));
    cols.push(text("forceact/tissue", &|r| r.meta.tissue.clone()));
    cols.push(text("forceact/operator", &|r| r.meta.operator.clone()));
    cols.push(text("forceact/latency_ns", &|r| {
        serde_json::to_string(&r.meta.latency).ok()
    }));
    cols.push(text("forceact/source", &|r| Some(r.source.clone())));
    cols.push(int("forceact/input_index", &|r| r.input_index));
    // What `host merge` needs to recombine the statistics exactly: each camera's sum
    // of squared deviations (std alone loses bits), and the recorded rates (the card).
    for cam in CAMERAS {
        let mut b = ListBuilder::new(Float64Builder::new());
        for r in rows {
            for v in &r.stats[cam].0.m2 {
                b.values().append_value(*v);
            }
            b.append(true);
        }
        cols.push((format!("forceact/pixel_m2/{cam}"), Arc::new(b.finish())));
    }
    cols.push(text("forceact/rates", &|r| {
        let m: serde_json::Map<String, serde_json::Value> = r
            .meta
            .rates
            .iter()
            .map(|(t, hz)| (t.clone(), json!(hz)))
            .collect();
        Some(serde_json::Value::Object(m).to_string())
    }));
    if let Some(first) = rows.first() {
        for (name, (_, _, image)) in &first.stats {
            for stat in ["min", "max", "mean", "std", "count"]
                .into_iter()
                .chain(QUANTILES.iter().map(|q| q.1))
            {
                let col = stat_column(rows, name, stat, *image)?;
                cols.push((format!("stats/{name}/{stat}"), col));
            }
        }
    }
    let fields: Vec<Field> = cols
        .iter()
        .map(|(n, a)| Field::new(n, a.data_type().clone(), true))
        .collect();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), cols.into_iter().map(|c| c.1).collect())?;
    write_parquet(path, schema, &batch)
}

/// One statistic of one feature for every episode: `count` as a 1-list of int64, the
/// others as lists of float64 (cameras nested (3, 1, 1), as LeRobot's `tolist()`).
fn stat_column(rows: &[EpisodeRow], name: &str, stat: &str, image: bool) -> Result<ArrayRef> {
    if stat == "count" {
        let mut b = ListBuilder::new(Int64Builder::new());
        for r in rows {
            b.values().append_value(r.stats[name].0.n as i64);
            b.append(true);
        }
        return Ok(Arc::new(b.finish()));
    }
    let values = |r: &EpisodeRow| -> Vec<f64> {
        let (f, q, _) = &r.stats[name];
        match stat {
            "min" => f.min.clone(),
            "max" => f.max.clone(),
            "mean" => f.mean.clone(),
            "std" => f.std_pop(),
            q_key => {
                let qi = QUANTILES
                    .iter()
                    .position(|x| x.1 == q_key)
                    .expect("a quantile");
                q.0[qi].clone()
            }
        }
    };
    if image {
        let mut b = ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
        for r in rows {
            for v in values(r) {
                let inner = b.values();
                inner.values().values().append_value(v);
                inner.values().append(true);
                inner.append(true);
            }
            b.append(true);
        }
        Ok(Arc::new(b.finish()))
    } else {
        let mut b = ListBuilder::new(Float64Builder::new());
        for r in rows {
            for v in values(r) {
                b.values().append_value(v);
            }
            b.append(true);
        }
        Ok(Arc::new(b.finish()))
    }
}

fn write_parquet(path: &Path, schema: Arc<Schema>, batch: &RecordBatch) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("in a folder"))?;
    let tmp = path.with_extension("parquet.part");
    let file =
        std::fs::File::create(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    let mut w = ArrowWriter::try_new(file, schema, Some(props()))?;
    w.write(batch)?;
    w.close()?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot write", path.display()))
}

/// `meta/tasks.parquet`: what pandas writes for LeRobot's tasks frame (index = the task
/// string, column `task_index`), with the `pandas` metadata that restores the index.
fn write_tasks(path: &Path, task: &str) -> Result<()> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "forceact host", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    let schema = Arc::new(
        Schema::new(vec![
            Field::new("task_index", arrow_schema::DataType::Int64, true),
            Field::new("task", arrow_schema::DataType::Utf8, true),
        ])
        .with_metadata(std::collections::HashMap::from([(
            "pandas".to_string(),
            pandas.to_string(),
        )])),
    );
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from(vec![0i64])),
            Arc::new(arrow_array::StringArray::from(vec![task])),
        ],
    )?;
    write_parquet(path, schema, &batch)
}

/// `meta/info.json`.
fn info_json(
    rows: &[EpisodeRow],
    frames: usize,
    w: u32,
    h: u32,
    st: &Settings,
) -> serde_json::Value {
    let video = json!({
        "dtype": "video",
        "shape": [h, w, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": h,
            "video.width": w,
            "video.codec": st.forceact["video"]["codec"],
            "video.pix_fmt": PIX_FMT,
            "video.is_depth_map": false,
            "video.fps": st.fps,
            "video.channels": 3,
            "has_audio": false,
        },
    });
    let mut features = serde_json::Map::new();
    for c in CAMERAS {
        features.insert(c.into(), video.clone());
    }
    features.extend(info_features(st.arms));
    let mut splits = serde_json::Map::new();
    for s in [Split::Train, Split::Validation, Split::Failure] {
        let at: Vec<usize> = rows
            .iter()
            .filter(|r| r.split == s)
            .map(|r| r.index)
            .collect();
        if let (Some(a), Some(b)) = (at.first(), at.last()) {
            splits.insert(s.as_str().into(), json!(format!("{a}:{}", b + 1)));
        }
    }
    json!({
        "codebase_version": "v3.0",
        "robot_type": "dvrk",
        "total_episodes": rows.len(),
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": st.fps,
        "splits": splits,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
        "forceact": st.forceact,
    })
}

/// The card's line on which arms the state and action hold.
fn arms_text(arms: Arms) -> String {
    let which = match arms {
        Arms::Both => "both arms, PSM1 then PSM2",
        Arms::Psm1 => "PSM1 only",
        Arms::Psm2 => "PSM2 only",
    };
    format!(
        "{which} (`forceact.arms`: `{}`), {} values: each arm's joints 1-6 and jaw",
        arms.as_str(),
        arms.dim()
    )
}

/// The dataset card (`README.md`, Hugging Face's YAML header and LeRobot's sections).
fn card(rows: &[EpisodeRow], info: &serde_json::Value, st: &Settings) -> String {
    let set = |f: &dyn Fn(&EpisodeRow) -> Option<String>| -> String {
        let s: BTreeSet<String> = rows.iter().filter_map(f).collect();
        if s.is_empty() {
            "(not recorded)".into()
        } else {
            s.into_iter().collect::<Vec<_>>().join(", ")
        }
    };
    let count = |s: Split| rows.iter().filter(|r| r.split == s).count();
    // Mean recorded rate of each topic over the episodes.
    let mut rates: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for r in rows {
        for (t, hz) in &r.meta.rates {
            let e = rates.entry(t.clone()).or_default();
            e.0 += hz;
            e.1 += 1;
        }
    }
    let rate_lines: String = rates
        .iter()
        .map(|(t, (s, n))| format!("| `{t}` | {:.1} |\n", s / *n as f64))
        .collect();
    format!(
        "---\nlicense: {licence}\ntask_categories:\n- robotics\ntags:\n- LeRobot\n- dvrk\n- force-torque\n- surgical-robotics\nconfigs:\n- config_name: default\n  data_files: data/*/*.parquet\n---\n\n\
# forceact dVRK tissue retraction\n\n\
This dataset was made with [LeRobot](https://github.com/huggingface/lerobot)'s v3.0 format by forceact's `host build`.\n\n\
## Dataset description\n\n\
- **Task:** {task}\n- **Robot:** da Vinci Research Kit, PSM1 and PSM2 (`robot_type: dvrk`)\n\
- **Sensor:** ATI 6-axis F/T under the tissue, as `observation.force` and `observation.environment_state` (the key LeRobot's ACT tokenises)\n\
- **Tissue:** {tissue}\n- **Operators:** {operators}\n- **License:** {licence}\n\
- **Episodes:** {n} ({train} train, {val} validation, {fail} failure; `splits` in `meta/info.json`, per episode `forceact/split`, `forceact/label` and `forceact/outcome` in `meta/episodes/`)\n\n\
## Recorded rates (mean over episodes)\n\n| topic | Hz |\n|---|---|\n{rate_lines}\n\
## Preprocessing\n\n\
- Every stream resampled to {fps} Hz at the left camera's frames (`timestamp = frame_index / fps`).\n\
- F/T: {ft} moving average ending at the frame; stereo pairs within {stereo} ms.\n\
- Action: {action}.\n\
- State, velocity and action: {arms}.\n\
- Cameras: {codec} video, crf {crf}, GOP {gop}, {pix}.\n\n\
## Dataset structure\n\n[meta/info.json](meta/info.json):\n```json\n{info}\n```\n",
        licence = st.text("license"),
        task = st.task,
        tissue = set(&|r| r.meta.tissue.clone()),
        operators = set(&|r| r.meta.operator.clone()),
        n = rows.len(),
        train = count(Split::Train),
        val = count(Split::Validation),
        fail = count(Split::Failure),
        fps = st.fps,
        ft = st.text("ft_window"),
        stereo = st.forceact["stereo_tolerance_ns"].as_f64().unwrap_or(0.0) / 1e6,
        action = st.text("action_convention"),
        arms = arms_text(st.arms),
        codec = encoder_text(&st.forceact["video"]),
        crf = st.forceact["video"]["crf"],
        gop = st.forceact["video"]["g"],
        pix = PIX_FMT,
        info = serde_json::to_string_pretty(info).unwrap_or_default(),
    )
}

/// The card's name of the encoder: the codec and its speed preset (SVT-AV1's or x264's,
/// from `forceact.video`).
fn encoder_text(video: &serde_json::Value) -> String {
    let codec = video["codec"].as_str().unwrap_or("");
    match (codec, &video["x264_preset"], &video["preset"]) {
        ("h264", serde_json::Value::String(p), _) => format!("{codec} (x264 preset {p})"),
        ("av1", _, p) if !p.is_null() => format!("{codec} (SVT-AV1 preset {p})"),
        _ => codec.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_card_names_the_encoder_and_its_preset() {
        use serde_json::json;
        let av1 = json!({"codec": "av1", "crf": 30, "g": 2, "preset": 12});
        assert_eq!(encoder_text(&av1), "av1 (SVT-AV1 preset 12)");
        let h264 = json!({"codec": "h264", "preset": 12, "x264_preset": "ultrafast"});
        assert_eq!(encoder_text(&h264), "h264 (x264 preset ultrafast)");
        assert_eq!(encoder_text(&json!({"codec": "h264"})), "h264");
    }

    #[test]
    fn splits_keep_failures_and_take_validation_from_the_last_successes() {
        use Label::{Failure as F, Success as S, Unlabelled as U};
        use Split::{Failure, Train, Validation};
        let l = [S, F, S, S, U, S, S];
        assert_eq!(
            splits(&l, 0.4),
            vec![Train, Failure, Train, Train, Failure, Validation, Validation]
        );
        assert!(!splits(&l, 0.0).contains(&Validation));
        assert_eq!(splits(&[S], 0.5), vec![Train]);
    }

    #[test]
    fn files_roll_over_chunks_at_the_chunk_size() {
        assert_eq!(next_file((0, 0)), (0, 1));
        assert_eq!(next_file((0, CHUNKS_SIZE - 1)), (1, 0));
    }
}
