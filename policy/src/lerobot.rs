//! LeRobot ACT checkpoints into the Rust ACT: the `pretrained_model/` folder lerobot
//! (≥ 0.4) saves — `config.json` (its `ACTConfig`), `model.safetensors` (the `ACTPolicy`
//! state dict) and the processors' files (`policy_preprocessor.json` with its normaliser's
//! statistics, `policy_postprocessor.json` with the action's) — becomes a [`Loaded`]
//! policy that `policy run` and `policy rollout` serve like one of ours.
//!
//! The two models are the same network (LeRobot's `modeling_act.py` is DETR/ACT, as
//! ours): the weights map name by name, `nn.MultiheadAttention`'s packed `in_proj`
//! splits into our q, k and v. What the conversion must take from the checkpoint rather
//! than assume is the normalisation: LeRobot normalises each camera by the statistics
//! saved with the checkpoint (ImageNet's when `lerobot-train` ran with its default
//! `dataset.use_imagenet_stats`, the dataset's own otherwise; ours: always ImageNet's),
//! computes `(x - mean) / (std + eps)` in and
//! `y · std + mean` out, and leaves a feature type without an entry in
//! `normalization_mapping` as it is — with ACT's default mapping, that is the F/T in
//! `observation.environment_state` (type `ENV`).
//!
//! What the runner feeds is fixed (the stereo pair `left`, `right`, 14 joints or one
//! arm's 7, 6 F/T values), so a checkpoint whose features differ is refused with what it
//! has instead. A 7-joint checkpoint runs only when its dataset's `info.json` says which
//! arm (`forceact.arms`, found through the `train_config.json` saved beside it).

use crate::act::{sinusoid_table, Act};
use crate::checkpoint::Loaded;
use crate::config::{ActConfig, BackboneNorm, ImageNorm};
use crate::stats::{ActionFrame, MeanStd, NormStats};
use schemas::preprocess::{ActionConvention, Arms};
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Kind, Tensor};

pub const CONFIG: &str = "config.json";
pub const WEIGHTS: &str = "model.safetensors";
pub const PREPROCESSOR: &str = "policy_preprocessor.json";
pub const POSTPROCESSOR: &str = "policy_postprocessor.json";
/// What `lerobot-train` saves beside the policy: its whole training config.
pub const TRAIN_CONFIG: &str = "train_config.json";

/// The cameras the runner feeds, in its order, as LeRobot names them.
pub const CAMERAS: [&str; 2] = ["observation.images.left", "observation.images.right"];
pub const STATE: &str = "observation.state";
pub const ENV_STATE: &str = "observation.environment_state";
pub const ACTION: &str = "action";

/// Whether `dir` is a LeRobot `pretrained_model/` folder (and not one of our
/// checkpoints, which have `config.toml`).
pub fn is_checkpoint(dir: &Path) -> bool {
    dir.join(CONFIG).is_file()
        && dir.join(WEIGHTS).is_file()
        && !dir.join(crate::checkpoint::CONFIG).exists()
}

/// `dir` itself when it is a LeRobot checkpoint, else its `pretrained_model/` when that
/// is one (a `lerobot-train` checkpoint folder, `checkpoints/last/`).
pub fn find(dir: &Path) -> Option<PathBuf> {
    [dir.to_owned(), dir.join("pretrained_model")]
        .into_iter()
        .find(|d| is_checkpoint(d))
}

#[derive(Debug, thiserror::Error)]
pub enum LerobotError {
    #[error("LeRobot checkpoint {}: {what}: {source}", dir.display())]
    Io {
        dir: PathBuf,
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("LeRobot checkpoint {}: {what} is malformed: {why}", dir.display())]
    Parse {
        dir: PathBuf,
        what: String,
        why: String,
    },
    #[error("LeRobot checkpoint {}: {why}", dir.display())]
    Unsupported { dir: PathBuf, why: String },
    #[error("LeRobot checkpoint {}: {what}: {source}", dir.display())]
    Tensors {
        dir: PathBuf,
        what: String,
        #[source]
        source: tch::TchError,
    },
    #[error(
        "LeRobot checkpoint {}: the weights do not fit ACT: missing {missing:?}, unknown \
         {unknown:?}, wrong shape {shapes:?}", dir.display()
    )]
    Weights {
        dir: PathBuf,
        missing: Vec<String>,
        unknown: Vec<String>,
        shapes: Vec<String>,
    },
}

