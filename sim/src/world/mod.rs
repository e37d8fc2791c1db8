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
//!
//! By concern: [`config`](WorldConfig) what a world is built from, `board` the frame B and
//! the sensor wrench, `kinematics` the PSM about its RCM, `arm` one PSM's servo and faults,
//! `tissue` the contact and flap mechanics, `judge` the tallies and verdict, `truth` the
//! copies handed out. This file holds the world's state and its step.

mod arm;
mod board;
mod config;
mod judge;
mod kinematics;
mod tissue;
mod truth;

pub use arm::{Arm, ArmCommand, OpState, JAW_TRACKING_TOLERANCE, TRACKING_TOLERANCE};
pub use board::{geom, TissuePose};
pub use config::{EpisodeSpec, Material, Ranges, WorldConfig};
pub use judge::{JudgeConfig, Outcome, Release, Tally};
pub use kinematics::{forward_kinematics, inverse_kinematics, shaft_direction};
pub use truth::{ArmPose, ArmTruth, GroundTruth, RenderState};

use crate::vec3::{add, cross, norm};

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
    /// The arm holding the flap, and where its jaws hold it.
    held: Option<(usize, tissue::Hold)>,
    modulus_pa: f64,
    prev_jaw: [f64; 2],
    last_release: Option<Release>,
    /// Contact force applied by the tools on the tissue, in W.
    force_w: [f64; 3],
    /// Sensor wrench (board on sensor) in B, incl. the board's weight.
    wrench: [f64; 6],
    judge: JudgeConfig,
    tally: Tally,
}

