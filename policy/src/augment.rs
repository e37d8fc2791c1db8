//! Training-time augmentation of the images and of the wrench.
//!
//! A policy trained on a few dozen episodes from a fixed camera can memorise each
//! episode's picture instead of where the flap lies in it; shifting the whole image by a
//! few pixels (DrQ; Diffusion Policy's and LeRobot's crop augmentation) makes the exact
//! pixel position of everything less reliable than the relations in the picture (tool
//! tip to flap). A force policy trained on one tissue sees only that tissue's pulls;
//! scaling each sample's wrench stands in for tissues of other stiffness.

use crate::stats::MeanStd;
use rand::Rng;
use tch::Tensor;

/// `images` `[batch, cameras, 3, h, w]` shifted by up to `max` pixels in each axis: each
/// sample padded by `max` on every side with its edge pixels, then cropped back to
/// `h × w` at a random offset. One offset per sample, shared by its cameras (a stereo
/// pair keeps its disparity). `max == 0` returns the images unchanged.
pub fn random_shift(images: &Tensor, max: i64, rng: &mut impl Rng) -> Tensor {
    if max == 0 {
        return images.shallow_clone();
    }
    let size = images.size();
    let (b, h, w) = (size[0], size[size.len() - 2], size[size.len() - 1]);
    let padded = images
        .view([b, -1, h, w])
        .replication_pad2d([max, max, max, max]);
    let crops: Vec<Tensor> = (0..b)
        .map(|i| {
            let dy = rng.random_range(0..=2 * max);
            let dx = rng.random_range(0..=2 * max);
            padded.get(i).narrow(1, dy, h).narrow(2, dx, w)
        })
        .collect();
    Tensor::stack(&crops, 0).view(size.as_slice())
}

/// `force` `[batch, 6]` (normalised with `stats`) as if each sample's tissue were
/// stiffer or softer: the raw wrench multiplied by one factor per sample, drawn
/// log-uniformly from `range` (a wrench from a tissue's elastic stretch scales with its
/// stiffness; zero stays zero, so free motion reads as before). A policy trained on
/// one tissue's pulls otherwise meets a stiffer tissue's larger ones outside anything
/// it has seen. `range == [1, 1]` returns the forces unchanged.
pub fn random_force_scale(
    force: &Tensor,
    stats: &MeanStd,
    range: [f64; 2],
    rng: &mut impl Rng,
) -> Tensor {
    if range == [1.0, 1.0] {
        return force.shallow_clone();
    }
    let size = force.size();
    // Where a raw zero lands after normalisation, per axis.
    let mut zero = vec![0f32; size[1] as usize];
    stats.normalize(&mut zero);
    let zero = Tensor::from_slice(&zero)
        .to_device(force.device())
        .view([1, size[1]]);
    let (lo, hi) = (range[0].ln(), range[1].ln());
    let s: Vec<f32> = (0..size[0])
        .map(|_| {
            let u: f64 = rng.random();
            (lo + u * (hi - lo)).exp() as f32
        })
        .collect();
    let s = Tensor::from_slice(&s)
        .to_device(force.device())
        .view([size[0], 1]);
    (force - &zero) * s + zero
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use tch::{Device, Kind};

    fn ramp(b: i64) -> Tensor {
        // Every pixel distinct, so a shift is recoverable from the output.
        Tensor::arange(b * 2 * 3 * 8 * 10, (Kind::Float, Device::Cpu)).view([b, 2, 3, 8, 10])
    }

    #[test]
    fn zero_shift_is_the_identity() {
        let x = ramp(2);
        let y = random_shift(&x, 0, &mut ChaCha8Rng::seed_from_u64(1));
        assert!(x.equal(&y));
    }

    #[test]
    fn each_sample_is_its_input_translated_with_edges_repeated() {
        let x = ramp(4);
        let max = 2;
        let y = random_shift(&x, max, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(y.size(), x.size());
        let mut moved = 0;
        for i in 0..4 {
            // Find the offset that explains the output: interior pixels must match
            // x[y - max + dy, x - max + dx], clamped at the edges.
            let xi = x.get(i);
            let yi = y.get(i);
            let found = (0..=2 * max)
                .flat_map(|dy| (0..=2 * max).map(move |dx| (dy, dx)))
                .find(|&(dy, dx)| {
                    let rows: Vec<i64> = (0..8).map(|r| (r - max + dy).clamp(0, 7)).collect();
                    let cols: Vec<i64> = (0..10).map(|c| (c - max + dx).clamp(0, 9)).collect();
                    let want = xi
                        .index_select(2, &Tensor::from_slice(&rows))
                        .index_select(3, &Tensor::from_slice(&cols));
                    want.equal(&yi)
                });
            let (dy, dx) = found.expect("output is a shifted copy of its input");
            moved += i64::from((dy, dx) != (max, max));
        }
        assert!(
            moved > 0,
            "four samples, none shifted: the offsets are not drawn"
        );
    }

    #[test]
    fn force_scaling_multiplies_the_raw_wrench_and_keeps_zero() {
        let stats = MeanStd {
            mean: vec![0.1, -0.2, 0.3, 0.0, 0.01, -0.01],
            std: vec![0.5, 0.4, 0.8, 0.02, 0.03, 0.04],
        };
        // Sample 0 a raw zero wrench, sample 1..4 a press.
        let raw: [[f32; 6]; 4] = [
            [0.0; 6],
            [0.2, -0.1, 1.0, 0.01, 0.02, -0.03],
            [0.2, -0.1, 1.0, 0.01, 0.02, -0.03],
            [0.2, -0.1, 1.0, 0.01, 0.02, -0.03],
        ];
        let norm: Vec<f32> = raw
            .iter()
            .flat_map(|r| {
                let mut r = r.to_vec();
                stats.normalize(&mut r);
                r
            })
            .collect();
        let f = Tensor::from_slice(&norm).view([4, 6]);
        let same = random_force_scale(&f, &stats, [1.0, 1.0], &mut ChaCha8Rng::seed_from_u64(1));
        assert!(same.equal(&f));
        let y = random_force_scale(&f, &stats, [0.5, 3.0], &mut ChaCha8Rng::seed_from_u64(2));
        let y: Vec<f32> = Vec::try_from(y.flatten(0, -1)).unwrap();
        let mut scales = Vec::new();
        for (i, r) in raw.iter().enumerate() {
            // Back to raw: y * std + mean.
            let back: Vec<f32> = (0..6)
                .map(|k| y[i * 6 + k] * stats.std[k] + stats.mean[k])
                .collect();
            if i == 0 {
                assert!(back.iter().all(|v| v.abs() < 1e-5), "zero moved: {back:?}");
                continue;
            }
            let s = back[2] / r[2];
            assert!((0.5..=3.0).contains(&s), "scale {s}");
            for k in 0..6 {
                assert!(
                    (back[k] - s * r[k]).abs() < 1e-4,
                    "axis {k}: {back:?} vs {s} x {r:?}"
                );
            }
            scales.push(s);
        }
        assert!(
            scales.windows(2).any(|w| (w[0] - w[1]).abs() > 1e-3),
            "one scale per sample, drawn: {scales:?}"
        );
    }
}
