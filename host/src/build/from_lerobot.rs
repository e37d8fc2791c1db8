//! `host convert`: a LeRobot v3.0 dataset back into ACT HDF5 (`act/episode_N.hdf5`,
//! `act/dataset_stats.json`), written by the ACT writer a build uses (`act_hdf5`), so
//! `policy train --data OUT/act` takes it as it takes `host build --format act`.
//!
//! What is read: `meta/info.json` (features, fps, paths, forceact's `forceact` block),
//! `meta/episodes/*/*.parquet` (each episode's length, data file and video spans),
//! the data files' rows and each camera's MP4 between the episode's `from_timestamp`
//! and `to_timestamp`, decoded by presentation time (`video_decode`).
//!
//! | LeRobot | ACT |
//! |---|---|
//! | `observation.state` (14, or 7 for one arm) | `/observations/qpos` |
//! | `observation.velocity` (as the state), else zeros (warned) | `/observations/qvel` |
//! | `observation.environment_state` (6), else `observation.force` (6) | `/observations/force` |
//! | `action` (as the state) | `/action` |
//! | `timestamp` | `/observations/t_ns` = round(timestamp × 1e9): ns from the episode's first frame |
//! | `observation.images.{left,right}` (video) | `/observations/images/{left,right}` (RGB u8) |
//!
//! The arms the rows hold (the files' `arms` attribute) are `forceact.arms`; a dataset
//! without it holds both if its state is 14 wide, and a 7-wide one needs `--arms`.
//!
//! Episodes are written one at a time (a window of them in parallel): the rows of the
//! data file being read, and 2 × 32 frames per episode in flight, are all that is held.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use arrow_array::RecordBatch;
use rayon::prelude::*;
use schemas::preprocess::{ActionConvention, Arms, WRENCH_DIM};
use serde::Serialize;
use serde_json::Value;

use super::act_hdf5::{write_episode, ActAttrs, ActRows, ActStats, ImageSink};
use super::lerobot_features::CAMERAS;
use super::parquet_read::{self as pq, read_parquet};
use super::video_decode::{ClipFrames, TIME_TOLERANCE_S};

/// Frames of each camera decoded and written at a time.
const BLOCK: usize = 32;

/// What `host convert` is asked to do.
#[derive(Clone, Debug)]
pub struct ConvertOpts {
    /// The LeRobot v3.0 dataset (the folder holding `meta/`, or a build's output
    /// holding `lerobot/`).
    pub input: PathBuf,
    /// Output folder: `act/` is written inside (it must not hold files yet).
    pub out: PathBuf,
    /// What the action is, for a dataset that does not say (`info.json` without
    /// forceact's block); refused when it contradicts the dataset.
    pub action: Option<ActionConvention>,
    /// Which arms the state and action hold, for a dataset that does not say (no
    /// `forceact.arms`); refused when it contradicts the dataset.
    pub arms: Option<Arms>,
    /// ACT's `sim` attribute (`host build --act-sim`, default true).
    pub act_sim: bool,
    /// Only the episodes labelled success (`forceact/label`), as `host build
    /// --success-only`.
    pub success_only: bool,
    pub progress: bool,
}

impl ConvertOpts {
    /// `host convert INPUT --out OUT` with every other option at its default.
    pub fn new(input: PathBuf, out: PathBuf) -> Self {
        ConvertOpts {
            input,
            out,
            action: None,
            arms: None,
            act_sim: true,
            success_only: false,
            progress: true,
        }
    }
}

/// What a conversion did.
#[derive(Clone, Debug, Serialize)]
pub struct ConvertSummary {
    /// The dataset folder read.
    pub dataset: PathBuf,
    /// Episodes written (`act/episode_<episode_index>.hdf5`).
    pub episodes: Vec<usize>,
    pub frames: usize,
    /// Episodes left out by `--success-only`.
    pub skipped: usize,
    /// Whether `info.json` had forceact's block (else the attributes it would give are
    /// `unknown`).
    pub forceact: bool,
    /// What the output lacks or had to assume (also printed by the CLI).
    pub warnings: Vec<String>,
}

