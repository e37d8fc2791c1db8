//! ACT's temporal ensembling, online.
//!
//! At every step the policy predicts a chunk of the next `chunk` actions. The action
//! executed at step t blends every prediction made for t by the chunks still covering
//! it, with weights `w_i = exp(-k·i)`, i = 0 for the *oldest* prediction (ACT
//! `imitate_episodes.py`, k = 0.01), normalised to sum to 1. Instead of ACT's
//! T×(T+chunk) matrix this keeps the last `chunk` chunks in a ring, and tracks which
//! are populated explicitly (ACT's "all values exactly zero" test would drop a real
//! all-zero action).

/// Online temporal ensembler for chunks of `chunk` actions of `dim` values.
pub struct TemporalEnsembler {
    chunk: usize,
    dim: usize,
    k: f64,
    /// Ring of the last `chunk` chunks, each `chunk * dim` values; slot = step % chunk.
    chunks: Vec<f64>,
    /// Step at which the chunk in each slot was predicted.
    made_at: Vec<Option<u64>>,
    weights: Vec<f64>,
}

impl TemporalEnsembler {
    pub fn new(chunk: usize, dim: usize, k: f64) -> Self {
        assert!(chunk > 0 && dim > 0);
        TemporalEnsembler {
            chunk,
            dim,
            k,
            chunks: vec![0.0; chunk * chunk * dim],
            made_at: vec![None; chunk],
            weights: (0..chunk).map(|i| (-k * i as f64).exp()).collect(),
        }
    }

    pub fn k(&self) -> f64 {
        self.k
    }

    /// Forgets every chunk (a new rollout).
    pub fn reset(&mut self) {
        self.made_at.iter_mut().for_each(|m| *m = None);
    }

    /// Adds the chunk predicted at `step` (`chunk * dim` values, action j at offset
    /// `j * dim`) and writes the blended action for `step` into `out`.
    pub fn step(&mut self, step: u64, chunk: &[f64], out: &mut [f64]) {
        assert_eq!(chunk.len(), self.chunk * self.dim);
        assert_eq!(out.len(), self.dim);
        let slot = (step % self.chunk as u64) as usize;
        let base = slot * self.chunk * self.dim;
        self.chunks[base..base + chunk.len()].copy_from_slice(chunk);
        self.made_at[slot] = Some(step);
        self.blend(step, out);
    }

    /// The blended action for `step` from the chunks already added.
    pub fn blend(&self, step: u64, out: &mut [f64]) {
        out.iter_mut().for_each(|v| *v = 0.0);
        let mut total = 0.0;
        // Oldest first: chunks made at step-chunk+1 ..= step that cover `step`.
        let first = step.saturating_sub(self.chunk as u64 - 1);
        let mut i = 0;
        for made in first..=step {
            let slot = (made % self.chunk as u64) as usize;
            if self.made_at[slot] != Some(made) {
                continue;
            }
            let offset = (step - made) as usize;
            let w = self.weights[i];
            i += 1;
            let a = &self.chunks[(slot * self.chunk + offset) * self.dim..][..self.dim];
            for (o, v) in out.iter_mut().zip(a) {
                *o += w * v;
            }
            total += w;
        }
        if total > 0.0 {
            out.iter_mut().for_each(|v| *v /= total);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_hand_computed_example() {
        // chunk 3, dim 1, k = 0.01. Chunks predicted at steps 0, 1, 2:
        //   step 0: [10, 11, 12]   (predictions for steps 0, 1, 2)
        //   step 1: [20, 21, 22]   (for steps 1, 2, 3)
        //   step 2: [30, 31, 32]   (for steps 2, 3, 4)
        // Step 2 blends 12 (oldest, w0 = 1), 21 (w1 = e^-0.01), 30 (w2 = e^-0.02):
        //   (12 + 21·0.990050 + 30·0.980199) / (1 + 0.990050 + 0.980199)
        //   = (12 + 20.791045 + 29.405960) / 2.970249 = 20.940...
        let mut e = TemporalEnsembler::new(3, 1, 0.01);
        let mut out = [0.0];
        e.step(0, &[10.0, 11.0, 12.0], &mut out);
        assert_eq!(out[0], 10.0);
        e.step(1, &[20.0, 21.0, 22.0], &mut out);
        let w1 = (-0.01f64).exp();
        assert!((out[0] - (11.0 + 20.0 * w1) / (1.0 + w1)).abs() < 1e-12);
        e.step(2, &[30.0, 31.0, 32.0], &mut out);
        let w2 = (-0.02f64).exp();
        let want = (12.0 + 21.0 * w1 + 30.0 * w2) / (1.0 + w1 + w2);
        assert!((out[0] - want).abs() < 1e-12, "{} vs {want}", out[0]);
        assert!((want - 20.940).abs() < 1e-3);
        // Step 3: the step-0 chunk no longer covers it; 22 is now the oldest.
        e.step(3, &[40.0, 41.0, 42.0], &mut out);
        let want = (22.0 + 31.0 * w1 + 40.0 * w2) / (1.0 + w1 + w2);
        assert!((out[0] - want).abs() < 1e-12);
    }

    #[test]
    fn missed_steps_are_skipped_not_zero_filled() {
        let mut e = TemporalEnsembler::new(4, 2, 0.01);
        let mut out = [0.0; 2];
        e.step(0, &[0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0], &mut out);
        assert_eq!(out, [0.0, 0.0]); // an all-zero action is a real action here
                                     // No query at step 1 (a deadline was missed); step 2 blends chunk 0 and 2 only.
        e.step(2, &[5.0; 8], &mut out);
        let w1 = (-0.01f64).exp();
        assert!((out[0] - (2.0 + 5.0 * w1) / (1.0 + w1)).abs() < 1e-12);
        e.reset();
        e.step(3, &[7.0; 8], &mut out);
        assert_eq!(out, [7.0, 7.0]);
    }
}
