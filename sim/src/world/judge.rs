//! The outcome judge: per-tick tallies of force, grasps and releases, and the verdict
//! under the paper's three success conditions.

use crate::vec3::{norm, sub};
use serde::{Deserialize, Serialize};

fn mm(v: [f64; 3]) -> [f64; 3] {
    [v[0] * 1e3, v[1] * 1e3, v[2] * 1e3]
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
    /// How far each tool got: where a failed attempt stopped.
    pub tools: [ToolTrack; 2],
    /// The first jaw closing on air, and where the tip was.
    pub first_air_grasp: Option<schemas::sim_api::AirGrasp>,
}

/// One tool's path over the episode, in board coordinates (what a failed rollout's
/// record needs to say how far it got).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ToolTrack {
    /// Tip at the first tick, m.
    pub start: Option<[f64; 3]>,
    /// Tip at the latest tick, m.
    pub last: [f64; 3],
    /// Farthest the tip got from its start, m.
    pub max_travel: f64,
    /// Closest the tip came to the resting flap's tip (the grasp point), m.
    pub closest_to_grasp_point: Option<f64>,
    /// Time of the tip's first contact with the tissue or the board, s.
    pub first_contact_t: Option<f64>,
}

impl ToolTrack {
    /// Counts one tick at episode time `t`: the tip at `tip_b`, the grasp point at
    /// `grasp_b` (both in B), `touching` whether it presses on the tissue or board.
    pub(super) fn record(&mut self, t: f64, tip_b: [f64; 3], grasp_b: [f64; 3], touching: bool) {
        let start = *self.start.get_or_insert(tip_b);
        self.last = tip_b;
        self.max_travel = self.max_travel.max(norm(sub(tip_b, start)));
        let d = norm(sub(tip_b, grasp_b));
        if self.closest_to_grasp_point.is_none_or(|c| d < c) {
            self.closest_to_grasp_point = Some(d);
        }
        if touching && self.first_contact_t.is_none() {
            self.first_contact_t = Some(t);
        }
    }
}

impl Tally {
    /// Counts one tick at episode time `t`: `force` is |F| on the tissue; `grasped` whether
    /// an arm holds the flap, which stands at `flap_angle` (rad).
    pub(super) fn record(
        &mut self,
        judge: &JudgeConfig,
        t: f64,
        force: f64,
        grasped: bool,
        flap_angle: f64,
    ) {
        self.ticks += 1;
        self.sum_force += force;
        if force > self.max_force {
            self.max_force = force;
        }
        if force > judge.damage_force_n {
            self.damaged = true;
        }
        if grasped && flap_angle > self.max_angle_grasped {
            self.max_angle_grasped = flap_angle;
        }
        let uncovered = grasped && flap_angle >= judge.uncover_angle_deg.to_radians();
        if uncovered {
            if self.first_uncovered_t.is_none() {
                self.first_uncovered_t = Some(t);
            }
            let start = *self.streak_start.get_or_insert(t);
            self.longest_hold_s = self.longest_hold_s.max(t - start);
        } else {
            self.streak_start = None;
        }
    }

    /// Counts the end of a grasp.
    pub(super) fn record_release(&mut self, kind: Release) {
        match kind {
            Release::Drop => self.drops += 1,
            Release::Slip => self.slips += 1,
        }
        if self.first_uncovered_t.is_some() {
            self.releases_after_uncover += 1;
        }
    }

    /// The verdict at episode time `t` (`grasped`, `flap_angle` as in [`Tally::record`];
    /// `arm_fault` whether any arm is in FAULT).
    pub(super) fn outcome(
        &self,
        judge: &JudgeConfig,
        t: f64,
        grasped: bool,
        flap_angle: f64,
        arm_fault: bool,
    ) -> Outcome {
        let a = self.first_uncovered_t.is_some();
        let still_up = grasped && flap_angle >= judge.uncover_angle_deg.to_radians();
        let b = a
            && self.releases_after_uncover == 0
            && still_up
            && self.longest_hold_s + 1e-9 >= judge.min_hold_s;
        let c = !self.damaged;
        let [t0, t1] = &self.tools;
        let earliest = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        Outcome {
            grasped_and_uncovered: a,
            held_without_drop: b,
            not_damaged: c,
            success: a && b && c,
            t,
            mean_force_n: if self.ticks > 0 {
                self.sum_force / self.ticks as f64
            } else {
                0.0
            },
            max_force_n: self.max_force,
            longest_hold_s: self.longest_hold_s,
            max_angle_deg: self.max_angle_grasped.to_degrees(),
            grasps: self.grasps,
            air_grasps: self.air_grasps,
            drops: self.drops,
            slips: self.slips,
            arm_fault,
            first_contact_s: earliest(t0.first_contact_t, t1.first_contact_t),
            closest_tip_mm: earliest(t0.closest_to_grasp_point, t1.closest_to_grasp_point)
                .map(|m| m * 1e3),
            max_travel_mm: t0.max_travel.max(t1.max_travel) * 1e3,
            final_tip_mm: [mm(t0.last), mm(t1.last)],
            first_air_grasp: self.first_air_grasp,
        }
    }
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

// The verdict is the control API's contract, shared with daq.
pub use schemas::sim_api::Outcome;
