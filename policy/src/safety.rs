//! The runner's safety gate, between the policy and the arm.
//!
//! Every command goes through it: goals are clamped to the joint limits, then the step
//! from the previous command is limited per joint, so each tick stays far inside the
//! dVRK PID's tracking tolerances (0.5 rad yaw/pitch, 0.05 m insertion; dvrk.md §5.2).
//! A force above the limit, stale joints, camera or F/T, a missed deadline or a
//! non-finite policy output turns the gate to *hold*: the runner sends `hold` once and
//! nothing else until the operator resets. Holding is latched on purpose — a rollout
//! that lost a sensor or pushed too hard is over.
//!
//! A stream only just past its age limit is late, not lost: the gate then *waits* — no
//! command that tick, so the arm keeps its last setpoint — and holds only once the
//! stream stays stale for `stale_grace_ms` more. A stall of the whole computer (on the
//! 2-core VM every process, `SCHED_FIFO` ones included, stops for 20–50 ms about once a
//! minute; docs/experiment/replay.md) then costs a few commands, not the rollout, and
//! nothing is ever commanded on stale data.

use schemas::PSM_JOINTS;
use serde::{Deserialize, Serialize};

/// Limits of one arm and the watchdogs of the runner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Lowest and highest goal per joint (6 arm joints, then the jaw).
    pub joint_min: [f64; PSM_JOINTS],
    pub joint_max: [f64; PSM_JOINTS],
    /// Largest change of a goal from one command to the next.
    pub max_step: [f64; PSM_JOINTS],
    /// Hold when ‖(fx, fy, fz)‖ exceeds this, N.
    pub force_limit_n: f64,
    /// Hold when the newest sample of a stream is older than this, ms.
    pub stale_joints_ms: f64,
    pub stale_camera_ms: f64,
    pub stale_force_ms: f64,
    /// Hold when the newest policy output is older than this, ms (inference stalled).
    pub stale_target_ms: f64,
    /// How long past its limit a stream may stay stale before the gate holds, ms; until
    /// then the gate waits (sends nothing). 0 holds at the limit itself.
    pub stale_grace_ms: f64,
}

impl Default for SafetyConfig {
    /// Classic PSM with a Large Needle Driver (dvrk.md §2.3); steps of at most 0.5°
    /// per revolute joint and 0.5 mm of insertion per command (at 100 Hz: 50°/s and
    /// 5 cm/s, below the dVRK's own `move_jp` limits); a force limit of 5 N — above a
    /// gentle expert's peaks, below tissue damage; stale after 3–4 periods.
    fn default() -> Self {
        SafetyConfig {
            joint_min: schemas::psm::PSM_JOINT_MIN,
            joint_max: schemas::psm::PSM_JOINT_MAX,
            max_step: [0.0087, 0.0087, 0.0005, 0.0175, 0.0175, 0.0175, 0.0175],
            force_limit_n: 5.0,
            stale_joints_ms: 40.0,
            stale_camera_ms: 120.0,
            stale_force_ms: 20.0,
            stale_target_ms: 100.0,
            stale_grace_ms: 100.0,
        }
    }
}

/// Why the gate holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum HoldReason {
    Force { newtons: f64 },
    StaleJoints { age_ms: f64 },
    StaleCamera { age_ms: f64 },
    StaleForce { age_ms: f64 },
    DeadlineMissed { late_ms: f64 },
    StaleTarget { age_ms: f64 },
    NonFinite,
}

impl std::fmt::Display for HoldReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HoldReason::Force { newtons } => write!(f, "force {newtons:.2} N above the limit"),
            HoldReason::StaleJoints { age_ms } => write!(f, "joint data {age_ms:.0} ms old"),
            HoldReason::StaleCamera { age_ms } => write!(f, "camera frame {age_ms:.0} ms old"),
            HoldReason::StaleForce { age_ms } => write!(f, "F/T data {age_ms:.0} ms old"),
            HoldReason::DeadlineMissed { late_ms } => {
                write!(f, "control tick {late_ms:.1} ms late")
            }
            HoldReason::StaleTarget { age_ms } => {
                write!(f, "newest policy output {age_ms:.0} ms old")
            }
            HoldReason::NonFinite => write!(f, "policy output not finite"),
        }
    }
}

