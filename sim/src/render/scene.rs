//! What the endoscope sees, part by part, and the look of each part: the table, the
//! sensor body, the board, the silicone pad with the flap's cut, the notch the lifted flap
//! leaves (its walls and the red target patch at its floor), the flap itself, and the
//! instruments. Geometry is the world's (`geom`, the flap's base, length and angle); only
//! the look is decided here:
//!
//! - the cut is a thin dark groove (0.8 mm, with shaded lips) along the flap's two free
//!   edges, drawn half on the pad and half on the flap so that it shows while the flap
//!   lies flat and stays on both rims once it is lifted; the hinge gets only a faint
//!   crease; both are box-filtered over the pixel so that they fade rather than break up
//!   at small image sizes;
//! - pad and flap share one procedural texture, indexed by the material point at rest, so
//!   the flap reads as the same silicone and carries its texture with it;
//! - the notch floor is darker near its walls, the flap's underside is darker near the
//!   hinge (the wedge it forms with the floor), and the per-frame occlusion pass darkens
//!   the floor and the pad by the share of their sky the lifted flap hides.

use super::camera::Camera;
use super::raster::{Frame, Surf, Vtx};
use super::shade::{band_coverage, form_factor, to_rgb, Light};
use super::texture;
use super::{lerp3, normalize, V3};
use crate::vec3::{cross, dot, norm, sub};
use crate::world::{geom, shaft_direction, RenderState, TissuePose};

/// Albedos (linear-ish sRGB, 0..1).
const TABLE: V3 = [0.16, 0.18, 0.22];
const BODY: V3 = [0.35, 0.35, 0.38];
const BOARD: V3 = [0.82, 0.82, 0.78];
const PAD: V3 = [0.92, 0.63, 0.56];
const TARGET: V3 = [0.80, 0.07, 0.09];
const FLAP_UNDER: V3 = [0.86, 0.52, 0.47];
const SHAFT: V3 = [0.17, 0.17, 0.19];
const JAW: V3 = [0.70, 0.70, 0.73];
/// Where no geometry is: the dark beyond the reach of the endoscope light.
const VOID: V3 = [0.05, 0.055, 0.065];

/// Specular strength of wet silicone.
const SPEC_TISSUE: f64 = 0.10;
/// The cut: half-width of the groove, m; how dark its bottom is (share of light lost);
/// width, m, and depth of the shading on its lips.
const CUT_HALF: f64 = 0.0004;
const CUT_DEPTH: f64 = 0.75;
const LIP: f64 = 0.0010;
const LIP_DARK: f64 = 0.18;
/// The hinge is no cut, but the mould thins the silicone there: a faint crease, its
/// half-width, m, and darkening.
const CREASE_HALF: f64 = 0.0006;
const CREASE_DARK: f64 = 0.12;
/// Darkening of the notch floor at its walls, and its reach, m.
const NOTCH_AO: f64 = 0.30;
const NOTCH_AO_REACH: f64 = 0.002;
/// Share of light the board gets at the bottom of the notch.
const NOTCH_FLOOR: f64 = 0.6;
/// How much of the sky the lifted flap hides becomes darkness on the pad (more than the
/// ambient share alone would lose: the endoscope's light fibres sit around the lens, not
/// in it, so a raised flap also shades a little of the direct light) ...
const FLAP_AO_PAD: f64 = 2.0;
/// ... and on the notch floor, where the notch's own shade is already drawn: less extra.
const FLAP_AO_FLOOR: f64 = 1.2;
/// The least light it leaves, and its reach around the flap's footprint, m.
const FLAP_AO_MIN: f64 = 0.35;
const FLAP_AO_REACH: f64 = 0.007;

/// The flap's outline in the board frame at rest: hinge ends `a`, `b` and tip.
#[derive(Clone, Copy, Debug)]
struct Outline {
    a: [f64; 2],
    b: [f64; 2],
    tip: [f64; 2],
}

