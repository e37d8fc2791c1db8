//! ImageNet weights can be imported: a random state dict with torchvision's ResNet-18
//! keys and shapes (tests/python/resnet18_fixture.py, torch.save), converted by
//! scripts/convert-resnet18.py, loads into the backbone with every tensor consumed and
//! its values exact, and the backbone's features equal PyTorch's. Files that do not fit
//! are refused with the names that differ.

use policy::act::{load_pretrained, Act, PretrainedError, ResNet18};
use policy::config::{ActConfig, BackboneNorm};
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::{nn, Device, Tensor};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python(script: &str, args: &[&Path]) {
    let py = repo().join(".venv/bin/python");
    assert!(
        py.exists(),
        "{} missing: run scripts/setup (torch, safetensors)",
        py.display()
    );
    let out = Command::new(&py)
        .arg(repo().join(script))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn named(path: &Path, name: &str) -> Tensor {
    Tensor::read_safetensors(path)
        .unwrap()
        .into_iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("{name} not in {}", path.display()))
        .1
}

#[test]
fn a_converted_torchvision_resnet18_loads_and_gives_pytorchs_features() {
    let dir = tempfile::tempdir().unwrap();
    python("tests/python/resnet18_fixture.py", &[dir.path()]);
    let st = dir.path().join("r18.safetensors");
    python(
        "scripts/convert-resnet18.py",
        &[&dir.path().join("r18.pth"), &st],
    );
    let expected = dir.path().join("expected.safetensors");

    // The backbone as Act builds it (same VarStore prefix).
    let vs = nn::VarStore::new(Device::Cpu);
    let net = ResNet18::new(&(vs.root() / "backbone"), 64, BackboneNorm::FrozenBatch);
    let n = load_pretrained(&vs, &st).unwrap();
    assert_eq!(n, vs.variables().len(), "every backbone variable loaded");
    assert_eq!(n, 100, "resnet18's trunk has 100 tensors");
    let vars = vs.variables();
    let got = &vars["backbone.layer3.0.downsample.1.running_var"];
    assert!(got.equal(&named(&expected, "param")), "values not exact");

    let want = named(&expected, "features");
    let feats = tch::no_grad(|| net.forward(&named(&expected, "input")));
    assert_eq!(feats.size(), want.size());
    let diff = (&feats - &want).abs().max().double_value(&[]);
    let scale = want.abs().max().double_value(&[]);
    assert!(scale > 0.1, "degenerate features ({scale})");
    assert!(diff / scale < 1e-4, "features differ: {diff} of {scale}");

    // In a whole Act with the paper's backbone width, too: the same variables.
    let cfg = ActConfig {
        backbone_width: 64,
        backbone_norm: BackboneNorm::FrozenBatch,
        ..ActConfig::tiny()
    };
    let vs = nn::VarStore::new(Device::Cpu);
    let _act = Act::new(&vs.root(), &cfg).unwrap();
    assert_eq!(load_pretrained(&vs, &st).unwrap(), 100);

    // A narrower backbone: a shape error naming the tensor.
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = ResNet18::new(&(vs.root() / "backbone"), 16, BackboneNorm::FrozenBatch);
    let err = load_pretrained(&vs, &st).unwrap_err();
    assert!(matches!(err, PretrainedError::Shape { .. }), "{err}");
    assert!(err.to_string().contains("backbone_width = 64"), "{err}");

    // Group norm has no running statistics: those are named as not in the backbone.
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = ResNet18::new(&(vs.root() / "backbone"), 64, BackboneNorm::Group);
    let err = load_pretrained(&vs, &st).unwrap_err().to_string();
    assert!(err.contains("bn1.running_mean"), "{err}");
}

#[test]
fn a_file_missing_a_tensor_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = ResNet18::new(&(vs.root() / "backbone"), 8, BackboneNorm::FrozenBatch);
    let mut vars: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (k.trim_start_matches("backbone.").to_owned(), v))
        .filter(|(k, _)| k != "layer2.1.bn2.bias")
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let path = dir.path().join("partial.safetensors");
    Tensor::write_safetensors(&vars, &path).unwrap();
    let err = load_pretrained(&vs, &path).unwrap_err().to_string();
    assert!(err.contains("missing [\"layer2.1.bn2.bias\"]"), "{err}");
    let err = load_pretrained(&vs, &dir.path().join("absent.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("convert-resnet18.py"), "{err}");
}
