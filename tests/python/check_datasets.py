#!/usr/bin/env python3
"""Opens what `host build` wrote and checks it as ACT's and LeRobot's loaders would see it.

usage: check_datasets.py ACT_DIR LEROBOT_DIR [EXPECTED_EPISODES]

ACT: every episode_N.hdf5 has the original keys (/observations/qpos, /observations/qvel,
/observations/images/<cam>, /action, root attribute `sim`) plus /observations/force,
float32 arrays of the right shapes, uint8 HWC images, equal lengths.
LeRobot v2.1: meta/info.json, tasks.jsonl, episodes.jsonl, episodes_stats.jsonl, and per
episode a parquet file with the feature columns and the five index columns (timestamp
float32 = frame_index/fps, frame_index, episode_index, index (global, contiguous),
task_index int64), images as {bytes, path} PNG structs.
Exits non-zero with a message on the first problem.
"""
import glob
import io
import json
import os
import sys

import h5py
import numpy as np
import pyarrow.parquet as pq


def fail(msg):
    print(f"check_datasets: FAIL: {msg}")
    sys.exit(1)


def check_act(d):
    files = sorted(glob.glob(os.path.join(d, "episode_*.hdf5")))
    if not files:
        fail(f"no episode_*.hdf5 in {d}")
    for f in files:
        with h5py.File(f, "r") as h:
            if "sim" not in h.attrs:
                fail(f"{f}: no root attribute sim")
            if not isinstance(h.attrs["sim"], (bool, np.bool_)):
                fail(f"{f}: sim is {type(h.attrs['sim'])}, not bool")
            for k in ["/observations/qpos", "/observations/qvel", "/observations/force", "/action",
                      "/observations/images/left", "/observations/images/right"]:
                if k not in h:
                    fail(f"{f}: missing {k}")
            T = h["/action"].shape[0]
            for k, dim in [("/observations/qpos", 14), ("/observations/qvel", 14), ("/action", 14),
                           ("/observations/force", 6)]:
                ds = h[k]
                if ds.dtype != np.float32:
                    fail(f"{f}: {k} is {ds.dtype}, not float32")
                if ds.shape != (T, dim):
                    fail(f"{f}: {k} shape {ds.shape}, expected {(T, dim)}")
            for cam in h["/observations/images"]:
                im = h["/observations/images"][cam]
                if im.dtype != np.uint8 or im.ndim != 4 or im.shape[0] != T or im.shape[3] != 3:
                    fail(f"{f}: image {cam} is {im.dtype} {im.shape}, expected uint8 (T,H,W,3)")
            if not np.all(np.isfinite(h["/observations/qpos"][()])):
                fail(f"{f}: qpos not finite")
    stats = json.load(open(os.path.join(d, "dataset_stats.json")))
    for k in ["qpos_mean", "qpos_std", "action_mean", "action_std"]:
        if len(stats[k]) != 14:
            fail(f"dataset_stats.json {k} has {len(stats[k])} values")
    print(f"ACT ok: {len(files)} episodes")
    return len(files)


def check_lerobot(d):
    info = json.load(open(os.path.join(d, "meta/info.json")))
    if info["codebase_version"] != "v2.1":
        fail(f"codebase_version {info['codebase_version']}")
    fps = info["fps"]
    n_ep = info["total_episodes"]
    tasks = [json.loads(l) for l in open(os.path.join(d, "meta/tasks.jsonl"))]
    eps = [json.loads(l) for l in open(os.path.join(d, "meta/episodes.jsonl"))]
    st = [json.loads(l) for l in open(os.path.join(d, "meta/episodes_stats.jsonl"))]
    if len(eps) != n_ep or len(st) != n_ep or not tasks:
        fail("meta files disagree with total_episodes")
    feats = info["features"]
    index_cols = {"timestamp": "float", "frame_index": "int64", "episode_index": "int64",
                  "index": "int64", "task_index": "int64"}
    g = 0
    frames = 0
    for e in eps:
        i = e["episode_index"]
        p = os.path.join(d, info["data_path"].format(episode_chunk=i // info["chunks_size"], episode_index=i))
        t = pq.read_table(p)
        cols = set(t.column_names)
        for k in list(feats) :
            if k not in cols:
                fail(f"{p}: column {k} missing")
        for k, ty in index_cols.items():
            typ = str(t.schema.field(k).type)
            if ty not in typ:
                fail(f"{p}: {k} is {typ}")
        n = t.num_rows
        if n != e["length"]:
            fail(f"{p}: {n} rows, episodes.jsonl says {e['length']}")
        fi = t.column("frame_index").to_numpy()
        if not np.array_equal(fi, np.arange(n)):
            fail(f"{p}: frame_index not 0..n-1")
        if not np.all(t.column("episode_index").to_numpy() == i):
            fail(f"{p}: episode_index")
        gi = t.column("index").to_numpy()
        if not np.array_equal(gi, np.arange(g, g + n)):
            fail(f"{p}: index not contiguous from {g}")
        ts = t.column("timestamp").to_numpy()
        if ts.dtype != np.float32 or np.max(np.abs(ts - fi / fps)) > 1e-4:
            fail(f"{p}: timestamp is not frame_index/fps")
        cols = {}
        for k in ["observation.state", "action", "observation.force",
                  "observation.environment_state"]:
            arr = np.stack(t.column(k).to_numpy(zero_copy_only=False))
            if arr.shape != (n, feats[k]["shape"][0]) or arr.dtype != np.float32:
                fail(f"{p}: {k} is {arr.dtype} {arr.shape}")
            cols[k] = arr
        # The F/T where LeRobot's ACT looks for an extra token: the same values.
        if not np.array_equal(cols["observation.force"], cols["observation.environment_state"]):
            fail(f"{p}: observation.environment_state differs from observation.force")
        img = t.column("observation.images.left")[0].as_py()
        if not img["bytes"].startswith(b"\x89PNG"):
            fail(f"{p}: image is not PNG bytes")
        g += n
        frames += n
    if frames != info["total_frames"]:
        fail(f"total_frames {info['total_frames']} but {frames} rows")
    meta = pq.read_schema(p).metadata or {}
    if b"huggingface" not in meta:
        fail("parquet has no huggingface features metadata")
    print(f"LeRobot ok: {n_ep} episodes, {frames} frames")
    return n_ep


def main():
    act, lr = sys.argv[1], sys.argv[2]
    a = check_act(act)
    l = check_lerobot(lr)
    if len(sys.argv) > 3 and (a != int(sys.argv[3]) or l != int(sys.argv[3])):
        fail(f"expected {sys.argv[3]} episodes, found ACT {a}, LeRobot {l}")
    print("check_datasets: ok")


if __name__ == "__main__":
    main()
