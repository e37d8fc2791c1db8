//! What the runner needs from a policy, whether it is native ACT (trained here) or a
//! TorchScript file (trained elsewhere).
//!
//! TorchScript contract — `forward(images, qpos, force) -> actions`:
//! - `images`: float32 (B, n_cam, 3, H, W) in [0, 1], cameras in dataset order;
//! - `qpos`: float32 (B, 14), normalised with the statistics file;
//! - `force`: float32 (B, 6), normalised (a no-force policy ignores it);
//! - returns float32 (B, chunk, 14), normalised; the runner de-normalises.
//!
//! The statistics file is this crate's `stats.json` (`{"qpos": {"mean": [...], "std":
//! [...]}, "action": ..., "force": ...}`). To run original ACT, wrap the trained module
//! in a `torch.nn.Module` with this signature, `torch.jit.trace` it, and write its
//! normalisation statistics in that form (see tests/python/trace_tiny_policy.py). A
//! LeRobot ACT checkpoint needs none of that: [`load_checkpoint`] reads it as it is.

use crate::act::{Act, ActInput};
use crate::checkpoint::{CheckpointError, Loaded};
use crate::lerobot::LerobotError;
use crate::stats::NormStats;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

pub trait ChunkPolicy {
    /// Normalised inputs → normalised action chunk (B, chunk, 14), without gradients.
    fn predict(
        &self,
        images: &Tensor,
        qpos: &Tensor,
        force: &Tensor,
    ) -> Result<Tensor, tch::TchError>;
    fn stats(&self) -> &NormStats;
    fn device(&self) -> Device;
}

/// ACT trained by `policy train`.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Lerobot(#[from] Box<LerobotError>),
}

/// What `--checkpoint DIR` runs: a LeRobot ACT checkpoint when `dir` is (or holds, as
/// `pretrained_model/`) one, else a `policy train` folder's best/ checkpoint, or its last
/// with `last`. Returns the folder loaded from.
pub fn load_checkpoint(
    dir: &Path,
    last: bool,
    device: Device,
) -> Result<(PathBuf, Loaded), LoadError> {
    match crate::lerobot::find(dir) {
        Some(lr) => {
            let l = crate::lerobot::load(&lr, device).map_err(Box::new)?;
            Ok((lr, l))
        }
        None => {
            let dir = crate::checkpoint::pick(dir, last);
            let l = crate::checkpoint::load(&dir, device)?;
            Ok((dir, l))
        }
    }
}

/// One query as the runner makes it: the raw joints and wrench normalised by the
/// policy's statistics, `images` (1, cams, 3, H, W) in [0, 1], the chunk denormalised
/// out: `chunk × 14` joint goals, row-major.
pub fn predict_goals(
    policy: &dyn ChunkPolicy,
    images: &Tensor,
    qpos: &[f32; 14],
    force: &[f32; 6],
) -> Result<Vec<f32>, tch::TchError> {
    let (stats, dev) = (policy.stats(), policy.device());
    let mut q = *qpos;
    stats.qpos.normalize(&mut q);
    let mut f = *force;
    stats.force.normalize(&mut f);
    let out = policy.predict(
        &images.to_device(dev),
        &Tensor::from_slice(&q).view([1, 14]).to_device(dev),
        &Tensor::from_slice(&f).view([1, 6]).to_device(dev),
    )?;
    let mut a: Vec<f32> = out
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .flatten(0, -1)
        .try_into()?;
    for row in a.chunks_exact_mut(14) {
        stats.action_out(row, qpos);
    }
    Ok(a)
}

pub struct NativePolicy {
    pub act: Act,
    pub stats: NormStats,
    pub vs: tch::nn::VarStore,
}

impl ChunkPolicy for NativePolicy {
    fn predict(
        &self,
        images: &Tensor,
        qpos: &Tensor,
        force: &Tensor,
    ) -> Result<Tensor, tch::TchError> {
        let use_force = self.act.config().use_force;
        Ok(tch::no_grad(|| {
            self.act
                .forward(
                    &ActInput {
                        images,
                        qpos,
                        force: use_force.then_some(force),
                    },
                    None,
                    false,
                )
                .actions
        }))
    }

    fn stats(&self) -> &NormStats {
        &self.stats
    }

    fn device(&self) -> Device {
        self.vs.device()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error("TorchScript model {path}: {source}; is it a file saved with torch.jit.save?")]
    Load {
        path: PathBuf,
        #[source]
        source: tch::TchError,
    },
    #[error("statistics {path}: {why}; it must hold qpos/action/force mean and std (see policy::model docs)")]
    Stats { path: PathBuf, why: String },
}

/// A policy from a TorchScript file and its statistics.
pub struct ScriptedPolicy {
    module: tch::CModule,
    stats: NormStats,
    device: Device,
}

impl ScriptedPolicy {
    pub fn load(model: &Path, stats: &Path, device: Device) -> Result<Self, ScriptError> {
        let mut module =
            tch::CModule::load_on_device(model, device).map_err(|source| ScriptError::Load {
                path: model.to_owned(),
                source,
            })?;
        module.set_eval();
        let text = std::fs::read(stats).map_err(|e| ScriptError::Stats {
            path: stats.to_owned(),
            why: e.to_string(),
        })?;
        let stats_v: NormStats = serde_json::from_slice(&text).map_err(|e| ScriptError::Stats {
            path: stats.to_owned(),
            why: e.to_string(),
        })?;
        let dims = [
            (stats_v.qpos.mean.len(), stats_v.qpos.std.len(), 14),
            (stats_v.action.mean.len(), stats_v.action.std.len(), 14),
            (stats_v.force.mean.len(), stats_v.force.std.len(), 6),
        ];
        if dims.iter().any(|&(m, s, want)| m != want || s != want) {
            return Err(ScriptError::Stats {
                path: stats.to_owned(),
                why: "wrong lengths (qpos and action need 14, force 6)".into(),
            });
        }
        Ok(ScriptedPolicy {
            module,
            stats: stats_v,
            device,
        })
    }
}

impl ChunkPolicy for ScriptedPolicy {
    fn predict(
        &self,
        images: &Tensor,
        qpos: &Tensor,
        force: &Tensor,
    ) -> Result<Tensor, tch::TchError> {
        let out = tch::no_grad(|| {
            self.module.forward_ts(&[
                images.to_kind(Kind::Float),
                qpos.to_kind(Kind::Float),
                force.to_kind(Kind::Float),
            ])
        })?;
        let s = out.size();
        if s.len() != 3 || s[0] != qpos.size()[0] || s[2] != 14 {
            return Err(tch::TchError::Shape(format!(
                "TorchScript output has shape {s:?}, the contract is (B, chunk, 14)"
            )));
        }
        Ok(out)
    }

    fn stats(&self) -> &NormStats {
        &self.stats
    }

    fn device(&self) -> Device {
        self.device
    }
}
