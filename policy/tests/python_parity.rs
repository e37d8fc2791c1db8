//! The Rust ACT is the architecture we say it is: a small random ACT, saved as a
//! checkpoint, gives the same action chunk through `NativePolicy::predict` as through an
//! independent PyTorch re-implementation of ACT/DETR (tests/python/act_reference.py),
//! which loads the checkpoint strictly (every VarStore name and shape, nothing more).
//!
//! The weights are randomised beyond tch's initialisation so that no part is an
//! identity: frozen batch norms get non-trivial statistics and affine parameters, convs
//! LeCun-normal weights (image features of order 1, neither vanishing nor exploding),
//! embeddings and biases random values. Images are not square and differ per camera (a wrong
//! height/width order or camera order would show), batch 2, three decoder layers (a
//! model using only the first would differ). The backbone is checked with frozen batch
//! norm (ACT's, and what checkpoints without `backbone_norm` have) and with the group
//! norm the presets train from scratch with (random gains and biases too).

use policy::checkpoint::{self, TrainState};
use policy::config::{ActConfig, BackboneNorm};
use policy::model::{ChunkPolicy, NativePolicy};
use policy::stats::NormStats;
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::{nn, Device, Kind, Tensor};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn cfg(use_force: bool, backbone_norm: BackboneNorm) -> ActConfig {
    ActConfig {
        use_force,
        backbone_norm,
        hidden_dim: 32,
        dim_feedforward: 48,
        n_heads: 4,
        enc_layers: 2,
        dec_layers: 3,
        cvae_enc_layers: 1,
        latent_dim: 8,
        chunk_size: 5,
        backbone_width: 8,
        image_height: 64,
        image_width: 96,
        ..ActConfig::tiny()
    }
}

/// Replaces every variable with random values of a sensible scale (see the module doc).
fn randomise(vs: &nn::VarStore, seed: i64) {
    tch::manual_seed(seed);
    tch::no_grad(|| {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut t) in vars {
            let size = t.size();
            let is_bn = name.contains(".bn") || name.contains("downsample.1.");
            let new = if is_bn && name.ends_with("running_var") {
                Tensor::rand(size.as_slice(), (Kind::Float, Device::Cpu)) + 0.5
            } else if is_bn && name.ends_with("weight") {
                Tensor::rand(size.as_slice(), (Kind::Float, Device::Cpu)) * 0.5 + 0.75
            } else if is_bn {
                Tensor::randn(size.as_slice(), (Kind::Float, Device::Cpu)) * 0.1
            } else if size.len() == 4 {
                let fan_in: i64 = size[1..].iter().product();
                Tensor::randn(size.as_slice(), (Kind::Float, Device::Cpu))
                    * (1.0 / fan_in as f64).sqrt()
            } else if size.len() == 2 && !name.contains("embed") {
                Tensor::randn(size.as_slice(), (Kind::Float, Device::Cpu))
                    * (1.0 / size[1] as f64).sqrt()
            } else if name.ends_with("bias") {
                Tensor::randn(size.as_slice(), (Kind::Float, Device::Cpu)) * 0.1
            } else if name.ends_with("weight") {
                // LayerNorm gains
                Tensor::rand(size.as_slice(), (Kind::Float, Device::Cpu)) * 0.5 + 0.75
            } else {
                // query_embed, additional_pos_embed, cls_embed
                Tensor::randn(size.as_slice(), (Kind::Float, Device::Cpu))
            };
            t.copy_(&new);
        }
    });
}

/// Saves a random ACT of `cfg` as a checkpoint in `dir`.
fn random_checkpoint(dir: &Path, cfg: &ActConfig, seed: i64) {
    let vs = nn::VarStore::new(Device::Cpu);
    let _act = policy::act::Act::new(&vs.root(), cfg).unwrap();
    randomise(&vs, seed);
    let state = TrainState {
        step: 0,
        seed: seed as u64,
        dataset: PathBuf::from("none"),
        cameras: vec!["left".into(), "right".into()],
        history: vec![],
    };
    checkpoint::save(
        dir,
        &vs,
        cfg,
        &NormStats::identity(schemas::preprocess::Arms::Both),
        &state,
    )
    .unwrap();
}

