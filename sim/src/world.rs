//! The tissue-retraction world: pure, deterministic, stepped at a fixed `dt`.
//!
//! Frames (all SI units, metres, radians, newtons):
//! - **W** (world): fixed, z up, origin on the table at the nominal board position.
//! - **B** (board = sensor frame): origin at the centre of the F/T sensor's tool face
//!   (the board sits on it), axes rotated by the episode's tissue yaw, raised by the
//!   episode's height offset. The sensor reports the wrench applied *by the board on the
//!   sensor tool face*, expressed in B, torque about B's origin. Pushing down on the tissue
//!   therefore gives `Fz < 0` (ATI convention: z out of the tool face).
//! - Each PSM has a remote centre of motion (RCM) fixed in W. At yaw = pitch = 0 the
//!   shaft points straight down (−z of W).
//!
//! Nothing in here reads a clock or a global RNG: a `World` built from the same
//! [`WorldConfig`] and [`EpisodeSpec`] and fed the same [`ArmCommand`]s at the same ticks
//! produces the same trajectory bit for bit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Joint names in `measured_js` of a PSM with a tool engaged (dvrk.md §2.3).
pub const PSM_JOINT_NAMES: [&str; 6] = [
    "yaw",
    "pitch",
    "insertion",
    "roll",
    "wrist_pitch",
    "wrist_yaw",
];
/// Classic PSM joint limits (dvrk.md §2.3, `share/kinematic/PSM.json`, LND 400006 tool).
pub const PSM_LIMITS_MIN: [f64; 6] = [-1.588, -0.925025, 0.0, -4.53786, -1.39626, -1.39626];
/// Classic PSM joint limits, upper bound.
pub const PSM_LIMITS_MAX: [f64; 6] = [1.588, 0.925025, 0.24, 4.53786, 1.39626, 1.39626];
/// Large Needle Driver 400006 jaw limits.
pub const JAW_LIMITS: (f64, f64) = (-0.698132, 1.39626);
/// PID tracking-error tolerances: yaw/pitch 0.5 rad, insertion 0.05 m (dvrk.md §5.2).
/// GUESS: the PID tolerance for the tool joints is given for the actuator discs (0.6 rad);
/// we apply 0.6 rad to roll, wrist_pitch, wrist_yaw and the jaw.
pub const TRACKING_TOLERANCE: [f64; 6] = [0.5, 0.5, 0.05, 0.6, 0.6, 0.6];
/// Jaw tracking tolerance (GUESS, see [`TRACKING_TOLERANCE`]).
pub const JAW_TRACKING_TOLERANCE: f64 = 0.6;
/// `move_jp` trajectory velocity limits (dvrk.md §5.2: 90°/s, 0.2 m/s, 1080°/s).
const MOVE_VMAX: [f64; 7] = [
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    0.2,
    6.0 * std::f64::consts::PI,
    6.0 * std::f64::consts::PI,
    6.0 * std::f64::consts::PI,
    6.0 * std::f64::consts::PI,
];
/// `move_jp` acceleration limits (90°/s², 0.2 m/s², 720°/s²).
const MOVE_AMAX: [f64; 7] = [
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    0.2,
    4.0 * std::f64::consts::PI,
    4.0 * std::f64::consts::PI,
    4.0 * std::f64::consts::PI,
    4.0 * std::f64::consts::PI,
];
const G: f64 = 9.81;

/// Tissue material. Both render identically; only the mechanics differ.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Material {
    /// The demonstration tissue: 100 % modulus 55 kPa (soft).
    #[default]
    Seen,
    /// The generalisation tissue: 151 kPa (about 2.75× stiffer).
    Unseen,
}

impl std::str::FromStr for Material {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "seen" | "soft" => Ok(Material::Seen),
            "unseen" | "stiff" => Ok(Material::Unseen),
            other => Err(format!("unknown material {other:?} (seen|unseen)")),
        }
    }
}

/// Randomisation ranges for an episode's tissue pose (each `[min, max]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ranges {
    /// Board centre x offset, mm.
    pub x_mm: [f64; 2],
    /// Board centre y offset, mm.
    pub y_mm: [f64; 2],
    /// Board yaw, degrees.
    pub yaw_deg: [f64; 2],
    /// Board height offset, mm (paper: position, orientation and height randomised).
    pub height_mm: [f64; 2],
}

