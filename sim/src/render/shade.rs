//! Lighting as an endoscope gives it: the only light is at the endoscope tip (a
//! headlight), so a surface is as bright as it faces the lens and falls off with the
//! square of its distance; a small specular term for wet silicone and metal; ambient
//! light scaled by an occlusion factor (creases, the notch, the wedge under a lifted
//! flap), and the form factor that estimates how much of the sky a lifted flap hides.

use super::camera::Eye;
use super::{normalize, V3};
use crate::vec3::{cross, dot, norm, sub};

/// Ambient (inter-reflected) share of the light.
const AMBIENT: f64 = 0.22;
/// Direct share of the headlight.
const DIFFUSE: f64 = 0.80;
/// Distance at which the headlight's attenuation is 1, m (about the pad's distance).
const D0: f64 = 0.21;
/// Near the lens the image saturates rather than growing without bound.
const ATT_MAX: f64 = 1.6;

/// The light and the eye a surface is seen from.
#[derive(Clone, Copy, Debug)]
pub(super) struct Light {
    eye: V3,
    light: V3,
}

impl Light {
    pub fn new(eye: &Eye) -> Light {
        Light {
            eye: eye.pos,
            light: eye.light,
        }
    }

    /// Unit normal of triangle `a b c`, turned to face the eye (faces are two-sided).
    pub fn facing_normal(&self, a: V3, b: V3, c: V3) -> V3 {
        let n = normalize(cross(sub(b, a), sub(c, a)));
        if dot(n, sub(self.eye, a)) < 0.0 {
            [-n[0], -n[1], -n[2]]
        } else {
            n
        }
    }

    /// Headlight attenuation at `p`.
    pub fn attenuation_at(&self, p: V3) -> f64 {
        self.attenuation(p).1
    }

    /// Direction to the light and headlight attenuation at `p`.
    fn attenuation(&self, p: V3) -> (V3, f64) {
        let tl = sub(self.light, p);
        let d = norm(tl).max(1e-6);
        let att = ((D0 / d) * (D0 / d)).min(ATT_MAX);
        ([tl[0] / d, tl[1] / d, tl[2] / d], att)
    }

    /// Colour of a surface at `p` with normal `n` (facing the eye), albedo `albedo`,
    /// ambient visibility `ao` (1 = open) and specular strength `spec`.
    pub fn lit(&self, p: V3, n: V3, albedo: V3, ao: f64, spec: f64) -> V3 {
        let (l, att) = self.attenuation(p);
        let ndl = dot(n, l).max(0.0);
        let s = if spec > 0.0 {
            let v = normalize(sub(self.eye, p));
            let h = normalize([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
            spec * dot(n, h).max(0.0).powi(24) * att
        } else {
            0.0
        };
        let k = AMBIENT * ao + DIFFUSE * ndl * att;
        [albedo[0] * k + s, albedo[1] * k + s, albedo[2] * k + s]
    }

    /// A cylinder of colour `col` seen side-on, `t` ∈ [−1, 1] across its width, under
    /// headlight attenuation `att`: brightest along the line that faces the lens, with a
    /// metallic highlight there.
    pub fn cylinder(t: f64, att: f64, col: V3, spec: f64) -> V3 {
        let c = (1.0 - t * t).max(0.0).sqrt();
        let k = AMBIENT + DIFFUSE * c * att;
        let s = spec * c.powi(12) * att;
        [col[0] * k + s, col[1] * k + s, col[2] * k + s]
    }

    /// Size on the surface of one pixel at `p`, m: `1/f` px at the distance from the eye,
    /// stretched where the surface is seen at a slant.
    pub fn footprint(&self, p: V3, n: V3, inv_f: f64) -> f64 {
        let d = sub(self.eye, p);
        let dist = norm(d).max(1e-6);
        let cos = (dot(n, d) / dist).abs().max(0.3);
        dist * inv_f / cos.sqrt()
    }
}

/// sRGB-ish bytes of a colour in 0..1.
pub(super) fn to_rgb(c: V3) -> [u8; 3] {
    [
        (c[0] * 255.0).clamp(0.0, 255.0) as u8,
        (c[1] * 255.0).clamp(0.0, 255.0) as u8,
        (c[2] * 255.0).clamp(0.0, 255.0) as u8,
    ]
}

/// Form factor from a small patch at `p` with normal `n` to the polygon `poly` (which must
/// lie on the side of the patch's plane that `n` points to): the share of the patch's
/// cosine-weighted sky that the polygon covers (Lambert's formula for a polygon).
pub(super) fn form_factor(p: V3, n: V3, poly: &[V3]) -> f64 {
    let k = poly.len();
    let mut g = [[0.0; 3]; 4];
    for (gi, v) in g.iter_mut().zip(poly.iter()) {
        let d = sub(*v, p);
        let l = norm(d);
        if l < 1e-9 {
            return 0.0;
        }
        *gi = [d[0] / l, d[1] / l, d[2] / l];
    }
    let mut s = 0.0;
    for i in 0..k.min(4) {
        let (a, b) = (g[i], g[(i + 1) % k]);
        let c = cross(a, b);
        let cn = norm(c);
        if cn < 1e-12 {
            continue;
        }
        let angle = dot(a, b).clamp(-1.0, 1.0).acos();
        s += angle * dot(n, c) / cn;
    }
    (s / (2.0 * std::f64::consts::PI)).abs().min(1.0)
}

/// Box-filtered coverage of a band of half-width `half` around a line by a pixel of size
/// `fp` whose centre is `d` from the line: thin lines fade instead of breaking up.
pub(super) fn band_coverage(d: f64, half: f64, fp: f64) -> f64 {
    let lo = (d - fp / 2.0).max(-half);
    let hi = (d + fp / 2.0).min(half);
    ((hi - lo) / fp).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn form_factor_of_a_large_overhead_square_is_near_one() {
        let big = 1e3;
        let sq = [
            [-big, -big, 1.0],
            [big, -big, 1.0],
            [big, big, 1.0],
            [-big, big, 1.0],
        ];
        let f = form_factor([0.0; 3], [0.0, 0.0, 1.0], &sq);
        assert!((f - 1.0).abs() < 1e-3, "{f}");
        // Edge-on (in the patch's plane): nothing hidden.
        let flat = [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.5, 1.0, 0.0]];
        assert!(form_factor([0.0; 3], [0.0, 0.0, 1.0], &flat) < 1e-9);
    }

    #[test]
    fn band_coverage_is_a_box_filter() {
        assert_eq!(band_coverage(0.0, 1.0, 0.5), 1.0);
        assert_eq!(band_coverage(3.0, 1.0, 0.5), 0.0);
        assert!((band_coverage(0.0, 0.25, 1.0) - 0.5).abs() < 1e-12);
    }
}