fn python(args: &[&std::ffi::OsStr]) {
    let py = repo().join(".venv/bin/python");
    assert!(
        py.exists(),
        "{} missing: run scripts/setup (torch, safetensors)",
        py.display()
    );
    let out = Command::new(&py)
        .arg(repo().join("tests/python/act_reference.py"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "act_reference.py failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The tests seed libtorch's global generator; one at a time keeps them reproducible.
static SEQUENTIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn parity(use_force: bool, norm: BackboneNorm) {
    let _one = SEQUENTIAL.lock().unwrap_or_else(|e| e.into_inner());
    let c = cfg(use_force, norm);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    random_checkpoint(&ckpt, &c, 11 + use_force as i64);

    tch::manual_seed(3);
    let opts = (Kind::Float, Device::Cpu);
    let images = Tensor::rand([2, 2, 3, c.image_height, c.image_width], opts);
    let qpos = Tensor::randn([2, 14], opts);
    let force = Tensor::randn([2, 6], opts);
    let inputs = dir.path().join("inputs.safetensors");
    Tensor::write_safetensors(
        &[("images", &images), ("qpos", &qpos), ("force", &force)],
        &inputs,
    )
    .unwrap();
    let out = dir.path().join("out.safetensors");
    python(&[
        "predict".as_ref(),
        ckpt.as_os_str(),
        inputs.as_os_str(),
        out.as_os_str(),
    ]);
    let want = Tensor::read_safetensors(&out)
        .unwrap()
        .into_iter()
        .find(|(n, _)| n == "actions")
        .expect("actions in the Python output")
        .1;

    let l = checkpoint::load(&ckpt, Device::Cpu).unwrap();
    let p = NativePolicy {
        act: l.act,
        stats: l.stats,
        vs: l.vs,
    };
    let got = p.predict(&images, &qpos, &force).unwrap();
    assert_eq!(got.size(), vec![2, c.chunk_size, 14]);
    assert_eq!(want.size(), got.size());

    let diff = (&got - &want).abs().max().double_value(&[]);
    let scale = want.abs().max().double_value(&[]);
    let rel = diff / scale;
    eprintln!(
        "use_force={use_force}: max |rust - python| = {diff:.3e}, max |python| = {scale:.3}, \
         relative {rel:.3e}"
    );
    assert!(scale > 0.1, "degenerate output (max |a| = {scale})");
    assert!(
        rel < 1e-4,
        "Rust and PyTorch ACT differ: max diff {diff} (relative {rel})"
    );
    // Not a constant output: the two batch items and the chunk steps differ.
    let spread = (got.get(0) - got.get(1)).abs().max().double_value(&[]);
    assert!(spread > 1e-2, "batch items give the same chunk ({spread})");

    // The images matter: another image on the second camera changes the output.
    let other = images.copy();
    other
        .select(1, 1)
        .copy_(&Tensor::rand([2, 3, c.image_height, c.image_width], opts));
    let d = (p.predict(&other, &qpos, &force).unwrap() - &got)
        .abs()
        .max()
        .double_value(&[]);
    assert!(d > 1e-3, "the second camera has no effect ({d})");
    // ACT's design, kept here: every camera's feature map gets the same 2-D sine
    // positions (computed per camera, then concatenated along the width), and nothing
    // else tells the cameras apart, so the encoder-decoder is invariant to the camera
    // order (swapping left and right gives the same chunk).
    let d = (p.predict(&images.flip([1]), &qpos, &force).unwrap() - &got)
        .abs()
        .max()
        .double_value(&[]);
    assert!(d < 1e-4 * scale, "camera order matters ({d})");
}

#[test]
fn rust_act_equals_pytorch_reference_with_force() {
    parity(true, BackboneNorm::FrozenBatch);
}

#[test]
fn rust_act_equals_pytorch_reference_without_force() {
    parity(false, BackboneNorm::FrozenBatch);
}

#[test]
fn rust_act_equals_pytorch_reference_with_group_norm() {
    parity(true, BackboneNorm::Group);
}