impl Default for Ranges {
    fn default() -> Self {
        Ranges {
            x_mm: [-15.0, 15.0],
            y_mm: [-15.0, 15.0],
            yaw_deg: [-30.0, 30.0],
            height_mm: [-10.0, 10.0],
        }
    }
}

/// What defines an episode: seed, material and randomisation ranges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeSpec {
    /// Seed of the tissue pose draw (and of every other per-episode random choice).
    pub seed: u64,
    /// Tissue material.
    pub material: Material,
    /// Randomisation ranges.
    pub ranges: Ranges,
}

impl Default for EpisodeSpec {
    fn default() -> Self {
        EpisodeSpec {
            seed: 0,
            material: Material::Seen,
            ranges: Ranges::default(),
        }
    }
}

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

/// Command accepted by an arm (the dVRK write / void commands of dvrk.md §1.7).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ArmCommand {
    /// `servo_jp`: set the PID goal directly (clipped to the joint limits).
    ServoJp([f64; 6]),
    /// `jaw/servo_jp`.
    JawServoJp(f64),
    /// `move_jp`: trajectory to a goal.
    MoveJp([f64; 6]),
    /// `jaw/move_jp`.
    JawMoveJp(f64),
    /// `hold`: stop any trajectory and keep the current setpoint.
    Hold,
}

/// CRTK operating state of an arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OpState {
    /// Powered, homed, tool engaged.
    Enabled,
    /// The PID tripped on a tracking error; commands are ignored until the next episode.
    Fault,
}

/// One PSM: setpoint, measured state, trajectory generator and fault logic.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Arm {
    /// PID setpoint (6 kinematic joints).
    pub setpoint: [f64; 6],
    /// Jaw setpoint.
    pub jaw_setpoint: f64,
    /// Setpoint velocity.
    pub setpoint_velocity: [f64; 6],
    /// Measured joints.
    pub measured: [f64; 6],
    /// Measured jaw.
    pub jaw: f64,
    /// Measured joint velocities.
    pub velocity: [f64; 6],
    /// Measured jaw velocity.
    pub jaw_velocity: f64,
    /// Estimated joint efforts (N·m, N for insertion) from the tip force.
    pub effort: [f64; 6],
    /// Operating state.
    pub state: OpState,
    /// Which joint tripped the PID (0..5, 6 = jaw), if faulted.
    pub fault_joint: Option<usize>,
    /// `move_jp` goal in progress (6 joints + jaw, each optional).
    move_goal: [Option<f64>; 7],
    move_vel: [f64; 7],
    /// Tool-tip position in W.
    pub tip: [f64; 3],
    /// Tool-tip velocity in W.
    pub tip_velocity: [f64; 3],
    rcm: [f64; 3],
}

impl Arm {
    fn new(rcm: [f64; 3], home: [f64; 6], jaw: f64) -> Arm {
        let home = clip_joints(home);
        Arm {
            setpoint: home,
            jaw_setpoint: jaw,
            setpoint_velocity: [0.0; 6],
            measured: home,
            jaw,
            velocity: [0.0; 6],
            jaw_velocity: 0.0,
            effort: [0.0; 6],
            state: OpState::Enabled,
            fault_joint: None,
            move_goal: [None; 7],
            move_vel: [0.0; 7],
            tip: forward_kinematics(rcm, &home),
            tip_velocity: [0.0; 3],
            rcm,
        }
    }

    /// True while a `move_jp` trajectory runs.
    pub fn is_busy(&self) -> bool {
        self.move_goal.iter().any(Option::is_some)
    }

    /// The RCM of this arm in W.
    pub fn rcm(&self) -> [f64; 3] {
        self.rcm
    }

