"""How long verifier_node takes to exit on SIGINT / SIGTERM, idle and in the middle of a long verification.

    python benchmarks/bench_shutdown.py [--repeats 3] [--hypotheses 1500] [--lifecycle]

Busy: the sample bag's first pair with ``--hypotheses`` perturbed copies of its hypotheses, Algorithm 1's early stop
off (score_threshold 1.0), the shipped decision model: about a minute of scoring; the signal is sent once the
periodic status says the pair is being verified. Seconds from the signal to the process's exit, its exit code, and
whether it aborted. Prints a markdown table; not a test.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import node_process  # noqa: E402


def _one(signal_number: int, busy: bool, hypotheses: int, lifecycle: bool) -> tuple[int, float, bool]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.qos import QoSProfile

    from dpcr_ros.geometry import perturb_transform
    from dpcr_ros.ros.conversions import format_stamp, ns_to_stamp, pose_array_from_hypotheses

    namespace = f"shutdown_{'busy' if busy else 'idle'}"
    process, lines = node_process.start_node(
        namespace, {"max_kept": hypotheses, "score_threshold": 1.0, "diagnostics_period": 0.2}, lifecycle)
    context, node, executor, pubs = node_process.sender("shutdown_probe", namespace)
    spin = lambda: executor.spin_once(timeout_sec=0.05)  # noqa: E731
    qos = QoSProfile(depth=10)
    verifying: set[str] = set()
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda msg: verifying.update(
        kv.value for s in msg.status for kv in s.values if kv.key == "verifying_stamp"), qos)
    try:
        if lifecycle:
            client = node.create_client(ChangeState, f"/{namespace}/verifier_node/change_state")
            for transition in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
                node_process.wait(client.service_is_ready, 180, spin)
                future = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
                node_process.wait(future.done, 180, spin)
        if not node_process.wait(lambda: all(p.get_subscription_count() for p in pubs), 180, spin):
            raise SystemExit("bench_shutdown: the node was not discovered within 180 s")
        if busy:
            source, target, poses, transform_gt = node_process.sample_pairs()[0]
            rng = np.random.default_rng(0)
            many = np.stack([perturb_transform(transform_gt, rng.uniform(30, 60), rng.uniform(0.5, 1.0), rng)
                             for _ in range(hypotheses)])
            stamp_ns = 100 * 1_000_000_000
            poses = pose_array_from_hypotheses(many, poses.header.frame_id)
            for msg in (target, poses, source):
                msg.header.stamp = ns_to_stamp(stamp_ns)
            for publisher, msg in zip(pubs, (source, target, poses)):
                publisher.publish(msg)
            if not node_process.wait(lambda: format_stamp(stamp_ns) in verifying, 60, spin):
                raise SystemExit("bench_shutdown: the verification did not start")
        time.sleep(0.5)
        started = time.monotonic()
        process.send_signal(signal_number)
        process.wait(timeout=120)
        seconds = time.monotonic() - started
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        node_process.stop(process)
    time.sleep(0.2)
    aborted = any("terminate called" in line or "Aborted" in line for line in lines)
    return process.returncode, seconds, aborted


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--hypotheses", type=int, default=1500)
    parser.add_argument("--lifecycle", action="store_true", help="verifier_lifecycle_node, configured and active")
    args = parser.parse_args(argv)
    node_process.environment()
    print("| executable | signal | state | runs | exit codes | seconds to exit: median | max | aborted |")
    print("|---|---|---|---|---|---|---|---|")
    for signal_number in (signal.SIGINT, signal.SIGTERM):
        for busy in (False, True):
            runs = [_one(signal_number, busy, args.hypotheses, args.lifecycle) for _ in range(args.repeats)]
            codes = sorted({code for code, _, _ in runs})
            seconds = [s for _, s, _ in runs]
            print(f"| {'verifier_lifecycle_node' if args.lifecycle else 'verifier_node'} | "
                  f"{signal.Signals(signal_number).name} | {'busy' if busy else 'idle'} | {len(runs)} | {codes} | "
                  f"{statistics.median(seconds):.2f} | {max(seconds):.2f} | {sum(a for _, _, a in runs)} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