impl Outline {
    fn of(rs: &RenderState) -> Outline {
        let hy = geom::HINGE_Y;
        let hb = rs.flap_base / 2.0;
        Outline {
            a: [-hb, hy],
            b: [hb, hy],
            tip: [0.0, hy - rs.flap_length],
        }
    }

    /// Distance from (x, y) to the cut (the two free edges).
    fn cut_distance(&self, x: f64, y: f64) -> f64 {
        seg_dist([x, y], self.a, self.tip).min(seg_dist([x, y], self.b, self.tip))
    }

    /// Distance from (x, y) to the outline, hinge edge included.
    fn edge_distance(&self, x: f64, y: f64) -> f64 {
        self.cut_distance(x, y)
            .min(seg_dist([x, y], self.a, self.b))
    }

    /// (x, y) lies inside the footprint.
    fn contains(&self, x: f64, y: f64) -> bool {
        let s = self.a[1] - y;
        let l = self.a[1] - self.tip[1];
        (0.0..=l).contains(&s) && x.abs() <= self.b[0] * (1.0 - s / l)
    }

    /// Share of light left at material point `m` by the cut's groove and the hinge's
    /// crease, for a pixel of size `fp` on the surface.
    fn groove(&self, m: V3, fp: f64) -> f64 {
        let d = self.cut_distance(m[0], m[1]);
        let dh = seg_dist([m[0], m[1]], self.a, self.b);
        if d > CUT_HALF + 6.0 * LIP + fp && dh > CREASE_HALF + fp {
            return 1.0;
        }
        let cov = band_coverage(d, CUT_HALF, fp);
        let lip = (-(d - CUT_HALF).max(0.0) / LIP).exp();
        let crease = band_coverage(dh, CREASE_HALF, fp);
        (1.0 - CUT_DEPTH * cov) * (1.0 - LIP_DARK * lip) * (1.0 - CREASE_DARK * crease)
    }

    /// Share of light left on the notch floor at `m` by the notch walls.
    fn notch_ao(&self, m: V3) -> f64 {
        1.0 - NOTCH_AO * (-self.edge_distance(m[0], m[1]) / NOTCH_AO_REACH).exp()
    }
}

fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (ex, ey) = (p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
    (ex * ex + ey * ey).sqrt()
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

fn scale(c: V3, k: f64) -> V3 {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// What a face is made of, for its shading.
#[derive(Clone, Copy, Debug)]
enum Surface {
    Table,
    Body,
    Board,
    BoardSide,
    PadTop,
    PadSide,
    NotchWall,
    Target,
    FlapTop,
    FlapUnder,
    FlapCut,
}

/// Everything a pixel's shading needs, copied into the shading closures.
#[derive(Clone, Copy, Debug)]
struct Look {
    light: Light,
    /// 1 / focal length, for the pixel's footprint.
    inv_f: f64,
    outline: Outline,
    /// Flap angle, rad, and length, m (the wedge under the flap).
    theta: f64,
    flap_length: f64,
}

impl Look {
    fn new(cam: &Camera, rs: &RenderState) -> Look {
        Look {
            light: Light::new(&cam.eye),
            inv_f: 1.0 / cam.f,
            outline: Outline::of(rs),
            theta: rs.flap_angle,
            flap_length: rs.flap_length,
        }
    }

    /// Ambient visibility on the flap's underside at distance `a` from the hinge: in the
    /// wedge between flap and floor it grows with the wedge's opening and away from it.
    fn wedge_ao(&self, a: f64) -> f64 {
        let open = (1.0 - self.theta.cos()) / 2.0;
        open + (1.0 - open) * smoothstep(a / self.flap_length.max(1e-6))
    }

    fn shade(&self, s: Surface, n: V3, w: V3, m: V3) -> [u8; 3] {
        let l = &self.light;
        let c = match s {
            Surface::Table => l.lit(w, n, TABLE, 1.0, 0.0),
            Surface::Body => l.lit(w, n, BODY, 1.0, 0.10),
            Surface::Board | Surface::BoardSide => {
                let k = if matches!(s, Surface::Board) {
                    1.0
                } else {
                    0.92
                };
                let c = l.lit(w, n, scale(texture::board(m, BOARD), k), 1.0, 0.05);
                if self.outline.contains(m[0], m[1]) {
                    // The floor of a 5 mm slot: little of the sky, and the rims' shade.
                    scale(c, NOTCH_FLOOR * self.outline.notch_ao(m))
                } else {
                    c
                }
            }
            Surface::PadTop | Surface::FlapTop => {
                let c = l.lit(w, n, texture::tissue(m, PAD), 1.0, SPEC_TISSUE);
                scale(c, self.outline.groove(m, l.footprint(w, n, self.inv_f)))
            }
            Surface::PadSide => l.lit(w, n, scale(texture::tissue(m, PAD), 0.93), 1.0, 0.05),
            Surface::NotchWall => {
                // Deeper in the notch, less of the sky.
                let depth =
                    ((m[2] - geom::BOARD_TOP) / (geom::PAD_TOP - geom::BOARD_TOP)).clamp(0.0, 1.0);
                let ao = 0.45 + 0.55 * depth;
                let c = l.lit(w, n, scale(texture::tissue(m, PAD), 0.85), ao, 0.05);
                scale(c, 0.6 + 0.4 * depth)
            }
            Surface::Target => {
                let c = l.lit(w, n, texture::tissue(m, TARGET), 1.0, 0.03);
                scale(c, self.outline.notch_ao(m))
            }
            Surface::FlapUnder | Surface::FlapCut => {
                let ao = self.wedge_ao(geom::HINGE_Y - m[1]);
                let (base, k) = if matches!(s, Surface::FlapUnder) {
                    (FLAP_UNDER, 1.0)
                } else {
                    (PAD, 0.8)
                };
                let c = l.lit(w, n, scale(texture::tissue(m, base), k), ao, SPEC_TISSUE);
                scale(c, 0.45 + 0.55 * ao)
            }
        };
        to_rgb(c)
    }
}

/// Draws faces with the look of their surface.
struct Painter<'f, 'a> {
    fr: &'f mut Frame<'a>,
    look: Look,
}

impl Painter<'_, '_> {
    fn tri(&mut self, v: [Vtx; 3], s: Surface, bias: f32, up: bool) {
        let look = self.look;
        let n = look.light.facing_normal(v[0].world, v[1].world, v[2].world);
        self.fr.tri(v, bias, up, move |w, m| look.shade(s, n, w, m));
    }

    fn quad(&mut self, v: [Vtx; 4], s: Surface, bias: f32, up: bool) {
        self.tri([v[0], v[1], v[2]], s, bias, up);
        self.tri([v[0], v[2], v[3]], s, bias, up);
    }

    /// A box in board coordinates (x0..x1, y0..y1, z0..z1): top and four sides.
    fn board_box(&mut self, pose: &TissuePose, lo: V3, hi: V3, top: Surface, side: Surface) {
        let p = |x: f64, y: f64, z: f64| bv(pose, x, y, z);
        let (x0, y0, z0) = (lo[0], lo[1], lo[2]);
        let (x1, y1, z1) = (hi[0], hi[1], hi[2]);
        let up = matches!(top, Surface::Board);
        self.quad(
            [p(x0, y0, z1), p(x1, y0, z1), p(x1, y1, z1), p(x0, y1, z1)],
            top,
            0.0,
            up,
        );
        for (a, b) in [
            ((x0, y0), (x1, y0)),
            ((x0, y1), (x1, y1)),
            ((x0, y0), (x0, y1)),
            ((x1, y0), (x1, y1)),
        ] {
            self.quad(
                [
                    p(a.0, a.1, z0),
                    p(b.0, b.1, z0),
                    p(b.0, b.1, z1),
                    p(a.0, a.1, z1),
                ],
                side,
                0.0,
                false,
            );
        }
    }
}

/// A vertex at board point (x, y, z): its world position, and itself as material point.
fn bv(pose: &TissuePose, x: f64, y: f64, z: f64) -> Vtx {
    Vtx {
        world: pose.to_world([x, y, z]),
        mat: [x, y, z],
    }
}

/// The static scene (what does not move during an episode): clears the buffers and draws
/// table, sensor body, board, pad with its notch and cut, and the target patch.
pub(super) fn background(fr: &mut Frame, rs: &RenderState) {
    let void = to_rgb(VOID);
    for px in fr.rgb.chunks_exact_mut(3) {
        px.copy_from_slice(&void);
    }
    fr.z.fill(0.0);
    if let Some(s) = fr.surf.as_deref_mut() {
        s.fill(Surf::default());
    }
    let look = Look::new(fr.cam, rs);
    let mut pt = Painter { fr, look };
    let pose = rs.pose;
    // Front to back, so that hidden pixels fail the depth test before they are shaded.
    pad(&mut pt, rs);
    let bh = geom::BOARD_HALF;
    pt.board_box(
        &pose,
        [-bh[0], -bh[1], 0.0],
        [bh[0], bh[1], geom::BOARD_TOP],
        Surface::Board,
        Surface::BoardSide,
    );
    // Sensor body: a short box under the board.
    let tz = -0.035;
    pt.board_box(
        &pose,
        [-0.02, -0.02, tz - pose.height],
        [0.02, 0.02, 0.0],
        Surface::Body,
        Surface::Body,
    );
    // Table plane (fixed in W, under the sensor stack).
    let tv = |x: f64, y: f64| Vtx {
        world: [x, y, tz],
        mat: [x, y, tz],
    };
    pt.quad(
        [tv(-0.3, -0.3), tv(0.3, -0.3), tv(0.3, 0.3), tv(-0.3, 0.3)],
        Surface::Table,
        0.0,
        false,
    );
}

/// The pad: top face with a triangular notch (the flap, drawn per frame), its sides, the
/// notch walls and the target patch at the bottom of the notch.
fn pad(pt: &mut Painter, rs: &RenderState) {
    let pose = rs.pose;
    let p = |x: f64, y: f64, z: f64| bv(&pose, x, y, z);
    let ph = geom::PAD_HALF;
    let (zt, zb) = (geom::PAD_TOP, geom::BOARD_TOP);
    let hy = geom::HINGE_Y;
    let hb = rs.flap_base / 2.0;
    let ty = hy - rs.flap_length;
    pt.quad(
        [
            p(-ph[0], hy, zt),
            p(ph[0], hy, zt),
            p(ph[0], ph[1], zt),
            p(-ph[0], ph[1], zt),
        ],
        Surface::PadTop,
        0.0,
        true,
    );
    for s in [-1.0, 1.0] {
        let a = p(s * ph[0], -ph[1], zt);
        let b = p(0.0, -ph[1], zt);
        let c = p(0.0, ty, zt);
        let d = p(s * hb, hy, zt);
        let e = p(s * ph[0], hy, zt);
        pt.tri([a, b, c], Surface::PadTop, 0.0, true);
        pt.tri([a, c, d], Surface::PadTop, 0.0, true);
        pt.tri([a, d, e], Surface::PadTop, 0.0, true);
        // Notch wall along the slanted edge.
        pt.quad(
            [
                p(0.0, ty, zt),
                p(s * hb, hy, zt),
                p(s * hb, hy, zb),
                p(0.0, ty, zb),
            ],
            Surface::NotchWall,
            0.0,
            false,
        );
    }
    // Notch wall under the hinge (seen once the flap is up).
    pt.quad(
        [p(-hb, hy, zt), p(hb, hy, zt), p(hb, hy, zb), p(-hb, hy, zb)],
        Surface::NotchWall,
        0.0,
        false,
    );
    // Pad sides.
    for (a, b) in [
        ((-ph[0], -ph[1]), (ph[0], -ph[1])),
        ((ph[0], -ph[1]), (ph[0], ph[1])),
        ((ph[0], ph[1]), (-ph[0], ph[1])),
        ((-ph[0], ph[1]), (-ph[0], -ph[1])),
    ] {
        pt.quad(
            [
                p(a.0, a.1, zb),
                p(b.0, b.1, zb),
                p(b.0, b.1, zt),
                p(a.0, a.1, zt),
            ],
            Surface::PadSide,
            0.0,
            false,
        );
    }
    // Target patch at the bottom of the notch.
    let z = zb + 0.0002;
    pt.tri(
        [
            p(-hb * 0.85, hy - 0.001, z),
            p(hb * 0.85, hy - 0.001, z),
            p(0.0, ty + 0.002, z),
        ],
        Surface::Target,
        0.0,
        true,
    );
}

/// A point of the flap in the board frame at angle `theta`: `x` across, `a` from the hinge
/// along the flap, `dn` along its normal (0 = top face).
fn flap_point(rs: &RenderState, x: f64, a: f64, dn: f64) -> V3 {
    let (s, c) = rs.flap_angle.sin_cos();
    // In the hinge plane: u = −y (flat direction), n = +z; both turned by θ about x.
    [
        x,
        geom::HINGE_Y - (a * c - dn * s),
        geom::PAD_TOP + a * s + dn * c,
    ]
}

/// The flap's top face in the board frame at its current angle.
fn flap_top_b(rs: &RenderState) -> [V3; 3] {
    let hb = rs.flap_base / 2.0;
    [
        flap_point(rs, -hb, 0.0, 0.0),
        flap_point(rs, hb, 0.0, 0.0),
        flap_point(rs, 0.0, rs.flap_length, 0.0),
    ]
}

/// The flap: a triangular slab turned about its hinge (at the pad top); each vertex keeps
/// its material point at rest, so texture and cut move with it.
pub(super) fn flap(fr: &mut Frame, rs: &RenderState) {
    let pose = rs.pose;
    let hy = geom::HINGE_Y;
    let t = geom::PAD_TOP - geom::BOARD_TOP;
    let hb = rs.flap_base / 2.0;
    let l = rs.flap_length;
    let v = |x: f64, a: f64, dn: f64| Vtx {
        world: pose.to_world(flap_point(rs, x, a, dn)),
        mat: [x, hy - a, geom::PAD_TOP + dn],
    };
    let top = [v(-hb, 0.0, 0.0), v(hb, 0.0, 0.0), v(0.0, l, 0.0)];
    let bot = [v(-hb, 0.0, -t), v(hb, 0.0, -t), v(0.0, l, -t)];
    // The flap is a closed slab (its hinge end is against the notch wall): only the faces
    // turned to the eye can show, so the others are not drawn at all.
    let eye = fr.cam.eye.pos;
    let mut centre = [0.0; 3];
    for p in top.iter().chain(bot.iter()) {
        centre = [
            centre[0] + p.world[0] / 6.0,
            centre[1] + p.world[1] / 6.0,
            centre[2] + p.world[2] / 6.0,
        ];
    }
    let seen = |f: &[Vtx]| {
        let n = cross(sub(f[1].world, f[0].world), sub(f[2].world, f[0].world));
        let out = sub(f[0].world, centre);
        let toward = sub(eye, f[0].world);
        // Outward normal (away from the slab's centre) against the direction to the eye.
        (dot(n, out) > 0.0) == (dot(n, toward) > 0.0)
    };
    let look = Look::new(fr.cam, rs);
    let mut pt = Painter { fr, look };
    if seen(&top) {
        pt.tri(top, Surface::FlapTop, 2e-4, false);
    } else {
        pt.tri(bot, Surface::FlapUnder, 2e-4, false);
    }
    for q in [
        [top[0], top[2], bot[2], bot[0]],
        [top[1], top[2], bot[2], bot[1]],
    ] {
        if seen(&q) {
            pt.quad(q, Surface::FlapCut, 2e-4, false);
        }
    }
}

/// The darkening the lifted flap puts on one upward-facing height of the board frame
/// (pad top or notch floor), sampled on a grid over the region around the flap: the form
/// factor is smooth there, and a grid keeps the per-frame cost to a few thousand samples
/// whatever the image size.
pub(super) struct AoGrid {
    x0: f32,
    y0: f32,
    inv_step: f32,
    nx: usize,
    ny: usize,
    /// Share of light left, per grid point (row-major, x fastest).
    k: Vec<f32>,
}

/// Grid steps of the occlusion samples on the notch floor (under the flap, where the
/// darkening changes fastest) and on the pad, m, at most (coarser for small images).
const AO_STEP_FLOOR: f64 = 0.00125;
const AO_STEP_PAD: f64 = 0.002;

impl AoGrid {
    /// Over `lo`..`hi` (board x, y) at height `z` every `step`, under the flap's top face
    /// `poly`; the darkening fades to none at the edge of the region `fade_lo`..`fade_hi`
    /// so that it leaves no seam.
    fn new(
        (lo, hi): ([f64; 2], [f64; 2]),
        (fade_lo, fade_hi): ([f64; 2], [f64; 2]),
        z: f64,
        (step, strength): (f64, f64),
        poly: &[V3; 3],
    ) -> AoGrid {
        let nx = ((hi[0] - lo[0]) / step).ceil() as usize + 2;
        let ny = ((hi[1] - lo[1]) / step).ceil() as usize + 2;
        let mut k = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let p = [lo[0] + i as f64 * step, lo[1] + j as f64 * step, z];
                let inside = (p[0] - fade_lo[0])
                    .min(fade_hi[0] - p[0])
                    .min(p[1] - fade_lo[1])
                    .min(fade_hi[1] - p[1])
                    .max(0.0);
                let f = form_factor(p, [0.0, 0.0, 1.0], poly)
                    * smoothstep(2.0 * inside / FLAP_AO_REACH);
                k.push((1.0 - strength * f).max(FLAP_AO_MIN) as f32);
            }
        }
        AoGrid {
            x0: lo[0] as f32,
            y0: lo[1] as f32,
            inv_step: (1.0 / step) as f32,
            nx,
            ny,
            k,
        }
    }

    /// Share of light left at board (x, y) in 1/256, bilinear between grid points; 256
    /// (all) outside the grid.
    fn at(&self, x: f32, y: f32) -> u32 {
        let (u, v) = ((x - self.x0) * self.inv_step, (y - self.y0) * self.inv_step);
        if u < 0.0 || v < 0.0 {
            return 256;
        }
        let (i, j) = (u as usize, v as usize);
        if i + 1 >= self.nx || j + 1 >= self.ny {
            return 256;
        }
        let (fu, fv) = (u - i as f32, v - j as f32);
        let r0 = &self.k[j * self.nx + i..j * self.nx + i + 2];
        let r1 = &self.k[(j + 1) * self.nx + i..(j + 1) * self.nx + i + 2];
        let top = r0[0] + (r0[1] - r0[0]) * fu;
        let bot = r1[0] + (r1[1] - r1[0]) * fu;
        ((top + (bot - top) * fv) * 256.0) as u32
    }
}

