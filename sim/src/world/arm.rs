//! One PSM: its commands, setpoint, `move_jp` trajectory generator, servo loop, PID
//! fault logic and joint efforts.

use serde::{Deserialize, Serialize};

use schemas::psm::{PSM_JAW, PSM_JOINT_MAX, PSM_JOINT_MIN};

use super::kinematics::forward_kinematics;
use crate::vec3::dot;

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
    pub(super) fn new(rcm: [f64; 3], home: [f64; 6], jaw: f64) -> Arm {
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

    pub(super) fn command(&mut self, cmd: ArmCommand) {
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
                    self.jaw_setpoint = j.clamp(PSM_JOINT_MIN[PSM_JAW], PSM_JOINT_MAX[PSM_JAW]);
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
                    self.move_goal[6] =
                        Some(j.clamp(PSM_JOINT_MIN[PSM_JAW], PSM_JOINT_MAX[PSM_JAW]));
                }
            }
            ArmCommand::Hold => {
                self.move_goal = [None; 7];
                self.move_vel = [0.0; 7];
            }
        }
    }

    /// Advances one tick: the `move_jp` trajectory moves the setpoint, then the servo loop
    /// tracks it (a tracking error beyond tolerance trips the PID).
    pub(super) fn step(&mut self, dt: f64, tau: f64) {
        if self.state == OpState::Fault {
            self.velocity = [0.0; 6];
            self.jaw_velocity = 0.0;
            self.setpoint_velocity = [0.0; 6];
            self.tip_velocity = [0.0; 3];
            return;
        }
        self.advance_trajectory(dt);
        self.servo(dt, tau);
    }

    /// `move_jp` trajectory generator: per joint, velocity- and acceleration-limited.
    fn advance_trajectory(&mut self, dt: f64) {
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
    }

    /// Servo loop: first-order tracking of the setpoint, then the tool tip follows.
    fn servo(&mut self, dt: f64, tau: f64) {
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
            self.fault(PSM_JAW);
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
    pub(super) fn update_effort(&mut self, f_on_tip: [f64; 3]) {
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
        q[i] = q[i].clamp(PSM_JOINT_MIN[i], PSM_JOINT_MAX[i]);
    }
    q
}