    fn command(&mut self, cmd: ArmCommand) {
        if self.state == OpState::Fault {
            return;
        }
        match cmd {
            ArmCommand::ServoJp(q) => {
                if q.iter().all(|v| v.is_finite()) {
                    for i in 0..6 {
                        self.move_goal[i] = None;
                        self.move_vel[i] = 0.0;
                    }
                    let q = clip_joints(q);
                    self.setpoint = q;
                }
            }
            ArmCommand::JawServoJp(j) => {
                if j.is_finite() {
                    self.move_goal[6] = None;
                    self.move_vel[6] = 0.0;
                    self.jaw_setpoint = j.clamp(JAW_LIMITS.0, JAW_LIMITS.1);
                }
            }
            ArmCommand::MoveJp(q) => {
                if q.iter().all(|v| v.is_finite()) {
                    let q = clip_joints(q);
                    for (i, g) in q.iter().enumerate() {
                        self.move_goal[i] = Some(*g);
                    }
                }
            }
            ArmCommand::JawMoveJp(j) => {
                if j.is_finite() {
                    self.move_goal[6] = Some(j.clamp(JAW_LIMITS.0, JAW_LIMITS.1));
                }
            }
            ArmCommand::Hold => {
                self.move_goal = [None; 7];
                self.move_vel = [0.0; 7];
            }
        }
    }

    fn step(&mut self, dt: f64, tau: f64) {
        if self.state == OpState::Fault {
            self.velocity = [0.0; 6];
            self.jaw_velocity = 0.0;
            self.setpoint_velocity = [0.0; 6];
            self.tip_velocity = [0.0; 3];
            return;
        }
        // move_jp trajectory generator: per joint, velocity- and acceleration-limited.
        for i in 0..7 {
            let Some(goal) = self.move_goal[i] else {
                continue;
            };
            let pos = if i < 6 {
                self.setpoint[i]
            } else {
                self.jaw_setpoint
            };
            let e = goal - pos;
            let vdes = e.signum() * MOVE_VMAX[i].min((2.0 * MOVE_AMAX[i] * e.abs()).sqrt());
            let dv = (vdes - self.move_vel[i]).clamp(-MOVE_AMAX[i] * dt, MOVE_AMAX[i] * dt);
            self.move_vel[i] += dv;
            let mut next = pos + self.move_vel[i] * dt;
            if (goal - next).signum() != e.signum() || e.abs() < 1e-7 {
                next = goal;
                self.move_goal[i] = None;
                self.move_vel[i] = 0.0;
            }
            if i < 6 {
                self.setpoint[i] = next;
            } else {
                self.jaw_setpoint = next;
            }
        }
        for i in 0..6 {
            self.setpoint_velocity[i] = self.move_vel[i];
        }
        // Servo loop: first-order tracking of the setpoint.
        let a = (dt / tau).min(1.0);
        for i in 0..6 {
            let e = self.setpoint[i] - self.measured[i];
            if e.abs() > TRACKING_TOLERANCE[i] {
                self.fault(i);
                return;
            }
            let dq = a * e;
            self.measured[i] += dq;
            self.velocity[i] = dq / dt;
        }
        let e = self.jaw_setpoint - self.jaw;
        if e.abs() > JAW_TRACKING_TOLERANCE {
            self.fault(6);
            return;
        }
        let dj = a * e;
        self.jaw += dj;
        self.jaw_velocity = dj / dt;
        let tip = forward_kinematics(self.rcm, &self.measured);
        self.tip_velocity = [
            (tip[0] - self.tip[0]) / dt,
            (tip[1] - self.tip[1]) / dt,
            (tip[2] - self.tip[2]) / dt,
        ];
        self.tip = tip;
    }

    fn fault(&mut self, joint: usize) {
        self.state = OpState::Fault;
        self.fault_joint = Some(joint);
        self.move_goal = [None; 7];
        self.move_vel = [0.0; 7];
        self.velocity = [0.0; 6];
        self.jaw_velocity = 0.0;
        self.tip_velocity = [0.0; 3];
    }

    /// Joint efforts from a force applied on the tip (J^T F), N·m / N.
    fn update_effort(&mut self, f_on_tip: [f64; 3]) {
        let q = self.measured;
        let h = 1e-6;
        let base = forward_kinematics(self.rcm, &q);
        for i in 0..3 {
            let mut qh = q;
            qh[i] += h;
            let p = forward_kinematics(self.rcm, &qh);
            let col = [
                (p[0] - base[0]) / h,
                (p[1] - base[1]) / h,
                (p[2] - base[2]) / h,
            ];
            self.effort[i] = dot(col, f_on_tip);
        }
        self.effort[3] = 0.0;
        self.effort[4] = 0.0;
        self.effort[5] = 0.0;
    }
}

