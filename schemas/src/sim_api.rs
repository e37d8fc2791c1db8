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
}

impl Outcome {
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
