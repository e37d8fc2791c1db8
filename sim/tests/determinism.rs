//! Same seed + same command sequence → same world trajectory, bit for bit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::world::{ArmCommand, EpisodeSpec, JudgeConfig, Material, World, WorldConfig};

/// A command script: at some ticks, a servo/jaw/move/hold command for some arm.
fn script(seed: u64) -> Vec<(u64, usize, ArmCommand)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut q = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0];
    let mut out = Vec::new();
    for k in 0..600u64 {
        let tick = k * 10; // 150 Hz at 1.5 kHz
        q[0] += rng.random_range(-0.002..0.002);
        q[1] += rng.random_range(-0.002..0.002);
        q[2] = (q[2] + rng.random_range(-0.0006f64..0.0006)).clamp(0.08, 0.16);
        out.push((tick, 0, ArmCommand::ServoJp(q)));
        if k % 50 == 0 {
            out.push((tick, 0, ArmCommand::JawServoJp(rng.random_range(-0.1..0.9))));
            out.push((
                tick,
                1,
                ArmCommand::MoveJp([rng.random_range(-0.3..0.3), 0.1, 0.13, 0.0, 0.0, 0.0]),
            ));
        }
        if k % 170 == 0 {
            out.push((tick, 1, ArmCommand::Hold));
        }
    }
    out
}

fn run(spec: &EpisodeSpec, cmds: &[(u64, usize, ArmCommand)]) -> (Vec<[f64; 6]>, String) {
    let mut w = World::new(&WorldConfig::default(), spec, &JudgeConfig::default());
    let mut wrenches = Vec::new();
    let mut i = 0;
    for tick in 0..6500u64 {
        while i < cmds.len() && cmds[i].0 == tick {
            w.command(cmds[i].1, cmds[i].2);
            i += 1;
        }
        w.step();
        wrenches.push(w.wrench());
    }
    (wrenches, serde_json::to_string(&w.ground_truth()).unwrap())
}

#[test]
fn same_seed_same_commands_same_trajectory() {
    for material in [Material::Seen, Material::Unseen] {
        let spec = EpisodeSpec {
            seed: 42,
            material,
            ..Default::default()
        };
        let cmds = script(9);
        let (a, ga) = run(&spec, &cmds);
        let (b, gb) = run(&spec, &cmds);
        assert_eq!(ga, gb);
        assert!(a
            .iter()
            .zip(&b)
            .all(|(x, y)| x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits())));
        // A different seed draws a different tissue pose.
        let other = EpisodeSpec {
            seed: 43,
            material,
            ..Default::default()
        };
        let (_, gc) = run(&other, &cmds);
        assert_ne!(ga, gc);
    }
}

#[test]
fn poses_cover_the_ranges() {
    let mut hmin: f64 = 1.0;
    let mut hmax: f64 = -1.0;
    for seed in 0..200 {
        let p = sim::world::TissuePose::draw(&EpisodeSpec {
            seed,
            ..Default::default()
        });
        assert!(p.height.abs() <= 0.010 && p.x.abs() <= 0.015 && p.y.abs() <= 0.015);
        assert!(p.yaw.abs() <= 30f64.to_radians());
        hmin = hmin.min(p.height);
        hmax = hmax.max(p.height);
    }
    assert!(
        hmin < -0.009 && hmax > 0.009,
        "height spans at least ±9 mm: {hmin} {hmax}"
    );
}

#[test]
fn materials_differ_only_in_mechanics() {
    // Same seed: same pose and same rendering state; different stiffness.
    let a = World::new(
        &WorldConfig::default(),
        &EpisodeSpec {
            seed: 5,
            material: Material::Seen,
            ..Default::default()
        },
        &JudgeConfig::default(),
    );
    let b = World::new(
        &WorldConfig::default(),
        &EpisodeSpec {
            seed: 5,
            material: Material::Unseen,
            ..Default::default()
        },
        &JudgeConfig::default(),
    );
    assert_eq!(a.render_state(), b.render_state());
    // Press 1 mm into the pad at the flap tip with both and compare forces.
    let press = |mut w: World| {
        let gt = w.ground_truth();
        let rcm = gt.arms[0].rcm;
        let mut p = gt.flap_tip;
        p[2] -= 0.001;
        let (y, pi, ins) = sim::world::inverse_kinematics(rcm, p);
        // Approach in small servo steps to stay inside the tracking tolerance.
        let q0 = gt.arms[0].setpoint;
        for k in 1..=3000 {
            let s = k as f64 / 3000.0;
            w.command(
                0,
                ArmCommand::ServoJp([
                    q0[0] + s * (y - q0[0]),
                    q0[1] + s * (pi - q0[1]),
                    q0[2] + s * (ins - q0[2]),
                    0.0,
                    0.0,
                    0.0,
                ]),
            );
            w.step();
        }
        for _ in 0..300 {
            w.step();
        }
        w.ground_truth().force_norm
    };
    let fa = press(a);
    let fb = press(b);
    let ratio = fb / fa;
    assert!(
        (ratio - 151.0 / 55.0).abs() < 0.05,
        "stiffness ratio {ratio} ({fa} N vs {fb} N)"
    );
    assert!(fa > 0.1 && fa < 1.0, "1 mm into the soft pad: {fa} N");
}
