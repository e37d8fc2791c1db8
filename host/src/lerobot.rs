//! LeRobot **v2.1** writer: one parquet file per episode
//! (`data/chunk-{c:03}/episode_{i:06}.parquet`), `meta/info.json`, `meta/tasks.jsonl`,
//! `meta/episodes.jsonl`, `meta/episodes_stats.jsonl` (and a convenience `meta/stats.json`).
//!
//! Why v2.1 and not v3.0: v2.1 keeps one self-contained file per episode, so episodes are
//! written in parallel and a `--shard` of a batch job is a complete dataset by itself;
//! v3.0 packs many episodes into shared data files and videos (AV1 via ffmpeg, which this
//! tool does not link) and needs per-episode offsets known in order. LeRobot >= 0.4 reads
//! v2.1 through its official converter (`convert_dataset_v21_to_v30`). Cameras are
//! `image` features (PNG bytes embedded in the parquet as the HF `Image` struct), which
//! v2.1 allows without video.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;

use crate::build::{feat_from, features, new_feat, BuildOpts, EpisodeView, Feat};
use schemas::preprocess::{ACTION_CONVENTION, OBSERVATION_CONVENTION, QPOS_DIM, WRENCH_DIM};

const CHUNKS_SIZE: usize = 1000;

fn list_field(name: &str, d: usize) -> Field {
    Field::new(
        name,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            d as i32,
        ),
        true,
    )
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn schema() -> Schema {
    let img = |n: &str| Field::new(n, DataType::Struct(image_fields()), true);
    let hf = json!({"info": {"features": hf_features()}}).to_string();
    Schema::new(vec![
        img("observation.images.left"),
        img("observation.images.right"),
        list_field("observation.state", QPOS_DIM),
        list_field("observation.velocity", QPOS_DIM),
        list_field("observation.force", WRENCH_DIM),
        list_field("action", QPOS_DIM),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ])
    .with_metadata(std::collections::HashMap::from([(
        "huggingface".to_string(),
        hf,
    )]))
}

/// The HF `datasets` features (what LeRobot's own files carry in the parquet metadata).
fn hf_features() -> serde_json::Value {
    let seq = |d: usize| json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": d, "_type": "Sequence"});
    json!({
        "observation.images.left": {"_type": "Image"},
        "observation.images.right": {"_type": "Image"},
        "observation.state": seq(QPOS_DIM),
        "observation.velocity": seq(QPOS_DIM),
        "observation.force": seq(WRENCH_DIM),
        "action": seq(QPOS_DIM),
        "timestamp": {"dtype": "float32", "_type": "Value"},
        "frame_index": {"dtype": "int64", "_type": "Value"},
        "episode_index": {"dtype": "int64", "_type": "Value"},
        "index": {"dtype": "int64", "_type": "Value"},
        "task_index": {"dtype": "int64", "_type": "Value"},
    })
}

fn joint_names() -> Vec<String> {
    ["psm1", "psm2"]
        .iter()
        .flat_map(|a| {
            schemas::PSM_JOINT_NAMES
                .iter()
                .map(move |j| format!("{a}_{j}"))
        })
        .collect()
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
    let scalar = |t: &str| json!({"dtype": t, "shape": [1], "names": null});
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
        "features": {
            "observation.images.left": img,
            "observation.images.right": img,
            "observation.state": {"dtype": "float32", "shape": [QPOS_DIM], "names": joint_names()},
            "observation.velocity": {"dtype": "float32", "shape": [QPOS_DIM], "names": joint_names()},
            "observation.force": {"dtype": "float32", "shape": [WRENCH_DIM], "names": ["fx", "fy", "fz", "tx", "ty", "tz"]},
            "action": {"dtype": "float32", "shape": [QPOS_DIM], "names": joint_names()},
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        },
        "forceact": {
            "action_convention": ACTION_CONVENTION,
            "observation_convention": OBSERVATION_CONVENTION,
            "ft_window": opts.preprocess.ft_window.describe(),
            "stereo_tolerance_ns": opts.preprocess.stereo_tolerance_ns,
            "timestamp": "frame_index / fps (LeRobot requires 1/fps spacing); camera times are in the ACT files (/observations/t_ns)",
        },
    })
}

