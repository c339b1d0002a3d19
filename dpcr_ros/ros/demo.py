"""``demo``: a sample bag through verifier_node with the shipped decision model, as a table.

Plays the bag (bag_tools.BagPlayer, with /clock) into a verifier_node (in this process, or with ``--subprocess`` a
process of its own) that follows the bag's clock, collects its answers by stamp from /diagnostics and
selected_transform, and prints per pair the selected hypothesis, its confidence, whether it was accepted, and its
RE / TE against the ground truth stored in the bag, judged by the preset's criterion (indoor: 15 deg / 30 cm;
outdoor: KITTI's 5 deg / 60 cm). The node's preset is the bag's (``sample_info``), or outdoor with ``--outdoor``.

    demo                          # the bundled indoor sample (RGB-D), the shipped indoor model
    demo --outdoor                # the bundled LiDAR loop-closure sample, the shipped outdoor model
    demo --scorer chamfer         # the same with a rule-based baseline
    demo --bag my_bag --no-svc
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dpcr_ros import presets
from dpcr_ros.geometry import transform_errors
from dpcr_ros.metrics import RegistrationCriterion
from dpcr_ros.ros.conversions import hypotheses_from_pose_array

NAMESPACE = "dpcr_demo"
PRESETS = ("indoor", "outdoor")


def default_sample_bag(preset: str = "indoor") -> Path | None:
    """The sample bag of ``preset`` shipped in dpcr_ros/samples/ (sample_indoor, sample_outdoor), or None."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    bag = Path(__file__).resolve().parents[1] / "samples" / f"sample_{preset}"
    return bag if (bag / "metadata.yaml").is_file() else None


def bag_preset(info: dict | None, outdoor: bool = False) -> str:
    """The node preset for a bag: outdoor when asked, else the one its ``sample_info`` records (indoor without)."""
    if outdoor:
        return "outdoor"
    preset = (info or {}).get("preset", "indoor")
    if preset not in PRESETS:
        raise SystemExit(f"demo: the bag's sample_info names an unknown preset {preset!r} (use one of {PRESETS})")
    return preset


def _criterion(info: dict | None, preset: str) -> RegistrationCriterion:
    """The bag's own criterion when its sample_info records one, else the preset's."""
    stored = (info or {}).get("criterion")
    if stored:
        return RegistrationCriterion(float(stored["max_re_deg"]), float(stored["max_te_m"]))
    return presets.criterion(preset)


def _node_parameters(args, info: dict | None, pair_count: int) -> dict:
    parameters = {"scorer": args.scorer, "use_sim_time": True, "sync.queue_size": max(5, pair_count),
                  "pending_queue_size": max(2, pair_count), "accept_threshold": args.accept_threshold,
                  "preset": bag_preset(info, getattr(args, "outdoor", False))}
    if args.model_path:
        parameters["model_path"] = str(args.model_path)
    if args.fallback_scorer:
        parameters["fallback_scorer"] = args.fallback_scorer
    if info is not None:
        parameters["voxel_size"] = float(info.get("voxel_m", 0.0))
        first = (info.get("pairs") or [{}])[0]
        for side in ("source", "target"):
            viewpoint = first.get(f"{side}_viewpoint")
            if viewpoint and not args.no_svc:
                for key, value in viewpoint.items():
                    parameters[f"svc.{side}.{key}"] = value
    return parameters


