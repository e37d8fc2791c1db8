#!/usr/bin/env python3
"""A straightforward Python version of `host build --format act`, as a data engineer
would write it (mcap + mcap-ros2-support + numpy + Pillow + h5py), for the benchmark.

usage: python_build.py [--resize WxH] OUT_DIR FILE.mcap...
       python_build.py --read-only FILE...       (only read + decode the MCAP)
"""
import io
import os
import sys
import time

import h5py
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

WINDOW_NS = 50_000_000
TOL_NS = 10_000_000
RESIZE = None  # (w, h) or None


def image(jpeg):
    im = Image.open(io.BytesIO(jpeg)).convert("RGB")
    if RESIZE is not None and im.size != RESIZE:
        im = im.resize(RESIZE, Image.BILINEAR)
    return np.asarray(im)


def read(path):
    w_t, w_v, j = [], [], {"/psm1/measured_js": ([], [], []), "/psm2/measured_js": ([], [], [])}
    cams = {"/camera/left/image/compressed": ([], []), "/camera/right/image/compressed": ([], [])}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in r.iter_decoded_messages():
            t = message.log_time
            if channel.topic == "/ati/wrench":
                w_t.append(t)
                fo, to = msg.wrench.force, msg.wrench.torque
                w_v.append((fo.x, fo.y, fo.z, to.x, to.y, to.z))
            elif channel.topic in j:
                j[channel.topic][0].append(t)
                j[channel.topic][1].append(msg.position)
                j[channel.topic][2].append(msg.velocity)
            elif channel.topic in cams:
                cams[channel.topic][0].append(t)
                cams[channel.topic][1].append(bytes(msg.data))
    return np.array(w_t, dtype=np.uint64), np.array(w_v), j, cams


def convert(path, out):
    w_t, w_v, j, cams = read(path)
    lt, limgs = cams["/camera/left/image/compressed"]
    rt, rimgs = cams["/camera/right/image/compressed"]
    lt, rt = np.array(lt, dtype=np.int64), np.array(rt, dtype=np.int64)
    w_t = w_t.astype(np.int64)
    cs = np.vstack([np.zeros((1, 6)), np.cumsum(w_v, axis=0)])
    rows = []
    for k, t in enumerate(lt):
        i = np.searchsorted(w_t, t, side="right") - 1
        if i < 0:
            continue
        s = np.searchsorted(w_t, w_t[i] - WINDOW_NS, side="right")
        force = (cs[i + 1] - cs[s]) / (i + 1 - s)
        q, v, ok = [], [], True
        for arm in ["/psm1/measured_js", "/psm2/measured_js"]:
            jt = np.array(j[arm][0], dtype=np.int64)
            a = np.searchsorted(jt, t, side="right") - 1
            if a < 0:
                ok = False
                break
            q += list(j[arm][1][a])
            v += list(j[arm][2][a])
        if not ok:
            continue
        ri = np.argmin(np.abs(rt - t))
        if abs(rt[ri] - t) > TOL_NS:
            continue
        rows.append((k, q, v, force, ri))
    # action = qpos at the next left frame: qpos of the next row (approximately)
    qpos = np.array([r[1] for r in rows], dtype=np.float32)
    action = np.vstack([qpos[1:], qpos[-1:]])
    left = np.stack([image(limgs[r[0]]) for r in rows])
    right = np.stack([image(rimgs[r[4]]) for r in rows])
    name = os.path.join(out, os.path.basename(path).replace(".mcap", ".hdf5"))
    with h5py.File(name, "w") as h:
        h.attrs["sim"] = True
        o = h.create_group("observations")
        o.create_dataset("qpos", data=qpos)
        o.create_dataset("qvel", data=np.array([r[2] for r in rows], dtype=np.float32))
        o.create_dataset("force", data=np.array([r[3] for r in rows], dtype=np.float32))
        im = o.create_group("images")
        im.create_dataset("left", data=left, chunks=(1,) + left.shape[1:])
        im.create_dataset("right", data=right, chunks=(1,) + right.shape[1:])
        h.create_dataset("action", data=action)
    return len(rows)


def main():
    global RESIZE
    if sys.argv[1] == "--resize":
        w, h = sys.argv[2].split("x")
        RESIZE = (int(w), int(h))
        del sys.argv[1:3]
    if sys.argv[1] == "--read-only":
        t0 = time.time()
        for p in sys.argv[2:]:
            read(p)
        print(f"read {time.time() - t0:.3f} s")
        return
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    frames = sum(convert(p, out) for p in sys.argv[2:])
    print(f"python {frames} frames {time.time() - t0:.3f} s")


if __name__ == "__main__":
    main()
