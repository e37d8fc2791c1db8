//! Expert success over seeded episodes, in-process (world stepped faster than real time).

use sim::config::AtiConfig;
use sim::expert::{run_expert, ExpertConfig, LocalRig};
use sim::world::{EpisodeSpec, JudgeConfig, Material, Ranges, World, WorldConfig};

fn success_rate(material: Material) -> (usize, usize, Vec<String>) {
    let mut ok = 0;
    let mut lines = Vec::new();
    for seed in 0..20u64 {
        let spec = EpisodeSpec {
            seed,
            material,
            ranges: Ranges::default(),
        };
        let world = World::new(&WorldConfig::default(), &spec, &JudgeConfig::default());
        let mut rig = LocalRig::new(world, &AtiConfig::default());
        let report = run_expert(&mut rig, seed, &ExpertConfig::default()).unwrap();
        let o = rig.world.outcome();
        if o.success {
            ok += 1;
        }
        lines.push(format!("{material:?} seed {seed}: {report:?} {o:?}"));
    }
    (ok, 20, lines)
}

#[test]
fn expert_succeeds_on_both_materials() {
    for m in [Material::Seen, Material::Unseen] {
        let (ok, n, lines) = success_rate(m);
        for l in &lines {
            eprintln!("{l}");
        }
        assert!(ok * 100 >= 95 * n, "{m:?}: {ok}/{n} successes");
    }
}

/// With every episode showing a recovery, the judge sees one closing on air above the
/// flap, then the grasp, and the retraction still succeeds; with none, no air grasp.
#[test]
fn a_shown_recovery_closes_on_air_once_then_grasps() {
    let recovering = ExpertConfig {
        recoveries: 1.0,
        ..ExpertConfig::default()
    };
    let mut ok = 0;
    for seed in 0..10u64 {
        let spec = EpisodeSpec {
            seed,
            material: Material::Seen,
            ranges: Ranges::default(),
        };
        let mut outcomes = Vec::new();
        for cfg in [&ExpertConfig::default(), &recovering] {
            let world = World::new(&WorldConfig::default(), &spec, &JudgeConfig::default());
            let mut rig = LocalRig::new(world, &AtiConfig::default());
            let report = run_expert(&mut rig, seed, cfg).unwrap();
            outcomes.push((report, rig.world.outcome()));
        }
        let [(plain_r, plain), (rec_r, rec)] = &outcomes[..] else {
            unreachable!()
        };
        assert!(
            !plain_r.recovered && plain.air_grasps == 0,
            "seed {seed}: {plain:?}"
        );
        assert!(rec_r.recovered, "seed {seed}: {rec_r:?}");
        assert_eq!((rec.air_grasps, rec.grasps), (1, 1), "seed {seed}: {rec:?}");
        let a = rec.first_air_grasp.expect("the closing on air is recorded");
        assert!(
            !a.pressing && a.near && a.above_mm > 1.0,
            "seed {seed}: {a:?}"
        );
        ok += usize::from(rec.success);
    }
    assert!(ok >= 9, "{ok}/10 recovering episodes succeeded");
}