/// The dataset does not have the keys or shapes an ACT file needs.
#[derive(Debug, thiserror::Error)]
#[error(
    "{dataset}: cannot be converted to ACT HDF5: {problems}. Its info.json features: {found}",
    dataset = .dataset.display(),
    problems = .problems.join("; "),
    found = .found.join(", ")
)]
pub struct SchemaMismatch {
    pub dataset: PathBuf,
    /// One entry per missing or misshaped key, saying what was expected.
    pub problems: Vec<String>,
    /// Every feature of `info.json`, as `key (dtype, shape)`.
    pub found: Vec<String>,
}

/// The features read, and the names they were found under.
struct Schema {
    /// The arms of state, velocity and action ([`Arms::dim`] values a row).
    arms: Arms,
    fps: f64,
    /// (width, height) of both cameras.
    size: (u32, u32),
    velocity: bool,
    force_key: &'static str,
    data_path: String,
    video_path: String,
}

const STATE: &str = "observation.state";
const VELOCITY: &str = "observation.velocity";
const ENV_STATE: &str = "observation.environment_state";
const FORCE: &str = "observation.force";
const ACTION: &str = "action";
/// The features that are converted or that an ACT file needs no copy of (the F/T's
/// second key, LeRobot's index columns).
const CARRIED: [&str; 10] = [
    STATE,
    VELOCITY,
    ENV_STATE,
    FORCE,
    ACTION,
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

fn shape_of(f: &Value) -> Option<Vec<u64>> {
    f["shape"].as_array()?.iter().map(Value::as_u64).collect()
}

/// The arms the dataset's state and action hold: `forceact.arms`, else `--arms`, else
/// both when the state is not 7 wide (a width other than 14 is then a schema problem).
fn arms_of(dir: &Path, info: &Value, given: Option<Arms>) -> Result<Arms> {
    let declared = match &info["forceact"]["arms"] {
        Value::Null => None,
        v => Some(v.as_str().and_then(Arms::parse).with_context(|| {
            format!(
                "{}: info.json forceact.arms is {v}, not both, psm1 or psm2",
                dir.display()
            )
        })?),
    };
    match (declared, given) {
        (Some(a), Some(g)) if a != g => bail!(
            "--arms {}: the dataset says its state and action hold {} (info.json forceact.arms)",
            g.as_str(),
            a.as_str()
        ),
        (Some(a), _) | (None, Some(a)) => Ok(a),
        (None, None) => {
            let width = |k: &str| shape_of(&info["features"][k]);
            let (state, action) = (width(STATE), width(ACTION));
            let one = Some(vec![Arms::Psm1.dim() as u64]);
            if state == one || action == one {
                bail!(
                    "{}: {STATE} has shape {} and {ACTION} {}: one arm's joints, but info.json \
                     does not say which arm (no forceact.arms); convert with --arms psm1 or \
                     --arms psm2",
                    dir.display(),
                    info["features"][STATE]["shape"],
                    info["features"][ACTION]["shape"]
                );
            }
            Ok(Arms::Both)
        }
    }
}

/// Checks `info.json`'s features against what an ACT file of `arms` needs.
fn schema(dir: &Path, info: &Value, arms: Arms) -> Result<Schema> {
    let feats = info["features"].as_object();
    let found: Vec<String> = feats
        .into_iter()
        .flatten()
        .map(|(k, f)| {
            format!(
                "{k} ({}, {})",
                f["dtype"].as_str().unwrap_or("?"),
                f["shape"]
            )
        })
        .collect();
    let get = |k: &str| feats.and_then(|m| m.get(k));
    let mut problems = Vec::new();
    // A numeric vector feature: whether it is there (problems with it are pushed).
    let vector = |k: &str, d: u64, problems: &mut Vec<String>| -> bool {
        let Some(f) = get(k) else {
            return false;
        };
        let dtype = f["dtype"].as_str().unwrap_or("?");
        if !matches!(dtype, "float32" | "float64") {
            problems.push(format!("{k} is {dtype}, expected float32"));
        }
        if shape_of(f) != Some(vec![d]) {
            problems.push(format!("{k} has shape {}, expected [{d}]", f["shape"]));
        }
        true
    };
    let d = arms.dim();
    for k in [STATE, ACTION] {
        if !vector(k, d as u64, &mut problems) {
            problems.push(format!("{k} ({d} joints) is missing"));
        }
    }
    let velocity = vector(VELOCITY, d as u64, &mut problems);
    let force_key = if vector(ENV_STATE, WRENCH_DIM as u64, &mut problems) {
        ENV_STATE
    } else if vector(FORCE, WRENCH_DIM as u64, &mut problems) {
        FORCE
    } else {
        problems.push(format!(
            "{ENV_STATE} or {FORCE} (the {WRENCH_DIM}-axis F/T) is missing"
        ));
        FORCE
    };
    let mut sizes = Vec::new();
    for cam in CAMERAS {
        let Some(f) = get(cam) else {
            problems.push(format!("{cam} (a video feature) is missing"));
            continue;
        };
        if f["dtype"] != "video" {
            problems.push(format!(
                "{cam} is {}, expected video (MP4 files)",
                f["dtype"]
            ));
            continue;
        }
        // LeRobot's image shape is (height, width, channels), names saying so.
        let names = f["names"].as_array().map(|n| {
            n.iter()
                .filter_map(Value::as_str)
                .map(str::to_owned)
                .collect::<Vec<_>>()
        });
        match shape_of(f).as_deref() {
            Some([h, w, 3])
                if names.as_deref().is_none_or(|n| {
                    n.first().is_none_or(|s| s == "height") && n.get(1).is_none_or(|s| s == "width")
                }) =>
            {
                sizes.push((*w as u32, *h as u32))
            }
            _ => problems.push(format!(
                "{cam} has shape {} (names {}), expected [height, width, 3]",
                f["shape"], f["names"]
            )),
        }
    }
    if let [a, b] = sizes[..] {
        if a != b {
            problems.push(format!(
                "the cameras differ in size ({}x{} and {}x{}); ACT needs one",
                a.0, a.1, b.0, b.1
            ));
        }
    }
    let fps = info["fps"].as_f64().filter(|f| *f > 0.0);
    if fps.is_none() {
        problems.push(format!("fps is {}, expected a rate", info["fps"]));
    }
    let path = |k: &str, problems: &mut Vec<String>| -> String {
        match info[k].as_str() {
            Some(s) => s.to_owned(),
            None => {
                problems.push(format!("{k} is missing from info.json"));
                String::new()
            }
        }
    };
    let data_path = path("data_path", &mut problems);
    let video_path = path("video_path", &mut problems);
    if !problems.is_empty() {
        return Err(SchemaMismatch {
            dataset: dir.to_owned(),
            problems,
            found,
        }
        .into());
    }
    Ok(Schema {
        arms,
        fps: fps.expect("checked"),
        size: sizes[0],
        velocity,
        force_key,
        data_path,
        video_path,
    })
}

/// A Python format string of LeRobot's paths (`{video_key}`, `{chunk_index:03d}`).
fn fill(template: &str, vars: &[(&str, String)]) -> Result<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(at) = rest.find('{') {
        out.push_str(&rest[..at]);
        let end = rest[at..]
            .find('}')
            .with_context(|| format!("{template:?}: an unclosed {{"))?
            + at;
        let field = &rest[at + 1..end];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = vars
            .iter()
            .find(|v| v.0 == name)
            .map(|v| &v.1)
            .with_context(|| format!("{template:?}: unknown field {{{name}}}"))?;
        let width: usize = spec
            .trim_end_matches('d')
            .trim_start_matches('0')
            .parse()
            .unwrap_or(0);
        out.push_str(&format!("{value:0>width$}"));
        rest = &rest[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// One row of `meta/episodes`.
#[derive(Clone, Debug)]
struct EpisodeMeta {
    index: usize,
    length: usize,
    data: (usize, usize),
    /// Each camera's (chunk, file) and span, seconds.
    videos: [((usize, usize), f64, f64); 2],
    label: Option<String>,
    source: Option<String>,
    latency_ns: Option<String>,
}

fn optional_text(b: &RecordBatch, name: &str, r: usize) -> Result<Option<String>> {
    if b.column_by_name(name).is_none() {
        return Ok(None);
    }
    pq::text(b, name, r)
}

/// Every episode of `meta/episodes/*/*.parquet`, by episode index.
fn episodes(dir: &Path) -> Result<Vec<EpisodeMeta>> {
    let root = dir.join("meta/episodes");
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&root)
        .with_context(|| format!("{}: cannot list (a v3.0 dataset has it)", root.display()))?;
    for c in chunks {
        let c = c?.path();
        if !c.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&c)? {
            let p = f?.path();
            if p.extension().is_some_and(|e| e == "parquet") {
                files.push(p);
            }
        }
    }
    files.sort();
    let mut out = Vec::new();
    for f in &files {
        for b in read_parquet(f)? {
            for r in 0..b.num_rows() {
                let e = (|| -> Result<EpisodeMeta> {
                    let video = |k: usize| -> Result<((usize, usize), f64, f64)> {
                        let c = CAMERAS[k];
                        Ok((
                            (
                                pq::int(&b, &format!("videos/{c}/chunk_index"), r)?,
                                pq::int(&b, &format!("videos/{c}/file_index"), r)?,
                            ),
                            pq::float(&b, &format!("videos/{c}/from_timestamp"), r)?,
                            pq::float(&b, &format!("videos/{c}/to_timestamp"), r)?,
                        ))
                    };
                    Ok(EpisodeMeta {
                        index: pq::int(&b, "episode_index", r)?,
                        length: pq::int(&b, "length", r)?,
                        data: (
                            pq::int(&b, "data/chunk_index", r)?,
                            pq::int(&b, "data/file_index", r)?,
                        ),
                        videos: [video(0)?, video(1)?],
                        label: optional_text(&b, "forceact/label", r)?,
                        source: optional_text(&b, "forceact/source", r)?,
                        latency_ns: optional_text(&b, "forceact/latency_ns", r)?,
                    })
                })()
                .with_context(|| format!("{}: episode row {r}", f.display()))?;
                out.push(e);
            }
        }
    }
    if out.is_empty() {
        bail!("{}: no episode in meta/episodes", dir.display());
    }
    out.sort_by_key(|e| e.index);
    if let Some(w) = out.windows(2).find(|w| w[0].index == w[1].index) {
        bail!(
            "{}: episode_index {} is in meta/episodes twice",
            dir.display(),
            w[0].index
        );
    }
    Ok(out)
}

/// The numeric columns of one data file.
struct DataFile {
    at: (usize, usize),
    episode: Vec<i64>,
    frame: Vec<i64>,
    timestamp: Vec<f64>,
    /// state, velocity (empty when absent), force, action: rows of d, d, 6, d (d the
    /// arms' values).
    vectors: [Vec<f32>; 4],
}

fn read_data(path: &Path, at: (usize, usize), s: &Schema) -> Result<DataFile> {
    let mut d = DataFile {
        at,
        episode: Vec::new(),
        frame: Vec::new(),
        timestamp: Vec::new(),
        vectors: Default::default(),
    };
    let dim = s.arms.dim();
    let keys = [
        (Some(STATE), dim),
        (s.velocity.then_some(VELOCITY), dim),
        (Some(s.force_key), WRENCH_DIM),
        (Some(ACTION), dim),
    ];
    for b in read_parquet(path)? {
        let r = (|| -> Result<()> {
            d.episode.extend(pq::ints(&b, "episode_index")?);
            d.frame.extend(pq::ints(&b, "frame_index")?);
            d.timestamp.extend(pq::float_column(&b, "timestamp")?);
            for (v, (key, dim)) in d.vectors.iter_mut().zip(keys) {
                if let Some(k) = key {
                    v.extend(pq::vectors(&b, k, dim)?);
                }
            }
            Ok(())
        })();
        r.with_context(|| format!("{}", path.display()))?;
    }
    Ok(d)
}

/// One episode's rows, read back.
struct Rows {
    meta: EpisodeMeta,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    force: Vec<f32>,
    action: Vec<f32>,
    /// Seconds from the episode's first frame (the `timestamp` column).
    timestamp: Vec<f64>,
    t_ns: Vec<u64>,
}

/// Episode `e`'s rows from its data file (`cache` holds the file last read).
fn rows_of(dir: &Path, s: &Schema, e: &EpisodeMeta, cache: &mut Option<DataFile>) -> Result<Rows> {
    if cache.as_ref().is_none_or(|d| d.at != e.data) {
        let rel = fill(
            &s.data_path,
            &[
                ("chunk_index", e.data.0.to_string()),
                ("file_index", e.data.1.to_string()),
            ],
        )?;
        *cache = Some(read_data(&dir.join(rel), e.data, s)?);
    }
    let d = cache.as_ref().expect("read above");
    let mut at: Vec<usize> = (0..d.episode.len())
        .filter(|k| d.episode[*k] == e.index as i64)
        .collect();
    at.sort_by_key(|k| d.frame[*k]);
    let frames: Vec<i64> = at.iter().map(|k| d.frame[*k]).collect();
    if at.len() != e.length || frames.iter().enumerate().any(|(i, f)| *f != i as i64) {
        bail!(
            "episode {}: meta/episodes says {} rows, its data file holds {} (frame_index {})",
            e.index,
            e.length,
            at.len(),
            match (frames.first(), frames.last()) {
                (Some(a), Some(b)) => format!("{a}..={b}"),
                _ => "none".into(),
            }
        );
    }
    if e.length == 0 {
        bail!("episode {}: no rows", e.index);
    }
    let pick = |v: &[f32], dim: usize| -> Vec<f32> {
        at.iter()
            .flat_map(|k| v[k * dim..(k + 1) * dim].iter().copied())
            .collect()
    };
    let timestamp: Vec<f64> = at.iter().map(|k| d.timestamp[*k]).collect();
    if let Some((k, t)) = timestamp
        .iter()
        .enumerate()
        .find(|(k, t)| !t.is_finite() || **t < 0.0 || (*k > 0 && **t <= timestamp[k - 1]))
    {
        bail!(
            "episode {}: timestamp {t} at frame {k} (they must rise from 0)",
            e.index
        );
    }
    let dim = s.arms.dim();
    Ok(Rows {
        meta: e.clone(),
        qpos: pick(&d.vectors[0], dim),
        qvel: if s.velocity {
            pick(&d.vectors[1], dim)
        } else {
            vec![0.0; e.length * dim]
        },
        force: pick(&d.vectors[2], WRENCH_DIM),
        action: pick(&d.vectors[3], dim),
        t_ns: timestamp.iter().map(|t| (t * 1e9).round() as u64).collect(),
        timestamp,
    })
}

/// The attributes every file of the dataset gets (`source` and `latency_ns` are the
/// episode's), and what they had to leave unknown.
fn attrs(
    info: &Value,
    opts: &ConvertOpts,
    arms: Arms,
    warnings: &mut Vec<String>,
) -> Result<ActAttrs> {
    const UNKNOWN: &str = "unknown";
    let fa = &info["forceact"];
    let given = |k: &str| fa[k].as_str().map(str::to_owned);
    let action = match (given("action"), opts.action) {
        (Some(a), Some(o)) if a != o.as_str() => bail!(
            "--action {}: the dataset says its action is {a} (info.json forceact.action)",
            o.as_str()
        ),
        (Some(a), _) => a,
        (None, Some(o)) => o.as_str().to_owned(),
        (None, None) => {
            warnings.push(
                "info.json does not say what the action is (no forceact.action): the files' \
                 `action` attribute is `unknown`, which `policy train` refuses; convert again \
                 with --action next-measured or --action setpoint"
                    .into(),
            );
            UNKNOWN.into()
        }
    };
    let action_convention = match (given("action_convention"), opts.action) {
        (Some(c), _) => c,
        (None, Some(o)) => format!(
            "{} (declared with host convert --action; the dataset does not describe it)",
            o.as_str()
        ),
        (None, None) => UNKNOWN.into(),
    };
    let mut missing = Vec::new();
    let mut or_unknown = |k: &str| {
        given(k).unwrap_or_else(|| {
            missing.push(k.to_owned());
            UNKNOWN.into()
        })
    };
    let observation_convention = or_unknown("observation_convention");
    let ft_window = or_unknown("ft_window");
    if !missing.is_empty() {
        warnings.push(format!(
            "info.json's forceact block lacks {}: written as `unknown`",
            missing.join(", ")
        ));
    }
    Ok(ActAttrs {
        sim: opts.act_sim,
        action_convention,
        action,
        arms,
        observation_convention,
        ft_window,
        source: String::new(),
        latency_ns: String::new(),
        extra: vec![(
            "t_ns_convention",
            "converted from LeRobot: ns from the episode's first frame, round(timestamp * 1e9), \
             at the dataset's fps; host build writes the left frames' recorded times (MCAP \
             log_time, ns), which a LeRobot dataset does not keep"
                .into(),
        )],
    })
}

/// The dataset folder: `dir` itself, or a build's output holding `lerobot/`.
fn dataset_dir(dir: &Path) -> Result<PathBuf> {
    for d in [dir.to_path_buf(), dir.join("lerobot")] {
        if d.join("meta/info.json").is_file() {
            return Ok(d);
        }
    }
    bail!(
        "{}: no meta/info.json here or in lerobot/ (give the LeRobot dataset's folder)",
        dir.display()
    )
}

/// Converts the LeRobot v3.0 dataset `opts.input` into `opts.out/act`.
pub fn lerobot_to_act(opts: &ConvertOpts) -> Result<ConvertSummary> {
    let dir = dataset_dir(&opts.input)?;
    let info_path = dir.join("meta/info.json");
    let info: Value = serde_json::from_slice(&std::fs::read(&info_path)?)
        .with_context(|| format!("{}: not JSON", info_path.display()))?;
    if info["codebase_version"] != "v3.0" {
        bail!(
            "{}: codebase_version {} (host convert reads LeRobot v3.0; LeRobot's own \
             `convert_dataset_v21_to_v30` upgrades a v2.1 dataset)",
            dir.display(),
            info["codebase_version"]
        );
    }
    let arms = arms_of(&dir, &info, opts.arms)?;
    let s = schema(&dir, &info, arms)?;
    let mut warnings = Vec::new();
    let forceact = info["forceact"].is_object();
    if !forceact {
        warnings.push(
            "info.json has no forceact block (not written by host build): the conventions \
             are written as `unknown`"
                .into(),
        );
    }
    if !s.velocity {
        warnings.push(format!(
            "no {VELOCITY} feature: /observations/qvel is all zeros"
        ));
    }
    if s.force_key == FORCE {
        warnings.push(format!("no {ENV_STATE}: the F/T is read from {FORCE}"));
    }
    let left_out: Vec<&str> = info["features"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(k, _)| k.as_str())
        .filter(|k| !CARRIED.contains(k) && !CAMERAS.contains(k))
        .collect();
    if !left_out.is_empty() {
        warnings.push(format!(
            "features with no place in an ACT file, not converted: {}",
            left_out.join(", ")
        ));
    }
    let base = attrs(&info, opts, arms, &mut warnings)?;
    let mut eps = episodes(&dir)?;
    let total = eps.len();
    if opts.success_only {
        if eps.iter().any(|e| e.label.is_none()) {
            bail!(
                "--success-only: {} has no forceact/label for every episode (not written by \
                 host build), so successes cannot be told; convert without it",
                dir.display()
            );
        }
        eps.retain(|e| e.label.as_deref() == Some("success"));
        if eps.is_empty() {
            bail!(
                "--success-only: none of the {total} episodes of {} is labelled success",
                dir.display()
            );
        }
    }
    let act = opts.out.join("act");
    if act.read_dir().is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "{}: exists and is not empty; convert writes a new folder",
            act.display()
        );
    }
    std::fs::create_dir_all(&act).with_context(|| format!("{}: cannot create", act.display()))?;

    let written = write_all(&dir, &s, &eps, &base, &act, opts.progress);
    let latency_unknown = match written {
        Ok(u) => u,
        Err(e) => {
            // No partial dataset that `policy train` would take for a whole one: the
            // folder was empty or new, so all it holds is this run's.
            let _ = std::fs::remove_dir_all(&act);
            return Err(e);
        }
    };
    if latency_unknown {
        warnings.push(
            "episodes without forceact/latency_ns: their latency_ns attribute is `unknown`".into(),
        );
    }
    Ok(ConvertSummary {
        dataset: dir,
        episodes: eps.iter().map(|e| e.index).collect(),
        frames: eps.iter().map(|e| e.length).sum(),
        skipped: total - eps.len(),
        forceact,
        warnings,
    })
}

