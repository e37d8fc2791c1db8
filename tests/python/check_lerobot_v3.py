#!/usr/bin/env python3
"""Loads a LeRobot v3.0 dataset written by `host build` with the real `lerobot` package
and checks what LeRobot's training loop would get from it.

usage: check_lerobot_v3.py LEROBOT_DIR ACT_DIR EXPECTED_EPISODES

Checked with LeRobot's own classes (no re-implementation of its reader):
* `LeRobotDataset(repo_id, root=LEROBOT_DIR)` opens it offline: codebase v3.0, the
  expected episode and frame counts, features, fps, splits.
* item 0 has every feature with its shape (state and action: 14 values, or 7 for the
  one arm of `forceact.arms`, with as many names), its state is the ACT file's qpos row
  0; `observation.environment_state` equals `observation.force` (the F/T where
  LeRobot's ACT looks).
* a 100-action chunk request (`delta_timestamps`, as ACT's `action_delta_indices`) gives
  (100, d) actions equal to the next rows and padding flagged past the episode's end.
* camera frames decoded by LeRobot (torchcodec) equal the raw frames of the same rows
  in the ACT HDF5 files within the codec's tolerance, in the first and the last episode
  of the video file (so `from_timestamp` is right).
* every MP4 has a key frame at least every GOP (`forceact.video.g`) frames, as PyAV
  demuxes it: LeRobot seeks to the key frame before a row's timestamp.
* `meta.stats` holds mean/std/min/max/count and the quantiles for every feature.
Prints `check_lerobot_v3: ok` and the measured frame error; exits non-zero otherwise.
"""
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import av  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def fail(msg):
    print(f"check_lerobot_v3: FAIL: {msg}")
    sys.exit(1)


def lerobot_round_trip(frames, fps, picks):
    """`frames` (T, H, W, 3 uint8) through LeRobot's encode_video_frames and
    decode_video_frames; the decoded frames at `picks`, (H, W, 3) floats in [0, 1]."""
    import tempfile

    from PIL import Image
    from lerobot.datasets.video_utils import decode_video_frames, encode_video_frames

    with tempfile.TemporaryDirectory() as d:
        for i, fr in enumerate(frames):
            Image.fromarray(fr).save(os.path.join(d, f"frame-{i:06d}.png"))
        mp4 = os.path.join(d, "ref.mp4")
        encode_video_frames(d, mp4, fps)
        out = decode_video_frames(mp4, [p / fps for p in picks], 1e-4)
    return [out[j].permute(1, 2, 0).numpy() for j in range(len(picks))]


