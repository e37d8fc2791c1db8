//! Training end to end on a small synthetic ACT HDF5 dataset written here with the
//! hdf5 crate: checkpoints, determinism for a seed on the CPU, resume.
//!
//! Alone in its test binary (its own process): libtorch's random generator is global,
//! and a concurrently running test would draw from it.

mod common;

use common::*;
use policy::checkpoint;
use policy::train::train;
use tch::Device;

#[test]
fn trains_checkpoints_resumes_and_is_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    tch::set_num_threads(1);

    let a = tmp.path().join("a");
    let state = train(&opts(&data, &a, true, 4)).unwrap();
    assert_eq!(state.step, 4);
    assert_eq!(state.history.len(), 2);
    assert!(state
        .history
        .iter()
        .all(|p| p.train_loss.is_finite() && p.val_loss.unwrap().is_finite()));
    for f in [
        checkpoint::WEIGHTS,
        checkpoint::CONFIG,
        checkpoint::STATS,
        checkpoint::STATE,
        "loss.svg",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let loaded = checkpoint::load(&a, Device::Cpu).unwrap();
    assert_eq!(loaded.config, cfg(true));
    assert_eq!(loaded.stats.qpos.mean.len(), 14);

    // Same seed, same data: bit-identical weights.
    let b = tmp.path().join("b");
    train(&opts(&data, &b, true, 4)).unwrap();
    assert!(weights(&a) == weights(&b), "same seed, different weights");

    // Resume continues the step count and the history.
    let mut o = opts(&data, &a, true, 6);
    o.resume = true;
    let resumed = train(&o).unwrap();
    assert_eq!(resumed.step, 6);
    assert_eq!(resumed.history.len(), 3);
    assert!(weights(&a) != weights(&b), "resume did not train");

    // A resume with another config is refused with a clear message.
    let mut o = opts(&data, &a, false, 8);
    o.resume = true;
    let err = train(&o).err().unwrap().to_string();
    assert!(err.contains("config differs"), "{err}");
}
