//! `policy train`: ACT on an ACT HDF5 dataset, with or without the force token.
//!
//! Every validation reports three numbers on the same fixed validation picks: the
//! training loss with z from the posterior, the L1 at z = 0 (what the runner does), and
//! the L1 of copying the current joints into the whole chunk (the trivial predictor a
//! policy must beat). The checkpoint with the lowest z = 0 L1 is kept in `best/`.

use crate::act::{act_loss, Act, ActInput};
use crate::checkpoint::{self, LossPoint, TrainState};
use crate::config::{ActConfig, BackboneNorm};
use crate::dataset::{copy_current_l1, make_batch, ActDataset, Batch};
use crate::stats::NormStats;
use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tch::{nn, nn::OptimizerConfig, Device};

/// What to train and where to put it.
pub struct TrainOptions {
    pub data: PathBuf,
    pub cameras: Vec<String>,
    pub out: PathBuf,
    pub config: ActConfig,
    pub steps: u64,
    pub seed: u64,
    pub device: Device,
    /// Validation loss and a checkpoint every this many steps (and at the end).
    pub eval_every: u64,
    pub val_batches: usize,
    /// Continue from the checkpoint in `out` (weights, step, history). AdamW's moment
    /// estimates are not part of a checkpoint and restart from zero.
    pub resume: bool,
    pub progress: bool,
    /// A torchvision ResNet-18 trunk as safetensors (scripts/convert-resnet18.py) to
    /// start the backbone from; needs `backbone_norm = "frozen_batch"`. Ignored on
    /// resume (the checkpoint's weights are loaded instead).
    pub pretrained: Option<PathBuf>,
}

/// Splits episodes 80/20 (at least one of each when there are two or more) with a
/// seeded shuffle, as ACT's `train_ratio = 0.8`.
pub fn split(n: usize, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_5EED);
    for i in (1..n).rev() {
        idx.swap(i, rng.random_range(0..=i));
    }
    if n < 2 {
        return (idx.clone(), idx);
    }
    let n_val = ((n as f64 * 0.2).round() as usize).clamp(1, n - 1);
    let val = idx.split_off(n - n_val);
    (idx, val)
}

