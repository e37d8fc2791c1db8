//! Normalisation statistics: per-dimension mean and standard deviation of the joints,
//! the actions and the wrench over a whole dataset (as ACT: unbiased std, clipped
//! below at 1e-2), saved beside the weights so the runner normalises exactly as the
//! training did.

use schemas::preprocess::{Arms, WRENCH_DIM};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl MeanStd {
    /// Statistics of `rows` (each `dim` long, concatenated).
    pub fn of(rows: &[f32], dim: usize) -> Self {
        Self::of_values(dim, || rows.iter().copied())
    }

    /// As [`MeanStd::of`] over the rows `values()` yields (concatenated), in two passes
    /// so that derived rows (offsets over every chunk) need not be held.
    pub fn of_values<I: Iterator<Item = f32>>(dim: usize, values: impl Fn() -> I) -> Self {
        let mut mean = vec![0f64; dim];
        let mut n_values = 0usize;
        for (i, v) in values().enumerate() {
            mean[i % dim] += v as f64;
            n_values += 1;
        }
        let n = n_values / dim;
        mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
        let mut var = vec![0f64; dim];
        for (i, v) in values().enumerate() {
            var[i % dim] += (v as f64 - mean[i % dim]).powi(2);
        }
        let std = var
            .iter()
            .map(|s| ((s / (n.saturating_sub(1)).max(1) as f64).sqrt()).max(1e-2) as f32)
            .collect();
        MeanStd {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    pub fn normalize(&self, v: &mut [f32]) {
        for ((x, m), s) in v.iter_mut().zip(&self.mean).zip(&self.std) {
            *x = (*x - m) / s;
        }
    }

    pub fn denormalize(&self, v: &mut [f32]) {
        for ((x, m), s) in v.iter_mut().zip(&self.mean).zip(&self.std) {
            *x = *x * s + m;
        }
    }
}

/// What an action row of the model's chunk is before normalisation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionFrame {
    /// The joint goal itself (ACT, the paper).
    #[default]
    Absolute,
    /// The joint goal minus the joints of the observation the chunk was predicted from.
    /// Normalised by the statistics of these offsets, a slow motion (the expert's
    /// 2–4 mm/s descent onto the flap) is several standard deviations of signal; as
    /// absolute goals it is a few hundredths of one, below what a small model resolves.
    Relative,
}

/// Everything the model's inputs and outputs are normalised with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub qpos: MeanStd,
    /// Of the action rows in `action_frame`.
    pub action: MeanStd,
    pub force: MeanStd,
    /// Missing in statistics written before it existed: absolute, which they were.
    #[serde(default)]
    pub action_frame: ActionFrame,
    /// What the dataset's action was (`host build --action`): the runner sends either as
    /// servo_jp joint goals, and says which in its record. Missing in statistics written
    /// before it existed: next-measured, which those datasets were.
    #[serde(default)]
    pub convention: schemas::preprocess::ActionConvention,
    /// Which arms the state and action hold (`host build --arms`): the runner feeds the
    /// model these arms' joints and commands only them. Missing in statistics written
    /// before it existed: both, which those datasets were.
    #[serde(default)]
    pub arms: Arms,
}

impl NormStats {
    /// Statistics that leave every value as it is (mean 0, std 1; absolute actions): for
    /// checkpoints of random models in tests and benchmarks.
    pub fn identity(arms: Arms) -> Self {
        let ms = |n: usize| MeanStd {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        };
        NormStats {
            qpos: ms(arms.dim()),
            action: ms(arms.dim()),
            force: ms(WRENCH_DIM),
            action_frame: ActionFrame::Absolute,
            convention: Default::default(),
            arms,
        }
    }

    /// Whether every length agrees with `arms` (7 or 14 joints) and the 6-axis wrench:
    /// a statistics file from elsewhere may not.
    pub fn check(&self) -> Result<(), String> {
        let n = self.arms.dim();
        let dims = [
            ("qpos", &self.qpos, n),
            ("action", &self.action, n),
            ("force", &self.force, WRENCH_DIM),
        ];
        for (name, ms, want) in dims {
            if ms.mean.len() != want || ms.std.len() != want {
                return Err(format!(
                    "{name} statistics have {} means and {} stds; arms {} need {want}",
                    ms.mean.len(),
                    ms.std.len(),
                    self.arms.as_str()
                ));
            }
        }
        Ok(())
    }

    /// A joint goal (`row`, raw) into the model's normalised action space, for a chunk
    /// predicted from the joints `qpos` (raw).
    pub fn action_in(&self, row: &mut [f32], qpos: &[f32]) {
        if self.action_frame == ActionFrame::Relative {
            row.iter_mut().zip(qpos).for_each(|(a, q)| *a -= q);
        }
        self.action.normalize(row);
    }

    /// The inverse of [`NormStats::action_in`]: a model output row back to a joint goal.
    pub fn action_out(&self, row: &mut [f32], qpos: &[f32]) {
        self.action.denormalize(row);
        if self.action_frame == ActionFrame::Relative {
            row.iter_mut().zip(qpos).for_each(|(a, q)| *a += q);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unbiased_std_with_act_floor() {
        // Column 0: 1, 2, 3 → mean 2, unbiased std 1. Column 1 is constant → std
        // clipped to 1e-2.
        let s = MeanStd::of(&[1.0, 5.0, 2.0, 5.0, 3.0, 5.0], 2);
        assert_eq!(s.mean, vec![2.0, 5.0]);
        assert!((s.std[0] - 1.0).abs() < 1e-7);
        assert_eq!(s.std[1], 1e-2);
        let mut v = [3.0, 5.0];
        s.normalize(&mut v);
        assert_eq!(v, [1.0, 0.0]);
        s.denormalize(&mut v);
        assert_eq!(v, [3.0, 5.0]);
    }

    #[test]
    fn relative_actions_are_offsets_from_the_observed_joints() {
        let ms = |mean: f32, std: f32| MeanStd {
            mean: vec![mean; 2],
            std: vec![std; 2],
        };
        let mut s = NormStats {
            qpos: ms(0.0, 1.0),
            action: ms(1.0, 2.0),
            force: ms(0.0, 1.0),
            action_frame: ActionFrame::Absolute,
            convention: Default::default(),
            arms: Arms::Both,
        };
        let q = [10.0, 20.0];
        let mut a = [13.0, 19.0];
        s.action_in(&mut a, &q);
        assert_eq!(a, [6.0, 9.0]);
        s.action_out(&mut a, &q);
        assert_eq!(a, [13.0, 19.0]);
        s.action_frame = ActionFrame::Relative;
        s.action_in(&mut a, &q);
        // (13 - 10 - 1) / 2, (19 - 20 - 1) / 2
        assert_eq!(a, [1.0, -1.0]);
        s.action_out(&mut a, &q);
        assert_eq!(a, [13.0, 19.0]);
        // Statistics written before the field existed read as absolute.
        let old = r#"{"qpos":{"mean":[0],"std":[1]},"action":{"mean":[0],"std":[1]},"force":{"mean":[0],"std":[1]}}"#;
        let s: NormStats = serde_json::from_str(old).unwrap();
        assert_eq!(s.action_frame, ActionFrame::Absolute);
        assert_eq!(s.arms, Arms::Both);
        assert!(s.check().is_err(), "1 joint is not 14");
        assert!(NormStats::identity(Arms::Psm2).check().is_ok());
    }
}
