#!/usr/bin/env python3
"""Converts a torchvision ResNet-18 state dict (.pth) into the safetensors file
`policy train --pretrained` loads: the trunk only, under torchvision's names
(conv1.weight, bn1.{weight,bias,running_mean,running_var}, layer1.0.conv1.weight, ...,
layer2.0.downsample.{0,1}.*), float32; `fc.*` (the ImageNet classifier) and
`*.num_batches_tracked` (BatchNorm's counter) are dropped, a DataParallel `module.`
prefix is removed. Every trunk tensor must be there with torchvision's shape.

On a machine with internet and torchvision, get ImageNet weights (as ACT starts from):

    python -c "import torch, torchvision; torch.save(torchvision.models.resnet18(weights='IMAGENET1K_V1').state_dict(), 'r18.pth')"

then, with this project's .venv (torch + safetensors; torchvision is not needed):

    .venv/bin/python scripts/convert-resnet18.py r18.pth resnet18.safetensors
    policy train --data ... --preset paper --pretrained resnet18.safetensors

Usage: convert-resnet18.py IN.pth OUT.safetensors
"""

import sys

import torch
from safetensors.torch import save_file


def trunk_shapes(width=64):
    """Name -> shape of torchvision's resnet18 without avgpool/fc."""
    shapes = {"conv1.weight": (width, 3, 7, 7)}

    def bn(prefix, c):
        for k in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{k}"] = (c,)

    bn("bn1", width)
    cin = width
    for i, mult in enumerate((1, 2, 4, 8)):
        cout = width * mult
        for j in range(2):
            p = f"layer{i + 1}.{j}"
            c_in = cin if j == 0 else cout
            shapes[f"{p}.conv1.weight"] = (cout, c_in, 3, 3)
            bn(f"{p}.bn1", cout)
            shapes[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
            if j == 0 and (i > 0 or cin != cout):
                shapes[f"{p}.downsample.0.weight"] = (cout, c_in, 1, 1)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    return shapes


def convert(state):
    """A torchvision state dict -> the trunk's tensors (float32, contiguous)."""
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    state = {k.removeprefix("module."): v for k, v in state.items()}
    keep = {
        k: v
        for k, v in state.items()
        if not k.startswith("fc.") and not k.endswith(".num_batches_tracked")
    }
    want = trunk_shapes()
    missing = sorted(set(want) - set(keep))
    extra = sorted(set(keep) - set(want))
    if missing or extra:
        raise SystemExit(
            f"not a torchvision resnet18 state dict: missing {missing}, unexpected {extra}"
        )
    for k, shape in want.items():
        if tuple(keep[k].shape) != shape:
            raise SystemExit(f"{k} has shape {tuple(keep[k].shape)}, resnet18's is {shape}")
    return {k: keep[k].detach().to(torch.float32).contiguous() for k in sorted(want)}


def main(argv):
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    state = torch.load(argv[1], map_location="cpu", weights_only=True)
    out = convert(state)
    save_file(out, argv[2])
    print(f"{argv[2]}: {len(out)} tensors of the ResNet-18 trunk")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
