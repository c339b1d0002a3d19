"""Helpers of the ROS tests: a small verifiable pair, a probe node that publishes inputs and records outputs, and
spinning with deadlines. Real rclpy and DDS throughout (no mocks)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Bool, Float32, Float32MultiArray

from dpcr_ros.geometry import invert_transform, make_transform, perturb_transform, random_rotation, transform_points
from dpcr_ros.ros.conversions import ns_to_stamp, pose_array_from_hypotheses
from dpcr_ros.ros.pointcloud2 import cloud_to_msg


@dataclass
class Pair:
    """A source / target pair with ground truth and hypotheses (index ``correct`` is the right one)."""

    source: np.ndarray
    target: np.ndarray
    transform_gt: np.ndarray
    hypotheses: np.ndarray
    correct: int


def room_pair(seed: int = 0, points_per_face: int = 400, correct: int = 2) -> Pair:
    """Three walls, a floor and a box (about 2000 points, 5 cm apart-ish) seen twice: target as is, source moved by
    the inverse of a ground truth of ~20 deg / 0.3 m. Hypotheses: wrong ones (30-60 deg / 0.5-1 m off) around the
    correct one at index ``correct``."""
    rng = np.random.default_rng(seed)
    faces = []
    uv = rng.uniform(0, 1, size=(5, points_per_face, 2))
    faces.append(np.c_[uv[0, :, 0] * 4, uv[0, :, 1] * 3, np.zeros(points_per_face)])  # floor 4 x 3 m
    faces.append(np.c_[uv[1, :, 0] * 4, np.zeros(points_per_face), uv[1, :, 1] * 2.5])  # wall y = 0
    faces.append(np.c_[np.zeros(points_per_face), uv[2, :, 0] * 3, uv[2, :, 1] * 2.5])  # wall x = 0
    faces.append(np.c_[1 + uv[3, :, 0] * 0.8, 1 + uv[3, :, 1] * 0.6, np.full(points_per_face, 0.9)])  # box top
    faces.append(np.c_[1 + uv[4, :, 0] * 0.8, np.full(points_per_face, 1.0), uv[4, :, 1] * 0.9])  # box side
    target = np.concatenate(faces) + rng.normal(scale=0.003, size=(5 * points_per_face, 3))
    transform_gt = make_transform(random_rotation(rng, 20.0), rng.uniform(-0.3, 0.3, size=3))
    kept = rng.permutation(len(target))[: int(0.8 * len(target))]
    source = transform_points(invert_transform(transform_gt), target[kept])
    wrong = [perturb_transform(transform_gt, rng.uniform(30, 60), rng.uniform(0.5, 1.0), rng) for _ in range(4)]
    hypotheses = np.stack(wrong[:correct] + [transform_gt] + wrong[correct:])
    return Pair(source, target, transform_gt, hypotheses, correct)


@dataclass
class Outputs:
    """Everything the probe heard from the node."""

    transforms: list[TransformStamped] = field(default_factory=list)
    confidences: list[float] = field(default_factory=list)
    accepted: list[bool] = field(default_factory=list)
    scores: list[list[float]] = field(default_factory=list)
    diagnostics: list = field(default_factory=list)  # DiagnosticStatus of the node
    merged: list[PointCloud2] = field(default_factory=list)
    selected_poses: list[PoseWithCovarianceStamped] = field(default_factory=list)
    accepted_poses: list[PoseWithCovarianceStamped] = field(default_factory=list)


class Probe(Node):
    """Publishes the node's inputs (reliable by default; sensor-data QoS subscribers accept both) and records its
    outputs."""

    def __init__(self, namespace: str = "", cloud_qos: QoSProfile | None = None, **kwargs):
        super().__init__("probe", namespace=namespace, **kwargs)
        qos = cloud_qos or QoSProfile(depth=10)
        self.pub_source = self.create_publisher(PointCloud2, "source_cloud", qos)
        self.pub_target = self.create_publisher(PointCloud2, "target_cloud", qos)
        self.pub_hypotheses = self.create_publisher(PoseArray, "hypotheses", qos)
        self.out = Outputs()
        self._node_fqn = (namespace.rstrip("/") if namespace.startswith("/") else "/" + namespace if namespace
                          else "") + "/verifier_node"
        reliable = QoSProfile(depth=50)
        self.create_subscription(TransformStamped, "selected_transform", lambda m: self.out.transforms.append(m),
                                 reliable)
        self.create_subscription(Float32, "confidence", lambda m: self.out.confidences.append(m.data), reliable)
        self.create_subscription(Bool, "accepted", lambda m: self.out.accepted.append(m.data), reliable)
        self.create_subscription(Float32MultiArray, "hypothesis_scores",
                                 lambda m: self.out.scores.append(list(m.data)), reliable)
        self.create_subscription(PointCloud2, "merged_cloud", lambda m: self.out.merged.append(m), reliable)
        self.create_subscription(PoseWithCovarianceStamped, "selected_pose",
                                 lambda m: self.out.selected_poses.append(m), reliable)
        self.create_subscription(PoseWithCovarianceStamped, "accepted_pose",
                                 lambda m: self.out.accepted_poses.append(m), reliable)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, reliable)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        # /diagnostics is shared by every node: keep only the statuses of the verifier in our namespace.
        self.out.diagnostics.extend(s for s in msg.status if s.hardware_id == self._node_fqn)

    def publish_pair(self, pair: Pair, stamp_ns: int, source_frame: str = "lidar", target_frame: str = "map",
                     hypotheses_frame: str | None = None, hypotheses: np.ndarray | None = None,
                     send=("source", "target", "hypotheses")) -> None:
        stamp = ns_to_stamp(stamp_ns)
        if "target" in send:
            self.pub_target.publish(cloud_to_msg(pair.target, target_frame, stamp))
        if "hypotheses" in send:
            poses = pair.hypotheses if hypotheses is None else hypotheses
            self.pub_hypotheses.publish(pose_array_from_hypotheses(
                poses, target_frame if hypotheses_frame is None else hypotheses_frame, stamp))
        if "source" in send:
            self.pub_source.publish(cloud_to_msg(pair.source, source_frame, stamp))

    def verification_statuses(self) -> list:
        return [s for s in self.out.diagnostics if s.name.endswith(": verification")]

    def periodic_statuses(self) -> list:
        return [s for s in self.out.diagnostics if s.name.endswith(": status")]

    def clear(self) -> None:
        self.out = Outputs()


def spin_until(executor, condition, timeout_s: float) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout_s`` passes; returns whether it held."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.05)
    return condition()


def first_answer(executor, probe, pair, first_stamp_ns: int, attempts: int = 3, timeout_s: float = 20.0):
    """Publish ``pair`` until the node answers, at most ``attempts`` times (stamps first_stamp_ns, +1 ns, ...).
    The inputs are best-effort (sensor data), and a node process that was only just discovered can miss the first
    messages on a loaded machine, as a SLAM stack's stream would lose a scan. Returns the answered stamp or None."""
    for k in range(attempts):
        before = len(probe.out.transforms)
        probe.publish_pair(pair, first_stamp_ns + k)
        if spin_until(executor, lambda: len(probe.out.transforms) > before, timeout_s):
            return first_stamp_ns + k
    return None


def wait_for_subscribers(executor, publishers, timeout_s: float = 10.0) -> bool:
    """Discovery: wait until each publisher sees at least one subscriber."""
    return spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in publishers), timeout_s)


def values(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def start_node_process(parameters: dict, extra_args: list[str] | None = None, env: dict | None = None,
                       executable: list[str] | None = None) -> subprocess.Popen:
    """verifier_node in a process of its own (``python -m dpcr_ros.ros.verifier_node`` unless ``executable``)."""
    command = list(executable or [sys.executable, "-m", "dpcr_ros.ros.verifier_node"]) + ["--ros-args"]
    for name, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        command += ["-p", f"{name}:={text}"]
    command += extra_args or []
    return subprocess.Popen(command, env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def stop_process(process: subprocess.Popen) -> str:
    """SIGINT, then kill after a grace period; returns the process output."""
    if process.poll() is None:
        process.send_signal(2)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.stdout.read() if process.stdout else ""
