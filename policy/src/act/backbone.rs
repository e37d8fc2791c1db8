//! ResNet18 with frozen batch norm, returning the last stage's feature map (stride 32),
//! as ACT takes it from torchvision (`FrozenBatchNorm2d`, `layer4` only). Variable
//! names follow torchvision's (`conv1.weight`, `layer1.0.bn1.running_mean`, ...) so a
//! torchvision state dict converted to safetensors loads into it
//! (scripts/convert-resnet18.py, [`load_pretrained`]).
//!
//! Or, for a backbone trained from scratch, with group norm in the same places (the
//! `bnN` / `downsample.1` names are kept; they hold `weight` and `bias` only).

use crate::config::{group_count, BackboneNorm};
use std::path::{Path, PathBuf};
use tch::{nn, Tensor};

/// Batch norm with fixed statistics and affine parameters: never updated, by training
/// or by running statistics (DETR's `FrozenBatchNorm2d`, eps 1e-5).
#[derive(Debug)]
struct FrozenBn {
    weight: Tensor,
    bias: Tensor,
    mean: Tensor,
    var: Tensor,
}

impl FrozenBn {
    fn new(p: nn::Path, c: i64) -> Self {
        FrozenBn {
            weight: p.ones_no_train("weight", &[c]),
            bias: p.zeros_no_train("bias", &[c]),
            mean: p.zeros_no_train("running_mean", &[c]),
            var: p.ones_no_train("running_var", &[c]),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let scale = &self.weight * (&self.var + 1e-5).rsqrt();
        let shift = &self.bias - &self.mean * &scale;
        x * scale.view([1, -1, 1, 1]) + shift.view([1, -1, 1, 1])
    }
}

/// The normalisation after a convolution.
#[derive(Debug)]
enum Norm {
    Frozen(FrozenBn),
    Group(nn::GroupNorm),
}

impl Norm {
    fn new(p: nn::Path, c: i64, kind: BackboneNorm) -> Self {
        match kind {
            BackboneNorm::FrozenBatch => Norm::Frozen(FrozenBn::new(p, c)),
            BackboneNorm::Group => {
                Norm::Group(nn::group_norm(p, group_count(c), c, Default::default()))
            }
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        use tch::nn::Module;
        match self {
            Norm::Frozen(bn) => bn.forward(x),
            Norm::Group(gn) => gn.forward(x),
        }
    }
}

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, pad: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding: pad,
            bias: false,
            ..Default::default()
        },
    )
}

#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    bn1: Norm,
    conv2: nn::Conv2D,
    bn2: Norm,
    down: Option<(nn::Conv2D, Norm)>,
}

impl BasicBlock {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64, norm: BackboneNorm) -> Self {
        let down = (stride != 1 || cin != cout).then(|| {
            (
                conv(&p / "downsample" / 0, cin, cout, 1, stride, 0),
                Norm::new(&p / "downsample" / 1, cout, norm),
            )
        });
        BasicBlock {
            conv1: conv(&p / "conv1", cin, cout, 3, stride, 1),
            bn1: Norm::new(&p / "bn1", cout, norm),
            conv2: conv(&p / "conv2", cout, cout, 3, 1, 1),
            bn2: Norm::new(&p / "bn2", cout, norm),
            down,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        use tch::nn::Module;
        let y = self.bn1.forward(&self.conv1.forward(x)).relu();
        let y = self.bn2.forward(&self.conv2.forward(&y));
        let short = match &self.down {
            Some((c, bn)) => bn.forward(&c.forward(x)),
            None => x.shallow_clone(),
        };
        (y + short).relu()
    }
}

/// ResNet18 trunk. `width` is the first stage's channel count (64 in torchvision).
#[derive(Debug)]
pub struct ResNet18 {
    conv1: nn::Conv2D,
    bn1: Norm,
    layers: Vec<BasicBlock>,
    out_channels: i64,
}

