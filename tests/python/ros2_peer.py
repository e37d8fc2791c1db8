"""A dVRK arm as dvrk_ros2 publishes it, written with the real ROS 2 Python client
(rclpy and Fast DDS from PyPI's ros-* wheels, in the .venv-ros2 scripts/setup makes):
the independent peer of daq's ROS 2 transport in daq/tests/dvrk_ros2_interop.rs.

Publishes, at --rate Hz for --seconds: NS/measured_js and NS/setpoint_js (6 joints,
dvrk_ros2's names), NS/jaw/measured_js and NS/jaw/setpoint_js (1 joint), and
NS/measured_cp (geometry_msgs/PoseStamped). Sample k has position[i] = k * 1e-4 + i and
header stamp 1000 + k / rate s, so the reader can check values and find every gap.
Subscribes NS/servo_jp and NS/jaw/servo_jp and prints each message received as a JSON
line {"topic", "name", "position_bits"} (each double's IEEE bits); prints {"published": n} at the end.
(crtk_msgs has no wheel on PyPI, so operating_state comes from the test itself.)
With --listen-wrench TOPIC it only subscribes the F/T daq publishes (WrenchStamped).
"""

import argparse
import json
import os
import struct
import sys
import time

import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy, DurabilityPolicy
from sensor_msgs.msg import JointState

# dVRK 2.3's names (2.2 prefixed them with outer_).
ARM = ["yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw"]
JAW = ["jaw"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", required=True, help="namespace, e.g. t123/PSM1")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--wait-subscribers", type=float, default=10.0,
                    help="wait at most this long for daq's subscription first")
    ap.add_argument("--stamps-file", help="with --listen-wrench: the heard header stamps "
                    "(ns, one per line), rewritten twice a second")
    ap.add_argument("--listen-wrench", metavar="TOPIC",
                    help="only count the WrenchStamped on TOPIC for --seconds, then print "
                         "{count, frame_id, max_force_n} (so far, twice a second)")
    a = ap.parse_args()
    rclpy.init()
    if a.listen_wrench:
        return listen_wrench(a)
    node = rclpy.create_node("fake_dvrk_" + a.ns.replace("/", "_").lower())
    # rclcpp's default, as dvrk_ros2 publishes: reliable, volatile, keep last 10.
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE)
    ns = "/" + a.ns.strip("/")
    pubs = {t: node.create_publisher(JointState, f"{ns}/{t}", qos)
            for t in ["measured_js", "setpoint_js", "jaw/measured_js", "jaw/setpoint_js"]}
    cp = node.create_publisher(PoseStamped, f"{ns}/measured_cp", qos)

    def show(topic):
        def cb(m):
            # The bits of each double: a JSON float need not parse back exactly.
            bits = [struct.unpack("<Q", struct.pack("<d", x))[0] for x in m.position]
            print(json.dumps({"topic": topic, "name": list(m.name), "position_bits": bits}),
                  flush=True)
        return cb

    node.create_subscription(JointState, f"{ns}/servo_jp", show("servo_jp"), qos)
    node.create_subscription(JointState, f"{ns}/jaw/servo_jp", show("jaw/servo_jp"), qos)

    end = time.monotonic() + a.wait_subscribers
    while pubs["measured_js"].get_subscription_count() == 0 and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.01)
    print(json.dumps({"matched": pubs["measured_js"].get_subscription_count()}), flush=True)

    period = 1.0 / a.rate
    n = int(a.seconds * a.rate)
    t0 = time.monotonic()
    announced = False
    for k in range(n):
        # Once daq's command publishers are discovered, say so: commands sent before
        # that would be lost (volatile), as they would be to a dVRK not yet running.
        if not announced and node.count_publishers(f"{ns}/servo_jp") > 0 \
                and node.count_publishers(f"{ns}/jaw/servo_jp") > 0:
            print(json.dumps({"commands_matched": k}), flush=True)
            announced = True
        stamp_ns = 1000 * 10**9 + int(round(k * period * 1e9))
        for topic, names in [("jaw/measured_js", JAW), ("jaw/setpoint_js", JAW),
                             ("measured_js", ARM), ("setpoint_js", ARM)]:
            m = JointState()
            m.header.stamp.sec = stamp_ns // 10**9
            m.header.stamp.nanosec = stamp_ns % 10**9
            m.name = names
            m.position = [k * 1e-4 + i for i in range(len(names))]
            m.velocity = [0.0] * len(names)
            m.effort = [0.0] * len(names)
            pubs[topic].publish(m)
        p = PoseStamped()
        p.header.stamp.sec = stamp_ns // 10**9
        p.header.stamp.nanosec = stamp_ns % 10**9
        p.header.frame_id = "PSM1_base"
        p.pose.position.x = k * 1e-4
        p.pose.orientation.w = 1.0
        cp.publish(p)
        # Serve the subscriptions until the next period is due.
        due = t0 + (k + 1) * period
        while True:
            left = due - time.monotonic()
            if left <= 0:
                break
            rclpy.spin_once(node, timeout_sec=left)
    # The commands daq sends after the stream: keep listening a moment.
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"published": n}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def listen_wrench(a):
    node = rclpy.create_node("wrench_listener")
    # A deep reader queue, as a logger's (ros2 bag) is: DDS acknowledges a sample when it
    # reaches this queue, not when the Python callback takes it, so with 100 (daq's own
    # window) a spin that lags 125 ms on a loaded machine dropped samples here, in the
    # listener, and the test blamed daq (CI, 10177 of 10226).
    qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE)
    seen = {"count": 0, "frame_id": None, "max_force_n": 0.0}
    # Header stamps heard, for the test to count what arrived after discovery matched.
    stamps = []

    def dump():
        if a.stamps_file:
            tmp = a.stamps_file + ".tmp"
            with open(tmp, "w") as f:
                f.write("\n".join(map(str, stamps)))
            os.replace(tmp, a.stamps_file)

    def cb(m):
        f = m.wrench.force
        seen["count"] += 1
        seen["frame_id"] = m.header.frame_id
        seen["max_force_n"] = max(seen["max_force_n"], (f.x * f.x + f.y * f.y + f.z * f.z) ** 0.5)
        stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)

    node.create_subscription(WrenchStamped, a.listen_wrench, cb, qos)
    print(json.dumps({"listening": a.listen_wrench}), flush=True)
    end = time.monotonic() + a.seconds
    next_print = time.monotonic() + 0.5
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() >= next_print:
            # What it heard so far, twice a second: the test may stop it at any time.
            dump()
            print(json.dumps(seen), flush=True)
            next_print += 0.5
    print(json.dumps(seen), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
