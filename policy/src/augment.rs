//! Training-time image augmentation. A policy trained on a few dozen episodes from a
//! fixed camera can memorise each episode's picture instead of where the flap lies in
//! it; shifting the whole image by a few pixels (DrQ; Diffusion Policy's and LeRobot's
//! crop augmentation) makes the exact pixel position of everything less reliable than
//! the relations in the picture (tool tip to flap).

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
}
