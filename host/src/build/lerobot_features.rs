//! What both LeRobot writers (v2.1 and v3.0) share: the feature list, the numeric
//! columns as Arrow arrays, and their descriptions in `info.json` and in the parquet
//! files' Hugging Face metadata.

use std::sync::Arc;

use anyhow::Result;
use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array};
use arrow_schema::{DataType, Field};
use schemas::preprocess::{Arms, WRENCH_DIM};
use serde_json::json;

use super::episode::EpisodeView;

/// The two cameras' feature keys.
pub(super) const CAMERAS: [&str; 2] = ["observation.images.left", "observation.images.right"];

/// The numeric per-frame features (name, dimension), in column order: state, velocity
/// and action hold the joints of `arms` (7 per arm).
///
/// The F/T is written twice: as `observation.force` (what it is) and as
/// `observation.environment_state`, the one extra key LeRobot's ACT tokenises
/// (its own `Linear(6, dim_model)` token), so LeRobot trains a force policy from this
/// dataset with no code change.
pub(super) fn vectors(arms: Arms) -> [(&'static str, usize); 5] {
    let d = arms.dim();
    [
        ("observation.state", d),
        ("observation.velocity", d),
        ("observation.force", WRENCH_DIM),
        ("observation.environment_state", WRENCH_DIM),
        ("action", d),
    ]
}

/// LeRobot's five index columns (name, dtype), after the features.
pub(super) const INDEX_COLUMNS: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

/// [`vectors`]' rows of an episode, in the same order.
pub(super) fn vector_rows<'a>(e: &EpisodeView<'a>) -> [&'a [f32]; 5] {
    [e.qpos, e.qvel, e.force, e.force, e.action]
}

/// `psm1_<joint>` then `psm2_<joint>`, of the arms in `arms`.
fn joint_names(arms: Arms) -> Vec<String> {
    ["psm1", "psm2"]
        .iter()
        .enumerate()
        .filter(|(k, _)| arms.has(*k))
        .flat_map(|(_, a)| {
            schemas::PSM_JOINT_NAMES
                .iter()
                .map(move |j| format!("{a}_{j}"))
        })
        .collect()
}

/// The names of a vector feature's dimensions.
fn names(feature: &str, arms: Arms) -> Vec<String> {
    if feature.contains("force") || feature.contains("environment_state") {
        ["fx", "fy", "fz", "tx", "ty", "tz"]
            .map(String::from)
            .to_vec()
    } else {
        joint_names(arms)
    }
}

/// `info.json`'s `features` without the cameras (the writers add theirs).
pub(super) fn info_features(arms: Arms) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    for (name, d) in vectors(arms) {
        m.insert(
            name.into(),
            json!({"dtype": "float32", "shape": [d], "names": names(name, arms)}),
        );
    }
    for (name, t) in INDEX_COLUMNS {
        m.insert(
            name.into(),
            json!({"dtype": t, "shape": [1], "names": null}),
        );
    }
    m
}

/// The Hugging Face `datasets` features of the numeric columns (what LeRobot's own
/// parquet files carry in their `huggingface` metadata).
pub(super) fn hf_features(arms: Arms) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    for (name, d) in vectors(arms) {
        m.insert(
            name.into(),
            json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": d, "_type": "Sequence"}),
        );
    }
    for (name, t) in INDEX_COLUMNS {
        m.insert(name.into(), json!({"dtype": t, "_type": "Value"}));
    }
    m
}

/// An Arrow field of fixed-length float32 vectors.
pub(super) fn list_field(name: &str, d: usize) -> Field {
    Field::new(
        name,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            d as i32,
        ),
        true,
    )
}

/// The fields of [`vectors`] and `INDEX_COLUMNS`, in order.
pub(super) fn numeric_fields(arms: Arms) -> Vec<Field> {
    let mut f: Vec<Field> = vectors(arms)
        .iter()
        .map(|(n, d)| list_field(n, *d))
        .collect();
    for (name, t) in INDEX_COLUMNS {
        let ty = if t == "float32" {
            DataType::Float32
        } else {
            DataType::Int64
        };
        f.push(Field::new(name, ty, true));
    }
    f
}

/// Rows of `d` values as a fixed-size-list column.
pub(super) fn fsl(v: &[f32], d: usize) -> Result<ArrayRef> {
    let values = Arc::new(Float32Array::from(v.to_vec()));
    Ok(Arc::new(FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, true)),
        d as i32,
        values,
        None,
    )?))
}

/// The `forceact` block of `info.json`: how the rows were made.
pub(super) fn provenance(opts: &super::opts::BuildOpts) -> serde_json::Value {
    use schemas::preprocess::OBSERVATION_CONVENTION;
    json!({
        "action": opts.action.as_str(),
        "arms": opts.preprocess.arms.as_str(),
        "action_convention": opts.action.describe(),
        "observation_convention": OBSERVATION_CONVENTION,
        "ft_window": opts.preprocess.ft_window.describe(),
        "stereo_tolerance_ns": opts.preprocess.stereo_tolerance_ns,
        "timestamp": "frame_index / fps (LeRobot requires 1/fps spacing); camera times are in the ACT files (/observations/t_ns)",
    })
}

/// The one frame size of `eps` ((0, 0) when there are none): LeRobot keeps one shape per
/// camera, so an episode of another size is refused by name.
pub(super) fn one_size(
    eps: &[(usize, &schemas::read::Found, &super::episode::Episode)],
) -> Result<(u32, u32)> {
    let (w, h) = eps.first().map_or((0, 0), |e| (e.2.width, e.2.height));
    for (_, f, e) in eps {
        if (e.width, e.height) != (w, h) {
            anyhow::bail!(
                "{}: frames are {}x{}, other episodes {}x{}: LeRobot needs one size (use --resize)",
                f.path.display(),
                e.width,
                e.height,
                w,
                h
            );
        }
    }
    Ok((w, h))
}
