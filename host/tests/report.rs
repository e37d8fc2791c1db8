//! `report` on synthetic rollouts with known forces: pooled mean / std / max, success
//! rates, and the Welch t-test against a hand-computed example; Tables I and II (one per
//! tissue) as Markdown and CSV; Figures 3 and 4 as PNG and SVG.

use std::path::Path;

use host::report::{self, Pooled, ReportArgs};
use host::synth::{self, SynthSpec};
use schemas::recording::Label;

/// A rollout whose F/T forces have exactly these norms (split over x, y, z as 0.48, 0.6,
/// 0.64 of the value: 0.48² + 0.6² + 0.64² = 1).
fn rollout(dir: &Path, name: &str, ep: u32, norms: &[f64], ok: bool, tissue: &str) {
    let forces: Vec<[f64; 3]> = norms
        .iter()
        .map(|f| [0.48 * f, 0.6 * f, 0.64 * f])
        .collect();
    let spec = SynthSpec {
        episode: ep,
        label: if ok { Label::Success } else { Label::Failure },
        tissue: tissue.into(),
        forces: Some(forces),
        ..SynthSpec::default()
    };
    std::fs::create_dir_all(dir).unwrap();
    synth::write_episode(&dir.join(name), &spec).unwrap();
}

#[test]
fn welch_matches_hand_computed_example() {
    // A = 1..5: mean 3, s² = 2.5. B = 6, 8, 10, 12: mean 9, s² = 20/3.
    // se² = 2.5/5 + (20/3)/4 = 0.5 + 5/3 = 13/6; t = -6 / sqrt(13/6) = -4.076197...
    // df = (13/6)² / (0.5²/4 + (5/3)²/3) = 4.694444 / 0.988426 = 4.749413...
    let a = Pooled::of(&[1.0, 2.0, 3.0, 4.0, 5.0]);
    let b = Pooled::of(&[6.0, 8.0, 10.0, 12.0]);
    let w = report::welch(&a, &b).unwrap();
    let t = -6.0 / (13.0f64 / 6.0).sqrt();
    let df = (13.0f64 / 6.0).powi(2) / (0.25 / 4.0 + (25.0 / 9.0) / 3.0);
    assert!((w.t - t).abs() < 1e-12, "{}", w.t);
    assert!((w.t + 4.076197).abs() < 1e-6);
    assert!(
        (w.df - df).abs() < 1e-9 && (w.df - 4.749413).abs() < 1e-5,
        "{}",
        w.df
    );
    // p = 2 * P(T_df > |t|), by numeric integration of the Student t density (Simpson),
    // independent of statrs.
    let pdf = |x: f64| {
        let v = df;
        (1.0 + x * x / v).powf(-(v + 1.0) / 2.0)
    };
    let simpson = |lo: f64, hi: f64, n: usize| {
        let h = (hi - lo) / n as f64;
        let mut s = pdf(lo) + pdf(hi);
        for i in 1..n {
            s += pdf(lo + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        s * h / 3.0
    };
    // normalising constant over (-L, L) plus the analytic-free tail: integrate far out.
    let l = 4000.0;
    let norm = 2.0 * simpson(0.0, l, 4_000_000);
    let tail = simpson(t.abs(), l, 4_000_000);
    let p = 2.0 * tail / norm;
    assert!((w.p - p).abs() < 1e-5, "statrs {} vs integral {p}", w.p);
    assert!(w.p > 0.005 && w.p < 0.02, "{}", w.p);
}

#[test]
fn tables_and_figures_from_rollouts() {
    let dir = tempfile::tempdir().unwrap();
    let fa = dir.path().join("force");
    let fb = dir.path().join("noforce");
    // Seen tissue: force policy 1,2,3 (ok) + 4,5 (failed); no force 6,8 (ok) + 10,12.
    rollout(&fa, "a0.mcap", 0, &[1.0, 2.0, 3.0], true, "seen");
    rollout(&fa, "a1.mcap", 1, &[4.0, 5.0], false, "seen");
    rollout(&fb, "b0.mcap", 0, &[6.0, 8.0], true, "seen");
    rollout(&fb, "b1.mcap", 1, &[10.0, 12.0], false, "seen");
    // Unseen tissue: one each.
    rollout(&fa, "a2.mcap", 2, &[0.5, 0.5, 1.5], true, "unseen");
    rollout(&fb, "b2.mcap", 2, &[2.0, 3.0, 7.0], false, "unseen");
    // An expert with the seen tissue only, as the demonstrations are.
    let fe = dir.path().join("expert");
    rollout(&fe, "e0.mcap", 0, &[0.5, 1.0], true, "seen");
    let out = dir.path().join("report");
    report::run(&ReportArgs {
        policies: vec![
            format!("Force Policy={}", fa.display()),
            format!("No Force Policy={}", fb.display()),
            format!("Scripted expert={}", fe.display()),
        ],
        out: out.clone(),
        bin_width: 0.5,
        no_tissue_split: false,
        reference: Some("paper".into()),
    })
    .unwrap();
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let seen = &j["tables"][0];
    assert_eq!(seen["tissue"], "seen");
    let r0 = &seen["rows"][0];
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    assert!((f(&r0["all"]["mean"]) - 3.0).abs() < 1e-9);
    assert!((f(&r0["all"]["std"]) - 2.5f64.sqrt()).abs() < 1e-9);
    assert!((f(&r0["all"]["max"]) - 5.0).abs() < 1e-9);
    assert!((f(&r0["successful"]["mean"]) - 2.0).abs() < 1e-9);
    assert!((f(&r0["success_rate"]) - 0.5).abs() < 1e-12);
    let r1 = &seen["rows"][1];
    assert!((f(&r1["all"]["mean"]) - 9.0).abs() < 1e-9);
    assert!((f(&r1["successful"]["max"]) - 8.0).abs() < 1e-9);
    assert!((f(&seen["welch"]["t"]) + 4.076197).abs() < 1e-5);
    let unseen = &j["tables"][1];
    assert_eq!(unseen["tissue"], "unseen");
    assert!((f(&unseen["rows"][0]["all"]["mean"]) - 2.5 / 3.0).abs() < 1e-9);
    assert!((f(&unseen["rows"][1]["success_rate"])).abs() < 1e-12);

    let md = std::fs::read_to_string(out.join("table1_seen.md")).unwrap();
    assert!(md.contains("Table I"), "{md}");
    assert!(
        md.contains("| Force Policy (All Rollouts) | 3.00 | 1.58 | 5.00 | 50% (1/2) |"),
        "{md}"
    );
    assert!(md.contains("t = -4.076"), "{md}");
    // The paper's Table I sits under the seen table, Table II under the unseen one.
    assert!(
        md.contains("| No Force Policy (All Rollouts) | 0.47 | 0.80 | 7.08 | 26% |"),
        "{md}"
    );
    assert!(md.contains("100% success, 0.14 ± 0.30 N"), "{md}");
    assert!(!md.contains("Table II"), "{md}");
    let md2 = std::fs::read_to_string(out.join("table2_unseen.md")).unwrap();
    assert!(md2.contains("t = -40.5"), "{md2}");
    let csv = std::fs::read_to_string(out.join("table2_unseen.csv")).unwrap();
    assert!(csv.starts_with("policy,rollouts,set,"), "{csv}");
    for stem in [
        "figure3a_seen_bar",
        "figure3b_seen_histogram",
        "figure3c_seen_difference",
        "figure4a_unseen_bar",
        "figure4b_unseen_histogram",
        "figure4c_unseen_difference",
    ] {
        let png = out.join(format!("{stem}.png"));
        let svg = out.join(format!("{stem}.svg"));
        assert!(png.exists() && svg.exists(), "{stem} missing");
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (720, 480));
        let s = std::fs::read_to_string(&svg).unwrap();
        assert!(s.contains("<svg") && s.contains("<rect"), "{stem}.svg");
    }
    // The expert is in the seen histogram's legend, not in the unseen one's, where it
    // has no rollout.
    let legend = |stem: &str| std::fs::read_to_string(out.join(format!("{stem}.svg"))).unwrap();
    assert!(legend("figure3b_seen_histogram").contains("Scripted expert"));
    assert!(!legend("figure4b_unseen_histogram").contains("Scripted expert"));
}

#[test]
fn histogram_is_normalised() {
    let h = report::histogram(&[0.1, 0.2, 0.6, 1.4, 9.0], 0.5, 4);
    assert_eq!(h, vec![0.4, 0.2, 0.2, 0.2]);
    assert!((h.iter().sum::<f64>() - 1.0).abs() < 1e-12);
}

#[test]
fn a_bad_reference_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("ref.toml");
    std::fs::write(&bad, "source = \"x\"\n[[table]]\ntissue = 1\n").unwrap();
    let e = report::Reference::load(bad.to_str().unwrap()).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("ref.toml") && msg.contains("not a valid reference"),
        "{msg}"
    );
    let e = report::Reference::load("/nonexistent/ref.toml").unwrap_err();
    assert!(format!("{e:#}").contains("cannot read"), "{e:#}");
}
