//! The simulated rig's episode contract, shared by the simulator (`sim`, which serves it
//! on its HTTP control endpoint) and its clients (`daq`'s simulated-rig adapter, tests):
//! what starts an episode ([`EpisodeSpec`]) and the judge's verdict ([`Outcome`]).
//!
//! Wire form (JSON): `POST /episode/start` takes an [`EpisodeStart`] (every field
//! optional); `GET /outcome` answers an [`OutcomeReply`] (the outcome's fields flattened,
//! plus `ended` and `episode_id`).

use serde::{Deserialize, Serialize};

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

impl Material {
    pub fn as_str(self) -> &'static str {
        match self {
            Material::Seen => "seen",
            Material::Unseen => "unseen",
        }
    }
}

impl std::fmt::Display for Material {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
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
    /// The paper's ranges: x, y ±15 mm, yaw ±30°, height ±10 mm.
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

/// Body of `POST /episode/start`: what is not given comes from the simulator's scenario.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeStart {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub material: Option<Material>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ranges: Option<Ranges>,
}

/// The judge's verdict on an episode: the paper's three success conditions and what
/// happened on the way.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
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
    /// Time of the first contact of a tool with the tissue or the board, s.
    #[serde(default)]
    pub first_contact_s: Option<f64>,
    /// Closest any tool tip came to the grasp point (the resting flap's tip), mm.
    #[serde(default)]
    pub closest_tip_mm: Option<f64>,
    /// Farthest any tool tip got from where it started, mm.
    #[serde(default)]
    pub max_travel_mm: f64,
    /// Where each tool tip (PSM1, PSM2) ended, in the board's frame, mm.
    #[serde(default)]
    pub final_tip_mm: [[f64; 3]; 2],
    /// Where the tip was when the jaws first closed on air: why that grasp missed.
    #[serde(default)]
    pub first_air_grasp: Option<AirGrasp>,
}

/// A jaw closing that caught nothing, and which of the grasp's conditions it missed (a
/// grasp needs the tip within the grasp radius of the resting flap's tip, in x and y,
/// pressing on the pad, with the flap flat).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AirGrasp {
    /// Episode time, s.
    pub t_s: f64,
    /// Tip to the grasp point in the board's x-y plane, mm (the radius is 4 mm).
    pub lateral_mm: f64,
    /// Within the judge's grasp radius of the grasp point (in x and y).
    #[serde(default)]
    pub near: bool,
    /// Tip height above the resting flap's tip, mm (negative: pressed into the pad).
    pub above_mm: f64,
    /// The tip pressed on the tissue or the board.
    pub pressing: bool,
    /// It pressed on the pad (not the board beside it).
    pub on_pad: bool,
}

/// How far an attempt got, in the order the task is done: each phase implies the ones
/// before it were reached (except that a tool may touch the board before approaching).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// No tool tip travelled [`Phase::MOVED_MM`].
    NeverMoved,
    /// A tool moved, but never came within [`Phase::APPROACH_MM`] of the grasp point.
    Moved,
    /// A tool tip came within [`Phase::APPROACH_MM`] of the grasp point, without contact.
    Approached,
    /// A tool touched the tissue or the board, without grasping the flap.
    Touched,
    /// The flap was grasped, but never lifted to the uncover angle.
    Grasped,
    /// Grasped and lifted past the uncover angle, but not held (dropped, slipped, too short).
    Uncovered,
    /// Uncovered and held to the end (the paper's conditions a and b).
    Held,
}

impl Phase {
    /// Travel that counts as having moved, mm (well above servo noise).
    pub const MOVED_MM: f64 = 5.0;
    /// Distance to the grasp point that counts as an approach, mm (2.5× the grasp radius).
    pub const APPROACH_MM: f64 = 10.0;

