//! A policy traced by the installed PyTorch (tests/python/trace_tiny_policy.py) loads
//! through the TorchScript contract and gives PyTorch's numbers.

use policy::model::{ChunkPolicy, ScriptedPolicy};
use std::path::PathBuf;
use std::process::Command;
use tch::{Device, Tensor};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn traced_python_policy_matches_pytorch() {
    let python = repo().join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} missing: run scripts/setup (it installs torch for this test)",
        python.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let status = Command::new(&python)
        .arg(repo().join("tests/python/trace_tiny_policy.py"))
        .arg(dir.path())
        .status()
        .unwrap();
    assert!(status.success());

    let p = ScriptedPolicy::load(
        &dir.path().join("model.pt"),
        &dir.path().join("stats.json"),
        Device::Cpu,
    )
    .unwrap();
    assert_eq!(p.stats().action.std, vec![2.0; 14]);
    let ex: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("example.json")).unwrap()).unwrap();
    let v = |k: &str| -> Vec<f32> {
        ex[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let shape: Vec<i64> = ex["images_shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect();
    let images = Tensor::from_slice(&v("images")).view(shape.as_slice());
    let qpos = Tensor::from_slice(&v("qpos")).view([1, 14]);
    let force = Tensor::from_slice(&v("force")).view([1, 6]);
    let out = p.predict(&images, &qpos, &force).unwrap();
    assert_eq!(out.size(), vec![1, 5, 14]);
    let got: Vec<f32> = out.flatten(0, -1).try_into().unwrap();
    let want = v("expected");
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "max difference {worst}");

    // A model that breaks the contract is reported, not trusted.
    let bad = p.predict(&images, &qpos.narrow(1, 0, 13), &force);
    assert!(bad.is_err());
}

#[test]
fn missing_or_bad_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let err = ScriptedPolicy::load(
        &dir.path().join("none.pt"),
        &dir.path().join("s.json"),
        Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("none.pt") && err.contains("torch.jit.save"),
        "{err}"
    );
}