/// `n` (episode, start step) pairs drawn uniformly from `episodes`, as ACT samples.
pub fn picks(
    ds: &ActDataset,
    episodes: &[usize],
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(usize, usize)> {
    (0..n)
        .map(|_| {
            let e = episodes[rng.random_range(0..episodes.len())];
            (e, rng.random_range(0..ds.episodes[e].len))
        })
        .collect()
}

/// The training loss (L1 + w·KL, z from the posterior) and its L1 on `b`; `train`
/// switches dropout on.
pub fn loss_of(act: &Act, b: &Batch, cfg: &ActConfig, train: bool) -> (tch::Tensor, tch::Tensor) {
    let input = ActInput {
        images: &b.images,
        qpos: &b.qpos,
        force: cfg.use_force.then_some(&b.force),
    };
    let out = act.forward(&input, Some((&b.actions, &b.is_pad)), train);
    let (total, l1, _) = act_loss(&out, &b.actions, &b.is_pad, cfg.kl_weight);
    (total, l1)
}

/// `policy train`'s optimiser: AdamW with the config's weight decay, `lr` for group 0
/// and `lr_backbone` for the backbone's group 1 (see `Act::new`).
pub fn optimizer(vs: &nn::VarStore, cfg: &ActConfig) -> Result<nn::Optimizer> {
    let mut opt = nn::AdamW {
        wd: cfg.weight_decay,
        ..Default::default()
    }
    .build(vs, cfg.lr)?;
    opt.set_lr_group(1, cfg.lr_backbone);
    Ok(opt)
}

/// One training step on `batch` (dropout on, z sampled from the posterior, L1 + KL,
/// backward, AdamW): returns (total loss, L1) before the update. What `train` runs per
/// step, and what policy/benches/train_step.rs times.
pub fn step(
    act: &Act,
    opt: &mut nn::Optimizer,
    batch: &Batch,
    cfg: &ActConfig,
) -> (tch::Tensor, tch::Tensor) {
    let (loss, l1) = loss_of(act, batch, cfg, true);
    opt.backward_step(&loss);
    (loss, l1)
}

/// Trains and writes checkpoints into `opts.out`; returns the final state.
pub fn train(opts: &TrainOptions) -> Result<TrainState> {
    let ds = ActDataset::open(&opts.data, &opts.cameras)?;
    // The state and action width is the dataset's (`host build --arms`), not the preset's.
    let cfg = &ActConfig {
        state_dim: ds.arms.dim() as i64,
        ..opts.config.clone()
    };
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("model config")?;
    let (train_eps, val_eps) = split(ds.episodes.len(), opts.seed);
    tracing::info!(
        episodes = ds.episodes.len(),
        train = train_eps.len(),
        val = val_eps.len(),
        force = cfg.use_force,
        arms = ds.arms.as_str(),
        "dataset {}",
        opts.data.display()
    );

    if opts.pretrained.is_some() && cfg.backbone_norm != BackboneNorm::FrozenBatch {
        anyhow::bail!(
            "--pretrained needs backbone_norm = \"frozen_batch\" (the ImageNet statistics \
             live in the batch norms); the config says {:?}",
            cfg.backbone_norm
        );
    }

    tch::manual_seed(opts.seed as i64);
    let mut vs = nn::VarStore::new(opts.device);
    let act = Act::new(&vs.root(), cfg).map_err(anyhow::Error::msg)?;
    match (&opts.pretrained, opts.resume) {
        (Some(p), false) => {
            let n = crate::act::load_pretrained(&vs, p)?;
            tracing::info!(tensors = n, "backbone from {}", p.display());
        }
        (Some(p), true) => tracing::warn!(
            "resuming: {} not loaded, the checkpoint's backbone is",
            p.display()
        ),
        (None, _) => {}
    }
    let (stats, mut state) = if opts.resume {
        let loaded = checkpoint::load(&opts.out, Device::Cpu)
            .with_context(|| format!("resuming from {}", opts.out.display()))?;
        if &loaded.config != cfg {
            let only_norm = ActConfig {
                backbone_norm: cfg.backbone_norm,
                ..loaded.config.clone()
            } == *cfg;
            let hint = if only_norm {
                format!(
                    " (it differs in backbone_norm only: the checkpoint has {:?}; a config \
                     file with backbone_norm = \"{}\" resumes it)",
                    loaded.config.backbone_norm,
                    match loaded.config.backbone_norm {
                        BackboneNorm::Group => "group",
                        BackboneNorm::FrozenBatch => "frozen_batch",
                    }
                )
            } else {
                String::new()
            };
            anyhow::bail!(
                "{}: its config differs from this run's; resume with the same preset/config{hint}",
                opts.out.display()
            );
        }
        if loaded.stats.arms != ds.arms {
            anyhow::bail!(
                "{}: trained on arms {}, the dataset holds {}; resume on the same dataset",
                opts.out.display(),
                loaded.stats.arms.as_str(),
                ds.arms.as_str()
            );
        }
        vs.load(opts.out.join(checkpoint::WEIGHTS))?;
        let state = loaded.state.context("checkpoint has no train_state.json")?;
        (loaded.stats, state)
    } else {
        // A best/ left by an earlier run in this folder would outlive this run's.
        let stale = opts.out.join(checkpoint::BEST);
        if stale.exists() {
            std::fs::remove_dir_all(&stale)
                .with_context(|| format!("removing the earlier run's {}", stale.display()))?;
        }
        (
            ds.stats(cfg.action_frame, cfg.chunk_size as usize),
            TrainState {
                step: 0,
                seed: opts.seed,
                dataset: opts.data.clone(),
                cameras: opts.cameras.clone(),
                history: Vec::new(),
            },
        )
    };
    // Deterministic continuation: the sampler's stream depends on seed and step only.
    tch::manual_seed((opts.seed ^ state.step.wrapping_mul(0x9E37_79B9)) as i64);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ state.step.wrapping_mul(0x9E37_79B9));
    let mut opt = optimizer(&vs, cfg)?;

    // A fixed validation set, the same at every evaluation.
    let mut vrng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x7A11);
    let val_sets: Vec<Vec<(usize, usize)>> = (0..opts.val_batches)
        .map(|_| picks(&ds, &val_eps, cfg.batch_size as usize, &mut vrng))
        .collect();
    let hw = (cfg.image_height, cfg.image_width);
    let chunk = cfg.chunk_size as usize;
    // The trivial predictor's score depends on the data only: computed once.
    let baseline = (!val_sets.is_empty()).then(|| {
        val_sets
            .iter()
            .map(|p| copy_current_l1(&ds, p, chunk, &stats))
            .sum::<f64>()
            / val_sets.len() as f64
    });
    let mut best = state.best().and_then(|p| p.val_l1_z0);

    let bar = progress_bar(opts, state.step);
    let mut acc = (0.0, 0.0, 0u64);
    while state.step < opts.steps {
        let p = picks(&ds, &train_eps, cfg.batch_size as usize, &mut rng);
        let mut batch = make_batch(&ds, &p, chunk, hw, &stats, opts.device)?;
        if cfg.image_shift > 0 {
            batch.images = crate::augment::random_shift(&batch.images, cfg.image_shift, &mut rng);
        }
        if cfg.use_force && cfg.force_scale != [1.0, 1.0] {
            batch.force = crate::augment::random_force_scale(
                &batch.force,
                &stats.force,
                cfg.force_scale,
                &mut rng,
            );
        }
        let (loss, l1) = step(&act, &mut opt, &batch, cfg);
        state.step += 1;
        acc.0 += loss.double_value(&[]);
        acc.1 += l1.double_value(&[]);
        acc.2 += 1;
        if let Some(b) = &bar {
            b.set_position(state.step);
            b.set_message(format!("loss {:.4}", acc.0 / acc.2 as f64));
        }
        if state.step % opts.eval_every == 0 || state.step == opts.steps {
            let val = validate(&act, &ds, &val_sets, cfg, &stats, opts.device)?;
            let point = LossPoint {
                step: state.step,
                train_loss: acc.0 / acc.2 as f64,
                train_l1: acc.1 / acc.2 as f64,
                val_loss: val.map(|v| v.0),
                val_l1_z0: val.map(|v| v.1),
                baseline_l1: baseline,
            };
            let line = progress_line(&point);
            match &bar {
                Some(b) => b.suspend(|| tracing::info!("{line}")),
                None => tracing::info!("{line}"),
            }
            state.history.push(point);
            acc = (0.0, 0.0, 0);
            checkpoint::save(&opts.out, &vs, cfg, &stats, &state)?;
            // Strictly lower: among equals the earliest step stays the best.
            if let Some(z0) = val.map(|v| v.1).filter(|v| v.is_finite()) {
                if best.is_none_or(|b| z0 < b) {
                    best = Some(z0);
                    checkpoint::save(&opts.out.join(checkpoint::BEST), &vs, cfg, &stats, &state)?;
                }
            }
            // A figure that cannot be drawn (no font) must not stop a training run.
            if let Err(e) = crate::plot::loss_curve(&opts.out.join("loss.svg"), &state.history) {
                tracing::warn!("loss curve not drawn: {e:#}");
            }
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    Ok(state)
}

/// One validation line: the three numbers side by side, and how far z = 0 is from
/// the trivial predictor.
fn progress_line(p: &LossPoint) -> String {
    let f = |v: Option<f64>| v.map_or_else(|| "n/a".into(), |v| format!("{v:.4}"));
    format!(
        "step {}: train loss {:.4}; validation loss {} (posterior z), L1 at z = 0 {}, \
         copy-current-joints L1 {}",
        p.step,
        p.train_loss,
        f(p.val_loss),
        f(p.val_l1_z0),
        f(p.baseline_l1)
    )
}

/// Validation on `sets`: (L1 + w·KL with z from the posterior, L1 at z = 0), each the
/// mean over the batches; `None` without validation batches.
fn validate(
    act: &Act,
    ds: &ActDataset,
    sets: &[Vec<(usize, usize)>],
    cfg: &ActConfig,
    stats: &NormStats,
    device: Device,
) -> Result<Option<(f64, f64)>> {
    if sets.is_empty() {
        return Ok(None);
    }
    let mut sum = 0.0;
    let mut sum_z0 = 0.0;
    for p in sets {
        let b = make_batch(
            ds,
            p,
            cfg.chunk_size as usize,
            (cfg.image_height, cfg.image_width),
            stats,
            device,
        )?;
        sum += tch::no_grad(|| loss_of(act, &b, cfg, false).0.double_value(&[]));
        // z = 0 draws no random numbers, so the training stream is as without it.
        sum_z0 += tch::no_grad(|| {
            let input = ActInput {
                images: &b.images,
                qpos: &b.qpos,
                force: cfg.use_force.then_some(&b.force),
            };
            let out = act.forward(&input, None, false);
            act_loss(&out, &b.actions, &b.is_pad, cfg.kl_weight)
                .1
                .double_value(&[])
        });
    }
    let n = sets.len() as f64;
    Ok(Some((sum / n, sum_z0 / n)))
}

fn progress_bar(opts: &TrainOptions, at: u64) -> Option<indicatif::ProgressBar> {
    opts.progress.then(|| {
        let b = indicatif::ProgressBar::new(opts.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {pos}/{len} steps {msg} (eta {eta})",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b.set_position(at);
        b
    })
}

/// Where `policy train` puts a run when no --out is given.
pub fn default_out(data: &Path, use_force: bool) -> PathBuf {
    let name = if use_force {
        "act-force"
    } else {
        "act-noforce"
    };
    data.with_file_name(format!(
        "{}-{name}",
        data.file_name()
            .and_then(|s| s.to_str())
            .unwrap_or("dataset")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_seeded_and_disjoint() {
        let (t, v) = split(10, 3);
        assert_eq!((t.len(), v.len()), (8, 2));
        assert_eq!(split(10, 3), (t.clone(), v.clone()));
        let mut all: Vec<usize> = t.iter().chain(&v).copied().collect();
        all.sort();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        assert_eq!(split(2, 1).1.len(), 1);
        assert_eq!(split(1, 1), (vec![0], vec![0]));
    }
}
