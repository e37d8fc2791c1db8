//! Procedural surface texture: value noise of the material point (board frame, at rest),
//! so that the pad and the flap read as one piece of silicone and the flap's texture
//! travels with it when it is lifted. Integer hashing only: the same point gives the same
//! colour on every run.

use super::V3;

/// A hash of a lattice point to [0, 1).
fn hash(ix: i64, iy: i64, seed: u32) -> f64 {
    let mut h = (ix as u32).wrapping_mul(0x8da6_b343)
        ^ (iy as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0x00ff_ffff) as f64 / 16_777_216.0
}

/// Value noise in [0, 1): lattice values blended with a smoothstep.
fn value(x: f64, y: f64, seed: u32) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Three octaves of value noise, in [0, 1).
fn fbm(x: f64, y: f64, seed: u32) -> f64 {
    let mut s = 0.0;
    let mut amp = 0.5;
    let mut f = 1.0;
    for k in 0..3 {
        s += amp * value(x * f + 17.0 * k as f64, y * f - 11.0 * k as f64, seed + k);
        amp *= 0.5;
        f *= 2.07;
    }
    s / 0.875
}

/// Surface coordinates in mm: the point on the surface, walls folded into the plane so
/// that a vertical face gets texture too.
fn uv(m: V3) -> (f64, f64) {
    (1e3 * (m[0] + 0.6 * m[2]), 1e3 * (m[1] - 0.8 * m[2]))
}

/// The silicone phantom's albedo at material point `m` over `base`: mottled over a few
/// mm and faintly grainy, a few percent either way (a cast phantom is nearly uniform).
pub(super) fn tissue(m: V3, base: V3) -> V3 {
    let (u, v) = uv(m);
    let mottle = fbm(u / 4.5, v / 4.5, 1) - 0.5;
    let grain = value(u / 0.45, v / 0.45, 7) - 0.5;
    let k = 1.0 + 0.11 * mottle + 0.06 * grain;
    // Where the pigment is denser the tissue is a little redder.
    [
        base[0] * k + 0.02 * mottle,
        base[1] * k - 0.015 * mottle,
        base[2] * k - 0.01 * mottle,
    ]
}

/// The board's albedo: a faint cloudiness, as on moulded plastic.
pub(super) fn board(m: V3, base: V3) -> V3 {
    let (u, v) = uv(m);
    let k = 1.0 + 0.05 * (value(u / 6.0, v / 6.0, 3) - 0.5);
    [base[0] * k, base[1] * k, base[2] * k]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        let mut prev = value(-7.0, 0.3, 1);
        for i in 1..2000 {
            let x = i as f64 * 0.01 - 7.0;
            let n = value(x, 0.3, 1);
            assert!((0.0..1.0).contains(&n));
            assert!((n - prev).abs() < 0.05, "jump at {x}");
            prev = n;
        }
        let f = fbm(3.3, -1.2, 1);
        assert!((0.0..1.0).contains(&f));
    }

    #[test]
    fn tissue_is_low_contrast() {
        let base = [0.9, 0.62, 0.55];
        for i in 0..400 {
            let m = [i as f64 * 1.3e-4, (i % 37) as f64 * 7e-4, 0.01];
            let c = tissue(m, base);
            for ch in 0..3 {
                assert!((c[ch] / base[ch] - 1.0).abs() < 0.12, "{c:?}");
            }
        }
    }
}
