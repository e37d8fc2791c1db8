//! Training end to end on a small synthetic ACT HDF5 dataset written here with the
//! hdf5 crate: the no-force variant and error messages (determinism, checkpoints and
//! resume are in train_determinism.rs).

mod common;

use common::*;
use policy::checkpoint;
use policy::train::train;
use tch::Device;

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