def main():
    root, act_dir, want_eps = sys.argv[1], sys.argv[2], int(sys.argv[3])
    ds = LeRobotDataset("forceact/check", root=root)
    meta = ds.meta
    if meta.info["codebase_version"] != "v3.0":
        fail(f"codebase_version {meta.info['codebase_version']}")
    if ds.num_episodes != want_eps:
        fail(f"{ds.num_episodes} episodes, expected {want_eps}")
    fps = ds.fps
    cams = ["observation.images.left", "observation.images.right"]
    if sorted(meta.video_keys) != cams:
        fail(f"video keys {meta.video_keys}")
    eps = meta.episodes
    if sum(eps["length"]) != ds.num_frames:
        fail(f"episode lengths sum to {sum(eps['length'])}, dataset has {ds.num_frames}")

    arms = meta.info["forceact"].get("arms", "both")
    dim = {"both": 14, "psm1": 7, "psm2": 7}[arms]
    for k in ["observation.state", "observation.velocity", "action"]:
        names = meta.features[k]["names"]
        if len(names) != dim or (arms != "both" and not all(n.startswith(arms) for n in names)):
            fail(f"{k} names {names} for arms {arms}")
    item = ds[0]
    for k, shape in [("observation.state", (dim,)), ("action", (dim,)),
                     ("observation.force", (6,)), ("observation.environment_state", (6,))]:
        if tuple(item[k].shape) != shape:
            fail(f"item 0 {k} shape {tuple(item[k].shape)}")
    if not torch.equal(item["observation.force"], item["observation.environment_state"]):
        fail("observation.environment_state differs from observation.force")
    h, w = meta.features[cams[0]]["shape"][:2]
    for c in cams:
        if tuple(item[c].shape) != (3, h, w):
            fail(f"item 0 {c} shape {tuple(item[c].shape)}, expected (3, {h}, {w})")
    if item["task"] != meta.tasks.index[0]:
        fail(f"task {item['task']!r}")
    src0 = os.path.join(act_dir, f"episode_{eps['forceact/input_index'][0]}.hdf5")
    with h5py.File(src0, "r") as f:
        if f.attrs["arms"] != arms:
            fail(f"{src0}: arms {f.attrs['arms']!r}, the dataset's {arms!r}")
        if not np.array_equal(item["observation.state"].numpy(), f["/observations/qpos"][0]):
            fail(f"item 0 state {item['observation.state']} is not {src0}'s qpos row 0")

    # A 100-action chunk, as LeRobot's ACT asks for it.
    chunk = LeRobotDataset("forceact/check", root=root,
                           delta_timestamps={"action": [k / fps for k in range(100)]})
    n0 = eps["length"][0]
    last = n0 - 10
    it = chunk[last]
    if tuple(it["action"].shape) != (100, dim):
        fail(f"action chunk shape {tuple(it['action'].shape)}")
    pad = it["action_is_pad"].numpy()
    if pad[:10].any() or not pad[10:].all():
        fail(f"action_is_pad at frame {last} of a {n0}-frame episode: {pad.astype(int)}")
    for j in range(10):
        if not torch.equal(it["action"][j], ds[last + j]["action"]):
            fail(f"chunk action {j} is not row {last + j}'s action")

    # Decoded frames against the ACT file's raw frames of the same rows, and the same
    # frames through LeRobot's own encoder (encode_video_frames, its default settings):
    # the codec's tolerance is what LeRobot's own round trip loses.
    ours, theirs = [], []
    for e in [0, ds.num_episodes - 1]:
        start = eps["dataset_from_index"][e]
        n = eps["length"][e]
        src = os.path.join(act_dir, f"episode_{eps['forceact/input_index'][e]}.hdf5")
        with h5py.File(src, "r") as f:
            raw = {key: f[f"/observations/images/{key}"][()] for key in ["left", "right"]}
        picks = [0, n // 2, n - 1]
        for c, key in zip(cams, ["left", "right"]):
            ref = lerobot_round_trip(raw[key], fps, picks)
            for j, fi in enumerate(picks):
                dec = ds[start + fi][c].permute(1, 2, 0).numpy()
                src_px = raw[key][fi].astype(np.float32) / 255.0
                ours.append(float(np.abs(dec - src_px).mean()))
                theirs.append(float(np.abs(ref[j] - src_px).mean()))
    worst = max(o - t for o, t in zip(ours, theirs))
    if worst > 0.25 * max(theirs) + 0.002:
        fail(f"decoded frames differ from the source by up to {max(ours):.4f}; LeRobot's own "
             f"encoding of the same frames by up to {max(theirs):.4f}")

    # Seekable as LeRobot's own files are: a key frame (a sync sample) every GOP (`g`)
    # frames of each episode, read by PyAV from the MP4 (LeRobot's random-access reads
    # seek to the key frame before a row's timestamp).
    for c in cams:
        g = int(meta.info["forceact"]["video"]["g"])
        for path in sorted(set(meta.get_video_file_path(e, c) for e in range(ds.num_episodes))):
            with av.open(os.path.join(root, path)) as f:
                keys = [bool(p.is_keyframe) for p in f.demux(f.streams.video[0]) if p.size]
            gaps = np.diff(np.flatnonzero(keys))
            if len(keys) > g and (len(gaps) == 0 or gaps.max() > g):
                fail(f"{path}: key frames up to {gaps.max() if len(gaps) else len(keys)} frames apart "
                     f"({sum(keys)} of {len(keys)}), the GOP is {g}")

    for k in cams + ["observation.state", "action", "observation.force"]:
        st = meta.stats[k]
        for s in ["mean", "std", "min", "max", "count", "q01", "q50", "q99"]:
            if s not in st:
                fail(f"stats[{k}] has no {s}")
    splits = meta.info["splits"]
    print(f"lerobot {lerobot.__version__}: {ds.num_episodes} episodes, {ds.num_frames} frames, "
          f"arms {arms}, splits {splits}; decoded frame error mean {np.mean(ours):.4f} (LeRobot's own "
          f"encoding of the same frames {np.mean(theirs):.4f}), of 1")
    print("check_lerobot_v3: ok")


if __name__ == "__main__":
    main()
