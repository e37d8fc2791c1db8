//! Training end to end on a small synthetic ACT HDF5 dataset written here with the
//! hdf5 crate: the no-force variant, error messages, the three validation numbers and
//! the best checkpoint (determinism, checkpoints and resume are in
//! train_determinism.rs).

mod common;

use common::*;
use policy::act::{act_loss, ActOutput};
use policy::checkpoint;
use policy::dataset::{copy_current_l1, make_batch, ActDataset};
use policy::stats::ActionFrame;
use policy::train::train;
use tch::{Device, Kind, Tensor};

#[test]
fn the_no_force_variant_trains_without_the_force_token() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let out = tmp.path().join("nf");
    train(&opts(&data, &out, false, 2)).unwrap();
    let loaded = checkpoint::load(&out, Device::Cpu).unwrap();
    assert!(!loaded.config.use_force);
    assert!(!loaded.vs.variables().keys().any(|k| k.contains("force")));
}

#[test]
fn a_missing_dataset_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let err = train(&opts(tmp.path(), &tmp.path().join("o"), true, 1))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no episode_*.hdf5"), "{err}");
}

#[test]
fn validation_has_z0_and_the_baseline_and_best_is_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let out = tmp.path().join("f");
    let state = train(&opts(&data, &out, true, 6)).unwrap();
    assert_eq!(state.history.len(), 3);
    let base = state.history[0].baseline_l1.unwrap();
    assert!(base.is_finite() && base > 0.0, "{base}");
    for p in &state.history {
        assert!(p.val_loss.unwrap().is_finite());
        assert!(p.val_l1_z0.unwrap().is_finite());
        // A property of the validation set: the same at every point.
        assert_eq!(p.baseline_l1, Some(base));
    }
    let best = state.best().unwrap();
    let min = state
        .history
        .iter()
        .map(|p| p.val_l1_z0.unwrap())
        .fold(f64::INFINITY, f64::min);
    assert_eq!(best.val_l1_z0, Some(min));
    // best/ is the checkpoint of that step; runs pick it unless asked for the last.
    let best_dir = out.join(checkpoint::BEST);
    let b = checkpoint::load(&best_dir, Device::Cpu).unwrap();
    assert_eq!(b.state.unwrap().step, best.step);
    assert_eq!(checkpoint::pick(&out, false), best_dir);
    assert_eq!(checkpoint::pick(&out, true), out);
    assert_eq!(checkpoint::pick(&best_dir, false), best_dir);
    let svg = std::fs::read_to_string(out.join("loss.svg")).unwrap();
    assert!(svg.contains("z = 0") && svg.contains("copy current joints"));
}

#[test]
fn the_baseline_is_the_model_l1_of_a_chunk_of_current_joints() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let ds = ActDataset::open(&data, &["left".into(), "right".into()]).unwrap();
    // Near an episode's end too, where the chunk is padded.
    let picks = [(0, 0), (1, 13), (2, 16), (2, 5)];
    let chunk = 6;
    for frame in [ActionFrame::Absolute, ActionFrame::Relative] {
        let stats = ds.stats(frame, chunk);
        let b = make_batch(&ds, &picks, chunk, (32, 32), &stats, Device::Cpu).unwrap();
        assert!(b.is_pad.any().int64_value(&[]) == 1, "no padded step");
        let v = |x: &[f32]| Tensor::from_slice(x).view([1, 14]);
        let raw = b.qpos * v(&stats.qpos.std) + v(&stats.qpos.mean);
        // Holding still: the current joints, or an offset of zero from them.
        let goal = match frame {
            ActionFrame::Absolute => raw,
            ActionFrame::Relative => raw.zeros_like(),
        };
        let hold = ((goal - v(&stats.action.mean)) / v(&stats.action.std))
            .unsqueeze(1)
            .expand([picks.len() as i64, chunk as i64, 14], false)
            .to_kind(Kind::Float);
        let out = ActOutput {
            actions: hold,
            mu: None,
            logvar: None,
        };
        let want = act_loss(&out, &b.actions, &b.is_pad, 10.0)
            .1
            .double_value(&[]);
        let got = copy_current_l1(&ds, &picks, chunk, &stats);
        assert!(
            (got - want).abs() < 1e-4 * want,
            "{frame:?}: {got} vs {want}"
        );
    }
}

/// Relative actions: the statistics are of the offsets a chunk holds, a batch's rows
/// are those offsets normalised, and the runner's inverse gives the joint goals back.
#[test]
fn relative_actions_round_trip_through_a_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let ds = ActDataset::open(&data, &["left".into(), "right".into()]).unwrap();
    let chunk = 5;
    let stats = ds.stats(ActionFrame::Relative, chunk);
    assert_eq!(stats.action_frame, ActionFrame::Relative);
    let abs = ds.stats(ActionFrame::Absolute, chunk);
    assert_ne!(stats.action.mean, abs.action.mean);
    let picks = [(1, 3)];
    let b = make_batch(&ds, &picks, chunk, (32, 32), &stats, Device::Cpu).unwrap();
    let ep = &ds.episodes[1];
    let q = &ep.qpos[3 * 14..][..14];
    for k in 0..chunk {
        let mut row: Vec<f32> = b.actions.get(0).get(k as i64).try_into().unwrap();
        stats.action_out(&mut row, q);
        let want = &ep.action[(3 + k) * 14..][..14];
        for (g, w) in row.iter().zip(want) {
            assert!((g - w).abs() < 1e-4, "step {k}: {g} vs {w}");
        }
    }
}

