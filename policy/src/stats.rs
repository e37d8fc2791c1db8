//! Normalisation statistics: per-dimension mean and standard deviation of the joints,
//! the actions and the wrench over a whole dataset (as ACT: unbiased std, clipped
//! below at 1e-2), saved beside the weights so the runner normalises exactly as the
//! training did.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl MeanStd {
    /// Statistics of `rows` (each `dim` long, concatenated).
    pub fn of(rows: &[f32], dim: usize) -> Self {
        let n = rows.len() / dim;
        let mut mean = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
        let mut var = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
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

/// Everything the model's inputs and outputs are normalised with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub qpos: MeanStd,
    pub action: MeanStd,
    pub force: MeanStd,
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
}
