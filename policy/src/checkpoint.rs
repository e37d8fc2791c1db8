//! A checkpoint is one folder: `model.safetensors` (weights), `config.toml` (the model
//! and its training), `stats.json` (normalisation) and `train_state.json` (progress
//! and loss history, for resuming and plotting).
//!
//! A training run's folder holds the last checkpoint and, in `best/`, a checkpoint of
//! the step with the lowest validation L1 at z = 0 (the latent inference uses).
//! [`pick`] chooses between them: the best one unless the last is asked for.

use crate::act::Act;
use crate::config::ActConfig;
use crate::stats::NormStats;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::{nn, Device};

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "config.toml";
pub const STATS: &str = "stats.json";
pub const STATE: &str = "train_state.json";
/// The sub-folder with the best checkpoint of a run.
pub const BEST: &str = "best";

/// One point of the loss history. The fields after `val_loss` are newer than some
/// train_state.json files, hence their defaults (`None`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    pub step: u64,
    /// Mean since the previous point, L1 + kl_weight · KL (z from the posterior).
    pub train_loss: f64,
    pub train_l1: f64,
    /// Validation L1 + kl_weight · KL with z from the posterior (the training loss).
    pub val_loss: Option<f64>,
    /// Validation L1 with z = 0, the condition the policy runs under.
    #[serde(default)]
    pub val_l1_z0: Option<f64>,
    /// Validation L1 of copying the current joints into every action (a property of
    /// the validation set: the same at every point).
    #[serde(default)]
    pub baseline_l1: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub step: u64,
    pub seed: u64,
    pub dataset: PathBuf,
    pub cameras: Vec<String>,
    pub history: Vec<LossPoint>,
}

impl TrainState {
    /// The point with the lowest z = 0 validation L1 (the earliest of equals): the step
    /// `best/` holds. `None` before the first validation, or for a history written
    /// before z = 0 was measured.
    pub fn best(&self) -> Option<&LossPoint> {
        self.history
            .iter()
            .filter(|p| p.val_l1_z0.is_some_and(f64::is_finite))
            .fold(None, |b: Option<&LossPoint>, p| match b {
                Some(b) if b.val_l1_z0 <= p.val_l1_z0 => Some(b),
                _ => Some(p),
            })
    }
}

/// The checkpoint to run from a `policy train` folder: its `best/` when there is one
/// and `last` is false, else the folder itself (the last step; also what a folder from
/// before `best/` existed, or `best/` itself, holds).
pub fn pick(dir: &Path, last: bool) -> PathBuf {
    let best = dir.join(BEST);
    if !last && best.join(CONFIG).is_file() {
        best
    } else {
        dir.to_owned()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {dir}: {what}: {source}")]
    Io {
        dir: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {dir}: {what} is malformed: {why}")]
    Parse {
        dir: PathBuf,
        what: &'static str,
        why: String,
    },
    #[error("checkpoint {dir}: weights do not fit the config: {source}")]
    Weights {
        dir: PathBuf,
        #[source]
        source: tch::TchError,
    },
    #[error("checkpoint {dir}: config: {0}", dir = .1.display())]
    Config(String, PathBuf),
}

fn io<'a>(
    dir: &'a Path,
    what: &'static str,
) -> impl FnOnce(std::io::Error) -> CheckpointError + 'a {
    move |source| CheckpointError::Io {
        dir: dir.to_owned(),
        what,
        source,
    }
}

/// Writes a file atomically (tmp + rename) so a crash never leaves half a checkpoint.
fn write_atomic(dir: &Path, name: &'static str, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes).map_err(io(dir, name))?;
    std::fs::rename(&tmp, dir.join(name)).map_err(io(dir, name))
}

pub fn save(
    dir: &Path,
    vs: &nn::VarStore,
    cfg: &ActConfig,
    stats: &NormStats,
    state: &TrainState,
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io(dir, "create folder"))?;
    let tmp = dir.join(format!(".{WEIGHTS}.tmp.safetensors"));
    vs.save(&tmp).map_err(|source| CheckpointError::Weights {
        dir: dir.to_owned(),
        source,
    })?;
    std::fs::rename(&tmp, dir.join(WEIGHTS)).map_err(io(dir, WEIGHTS))?;
    let cfg_text = toml::to_string(cfg).expect("config serialises");
    write_atomic(dir, CONFIG, cfg_text.as_bytes())?;
    write_atomic(
        dir,
        STATS,
        &serde_json::to_vec_pretty(stats).expect("stats serialise"),
    )?;
    write_atomic(
        dir,
        STATE,
        &serde_json::to_vec_pretty(state).expect("state serialises"),
    )
}

/// A loaded policy: the model on `device`, its config and statistics.
pub struct Loaded {
    pub vs: nn::VarStore,
    pub act: Act,
    pub config: ActConfig,
    pub stats: NormStats,
    pub state: Option<TrainState>,
}

pub fn load(dir: &Path, device: Device) -> Result<Loaded, CheckpointError> {
    let parse = |what: &'static str, why: String| CheckpointError::Parse {
        dir: dir.to_owned(),
        what,
        why,
    };
    let text = std::fs::read_to_string(dir.join(CONFIG)).map_err(io(dir, CONFIG))?;
    let config: ActConfig = toml::from_str(&text).map_err(|e| parse(CONFIG, e.to_string()))?;
    let stats: NormStats =
        serde_json::from_slice(&std::fs::read(dir.join(STATS)).map_err(io(dir, STATS))?)
            .map_err(|e| parse(STATS, e.to_string()))?;
    stats.check().map_err(|e| parse(STATS, e))?;
    if stats.arms.dim() as i64 != config.state_dim {
        return Err(parse(
            STATS,
            format!(
                "arms {} are {} joints, the config's state_dim is {}",
                stats.arms.as_str(),
                stats.arms.dim(),
                config.state_dim
            ),
        ));
    }
    let state = match std::fs::read(dir.join(STATE)) {
        Ok(b) => Some(serde_json::from_slice(&b).map_err(|e| parse(STATE, e.to_string()))?),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(io(dir, STATE)(e)),
    };
    let mut vs = nn::VarStore::new(device);
    let act =
        Act::new(&vs.root(), &config).map_err(|e| CheckpointError::Config(e, dir.to_owned()))?;
    vs.load(dir.join(WEIGHTS))
        .map_err(|source| CheckpointError::Weights {
            dir: dir.to_owned(),
            source,
        })?;
    Ok(Loaded {
        vs,
        act,
        config,
        stats,
        state,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_old_history_loads_and_has_no_best() {
        let old = r#"{"step": 4, "seed": 1, "dataset": "d", "cameras": ["left"],
            "history": [{"step": 4, "train_loss": 0.5, "train_l1": 0.2, "val_loss": 0.4}]}"#;
        let s: TrainState = serde_json::from_str(old).unwrap();
        assert_eq!(s.history[0].val_l1_z0, None);
        assert_eq!(s.history[0].baseline_l1, None);
        assert!(s.best().is_none());
        let at = |step, z0| LossPoint {
            step,
            val_l1_z0: Some(z0),
            ..s.history[0].clone()
        };
        let s = TrainState {
            history: vec![at(2, 0.3), at(4, 0.1), at(6, 0.1), at(8, f64::NAN)],
            ..s
        };
        assert_eq!(s.best().unwrap().step, 4);
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(pick(dir.path(), false), dir.path());
    }
}
