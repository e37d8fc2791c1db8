//! ResNet18 with frozen batch norm, returning the last stage's feature map (stride 32),
//! as ACT takes it from torchvision (`FrozenBatchNorm2d`, `layer4` only). Variable
//! names follow torchvision's (`conv1.weight`, `layer1.0.bn1.running_mean`, ...) so a
//! torchvision state dict converted to safetensors loads into it.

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
    bn1: FrozenBn,
    conv2: nn::Conv2D,
    bn2: FrozenBn,
    down: Option<(nn::Conv2D, FrozenBn)>,
}

impl BasicBlock {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        let down = (stride != 1 || cin != cout).then(|| {
            (
                conv(&p / "downsample" / 0, cin, cout, 1, stride, 0),
                FrozenBn::new(&p / "downsample" / 1, cout),
            )
        });
        BasicBlock {
            conv1: conv(&p / "conv1", cin, cout, 3, stride, 1),
            bn1: FrozenBn::new(&p / "bn1", cout),
            conv2: conv(&p / "conv2", cout, cout, 3, 1, 1),
            bn2: FrozenBn::new(&p / "bn2", cout),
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
    bn1: FrozenBn,
    layers: Vec<BasicBlock>,
    out_channels: i64,
}

impl ResNet18 {
    pub fn new(p: &nn::Path, width: i64) -> Self {
        let mut layers = Vec::new();
        let mut cin = width;
        for (i, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let cout = width * mult;
            let stride = if i == 0 { 1 } else { 2 };
            let lp = p / format!("layer{}", i + 1);
            layers.push(BasicBlock::new(&lp / 0, cin, cout, stride));
            layers.push(BasicBlock::new(&lp / 1, cout, cout, 1));
            cin = cout;
        }
        ResNet18 {
            conv1: conv(p / "conv1", 3, width, 7, 2, 3),
            bn1: FrozenBn::new(p / "bn1", width),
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
