//! PSM forward and inverse kinematics about the remote centre of motion.

use crate::vec3::{norm, sub};

/// PSM forward kinematics about the RCM: tool-tip position from yaw, pitch, insertion.
///
/// Shaft direction `d = (sin yaw · cos pitch, −sin pitch, −cos yaw · cos pitch)`; the tip
/// is `rcm + insertion · d`. SIMPLIFICATION: the 9 mm wrist is folded into the insertion,
/// so roll / wrist_pitch / wrist_yaw orient the jaws (rendering) but do not move the tip.
pub fn forward_kinematics(rcm: [f64; 3], q: &[f64; 6]) -> [f64; 3] {
    let d = shaft_direction(q[0], q[1]);
    [
        rcm[0] + q[2] * d[0],
        rcm[1] + q[2] * d[1],
        rcm[2] + q[2] * d[2],
    ]
}

/// Unit shaft direction for a yaw and pitch.
pub fn shaft_direction(yaw: f64, pitch: f64) -> [f64; 3] {
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    [sy * cp, -sp, -cy * cp]
}

/// Inverse of [`forward_kinematics`]: (yaw, pitch, insertion) that put the tip at `p`.
pub fn inverse_kinematics(rcm: [f64; 3], p: [f64; 3]) -> (f64, f64, f64) {
    let v = sub(p, rcm);
    let ins = norm(v);
    if ins < 1e-9 {
        return (0.0, 0.0, 0.0);
    }
    let d = [v[0] / ins, v[1] / ins, v[2] / ins];
    let pitch = (-d[1]).clamp(-1.0, 1.0).asin();
    let yaw = d[0].atan2(-d[2]);
    (yaw, pitch, ins)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_inverts_fk() {
        let rcm = [0.01, -0.05, 0.16];
        for q in [
            [0.1, -0.2, 0.12, 0.0, 0.0, 0.0],
            [-0.5, 0.3, 0.2, 0.0, 0.0, 0.0],
        ] {
            let p = forward_kinematics(rcm, &q);
            let (y, pi, i) = inverse_kinematics(rcm, p);
            assert!((y - q[0]).abs() < 1e-9 && (pi - q[1]).abs() < 1e-9 && (i - q[2]).abs() < 1e-9);
        }
    }
}
