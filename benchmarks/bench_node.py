"""verifier_node end to end on the sample bag, next to the library alone on the same pairs, in one run.

    python benchmarks/bench_node.py [--bag BAG] [--scorer decision|chamfer|...] [--repeats 3] [--in-process]
    python benchmarks/bench_node.py --pairs real_outdoor/held_out --preset outdoor --max-pairs 40 --no-svc \
        --repeats 1 [--model-path CHECKPOINT] [--bag-out BAG]

``--pairs``: a pair folder (evaluate --pairs layout) instead of a bag: every ``len / max-pairs``-th pair,
voxelised at the preset's voxel, with SC2's first 100 hypotheses, written as a bag (``--bag-out``, else a temporary
one) and played like the sample bag; the table ends with the median and 95th percentile of the latency.

Per pair: the library's time (pipeline.Verifier.verify on the decoded clouds and hypotheses, same configuration as
the node), and the node's latency from the input stamp to the arrival of selected_transform (inputs re-stamped with
the wall clock when published, node in a process of its own unless --in-process, so DDS transport and
serialisation are included), one pair at a time. Then throughput: all pairs published back to back, answers per
second. Prints markdown tables; not a test.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NAMESPACE = "dpcr_bench"


def _library_runner(bag_pairs, parameters):
    """A function pair index -> seconds of the library alone, with the configuration the node builds."""
    import rclpy
    from rclpy.parameter import Parameter

    from dpcr_ros import presets
    from dpcr_ros.pipeline import Verifier
    from dpcr_ros.ros.conversions import hypotheses_from_pose_array
    from dpcr_ros.ros.pointcloud2 import cloud_from_msg
    from dpcr_ros.ros.verifier_node import VerifierNode

    # Build the exact scorer / config / viewpoints the node would, without spinning it.
    context = rclpy.Context()
    rclpy.init(context=context)
    node = VerifierNode(context=context, namespace="bench_library",
                        parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
    if node._scorer is None:  # noqa: SLF001 - the benchmark compares like with like
        raise SystemExit(f"bench_node: {node._scorer_error}")  # noqa: SLF001
    # the thresholds as the node applies them per pair (its accept threshold, the early stop at it)
    config = presets.with_thresholds(node._config, node._scorer, node._accept_threshold(),  # noqa: SLF001
                                     float(node._param("score_threshold")))  # noqa: SLF001
    verifier = Verifier(config, node._scorer)  # noqa: SLF001
    viewpoints = (node._source_viewpoint, node._target_viewpoint)  # noqa: SLF001
    node.destroy_node()
    rclpy.try_shutdown(context=context)
    inputs = [(cloud_from_msg(p.source), cloud_from_msg(p.target), hypotheses_from_pose_array(p.hypotheses).hypotheses)
              for p in bag_pairs]

    def run(index: int) -> float:
        started = time.perf_counter()
        verifier.verify(*inputs[index], *viewpoints)
        return time.perf_counter() - started

    run(0)  # warm-up: first-call costs are not the library's per-pair time
    return run


class _Client:
    """Publishes re-stamped pairs and records when each selected_transform arrives."""

    def __init__(self, context):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, TransformStamped
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import PointCloud2

        from dpcr_ros.ros.conversions import parse_stamp, stamp_to_ns

        self.node = rclpy.create_node("bench_client", namespace=NAMESPACE, context=context)
        qos = QoSProfile(depth=50)
        self.pubs = {"source": self.node.create_publisher(PointCloud2, "source_cloud", qos),
                     "target": self.node.create_publisher(PointCloud2, "target_cloud", qos),
                     "hypotheses": self.node.create_publisher(PoseArray, "hypotheses", qos)}
        self.arrivals: dict[int, int] = {}
        self._lock = threading.Lock()

        def on_transform(msg):
            with self._lock:
                self.arrivals[stamp_to_ns(msg.header.stamp)] = time.time_ns()

        self.node.create_subscription(TransformStamped, "selected_transform", on_transform, qos)
        # The node's own pipeline time per pair (diagnostics latency_total_s): latency minus this is what the ROS
        # adapter and DDS add, independent of how busy the machine was while the pipeline ran.
        self.pipeline_s: dict[int, float] = {}
        hardware_id = f"/{NAMESPACE}/verifier_node"

        def on_diagnostics(msg):
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if status.hardware_id == hardware_id and "latency_total_s" in values:
                    with self._lock:
                        self.pipeline_s[parse_stamp(values["stamp"])] = float(values["latency_total_s"])

        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, qos)

    def publish(self, pair, stamp_ns: int) -> None:
        from dpcr_ros.ros.conversions import ns_to_stamp

        stamp = ns_to_stamp(stamp_ns)
        for key, msg in (("target", pair.target), ("hypotheses", pair.hypotheses), ("source", pair.source)):
            msg.header.stamp = stamp
            self.pubs[key].publish(msg)

    def wait_diagnostics(self, executor, stamp: int, timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        while stamp not in self.pipeline_s and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)

    def wait(self, executor, stamps, timeout_s: float) -> bool:
        """Spin until every stamp has its answer. Spinning only here (no spin thread) keeps this process's Python
        threads quiet while the library is timed: a spinning executor would compete with it for the GIL."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if all(s in self.arrivals for s in stamps):
                    return True
            executor.spin_once(timeout_sec=0.005)
        return False