fn clip_joints(mut q: [f64; 6]) -> [f64; 6] {
    for i in 0..6 {
        q[i] = q[i].clamp(PSM_LIMITS_MIN[i], PSM_LIMITS_MAX[i]);
    }
    q
}

/// Why a grasp ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Release {
    /// The jaws opened.
    Drop,
    /// Pulled too hard: the flap slipped out.
    Slip,
}

/// Episode bookkeeping the judge reads.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Tally {
    /// Number of grasps of the flap.
    pub grasps: u32,
    /// Jaw closings that caught nothing (closing above the tissue grasps air).
    pub air_grasps: u32,
    /// Releases by opening the jaws.
    pub drops: u32,
    /// Releases by slipping.
    pub slips: u32,
    /// Damage latched (force above threshold).
    pub damaged: bool,
    /// Largest |F| seen, N (contact only, without the board's weight).
    pub max_force: f64,
    /// Sum of |F| over all ticks (for the mean).
    pub sum_force: f64,
    /// Ticks counted.
    pub ticks: u64,
    /// Largest flap angle reached while grasped, rad.
    pub max_angle_grasped: f64,
    /// Time of first uncovering (grasped and above the uncover angle), s.
    pub first_uncovered_t: Option<f64>,
    /// Time at which the current uncovered-and-grasped streak began, s.
    pub streak_start: Option<f64>,
    /// Longest uncovered-and-grasped streak, s.
    pub longest_hold_s: f64,
    /// Releases (drop or slip) after the flap was first uncovered.
    pub releases_after_uncover: u32,
}

/// Thresholds of the paper's three success conditions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JudgeConfig {
    /// Flap angle at which the area beneath counts as uncovered, degrees.
    pub uncover_angle_deg: f64,
    /// Minimum time the flap must stay lifted (grasped and uncovered), s.
    pub min_hold_s: f64,
    /// Contact force above which the tissue is damaged, N.
    pub damage_force_n: f64,
}

impl Default for JudgeConfig {
    fn default() -> Self {
        JudgeConfig {
            uncover_angle_deg: 45.0,
            min_hold_s: 2.0,
            damage_force_n: 10.0,
        }
    }
}

/// The judge's answer under the paper's three conditions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// (a) grasped correctly and the area beneath uncovered.
    pub grasped_and_uncovered: bool,
    /// (b) stayed lifted long enough and never dropped until the end.
    pub held_without_drop: bool,
    /// (c) not damaged by excessive force.
    pub not_damaged: bool,
    /// a ∧ b ∧ c.
    pub success: bool,
    /// Episode time, s.
    pub t: f64,
    /// Mean |F| over the episode, N.
    pub mean_force_n: f64,
    /// Max |F|, N.
    pub max_force_n: f64,
    /// Longest lifted-and-held streak, s.
    pub longest_hold_s: f64,
    /// Largest flap angle while grasped, degrees.
    pub max_angle_deg: f64,
    /// Number of grasps.
    pub grasps: u32,
    /// Jaw closings on air.
    pub air_grasps: u32,
    /// Drops.
    pub drops: u32,
    /// Slips.
    pub slips: u32,
    /// Whether any arm is in FAULT.
    pub arm_fault: bool,
}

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

