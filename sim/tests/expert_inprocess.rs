//! Expert success over seeded episodes, in-process (world stepped faster than real time).

use sim::config::AtiConfig;
use sim::expert::{run_expert, ExpertConfig, LocalRig, RigIo};
use sim::world::{EpisodeSpec, JudgeConfig, Material, Ranges, World, WorldConfig};

/// A fresh world for the episode of `seed` on `material` (the paper's ranges), in process.
fn seeded_rig(seed: u64, material: Material) -> LocalRig {
    let spec = EpisodeSpec {
        seed,
        material,
        ranges: Ranges::default(),
    };
    let world = World::new(&WorldConfig::default(), &spec, &JudgeConfig::default());
    LocalRig::new(world, &AtiConfig::default())
}

fn success_rate(material: Material) -> (usize, usize, Vec<String>) {
    let mut ok = 0;
    let mut lines = Vec::new();
    for seed in 0..20u64 {
        let mut rig = seeded_rig(seed, material);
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
        let mut outcomes = Vec::new();
        for cfg in [&ExpertConfig::default(), &recovering] {
            let mut rig = seeded_rig(seed, Material::Seen);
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

/// Records where the expert commands the tip when it first commands the jaws shut.
struct Watch {
    rig: LocalRig,
    rcm: [f64; 3],
    closed_at: Option<[f64; 3]>,
}

impl RigIo for Watch {
    fn now(&mut self) -> f64 {
        self.rig.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), sim::SimError> {
        self.rig.wait_until(t)
    }
    fn force(&mut self) -> Option<[f64; 3]> {
        self.rig.force()
    }
    fn arm_fault(&mut self, arm: usize) -> bool {
        self.rig.arm_fault(arm)
    }
    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), sim::SimError> {
        if jaw < 0.0 && self.closed_at.is_none() {
            self.closed_at = Some(sim::world::forward_kinematics(self.rcm, &q));
        }
        self.rig.servo(arm, q, jaw)
    }
    fn scene(&mut self) -> Result<sim::expert::Scene, sim::SimError> {
        let s = self.rig.scene()?;
        self.rcm = s.rcm[0];
        Ok(s)
    }
}

/// `press_mm` moves the closing that much deeper than the felt contact, and the
/// retraction still succeeds; the default presses nothing.
#[test]
fn the_expert_presses_past_the_contact_by_press_mm_before_closing() {
    let pressing = ExpertConfig {
        press_mm: [2.0, 2.0],
        ..ExpertConfig::default()
    };
    let mut ok = 0;
    for seed in 0..10u64 {
        let mut z = Vec::new();
        for cfg in [&ExpertConfig::default(), &pressing] {
            let mut w = Watch {
                rig: seeded_rig(seed, Material::Seen),
                rcm: [0.0; 3],
                closed_at: None,
            };
            run_expert(&mut w, seed, cfg).unwrap();
            z.push(w.closed_at.expect("the jaws were closed")[2]);
            if cfg.press_mm[1] > 0.0 {
                ok += usize::from(w.rig.world.outcome().success);
            }
        }
        let deeper_mm = (z[0] - z[1]) * 1e3;
        assert!(
            (deeper_mm - 2.0).abs() < 0.05,
            "seed {seed}: {deeper_mm} mm deeper"
        );
    }
    assert!(ok >= 9, "{ok}/10 pressing episodes succeeded");
}
