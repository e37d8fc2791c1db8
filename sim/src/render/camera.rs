//! The endoscope's eyes: a pinhole camera per eye, the light the endoscope carries at its
//! tip (one light, shared by both eyes of the stereo pair), and the projection of world
//! points to pixels.

use super::{normalize, V3};
use crate::vec3::{cross, dot, sub};

/// A pinhole camera looking at a target, and the endoscope light it is mounted with.
#[derive(Clone, Copy, Debug)]
pub struct Eye {
    pub(super) pos: V3,
    right: V3,
    down: V3,
    fwd: V3,
    /// The light at the endoscope tip: stays put when the eye is shifted, so that both
    /// eyes of a stereo pair see the scene under the same light.
    pub(super) light: V3,
}

impl Eye {
    /// Camera at `pos` looking at `target`, world z up; the light sits at `pos`.
    pub fn look_at(pos: V3, target: V3) -> Eye {
        let fwd = normalize(sub(target, pos));
        let right = normalize(cross(fwd, [0.0, 0.0, 1.0]));
        let down = cross(fwd, right);
        Eye {
            pos,
            right,
            down,
            fwd,
            light: pos,
        }
    }

    /// The same camera shifted along its right axis by `dx` metres (the light does not
    /// move: it belongs to the endoscope, not to one eye).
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

/// An eye with its image size and focal length in pixels.
#[derive(Clone, Copy, Debug)]
pub(super) struct Camera {
    pub eye: Eye,
    pub w: usize,
    pub h: usize,
    /// Focal length, px.
    pub f: f64,
}

impl Camera {
    /// `w`×`h` px (at least 16 each) with horizontal field of view `hfov_deg`.
    pub fn new(w: u32, h: u32, hfov_deg: f64, eye: Eye) -> Camera {
        let (w, h) = (w.max(16) as usize, h.max(16) as usize);
        let f = (w as f64 / 2.0) / (hfov_deg.clamp(5.0, 150.0).to_radians() / 2.0).tan();
        Camera { eye, w, h, f }
    }

    /// Pixel coordinates (x right, y down; pixel centres at +0.5) and inverse depth of a
    /// world point, `None` behind or too close to the lens.
    pub fn project(&self, p: V3) -> Option<(f64, f64, f64)> {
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
}