/// The lifted flap's darkening of the notch floor and of the pad, kept while the flap's
/// angle and the scene do not change (a held flap stays put for seconds).
#[derive(Default)]
pub(super) struct Occlusion {
    key: Option<[u64; 7]>,
    grids: Vec<AoGrid>,
    /// The region's pixels: x0, y0, x1, y1.
    px: [usize; 4],
}

impl Occlusion {
    /// Darkens, in `rgb`, the upward-facing background surfaces around the flap by the
    /// share of their sky the lifted flap hides (`surf`: what the background pass saw per
    /// pixel). A flat flap hides nothing.
    pub fn apply(&mut self, cam: &Camera, rgb: &mut [u8], surf: &[Surf], rs: &RenderState) {
        if rs.flap_angle.abs() < 1e-3 {
            return;
        }
        let key = [
            rs.flap_angle.to_bits(),
            rs.flap_length.to_bits(),
            rs.flap_base.to_bits(),
            rs.pose.x.to_bits(),
            rs.pose.y.to_bits(),
            rs.pose.yaw.to_bits(),
            rs.pose.height.to_bits(),
        ];
        if self.key != Some(key) {
            if !self.prepare(cam, rs) {
                return;
            }
            self.key = Some(key);
        }
        let zmid = (0.5 * (geom::BOARD_TOP + geom::PAD_TOP)) as f32;
        let [px0, py0, px1, py1] = self.px;
        for y in py0..=py1 {
            let row = y * cam.w;
            for (s, px) in surf[row + px0..=row + px1]
                .iter()
                .zip(rgb[3 * (row + px0)..3 * (row + px1 + 1)].chunks_exact_mut(3))
            {
                if !s.up {
                    continue;
                }
                let g = &self.grids[(s.mat[2] > zmid) as usize];
                // Share of light left, in 1/256.
                let k = g.at(s.mat[0], s.mat[1]);
                if k >= 256 {
                    continue;
                }
                for c in px {
                    *c = ((*c as u32 * k) >> 8) as u8;
                }
            }
        }
    }