/// Writes `act/episode_<index>.hdf5` for every episode of `eps` and
/// `act/dataset_stats.json`; returns whether an episode's latencies were unknown.
fn write_all(
    dir: &Path,
    s: &Schema,
    eps: &[EpisodeMeta],
    base: &ActAttrs,
    act: &Path,
    progress: bool,
) -> Result<bool> {
    let bar = if progress {
        let b = indicatif::ProgressBar::new(eps.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} episodes ({per_sec}, eta {eta})",
            )
            .expect("valid template"),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let dataset_name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut stats = ActStats::new(s.arms);
    let mut cache = None;
    let mut latency_unknown = false;
    // A window of episodes at a time: rows read in order, then decoded and written in
    // parallel (each worker opens its own decoders), statistics added in order.
    let window = rayon::current_num_threads().max(1);
    for win in eps.chunks(window) {
        let rows = win
            .iter()
            .map(|e| rows_of(dir, s, e, &mut cache))
            .collect::<Result<Vec<_>>>()?;
        let written: Vec<Result<()>> = rows
            .par_iter()
            .map(|r| {
                let e = &r.meta;
                let a = ActAttrs {
                    // As a build writes it: the recording's file name.
                    source: match &e.source {
                        Some(src) => Path::new(src)
                            .file_name()
                            .map(|n| n.to_string_lossy().into_owned())
                            .unwrap_or_else(|| src.clone()),
                        None => format!("{dataset_name} (LeRobot) episode {}", e.index),
                    },
                    latency_ns: e.latency_ns.clone().unwrap_or_else(|| "unknown".into()),
                    ..base.clone()
                };
                let path = act.join(format!("episode_{}.hdf5", e.index));
                let res = write_episode(&path, &act_rows(r, s.size), &a, |sink| {
                    frames(dir, s, r, sink)
                })
                .with_context(|| format!("episode {}", e.index));
                bar.inc(1);
                res
            })
            .collect();
        for (r, w) in rows.iter().zip(written) {
            w?;
            latency_unknown |= r.meta.latency_ns.is_none();
            stats.add(&act_rows(r, s.size));
        }
    }
    bar.finish_and_clear();
    stats.write(act)?;
    Ok(latency_unknown)
}