/// LeRobot's `FeatureType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum FeatureType {
    Visual,
    State,
    Env,
    Action,
    Reward,
    Language,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Feature {
    #[serde(rename = "type")]
    pub kind: FeatureType,
    pub shape: Vec<i64>,
}

/// LeRobot's `NormalizationMode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    Identity,
    MeanStd,
    MinMax,
    Quantiles,
    Quantile10,
}

/// The fields of LeRobot's `ACTConfig` (config.json) the network depends on.
#[derive(Clone, Debug, Deserialize)]
pub struct LerobotActConfig {
    #[serde(rename = "type")]
    pub kind: String,
    pub n_obs_steps: i64,
    pub input_features: BTreeMap<String, Feature>,
    pub output_features: BTreeMap<String, Feature>,
    pub chunk_size: i64,
    pub n_action_steps: i64,
    pub vision_backbone: String,
    pub replace_final_stride_with_dilation: bool,
    pub pre_norm: bool,
    pub dim_model: i64,
    pub n_heads: i64,
    pub dim_feedforward: i64,
    pub feedforward_activation: String,
    pub n_encoder_layers: i64,
    pub n_decoder_layers: i64,
    pub use_vae: bool,
    pub latent_dim: i64,
    pub n_vae_encoder_layers: i64,
    pub temporal_ensemble_coeff: Option<f64>,
    pub dropout: f64,
    pub kl_weight: f64,
    pub optimizer_lr: f64,
    pub optimizer_weight_decay: f64,
    pub optimizer_lr_backbone: f64,
}

#[derive(Debug, Deserialize)]
struct Pipeline {
    steps: Vec<Step>,
}

#[derive(Debug, Deserialize)]
struct Step {
    registry_name: String,
    #[serde(default)]
    config: serde_json::Value,
    state_file: Option<String>,
}

#[derive(Debug, Deserialize)]
struct NormalizerConfig {
    eps: f32,
    norm_map: BTreeMap<FeatureType, NormMode>,
}

/// A LeRobot ACT checkpoint loaded on `device`, with our config and statistics made
/// from its own. `state` is `None`: LeRobot's training history is not ours to plot.
pub fn load(dir: &Path, device: Device) -> Result<Loaded, LerobotError> {
    let lr: LerobotActConfig = read_json(dir, CONFIG)?;
    let config = act_config(dir, &lr)?;
    // LeRobot executes n_action_steps rows of each chunk open-loop (or ensembles with
    // its coefficient); the runner's execution is its own flags'.
    tracing::info!(
        "LeRobot ACT: chunk {}, LeRobot executes {} (forceact: --chunks --execute-steps {} \
         for the same; the default is temporal ensembling with --k)",
        lr.chunk_size,
        match lr.temporal_ensemble_coeff {
            Some(k) => format!("with temporal ensembling, coefficient {k}"),
            None => format!("{} rows of each chunk open-loop", lr.n_action_steps),
        },
        lr.n_action_steps
    );
    let pre: Pipeline = read_json(dir, PREPROCESSOR)?;
    let post: Pipeline = read_json(dir, POSTPROCESSOR)?;
    let arms = arms(dir, config.state_dim)?;
    let (stats, image_norm) = norm_stats(dir, &pre, &post, config.use_force, arms)?;
    let config = ActConfig {
        image_norm: Some(image_norm),
        ..config
    };
    let vs = nn::VarStore::new(device);
    let act = Act::new(&vs.root(), &config).map_err(|why| LerobotError::Unsupported {
        dir: dir.to_owned(),
        why,
    })?;
    copy_weights(dir, &vs, &config, lr.use_vae)?;
    Ok(Loaded {
        vs,
        act,
        config,
        stats,
        state: None,
    })
}