    /// Samples the darkening for `rs` and finds the pixels it can reach; false if the
    /// region is not in front of the camera.
    fn prepare(&mut self, cam: &Camera, rs: &RenderState) -> bool {
        let o = Outline::of(rs);
        let poly = flap_top_b(rs);
        let m = FLAP_AO_REACH;
        // Past 90° the flap leans over the pad beyond the hinge.
        let back = rs.flap_length * (-rs.flap_angle.cos()).max(0.0);
        let lo = [o.a[0] - m, o.tip[1] - m];
        let hi = [o.b[0] + m, o.a[1] + back + m];
        // Floor only inside the notch (the board beyond the pad is out of the flap's reach).
        let floor = ([o.a[0], o.tip[1]], [o.b[0], o.a[1]]);
        // No finer than the pixels: a small image needs few samples.
        let hinge = rs.pose.to_world([0.0, geom::HINGE_Y, geom::PAD_TOP]);
        let px = norm(sub(hinge, cam.eye.pos)) / cam.f;
        let (floor_step, pad_step) = (AO_STEP_FLOOR.max(2.0 * px), AO_STEP_PAD.max(3.0 * px));
        self.grids = vec![
            AoGrid::new(
                floor,
                (lo, hi),
                geom::BOARD_TOP,
                (floor_step, FLAP_AO_FLOOR),
                &poly,
            ),
            AoGrid::new(
                (lo, hi),
                (lo, hi),
                geom::PAD_TOP,
                (pad_step, FLAP_AO_PAD),
                &poly,
            ),
        ];
        // The region's pixels: the box of its corners' projections at floor and pad height.
        let (mut px0, mut py0, mut px1, mut py1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for z in [geom::BOARD_TOP, geom::PAD_TOP] {
            for (x, y) in [
                (lo[0], lo[1]),
                (hi[0], lo[1]),
                (lo[0], hi[1]),
                (hi[0], hi[1]),
            ] {
                let Some((u, v, _)) = cam.project(rs.pose.to_world([x, y, z])) else {
                    return false;
                };
                (px0, py0, px1, py1) = (px0.min(u), py0.min(v), px1.max(u), py1.max(v));
            }
        }
        let cx = |u: f64, n: usize| u.clamp(0.0, n as f64 - 1.0) as usize;
        self.px = [
            cx(px0.floor(), cam.w),
            cx(py0.floor(), cam.h),
            cx(px1.ceil(), cam.w),
            cx(py1.ceil(), cam.h),
        ];
        true
    }
}

/// A unit vector across the shaft direction `d` (horizontal unless `d` is vertical).
fn across(d: V3) -> V3 {
    let c = cross(d, [0.0, 0.0, 1.0]);
    if norm(c) < 1e-6 {
        [1.0, 0.0, 0.0]
    } else {
        normalize(c)
    }
}

/// One instrument: the shaft from the RCM to the wrist, and the two jaws.
pub(super) fn instrument(fr: &mut Frame, rcm: V3, tip: V3, q: [f64; 6], jaw: f64) {
    let light = Light::new(&fr.cam.eye);
    let d = shaft_direction(q[0], q[1]);
    let jaw_len = 0.010;
    let wrist = [
        tip[0] - jaw_len * d[0],
        tip[1] - jaw_len * d[1],
        tip[2] - jaw_len * d[2],
    ];
    let start = lerp3(rcm, wrist, 0.0);
    stick(fr, &light, start, wrist, 0.0042, SHAFT, 0.07);
    // Jaws open in the plane spanned by d and a roll-dependent axis.
    let (sr, cr) = q[3].sin_cos();
    let a1 = across(d);
    let a2 = cross(d, a1);
    let ax = [
        cr * a1[0] + sr * a2[0],
        cr * a1[1] + sr * a2[1],
        cr * a1[2] + sr * a2[2],
    ];
    let half = (jaw.max(0.0) / 2.0).min(0.8);
    for sgn in [-1.0, 1.0] {
        let (sh, ch) = (half * sgn).sin_cos();
        let dir = [
            ch * d[0] + sh * ax[0],
            ch * d[1] + sh * ax[1],
            ch * d[2] + sh * ax[2],
        ];
        let end = [
            wrist[0] + jaw_len * dir[0],
            wrist[1] + jaw_len * dir[1],
            wrist[2] + jaw_len * dir[2],
        ];
        stick(fr, &light, wrist, end, 0.0012, JAW, 0.35);
    }
}

/// A camera-facing quad between two points, shaded as a cylinder (a cheap cylinder):
/// instruments cover much of the image and are drawn every frame, so the shading across
/// the cylinder is tabulated per stick and only scaled, per pixel, by the headlight's
/// attenuation (taken at the ends and interpolated along).
fn stick(fr: &mut Frame, light: &Light, a: V3, b: V3, radius: f64, col: V3, spec: f64) {
    const ACROSS: usize = 32;
    let axis = sub(b, a);
    let view = sub(lerp3(a, b, 0.5), fr.cam.eye.pos);
    let side = cross(axis, view);
    if norm(side) < 1e-12 {
        return;
    }
    let side = normalize(side);
    let o = [side[0] * radius, side[1] * radius, side[2] * radius];
    // Colour = base + att · slope (see `Light::cylinder`).
    let mut base = [[0.0f32; 3]; ACROSS];
    let mut slope = [[0.0f32; 3]; ACROSS];
    for i in 0..ACROSS {
        let t = 2.0 * (i as f64 + 0.5) / ACROSS as f64 - 1.0;
        let c0 = Light::cylinder(t, 0.0, col, spec);
        let c1 = Light::cylinder(t, 1.0, col, spec);
        for ch in 0..3 {
            base[i][ch] = (255.0 * c0[ch]) as f32;
            slope[i][ch] = (255.0 * (c1[ch] - c0[ch])) as f32;
        }
    }
    let corners = [
        [a[0] - o[0], a[1] - o[1], a[2] - o[2]],
        [a[0] + o[0], a[1] + o[1], a[2] + o[2]],
        [b[0] + o[0], b[1] + o[1], b[2] + o[2]],
        [b[0] - o[0], b[1] - o[1], b[2] - o[2]],
    ];
    let (att_a, att_b) = (light.attenuation_at(a), light.attenuation_at(b));
    // Attributes: across 0..1, attenuation.
    let attr = [[0.0, att_a], [1.0, att_a], [1.0, att_b], [0.0, att_b]];
    fr.quad_affine(corners, attr, 1e-4, move |u, att| {
        let i = ((u * ACROSS as f64) as usize).min(ACROSS - 1);
        let att = att as f32;
        let px = |ch: usize| (base[i][ch] + att * slope[i][ch]).clamp(0.0, 255.0) as u8;
        [px(0), px(1), px(2)]
    });
}
