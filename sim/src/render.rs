//! A small perspective rasteriser: flat-shaded triangles with a z-buffer into an RGB
//! buffer. The static part of the scene (table, board, pad with its notch, the target
//! patch under the flap) is rendered once per episode and eye and cached; each frame
//! only copies it and draws the flap and the instruments.

use crate::vec3::{cross, dot, norm, sub};
use crate::world::{geom, shaft_direction, RenderState, TissuePose};

type V3 = [f64; 3];

/// A pinhole camera looking at a target.
#[derive(Clone, Copy, Debug)]
pub struct Eye {
    pos: V3,
    right: V3,
    down: V3,
    fwd: V3,
}

impl Eye {
    /// Camera at `pos` looking at `target`, world z up.
    pub fn look_at(pos: V3, target: V3) -> Eye {
        let fwd = normalize(sub(target, pos));
        let right = normalize(cross(fwd, [0.0, 0.0, 1.0]));
        let down = cross(fwd, right);
        Eye {
            pos,
            right,
            down,
            fwd,
        }
    }

    /// The same camera shifted along its right axis by `dx` metres.
    pub fn shifted(&self, dx: f64) -> Eye {
        let mut e = *self;
        e.pos = [
            self.pos[0] + dx * self.right[0],
            self.pos[1] + dx * self.right[1],
            self.pos[2] + dx * self.right[2],
        ];
        e
    }
}

