"""A probe in a process of its own: publishes room pairs to a verifier_node and prints, as one JSON line, what came
back. Used by the tests that need both DDS participants outside pytest (large clouds with a Fast DDS profile,
colcon-installed node).

    python test/probe_process.py --namespace ns --points-per-face 26000 --pairs 3 --best-effort
"""

import argparse
import json
import sys
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ros_support import Probe, first_answer, room_pair, spin_until, wait_for_subscribers  # noqa: E402

from dpcr_ros.geometry import transform_errors  # noqa: E402
from dpcr_ros.ros.conversions import transform_from_msg  # noqa: E402
from dpcr_ros.ros.pointcloud2 import cloud_to_msg  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--namespace", default="")
    parser.add_argument("--points-per-face", type=int, default=400)
    parser.add_argument("--pairs", type=int, default=1)
    parser.add_argument("--best-effort", action="store_true")
    parser.add_argument("--timeout", type=float, default=30.0)
    args = parser.parse_args()
    rclpy.init()
    probe = Probe(namespace=args.namespace, cloud_qos=qos_profile_sensor_data if args.best_effort else None)
    executor = SingleThreadedExecutor()
    executor.add_node(probe)
    pair = room_pair(seed=1, points_per_face=args.points_per_face)
    result = {"discovered": wait_for_subscribers(executor, [probe.pub_source, probe.pub_target, probe.pub_hypotheses],
                                                 args.timeout),
              "source_bytes": len(cloud_to_msg(pair.source, "lidar").data),
              "target_bytes": len(cloud_to_msg(pair.target, "map").data), "answered": 0, "errors": []}
    if result["discovered"]:  # a first pair until answered: best-effort samples sent right after discovery can
        # be lost on a loaded machine; the counted pairs below are the ones the transport must all get through
        result["warm_up_answered"] = first_answer(executor, probe, pair, 500_000_000) is not None
    for k in range(args.pairs):
        before = len(probe.out.transforms)
        probe.publish_pair(pair, (k + 1) * 1_000_000_000)
        if spin_until(executor, lambda: len(probe.out.transforms) > before, args.timeout / args.pairs):
            result["answered"] += 1
            re_deg, te_m = transform_errors(transform_from_msg(probe.out.transforms[-1]), pair.transform_gt)
            result["errors"].append([float(re_deg), float(te_m)])
    print(json.dumps(result), flush=True)
    executor.shutdown()
    probe.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
