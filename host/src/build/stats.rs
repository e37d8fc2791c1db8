//! Normalisation statistics: a per-dimension running mean, variance, minimum and maximum
//! (Welford), combined across frames and episodes in a fixed order so the numbers do not
//! depend on the thread count. The ACT and LeRobot outputs both compute theirs with it.

use serde_json::json;

/// Running statistics of one feature (Welford), per dimension.
#[derive(Clone, Debug, Default)]
pub struct Feat {
    pub n: u64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl Feat {
    pub(super) fn new(dim: usize) -> Self {
        Feat {
            n: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
        }
    }

    /// The statistics of `v`'s rows of `d` values.
    pub(super) fn of_rows(v: &[f32], d: usize) -> Self {
        let mut f = Feat::new(d);
        let mut x = vec![0.0; d];
        for row in v.chunks_exact(d) {
            for (a, b) in x.iter_mut().zip(row) {
                *a = *b as f64;
            }
            f.push(&x);
        }
        f
    }

    /// Per-channel statistics of one frame's pixels in [0, 1], from exact integer sums.
    pub(super) fn of_pixels(rgb: &[u8]) -> Self {
        let mut sum = [0u64; 3];
        let mut sq = [0u64; 3];
        let mut lo = [255u8; 3];
        let mut hi = [0u8; 3];
        for p in rgb.chunks_exact(3) {
            for c in 0..3 {
                let v = p[c];
                sum[c] += v as u64;
                sq[c] += v as u64 * v as u64;
                lo[c] = lo[c].min(v);
                hi[c] = hi[c].max(v);
            }
        }
        let n = (rgb.len() / 3) as u64;
        let mut f = Feat::new(3);
        f.n = n;
        for c in 0..3 {
            let (s, q, nf) = (sum[c] as f64, sq[c] as f64, n.max(1) as f64);
            f.mean[c] = s / nf / 255.0;
            f.m2[c] = (q - s * s / nf).max(0.0) / (255.0 * 255.0);
            f.min[c] = lo[c] as f64 / 255.0;
            f.max[c] = hi[c] as f64 / 255.0;
        }
        f
    }

    pub fn push(&mut self, x: &[f64]) {
        self.n += 1;
        let n = self.n as f64;
        for (i, v) in x.iter().enumerate() {
            let d = v - self.mean[i];
            self.mean[i] += d / n;
            self.m2[i] += d * (v - self.mean[i]);
            self.min[i] = self.min[i].min(*v);
            self.max[i] = self.max[i].max(*v);
        }
    }

    /// Chan et al.'s combination (applied in episode order: deterministic).
    pub fn merge(&mut self, o: &Feat) {
        if o.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = o.clone();
            return;
        }
        let (na, nb) = (self.n as f64, o.n as f64);
        let n = na + nb;
        for i in 0..self.mean.len() {
            let d = o.mean[i] - self.mean[i];
            self.mean[i] += d * nb / n;
            self.m2[i] += o.m2[i] + d * d * na * nb / n;
            self.min[i] = self.min[i].min(o.min[i]);
            self.max[i] = self.max[i].max(o.max[i]);
        }
        self.n += o.n;
    }

    pub fn std_pop(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m| (m / (self.n.max(1) as f64)).sqrt())
            .collect()
    }

    pub fn std_sample(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m| (m / ((self.n.max(2) - 1) as f64)).sqrt())
            .collect()
    }

    /// LeRobot's form (`meta/stats.json`, `episodes_stats.jsonl`): population std; image
    /// features as (3, 1, 1) per channel.
    pub(super) fn lerobot_json(&self, image: bool) -> serde_json::Value {
        let wrap = |v: Vec<f64>| -> serde_json::Value {
            if image {
                json!(v.iter().map(|x| vec![vec![*x]]).collect::<Vec<_>>())
            } else {
                json!(v)
            }
        };
        json!({
            "min": wrap(self.min.clone()),
            "max": wrap(self.max.clone()),
            "mean": wrap(self.mean.clone()),
            "std": wrap(self.std_pop()),
            "count": [self.n],
        })
    }
}