/// Our config for LeRobot's, refusing what the Rust ACT or the runner does not have.
pub fn act_config(dir: &Path, lr: &LerobotActConfig) -> Result<ActConfig, LerobotError> {
    let no = |why: String| LerobotError::Unsupported {
        dir: dir.to_owned(),
        why,
    };
    if lr.kind != "act" {
        return Err(no(format!("a {:?} policy, not ACT", lr.kind)));
    }
    let checks = [
        (
            lr.n_obs_steps == 1,
            format!("n_obs_steps = {}", lr.n_obs_steps),
        ),
        (
            lr.vision_backbone == "resnet18",
            format!("vision_backbone = {:?}", lr.vision_backbone),
        ),
        (
            !lr.replace_final_stride_with_dilation,
            "replace_final_stride_with_dilation = true".into(),
        ),
        (!lr.pre_norm, "pre_norm = true".into()),
        (
            lr.feedforward_activation == "relu",
            format!("feedforward_activation = {:?}", lr.feedforward_activation),
        ),
    ];
    if let Some((_, what)) = checks.iter().find(|(ok, _)| !ok) {
        return Err(no(format!(
            "{what}: the Rust ACT has n_obs_steps 1, a resnet18 with strides, post-norm and relu"
        )));
    }
    let feature = |key: &str, kind: FeatureType, map: &BTreeMap<String, Feature>| {
        map.get(key)
            .filter(|f| f.kind == kind)
            .map(|f| f.shape.clone())
    };
    let inputs = &lr.input_features;
    let visual: BTreeSet<&str> = inputs
        .iter()
        .filter(|(_, f)| f.kind == FeatureType::Visual)
        .map(|(k, _)| k.as_str())
        .collect();
    if visual != CAMERAS.into_iter().collect() {
        return Err(no(format!(
            "its cameras are {visual:?}; the runner feeds the stereo pair {CAMERAS:?}"
        )));
    }
    let shapes: BTreeSet<Vec<i64>> = CAMERAS
        .iter()
        .filter_map(|c| feature(c, FeatureType::Visual, inputs))
        .collect();
    let [h, w] = match shapes.iter().next().map(Vec::as_slice) {
        Some(&[3, h, w]) if shapes.len() == 1 => [h, w],
        _ => {
            return Err(no(format!(
                "camera shapes {shapes:?}; both must be [3, H, W]"
            )))
        }
    };
    let state = feature(STATE, FeatureType::State, inputs);
    let width = match state.as_deref() {
        Some(&[n]) if n == 14 || n == 7 => n,
        _ => {
            return Err(no(format!(
                "{STATE} is {state:?}; it must be the 14 joints of both arms or the 7 of one \
                 (a STATE feature of shape [14] or [7])"
            )))
        }
    };
    let env = feature(ENV_STATE, FeatureType::Env, inputs);
    if env.as_ref().is_some_and(|s| s != &[6]) {
        return Err(no(format!("{ENV_STATE} is {env:?}; the F/T is 6 values")));
    }
    let known = |k: &String| CAMERAS.contains(&k.as_str()) || k == STATE || k == ENV_STATE;
    if let Some(k) = inputs.keys().find(|k| !known(k)) {
        return Err(no(format!(
            "input {k:?}: the runner feeds only {CAMERAS:?}, {STATE} and {ENV_STATE}"
        )));
    }
    if lr.output_features.len() != 1
        || feature(ACTION, FeatureType::Action, &lr.output_features) != Some(vec![width])
    {
        return Err(no(format!(
            "outputs {:?}; the runner commands one {ACTION} of {width} joint goals, as \
             many as {STATE} has",
            lr.output_features.keys().collect::<Vec<_>>()
        )));
    }
    Ok(ActConfig {
        use_force: env.is_some(),
        hidden_dim: lr.dim_model,
        dim_feedforward: lr.dim_feedforward,
        n_heads: lr.n_heads,
        enc_layers: lr.n_encoder_layers,
        dec_layers: lr.n_decoder_layers,
        cvae_enc_layers: lr.n_vae_encoder_layers.max(1),
        latent_dim: lr.latent_dim,
        chunk_size: lr.chunk_size,
        action_frame: ActionFrame::Absolute,
        dropout: lr.dropout,
        kl_weight: lr.kl_weight,
        backbone_width: 64,
        backbone_norm: BackboneNorm::FrozenBatch,
        image_height: h,
        image_width: w,
        image_shift: 0,
        force_scale: [1.0, 1.0],
        state_dim: width,
        force_dim: 6,
        lr: lr.optimizer_lr,
        lr_backbone: lr.optimizer_lr_backbone,
        weight_decay: lr.optimizer_weight_decay,
        batch_size: ActConfig::tiny().batch_size,
        image_norm: None,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<T, LerobotError> {
    let bytes = std::fs::read(dir.join(name)).map_err(|source| LerobotError::Io {
        dir: dir.to_owned(),
        what: name.to_owned(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| LerobotError::Parse {
        dir: dir.to_owned(),
        what: name.to_owned(),
        why: e.to_string(),
    })
}

fn read_tensors(dir: &Path, name: &str) -> Result<BTreeMap<String, Tensor>, LerobotError> {
    Ok(Tensor::read_safetensors(dir.join(name))
        .map_err(|source| LerobotError::Tensors {
            dir: dir.to_owned(),
            what: name.to_owned(),
            source,
        })?
        .into_iter()
        .collect())
}

/// One processor step's normaliser: its config and its statistics file's tensors.
struct Normalizer {
    cfg: NormalizerConfig,
    tensors: BTreeMap<String, Tensor>,
    file: String,
}

impl Normalizer {
    fn of(dir: &Path, pipe: &Pipeline, name: &str, what: &str) -> Result<Self, LerobotError> {
        let bad = |why: String| LerobotError::Parse {
            dir: dir.to_owned(),
            what: what.to_owned(),
            why,
        };
        if let Some(s) = pipe.steps.iter().find(|s| {
            s.registry_name == "rename_observations_processor"
                && s.config
                    .get("rename_map")
                    .and_then(|m| m.as_object())
                    .is_some_and(|m| !m.is_empty())
        }) {
            return Err(LerobotError::Unsupported {
                dir: dir.to_owned(),
                why: format!(
                    "{what} renames observations ({}); the runner feeds forceact's names",
                    s.config
                ),
            });
        }
        let step = pipe
            .steps
            .iter()
            .find(|s| s.registry_name == name)
            .ok_or_else(|| bad(format!("no {name} step")))?;
        let cfg: NormalizerConfig =
            serde_json::from_value(step.config.clone()).map_err(|e| bad(e.to_string()))?;
        let file = step
            .state_file
            .clone()
            .ok_or_else(|| bad(format!("{name} names no state_file")))?;
        let tensors = read_tensors(dir, &file)?;
        Ok(Normalizer { cfg, tensors, file })
    }

    /// The (mean, std) of `key` under its type's mode; `None` for identity.
    fn mean_std(
        &self,
        dir: &Path,
        key: &str,
        kind: FeatureType,
        n: usize,
    ) -> Result<Option<MeanStd>, LerobotError> {
        match self
            .cfg
            .norm_map
            .get(&kind)
            .copied()
            .unwrap_or(NormMode::Identity)
        {
            NormMode::Identity => Ok(None),
            NormMode::MeanStd => {
                let get = |s: &str| -> Result<Vec<f32>, LerobotError> {
                    let name = format!("{key}.{s}");
                    let v: Vec<f32> = self
                        .tensors
                        .get(&name)
                        .and_then(|t| t.to_kind(Kind::Float).flatten(0, -1).try_into().ok())
                        .ok_or_else(|| LerobotError::Parse {
                            dir: dir.to_owned(),
                            what: self.file.clone(),
                            why: format!("no {name}"),
                        })?;
                    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                        return Err(LerobotError::Parse {
                            dir: dir.to_owned(),
                            what: self.file.clone(),
                            why: format!("{name} is {v:?}, not {n} finite values"),
                        });
                    }
                    Ok(v)
                };
                Ok(Some(MeanStd {
                    mean: get("mean")?,
                    std: get("std")?,
                }))
            }
            other => Err(LerobotError::Unsupported {
                dir: dir.to_owned(),
                why: format!(
                    "{kind:?} features normalised {other:?}; the runner has MEAN_STD and IDENTITY"
                ),
            }),
        }
    }
}

/// Our statistics for LeRobot's: inputs `(x - mean) / (std + eps)` (so our std is
/// theirs plus eps, added in f32 as torch does), the action `y · std + mean` (theirs as
/// it is), identity where LeRobot's mapping has no mode for the type.
fn norm_stats(
    dir: &Path,
    pre: &Pipeline,
    post: &Pipeline,
    use_force: bool,
    arms: Arms,
) -> Result<(NormStats, Vec<ImageNorm>), LerobotError> {
    let joints = arms.dim();
    let input = Normalizer::of(dir, pre, "normalizer_processor", PREPROCESSOR)?;
    let output = Normalizer::of(dir, post, "unnormalizer_processor", POSTPROCESSOR)?;
    let eps = input.cfg.eps;
    let identity = |n: usize| MeanStd {
        mean: vec![0.0; n],
        std: vec![1.0; n],
    };
    let plus_eps = |m: MeanStd| MeanStd {
        std: m.std.into_iter().map(|s| s + eps).collect(),
        ..m
    };
    let qpos = input
        .mean_std(dir, STATE, FeatureType::State, joints)?
        .map_or_else(|| identity(joints), plus_eps);
    let force = if use_force {
        input
            .mean_std(dir, ENV_STATE, FeatureType::Env, 6)?
            .map_or_else(|| identity(6), plus_eps)
    } else {
        identity(6)
    };
    let action = output
        .mean_std(dir, ACTION, FeatureType::Action, joints)?
        .unwrap_or_else(|| identity(joints));
    let mut images = Vec::new();
    for cam in CAMERAS {
        images.push(match input.mean_std(dir, cam, FeatureType::Visual, 3)? {
            None => ImageNorm {
                mean: [0.0; 3],
                std: [1.0; 3],
            },
            Some(MeanStd { mean: m, std: s }) => ImageNorm {
                mean: [m[0], m[1], m[2]],
                std: [s[0] + eps, s[1] + eps, s[2] + eps],
            },
        });
    }
    if images.iter().flat_map(|n| n.std).any(|s| s <= 0.0) {
        return Err(LerobotError::Parse {
            dir: dir.to_owned(),
            what: input.file,
            why: "a camera's std is not > 0".into(),
        });
    }
    Ok((
        NormStats {
            qpos,
            action,
            force,
            action_frame: ActionFrame::Absolute,
            convention: convention(dir),
            arms,
        },
        images,
    ))
}

/// What the dataset's action was (`host build --action`), as far as the checkpoint
/// tells: `lerobot-train` saves its `train_config.json` beside the weights, whose
/// `dataset.root` is the dataset, whose `meta/info.json` forceact wrote. Either
/// convention is a joint goal the runner sends as servo_jp; this is for its record.
fn convention(dir: &Path) -> ActionConvention {
    let found =
        forceact_block(dir).and_then(|f| ActionConvention::parse(f.get("action")?.as_str()?));
    found.unwrap_or_else(|| {
        tracing::warn!(
            "{}: no train_config.json naming a forceact dataset; its action convention is \
             taken as next-measured (either is a joint goal sent as servo_jp)",
            dir.display()
        );
        ActionConvention::default()
    })
}

/// The `forceact` block of the `meta/info.json` of the dataset the checkpoint was trained
/// on: `lerobot-train` saves its `train_config.json` beside the weights, whose
/// `dataset.root` is the dataset.
fn forceact_block(dir: &Path) -> Option<serde_json::Value> {
    let read = |p: PathBuf| -> Option<serde_json::Value> {
        serde_json::from_slice(&std::fs::read(p).ok()?).ok()
    };
    read(dir.join(TRAIN_CONFIG))
        .and_then(|t| t["dataset"]["root"].as_str().map(PathBuf::from))
        .and_then(|root| read(root.join("meta/info.json")))
        .and_then(|i| i.get("forceact").cloned())
}

/// Which arms a state of `width` joints is. 14 are both; 7 are one arm, and only the
/// dataset says which (`host build --arms`, info.json `forceact.arms`): the runner must
/// not guess which arm to command.
fn arms(dir: &Path, width: i64) -> Result<Arms, LerobotError> {
    let named = forceact_block(dir).and_then(|f| f.get("arms")?.as_str().map(str::to_owned));
    let no = |why: String| LerobotError::Unsupported {
        dir: dir.to_owned(),
        why,
    };
    let arms = match &named {
        Some(a) => Arms::parse(a).ok_or_else(|| no(format!("its dataset's arms are {a:?}")))?,
        None if width == 14 => Arms::Both,
        None => {
            return Err(no(format!(
                "{STATE} has {width} values (one arm), and no train_config.json names a \
                 forceact dataset whose info.json says which arm (forceact.arms)"
            )))
        }
    };
    if arms.dim() as i64 != width {
        return Err(no(format!(
            "{STATE} has {width} values, but its dataset's arms are {} ({} values)",
            arms.as_str(),
            arms.dim()
        )));
    }
    Ok(arms)
}

/// Our variable names for one LeRobot state-dict entry (its `model.` prefix removed),
/// and how its tensor becomes theirs: `in_proj_*` splits into q, k, v.
fn translate(name: &str) -> Option<Vec<String>> {
    const PREFIXES: [(&str, &str); 15] = [
        ("backbone.", "backbone."),
        ("encoder_img_feat_input_proj.", "input_proj."),
        ("encoder_robot_state_input_proj.", "input_proj_robot_state."),
        ("encoder_env_state_input_proj.", "input_proj_force."),
        ("encoder_latent_input_proj.", "latent_out_proj."),
        (
            "encoder_1d_feature_pos_embed.weight",
            "additional_pos_embed",
        ),
        ("decoder_pos_embed.weight", "query_embed"),
        ("action_head.", "action_head."),
        ("vae_encoder_cls_embed.weight", "cls_embed"),
        ("vae_encoder_robot_state_input_proj.", "encoder_joint_proj."),
        ("vae_encoder_action_input_proj.", "encoder_action_proj."),
        ("vae_encoder_latent_output_proj.", "latent_proj."),
        ("vae_encoder.", "cvae_encoder."),
        ("encoder.", "encoder."),
        ("decoder.", "decoder."),
    ];
    let (from, to) = PREFIXES.iter().find(|(f, _)| name.starts_with(f))?;
    let ours = format!("{to}{}", &name[from.len()..]);
    if from.ends_with('.') && from.contains("coder.") {
        // Inside a transformer layer: LeRobot's (torch's) attention names.
        let ours = ours
            .replace(".multihead_attn.", ".cross_attn.")
            .replace(".out_proj.", ".out.");
        for packed in ["in_proj_weight", "in_proj_bias"] {
            if let Some(stem) = ours.strip_suffix(packed) {
                let leaf = if packed.ends_with("weight") {
                    "weight"
                } else {
                    "bias"
                };
                return Some(
                    ["q", "k", "v"]
                        .map(|p| format!("{stem}{p}.{leaf}"))
                        .to_vec(),
                );
            }
        }
        return Some(vec![ours]);
    }
    Some(vec![ours])
}

/// Copies LeRobot's state dict into `vs`, every name and shape checked: everything the
/// network runs on must come from the file, nothing of the file may be left over. The
/// CVAE encoder (training only) may be absent when LeRobot trained without it.
fn copy_weights(
    dir: &Path,
    vs: &nn::VarStore,
    cfg: &ActConfig,
    use_vae: bool,
) -> Result<(), LerobotError> {
    let file = read_tensors(dir, WEIGHTS)?;
    let mut vars = vs.variables();
    let mut filled = BTreeSet::new();
    let (mut unknown, mut shapes) = (Vec::new(), Vec::new());
    let mut copies: Vec<(String, Tensor)> = Vec::new();
    for (name, t) in &file {
        let Some(inner) = name.strip_prefix("model.") else {
            unknown.push(name.clone());
            continue;
        };
        if inner == "vae_encoder_pos_enc" {
            // A buffer of the fixed sinusoid table, which ours computes: check it is that.
            let want = sinusoid_table(cfg.chunk_size + 2, cfg.hidden_dim, Device::Cpu);
            let same = t.size() == want.size()
                && (t.to_kind(Kind::Float) - &want)
                    .abs()
                    .max()
                    .double_value(&[])
                    < 1e-5;
            if !same {
                shapes.push(format!("{name} is not ACT's sinusoid table"));
            }
            continue;
        }
        let Some(ours) = translate(inner) else {
            unknown.push(name.clone());
            continue;
        };
        let t = t.to_kind(Kind::Float);
        let parts = if ours.len() == 3 {
            t.chunk(3, 0)
        } else if ours[0] == "cls_embed" {
            vec![t.view([1, 1, -1])]
        } else {
            vec![t]
        };
        for (n, part) in ours.into_iter().zip(parts) {
            match vars.get(&n) {
                None => unknown.push(format!("{name} (as {n})")),
                Some(v) if v.size() != part.size() => shapes.push(format!(
                    "{name}: {:?}, ours {n} {:?}",
                    part.size(),
                    v.size()
                )),
                Some(_) => {
                    filled.insert(n.clone());
                    copies.push((n, part));
                }
            }
        }
    }
    let optional = |n: &str| {
        !use_vae
            && [
                "cvae_encoder.",
                "cls_embed",
                "encoder_joint_proj.",
                "encoder_action_proj.",
                "latent_proj.",
            ]
            .iter()
            .any(|p| n.starts_with(p))
    };
    let missing: Vec<String> = vars
        .keys()
        .filter(|k| !filled.contains(*k) && !optional(k))
        .cloned()
        .collect();
    if !missing.is_empty() || !unknown.is_empty() || !shapes.is_empty() {
        return Err(LerobotError::Weights {
            dir: dir.to_owned(),
            missing,
            unknown,
            shapes,
        });
    }
    tch::no_grad(|| {
        for (n, part) in &copies {
            vars.get_mut(n).expect("checked above").copy_(part);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_map_to_ours() {
        let t = |n: &str| translate(n).unwrap();
        assert_eq!(
            t("backbone.layer1.0.bn1.running_mean"),
            ["backbone.layer1.0.bn1.running_mean"]
        );
        assert_eq!(
            t("encoder_img_feat_input_proj.weight"),
            ["input_proj.weight"]
        );
        assert_eq!(
            t("encoder_1d_feature_pos_embed.weight"),
            ["additional_pos_embed"]
        );
        assert_eq!(
            t("decoder.layers.0.multihead_attn.in_proj_bias"),
            [
                "decoder.layers.0.cross_attn.q.bias",
                "decoder.layers.0.cross_attn.k.bias",
                "decoder.layers.0.cross_attn.v.bias"
            ]
        );
        assert_eq!(
            t("vae_encoder.layers.3.self_attn.out_proj.weight"),
            ["cvae_encoder.layers.3.self_attn.out.weight"]
        );
        assert_eq!(
            t("encoder.layers.1.linear2.bias"),
            ["encoder.layers.1.linear2.bias"]
        );
        assert_eq!(
            t("vae_encoder_latent_output_proj.weight"),
            ["latent_proj.weight"]
        );
        assert!(translate("head.weight").is_none());
    }

    #[test]
    fn the_convention_comes_from_the_dataset_train_config_names() {
        let d = tempfile::tempdir().unwrap();
        assert_eq!(convention(d.path()), ActionConvention::NextMeasured);
        let ds = d.path().join("ds");
        std::fs::create_dir_all(ds.join("meta")).unwrap();
        std::fs::write(
            ds.join("meta/info.json"),
            r#"{"forceact": {"action": "setpoint"}}"#,
        )
        .unwrap();
        let cfg = serde_json::json!({"dataset": {"repo_id": "forceact/x", "root": ds}});
        std::fs::write(d.path().join(TRAIN_CONFIG), cfg.to_string()).unwrap();
        assert_eq!(convention(d.path()), ActionConvention::Setpoint);
    }
}