def _measure(bag_pairs, parameters, repeats: int, in_process: bool, timeout_s: float):
    """(library s per pair, node latency s per pair, node throughput pairs/s, all answered). The library and the
    node alternate pair by pair, so that a change in machine load hits both alike."""
    library_run = _library_runner(bag_pairs, parameters)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from dpcr_ros.ros.demo import stop_node_process

    context = rclpy.Context()
    rclpy.init(context=context)
    client = _Client(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client.node)
    process, node = None, None
    # Queues large enough for the back-to-back burst, so that no pair is dropped.
    burst = len(bag_pairs) * repeats + 2
    parameters = {**parameters, "sync.queue_size": burst, "pending_queue_size": min(burst, 100)}
    # ... and inputs subscribed reliable and deep enough for it (sensor-data QoS keeps 5 and may drop under a burst).
    for topic in ("source_cloud", "target_cloud", "hypotheses"):
        parameters[f"qos_overrides./{NAMESPACE}/{topic}.subscription.reliability"] = "reliable"
        parameters[f"qos_overrides./{NAMESPACE}/{topic}.subscription.depth"] = burst
    if in_process:
        from dpcr_ros.ros.verifier_node import VerifierNode

        node = VerifierNode(context=context, namespace=NAMESPACE,
                            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
        executor.add_node(node)
    else:
        command = [sys.executable, "-m", "dpcr_ros.ros.verifier_node", "--ros-args", "-r", f"__ns:=/{NAMESPACE}",
                   "--log-level", "warn"]
        for key, value in parameters.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            command += ["-p", f"{key}:={text}"]
        process = subprocess.Popen(command)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in client.pubs.values()):
            executor.spin_once(timeout_sec=0.05)
        warm_up = time.time_ns()
        client.publish(bag_pairs[0], warm_up)
        client.wait(executor, [warm_up], timeout_s)
        latencies = [[] for _ in bag_pairs]
        library = [[] for _ in bag_pairs]
        inside = [[] for _ in bag_pairs]
        for _ in range(repeats):  # one pair at a time: latency without queueing
            for index, pair in enumerate(bag_pairs):
                library[index].append(library_run(index))
                stamp = time.time_ns()
                client.publish(pair, stamp)
                if not client.wait(executor, [stamp], timeout_s):
                    raise SystemExit(f"bench_node: no selected_transform for pair {index} within {timeout_s} s "
                                     "(the node refused it? see its log)")
                latencies[index].append((client.arrivals[stamp] - stamp) / 1e9)
                client.wait_diagnostics(executor, stamp)
                inside[index].append(client.pipeline_s.get(stamp, float("nan")))
        # Back to back: throughput with the worker always busy. A burst longer than the sensor-data QoS depth (5)
        # can lose inputs while the worker holds the GIL, so a pair may go unanswered: stop waiting once no answer
        # has come for a while, and report how many were answered.
        stamps = []
        started = time.time_ns()
        for index, pair in enumerate(bag_pairs * repeats):
            stamp = time.time_ns()
            stamps.append(stamp)
            client.publish(pair, stamp)
            executor.spin_once(timeout_sec=0.001)
        quiet_s = 5.0 + 3.0 * max(max(v) for v in latencies)
        answered_count = 0
        while True:
            client.wait(executor, stamps, quiet_s)
            now_answered = sum(s in client.arrivals for s in stamps)
            if now_answered == len(stamps) or now_answered == answered_count:
                break
            answered_count = now_answered
        answered = sum(s in client.arrivals for s in stamps)
        elapsed_s = (max(client.arrivals.get(s, started) for s in stamps) - started) / 1e9
        throughput = answered / elapsed_s if elapsed_s > 0 else float("nan")
        return ([statistics.median(v) for v in library], [statistics.median(v) for v in latencies],
                [statistics.median(v) for v in inside], throughput, (answered, len(stamps)))
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        client.node.destroy_node()
        stop_node_process(process)
        rclpy.try_shutdown(context=context)


