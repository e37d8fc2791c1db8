#!/usr/bin/env python3
"""What LeRobot's own ACT does with a saved checkpoint, for the Rust runner to match.

usage: lerobot_select_action.py CHECKPOINT LEROBOT_DIR OUT.safetensors [N]

Loads CHECKPOINT (a `pretrained_model/` folder) as a lab would serve it with LeRobot:
`ACTPolicy.from_pretrained` and `make_pre_post_processors(pretrained_path=...)` (the
normaliser statistics saved with it). Takes N observations (default 4) spread over the
dataset in LEROBOT_DIR (decoded video frames, joints, F/T, exactly as the dataset reader
gives them), and for each: `reset()`, then `select_action` called `n_action_steps`
times on that observation, each action through the postprocessor (LeRobot executes the
first `n_action_steps` rows of one chunk open-loop, so these are that chunk's rows).
Writes the raw observations and the actions to OUT (safetensors): the observation keys
as in the dataset, stacked over the N, and `action` (N, n_action_steps, action_dim).
Prints `lerobot_select_action: ok`.
"""
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402
from safetensors.torch import save_file  # noqa: E402


def main():
    ckpt, root, out = sys.argv[1], sys.argv[2], sys.argv[3]
    n = int(sys.argv[4]) if len(sys.argv) > 4 else 4
    policy = ACTPolicy.from_pretrained(ckpt)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=ckpt)
    ds = LeRobotDataset("forceact/check", root=root)
    keys = sorted(policy.config.input_features)
    picks = [round(i * (len(ds) - 1) / max(n - 1, 1)) for i in range(n)]
    obs = {k: [] for k in keys}
    actions = []
    for i in picks:
        item = ds[i]
        raw = {k: item[k] for k in keys}
        for k in keys:
            obs[k].append(raw[k].float())
        policy.reset()
        rows = []
        for _ in range(policy.config.n_action_steps):
            rows.append(post(policy.select_action(pre(dict(raw))))[0])
        actions.append(torch.stack(rows))
    tensors = {k: torch.stack(v).contiguous() for k, v in obs.items()}
    tensors["action"] = torch.stack(actions).float().contiguous()
    save_file(tensors, out)
    print(f"lerobot select_action on items {picks}: action {tuple(tensors['action'].shape)}, "
          f"first row {[round(float(x), 4) for x in tensors['action'][0, 0, :4]]}")
    print("lerobot_select_action: ok")


if __name__ == "__main__":
    main()