/// What the runner knows this tick, apart from the goal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inputs {
    /// Ages of the newest joint, camera and F/T samples, ms.
    pub joints_age_ms: f64,
    pub camera_age_ms: f64,
    pub force_age_ms: f64,
    /// Age of the newest policy output, ms.
    pub target_age_ms: f64,
    /// ‖(fx, fy, fz)‖ of the newest F/T sample, N.
    pub force_n: f64,
    /// How late this tick started, ms (0 when on time).
    pub late_ms: f64,
}

/// What to send.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Verdict {
    /// A safe goal, and whether clamping or rate limiting changed it.
    Move {
        goal: [f64; PSM_JOINTS],
        limited: bool,
    },
    /// Send nothing this tick: a stream is late (past its limit, within the grace).
    Wait { reason: HoldReason },
    /// Send `hold` (the first time; the runner sends nothing more while held).
    Hold { reason: HoldReason, first: bool },
}

/// How a stream's age compares with its limit.
enum Age {
    Fresh,
    Late,
    /// Past the limit and the grace, or unreadable (NaN, no sample yet).
    Lost,
}

fn age(age_ms: f64, limit_ms: f64, grace_ms: f64) -> Age {
    if within(age_ms, limit_ms) {
        Age::Fresh
    } else if within(age_ms, limit_ms + grace_ms) {
        Age::Late
    } else {
        Age::Lost
    }
}

/// `value <= limit`, false for NaN: an unreadable input is never "within".
fn within(value: f64, limit: f64) -> bool {
    value <= limit
}

pub struct SafetyGate {
    cfg: SafetyConfig,
    last: Option<[f64; PSM_JOINTS]>,
    held: Option<HoldReason>,
    /// Deadline misses tolerated before holding (a single late tick at start-up is
    /// common; more than this in a row is not).
    pub deadline_grace: u32,
    misses_in_a_row: u32,
}