def main() -> None:
    from dpcr_ros.checkpoint import default_model_path
    from dpcr_ros.ros import bag_tools
    from dpcr_ros.ros.demo import _node_parameters, default_sample_bag

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, default=None)
    parser.add_argument("--scorer", default=None, help="default: decision if the shipped model exists, else chamfer")
    parser.add_argument("--model-path", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--in-process", action="store_true")
    parser.add_argument("--no-svc", action="store_true")
    parser.add_argument("--timeout", type=float, default=300.0)
    parser.add_argument("--pairs", type=Path, help="a pair folder to play instead of a bag")
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor", help="of --pairs")
    parser.add_argument("--max-pairs", type=int, default=40, help="of --pairs")
    parser.add_argument("--bag-out", type=Path, help="where --pairs' bag is written (default: a temporary folder)")
    args = parser.parse_args()
    if args.pairs is not None:
        args.bag = pairs_bag(args.pairs, args.preset, args.max_pairs, args.bag_out)
    bag = args.bag or default_sample_bag()
    if bag is None:
        raise SystemExit("bench_node: no sample bag in dpcr_ros/samples/; pass --bag (bag_tools.make_sample_bag)")
    scorer = args.scorer or ("decision" if (args.model_path or default_model_path()).is_file() else "chamfer")
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(100, 199)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    bag_pairs = [p for p in bag_tools.read_pairs(bag) if p.hypotheses is not None]
    info = bag_tools.read_info(bag)
    options = argparse.Namespace(scorer=scorer, model_path=args.model_path, fallback_scorer="",
                                 accept_threshold=0.0, no_svc=args.no_svc)  # 0: the model's own
    parameters = _node_parameters(options, info, len(bag_pairs))
    parameters.pop("use_sim_time")  # wall-clock stamps here
    library, latencies, inside, throughput, answered = _measure(bag_pairs, parameters, args.repeats, args.in_process,
                                                        args.timeout)
    where = "in-process" if args.in_process else "separate process"
    names = {p["stamp_ns"]: p["name"] for p in (info or {}).get("pairs", [])}
    print(f"bag {bag}, scorer {scorer}, node {where}, median of {args.repeats}, {os.cpu_count()} CPU cores\n")
    print("| pair | source / target points | hypotheses | library alone s | node: stamp -> selected_transform s |"
          " node: pipeline inside s | node: adapter + DDS s |")
    print("|---|---|---|---|---|---|---|")
    for pair, lib_s, node_s, inside_s in zip(bag_pairs, library, latencies, inside):
        points = f"{pair.source.width * pair.source.height} / {pair.target.width * pair.target.height}"
        print(f"| {names.get(pair.stamp_ns, pair.stamp_ns)} | {points} | {len(pair.hypotheses.poses)} | "
              f"{lib_s:.3f} | {node_s:.3f} | {inside_s:.3f} | {node_s - inside_s:.3f} |")
    print(f"\nlatency per pair, stamp -> selected_transform: median {np.percentile(latencies, 50):.3f} s, "
          f"95th percentile {np.percentile(latencies, 95):.3f} s, largest {np.max(latencies):.3f} s "
          f"({len(latencies)} pairs); library alone: median {np.percentile(library, 50):.3f} s, "
          f"95th percentile {np.percentile(library, 95):.3f} s")
    print(f"\nthroughput, {answered[1]} pairs published back to back: node {throughput:.2f} pairs/s "
          f"({answered[0]} of {answered[1]} answered); library alone {1.0 / np.mean(library):.2f} pairs/s")


def pairs_bag(folder: Path, preset: str, max_pairs: int, out: Path | None) -> Path:
    """A bag of every ``len / max_pairs``-th pair of ``folder`` with SC2's first 100 hypotheses (bag_tools)."""
    import tempfile

    from dpcr_ros.evaluate.pairs import load_pair_list
    from dpcr_ros import presets
    from dpcr_ros.ros import bag_tools

    pairs = load_pair_list(folder)
    pairs = pairs[:: max(1, len(pairs) // max_pairs)][:max_pairs]
    voxel = presets.verifier_config(preset).features.voxel_m
    out = out or Path(tempfile.mkdtemp(prefix="bench_node_")) / folder.name
    return bag_tools.write_sample_bag(out, pairs, voxel_m=voxel, max_hypotheses=100, preset=preset, overwrite=True)


if __name__ == "__main__":
    main()
