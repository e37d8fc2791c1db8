//! Copies of the world's state handed out under the lock: to the renderer and to the
//! control endpoint (ground truth).

use serde::Serialize;

use super::board::TissuePose;
use super::config::EpisodeSpec;
use super::judge::Tally;

/// Per arm for the renderer: (rcm, tip, measured joints, jaw).
pub type ArmPose = ([f64; 3], [f64; 3], [f64; 6], f64);

/// Data the renderer needs, copied out under the lock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderState {
    /// Tissue pose.
    pub pose: TissuePose,
    /// Flap angle, rad.
    pub flap_angle: f64,
    /// Flap length and base, m.
    pub flap_length: f64,
    /// Flap base width, m.
    pub flap_base: f64,
    /// Per arm: rcm, tip, measured joints, jaw.
    pub arms: [ArmPose; 2],
}

/// Ground truth, for the control endpoint.
#[derive(Clone, Debug, Serialize)]
pub struct GroundTruth {
    /// Episode time, s.
    pub t: f64,
    /// Physics tick.
    pub tick: u64,
    /// Episode spec.
    pub episode: EpisodeSpec,
    /// Drawn tissue pose.
    pub pose: TissuePose,
    /// Flap angle, degrees.
    pub flap_angle_deg: f64,
    /// Flap tip in W (where to grasp), m.
    pub flap_tip: [f64; 3],
    /// Hinge midpoint in W, m.
    pub hinge_mid: [f64; 3],
    /// Hinge axis in W (unit).
    pub hinge_axis: [f64; 3],
    /// Unit vector in W from hinge to tip when the flap lies flat.
    pub flap_dir: [f64; 3],
    /// Pad top surface height in W, m.
    pub pad_top_z: f64,
    /// Arm index holding the flap (0 = PSM1, 1 = PSM2).
    pub grasped_by: Option<usize>,
    /// Arms.
    pub arms: Vec<ArmTruth>,
    /// Contact force on the tissue in W, N.
    pub force_world: [f64; 3],
    /// |F|, N.
    pub force_norm: f64,
    /// Noise-free sensor wrench in B (N, N·m), including the board's weight.
    pub sensor_wrench: [f64; 6],
    /// Judge tallies.
    pub tally: Tally,
}

/// Per-arm ground truth.
#[derive(Clone, Debug, Serialize)]
pub struct ArmTruth {
    /// "PSM1" / "PSM2".
    pub name: &'static str,
    /// RCM in W.
    pub rcm: [f64; 3],
    /// Tool tip in W.
    pub tip: [f64; 3],
    /// Measured joints.
    pub measured: [f64; 6],
    /// Setpoint.
    pub setpoint: [f64; 6],
    /// Jaw.
    pub jaw: f64,
    /// "ENABLED" or "FAULT".
    pub state: &'static str,
}