class _Collector:
    """Answers of the node keyed by stamp: verification statuses and selected transforms."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from rclpy.qos import QoSProfile

        from dpcr_ros.ros.conversions import parse_stamp, stamp_to_ns, transform_from_msg

        self.statuses: dict[int, tuple[int, str, dict]] = {}
        self.transforms: dict[int, np.ndarray] = {}
        self.received_wall: dict[int, float] = {}
        self._lock = threading.Lock()
        hardware_id = f"/{NAMESPACE}/verifier_node"

        def on_diagnostics(msg):
            for status in msg.status:
                if status.hardware_id == hardware_id and status.name.endswith(": verification"):
                    values = {kv.key: kv.value for kv in status.values}
                    stamp = parse_stamp(values["stamp"])
                    with self._lock:
                        self.statuses[stamp] = (ord(status.level), status.message, values)

        def on_transform(msg):
            with self._lock:
                stamp = stamp_to_ns(msg.header.stamp)
                self.transforms[stamp] = transform_from_msg(msg)
                self.received_wall[stamp] = time.monotonic()

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, QoSProfile(depth=100))
        node.create_subscription(TransformStamped, f"/{NAMESPACE}/selected_transform", on_transform,
                                 QoSProfile(depth=100))


def _table(bag_pairs, info, collector, criterion: RegistrationCriterion) -> tuple[list[dict], str]:
    names = {p["stamp_ns"]: p for p in (info or {}).get("pairs", [])}
    rows = []
    for pair in bag_pairs:
        meta = names.get(pair.stamp_ns, {})
        level, message, values = collector.statuses.get(pair.stamp_ns, (None, "no answer", {}))
        transform = collector.transforms.get(pair.stamp_ns)
        row = {"stamp_s": pair.stamp_ns / 1e9, "name": meta.get("name", ""), "overlap": meta.get("overlap"),
               "hypotheses": values.get("count_hypotheses", ""), "after_svc": values.get("count_after_svc", ""),
               "selected": values.get("selected_index", ""), "confidence": values.get("best_score", ""),
               "accepted": values.get("accepted", ""), "latency_s": values.get("latency_total_s", ""),
               "re_deg": None, "te_m": None, "correct": None, "correct_in_list": None, "decision": "",
               "criterion": criterion.describe(), "message": message}
        if pair.transform_gt is not None and pair.hypotheses is not None and len(pair.hypotheses.poses):
            stack = hypotheses_from_pose_array(pair.hypotheses).hypotheses
            valid = np.all(np.isfinite(stack), axis=(1, 2))
            all_re, all_te = transform_errors(stack[valid], pair.transform_gt)
            row["correct_in_list"] = int(np.sum(criterion.is_correct(all_re, all_te)))
        if transform is not None and pair.transform_gt is not None:
            re_deg, te_m = transform_errors(transform, pair.transform_gt)
            row.update(re_deg=float(re_deg), te_m=float(te_m), correct=bool(criterion.is_correct(re_deg, te_m)))
            # What a loop-closure stack cares about: was the accept / reject decision right?
            accepted = row["accepted"] == "True"
            row["decision"] = ("true accept" if accepted and row["correct"] else "FALSE ACCEPT" if accepted else
                               "false reject" if row["correct"] else "true reject")
        rows.append(row)
    header = ("| pair | overlap | hypotheses (correct) | after SVC | selected | confidence | accepted | RE deg | "
              "TE cm | decision | verify s |")
    lines = [f"Correct = {criterion.describe()}", "", header, "|" + "---|" * (header.count("|") - 1)]
    for row in rows:
        overlap = "" if row["overlap"] is None else f"{row['overlap']:.2f}"
        errors = ("-", "-", "-") if row["re_deg"] is None else (
            f"{row['re_deg']:.2f}", f"{100 * row['te_m']:.1f}", row["decision"])
        hypotheses = row["hypotheses"] if row["correct_in_list"] is None else \
            f"{row['hypotheses']} ({row['correct_in_list']})"
        confidence = row["confidence"]
        try:
            confidence = f"{float(confidence):.3f}"
        except ValueError:
            pass
        latency = row["latency_s"]
        try:
            latency = f"{float(latency):.2f}"
        except ValueError:
            pass
        lines.append(f"| {row['name'] or row['stamp_s']} | {overlap} | {hypotheses} | {row['after_svc']} | "
                     f"{row['selected']} | {confidence} | {row['accepted']} | {errors[0]} | {errors[1]} | "
                     f"{errors[2]} | {latency} |")
    return rows, "\n".join(lines)


def run_demo(args) -> tuple[list[dict], str, list[str]]:
    """Play the bag through a node; returns (rows, table text, problems reported by the node). Each row carries
    the criterion it was judged by (``criterion``: the bag's, else its preset's)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from dpcr_ros.ros import bag_tools

    bag_pairs = bag_tools.read_pairs(args.bag)
    if not bag_pairs:
        raise SystemExit(f"demo: {args.bag} holds no source/target pairs")
    info = bag_tools.read_info(args.bag)
    parameters = _node_parameters(args, info, len(bag_pairs))
    criterion = _criterion(info, parameters["preset"])
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = rclpy.Context()
    rclpy.init(context=context)
    process, node = None, None
    try:
        helper = rclpy.create_node("dpcr_demo_player", context=context)
        collector = _Collector(helper)
        executor = MultiThreadedExecutor(num_threads=2, context=context)
        executor.add_node(helper)
        if args.subprocess:
            command = [sys.executable, "-m", "dpcr_ros.ros.verifier_node", "--ros-args", "-r", f"__ns:=/{NAMESPACE}"]
            for key, value in parameters.items():
                text = str(value).lower() if isinstance(value, bool) else json.dumps(value) if isinstance(
                    value, list) else str(value)
                command += ["-p", f"{key}:={text}"]
            process = subprocess.Popen(command)
        else:
            from dpcr_ros.ros.verifier_node import VerifierNode

            node = VerifierNode(context=context, namespace=NAMESPACE,
                                parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
            executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        player = bag_tools.BagPlayer(helper, args.bag, rate=args.rate, namespace=NAMESPACE,
                                     wait_for_subscribers_s=args.timeout)
        if not player.wait_for_subscribers():
            raise SystemExit("demo: verifier_node did not subscribe within the timeout")
        player.play()
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline and len(collector.statuses) < len(bag_pairs):
            time.sleep(0.1)
        player.close()
        problems = sorted({message for level, message, _ in collector.statuses.values() if level == 2})
        rows, table = _table(bag_pairs, info, collector, criterion)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        helper.destroy_node()
        return rows, table, problems
    finally:
        stop_node_process(process)
        rclpy.try_shutdown(context=context)


def stop_node_process(process: subprocess.Popen | None, timeout_s: float = 10.0) -> None:
    """Stop a verifier_node subprocess: SIGINT (rclpy shuts down cleanly), then kill after ``timeout_s``."""
    if process is None:
        return
    process.send_signal(2)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()


def main(argv: list[str] | None = None) -> int:
    """Console script ``demo``."""
    from dpcr_ros.presets import SCORERS, UNCALIBRATED_ACCEPT_THRESHOLD

    parser = argparse.ArgumentParser(prog="demo", description="Play the sample bag through verifier_node and print "
                                     "the selected transforms, confidences and their error against ground truth.")
    parser.add_argument("--bag", type=Path, default=None,
                        help="bag folder (default: the bundled sample bag of the preset); its sample_info's preset "
                             "configures the node")
    parser.add_argument("--outdoor", action="store_true",
                        help="the LiDAR loop-closure sample (sample_outdoor) with the node's outdoor preset and "
                             "model; with --bag: force the outdoor preset; with --make-sample: make an outdoor one")
    parser.add_argument("--scorer", default="decision", choices=SCORERS)
    parser.add_argument("--model-path", type=Path, default=None,
                        help="decision model (default: the shipped one of the preset)")
    parser.add_argument("--fallback-scorer", default="", help="baseline to use if the model cannot be loaded")
    parser.add_argument("--accept-threshold", type=float, default=0.0,
                        help="accept when the selected score >= this; 0 = the scorer's own (the checkpoint's, the "
                             f"stack's gate, else {UNCALIBRATED_ACCEPT_THRESHOLD})")
    parser.add_argument("--no-svc", action="store_true", help="ignore the viewpoints stored in the bag")
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed (0 = as fast as possible)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for all answers")
    parser.add_argument("--subprocess", action="store_true", help="run verifier_node as a separate process")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    parser.add_argument("--make-sample", type=Path, default=None, metavar="BAG",
                        help="write a fresh sample bag from the simulator to BAG first (minutes) and play it "
                             "(outdoor with --outdoor)")
    args = parser.parse_args(argv)
    preset = "outdoor" if args.outdoor else "indoor"
    if args.make_sample is not None:
        from dpcr_ros.ros.bag_tools import make_sample_bag

        print(f"demo: writing an {preset} sample bag to {args.make_sample} (FPFH + SC2 on simulated pairs) ...",
              flush=True)
        args.bag = make_sample_bag(args.make_sample, kind=preset)
    if args.bag is None:
        args.bag = default_sample_bag(preset)
        if args.bag is None:
            print(f"demo: no sample_{preset} bag in dpcr_ros/samples/; pass --bag BAG or --make-sample BAG",
                  file=sys.stderr)
            return 2
    if not (Path(args.bag) / "metadata.yaml").is_file():
        print(f"demo: {args.bag} is not a rosbag2 bag folder (no metadata.yaml)", file=sys.stderr)
        return 2
    from dpcr_ros.ros.bag_tools import read_info

    preset = bag_preset(read_info(args.bag), args.outdoor)
    if args.scorer == "decision" and args.model_path is None and not args.fallback_scorer:
        from dpcr_ros.checkpoint import default_model_path

        if not default_model_path(preset).is_file():  # say so now rather than after the node's start-up
            print(f"demo: the shipped {preset} model {default_model_path(preset)} is not installed; pass "
                  "--model-path MODEL.pt or a baseline --scorer", file=sys.stderr)
            return 2
    if "ROS_DOMAIN_ID" not in os.environ:  # keep the demo's traffic apart from anything else on the machine
        os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
    print(f"demo: {args.bag} through verifier_node (preset {preset}, scorer {args.scorer}"
          f"{', ' + str(args.model_path) if args.model_path else ''})", flush=True)
    rows, table, problems = run_demo(args)
    print(table)
    answered = [r for r in rows if r["re_deg"] is not None]
    accepted = [r for r in answered if r["accepted"] == "True"]
    right = sum(r["decision"] in ("true accept", "true reject") for r in answered)
    print(f"\n{len(answered)} of {len(rows)} pairs answered; {len(accepted)} accepted, of which "
          f"{sum(r['correct'] for r in accepted)} correct; {sum(r['correct'] for r in answered)} selected transforms "
          f"correct; {right} of {len(answered)} accept / reject decisions right. Correct = "
          f"{rows[0]['criterion'] if rows else ''} (preset {preset}); 'hypotheses (correct)' counts the correct ones "
          "in the list.")
    for problem in problems:
        print(f"node error: {problem}", file=sys.stderr)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0 if answered and not problems else 1


if __name__ == "__main__":
    sys.exit(main())
