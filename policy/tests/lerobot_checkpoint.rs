//! A policy trained by LeRobot runs in the Rust runner and acts as LeRobot does.
//!
//! The real `lerobot` package (PyPI, in the `.venv-lerobot` scripts/setup makes) trains
//! its own ACT for a few CPU steps on a forceact LeRobot v3.0 dataset (`host build`,
//! AV1 video) and saves the checkpoint as `lerobot-train` does
//! (tests/python/lerobot_act_trains.py). LeRobot then serves that checkpoint on
//! observations of the dataset — `from_pretrained`, the saved processors,
//! `select_action` — (tests/python/lerobot_select_action.py). The same checkpoint,
//! loaded by `policy::lerobot` as `policy run --checkpoint` loads it, must give the same
//! joint goals through the runner's query path (`predict_goals`: the runner's
//! normalisation in and out) on the same observations.
//!
//! Controls show the comparison can fail: the same weights with ImageNet's camera
//! statistics (ACT's, not what LeRobot trained with), or with the F/T normalised by the
//! dataset's statistics (LeRobot's ACT mapping leaves `ENV` features as they are), give
//! other actions.

use host::build::{build, BuildOpts, Format};
use host::synth::SynthSpec;
use policy::model::{predict_goals, ChunkPolicy, NativePolicy};
use policy::stats::MeanStd;
use schemas::preprocess::Arms;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::{Device, Kind, Tensor};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run_python(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    text
}

/// A forceact v3.0 dataset of three synthetic 2 s episodes, 64x64 stereo (SVT-AV1's
/// smallest), built as `host build --format lerobot --arms <arms>` builds one.
fn dataset(dir: &Path, arms: Arms) -> PathBuf {
    let specs: Vec<SynthSpec> = (0..3)
        .map(|i| SynthSpec {
            episode: i,
            t0_ns: 1_700_000_000_000_000_000 + i as u64 * 1_000_000_000_000,
            duration_s: 2.0,
            width: 64,
            height: 64,
            textured: true,
            ..Default::default()
        })
        .collect();
    let sess = host::synth::write_session(dir, "s1", &specs).unwrap();
    let out = dir.join("ds");
    let mut opts = BuildOpts {
        format: Format::Lerobot,
        progress: false,
        ..BuildOpts::new(vec![sess], out.clone())
    };
    opts.preprocess.arms = arms;
    let s = build(&opts).unwrap();
    assert_eq!(s.converted, 3, "{:#?}", s.outcomes);
    out.join("lerobot")
}

/// The largest |ours - LeRobot's| over every observation and action row (infinite for
/// a NaN), and the largest |LeRobot's|. The observations hold the policy's arms; the
/// runner's rows hold both, with the other arm's joints as the aligner leaves them (0).
fn worst(policy: &dyn ChunkPolicy, obs: &BTreeMap<String, Tensor>) -> (f64, f64) {
    let cols = policy.stats().arms.columns();
    let want = &obs["action"];
    let (n, steps) = (want.size()[0], want.size()[1]);
    let (mut diff, mut scale) = (0f64, 0f64);
    for i in 0..n {
        let images = Tensor::stack(
            &[
                obs["observation.images.left"].get(i),
                obs["observation.images.right"].get(i),
            ],
            0,
        )
        .unsqueeze(0);
        let row = |k: &str| -> Vec<f32> { obs[k].get(i).to_kind(Kind::Float).try_into().unwrap() };
        let mut qpos = [0f32; 14];
        qpos[cols.clone()].copy_from_slice(&row("observation.state"));
        let force: [f32; 6] = row("observation.environment_state").try_into().unwrap();
        let goals = predict_goals(policy, &images, &qpos, &force).unwrap();
        let ours: Vec<f32> = goals
            .chunks(14)
            .flat_map(|r| r[cols.clone()].to_vec())
            .collect();
        let lerobot: Vec<f32> = want.get(i).flatten(0, -1).try_into().unwrap();
        assert_eq!(lerobot.len(), steps as usize * cols.len());
        assert_eq!(ours.len(), lerobot.len());
        for (a, b) in ours.iter().zip(&lerobot) {
            // A NaN is the worst difference there is (f64::max would skip it).
            let d = (a - b).abs() as f64;
            diff = if d.is_nan() {
                f64::INFINITY
            } else {
                diff.max(d)
            };
            scale = scale.max(b.abs() as f64);
        }
    }
    (diff, scale)
}

/// LeRobot's Python, or `None` (with the SKIPPED line) when scripts/setup has not made
/// `.venv-lerobot`.
fn lerobot_python() -> Option<PathBuf> {
    let py = repo().join(".venv-lerobot/bin/python");
    if !py.exists() {
        eprintln!(
            "SKIPPED: {} is absent (scripts/setup makes it with lerobot from PyPI)",
            py.display()
        );
        return None;
    }
    Some(py)
}

