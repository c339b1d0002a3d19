"""Shared by bench_soak.py and bench_shutdown.py: a verifier_node process, a sender / listener beside it, and the
bundled sample bag's pairs as inputs. Not a benchmark by itself."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def start_node(namespace: str, parameters: dict, lifecycle: bool = False) -> tuple[subprocess.Popen, list[str]]:
    """verifier_node (or verifier_lifecycle_node) in a process of its own; its output lines collect in the list."""
    module = "dpcr_ros.ros.verifier_lifecycle_node" if lifecycle else "dpcr_ros.ros.verifier_node"
    command = [sys.executable, "-m", module, "--ros-args", "-r", f"__ns:=/{namespace}"]
    for key, value in parameters.items():
        command += ["-p", f"{key}:={str(value).lower() if isinstance(value, bool) else value}"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True).start()
    return process, lines


def sender(name: str, namespace: str):
    """(context, node, executor, [source, target, hypotheses publishers]) of a sender beside the node."""
    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, namespace=namespace, context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    qos = QoSProfile(depth=10)
    publishers = [node.create_publisher(PointCloud2, "source_cloud", qos),
                  node.create_publisher(PointCloud2, "target_cloud", qos),
                  node.create_publisher(PoseArray, "hypotheses", qos)]
    return context, node, executor, publishers


def resident_mib(pid: int) -> float:
    """VmRSS of a process in MiB (NaN once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def sample_pairs(max_points: int | None = None, max_hypotheses: int | None = None):
    """(source msg, target msg, hypotheses msg) of the bundled sample bag's pairs, optionally made smaller: clouds
    randomly thinned to ``max_points``, the first ``max_hypotheses`` hypotheses."""
    from dpcr_ros.ros.bag_tools import read_pairs
    from dpcr_ros.ros.demo import default_sample_bag
    from dpcr_ros.ros.pointcloud2 import cloud_from_msg, cloud_to_msg

    rng = np.random.default_rng(0)
    out = []
    for pair in read_pairs(default_sample_bag()):
        source, target, hypotheses = pair.source, pair.target, pair.hypotheses
        if max_points:
            clouds = []
            for msg in (source, target):
                points = cloud_from_msg(msg)
                keep = rng.permutation(len(points))[:max_points]
                clouds.append(cloud_to_msg(points[keep], msg.header.frame_id))
            source, target = clouds
        if max_hypotheses:
            hypotheses.poses = hypotheses.poses[:max_hypotheses]
        out.append((source, target, hypotheses, pair.transform_gt))
    return out


def stop(process: subprocess.Popen, timeout_s: float = 20.0) -> int:
    if process.poll() is None:
        process.send_signal(2)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def environment() -> None:
    """DDS on loopback in a domain of its own (ROS.md), unless the caller chose one."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + (os.getpid() % 100)))


def wait(condition, timeout_s: float, spin) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        spin()
    return True
