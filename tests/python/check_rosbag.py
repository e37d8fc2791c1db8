#!/usr/bin/env python3
"""Opens a forceact session folder as a rosbag2 bag with the `rosbags` reader (PyPI,
written independently of rosbag2 and of forceact) and checks that its metadata.yaml
describes what the MCAP files hold.

usage: check_rosbag.py SESSION_DIR [--dvrk]

Checked:
* `rosbags.rosbag2.Reader(SESSION_DIR)` accepts the metadata (version, mcap storage,
  cdr, every file listed present);
* reading every message through the storage plugin: per topic, the count equals the
  metadata's, and every log time lies within the bag's start and end;
* with `AnyReader` (types registered from the files' own message definitions, so the
  custom forceact_msgs decode too) one message of every topic deserialises; joint
  states have 7 finite positions and wrenches finite forces.
* topics under dvrk_ros2's names (`/PSM1/...`: a `host rosbag --dvrk-names` copy, or
  recorded by `daq record --dvrk-names` beside forceact's): an arm's joint states have
  its 6 joints, a `jaw/` one the jaw alone, and operating states are
  crtk_msgs/msg/OperatingState with a CRTK state word;
* with --dvrk (a `host rosbag --dvrk-names` copy): no forceact arm topic is left.
Prints one JSON line: {"topics": {topic: count}, "start_ns", "end_ns", "files"}.
"""
import json
import math
import sys
from collections import Counter
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

bag = Path(sys.argv[1])
dvrk = "--dvrk" in sys.argv[2:]
with Reader(bag) as r:
    declared = {c.topic: c.msgcount for c in r.connections}
    start, end = r.start_time, r.end_time
    # A folder is read by rosbags' DirectoryReader: through metadata.yaml.
    files = [f["path"] for f in r.storage.files]
    seen = Counter()
    for conn, t, _raw in r.messages():
        seen[conn.topic] += 1
        assert start <= t <= end, (conn.topic, t, start, end)
    assert dict(seen) == declared, (dict(seen), declared)

with AnyReader([bag]) as ar:
    done = set()
    for conn, _t, raw in ar.messages():
        if conn.topic in done:
            continue
        msg = ar.deserialize(raw, conn.msgtype)
        if conn.msgtype == "sensor_msgs/msg/JointState":
            n = 7
            # dvrk_ros2's names (a --dvrk copy, or recorded by daq --dvrk-names beside
            # forceact's): the arm's 6 joints, the jaw on its own.
            if conn.topic.startswith(("/PSM1/", "/PSM2/")):
                n = 1 if "/jaw/" in conn.topic else 6
                assert list(msg.name)[-1] == ("jaw" if n == 1 else "wrist_yaw"), (conn.topic, msg)
            assert len(msg.position) == n and all(map(math.isfinite, msg.position)), msg
        if conn.topic.startswith(("/PSM1/", "/PSM2/")) and conn.topic.endswith("/operating_state"):
            assert conn.msgtype == "crtk_msgs/msg/OperatingState", conn.msgtype
            assert msg.state in ("DISABLED", "ENABLED", "PAUSED", "FAULT"), msg
        if conn.msgtype == "geometry_msgs/msg/WrenchStamped":
            f = msg.wrench.force
            assert all(map(math.isfinite, (f.x, f.y, f.z))), msg
        done.add(conn.topic)
    assert done == set(declared), (done, set(declared))
    if dvrk:
        left = [t for t in declared if t.startswith(("/psm1/", "/psm2/"))]
        assert not left, left

print(json.dumps({"topics": declared, "start_ns": start, "end_ns": end, "files": files}))
