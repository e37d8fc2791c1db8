//! The failure-mode table of `host report`: the phase each rollout reached (never moved,
//! moved, approached, touched, grasped, uncovered, held — `schemas::sim_api::Phase`), per
//! policy and tissue, from the judge's outcome that daq writes into each episode's end
//! record on the simulated rig. A rollout without one (a real rig, an older recording)
//! counts as "not judged".

use schemas::sim_api::{AirGrasp, Outcome, Phase};
use serde::Serialize;

/// What the table needs of one rollout.
#[derive(Clone, Debug)]
pub struct Judged<'a> {
    pub tissue: &'a str,
    pub success: bool,
    pub outcome: Option<&'a Outcome>,
}

/// One policy on one tissue.
#[derive(Clone, Debug, Serialize)]
pub struct PhaseRow {
    pub policy: String,
    pub tissue: String,
    pub rollouts: usize,
    /// Rollouts per phase reached, in [`Phase::ALL`]'s order.
    pub reached: Vec<(Phase, usize)>,
    pub successes: usize,
    /// Rollouts whose recording carries no judge's outcome.
    pub not_judged: usize,
}

/// One group of a table: a policy's rollouts on one tissue ("" when not split).
struct Group<'p, 'o> {
    policy: &'p str,
    tissue: String,
    rollouts: Vec<&'p Judged<'o>>,
}

/// Every policy, per tissue (in sorted order) unless `split_tissue` is off; empty groups
/// left out. Both tables are made of these.
fn groups<'p, 'o>(
    policies: &'p [(String, Vec<Judged<'o>>)],
    split_tissue: bool,
) -> Vec<Group<'p, 'o>> {
    let mut tissues: Vec<String> = if split_tissue {
        policies
            .iter()
            .flat_map(|(_, rs)| rs.iter().map(|r| r.tissue.to_owned()))
            .collect()
    } else {
        vec![String::new()]
    };
    tissues.sort();
    tissues.dedup();
    let mut out = Vec::new();
    for tissue in &tissues {
        for (policy, rs) in policies {
            let rollouts: Vec<&Judged> = rs
                .iter()
                .filter(|r| !split_tissue || r.tissue == tissue)
                .collect();
            if !rollouts.is_empty() {
                out.push(Group {
                    policy,
                    tissue: tissue.clone(),
                    rollouts,
                });
            }
        }
    }
    out
}

/// The tissue column's text.
fn tissue_label(tissue: &str) -> &str {
    if tissue.is_empty() {
        "all"
    } else {
        tissue
    }
}

