//! Position embeddings: DETR's 2-D sine embedding of a feature map, and the fixed 1-D
//! sinusoid table ACT's CVAE encoder uses.

use tch::{Device, Kind, Tensor};

/// DETR `PositionEmbeddingSine(num_pos_feats = dim/2, temperature = 1e4, normalize =
/// True, scale = 2π)` without a mask: (1, dim, h, w).
pub fn sine_2d(dim: i64, h: i64, w: i64, device: Device) -> Tensor {
    let npf = dim / 2;
    let opts = (Kind::Float, device);
    let eps = 1e-6;
    let scale = 2.0 * std::f64::consts::PI;
    // cumsum of ones along an axis is 1..=n; normalised by its last value.
    let y = (Tensor::arange_start(1, h + 1, opts) / (h as f64 + eps) * scale).view([h, 1, 1]);
    let x = (Tensor::arange_start(1, w + 1, opts) / (w as f64 + eps) * scale).view([1, w, 1]);
    let dim_t = Tensor::arange(npf, opts).floor_divide_scalar(2) * 2.0 / npf as f64;
    let dim_t = Tensor::from(10000f64)
        .to_kind(Kind::Float)
        .to_device(device)
        .pow(&dim_t);
    let interleave = |p: Tensor| {
        // even features sin, odd features cos, interleaved back as DETR's stack+flatten
        let s = p.slice(2, 0, npf, 2).sin();
        let c = p.slice(2, 1, npf, 2).cos();
        Tensor::stack(&[s, c], 3).flatten(2, 3)
    };
    let pos_y = interleave((y / &dim_t).expand([h, w, npf], false));
    let pos_x = interleave((x / &dim_t).expand([h, w, npf], false));
    Tensor::cat(&[pos_y, pos_x], 2)
        .permute([2, 0, 1])
        .unsqueeze(0)
}

/// ACT's `get_sinusoid_encoding_table(n, dim)`: (1, n, dim).
pub fn sinusoid_table(n: i64, dim: i64, device: Device) -> Tensor {
    let mut v = vec![0f32; (n * dim) as usize];
    for pos in 0..n {
        for j in 0..dim {
            let angle = pos as f64 / 10000f64.powf(2.0 * (j / 2) as f64 / dim as f64);
            v[(pos * dim + j) as usize] = if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    Tensor::from_slice(&v).view([1, n, dim]).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_2d_matches_detr_at_hand_computed_points() {
        let (dim, h, w) = (8, 3, 4);
        let p = sine_2d(dim, h, w, Device::Cpu);
        assert_eq!(p.size(), vec![1, dim, h, w]);
        // DETR: y_embed at row i = (i+1)/(h+eps)·2π; feature k<npf uses y with
        // dim_t[k] = 1e4^(2·floor(k/2)/npf); even k sin, odd k cos. x likewise at k>=npf.
        let npf = 4;
        let two_pi = 2.0 * std::f64::consts::PI;
        for (i, j) in [(0, 0), (2, 3), (1, 2)] {
            let ye = (i + 1) as f64 / (h as f64 + 1e-6) * two_pi;
            let xe = (j + 1) as f64 / (w as f64 + 1e-6) * two_pi;
            for k in 0..dim {
                let (e, kk) = if k < npf { (ye, k) } else { (xe, k - npf) };
                let t = 10000f64.powf(2.0 * (kk / 2) as f64 / npf as f64);
                let want = if kk % 2 == 0 {
                    (e / t).sin()
                } else {
                    (e / t).cos()
                };
                let got = p.double_value(&[0, k, i, j]);
                assert!((got - want).abs() < 1e-5, "k{k} i{i} j{j}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn sinusoid_table_first_rows() {
        let t = sinusoid_table(3, 4, Device::Cpu);
        assert_eq!(t.double_value(&[0, 0, 0]), 0.0); // sin(0)
        assert_eq!(t.double_value(&[0, 0, 1]), 1.0); // cos(0)
        assert!((t.double_value(&[0, 2, 0]) - 2f64.sin()).abs() < 1e-6);
        assert!((t.double_value(&[0, 2, 3]) - (2.0 / 100.0f64).cos()).abs() < 1e-6);
    }
}
