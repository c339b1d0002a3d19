"""A loop-closure back end's side of verifier_node: publish one candidate set, wait for the verdict of its stamp.

    python examples/loop_closure_client.py [--namespace NS] [--timeout 30]    # a verifier_node must be running

With no bag given, it sends the pairs of the bundled sample bag (dpcr_ros/samples/sample_indoor) one at a time,
each with a fresh stamp, the way a SLAM back end sends each loop candidate, and prints what it would do with each
verdict. What it relies on (docs/ROS_INTERFACE.md):

- every pair gets exactly one ``verifier_node: verification`` status on /diagnostics whose ``stamp`` value is the
  pair's stamp: accepted, rejected, or refused (bad input, worker busy, ...);
- an accepted pair also gets an ``accepted_pose`` (geometry_msgs/PoseWithCovarianceStamped, header = the pair's
  stamp and the target frame): the relative pose and its covariance, ready to become a loop factor.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2

from dpcr_ros.ros.conversions import format_stamp, ns_to_stamp, stamp_to_ns, transform_from_pose


@dataclass
class LoopClosureVerdict:
    """What the back end learns about one candidate: the decision, and for an accepted one the factor to add."""

    accepted: bool
    score: float  # the verdict's confidence (NaN when the pair was refused)
    reason: str  # why it was rejected or refused ("" when accepted)
    transform: np.ndarray | None = None  # 4 x 4, source -> target (accepted only)
    covariance: np.ndarray | None = None  # 6 x 6 (x, y, z, rot x, rot y, rot z), m^2 / rad^2 (accepted only)


class LoopClosureClient(Node):
    """Publishes candidate sets to a verifier_node (in ``namespace``) and collects the verdicts by stamp."""

    def __init__(self, namespace: str = "", node_name: str = "loop_closure_client", **kwargs):
        super().__init__(node_name, namespace=namespace, **kwargs)
        reliable = QoSProfile(depth=10)
        self.pub_source = self.create_publisher(PointCloud2, "source_cloud", reliable)
        self.pub_target = self.create_publisher(PointCloud2, "target_cloud", reliable)
        self.pub_hypotheses = self.create_publisher(PoseArray, "hypotheses", reliable)
        self._statuses: dict[str, dict[str, str]] = {}  # stamp text -> verification status values
        self._poses: dict[int, PoseWithCovarianceStamped] = {}
        self._verifier = (f"/{namespace.strip('/')}" if namespace.strip("/") else "") + "/verifier_node"
        self.create_subscription(PoseWithCovarianceStamped, "accepted_pose",
                                 lambda msg: self._poses.__setitem__(stamp_to_ns(msg.header.stamp), msg),
                                 QoSProfile(depth=50))
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, QoSProfile(depth=50))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.hardware_id == self._verifier and status.name.endswith(": verification"):
                values = {kv.key: kv.value for kv in status.values}
                self._statuses[values.get("stamp", "")] = values

    def wait_for_verifier(self, executor, timeout_s: float = 30.0) -> bool:
        """Discovery: True once the verifier subscribes to all three inputs."""
        publishers = (self.pub_source, self.pub_target, self.pub_hypotheses)
        return _spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in publishers), timeout_s)

    def request(self, source: PointCloud2, target: PointCloud2, hypotheses: PoseArray, stamp_ns: int) -> None:
        """Send one candidate set; all three messages get ``stamp_ns`` (that is how the node pairs them)."""
        stamp = ns_to_stamp(stamp_ns)
        for msg in (source, target, hypotheses):
            msg.header.stamp = stamp
        self.pub_target.publish(target)
        self.pub_hypotheses.publish(hypotheses)
        self.pub_source.publish(source)

    def wait_for_verdict(self, executor, stamp_ns: int, timeout_s: float) -> LoopClosureVerdict | None:
        """The verdict of the pair with ``stamp_ns``, or None when none came within ``timeout_s`` (node down, or
        the inputs never paired)."""
        key = format_stamp(stamp_ns)

        def decided() -> bool:
            status = self._statuses.get(key)
            # an accepted pair's pose travels on another topic: wait for it too
            return status is not None and (status.get("accepted") != "True" or stamp_ns in self._poses)

        if not _spin_until(executor, decided, timeout_s):
            return None
        status = self._statuses.pop(key)
        score = float(status.get("best_score", "nan"))
        if status.get("accepted") != "True":
            return LoopClosureVerdict(False, score, status.get("rejection_reason", ""))
        pose = self._poses.pop(stamp_ns)
        return LoopClosureVerdict(True, score, "", transform_from_pose(pose.pose.pose),
                                  np.asarray(pose.pose.covariance, dtype=np.float64).reshape(6, 6))


def _spin_until(executor, condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        executor.spin_once(timeout_sec=0.05)
    return True


def main(argv: list[str] | None = None) -> int:
    from dpcr_ros.ros.bag_tools import read_pairs
    from dpcr_ros.ros.demo import default_sample_bag

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", default=None, help="bag of pairs (default: the bundled sample bag)")
    parser.add_argument("--namespace", default="", help="namespace of the verifier_node")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each verdict")
    args = parser.parse_args(argv)

    rclpy.init()
    client = LoopClosureClient(namespace=args.namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(client)
    try:
        if not client.wait_for_verifier(executor, args.timeout):
            print(f"no verifier_node subscribed within {args.timeout} s", file=sys.stderr)
            return 1
        for pair in read_pairs(args.bag or default_sample_bag()):
            stamp_ns = time.time_ns()
            client.request(pair.source, pair.target, pair.hypotheses, stamp_ns)
            verdict = client.wait_for_verdict(executor, stamp_ns, args.timeout)
            if verdict is None:
                print(f"{format_stamp(stamp_ns)}: no verdict within {args.timeout} s; candidate dropped")
            elif verdict.accepted:
                sigma_t = np.sqrt(np.diag(verdict.covariance)[:3]).max()
                print(f"{format_stamp(stamp_ns)}: accepted (score {verdict.score:.3f}); add a loop factor, "
                      f"translation {np.round(verdict.transform[:3, 3], 3).tolist()} m, sigma {sigma_t:.3f} m")
            else:
                print(f"{format_stamp(stamp_ns)}: rejected (score {verdict.score:.3f}): {verdict.reason}")
        return 0
    finally:
        executor.shutdown()
        client.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
