//! What the runner needs from a policy, whether it is native ACT (trained here) or a
//! TorchScript file (trained elsewhere).
//!
//! TorchScript contract — `forward(images, qpos, force) -> actions`:
//! - `images`: float32 (B, n_cam, 3, H, W) in [0, 1], cameras in dataset order;
//! - `qpos`: float32 (B, S), normalised with the statistics file; S = 14 (both arms) or
//!   7 (one arm: the statistics' `arms`, `host build --arms`);
//! - `force`: float32 (B, 6), normalised (a no-force policy ignores it);
//! - returns float32 (B, chunk, S), normalised; the runner de-normalises.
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
use schemas::preprocess::QPOS_DIM;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

pub trait ChunkPolicy {
    /// Normalised inputs → normalised action chunk (B, chunk, S), without gradients (S:
    /// `stats().arms.dim()`).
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

/// One query as the runner makes it: the raw joints of both arms (`qpos`, PSM1 then
/// PSM2) and the wrench, of which the policy sees its statistics' `arms`, normalised;
/// `images` (1, cams, 3, H, W) in [0, 1]; the chunk denormalised out as `chunk × 14`
/// joint goals, row-major. An arm the policy does not drive gets its current joints (a
/// goal to stay), which the runner does not send.
pub fn predict_goals(
    policy: &dyn ChunkPolicy,
    images: &Tensor,
    qpos: &[f32; QPOS_DIM],
    force: &[f32; 6],
) -> Result<Vec<f32>, tch::TchError> {
    let (stats, dev) = (policy.stats(), policy.device());
    let cols = stats.arms.columns();
    let mut q = qpos[cols.clone()].to_vec();
    stats.qpos.normalize(&mut q);
    let mut f = *force;
    stats.force.normalize(&mut f);
    let out = policy.predict(
        &images.to_device(dev),
        &Tensor::from_slice(&q)
            .view([1, q.len() as i64])
            .to_device(dev),
        &Tensor::from_slice(&f).view([1, 6]).to_device(dev),
    )?;
    let mut a: Vec<f32> = out
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .flatten(0, -1)
        .try_into()?;
    if !a.len().is_multiple_of(cols.len()) {
        return Err(tch::TchError::Shape(format!(
            "the policy answered {} values, not rows of {} joint goals",
            a.len(),
            cols.len()
        )));
    }
    let mut goals = Vec::with_capacity(a.len() / cols.len() * QPOS_DIM);
    for row in a.chunks_exact_mut(cols.len()) {
        stats.action_out(row, &qpos[cols.clone()]);
        let mut full = *qpos;
        full[cols.clone()].copy_from_slice(row);
        goals.extend_from_slice(&full);
    }
    Ok(goals)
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
        stats_v.check().map_err(|why| ScriptError::Stats {
            path: stats.to_owned(),
            why,
        })?;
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
        let joints = self.stats.arms.dim() as i64;
        if s.len() != 3 || s[0] != qpos.size()[0] || s[2] != joints {
            return Err(tch::TchError::Shape(format!(
                "TorchScript output has shape {s:?}, the contract is (B, chunk, {joints})"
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