/// The world.
#[derive(Clone, Debug)]
pub struct World {
    cfg: WorldConfig,
    spec: EpisodeSpec,
    pose: TissuePose,
    dt: f64,
    tick: u64,
    arms: [Arm; 2],
    contact_k: f64,
    hinge_k: f64,
    flap_mass: f64,
    /// Flap angle about its hinge, rad (0 = flat).
    flap_angle: f64,
    grasped_by: Option<usize>,
    prev_jaw: [f64; 2],
    last_release: Option<Release>,
    /// Contact force applied by the tools on the tissue, in W.
    force_w: [f64; 3],
    /// Sensor wrench (board on sensor) in B, incl. the board's weight.
    wrench: [f64; 6],
    judge: JudgeConfig,
    tally: Tally,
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

impl World {
    /// Builds the world for an episode.
    pub fn new(cfg: &WorldConfig, spec: &EpisodeSpec, judge: &JudgeConfig) -> World {
        let pose = TissuePose::draw(spec);
        let e_kpa = match spec.material {
            Material::Seen => cfg.seen_kpa,
            Material::Unseen => cfg.unseen_kpa,
        };
        // Flat-punch indentation of an incompressible half-space: k = 2 E* a, E* = E/(1-ν²).
        let e_star = e_kpa * 1e3 / (1.0 - 0.25);
        let contact_k = 2.0 * e_star * cfg.indenter_radius_mm * 1e-3;
        let hinge_k = cfg.hinge_stiffness_seen * e_kpa / cfg.seen_kpa;
        let area = 0.5 * cfg.flap_base_mm * cfg.flap_length_mm * 1e-6;
        let flap_mass = area * cfg.flap_thickness_mm * 1e-3 * 1070.0;
        let rate = if cfg.rate_hz.is_finite() && cfg.rate_hz >= 100.0 {
            cfg.rate_hz
        } else {
            1500.0
        };
        let arms = [
            Arm::new(cfg.rcm_psm1, cfg.home_psm1, cfg.home_jaw),
            Arm::new(cfg.rcm_psm2, cfg.home_psm2, cfg.home_jaw),
        ];
        let mut w = World {
            cfg: cfg.clone(),
            spec: spec.clone(),
            pose,
            dt: 1.0 / rate,
            tick: 0,
            prev_jaw: [arms[0].jaw, arms[1].jaw],
            arms,
            contact_k,
            hinge_k,
            flap_mass,
            flap_angle: 0.0,
            grasped_by: None,
            last_release: None,
            force_w: [0.0; 3],
            wrench: [0.0; 6],
            judge: judge.clone(),
            tally: Tally::default(),
        };
        w.update_wrench();
        w
    }

    /// Fixed time step, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// Episode time, s.
    pub fn time(&self) -> f64 {
        self.tick as f64 * self.dt
    }
    /// Physics tick count.
    pub fn tick(&self) -> u64 {
        self.tick
    }
    /// Tissue pose of this episode.
    pub fn pose(&self) -> TissuePose {
        self.pose
    }
    /// Episode spec.
    pub fn spec(&self) -> &EpisodeSpec {
        &self.spec
    }
    /// Arm by index (0 = PSM1, 1 = PSM2).
    pub fn arm(&self, i: usize) -> &Arm {
        &self.arms[i.min(1)]
    }
    /// Flap angle, rad.
    pub fn flap_angle(&self) -> f64 {
        self.flap_angle
    }
    /// Which arm holds the flap.
    pub fn grasped_by(&self) -> Option<usize> {
        self.grasped_by
    }
    /// Last release kind.
    pub fn last_release(&self) -> Option<Release> {
        self.last_release
    }
    /// Noise-free sensor wrench in B: [Fx, Fy, Fz, Tx, Ty, Tz].
    pub fn wrench(&self) -> [f64; 6] {
        self.wrench
    }
    /// Contact force on the tissue in W.
    pub fn force_world(&self) -> [f64; 3] {
        self.force_w
    }
    /// Judge tallies so far.
    pub fn tally(&self) -> &Tally {
        &self.tally
    }

    /// Applies a command to an arm (takes effect on the next step).
    pub fn command(&mut self, arm: usize, cmd: ArmCommand) {
        if arm < 2 {
            self.arms[arm].command(cmd);
        }
    }

    /// Flap geometry in B: (hinge midpoint, unit flat direction hinge→tip).
    fn flap_frame(&self) -> ([f64; 3], [f64; 3]) {
        ([0.0, geom::HINGE_Y, geom::PAD_TOP], [0.0, -1.0, 0.0])
    }

    /// Flap tip in B at angle `theta`.
    fn flap_tip_b(&self, theta: f64) -> [f64; 3] {
        let (h, u) = self.flap_frame();
        let l = self.cfg.flap_length_mm * 1e-3;
        let (s, c) = theta.sin_cos();
        [h[0] + l * c * u[0], h[1] + l * c * u[1], h[2] + l * s]
    }