impl World {
    /// Builds the world for an episode.
    pub fn new(cfg: &WorldConfig, spec: &EpisodeSpec, judge: &JudgeConfig) -> World {
        let pose = TissuePose::draw(spec);
        let tissue::Constants {
            contact_k,
            hinge_k,
            flap_mass,
            modulus_pa,
        } = tissue::constants(cfg, spec.material);
        let rate = if cfg.rate_hz.is_finite() && cfg.rate_hz >= 100.0 {
            cfg.rate_hz
        } else {
            1500.0
        };
        let arms = [
            Arm::new(cfg.rcm_psm1, cfg.home_psm1, cfg.home_jaw),
            Arm::new(cfg.rcm_psm2, cfg.home_psm2, cfg.home_jaw),
        ];
        World {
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
            held: None,
            modulus_pa,
            last_release: None,
            force_w: [0.0; 3],
            wrench: board::resting_wrench(cfg.board_mass_kg),
            judge: judge.clone(),
            tally: Tally::default(),
        }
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
        self.held.map(|(i, _)| i)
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

    /// Advances the world by one tick.
    pub fn step(&mut self) {
        let dt = self.dt;
        for a in &mut self.arms {
            a.step(dt, self.cfg.servo_tau_s.max(dt));
        }
        let mut f_total_b = [0.0f64; 3];
        let mut torque_b = [0.0f64; 3];
        let lifted = self.flap_angle > 0.05;
        for i in 0..2 {
            let f_on_tissue = self.tool_on_tissue(i, lifted, &mut torque_b);
            f_total_b = add(f_total_b, f_on_tissue);
            let f_on_tip_w =
                self.pose
                    .vec_to_world([-f_on_tissue[0], -f_on_tissue[1], -f_on_tissue[2]]);
            self.arms[i].update_effort(f_on_tip_w);
        }
        // Free flap falls back to rest.
        if self.held.is_none() && self.flap_angle > 0.0 {
            self.flap_angle = tissue::flap_fall(self.flap_angle, dt, self.cfg.flap_fall_tau_s);
        }
        self.force_w = self.pose.vec_to_world(f_total_b);
        self.wrench = board::sensor_wrench(self.cfg.board_mass_kg, f_total_b, torque_b);
        self.tick += 1;
        let grasped = self.held.is_some();
        let (t, f) = (self.time(), norm(self.force_w));
        self.tally
            .record(&self.judge, t, f, grasped, self.flap_angle);
    }

    /// Arm `i` on the tissue this tick: contact, grasp or release, and the pull of a held
    /// flap. Returns the arm's force on the tissue in B and adds its torques to `torque_b`
    /// (contact first, then grip: the summation order is part of the determinism).
    fn tool_on_tissue(&mut self, i: usize, lifted: bool, torque_b: &mut [f64; 3]) -> [f64; 3] {
        let tip_b = self.pose.to_board(self.arms[i].tip);
        let vel_b = self.pose.vec_to_board(self.arms[i].tip_velocity);
        let contact = tissue::surface_contact(&self.cfg, self.contact_k, tip_b, vel_b, lifted);
        let grasp_point = tissue::flap_tip_b(&self.cfg, 0.0);
        // Stamped with the tick being computed (the tally's other records use the same).
        let t = (self.tick + 1) as f64 * self.dt;
        self.tally.tools[i].record(t, tip_b, grasp_point, contact.pen > 0.0);
        let mut f_on_tissue = contact.force;
        if let Some(t) = contact.torque {
            *torque_b = add(*torque_b, t);
        }
        self.grasp_or_drop(i, tip_b, &contact);
        // Grasped: the flap follows the tip about its hinge.
        if let Some((held_by, hold)) = self.held {
            if held_by == i {
                let g = tissue::grip(&self.cfg, self.hinge_k, self.flap_mass, &hold, tip_b);
                self.flap_angle = g.theta;
                if norm(g.force) > self.cfg.slip_force_n {
                    self.release(Release::Slip);
                } else {
                    f_on_tissue = add(f_on_tissue, g.force);
                    *torque_b = add(*torque_b, cross(g.anchor, g.force));
                }
            }
        }
        f_on_tissue
    }

    /// Grasp detection on arm `i`'s jaws crossing the closed threshold (a grasp when the
    /// tip presses on the pad at the resting flap's tip, air otherwise), and the drop of
    /// a held flap when they open past the release angle.
    fn grasp_or_drop(&mut self, i: usize, tip_b: [f64; 3], contact: &tissue::Contact) {
        let jaw = self.arms[i].jaw;
        let closed_now = jaw < self.cfg.jaw_closed_rad;
        let closed_before = self.prev_jaw[i] < self.cfg.jaw_closed_rad;
        if closed_now && !closed_before && self.held.is_none() {
            let ft = tissue::flap_tip_b(&self.cfg, 0.0);
            let dx = tip_b[0] - ft[0];
            let dy = tip_b[1] - ft[1];
            let near = (dx * dx + dy * dy).sqrt() <= self.cfg.grasp_radius_mm * 1e-3;
            if near && contact.pen > 0.0 && self.flap_angle < 0.05 && contact.on_pad {
                self.held = Some((i, tissue::hold_at(&self.cfg, self.modulus_pa, tip_b)));
                self.tally.grasps += 1;
            } else {
                self.tally.air_grasps += 1;
                if self.tally.first_air_grasp.is_none() {
                    self.tally.first_air_grasp = Some(schemas::sim_api::AirGrasp {
                        t_s: (self.tick + 1) as f64 * self.dt,
                        lateral_mm: (dx * dx + dy * dy).sqrt() * 1e3,
                        near,
                        above_mm: (tip_b[2] - ft[2]) * 1e3,
                        pressing: contact.pen > 0.0,
                        on_pad: contact.on_pad,
                    });
                }
            }
        }
        if self.grasped_by() == Some(i) && jaw > self.cfg.jaw_release_rad {
            self.release(Release::Drop);
        }
        self.prev_jaw[i] = jaw;
    }

    fn release(&mut self, kind: Release) {
        if self.held.take().is_some() {
            self.last_release = Some(kind);
            self.tally.record_release(kind);
        }
    }

    /// The judge's verdict so far (call at the end of the episode for the final one).
    pub fn outcome(&self) -> Outcome {
        self.tally.outcome(
            &self.judge,
            self.time(),
            self.held.is_some(),
            self.flap_angle,
            self.arms.iter().any(|a| a.state == OpState::Fault),
        )
    }

    /// Snapshot for the renderer.
    pub fn render_state(&self) -> RenderState {
        let a = |i: usize| {
            let arm = &self.arms[i];
            (arm.rcm(), arm.tip, arm.measured, arm.jaw)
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
        let (h, u) = tissue::flap_frame();
        GroundTruth {
            t: self.time(),
            tick: self.tick,
            episode: self.spec.clone(),
            pose: self.pose,
            flap_angle_deg: self.flap_angle.to_degrees(),
            flap_tip: self
                .pose
                .to_world(tissue::flap_tip_b(&self.cfg, self.flap_angle)),
            hinge_mid: self.pose.to_world(h),
            hinge_axis: self.pose.vec_to_world([1.0, 0.0, 0.0]),
            flap_dir: self.pose.vec_to_world(u),
            pad_top_z: self.pose.height + geom::PAD_TOP,
            grasped_by: self.grasped_by(),
            arms: (0..2)
                .map(|i| {
                    let a = &self.arms[i];
                    ArmTruth {
                        name: if i == 0 { "PSM1" } else { "PSM2" },
                        rcm: a.rcm(),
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

#[cfg(test)]
mod tests {
    use super::*;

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
    fn a_closing_above_the_pad_is_an_air_grasp_and_says_where() {
        let mut w = World::new(
            &WorldConfig::default(),
            &EpisodeSpec::default(),
            &JudgeConfig::default(),
        );
        // Open, then close the jaws with the arm at its start, well above the tissue.
        for goal in [0.6, 0.0] {
            w.command(0, ArmCommand::JawMoveJp(goal));
            for _ in 0..3000 {
                w.step();
            }
        }
        let o = w.outcome();
        assert_eq!((o.grasps, o.air_grasps), (0, 1), "{o:?}");
        let a = o.first_air_grasp.expect("the air grasp is recorded");
        assert!(!a.pressing && a.above_mm > 5.0, "{a:?}");
        assert!(a.t_s > 0.0 && a.lateral_mm.is_finite(), "{a:?}");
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
