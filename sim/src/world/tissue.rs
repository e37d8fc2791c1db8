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
    /// Young's modulus of the material, Pa.
    pub modulus_pa: f64,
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
        modulus_pa: e_kpa * 1e3,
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

/// Where the jaws hold the flap: the material point they closed on, in the flap's rest
/// frame, and the stiffness of the silicone between it and the hinge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Hold {
    /// Distance from the hinge along the flap's flat direction, m.
    pub along: f64,
    /// Offset along the hinge axis, m.
    pub across: f64,
    /// Pull per metre the held point is drawn off its place on the turning flap, N/m.
    pub k: f64,
}

/// Length of flap the closed jaws cover, m: the strip that stretches ends at their
/// proximal edge, half of it behind the point they closed on.
const JAW_BITE_M: f64 = 4e-3;

/// The hold of jaws closing at `tip_b` (B) on a flap of Young's modulus `modulus_pa`.
///
/// The flap is a triangle (base `b` at the hinge, length `L`, thickness `t`), so the
/// strip between the hinge and the jaws narrows towards them: its axial stiffness is
/// `E·t·b / (L·ln(L/δ))`, δ the flap length left beyond the jaws' proximal edge. That
/// strip and the tissue squeezed between the jaws (`grip_stiffness`) act in series.
/// E is the paper's "100 % modulus" (§III-C: 55 kPa seen, 151 kPa unseen; Smooth-On's
/// figure, the stress at 100 % stretch), taken as linear up to there. With jaws at the
/// tip the seen flap gives 75 N/m (63 N/m with the jaws in series), the unseen 206
/// (136); an inextensible flap made every millimetre off the hinge arc cost 0.4 N on
/// both.
pub(super) fn hold_at(cfg: &WorldConfig, modulus_pa: f64, tip_b: [f64; 3]) -> Hold {
    let (h, u) = flap_frame();
    let axis = cross(u, [0.0, 0.0, 1.0]);
    let r = sub(tip_b, h);
    let along = dot(r, u);
    let across = dot(r, axis);
    let l = cfg.flap_length_mm * 1e-3;
    let b = cfg.flap_base_mm * 1e-3;
    let t = cfg.flap_thickness_mm * 1e-3;
    let delta = (l - along + 0.5 * JAW_BITE_M).clamp(0.5 * JAW_BITE_M, l);
    let k_flap = if delta >= l {
        f64::INFINITY
    } else {
        modulus_pa * t * b / (l * (l / delta).ln())
    };
    let k = 1.0 / (1.0 / cfg.grip_stiffness + 1.0 / k_flap);
    Hold { along, across, k }
}

/// A grasped flap following the tip.
pub(super) struct Grip {
    /// Flap angle about the hinge, rad.
    pub theta: f64,
    /// The held material point in B at that angle.
    pub anchor: [f64; 3],
    /// Pull of the jaws on the tissue in B, N.
    pub force: [f64; 3],
}

/// The flap held by jaws at `tip_b` (B): it turns about its hinge to follow the tip; the
/// jaws pull against the stretch of the flap, the hinge stiffness, the flap's weight and
/// the peel force.
pub(super) fn grip(
    cfg: &WorldConfig,
    hinge_k: f64,
    flap_mass: f64,
    hold: &Hold,
    tip_b: [f64; 3],
) -> Grip {
    let (h, u) = flap_frame();
    let axis = cross(u, [0.0, 0.0, 1.0]);
    let r = sub(tip_b, h);
    let ru = dot(r, u);
    let rz = r[2];
    let theta = rz.atan2(ru).clamp(0.0, 170f64.to_radians());
    let (s, c) = theta.sin_cos();
    let anchor = [
        h[0] + hold.across * axis[0] + hold.along * c * u[0],
        h[1] + hold.across * axis[1] + hold.along * c * u[1],
        h[2] + hold.across * axis[2] + hold.along * s,
    ];
    let e = sub(tip_b, anchor);
    let l = cfg.flap_length_mm * 1e-3;
    let tangent = [-s * u[0], -s * u[1], c];
    let peel = cfg.peel_force_n * l * (-theta / cfg.peel_angle_deg.max(0.1).to_radians()).exp();
    let tau = hinge_k * theta + flap_mass * G * (l / 3.0) * c + peel;
    // The torque about the hinge is carried at the held point's lever.
    let lever = hold.along.max(0.25 * l);
    let force = [
        hold.k * e[0] + tau / lever * tangent[0],
        hold.k * e[1] + tau / lever * tangent[1],
        hold.k * e[2] + tau / lever * tangent[2],
    ];
    Grip {
        theta,
        anchor,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn tip_hold(cfg: &WorldConfig, modulus_pa: f64, inboard_mm: f64) -> ([f64; 3], Hold) {
        let mut at = flap_tip_b(cfg, 0.0);
        let (_, u) = flap_frame();
        for k in 0..3 {
            at[k] -= inboard_mm * 1e-3 * u[k];
        }
        (at, hold_at(cfg, modulus_pa, at))
    }

    #[test]
    fn the_held_point_is_where_the_jaws_closed() {
        let cfg = WorldConfig::default();
        let (at, hold) = tip_hold(&cfg, 55e3, 3.0);
        let g = grip(&cfg, 0.012, 0.0, &hold, at);
        // Nothing stretched yet: the pull is the hinge, weight and peel load alone,
        // tangent to the flap (vertical while it lies flat).
        assert!(
            g.force[0].abs() < 1e-9 && g.force[1].abs() < 1e-9,
            "{:?}",
            g.force
        );
        assert!(g.force[2] > 0.0);
        assert!(norm3(sub(g.anchor, at)) < 1e-12);
    }

    #[test]
    fn the_stiffer_silicone_pulls_harder_for_the_same_stretch() {
        // The stretch alone: no hinge, weight or peel load.
        let cfg = WorldConfig {
            peel_force_n: 0.0,
            ..WorldConfig::default()
        };
        let pull = |modulus_pa: f64| {
            let (at, hold) = tip_hold(&cfg, modulus_pa, 1.0);
            let (_, u) = flap_frame();
            // 5 mm further from the hinge than the held point.
            let off = [at[0] + 5e-3 * u[0], at[1] + 5e-3 * u[1], at[2]];
            let g = grip(&cfg, 0.0, 0.0, &hold, off);
            (norm3(g.force), hold.k)
        };
        let (seen, k_seen) = pull(55e3);
        let (unseen, k_unseen) = pull(151e3);
        assert!(k_seen < k_unseen && k_unseen < cfg.grip_stiffness);
        assert!((seen - 5e-3 * k_seen).abs() < 0.05, "{seen} N");
        assert!(unseen > 2.0 * seen, "{unseen} N against {seen} N");
    }

    #[test]
    fn jaws_nearer_the_hinge_hold_a_stiffer_strip() {
        let cfg = WorldConfig::default();
        let (_, at_tip) = tip_hold(&cfg, 55e3, 0.0);
        let (_, inboard) = tip_hold(&cfg, 55e3, 4.0);
        assert!(
            inboard.k > at_tip.k,
            "{} N/m at the tip, {} N/m 4 mm in",
            at_tip.k,
            inboard.k
        );
    }

    fn norm3(v: [f64; 3]) -> f64 {
        dot(v, v).sqrt()
    }
}
