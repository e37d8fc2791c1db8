//! Tissue mechanics in the board frame B: the stiffness and mass the material gives, the
//! pad / board contact under a tool tip, the flap's geometry, the pull of a grasped flap
//! and its fall once released.

use super::board::{geom, G};
use super::config::{Material, WorldConfig};
use crate::vec3::{cross, dot, sub};

/// Mechanical constants of an episode's tissue.
pub(super) struct Constants {
    /// Contact stiffness of the pad, N/m.
    pub contact_k: f64,
    /// Flap hinge stiffness, N·m/rad.
    pub hinge_k: f64,
    /// Flap mass, kg.
    pub flap_mass: f64,
}

/// The constants of `material` under `cfg`.
pub(super) fn constants(cfg: &WorldConfig, material: Material) -> Constants {
    let e_kpa = match material {
        Material::Seen => cfg.seen_kpa,
        Material::Unseen => cfg.unseen_kpa,
    };
    // Flat-punch indentation of an incompressible half-space: k = 2 E* a, E* = E/(1-ν²).
    let e_star = e_kpa * 1e3 / (1.0 - 0.25);
    let contact_k = 2.0 * e_star * cfg.indenter_radius_mm * 1e-3;
    let hinge_k = cfg.hinge_stiffness_seen * e_kpa / cfg.seen_kpa;
    let area = 0.5 * cfg.flap_base_mm * cfg.flap_length_mm * 1e-6;
    let flap_mass = area * cfg.flap_thickness_mm * 1e-3 * 1070.0;
    Constants {
        contact_k,
        hinge_k,
        flap_mass,
    }
}

/// Flap geometry in B: (hinge midpoint, unit flat direction hinge→tip).
pub(super) fn flap_frame() -> ([f64; 3], [f64; 3]) {
    ([0.0, geom::HINGE_Y, geom::PAD_TOP], [0.0, -1.0, 0.0])
}

/// Flap tip in B at angle `theta`.
pub(super) fn flap_tip_b(cfg: &WorldConfig, theta: f64) -> [f64; 3] {
    let (h, u) = flap_frame();
    let l = cfg.flap_length_mm * 1e-3;
    let (s, c) = theta.sin_cos();
    [h[0] + l * c * u[0], h[1] + l * c * u[1], h[2] + l * s]
}

/// True if the B-frame point (x, y) lies over the flap's triangular footprint.
fn in_flap_footprint(cfg: &WorldConfig, x: f64, y: f64) -> bool {
    let l = cfg.flap_length_mm * 1e-3;
    let half_base = 0.5 * cfg.flap_base_mm * 1e-3;
    // Distance from hinge along −y.
    let s = geom::HINGE_Y - y;
    if !(0.0..=l).contains(&s) {
        return false;
    }
    x.abs() <= half_base * (1.0 - s / l)
}

/// A tool tip against the pad or the board.
pub(super) struct Contact {
    /// The tip is over the pad.
    pub on_pad: bool,
    /// Penetration below the surface under the tip, m (≤ 0 or −∞: no contact).
    pub pen: f64,
    /// Force of the tool on the tissue in B, N (zero without contact).
    pub force: [f64; 3],
    /// Its torque about B's origin, N·m (`None` without contact).
    pub torque: Option<[f64; 3]>,
}

/// The contact of a tip at `tip_b` moving at `vel_b` (both in B); `lifted`: the flap is up,
/// so the pad under its footprint is a hole.
pub(super) fn surface_contact(
    cfg: &WorldConfig,
    contact_k: f64,
    tip_b: [f64; 3],
    vel_b: [f64; 3],
    lifted: bool,
) -> Contact {
    let on_pad = tip_b[0].abs() <= geom::PAD_HALF[0] && tip_b[1].abs() <= geom::PAD_HALF[1];
    let on_board = tip_b[0].abs() <= geom::BOARD_HALF[0] && tip_b[1].abs() <= geom::BOARD_HALF[1];
    let over_hole = lifted && in_flap_footprint(cfg, tip_b[0], tip_b[1]);
    let (surface, k) = if on_pad && !over_hole {
        (geom::PAD_TOP, contact_k)
    } else if on_board {
        (geom::BOARD_TOP, geom::BOARD_K)
    } else {
        (f64::NEG_INFINITY, 0.0)
    };
    let pen = surface - tip_b[2];
    let mut force = [0.0; 3];
    let mut torque = None;
    if pen > 0.0 {
        let fn_ = (k * pen - cfg.contact_damping * vel_b[2]).max(0.0);
        let vt = [vel_b[0], vel_b[1]];
        let vt_n = (vt[0] * vt[0] + vt[1] * vt[1]).sqrt();
        let reg = vt_n.max(1e-3);
        // Friction drags the tissue along the tool's sliding direction.
        let ft = cfg.friction * fn_ / reg;
        force = [ft * vt[0], ft * vt[1], -fn_];
        torque = Some(cross([tip_b[0], tip_b[1], surface], force));
    }
    Contact {
        on_pad,
        pen,
        force,
        torque,
    }
}

/// A grasped flap following the tip.
pub(super) struct Grip {
    /// Flap angle about the hinge, rad.
    pub theta: f64,
    /// Flap tip in B at that angle.
    pub flap_tip: [f64; 3],
    /// Pull of the jaws on the tissue in B, N.
    pub force: [f64; 3],
}

/// The flap held by jaws at `tip_b` (B): it turns about its hinge to follow the tip; the
/// jaws pull against the hinge stiffness, the flap's weight and the peel force.
pub(super) fn grip(cfg: &WorldConfig, hinge_k: f64, flap_mass: f64, tip_b: [f64; 3]) -> Grip {
    let (h, u) = flap_frame();
    let r = sub(tip_b, h);
    let ru = dot(r, u);
    let rz = r[2];
    let theta = rz.atan2(ru).clamp(0.0, 170f64.to_radians());
    let flap_tip = flap_tip_b(cfg, theta);
    let e = sub(tip_b, flap_tip);
    let l = cfg.flap_length_mm * 1e-3;
    let (s, c) = theta.sin_cos();
    let tangent = [-s * u[0], -s * u[1], c];
    let peel = cfg.peel_force_n * l * (-theta / cfg.peel_angle_deg.max(0.1).to_radians()).exp();
    let tau = hinge_k * theta + flap_mass * G * (l / 3.0) * c + peel;
    let force = [
        cfg.grip_stiffness * e[0] + tau / l * tangent[0],
        cfg.grip_stiffness * e[1] + tau / l * tangent[1],
        cfg.grip_stiffness * e[2] + tau / l * tangent[2],
    ];
    Grip {
        theta,
        flap_tip,
        force,
    }
}

/// A free flap's angle one tick of `dt` later: it falls back to rest with time constant
/// `tau_s`, snapping to flat below 1e-4 rad.
pub(super) fn flap_fall(angle: f64, dt: f64, tau_s: f64) -> f64 {
    let mut angle = angle;
    angle -= angle * (dt / tau_s).min(1.0);
    if angle < 1e-4 {
        angle = 0.0;
    }
    angle
}