/// LeRobot trains its ACT 2 steps on a dataset of `arms` in `dir` and serves 4
/// observations with `select_action`: the checkpoint folder (`pretrained_model/`) and
/// the observations with LeRobot's actions.
fn lerobot_trained(py: &Path, dir: &Path, arms: Arms) -> (PathBuf, BTreeMap<String, Tensor>) {
    let root = dataset(dir, arms);
    let train = dir.join("lerobot-act");
    let text = run_python(
        Command::new(py)
            .arg(repo().join("tests/python/lerobot_act_trains.py"))
            .arg(&root)
            .arg(&train)
            .arg("2"),
    );
    assert!(text.contains("lerobot_act_trains: ok"), "{text}");
    let ckpt = policy::lerobot::find(&train).expect("lerobot-train's pretrained_model/");
    let obs_file = dir.join("select_action.safetensors");
    let text = run_python(
        Command::new(py)
            .arg(repo().join("tests/python/lerobot_select_action.py"))
            .arg(&ckpt)
            .arg(&root)
            .arg(&obs_file)
            .arg("4"),
    );
    assert!(text.contains("lerobot_select_action: ok"), "{text}");
    let obs = Tensor::read_safetensors(&obs_file)
        .unwrap()
        .into_iter()
        .collect();
    (ckpt, obs)
}

/// A LeRobot ACT trained on one arm's state and action (`host build --arms psm2`: 7
/// values) runs in the Rust runner as that arm's policy, the arm read from the dataset
/// its train_config.json names, and gives LeRobot's actions. Without that file the arm
/// is unknown and the checkpoint is refused, not guessed.
#[test]
fn a_one_arm_lerobot_act_is_served_for_its_arm() {
    let Some(py) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, obs) = lerobot_trained(&py, dir.path(), Arms::Psm2);
    let l = policy::lerobot::load(&ckpt, Device::Cpu).unwrap();
    assert_eq!(l.stats.arms, Arms::Psm2);
    assert_eq!(l.config.state_dim, 7);
    let ours = NativePolicy {
        act: l.act,
        stats: l.stats,
        vs: l.vs,
    };
    let (diff, scale) = worst(&ours, &obs);
    println!("one arm (psm2): max |diff| {diff:.2e} over actions up to {scale:.3}");
    assert!(scale > 0.05, "LeRobot's actions are all near zero: {scale}");
    assert!(
        diff <= 1e-4 * scale.max(1.0),
        "{diff} (actions up to {scale})"
    );

    std::fs::remove_file(ckpt.join("train_config.json")).unwrap();
    let e = policy::lerobot::load(&ckpt, Device::Cpu)
        .err()
        .expect("a 7-joint checkpoint of no known arm is refused")
        .to_string();
    assert!(e.contains("says which arm"), "{e}");
}

#[test]
fn a_lerobot_trained_act_gives_lerobots_actions_in_the_rust_runner() {
    let Some(py) = lerobot_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, obs) = lerobot_trained(&py, dir.path(), Arms::Both);
    let l = policy::lerobot::load(&ckpt, Device::Cpu).unwrap();
    assert!(l.config.use_force, "the F/T is the env-state token");
    assert_eq!((l.config.image_height, l.config.image_width), (64, 64));
    let force_std = l.stats.force.clone();
    let lerobot_cams = l.config.image_norm.clone().unwrap();
    let ours = NativePolicy {
        act: l.act,
        stats: l.stats,
        vs: l.vs,
    };
    let (diff, scale) = worst(&ours, &obs);
    println!(
        "Rust runner vs LeRobot select_action: max |diff| {diff:.2e} over actions up to {scale:.3}"
    );
    assert!(scale > 0.05, "LeRobot's actions are all near zero: {scale}");
    assert!(
        diff <= 1e-4 * scale.max(1.0),
        "{diff} (actions up to {scale})"
    );

    // Controls: what a converter that assumed ACT's conventions would get.
    assert_eq!(
        force_std,
        MeanStd {
            mean: vec![0.0; 6],
            std: vec![1.0; 6]
        }
    );
    assert!(lerobot_cams
        .iter()
        .any(|c| c != &policy::config::ImageNorm::IMAGENET));
    let with = |f: &dyn Fn(&mut policy::checkpoint::Loaded)| {
        let mut l = policy::lerobot::load(&ckpt, Device::Cpu).unwrap();
        f(&mut l);
        let l = if l.config.image_norm != Some(lerobot_cams.clone()) {
            // The model's camera statistics are fixed when it is built.
            let vs = tch::nn::VarStore::new(Device::Cpu);
            let act = policy::act::Act::new(&vs.root(), &l.config).unwrap();
            let mut vs = vs;
            vs.copy(&l.vs).unwrap();
            policy::checkpoint::Loaded { vs, act, ..l }
        } else {
            l
        };
        let p = NativePolicy {
            act: l.act,
            stats: l.stats,
            vs: l.vs,
        };
        worst(&p, &obs).0
    };
    let imagenet = with(&|l| l.config.image_norm = None);
    let saved = std::fs::read_dir(&ckpt)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("policy_preprocessor_step") && n.ends_with(".safetensors")
        })
        .unwrap();
    let stats: BTreeMap<String, Tensor> = Tensor::read_safetensors(&saved)
        .unwrap()
        .into_iter()
        .collect();
    let vec = |k: &str| -> Vec<f32> { stats[k].to_kind(Kind::Float).try_into().unwrap() };
    let dataset_force = MeanStd {
        mean: vec("observation.environment_state.mean"),
        // As LeRobot's normaliser would divide (a constant torque has std 0).
        std: vec("observation.environment_state.std")
            .iter()
            .map(|s| s + 1e-8)
            .collect(),
    };
    let normalised_force = with(&|l| l.stats.force = dataset_force.clone());
    println!("controls: ImageNet camera statistics {imagenet:.2e}, F/T normalised {normalised_force:.2e}");
    assert!(imagenet > 100.0 * diff.max(1e-7), "{imagenet} vs {diff}");
    assert!(
        normalised_force > 100.0 * diff.max(1e-7),
        "{normalised_force} vs {diff}"
    );
}
