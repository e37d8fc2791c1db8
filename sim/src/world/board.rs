//! The board (= sensor frame B): its fixed geometry, the pose drawn for an episode, and
//! the wrench the board puts on the sensor.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::EpisodeSpec;

/// Gravity, m/s² (the board's and the flap's weight).
pub(super) const G: f64 = 9.81;

/// Board geometry in B (fixed; not configurable to keep the renderer simple).
pub mod geom {
    /// Board half extents (x, y), m.
    pub const BOARD_HALF: [f64; 2] = [0.05, 0.04];
    /// Board top surface height above the sensor face, m.
    pub const BOARD_TOP: f64 = 0.005;
    /// Tissue pad half extents (x, y), m.
    pub const PAD_HALF: [f64; 2] = [0.03, 0.02];
    /// Pad top surface height above the sensor face, m.
    pub const PAD_TOP: f64 = 0.010;
    /// Hinge line of the flap: y coordinate in B (hinge along x).
    pub const HINGE_Y: f64 = 0.010;
    /// Contact stiffness of the rigid board, N/m.
    pub const BOARD_K: f64 = 20000.0;
}

/// Tissue pose drawn for an episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TissuePose {
    /// Board (sensor) origin in W, m.
    pub x: f64,
    /// Board origin y in W, m.
    pub y: f64,
    /// Board yaw about W z, rad.
    pub yaw: f64,
    /// Height offset of the whole board + sensor stack, m.
    pub height: f64,
}

impl TissuePose {
    /// Draws a pose from the spec's seed and ranges.
    pub fn draw(spec: &EpisodeSpec) -> TissuePose {
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let r = &spec.ranges;
        let mut u = |lo: f64, hi: f64| {
            if !lo.is_finite() || !hi.is_finite() {
                0.0
            } else if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        TissuePose {
            x: u(r.x_mm[0], r.x_mm[1]) * 1e-3,
            y: u(r.y_mm[0], r.y_mm[1]) * 1e-3,
            yaw: u(r.yaw_deg[0], r.yaw_deg[1]).to_radians(),
            height: u(r.height_mm[0], r.height_mm[1]) * 1e-3,
        }
    }

    /// B → W for a point.
    pub fn to_world(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [
            self.x + c * p[0] - s * p[1],
            self.y + s * p[0] + c * p[1],
            self.height + p[2],
        ]
    }

    /// W → B for a point.
    pub fn to_board(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        let d = [p[0] - self.x, p[1] - self.y];
        [
            c * d[0] + s * d[1],
            -s * d[0] + c * d[1],
            p[2] - self.height,
        ]
    }

    /// W → B for a vector.
    pub fn vec_to_board(&self, v: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
    }

    /// B → W for a vector.
    pub fn vec_to_world(&self, v: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
    }
}

/// The sensor wrench [Fx, Fy, Fz, Tx, Ty, Tz] in B with no tool touching: the board's weight.
pub(super) fn resting_wrench(board_mass_kg: f64) -> [f64; 6] {
    let weight = board_mass_kg * G;
    [0.0, 0.0, -weight, 0.0, 0.0, 0.0]
}

/// The sensor wrench in B under a tool load (force on the tissue and its torque about B's
/// origin): the sensor feels what the board transmits, tool load plus the board's weight.
pub(super) fn sensor_wrench(board_mass_kg: f64, force_b: [f64; 3], torque_b: [f64; 3]) -> [f64; 6] {
    let weight = board_mass_kg * G;
    [
        force_b[0],
        force_b[1],
        force_b[2] - weight,
        torque_b[0],
        torque_b[1],
        torque_b[2],
    ]
}