fn act_rows(r: &Rows, (width, height): (u32, u32)) -> ActRows<'_> {
    ActRows {
        frames: r.meta.length,
        width,
        height,
        qpos: &r.qpos,
        qvel: &r.qvel,
        force: &r.force,
        action: &r.action,
        t_ns: &r.t_ns,
    }
}

/// Decodes episode `r`'s frames of both cameras, one per row, matched by presentation
/// time, and hands them to `sink` a block at a time.
fn frames(dir: &Path, s: &Schema, r: &Rows, sink: &mut ImageSink) -> Result<()> {
    let e = &r.meta;
    let n = e.length;
    let px = s.size.0 as usize * s.size.1 as usize * 3;
    let mut readers = Vec::new();
    for (k, cam) in CAMERAS.iter().enumerate() {
        let ((chunk, file), from, to) = e.videos[k];
        let rel = fill(
            &s.video_path,
            &[
                ("video_key", cam.to_string()),
                ("chunk_index", chunk.to_string()),
                ("file_index", file.to_string()),
            ],
        )?;
        let path = dir.join(rel);
        let expected = n as f64 / s.fps;
        if ((to - from) - expected).abs() > 0.5 / s.fps {
            bail!(
                "{cam}: its span {from}..{to} s in {} is {:.4} s, {n} rows at {} fps are {expected:.4} s",
                path.display(),
                to - from,
                s.fps
            );
        }
        readers.push((
            cam,
            path.clone(),
            ClipFrames::open(&path, from, to, s.size)?,
        ));
    }
    let mut bufs = [vec![0u8; BLOCK * px], vec![0u8; BLOCK * px]];
    let mut row = 0;
    while row < n {
        let m = BLOCK.min(n - row);
        for ((cam, path, rd), buf) in readers.iter_mut().zip(bufs.iter_mut()) {
            for (j, out) in buf[..m * px].chunks_exact_mut(px).enumerate() {
                let k = row + j;
                let want = r.timestamp[k];
                match rd.next_into(out)? {
                    Some(t) if (t - want).abs() <= TIME_TOLERANCE_S => {}
                    Some(t) => bail!(
                        "{cam}: {} has a frame at {t:.6} s into the episode where row {k} \
                         (timestamp {want:.6} s) expects one",
                        path.display()
                    ),
                    None => bail!(
                        "{cam}: {} holds {k} frames in the episode's span, it has {n} rows",
                        path.display()
                    ),
                }
            }
        }
        sink(row, &bufs[0][..m * px], &bufs[1][..m * px])?;
        row += m;
    }
    let mut spare = vec![0u8; px];
    for (cam, path, rd) in &mut readers {
        if let Some(t) = rd.next_into(&mut spare)? {
            bail!(
                "{cam}: {} holds more frames than the episode's {n} rows in its span (one at {t:.6} s)",
                path.display()
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerobot_path_templates_fill() {
        let p = fill(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                ("video_key", "observation.images.left".into()),
                ("chunk_index", "1".into()),
                ("file_index", "12".into()),
            ],
        )
        .unwrap();
        assert_eq!(p, "videos/observation.images.left/chunk-001/file-012.mp4");
        assert!(fill("a/{nope}", &[]).is_err());
        assert!(fill("a/{chunk_index", &[("chunk_index", "1".into())]).is_err());
    }

    #[test]
    fn a_missing_state_is_named_with_what_was_found() {
        let info = serde_json::json!({
            "fps": 30,
            "data_path": "d", "video_path": "v",
            "features": {
                "action": {"dtype": "float32", "shape": [14]},
                "observation.force": {"dtype": "float32", "shape": [3]},
                "observation.images.left": {"dtype": "video", "shape": [64, 64, 3]},
                "observation.images.right": {"dtype": "video", "shape": [64, 64, 3]},
            }
        });
        let e = schema(Path::new("ds"), &info, Arms::Both).err().unwrap();
        let m = e
            .downcast_ref::<SchemaMismatch>()
            .expect("a SchemaMismatch");
        assert!(
            m.problems.iter().any(|p| p.contains("observation.state")),
            "{m}"
        );
        assert!(m.problems.iter().any(|p| p.contains("shape [3]")), "{m}");
        assert!(m
            .found
            .iter()
            .any(|f| f.starts_with("observation.force (float32, [3])")));
    }
}