    /// True if the B-frame point (x, y) lies over the flap's triangular footprint.
    fn in_flap_footprint(&self, x: f64, y: f64) -> bool {
        let l = self.cfg.flap_length_mm * 1e-3;
        let half_base = 0.5 * self.cfg.flap_base_mm * 1e-3;
        // Distance from hinge along −y.
        let s = geom::HINGE_Y - y;
        if !(0.0..=l).contains(&s) {
            return false;
        }
        x.abs() <= half_base * (1.0 - s / l)
    }

    /// Advances the world by one tick.
    pub fn step(&mut self) {
        let dt = self.dt;
        for a in &mut self.arms {
            a.step(dt, self.cfg.servo_tau_s.max(dt));
        }
        let mut f_total_b = [0.0f64; 3];
        let mut torque_b = [0.0f64; 3];
        let lifted = self.flap_angle > 0.05;
        // Contact of each tool tip with the pad / board.
        for i in 0..2 {
            let tip_b = self.pose.to_board(self.arms[i].tip);
            let vel_b = self.pose.vec_to_board(self.arms[i].tip_velocity);
            let on_pad = tip_b[0].abs() <= geom::PAD_HALF[0] && tip_b[1].abs() <= geom::PAD_HALF[1];
            let on_board =
                tip_b[0].abs() <= geom::BOARD_HALF[0] && tip_b[1].abs() <= geom::BOARD_HALF[1];
            let over_hole = lifted && self.in_flap_footprint(tip_b[0], tip_b[1]);
            let (surface, k) = if on_pad && !over_hole {
                (geom::PAD_TOP, self.contact_k)
            } else if on_board {
                (geom::BOARD_TOP, geom::BOARD_K)
            } else {
                (f64::NEG_INFINITY, 0.0)
            };
            let pen = surface - tip_b[2];
            let mut f_on_tissue = [0.0; 3];
            if pen > 0.0 {
                let fn_ = (k * pen - self.cfg.contact_damping * vel_b[2]).max(0.0);
                let vt = [vel_b[0], vel_b[1]];
                let vt_n = (vt[0] * vt[0] + vt[1] * vt[1]).sqrt();
                let reg = vt_n.max(1e-3);
                // Friction drags the tissue along the tool's sliding direction.
                let ft = self.cfg.friction * fn_ / reg;
                f_on_tissue = [ft * vt[0], ft * vt[1], -fn_];
                torque_b = add(torque_b, cross([tip_b[0], tip_b[1], surface], f_on_tissue));
            }
            // Grasp detection: jaws crossing the closed threshold.
            let jaw = self.arms[i].jaw;
            let closed_now = jaw < self.cfg.jaw_closed_rad;
            let closed_before = self.prev_jaw[i] < self.cfg.jaw_closed_rad;
            if closed_now && !closed_before && self.grasped_by.is_none() {
                let ft = self.flap_tip_b(0.0);
                let dx = tip_b[0] - ft[0];
                let dy = tip_b[1] - ft[1];
                let near = (dx * dx + dy * dy).sqrt() <= self.cfg.grasp_radius_mm * 1e-3;
                if near && pen > 0.0 && self.flap_angle < 0.05 && on_pad {
                    self.grasped_by = Some(i);
                    self.tally.grasps += 1;
                } else {
                    self.tally.air_grasps += 1;
                }
            }
            if self.grasped_by == Some(i) && jaw > self.cfg.jaw_release_rad {
                self.release(Release::Drop);
            }
            self.prev_jaw[i] = jaw;
            // Grasped: the flap follows the tip about its hinge.
            if self.grasped_by == Some(i) {
                let (h, u) = self.flap_frame();
                let r = sub(tip_b, h);
                let ru = dot(r, u);
                let rz = r[2];
                let theta = rz.atan2(ru).clamp(0.0, 170f64.to_radians());
                self.flap_angle = theta;
                let flap_tip = self.flap_tip_b(theta);
                let e = sub(tip_b, flap_tip);
                let l = self.cfg.flap_length_mm * 1e-3;
                let (s, c) = theta.sin_cos();
                let tangent = [-s * u[0], -s * u[1], c];
                let peel = self.cfg.peel_force_n
                    * l
                    * (-theta / self.cfg.peel_angle_deg.max(0.1).to_radians()).exp();
                let tau = self.hinge_k * theta + self.flap_mass * G * (l / 3.0) * c + peel;
                let grip = [
                    self.cfg.grip_stiffness * e[0] + tau / l * tangent[0],
                    self.cfg.grip_stiffness * e[1] + tau / l * tangent[1],
                    self.cfg.grip_stiffness * e[2] + tau / l * tangent[2],
                ];
                if norm(grip) > self.cfg.slip_force_n {
                    self.release(Release::Slip);
                } else {
                    f_on_tissue = add(f_on_tissue, grip);
                    let m = cross(flap_tip, grip);
                    torque_b = add(torque_b, m);
                }
            }
            f_total_b = add(f_total_b, f_on_tissue);
            let f_on_tip_w =
                self.pose
                    .vec_to_world([-f_on_tissue[0], -f_on_tissue[1], -f_on_tissue[2]]);
            self.arms[i].update_effort(f_on_tip_w);
        }
        // Free flap falls back to rest.
        if self.grasped_by.is_none() && self.flap_angle > 0.0 {
            self.flap_angle -= self.flap_angle * (dt / self.cfg.flap_fall_tau_s).min(1.0);
            if self.flap_angle < 1e-4 {
                self.flap_angle = 0.0;
            }
        }
        self.force_w = self.pose.vec_to_world(f_total_b);
        let weight = self.cfg.board_mass_kg * G;
        // The sensor feels what the board transmits: tool load plus the board's weight.
        self.wrench = [
            f_total_b[0],
            f_total_b[1],
            f_total_b[2] - weight,
            torque_b[0],
            torque_b[1],
            torque_b[2],
        ];
        self.tick += 1;
        self.update_tally();
    }

