#!/usr/bin/env python3
"""LeRobot's own ACT trains a force policy on a forceact v3.0 dataset, with no code change.

usage: lerobot_act_trains.py LEROBOT_DIR OUT_DIR [STEPS]

Builds `ACTPolicy` from the dataset's features exactly as `lerobot-train --policy.type=act`
does (`dataset_to_policy_features`, `make_pre_post_processors` with the dataset's stats,
`resolve_delta_timestamps` for the action chunk), on CPU, without pretrained backbone
weights (no network), and runs STEPS optimiser steps (default 3). Checks that the F/T is
an input (`observation.environment_state` becomes ACT's env-state token, and its
projection receives a gradient) and that the loss is finite; saves the checkpoint under
OUT_DIR as `lerobot-train` does (`pretrained_model/`: config.json, model.safetensors,
the processors and train_config.json, which names the dataset). Prints `lerobot_act_trains: ok` and the losses.
"""
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from lerobot.configs.default import DatasetConfig  # noqa: E402
from lerobot.configs.train import TrainPipelineConfig  # noqa: E402
from lerobot.configs.types import FeatureType  # noqa: E402
from lerobot.datasets.factory import resolve_delta_timestamps  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402
from lerobot.datasets.utils import dataset_to_policy_features  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402


def fail(msg):
    print(f"lerobot_act_trains: FAIL: {msg}")
    sys.exit(1)


def main():
    root, out = sys.argv[1], sys.argv[2]
    steps = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("forceact/check", root=root)
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    # The inputs lerobot-train gives ACT: every observation it has a token for. The
    # duplicate `observation.force` is left out (ACT reads only the standard keys).
    inputs = {k: f for k, f in features.items()
              if f.type is not FeatureType.ACTION and k != "observation.force"
              and k != "observation.velocity"}
    if "observation.environment_state" not in inputs:
        fail(f"no observation.environment_state among the policy inputs {list(inputs)}")
    cfg = ACTConfig(input_features=inputs, output_features=outputs, device="cpu",
                    chunk_size=10, n_action_steps=10, pretrained_backbone_weights=None)
    policy = ACTPolicy(cfg)
    if not hasattr(policy.model, "encoder_env_state_input_proj"):
        fail("ACT built no env-state token")
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("forceact/check", root=root,
                        delta_timestamps=resolve_delta_timestamps(cfg, meta))
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, num_workers=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.optimizer_lr,
                            weight_decay=cfg.optimizer_weight_decay)
    policy.train()
    losses = []
    it = iter(loader)
    for _ in range(steps):
        batch = pre(next(it))
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        g = policy.model.encoder_env_state_input_proj.weight.grad
        if g is None or not torch.isfinite(g).all() or g.abs().sum() == 0:
            fail("the F/T token's projection got no gradient")
        opt.step()
        if not torch.isfinite(loss):
            fail(f"loss {loss}")
        losses.append(float(loss.detach()))
    ckpt = os.path.join(out, "pretrained_model")
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    # lerobot-train also saves its own config beside the weights (train_config.json),
    # which names the dataset: forceact's runner reads the dataset's conventions there.
    TrainPipelineConfig(dataset=DatasetConfig(repo_id="forceact/check",
                                              root=os.path.abspath(root)),
                        policy=cfg)._save_pretrained(Path(ckpt))
    print(f"lerobot ACT on {meta.total_episodes} episodes: inputs {sorted(inputs)}; "
          f"losses {[round(x, 3) for x in losses]}; checkpoint {sorted(os.listdir(ckpt))}")
    print("lerobot_act_trains: ok")


if __name__ == "__main__":
    main()