impl ResNet18 {
    pub fn new(p: &nn::Path, width: i64, norm: BackboneNorm) -> Self {
        let mut layers = Vec::new();
        let mut cin = width;
        for (i, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let cout = width * mult;
            let stride = if i == 0 { 1 } else { 2 };
            let lp = p / format!("layer{}", i + 1);
            layers.push(BasicBlock::new(&lp / 0, cin, cout, stride, norm));
            layers.push(BasicBlock::new(&lp / 1, cout, cout, 1, norm));
            cin = cout;
        }
        ResNet18 {
            conv1: conv(p / "conv1", 3, width, 7, 2, 3),
            bn1: Norm::new(p / "bn1", width, norm),
            layers,
            out_channels: width * 8,
        }
    }

    pub fn out_channels(&self) -> i64 {
        self.out_channels
    }

    /// (B, 3, H, W) normalised images → (B, 8·width, ⌈H/32⌉, ⌈W/32⌉).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        use tch::nn::Module;
        let mut y = self.bn1.forward(&self.conv1.forward(x)).relu().max_pool2d(
            [3, 3],
            [2, 2],
            [1, 1],
            [1, 1],
            false,
        );
        for b in &self.layers {
            y = b.forward(&y);
        }
        y
    }
}

/// The VarStore prefix of the backbone's variables (see `Act::new`).
pub const PREFIX: &str = "backbone.";

#[derive(Debug, thiserror::Error)]
pub enum PretrainedError {
    #[error("pretrained backbone {path}: {source}; write it with scripts/convert-resnet18.py")]
    Read {
        path: PathBuf,
        #[source]
        source: tch::TchError,
    },
    #[error(
        "pretrained backbone {path} does not fit the backbone: missing {missing:?}, not in the \
         backbone {unexpected:?} (a torchvision ResNet-18 trunk converted by \
         scripts/convert-resnet18.py fits backbone_norm = \"frozen_batch\")"
    )]
    Keys {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
    },
    #[error(
        "pretrained backbone {path}: {name} is {got:?}, the backbone's is {want:?} \
         (torchvision's ResNet-18 has backbone_width = 64)"
    )]
    Shape {
        path: PathBuf,
        name: String,
        got: Vec<i64>,
        want: Vec<i64>,
    },
}

/// Copies a torchvision-layout ResNet-18 trunk (`conv1.weight`, `bn1.running_mean`,
/// `layer1.0.downsample.1.bias`, ...; no `fc`, no `num_batches_tracked`, as
/// scripts/convert-resnet18.py writes it) into the backbone variables of `vs`. Every
/// backbone variable must be in the file and every tensor of the file used, with the
/// same shape. Returns the number of tensors copied.
pub fn load_pretrained(vs: &nn::VarStore, path: &Path) -> Result<usize, PretrainedError> {
    let file = Tensor::read_safetensors(path).map_err(|source| PretrainedError::Read {
        path: path.to_owned(),
        source,
    })?;
    let mut vars: std::collections::BTreeMap<String, Tensor> = vs
        .variables()
        .into_iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(PREFIX)?.to_owned(), v)))
        .collect();
    let names: std::collections::BTreeSet<&str> = file.iter().map(|(k, _)| k.as_str()).collect();
    let missing: Vec<String> = vars
        .keys()
        .filter(|k| !names.contains(k.as_str()))
        .cloned()
        .collect();
    let unexpected: Vec<String> = names
        .iter()
        .filter(|k| !vars.contains_key(**k))
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() || !unexpected.is_empty() {
        return Err(PretrainedError::Keys {
            path: path.to_owned(),
            missing,
            unexpected,
        });
    }
    for (name, value) in &file {
        let var = vars.get_mut(name).expect("checked above");
        if var.size() != value.size() {
            return Err(PretrainedError::Shape {
                path: path.to_owned(),
                name: name.clone(),
                got: value.size(),
                want: var.size(),
            });
        }
    }
    tch::no_grad(|| {
        for (name, value) in &file {
            let var = vars.get_mut(name).expect("checked above");
            var.copy_(value);
        }
    });
    Ok(file.len())
}
