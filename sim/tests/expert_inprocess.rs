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
