//! A small perspective rasteriser that draws the phantom as a stereo endoscope sees it:
//! triangles with a z-buffer into an RGB buffer, shaded per pixel under the endoscope's
//! own light, with the flap's cut, a silicone texture and the shading a lifted flap
//! leaves (see [`scene`] for what is drawn and how it looks). The static part of the
//! scene (table, board, pad with its notch and cut, the target patch under the flap) is
//! rendered once per episode and eye and cached (with the flat flap drawn into a second
//! copy, the still scene before the grasp); each frame only copies one, and, once the flap
//! is up, darkens what it hides from the sky and draws it; then the instruments. Frames
//! are deterministic: the same state gives the same bytes.
//!
//! - [`camera`]: the eyes, the endoscope light, the projection;
//! - [`raster`]: triangles into the buffers;
//! - [`shade`]: lighting and occlusion;
//! - [`texture`]: the procedural surface texture.

mod camera;
mod raster;
mod scene;
mod shade;
mod texture;

pub use camera::Eye;

use crate::vec3::norm;
use crate::world::RenderState;
use camera::Camera;
use raster::{Frame, Surf};

type V3 = [f64; 3];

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

/// Renderer with its buffers, for one eye.
pub struct Renderer {
    cam: Camera,
    /// Output RGB, `w*h*3`.
    pub rgb: Vec<u8>,
    z: Vec<f32>,
    bg_rgb: Vec<u8>,
    bg_z: Vec<f32>,
    bg_surf: Vec<Surf>,
    /// What the cached background was drawn for: pose and flap size.
    bg_key: Option<[u64; 6]>,
    /// The background with the flap lying flat in it (most frames before the grasp), once
    /// needed.
    flat_rgb: Vec<u8>,
    flat_z: Vec<f32>,
    flat_ok: bool,
    occlusion: scene::Occlusion,
}

impl Renderer {
    /// A renderer of `w`×`h` px with horizontal field of view `hfov_deg`.
    pub fn new(w: u32, h: u32, hfov_deg: f64, eye: Eye) -> Renderer {
        let cam = Camera::new(w, h, hfov_deg, eye);
        let n = cam.w * cam.h;
        Renderer {
            cam,
            rgb: vec![0; n * 3],
            z: vec![0.0; n],
            bg_rgb: vec![0; n * 3],
            bg_z: vec![0.0; n],
            bg_surf: vec![Surf::default(); n],
            bg_key: None,
            flat_rgb: Vec::new(),
            flat_z: Vec::new(),
            flat_ok: false,
            occlusion: scene::Occlusion::default(),
        }
    }

    /// Width, height.
    pub fn size(&self) -> (usize, usize) {
        (self.cam.w, self.cam.h)
    }

    /// The pixel (column, row) a world point projects into, `None` off the image or
    /// behind the lens.
    pub fn pixel_of(&self, p: [f64; 3]) -> Option<(usize, usize)> {
        let (x, y, _) = self.cam.project(p)?;
        if x < 0.0 || y < 0.0 || x >= self.cam.w as f64 || y >= self.cam.h as f64 {
            return None;
        }
        Some((x as usize, y as usize))
    }

    /// Renders a frame into `self.rgb`.
    pub fn render(&mut self, rs: &RenderState) {
        let key = [
            rs.pose.x.to_bits(),
            rs.pose.y.to_bits(),
            rs.pose.yaw.to_bits(),
            rs.pose.height.to_bits(),
            rs.flap_length.to_bits(),
            rs.flap_base.to_bits(),
        ];
        if self.bg_key != Some(key) {
            let mut fr = Frame {
                cam: &self.cam,
                rgb: &mut self.bg_rgb,
                z: &mut self.bg_z,
                surf: Some(&mut self.bg_surf),
            };
            scene::background(&mut fr, rs);
            self.bg_key = Some(key);
            self.flat_ok = false;
        }
        if rs.flap_angle == 0.0 {
            // A flat flap is part of the still scene: drawn once, copied after.
            if !self.flat_ok {
                self.flat_rgb.clone_from(&self.bg_rgb);
                self.flat_z.clone_from(&self.bg_z);
                let mut fr = Frame {
                    cam: &self.cam,
                    rgb: &mut self.flat_rgb,
                    z: &mut self.flat_z,
                    surf: None,
                };
                scene::flap(&mut fr, rs);
                self.flat_ok = true;
            }
            self.rgb.copy_from_slice(&self.flat_rgb);
            self.z.copy_from_slice(&self.flat_z);
        } else {
            self.rgb.copy_from_slice(&self.bg_rgb);
            self.z.copy_from_slice(&self.bg_z);
            self.occlusion
                .apply(&self.cam, &mut self.rgb, &self.bg_surf, rs);
            let mut fr = Frame {
                cam: &self.cam,
                rgb: &mut self.rgb,
                z: &mut self.z,
                surf: None,
            };
            scene::flap(&mut fr, rs);
        }
        let mut fr = Frame {
            cam: &self.cam,
            rgb: &mut self.rgb,
            z: &mut self.z,
            surf: None,
        };
        for (rcm, tip, q, jaw) in rs.arms {
            scene::instrument(&mut fr, rcm, tip, q, jaw);
        }
    }
}

/// The endoscope's default pose: between and behind the PSMs, looking down at the board.
pub fn default_eye() -> Eye {
    Eye::look_at([0.02, -0.10, 0.20], [0.0, 0.0, 0.008])
}
