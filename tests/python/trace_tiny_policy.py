"""Traces a small policy that follows forceact's TorchScript contract, for the policy
crate's import test (policy/tests/torchscript.rs).

Contract: forward(images, qpos, force) -> actions
  images  float32 (B, n_cam, 3, H, W) in [0, 1]
  qpos    float32 (B, 14), normalised with the statistics file
  force   float32 (B, 6), normalised (a no-force policy ignores it)
  returns float32 (B, chunk, 14), normalised

Writes into OUT: model.pt, stats.json, example.json (an input and the output PyTorch
computed for it, for the Rust side to compare against).
"""
import json
import sys

import torch


class Tiny(torch.nn.Module):
    def __init__(self, chunk: int):
        super().__init__()
        self.chunk = chunk
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=2)
        self.head = torch.nn.Linear(4 * 2 + 14 + 6, chunk * 14)

    def forward(self, images, qpos, force):
        b, n = images.shape[0], images.shape[1]
        f = self.conv(images.flatten(0, 1)).relu().mean(dim=(2, 3)).view(b, n * 4)
        x = torch.cat([f, qpos, force], dim=1)
        return self.head(x).view(b, self.chunk, 14)


def main(out: str) -> None:
    torch.manual_seed(0)
    model = Tiny(chunk=5).eval()
    images = torch.rand(1, 2, 3, 16, 20)
    qpos = torch.randn(1, 14)
    force = torch.randn(1, 6)
    with torch.no_grad():
        traced = torch.jit.trace(model, (images, qpos, force))
        expected = traced(images, qpos, force)
    traced.save(f"{out}/model.pt")
    stats = {
        "qpos": {"mean": [0.1 * i for i in range(14)], "std": [1.0 + 0.1 * i for i in range(14)]},
        "action": {"mean": [0.05 * i for i in range(14)], "std": [2.0] * 14},
        "force": {"mean": [0.0] * 6, "std": [0.5] * 6},
    }
    with open(f"{out}/stats.json", "w") as f:
        json.dump(stats, f)
    with open(f"{out}/example.json", "w") as f:
        json.dump(
            {
                "images": images.flatten().tolist(),
                "images_shape": list(images.shape),
                "qpos": qpos.flatten().tolist(),
                "force": force.flatten().tolist(),
                "expected": expected.flatten().tolist(),
                "expected_shape": list(expected.shape),
            },
            f,
        )


if __name__ == "__main__":
    main(sys.argv[1])
