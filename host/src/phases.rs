//! The failure-mode table of `host report`: the phase each rollout reached (never moved,
//! moved, approached, touched, grasped, uncovered, held — `schemas::sim_api::Phase`), per
//! policy and tissue, from the judge's outcome that daq writes into each episode's end
//! record on the simulated rig. A rollout without one (a real rig, an older recording)
//! counts as "not judged".

use schemas::sim_api::{Outcome, Phase};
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

/// The rows: every policy, per tissue (in sorted order) unless `split_tissue` is off.
pub fn rows(policies: &[(String, Vec<Judged<'_>>)], split_tissue: bool) -> Vec<PhaseRow> {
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
            let sel: Vec<&Judged> = rs
                .iter()
                .filter(|r| !split_tissue || r.tissue == tissue)
                .collect();
            if sel.is_empty() {
                continue;
            }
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
            out.push(PhaseRow {
                policy: policy.clone(),
                tissue: tissue.clone(),
                rollouts: sel.len(),
                reached,
                successes: sel.iter().filter(|r| r.success).count(),
                not_judged: sel.iter().filter(|r| r.outcome.is_none()).count(),
            });
        }
    }
    out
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
            if r.tissue.is_empty() {
                "all"
            } else {
                &r.tissue
            },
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
}