    fn release(&mut self, kind: Release) {
        if self.grasped_by.take().is_some() {
            self.last_release = Some(kind);
            match kind {
                Release::Drop => self.tally.drops += 1,
                Release::Slip => self.tally.slips += 1,
            }
            if self.tally.first_uncovered_t.is_some() {
                self.tally.releases_after_uncover += 1;
            }
        }
    }

    fn update_wrench(&mut self) {
        let weight = self.cfg.board_mass_kg * G;
        self.wrench = [0.0, 0.0, -weight, 0.0, 0.0, 0.0];
    }

    fn update_tally(&mut self) {
        let t = self.time();
        let f = norm(self.force_w);
        let tl = &mut self.tally;
        tl.ticks += 1;
        tl.sum_force += f;
        if f > tl.max_force {
            tl.max_force = f;
        }
        if f > self.judge.damage_force_n {
            tl.damaged = true;
        }
        let grasped = self.grasped_by.is_some();
        if grasped && self.flap_angle > tl.max_angle_grasped {
            tl.max_angle_grasped = self.flap_angle;
        }
        let uncovered = grasped && self.flap_angle >= self.judge.uncover_angle_deg.to_radians();
        if uncovered {
            if tl.first_uncovered_t.is_none() {
                tl.first_uncovered_t = Some(t);
            }
            let start = *tl.streak_start.get_or_insert(t);
            tl.longest_hold_s = tl.longest_hold_s.max(t - start);
        } else {
            tl.streak_start = None;
        }
    }

    /// The judge's verdict so far (call at the end of the episode for the final one).
    pub fn outcome(&self) -> Outcome {
        let tl = &self.tally;
        let a = tl.first_uncovered_t.is_some();
        let still_up = self.grasped_by.is_some()
            && self.flap_angle >= self.judge.uncover_angle_deg.to_radians();
        let b = a
            && tl.releases_after_uncover == 0
            && still_up
            && tl.longest_hold_s + 1e-9 >= self.judge.min_hold_s;
        let c = !tl.damaged;
        Outcome {
            grasped_and_uncovered: a,
            held_without_drop: b,
            not_damaged: c,
            success: a && b && c,
            t: self.time(),
            mean_force_n: if tl.ticks > 0 {
                tl.sum_force / tl.ticks as f64
            } else {
                0.0
            },
            max_force_n: tl.max_force,
            longest_hold_s: tl.longest_hold_s,
            max_angle_deg: tl.max_angle_grasped.to_degrees(),
            grasps: tl.grasps,
            air_grasps: tl.air_grasps,
            drops: tl.drops,
            slips: tl.slips,
            arm_fault: self.arms.iter().any(|a| a.state == OpState::Fault),
        }
    }

