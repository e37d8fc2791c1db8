#!/usr/bin/env python3
"""A random torchvision-layout ResNet-18 state dict for policy/tests/pretrained.rs.

Writes into OUT:
- r18.pth: torch.save of a state dict with torchvision's resnet18 keys and shapes
  (including fc.* and *.num_batches_tracked, which the converter drops), random values,
  batch-norm statistics included (running_var > 0);
- expected.safetensors: "input" (1, 3, 64, 96), an already normalised image (what the
  backbone sees), "features" = the trunk's layer4 output for it in eval mode (torchvision's
  BatchNorm in eval = FrozenBatchNorm2d), computed by tests/python/act_reference.py's
  ResNet18 with these weights, and "param" = layer3.0.downsample.1.running_var.

Usage: resnet18_fixture.py OUT
"""

import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from act_reference import ResNet18  # noqa: E402


def main(out):
    out = Path(out)
    torch.manual_seed(5)
    trunk = ResNet18(64, "frozen_batch")
    state = {}
    for k, v in trunk.state_dict().items():
        if k.endswith("running_var"):
            v = torch.rand_like(v) + 0.5
        elif k.endswith("running_mean") or k.endswith("bias"):
            v = torch.randn_like(v) * 0.1
        elif v.dim() == 1:  # batch-norm gains
            v = torch.rand_like(v) * 0.5 + 0.75
        else:  # convs: LeCun normal, features of order 1 through all 4 stages
            v = torch.randn_like(v) / v[0].numel() ** 0.5
        state[k] = v
    trunk.load_state_dict(state, strict=True)
    trunk.eval()
    tv = dict(state)
    for k in list(state):
        if k.endswith("running_var"):
            tv[k.removesuffix("running_var") + "num_batches_tracked"] = torch.tensor(7)
    tv["fc.weight"] = torch.randn(1000, 512)
    tv["fc.bias"] = torch.randn(1000)
    torch.save(tv, out / "r18.pth")
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        f = trunk(x)
    save_file(
        {
            "input": x.contiguous(),
            "features": f.contiguous(),
            "param": state["layer3.0.downsample.1.running_var"].contiguous(),
        },
        str(out / "expected.safetensors"),
    )


if __name__ == "__main__":
    main(sys.argv[1])
