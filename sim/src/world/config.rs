//! What a world is built from: the episode (seed, material, randomisation ranges) and the
//! physical and geometric parameters.

use serde::{Deserialize, Serialize};

// The episode's definition is the control API's contract, shared with daq.
pub use schemas::sim_api::{EpisodeSpec, Material, Ranges};

/// Physical and geometric parameters of the world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Physics and servo-loop rate, Hz (the dVRK arm runs at 1.5 kHz).
    pub rate_hz: f64,
    /// Young's-type modulus of the *seen* material, kPa (paper: 55).
    pub seen_kpa: f64,
    /// Modulus of the *unseen* material, kPa (paper: 151).
    pub unseen_kpa: f64,
    /// Effective radius of the closed jaw tip pressing on the tissue, mm (flat-punch model).
    pub indenter_radius_mm: f64,
    /// Contact damping, N·s/m.
    pub contact_damping: f64,
    /// Coulomb friction coefficient tool/tissue.
    pub friction: f64,
    /// Flap hinge stiffness of the seen material, N·m/rad; scaled by the modulus ratio
    /// for the unseen one.
    pub hinge_stiffness_seen: f64,
    /// Extra pull needed to peel the flap off the pad at the start of a lift, N (decays
    /// with the flap angle over `peel_angle_deg`): silicone sticks to its bed.
    pub peel_force_n: f64,
    /// Angle over which the peel force decays, degrees.
    pub peel_angle_deg: f64,
    /// Flap length hinge → tip, mm.
    pub flap_length_mm: f64,
    /// Flap base width along the hinge, mm.
    pub flap_base_mm: f64,
    /// Flap thickness, mm (for its weight and the rendering).
    pub flap_thickness_mm: f64,
    /// Grasp capture radius around the flap tip, mm.
    pub grasp_radius_mm: f64,
    /// Jaw angle below which the jaws count as closed, rad.
    pub jaw_closed_rad: f64,
    /// Jaw angle above which a grasped flap is released (drop), rad.
    pub jaw_release_rad: f64,
    /// Stiffness of the tissue held between the jaws, N/m.
    pub grip_stiffness: f64,
    /// Pull at which the flap slips out of the jaws, N.
    pub slip_force_n: f64,
    /// Time constant of the flap falling back once released, s.
    pub flap_fall_tau_s: f64,
    /// Mass of board + tissue resting on the sensor (shows as a static −Fz before bias), kg.
    pub board_mass_kg: f64,
    /// Remote centre of motion of PSM1 in W, m.
    pub rcm_psm1: [f64; 3],
    /// Remote centre of motion of PSM2 in W, m.
    pub rcm_psm2: [f64; 3],
    /// Home joint positions (both arms) at episode start.
    pub home_psm1: [f64; 6],
    /// Home joint positions of PSM2.
    pub home_psm2: [f64; 6],
    /// Jaw angle at episode start.
    pub home_jaw: f64,
    /// Servo-loop time constant (first-order tracking of the PID setpoint), s.
    pub servo_tau_s: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            rate_hz: 1500.0,
            seen_kpa: 55.0,
            unseen_kpa: 151.0,
            indenter_radius_mm: 1.5,
            contact_damping: 2.0,
            friction: 0.3,
            hinge_stiffness_seen: 0.012,
            peel_force_n: 1.0,
            peel_angle_deg: 8.0,
            flap_length_mm: 22.0,
            flap_base_mm: 24.0,
            flap_thickness_mm: 3.0,
            grasp_radius_mm: 4.0,
            jaw_closed_rad: 0.15,
            jaw_release_rad: 0.35,
            grip_stiffness: 400.0,
            slip_force_n: 3.5,
            flap_fall_tau_s: 0.12,
            board_mass_kg: 0.15,
            rcm_psm1: [-0.02, -0.05, 0.16],
            rcm_psm2: [0.06, -0.05, 0.16],
            home_psm1: [0.0, 0.0, 0.12, 0.0, 0.0, 0.0],
            home_psm2: [0.0, 0.0, 0.12, 0.0, 0.0, 0.0],
            home_jaw: 0.3,
            servo_tau_s: 0.004,
        }
    }
}