    /// Snapshot for the renderer.
    pub fn render_state(&self) -> RenderState {
        let a = |i: usize| {
            let arm = &self.arms[i];
            (arm.rcm, arm.tip, arm.measured, arm.jaw)
        };
        RenderState {
            pose: self.pose,
            flap_angle: self.flap_angle,
            flap_length: self.cfg.flap_length_mm * 1e-3,
            flap_base: self.cfg.flap_base_mm * 1e-3,
            arms: [a(0), a(1)],
        }
    }

    /// Full ground truth.
    pub fn ground_truth(&self) -> GroundTruth {
        let (h, u) = self.flap_frame();
        GroundTruth {
            t: self.time(),
            tick: self.tick,
            episode: self.spec.clone(),
            pose: self.pose,
            flap_angle_deg: self.flap_angle.to_degrees(),
            flap_tip: self.pose.to_world(self.flap_tip_b(self.flap_angle)),
            hinge_mid: self.pose.to_world(h),
            hinge_axis: self.pose.vec_to_world([1.0, 0.0, 0.0]),
            flap_dir: self.pose.vec_to_world(u),
            pad_top_z: self.pose.height + geom::PAD_TOP,
            grasped_by: self.grasped_by,
            arms: (0..2)
                .map(|i| {
                    let a = &self.arms[i];
                    ArmTruth {
                        name: if i == 0 { "PSM1" } else { "PSM2" },
                        rcm: a.rcm,
                        tip: a.tip,
                        measured: a.measured,
                        setpoint: a.setpoint,
                        jaw: a.jaw,
                        state: match a.state {
                            OpState::Enabled => "ENABLED",
                            OpState::Fault => "FAULT",
                        },
                    }
                })
                .collect(),
            force_world: self.force_w,
            force_norm: norm(self.force_w),
            sensor_wrench: self.wrench,
            tally: self.tally.clone(),
        }
    }
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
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

    #[test]
    fn jump_beyond_tolerance_faults() {
        let mut w = World::new(
            &WorldConfig::default(),
            &EpisodeSpec::default(),
            &JudgeConfig::default(),
        );
        w.command(0, ArmCommand::ServoJp([0.6, 0.0, 0.12, 0.0, 0.0, 0.0]));
        w.step();
        assert_eq!(w.arm(0).state, OpState::Fault);
        assert_eq!(w.arm(0).fault_joint, Some(0));
        // A small step is tracked.
        w.command(1, ArmCommand::ServoJp([0.01, 0.0, 0.12, 0.0, 0.0, 0.0]));
        for _ in 0..100 {
            w.step();
        }
        assert_eq!(w.arm(1).state, OpState::Enabled);
        assert!((w.arm(1).measured[0] - 0.01).abs() < 1e-4);
    }

    #[test]
    fn move_jp_reaches_goal_and_is_busy() {
        let mut w = World::new(
            &WorldConfig::default(),
            &EpisodeSpec::default(),
            &JudgeConfig::default(),
        );
        w.command(0, ArmCommand::MoveJp([0.3, 0.0, 0.12, 0.0, 0.0, 0.0]));
        w.step();
        assert!(w.arm(0).is_busy());
        for _ in 0..3000 {
            w.step();
        }
        assert!(!w.arm(0).is_busy());
        assert_eq!(w.arm(0).state, OpState::Enabled);
        assert!((w.arm(0).measured[0] - 0.3).abs() < 1e-3);
    }

    #[test]
    fn limits_are_clipped() {
        let mut w = World::new(
            &WorldConfig::default(),
            &EpisodeSpec::default(),
            &JudgeConfig::default(),
        );
        w.command(0, ArmCommand::MoveJp([0.0, 0.0, 0.5, 0.0, 0.0, 0.0]));
        for _ in 0..3000 {
            w.step();
        }
        assert!(w.arm(0).measured[2] <= 0.24 + 1e-9);
    }
}
