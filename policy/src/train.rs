//! `policy train`: ACT on an ACT HDF5 dataset, with or without the force token.

use crate::act::{act_loss, Act, ActInput};
use crate::checkpoint::{self, LossPoint, TrainState};
use crate::config::ActConfig;
use crate::dataset::{make_batch, ActDataset, Batch};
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

fn picks(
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

fn loss_of(act: &Act, b: &Batch, cfg: &ActConfig, train: bool) -> (tch::Tensor, tch::Tensor) {
    let input = ActInput {
        images: &b.images,
        qpos: &b.qpos,
        force: cfg.use_force.then_some(&b.force),
    };
    let out = act.forward(&input, Some((&b.actions, &b.is_pad)), train);
    let (total, l1, _) = act_loss(&out, &b.actions, &b.is_pad, cfg.kl_weight);
    (total, l1)
}

/// Trains and writes checkpoints into `opts.out`; returns the final state.
pub fn train(opts: &TrainOptions) -> Result<TrainState> {
    let cfg = &opts.config;
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("model config")?;
    let ds = ActDataset::open(&opts.data, &opts.cameras)?;
    let (train_eps, val_eps) = split(ds.episodes.len(), opts.seed);
    tracing::info!(
        episodes = ds.episodes.len(),
        train = train_eps.len(),
        val = val_eps.len(),
        force = cfg.use_force,
        "dataset {}",
        opts.data.display()
    );

    tch::manual_seed(opts.seed as i64);
    let mut vs = nn::VarStore::new(opts.device);
    let act = Act::new(&vs.root(), cfg).map_err(anyhow::Error::msg)?;
    let (stats, mut state) = if opts.resume {
        let loaded = checkpoint::load(&opts.out, Device::Cpu)
            .with_context(|| format!("resuming from {}", opts.out.display()))?;
        anyhow::ensure!(
            &loaded.config == cfg,
            "{}: its config differs from this run's; resume with the same preset/config",
            opts.out.display()
        );
        vs.load(opts.out.join(checkpoint::WEIGHTS))?;
        let state = loaded.state.context("checkpoint has no train_state.json")?;
        (loaded.stats, state)
    } else {
        (
            ds.stats(),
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
    let mut opt = nn::AdamW {
        wd: cfg.weight_decay,
        ..Default::default()
    }
    .build(&vs, cfg.lr)?;
    opt.set_lr_group(1, cfg.lr_backbone);

    // A fixed validation set, the same at every evaluation.
    let mut vrng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x7A11);
    let val_sets: Vec<Vec<(usize, usize)>> = (0..opts.val_batches)
        .map(|_| picks(&ds, &val_eps, cfg.batch_size as usize, &mut vrng))
        .collect();
    let hw = (cfg.image_height, cfg.image_width);
    let chunk = cfg.chunk_size as usize;

    let bar = progress_bar(opts, state.step);
    let mut acc = (0.0, 0.0, 0u64);
    while state.step < opts.steps {
        let p = picks(&ds, &train_eps, cfg.batch_size as usize, &mut rng);
        let batch = make_batch(&ds, &p, chunk, hw, &stats, opts.device)?;
        let (loss, l1) = loss_of(&act, &batch, cfg, true);
        opt.backward_step(&loss);
        state.step += 1;
        acc.0 += loss.double_value(&[]);
        acc.1 += l1.double_value(&[]);
        acc.2 += 1;
        if let Some(b) = &bar {
            b.set_position(state.step);
            b.set_message(format!("loss {:.4}", acc.0 / acc.2 as f64));
        }
        if state.step % opts.eval_every == 0 || state.step == opts.steps {
            let val_loss = validate(&act, &ds, &val_sets, cfg, &stats, opts.device)?;
            state.history.push(LossPoint {
                step: state.step,
                train_loss: acc.0 / acc.2 as f64,
                train_l1: acc.1 / acc.2 as f64,
                val_loss,
            });
            acc = (0.0, 0.0, 0);
            checkpoint::save(&opts.out, &vs, cfg, &stats, &state)?;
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

fn validate(
    act: &Act,
    ds: &ActDataset,
    sets: &[Vec<(usize, usize)>],
    cfg: &ActConfig,
    stats: &NormStats,
    device: Device,
) -> Result<Option<f64>> {
    if sets.is_empty() {
        return Ok(None);
    }
    let mut sum = 0.0;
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
    }
    Ok(Some(sum / sets.len() as f64))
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