impl SafetyGate {
    /// `start`: where the arm is commanded to be now (seed with `setpoint_js`, as the
    /// dVRK examples do, so the first step is small).
    pub fn new(cfg: SafetyConfig, start: Option<[f64; PSM_JOINTS]>) -> Self {
        SafetyGate {
            cfg,
            last: start,
            held: None,
            deadline_grace: 0,
            misses_in_a_row: 0,
        }
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    pub fn held(&self) -> Option<HoldReason> {
        self.held
    }

    /// Leaves the hold (operator's decision); the next goal starts from `start`.
    pub fn reset(&mut self, start: [f64; PSM_JOINTS]) {
        self.held = None;
        self.last = Some(start);
        self.misses_in_a_row = 0;
    }

    fn trip(&mut self, reason: HoldReason) -> Verdict {
        let first = self.held.is_none();
        self.held.get_or_insert(reason);
        Verdict::Hold {
            reason: self.held.unwrap_or(reason),
            first,
        }
    }

    /// Checks one tick's goal.
    pub fn check(&mut self, goal: &[f64; PSM_JOINTS], inputs: &Inputs) -> Verdict {
        if self.held.is_some() {
            return self.trip(HoldReason::NonFinite);
        }
        let c = &self.cfg;
        if !within(inputs.force_n, c.force_limit_n) {
            return self.trip(HoldReason::Force {
                newtons: inputs.force_n,
            });
        }
        let streams = [
            (
                inputs.joints_age_ms,
                c.stale_joints_ms,
                HoldReason::StaleJoints {
                    age_ms: inputs.joints_age_ms,
                },
            ),
            (
                inputs.camera_age_ms,
                c.stale_camera_ms,
                HoldReason::StaleCamera {
                    age_ms: inputs.camera_age_ms,
                },
            ),
            (
                inputs.force_age_ms,
                c.stale_force_ms,
                HoldReason::StaleForce {
                    age_ms: inputs.force_age_ms,
                },
            ),
            (
                inputs.target_age_ms,
                c.stale_target_ms,
                HoldReason::StaleTarget {
                    age_ms: inputs.target_age_ms,
                },
            ),
        ];
        let mut late = None;
        for (age_ms, limit_ms, reason) in streams {
            match age(age_ms, limit_ms, c.stale_grace_ms) {
                Age::Fresh => {}
                Age::Late => {
                    late.get_or_insert(reason);
                }
                Age::Lost => return self.trip(reason),
            }
        }
        if inputs.late_ms > 0.0 {
            self.misses_in_a_row += 1;
            if self.misses_in_a_row > self.deadline_grace {
                return self.trip(HoldReason::DeadlineMissed {
                    late_ms: inputs.late_ms,
                });
            }
        } else {
            self.misses_in_a_row = 0;
        }
        if goal.iter().any(|v| !v.is_finite()) {
            return self.trip(HoldReason::NonFinite);
        }
        if let Some(reason) = late {
            return Verdict::Wait { reason };
        }
        let mut out = *goal;
        let mut limited = false;
        for j in 0..PSM_JOINTS {
            let clamped = out[j].clamp(c.joint_min[j], c.joint_max[j]);
            let stepped = match self.last {
                Some(last) => clamped.clamp(last[j] - c.max_step[j], last[j] + c.max_step[j]),
                None => clamped,
            };
            limited |= stepped != out[j];
            out[j] = stepped;
        }
        self.last = Some(out);
        Verdict::Move { goal: out, limited }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok() -> Inputs {
        Inputs {
            joints_age_ms: 5.0,
            camera_age_ms: 20.0,
            force_age_ms: 2.0,
            target_age_ms: 30.0,
            force_n: 0.3,
            late_ms: 0.0,
        }
    }

    const HOME: [f64; 7] = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.2];

    #[test]
    fn out_of_limit_goals_are_clamped_then_rate_limited() {
        let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        let mut goal = HOME;
        goal[2] = 0.5; // beyond the 0.24 m insertion limit
        goal[0] = 0.004; // within one step
        match g.check(&goal, &ok()) {
            Verdict::Move { goal: out, limited } => {
                assert!(limited);
                assert_eq!(out[0], 0.004);
                assert!(
                    (out[2] - 0.1005).abs() < 1e-12,
                    "one 0.5 mm step: {}",
                    out[2]
                );
            }
            v => panic!("{v:?}"),
        }
        // Repeating the goal walks towards the clamped limit, never past it.
        let mut last = 0.0;
        for _ in 0..1000 {
            if let Verdict::Move { goal: out, .. } = g.check(&goal, &ok()) {
                last = out[2];
            }
        }
        assert_eq!(last, 0.24);
    }

    #[test]
    fn a_force_spike_holds_at_once_and_stays_held() {
        let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        assert!(matches!(g.check(&HOME, &ok()), Verdict::Move { .. }));
        let spike = Inputs {
            force_n: 7.5,
            ..ok()
        };
        assert_eq!(
            g.check(&HOME, &spike),
            Verdict::Hold {
                reason: HoldReason::Force { newtons: 7.5 },
                first: true
            }
        );
        // Latched: fine inputs do not resume motion.
        assert!(matches!(
            g.check(&HOME, &ok()),
            Verdict::Hold {
                first: false,
                reason: HoldReason::Force { .. }
            }
        ));
        g.reset(HOME);
        assert!(matches!(g.check(&HOME, &ok()), Verdict::Move { .. }));
    }

    #[test]
    fn stale_inputs_nan_and_missed_deadlines_hold() {
        let cases = [
            (
                Inputs {
                    camera_age_ms: 500.0,
                    ..ok()
                },
                HOME,
            ),
            (
                Inputs {
                    force_age_ms: f64::NAN,
                    ..ok()
                },
                HOME,
            ),
            (
                Inputs {
                    joints_age_ms: 141.0, // past 40 ms + the 100 ms grace
                    ..ok()
                },
                HOME,
            ),
            (
                Inputs {
                    force_age_ms: f64::INFINITY,
                    ..ok()
                },
                HOME,
            ),
            (
                Inputs {
                    force_n: f64::NAN,
                    ..ok()
                },
                HOME,
            ),
            (
                Inputs {
                    late_ms: 3.0,
                    ..ok()
                },
                HOME,
            ),
        ];
        for (inputs, goal) in cases {
            let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
            assert!(
                matches!(g.check(&goal, &inputs), Verdict::Hold { first: true, .. }),
                "{inputs:?}"
            );
        }
        let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        let mut nan = HOME;
        nan[4] = f64::NAN;
        assert_eq!(
            g.check(&nan, &ok()),
            Verdict::Hold {
                reason: HoldReason::NonFinite,
                first: true
            }
        );
    }

    #[test]
    fn deadline_grace_allows_isolated_late_ticks() {
        let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        g.deadline_grace = 1;
        let late = Inputs {
            late_ms: 2.0,
            ..ok()
        };
        assert!(matches!(g.check(&HOME, &late), Verdict::Move { .. }));
        assert!(matches!(g.check(&HOME, &ok()), Verdict::Move { .. }));
        assert!(matches!(g.check(&HOME, &late), Verdict::Move { .. }));
        assert!(matches!(g.check(&HOME, &late), Verdict::Hold { .. }));
    }

    #[test]
    fn a_late_stream_waits_then_holds_once_past_the_grace() {
        let mut g = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        let mut goal = HOME;
        goal[0] = 0.004;
        let ft_late = |age_ms| Inputs {
            force_age_ms: age_ms,
            ..ok()
        };
        // 20 ms limit: 21 and 120 ms old wait (nothing sent), as does a late target.
        for inputs in [
            ft_late(21.0),
            ft_late(120.0),
            Inputs {
                target_age_ms: 150.0,
                ..ok()
            },
        ] {
            assert!(
                matches!(g.check(&goal, &inputs), Verdict::Wait { .. }),
                "{inputs:?}"
            );
        }
        assert_eq!(g.held(), None);
        // Fresh again: the next step starts from the last command sent, not from a goal
        // skipped while waiting.
        match g.check(&goal, &ok()) {
            Verdict::Move { goal: out, .. } => assert_eq!(out[0], 0.004),
            v => panic!("{v:?}"),
        }
        // A force over the limit holds even while its stream is late.
        let mut f = SafetyGate::new(SafetyConfig::default(), Some(HOME));
        let spike = Inputs {
            force_n: 9.0,
            ..ft_late(30.0)
        };
        assert!(matches!(f.check(&HOME, &spike), Verdict::Hold { .. }));
        // Past the limit and the grace: held, latched.
        assert_eq!(
            g.check(&goal, &ft_late(120.5)),
            Verdict::Hold {
                reason: HoldReason::StaleForce { age_ms: 120.5 },
                first: true
            }
        );
        assert!(matches!(
            g.check(&goal, &ok()),
            Verdict::Hold { first: false, .. }
        ));
        // No grace: the limit itself holds.
        let mut strict = SafetyGate::new(
            SafetyConfig {
                stale_grace_ms: 0.0,
                ..SafetyConfig::default()
            },
            Some(HOME),
        );
        assert!(matches!(
            strict.check(&goal, &ft_late(21.0)),
            Verdict::Hold { .. }
        ));
    }
}
