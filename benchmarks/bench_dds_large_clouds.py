"""How many best-effort PointCloud2 samples of a given size cross from one process to another, with Fast DDS's
default transports and with config/fastdds_large_clouds.xml. Prints a table; not a test.

    python benchmarks/bench_dds_large_clouds.py [--sizes-kib 400 600 1200 2400] [--count 10]

Each row: a receiver process (sensor-data QoS, as verifier_node subscribes) and a sender process (best effort, as
drivers publish) in a random ROS domain on loopback; the sender publishes ``count`` clouds 0.1 s apart.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds_large_clouds.xml"


def _receive(seconds: float) -> None:
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    rclpy.init()
    node = rclpy.create_node("bench_receiver")
    sizes = []
    node.create_subscription(PointCloud2, "cloud", lambda m: sizes.append(len(m.data)), qos_profile_sensor_data)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"received": len(sizes)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def _send(size_kib: int, count: int) -> None:
    import numpy as np
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from dpcr_ros.ros.pointcloud2 import cloud_to_msg

    rclpy.init()
    node = rclpy.create_node("bench_sender")
    publisher = node.create_publisher(PointCloud2, "cloud", qos_profile_sensor_data)
    points = np.random.default_rng(0).uniform(-10, 10, size=(size_kib * 1024 // 12, 3))
    msg = cloud_to_msg(points, "lidar")
    deadline = time.monotonic() + 10
    while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    for _ in range(count):
        publisher.publish(msg)
        time.sleep(0.1)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


def _row(size_kib: int, count: int, profile: bool) -> int:
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(100, 199)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    receiver = subprocess.Popen([sys.executable, __file__, "--role", "receive", "--seconds", str(6 + 0.1 * count)],
                                env=env, stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    subprocess.run([sys.executable, __file__, "--role", "send", "--size-kib", str(size_kib), "--count", str(count)],
                   env=env, check=True)
    output, _ = receiver.communicate(timeout=60)
    return json.loads(output.strip().splitlines()[-1])["received"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("table", "receive", "send"), default="table")
    parser.add_argument("--sizes-kib", type=int, nargs="+", default=[400, 600, 1200, 2400])
    parser.add_argument("--size-kib", type=int, default=600)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args()
    if args.role == "receive":
        return _receive(args.seconds)
    if args.role == "send":
        return _send(args.size_kib, args.count)
    print(f"best-effort PointCloud2 between two processes, {args.count} sent per row (received / sent)")
    print(f"| cloud size | default Fast DDS | with {PROFILE.name} |")
    print("|---|---|---|")
    for size in args.sizes_kib:
        default = _row(size, args.count, profile=False)
        shipped = _row(size, args.count, profile=True)
        print(f"| {size} KiB | {default} / {args.count} | {shipped} / {args.count} |", flush=True)


if __name__ == "__main__":
    main()