    pub const ALL: [Phase; 7] = [
        Phase::NeverMoved,
        Phase::Moved,
        Phase::Approached,
        Phase::Touched,
        Phase::Grasped,
        Phase::Uncovered,
        Phase::Held,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Phase::NeverMoved => "never moved",
            Phase::Moved => "moved",
            Phase::Approached => "approached",
            Phase::Touched => "touched",
            Phase::Grasped => "grasped",
            Phase::Uncovered => "uncovered",
            Phase::Held => "held",
        }
    }
}

impl Outcome {
    /// The furthest phase reached.
    pub fn phase(&self) -> Phase {
        if self.held_without_drop {
            Phase::Held
        } else if self.grasped_and_uncovered {
            Phase::Uncovered
        } else if self.grasps > 0 {
            Phase::Grasped
        } else if self.first_contact_s.is_some() {
            Phase::Touched
        } else if self.closest_tip_mm.is_some_and(|d| d <= Phase::APPROACH_MM) {
            Phase::Approached
        } else if self.max_travel_mm >= Phase::MOVED_MM {
            Phase::Moved
        } else {
            Phase::NeverMoved
        }
    }

    /// The one-line summary an operator reads.
    pub fn summary(&self) -> String {
        format!(
            "success={} uncovered={} held={} not_damaged={} max_force={:.2} N",
            self.success,
            self.grasped_and_uncovered,
            self.held_without_drop,
            self.not_damaged,
            self.max_force_n
        )
    }
}

/// `GET /outcome`: the outcome so far (or the frozen one once the episode ended).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OutcomeReply {
    #[serde(flatten)]
    pub outcome: Outcome,
    /// The episode was stopped and the outcome frozen.
    #[serde(default)]
    pub ended: bool,
    #[serde(default)]
    pub episode_id: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outcome_reply_is_flat_json() {
        let r = OutcomeReply {
            outcome: Outcome {
                success: true,
                max_force_n: 1.5,
                ..Default::default()
            },
            ended: true,
            episode_id: 3,
        };
        let v: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(v["success"], true);
        assert_eq!(v["max_force_n"], 1.5);
        assert_eq!(v["episode_id"], 3);
        let back: OutcomeReply = serde_json::from_value(v).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn phase_is_the_furthest_reached() {
        let mut o = Outcome::default();
        assert_eq!(o.phase(), Phase::NeverMoved);
        o.max_travel_mm = 30.0;
        o.closest_tip_mm = Some(25.0);
        assert_eq!(o.phase(), Phase::Moved);
        o.closest_tip_mm = Some(6.0);
        assert_eq!(o.phase(), Phase::Approached);
        o.first_contact_s = Some(3.2);
        assert_eq!(o.phase(), Phase::Touched);
        o.grasps = 1;
        assert_eq!(o.phase(), Phase::Grasped);
        o.grasped_and_uncovered = true;
        assert_eq!(o.phase(), Phase::Uncovered);
        o.held_without_drop = true;
        assert_eq!(o.phase(), Phase::Held);
        // Records written before the tool tracking parse, as "never moved".
        let old = r#"{"grasped_and_uncovered":false,"held_without_drop":false,"not_damaged":true,
            "success":false,"t":16.0,"mean_force_n":0.0,"max_force_n":0.0,"longest_hold_s":0.0,
            "max_angle_deg":0.0,"grasps":0,"air_grasps":0,"drops":0,"slips":0,"arm_fault":false}"#;
        let o: Outcome = serde_json::from_str(old).unwrap();
        assert_eq!(o.phase(), Phase::NeverMoved);
    }

    #[test]
    fn episode_start_omits_what_is_not_given() {
        let s = EpisodeStart {
            seed: Some(4),
            material: Some(Material::Unseen),
            ranges: None,
        };
        assert_eq!(
            serde_json::to_string(&s).unwrap(),
            r#"{"seed":4,"material":"unseen"}"#
        );
        assert!(serde_json::from_str::<EpisodeStart>(r#"{"sed":1}"#).is_err());
    }
}
