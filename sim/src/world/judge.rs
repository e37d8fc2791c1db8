//! The outcome judge: per-tick tallies of force, grasps and releases, and the verdict
//! under the paper's three success conditions.

use serde::{Deserialize, Serialize};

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