/// The rows: every policy, per tissue (in sorted order) unless `split_tissue` is off.
pub fn rows(policies: &[(String, Vec<Judged<'_>>)], split_tissue: bool) -> Vec<PhaseRow> {
    groups(policies, split_tissue)
        .into_iter()
        .map(|g| {
            let sel = &g.rollouts;
            let reached = Phase::ALL
                .iter()
                .map(|p| {
                    let n = sel
                        .iter()
                        .filter(|r| r.outcome.as_ref().is_some_and(|o| o.phase() == *p))
                        .count();
                    (*p, n)
                })
                .collect();
            PhaseRow {
                policy: g.policy.to_owned(),
                rollouts: sel.len(),
                reached,
                successes: sel.iter().filter(|r| r.success).count(),
                not_judged: sel.iter().filter(|r| r.outcome.is_none()).count(),
                tissue: g.tissue,
            }
        })
        .collect()
}

/// The table as Markdown.
pub fn markdown(rows: &[PhaseRow]) -> String {
    let mut s = String::from(
        "### How far each rollout got\n\nThe furthest phase each rollout reached, judged by the \
         simulator (moved: a tool tip travelled 5 mm; approached: within 10 mm of the grasp \
         point; touched: contact with the tissue or board; uncovered: grasped and lifted past \
         45°; held: uncovered and held to the end).\n\n| Policy | Tissue | Rollouts |",
    );
    for p in Phase::ALL {
        s += &format!(" {} |", p.as_str());
    }
    s += " success | not judged |\n|---|---|---|";
    s += &"---|".repeat(Phase::ALL.len() + 2);
    s.push('\n');
    for r in rows {
        s += &format!(
            "| {} | {} | {} |",
            r.policy,
            tissue_label(&r.tissue),
            r.rollouts
        );
        for (_, n) in &r.reached {
            s += &format!(" {n} |");
        }
        s += &format!(" {} | {} |\n", r.successes, r.not_judged);
    }
    s
}

/// The table as CSV.
pub fn csv(rows: &[PhaseRow]) -> String {
    let mut s = String::from("policy,tissue,rollouts");
    for p in Phase::ALL {
        s += &format!(",{}", p.as_str().replace(' ', "_"));
    }
    s += ",success,not_judged\n";
    for r in rows {
        s += &format!("{},{},{}", r.policy, r.tissue, r.rollouts);
        for (_, n) in &r.reached {
            s += &format!(",{n}");
        }
        s += &format!(",{},{}\n", r.successes, r.not_judged);
    }
    s
}

/// Why the rollouts that never grasped missed, per policy and tissue: where the jaws
/// first closed on air (the judge's `first_air_grasp`), against two of the grasp's
/// conditions — pressing on the tissue, and within the grasp radius of the grasp point.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MissRow {
    pub policy: String,
    pub tissue: String,
    /// Judged rollouts with no grasp at all.
    pub never_grasped: usize,
    /// Of those, the jaws never closed.
    pub never_closed: usize,
    /// Closed above the tissue, within the radius: the height was wrong.
    pub above_near: usize,
    /// Closed above the tissue, outside the radius.
    pub above_wide: usize,
    /// Pressed on the tissue, outside the radius: the aim was wrong.
    pub pressing_wide: usize,
    /// Pressed within the radius, and still no grasp (on the board, or the flap not flat).
    pub pressing_near: usize,
    /// Closed on air, but the recording predates `first_air_grasp`.
    pub not_recorded: usize,
    /// Medians over the recorded first air grasps.
    pub median_lateral_mm: Option<f64>,
    pub median_above_mm: Option<f64>,
    pub median_t_s: Option<f64>,
}

/// The miss rows, grouped as [`rows`] groups (rows with no never-grasped rollout kept:
/// a zero is a result).
pub fn misses(policies: &[(String, Vec<Judged<'_>>)], split_tissue: bool) -> Vec<MissRow> {
    groups(policies, split_tissue)
        .into_iter()
        .map(|g| {
            let missed: Vec<&Outcome> = g
                .rollouts
                .iter()
                .filter_map(|r| r.outcome)
                .filter(|o| o.grasps == 0)
                .collect();
            let firsts: Vec<&AirGrasp> = missed
                .iter()
                .filter_map(|o| o.first_air_grasp.as_ref())
                .collect();
            let count = |f: &dyn Fn(&AirGrasp) -> bool| firsts.iter().filter(|a| f(a)).count();
            let median = |f: &dyn Fn(&AirGrasp) -> f64| {
                let mut v: Vec<f64> = firsts.iter().map(|a| f(a)).collect();
                v.sort_by(f64::total_cmp);
                (!v.is_empty()).then(|| {
                    let m = v.len() / 2;
                    if v.len() % 2 == 1 {
                        v[m]
                    } else {
                        (v[m - 1] + v[m]) / 2.0
                    }
                })
            };
            MissRow {
                never_grasped: missed.len(),
                never_closed: missed.iter().filter(|o| o.air_grasps == 0).count(),
                above_near: count(&|a| !a.pressing && a.near),
                above_wide: count(&|a| !a.pressing && !a.near),
                pressing_wide: count(&|a| a.pressing && !a.near),
                pressing_near: count(&|a| a.pressing && a.near),
                not_recorded: missed
                    .iter()
                    .filter(|o| o.air_grasps > 0 && o.first_air_grasp.is_none())
                    .count(),
                median_lateral_mm: median(&|a| a.lateral_mm),
                median_above_mm: median(&|a| a.above_mm),
                median_t_s: median(&|a| a.t_s),
                policy: g.policy.to_owned(),
                tissue: g.tissue,
            }
        })
        .collect()
}

/// The miss table as Markdown.
pub fn misses_markdown(rows: &[MissRow]) -> String {
    let mut s = String::from(
        "### Why the grasps missed

For the rollouts that never grasped: where the jaws first \
         closed on air. Above: the tip was not pressing on the tissue; near: within the \
         judge's grasp radius of the grasp point in x and y. Medians over those first \
         closings: distance to the grasp point in x-y, height above the resting flap's tip, \
         episode time.\n\n| Policy | Tissue | never grasped | never closed | above, near | \
         above, wide | pressing, wide | pressing, near | not recorded | lateral (mm) | \
         above (mm) | time (s) |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let f = |v: Option<f64>| v.map_or("–".to_owned(), |v| format!("{v:.1}"));
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.policy,
            tissue_label(&r.tissue),
            r.never_grasped,
            r.never_closed,
            r.above_near,
            r.above_wide,
            r.pressing_wide,
            r.pressing_near,
            r.not_recorded,
            f(r.median_lateral_mm),
            f(r.median_above_mm),
            f(r.median_t_s),
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_each_rollout_at_its_furthest_phase() {
        let touched = Outcome {
            max_travel_mm: 40.0,
            closest_tip_mm: Some(3.0),
            first_contact_s: Some(2.0),
            ..Default::default()
        };
        let held = Outcome {
            grasps: 1,
            grasped_and_uncovered: true,
            held_without_drop: true,
            success: true,
            ..touched.clone()
        };
        let j = |tissue, success, outcome| Judged {
            tissue,
            success,
            outcome,
        };
        let policies = vec![(
            "force".to_owned(),
            vec![
                j("seen", false, Some(&touched)),
                j("seen", true, Some(&held)),
                j("unseen", false, None),
            ],
        )];
        let r = rows(&policies, true);
        assert_eq!(r.len(), 2);
        assert_eq!((r[0].tissue.as_str(), r[0].rollouts), ("seen", 2));
        let n = |row: &PhaseRow, p: Phase| row.reached.iter().find(|x| x.0 == p).unwrap().1;
        assert_eq!(n(&r[0], Phase::Touched), 1);
        assert_eq!(n(&r[0], Phase::Held), 1);
        assert_eq!(n(&r[0], Phase::NeverMoved), 0);
        assert_eq!((r[0].successes, r[0].not_judged), (1, 0));
        assert_eq!((r[1].rollouts, r[1].not_judged), (1, 1));
        let md = markdown(&r);
        assert!(
            md.contains("| force | seen | 2 | 0 | 0 | 0 | 1 | 0 | 0 | 1 | 1 | 0 |"),
            "{md}"
        );
        assert!(csv(&r).starts_with("policy,tissue,rollouts,never_moved,moved,"));
    }

    #[test]
    fn a_miss_is_filed_by_where_the_jaws_first_closed_on_air() {
        let air = |pressing, near, lateral_mm, above_mm| Outcome {
            air_grasps: 1,
            first_air_grasp: Some(AirGrasp {
                t_s: 5.0,
                lateral_mm,
                near,
                above_mm,
                pressing,
                on_pad: pressing,
            }),
            ..Default::default()
        };
        let high = air(false, true, 1.0, 3.0);
        let higher = air(false, true, 2.0, 5.0);
        let wide = air(true, false, 6.0, -0.5);
        let never = Outcome::default();
        let old = Outcome {
            air_grasps: 2,
            ..Default::default()
        };
        let grasped = Outcome {
            grasps: 1,
            air_grasps: 1,
            ..Default::default()
        };
        let j = |outcome| Judged {
            tissue: "seen",
            success: false,
            outcome: Some(outcome),
        };
        let policies = vec![(
            "force".to_owned(),
            vec![
                j(&high),
                j(&higher),
                j(&wide),
                j(&never),
                j(&old),
                j(&grasped),
            ],
        )];
        let m = misses(&policies, true);
        assert_eq!(m.len(), 1);
        let r = &m[0];
        assert_eq!(
            (
                r.never_grasped,
                r.never_closed,
                r.above_near,
                r.above_wide,
                r.pressing_wide,
                r.pressing_near,
                r.not_recorded
            ),
            (5, 1, 2, 0, 1, 0, 1)
        );
        assert_eq!(r.median_lateral_mm, Some(2.0));
        assert_eq!(r.median_above_mm, Some(3.0));
        let md = misses_markdown(&m);
        assert!(
            md.contains("| force | seen | 5 | 1 | 2 | 0 | 1 | 0 | 1 | 2.0 | 3.0 | 5.0 |"),
            "{md}"
        );
    }
}