fn fsl(v: &[f32], d: usize) -> Result<ArrayRef> {
    let values = Arc::new(Float32Array::from(v.to_vec()));
    Ok(Arc::new(FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, true)),
        d as i32,
        values,
        None,
    )?))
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

/// Writes episode `i` (global frames from `start`); returns its feature statistics.
pub fn write_episode(
    dir: &Path,
    i: usize,
    start: usize,
    e: EpisodeView,
    opts: &BuildOpts,
) -> Result<BTreeMap<String, Feat>> {
    let n = e.frames;
    let px = (e.width * e.height * 3) as usize;
    let mut st = BTreeMap::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for (name, data) in [
        ("observation.images.left", e.left),
        ("observation.images.right", e.right),
    ] {
        let mut bytes = BinaryBuilder::new();
        let mut paths = StringBuilder::new();
        let mut f = new_feat(3);
        for k in 0..n {
            let frame = &data[k * px..(k + 1) * px];
            bytes.append_value(png(e.width, e.height, frame)?);
            paths.append_null();
            // Per-channel statistics in [0, 1] over every pixel.
            let mut c = new_feat(3);
            for p in frame.chunks_exact(3) {
                c.push(&[
                    p[0] as f64 / 255.0,
                    p[1] as f64 / 255.0,
                    p[2] as f64 / 255.0,
                ]);
            }
            f.merge(&c);
        }
        st.insert(name.to_string(), f);
        cols.push(Arc::new(StructArray::try_new(
            image_fields(),
            vec![Arc::new(bytes.finish()), Arc::new(paths.finish())],
            None,
        )?));
    }
    for (name, v, d) in [
        ("observation.state", e.qpos, QPOS_DIM),
        ("observation.velocity", e.qvel, QPOS_DIM),
        ("observation.force", e.force, WRENCH_DIM),
        ("action", e.action, QPOS_DIM),
    ] {
        st.insert(name.to_string(), feat_from(v, d));
        cols.push(fsl(v, d)?);
    }
    let ts: Vec<f32> = (0..n).map(|k| k as f32 / opts.fps as f32).collect();
    let fi: Vec<i64> = (0..n as i64).collect();
    let ei = vec![i as i64; n];
    let gi: Vec<i64> = (start as i64..(start + n) as i64).collect();
    let ti = vec![0i64; n];
    st.insert("timestamp".into(), feat_from(&ts, 1));
    for (name, v) in [
        ("frame_index", &fi),
        ("episode_index", &ei),
        ("index", &gi),
        ("task_index", &ti),
    ] {
        let mut f = new_feat(1);
        for x in v.iter() {
            f.push(&[*x as f64]);
        }
        st.insert(name.into(), f);
    }
    cols.push(Arc::new(Float32Array::from(ts)));
    cols.push(Arc::new(Int64Array::from(fi)));
    cols.push(Arc::new(Int64Array::from(ei)));
    cols.push(Arc::new(Int64Array::from(gi)));
    cols.push(Arc::new(Int64Array::from(ti)));
    debug_assert_eq!(cols.len(), features().len());

    let schema = Arc::new(schema());
    let batch = RecordBatch::try_new(schema.clone(), cols)?;
    let chunk = i / CHUNKS_SIZE;
    let sub = dir.join(format!("data/chunk-{chunk:03}"));
    std::fs::create_dir_all(&sub)?;
    let path = sub.join(format!("episode_{i:06}.parquet"));
    let file = std::fs::File::create(&path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by("forceact host".into())
        .build();
    let mut w = ArrowWriter::try_new(file, schema, Some(props))?;
    w.write(&batch)?;
    w.close()?;
    Ok(st)
}