fn normalize(v: V3) -> V3 {
    let n = norm(v).max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

fn lerp3(a: V3, b: V3, t: f64) -> V3 {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Colours (linear-ish sRGB, 0..1).
const TABLE: V3 = [0.16, 0.18, 0.22];
const BOARD: V3 = [0.82, 0.82, 0.78];
const BOARD_SIDE: V3 = [0.55, 0.55, 0.52];
const PAD: V3 = [0.90, 0.62, 0.55];
const PAD_SIDE: V3 = [0.75, 0.48, 0.42];
const TARGET: V3 = [0.62, 0.08, 0.10];
const FLAP_UNDER: V3 = [0.80, 0.45, 0.40];
const SHAFT: V3 = [0.22, 0.22, 0.25];
const JAW: V3 = [0.78, 0.78, 0.80];
const LIGHT: V3 = [0.26726, -0.53452, 0.80178];

/// Renderer with its buffers, for one eye.
pub struct Renderer {
    w: usize,
    h: usize,
    f: f64,
    eye: Eye,
    /// Output RGB, `w*h*3`.
    pub rgb: Vec<u8>,
    z: Vec<f32>,
    bg_rgb: Vec<u8>,
    bg_z: Vec<f32>,
    bg_key: Option<[u64; 4]>,
}

impl Renderer {
    /// A renderer of `w`×`h` px with horizontal field of view `hfov_deg`.
    pub fn new(w: u32, h: u32, hfov_deg: f64, eye: Eye) -> Renderer {
        let (w, h) = (w.max(16) as usize, h.max(16) as usize);
        let f = (w as f64 / 2.0) / (hfov_deg.clamp(5.0, 150.0).to_radians() / 2.0).tan();
        Renderer {
            w,
            h,
            f,
            eye,
            rgb: vec![0; w * h * 3],
            z: vec![0.0; w * h],
            bg_rgb: vec![0; w * h * 3],
            bg_z: vec![0.0; w * h],
            bg_key: None,
        }
    }

    /// Width, height.
    pub fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    fn project(&self, p: V3) -> Option<(f64, f64, f64)> {
        let d = sub(p, self.eye.pos);
        let zc = dot(d, self.eye.fwd);
        if zc < 1e-3 {
            return None;
        }
        let x = dot(d, self.eye.right);
        let y = dot(d, self.eye.down);
        Some((
            self.w as f64 / 2.0 + self.f * x / zc,
            self.h as f64 / 2.0 + self.f * y / zc,
            1.0 / zc,
        ))
    }

    fn shade(&self, a: V3, b: V3, c: V3, col: V3) -> [u8; 3] {
        let mut n = normalize(cross(sub(b, a), sub(c, a)));
        // Two-sided: face the camera.
        if dot(n, sub(self.eye.pos, a)) < 0.0 {
            n = [-n[0], -n[1], -n[2]];
        }
        let l = 0.45 + 0.55 * dot(n, LIGHT).max(0.0);
        [
            (col[0] * l * 255.0).clamp(0.0, 255.0) as u8,
            (col[1] * l * 255.0).clamp(0.0, 255.0) as u8,
            (col[2] * l * 255.0).clamp(0.0, 255.0) as u8,
        ]
    }

    fn tri(&mut self, a: V3, b: V3, c: V3, col: V3, bias: f32) {
        let rgb = self.shade(a, b, c, col);
        self.tri_rgb(a, b, c, rgb, bias);
    }

    fn quad(&mut self, a: V3, b: V3, c: V3, d: V3, col: V3, bias: f32) {
        self.tri(a, b, c, col, bias);
        self.tri(a, c, d, col, bias);
    }

    /// A box in board coordinates (x0..x1, y0..y1, z0..z1).
    fn board_box(&mut self, pose: &TissuePose, lo: V3, hi: V3, top: V3, side: V3) {
        let p = |x: f64, y: f64, z: f64| pose.to_world([x, y, z]);
        let (x0, y0, z0) = (lo[0], lo[1], lo[2]);
        let (x1, y1, z1) = (hi[0], hi[1], hi[2]);
        self.quad(
            p(x0, y0, z1),
            p(x1, y0, z1),
            p(x1, y1, z1),
            p(x0, y1, z1),
            top,
            0.0,
        );
        self.quad(
            p(x0, y0, z0),
            p(x1, y0, z0),
            p(x1, y0, z1),
            p(x0, y0, z1),
            side,
            0.0,
        );
        self.quad(
            p(x0, y1, z0),
            p(x1, y1, z0),
            p(x1, y1, z1),
            p(x0, y1, z1),
            side,
            0.0,
        );
        self.quad(
            p(x0, y0, z0),
            p(x0, y1, z0),
            p(x0, y1, z1),
            p(x0, y0, z1),
            side,
            0.0,
        );
        self.quad(
            p(x1, y0, z0),
            p(x1, y1, z0),
            p(x1, y1, z1),
            p(x1, y0, z1),
            side,
            0.0,
        );
    }

    fn render_background(&mut self, rs: &RenderState) {
        for px in self.rgb.chunks_exact_mut(3) {
            px[0] = (TABLE[0] * 255.0) as u8;
            px[1] = (TABLE[1] * 255.0) as u8;
            px[2] = (TABLE[2] * 255.0) as u8;
        }
        self.z.fill(0.0);
        let pose = rs.pose;
        // Table plane (fixed in W, under the sensor stack).
        let tz = -0.035;
        self.quad(
            [-0.3, -0.3, tz],
            [0.3, -0.3, tz],
            [0.3, 0.3, tz],
            [-0.3, 0.3, tz],
            TABLE,
            0.0,
        );
        // Sensor body: a short box under the board.
        self.board_box(
            &pose,
            [-0.02, -0.02, tz - pose.height],
            [0.02, 0.02, 0.0],
            BOARD_SIDE,
            [0.35, 0.35, 0.38],
        );
        let bh = geom::BOARD_HALF;
        self.board_box(
            &pose,
            [-bh[0], -bh[1], 0.0],
            [bh[0], bh[1], geom::BOARD_TOP],
            BOARD,
            BOARD_SIDE,
        );
        self.pad(rs);
    }

    /// The pad: top face with a triangular notch (the flap, drawn per frame), its sides
    /// and the target patch at the bottom of the notch.
    fn pad(&mut self, rs: &RenderState) {
        let pose = rs.pose;
        let p = |x: f64, y: f64, z: f64| pose.to_world([x, y, z]);
        let ph = geom::PAD_HALF;
        let (zt, zb) = (geom::PAD_TOP, geom::BOARD_TOP);
        let hy = geom::HINGE_Y;
        let hb = rs.flap_base / 2.0;
        let ty = hy - rs.flap_length;
        self.quad(
            p(-ph[0], hy, zt),
            p(ph[0], hy, zt),
            p(ph[0], ph[1], zt),
            p(-ph[0], ph[1], zt),
            PAD,
            0.0,
        );
        for s in [-1.0, 1.0] {
            let a = p(s * ph[0], -ph[1], zt);
            let b = p(0.0, -ph[1], zt);
            let c = p(0.0, ty, zt);
            let d = p(s * hb, hy, zt);
            let e = p(s * ph[0], hy, zt);
            self.tri(a, b, c, PAD, 0.0);
            self.tri(a, c, d, PAD, 0.0);
            self.tri(a, d, e, PAD, 0.0);
            // Notch wall along the slanted edge.
            self.quad(
                p(0.0, ty, zt),
                p(s * hb, hy, zt),
                p(s * hb, hy, zb),
                p(0.0, ty, zb),
                PAD_SIDE,
                0.0,
            );
        }
        // Pad sides.
        for (a, b) in [
            ((-ph[0], -ph[1]), (ph[0], -ph[1])),
            ((ph[0], -ph[1]), (ph[0], ph[1])),
            ((ph[0], ph[1]), (-ph[0], ph[1])),
            ((-ph[0], ph[1]), (-ph[0], -ph[1])),
        ] {
            self.quad(
                p(a.0, a.1, zb),
                p(b.0, b.1, zb),
                p(b.0, b.1, zt),
                p(a.0, a.1, zt),
                PAD_SIDE,
                0.0,
            );
        }
        // Target patch at the bottom of the notch.
        let z = zb + 0.0002;
        self.tri(
            p(-hb * 0.85, hy - 0.001, z),
            p(hb * 0.85, hy - 0.001, z),
            p(0.0, ty + 0.002, z),
            TARGET,
            0.0,
        );
    }

    /// Renders a frame into `self.rgb`.
    pub fn render(&mut self, rs: &RenderState) {
        let key = [
            rs.pose.x.to_bits(),
            rs.pose.y.to_bits(),
            rs.pose.yaw.to_bits(),
            rs.pose.height.to_bits(),
        ];
        if self.bg_key != Some(key) {
            self.render_background(rs);
            self.bg_rgb.copy_from_slice(&self.rgb);
            self.bg_z.copy_from_slice(&self.z);
            self.bg_key = Some(key);
        } else {
            self.rgb.copy_from_slice(&self.bg_rgb);
            self.z.copy_from_slice(&self.bg_z);
        }
        self.flap(rs);
        for (rcm, tip, q, jaw) in rs.arms {
            self.instrument(rcm, tip, q, jaw);
        }
    }

    /// The flap: a triangular slab rotated about its hinge (at the pad top).
    fn flap(&mut self, rs: &RenderState) {
        let pose = rs.pose;
        let th = rs.flap_angle;
        let (s, c) = th.sin_cos();
        let hy = geom::HINGE_Y;
        let zt = geom::PAD_TOP;
        let t = zt - geom::BOARD_TOP;
        let hb = rs.flap_base / 2.0;
        let l = rs.flap_length;
        // In the hinge plane: u = −y (flat direction), n = +z; rotate both by θ about x.
        let rot = |a: f64, dn: f64| -> (f64, f64) {
            // a along u, dn along n, returns (y, z) offsets
            (-(a * c - dn * s), a * s + dn * c)
        };
        let pt = |x: f64, a: f64, dn: f64| {
            let (dy, dz) = rot(a, dn);
            pose.to_world([x, hy + dy, zt + dz])
        };
        let top = [pt(-hb, 0.0, 0.0), pt(hb, 0.0, 0.0), pt(0.0, l, 0.0)];
        let bot = [pt(-hb, 0.0, -t), pt(hb, 0.0, -t), pt(0.0, l, -t)];
        self.tri(top[0], top[1], top[2], PAD, 2e-4);
        self.tri(bot[0], bot[1], bot[2], FLAP_UNDER, 2e-4);
        self.quad(top[0], top[2], bot[2], bot[0], PAD_SIDE, 2e-4);
        self.quad(top[1], top[2], bot[2], bot[1], PAD_SIDE, 2e-4);
    }

    /// One instrument: the shaft from the RCM to the wrist, and the two jaws.
    fn instrument(&mut self, rcm: V3, tip: V3, q: [f64; 6], jaw: f64) {
        let d = shaft_direction(q[0], q[1]);
        let jaw_len = 0.010;
        let wrist = [
            tip[0] - jaw_len * d[0],
            tip[1] - jaw_len * d[1],
            tip[2] - jaw_len * d[2],
        ];
        let start = lerp3(rcm, wrist, 0.0);
        self.stick(start, wrist, 0.0042, SHAFT);
        // Jaws open in the plane spanned by d and a roll-dependent axis.
        let (sr, cr) = q[3].sin_cos();
        let a1 = normalize(cross(d, [0.0, 0.0, 1.0]));
        let a1 = if norm(cross(d, [0.0, 0.0, 1.0])) < 1e-6 {
            [1.0, 0.0, 0.0]
        } else {
            a1
        };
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
            self.stick(wrist, end, 0.0012, JAW);
        }
    }

    /// A camera-facing quad between two points (a cheap cylinder).
    fn stick(&mut self, a: V3, b: V3, radius: f64, col: V3) {
        let axis = sub(b, a);
        let view = sub(lerp3(a, b, 0.5), self.eye.pos);
        let side = cross(axis, view);
        if norm(side) < 1e-12 {
            return;
        }
        let side = normalize(side);
        let o = [side[0] * radius, side[1] * radius, side[2] * radius];
        let p0 = [a[0] - o[0], a[1] - o[1], a[2] - o[2]];
        let p1 = [a[0] + o[0], a[1] + o[1], a[2] + o[2]];
        let p2 = [b[0] + o[0], b[1] + o[1], b[2] + o[2]];
        let p3 = [b[0] - o[0], b[1] - o[1], b[2] - o[2]];
        let rgb = [
            (col[0] * 255.0) as u8,
            (col[1] * 255.0) as u8,
            (col[2] * 255.0) as u8,
        ];
        self.tri_rgb(p0, p1, p2, rgb, 1e-4);
        self.tri_rgb(p0, p2, p3, rgb, 1e-4);
    }

    fn tri_rgb(&mut self, a: V3, b: V3, c: V3, rgb: [u8; 3], bias: f32) {
        let (Some(pa), Some(pb), Some(pc)) = (self.project(a), self.project(b), self.project(c))
        else {
            return;
        };
        let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
        if area.abs() < 1e-9 {
            return;
        }
        let minx = pa.0.min(pb.0).min(pc.0).floor().max(0.0) as usize;
        let maxx = (pa.0.max(pb.0).max(pc.0).ceil() as isize).min(self.w as isize - 1);
        let miny = pa.1.min(pb.1).min(pc.1).floor().max(0.0) as usize;
        let maxy = (pa.1.max(pb.1).max(pc.1).ceil() as isize).min(self.h as isize - 1);
        if maxx < 0 || maxy < 0 {
            return;
        }
        let inv = 1.0 / area;
        for y in miny..=maxy as usize {
            let py = y as f64 + 0.5;
            for x in minx..=maxx as usize {
                let px = x as f64 + 0.5;
                let w0 = ((pb.0 - px) * (pc.1 - py) - (pb.1 - py) * (pc.0 - px)) * inv;
                let w1 = ((pc.0 - px) * (pa.1 - py) - (pc.1 - py) * (pa.0 - px)) * inv;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let iz = (w0 * pa.2 + w1 * pb.2 + w2 * pc.2) as f32 + bias;
                let i = y * self.w + x;
                if iz > self.z[i] {
                    self.z[i] = iz;
                    self.rgb[3 * i..3 * i + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
}

/// The endoscope's default pose: between and behind the PSMs, looking down at the board.
pub fn default_eye() -> Eye {
    Eye::look_at([0.02, -0.10, 0.20], [0.0, 0.0, 0.008])
}