#[test]
fn pretrained_weights_need_frozen_batch_norm() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let mut o = opts(&data, &tmp.path().join("o"), true, 1);
    o.pretrained = Some(tmp.path().join("r18.safetensors"));
    let err = train(&o).err().unwrap().to_string();
    assert!(err.contains("frozen_batch"), "{err}");
}

/// The dataset's action convention (`host build --action`, the `action` attribute)
/// reaches the checkpoint's statistics, which the runner reads; a dataset mixing two is
/// refused, and files without the attribute are next-measured.
#[test]
fn the_action_convention_travels_from_the_dataset_to_the_checkpoint() {
    use schemas::preprocess::ActionConvention;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let plain = policy::dataset::ActDataset::open(&data, &["left".into(), "right".into()]).unwrap();
    assert_eq!(plain.convention, ActionConvention::NextMeasured);
    drop(plain);
    let mark = |e: usize, v: &str| {
        let f = hdf5::File::open_rw(data.join(format!("episode_{e}.hdf5"))).unwrap();
        let v: hdf5::types::VarLenUnicode = v.parse().unwrap();
        f.new_attr::<hdf5::types::VarLenUnicode>()
            .create("action")
            .unwrap()
            .write_scalar(&v)
            .unwrap();
    };
    mark(0, "setpoint");
    let e = policy::dataset::ActDataset::open(&data, &["left".into(), "right".into()])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("two action conventions"), "{e}");
    mark(1, "setpoint");
    mark(2, "setpoint");
    let out = tmp.path().join("ck");
    train(&opts(&data, &out, true, 2)).unwrap();
    let l = checkpoint::load(&out, Device::Cpu).unwrap();
    assert_eq!(l.stats.convention, ActionConvention::Setpoint);
    let stats = std::fs::read_to_string(out.join("stats.json")).unwrap();
    assert!(stats.contains("\"convention\": \"setpoint\""), "{stats}");
}

/// A one-arm dataset (`host build --arms psm2`: state and action 7 wide, attribute
/// `arms`) trains a 7-wide model whose checkpoint says which arm; the runner's query
/// gives that arm's goals and, for the other arm, exactly its current joints. Datasets
/// mixing selections or whose width contradicts the attribute are refused.
#[test]
fn a_one_arm_dataset_trains_a_policy_of_that_arm() {
    use policy::model::{predict_goals, NativePolicy};
    use schemas::preprocess::Arms;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset_of(&data, Arms::Psm2);
    let out = tmp.path().join("ck");
    train(&opts(&data, &out, true, 2)).unwrap();
    let l = checkpoint::load(&out, Device::Cpu).unwrap();
    assert_eq!(l.stats.arms, Arms::Psm2);
    assert_eq!(l.config.state_dim, 7);
    assert_eq!(l.stats.qpos.mean.len(), 7);
    let stats = std::fs::read_to_string(out.join("stats.json")).unwrap();
    assert!(stats.contains("\"arms\": \"psm2\""), "{stats}");

    let chunk = l.config.chunk_size as usize;
    let p = NativePolicy {
        act: l.act,
        stats: l.stats,
        vs: l.vs,
    };
    let images = Tensor::rand([1, 2, 3, 32, 32], (Kind::Float, Device::Cpu));
    let qpos: [f32; 14] = std::array::from_fn(|i| 0.05 * i as f32 - 0.3);
    let goals = predict_goals(&p, &images, &qpos, &[0.1; 6]).unwrap();
    assert_eq!(goals.len(), chunk * 14);
    for row in goals.chunks(14) {
        assert_eq!(row[..7], qpos[..7], "PSM1, not driven, keeps its joints");
        assert!(row[7..].iter().all(|v| v.is_finite()));
        assert_ne!(row[7..], qpos[7..], "PSM2's goals are the model's");
    }

    // One file of another selection, then one whose width says both arms.
    let cams = ["left".to_string(), "right".to_string()];
    write_episode_of(&data.join("episode_0.hdf5"), 12, 0.0, Arms::Psm1);
    let e = ActDataset::open(&data, &cams).err().unwrap().to_string();
    assert!(e.contains("two arm selections (psm1 and psm2)"), "{e}");
    write_episode_of(&data.join("episode_0.hdf5"), 12, 0.0, Arms::Both);
    let f = hdf5::File::open_rw(data.join("episode_0.hdf5")).unwrap();
    let v: hdf5::types::VarLenUnicode = "psm2".parse().unwrap();
    f.new_attr::<hdf5::types::VarLenUnicode>()
        .create("arms")
        .unwrap()
        .write_scalar(&v)
        .unwrap();
    drop(f);
    let e = ActDataset::open(&data, &cams).err().unwrap().to_string();
    assert!(e.contains("expected (T, 7)"), "{e}");
}
