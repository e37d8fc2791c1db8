//! Triangle rasterisation into an RGB buffer with a z-buffer (inverse depth, larger is
//! nearer). Each covered pixel that wins the depth test is shaded by a closure that gets
//! the surface point in world coordinates and in material coordinates (where the point of
//! the material sits at rest, in the board frame), both interpolated perspective-correct.
//! Pixels are visited in a fixed order, so the same triangles give the same bytes.

use super::camera::Camera;
use super::V3;

/// A vertex: where it is (world) and which material point it is (board frame, at rest).
#[derive(Clone, Copy, Debug)]
pub(super) struct Vtx {
    pub world: V3,
    pub mat: V3,
}

/// What the background pass remembers per pixel for the per-frame occlusion pass: the
/// material point seen there, if it lies on an upward-facing board surface.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Surf {
    pub mat: [f32; 3],
    pub up: bool,
}

/// The buffers one pass draws into.
pub(super) struct Frame<'a> {
    pub cam: &'a Camera,
    pub rgb: &'a mut [u8],
    pub z: &'a mut [f32],
    /// Written only by the background pass.
    pub surf: Option<&'a mut [Surf]>,
}

impl Frame<'_> {
    /// Visits the pixels triangle `v` (world points) covers and where it is nearer than
    /// what is there (inverse depth + `bias`), writing its depth; `px` gets the pixel's
    /// index, its screen-space weights and the interpolated inverse depth, and returns the
    /// colour.
    fn scan(
        &mut self,
        v: [V3; 3],
        bias: f32,
        mut px: impl FnMut(usize, [f64; 3], [f64; 3]) -> [u8; 3],
    ) {
        let cam = self.cam;
        let (Some(pa), Some(pb), Some(pc)) =
            (cam.project(v[0]), cam.project(v[1]), cam.project(v[2]))
        else {
            return;
        };
        let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
        if area.abs() < 1e-9 {
            return;
        }
        let minx = pa.0.min(pb.0).min(pc.0).floor().max(0.0) as usize;
        let maxx = (pa.0.max(pb.0).max(pc.0).ceil() as isize).min(cam.w as isize - 1);
        let miny = pa.1.min(pb.1).min(pc.1).floor().max(0.0) as usize;
        let maxy = (pa.1.max(pb.1).max(pc.1).ceil() as isize).min(cam.h as isize - 1);
        if maxx < 0 || maxy < 0 {
            return;
        }
        let inv = 1.0 / area;
        let iz3 = [pa.2, pb.2, pc.2];
        for y in miny..=maxy as usize {
            let py = y as f64 + 0.5;
            for x in minx..=maxx as usize {
                let px_ = x as f64 + 0.5;
                let w0 = ((pb.0 - px_) * (pc.1 - py) - (pb.1 - py) * (pc.0 - px_)) * inv;
                let w1 = ((pc.0 - px_) * (pa.1 - py) - (pc.1 - py) * (pa.0 - px_)) * inv;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let izf = w0 * pa.2 + w1 * pb.2 + w2 * pc.2;
                let iz = izf as f32 + bias;
                let i = y * cam.w + x;
                if iz <= self.z[i] {
                    continue;
                }
                self.z[i] = iz;
                let rgb = px(i, [w0, w1, w2], iz3);
                self.rgb[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
    }

    /// Draws triangle `v` with depth `bias` (added to the inverse depth: wins ties);
    /// `up` marks an upward-facing board surface for the occlusion pass.
    pub fn tri(&mut self, v: [Vtx; 3], bias: f32, up: bool, shade: impl Fn(V3, V3) -> [u8; 3]) {
        let mut surf = self.surf.take();
        self.scan([v[0].world, v[1].world, v[2].world], bias, |i, w, iz| {
            // Perspective-correct weights: screen weights scaled by inverse depth.
            let izf = w[0] * iz[0] + w[1] * iz[1] + w[2] * iz[2];
            let q = [w[0] * iz[0] / izf, w[1] * iz[1] / izf, w[2] * iz[2] / izf];
            let world = mix(&v, q, |t| t.world);
            let mat = mix(&v, q, |t| t.mat);
            if let Some(s) = surf.as_deref_mut() {
                s[i] = Surf {
                    mat: [mat[0] as f32, mat[1] as f32, mat[2] as f32],
                    up,
                };
            }
            shade(world, mat)
        });
        self.surf = surf;
    }

    /// Quad `a b c d` (world points) with two attributes per corner interpolated across
    /// the screen (not perspective-correct: for small, nearly camera-facing things drawn
    /// every frame, where that is cheaper and looks the same).
    pub fn quad_affine(
        &mut self,
        v: [V3; 4],
        attr: [[f64; 2]; 4],
        bias: f32,
        shade: impl Fn(f64, f64) -> [u8; 3],
    ) {
        for (k0, k1, k2) in [(0, 1, 2), (0, 2, 3)] {
            let (a, b, c) = (attr[k0], attr[k1], attr[k2]);
            self.scan([v[k0], v[k1], v[k2]], bias, |_, w, _| {
                shade(
                    w[0] * a[0] + w[1] * b[0] + w[2] * c[0],
                    w[0] * a[1] + w[1] * b[1] + w[2] * c[1],
                )
            });
        }
    }
}

fn mix(v: &[Vtx; 3], q: [f64; 3], f: impl Fn(&Vtx) -> V3) -> V3 {
    let (a, b, c) = (f(&v[0]), f(&v[1]), f(&v[2]));
    [
        q[0] * a[0] + q[1] * b[0] + q[2] * c[0],
        q[0] * a[1] + q[1] * b[1] + q[2] * c[1],
        q[0] * a[2] + q[1] * b[2] + q[2] * c[2],
    ]
}
