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

/// The quantiles LeRobot (>= 0.4) keeps beside mean and std (`DEFAULT_QUANTILES`), with
/// their keys in `stats.json`.
pub(super) const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// Per-dimension quantiles of one feature (one vector per entry of [`QUANTILES`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Quant(pub Vec<Vec<f64>>);

impl Quant {
    /// Exact quantiles of `v`'s rows of `d` values (numpy's default, linear
    /// interpolation between the two nearest ranks).
    pub(super) fn of_rows(v: &[f32], d: usize) -> Quant {
        let n = v.len() / d.max(1);
        let mut col = vec![0f64; n];
        let mut out = vec![vec![0.0; d]; QUANTILES.len()];
        for j in 0..d {
            for (k, c) in col.iter_mut().enumerate() {
                *c = v[k * d + j] as f64;
            }
            col.sort_by(f64::total_cmp);
            for (qi, (q, _)) in QUANTILES.iter().enumerate() {
                out[qi][j] = interpolate(n, *q, |i| col[i]);
            }
        }
        Quant(out)
    }

    /// Exact per-channel quantiles, in [0, 1], of the pixels counted in `h`.
    pub(super) fn of_hist(h: &PixelHist) -> Quant {
        let mut out = vec![vec![0.0; 3]; QUANTILES.len()];
        for (c, counts) in h.0.iter().enumerate() {
            let n: u64 = counts.iter().sum();
            // The value of the i-th smallest pixel (0-based).
            let nth = |i: usize| -> f64 {
                let mut seen = 0u64;
                for (v, k) in counts.iter().enumerate() {
                    seen += k;
                    if seen > i as u64 {
                        return v as f64 / 255.0;
                    }
                }
                1.0
            };
            for (qi, (q, _)) in QUANTILES.iter().enumerate() {
                out[qi][c] = interpolate(n as usize, *q, nth);
            }
        }
        Quant(out)
    }

    /// The dataset's quantiles from its episodes': their count-weighted mean, as
    /// LeRobot's `aggregate_feature_stats` forms them.
    pub(super) fn aggregate(parts: &[(&Quant, u64)]) -> Option<Quant> {
        let total: u64 = parts.iter().map(|p| p.1).sum();
        let first = parts.first()?.0;
        let mut out = vec![vec![0.0; first.0[0].len()]; QUANTILES.len()];
        for (q, n) in parts {
            for (o, v) in out.iter_mut().zip(&q.0) {
                for (a, b) in o.iter_mut().zip(v) {
                    *a += b * *n as f64;
                }
            }
        }
        for o in &mut out {
            for a in o.iter_mut() {
                *a /= total.max(1) as f64;
            }
        }
        Some(Quant(out))
    }
}

/// numpy's linear quantile of `n` sorted values read through `at`.
fn interpolate(n: usize, q: f64, at: impl Fn(usize) -> f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let (a, b) = (at(lo), at(hi));
    a + (b - a) * (pos - lo as f64)
}

/// Per-channel counts of the 256 pixel values (exact image quantiles at any size).
#[derive(Clone, Debug)]
pub struct PixelHist(pub [[u64; 256]; 3]);

impl Default for PixelHist {
    fn default() -> Self {
        PixelHist([[0; 256]; 3])
    }
}

impl PixelHist {
    pub(super) fn add(&mut self, rgb: &[u8]) {
        for p in rgb.chunks_exact(3) {
            for (counts, v) in self.0.iter_mut().zip(p) {
                counts[*v as usize] += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear() {
        // numpy.quantile([1, 2, 3, 4, 10], [.01, .1, .5, .9, .99]) =
        // [1.04, 1.4, 3.0, 7.6, 9.76]
        let q = Quant::of_rows(&[4.0, 1.0, 10.0, 3.0, 2.0], 1);
        let want = [1.04, 1.4, 3.0, 7.6, 9.76];
        for (got, w) in q.0.iter().zip(want) {
            assert!((got[0] - w).abs() < 1e-9, "{got:?} vs {w}");
        }
    }

    #[test]
    fn pixel_quantiles_equal_the_sorted_values() {
        let px: Vec<u8> = (0..=255u8).flat_map(|v| [v, 255 - v, 7]).collect();
        let mut h = PixelHist::default();
        h.add(&px);
        let q = Quant::of_hist(&h);
        let rows: Vec<f32> = px.iter().map(|v| *v as f32 / 255.0).collect();
        let exact = Quant::of_rows(&rows, 3);
        for (a, b) in q.0.iter().zip(&exact.0) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
        for v in &q.0 {
            assert!(
                (v[2] - 7.0 / 255.0).abs() < 1e-12,
                "a constant channel: {v:?}"
            );
        }
    }
}
