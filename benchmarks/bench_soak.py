"""Soak: N small pairs into a live verifier_node at a rate faster than it verifies them.

    python benchmarks/bench_soak.py [--pairs 10000] [--rate 20] [--points 1500] [--hypotheses 5] [--scorer decision]

The sample bag's pairs thinned to ``--points`` points per cloud with their first ``--hypotheses`` hypotheses, sent
round-robin with fresh stamps at ``--rate`` Hz to a node in a process of its own (shipped model, default
parameters). Every tenth of the run prints: pairs sent, answered (selected_transform), refused as dropped from the
pending queue (the node's own count on /diagnostics), the node's resident memory, and the warning lines it logged so
far. At the end, the same totals and the resident memory's range after warm-up. Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import node_process  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import QoSProfile

    from dpcr_ros.ros.conversions import ns_to_stamp

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=10000)
    parser.add_argument("--rate", type=float, default=20.0, help="pairs per second sent")
    parser.add_argument("--points", type=int, default=1500)
    parser.add_argument("--hypotheses", type=int, default=5)
    parser.add_argument("--scorer", default="decision")
    args = parser.parse_args(argv)
    node_process.environment()

    namespace = "soak"
    process, lines = node_process.start_node(namespace, {"scorer": args.scorer})
    context, node, executor, pubs = node_process.sender("soak_sender", namespace)
    spin = lambda: executor.spin_once(timeout_sec=0.0)  # noqa: E731
    answered, status = [0], {}
    node.create_subscription(TransformStamped, "selected_transform",
                             lambda msg: answered.__setitem__(0, answered[0] + 1), QoSProfile(depth=100))

    def on_diagnostics(msg):
        for s in msg.status:
            if s.name.endswith(": status") and s.hardware_id == f"/{namespace}/verifier_node":
                status.update({kv.key: kv.value for kv in s.values})
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, QoSProfile(depth=100))
    pairs = node_process.sample_pairs(args.points, args.hypotheses)
    warnings = lambda: sum("[WARN]" in line or "[ERROR]" in line for line in list(lines))  # noqa: E731
    rows, memory = [], []
    try:
        if not node_process.wait(lambda: all(p.get_subscription_count() for p in pubs), 180,
                                 lambda: executor.spin_once(timeout_sec=0.05)):
            raise SystemExit("bench_soak: the node was not discovered within 180 s")
        print(f"soak: {args.pairs} pairs of {args.points} points and {args.hypotheses} hypotheses at {args.rate} Hz, "
              f"scorer {args.scorer}", flush=True)
        print("| s | sent | answered | dropped (pending queue) | refused, other | resident MiB | warnings logged |")
        print("|---|---|---|---|---|---|---|", flush=True)
        started = time.monotonic()
        period = 1.0 / args.rate
        next_row = 0
        for k in range(args.pairs):
            source, target, poses, _ = pairs[k % len(pairs)]
            stamp = ns_to_stamp(time.time_ns())
            for publisher, msg in zip(pubs, (source, target, poses)):
                msg.header.stamp = stamp
                publisher.publish(msg)
            while time.monotonic() < started + (k + 1) * period:
                spin()
                time.sleep(0.001)
            if time.monotonic() - started >= len(memory):
                memory.append(node_process.resident_mib(process.pid))
            if k + 1 >= next_row:
                next_row += max(1, args.pairs // 10)
                refused = int(status.get("pairs_refused", 0))
                dropped = int(status.get("pending_dropped", 0))
                row = (time.monotonic() - started, k + 1, answered[0], dropped, refused - dropped,
                       node_process.resident_mib(process.pid), warnings())
                rows.append(row)
                print("| {:.0f} | {} | {} | {} | {} | {:.0f} | {} |".format(*row), flush=True)
        node_process.wait(lambda: False, 5.0, lambda: executor.spin_once(timeout_sec=0.05))  # the last answers
        refused = int(status.get("pairs_refused", 0))
        dropped = int(status.get("pending_dropped", 0))
        unpaired = sum(int(v) for key, v in status.items() if key.startswith("sync_dropped_"))
        after_warm_up = [m for m in memory[len(memory) // 10:] if m == m]
        print(f"\ntotal: {args.pairs} sent in {time.monotonic() - started:.0f} s; {answered[0]} answered, {dropped} "
              f"dropped from the pending queue, {refused - dropped} refused otherwise, "
              f"{unpaired} input messages dropped by the synchroniser, {args.pairs - answered[0] - refused} pairs "
              "without an answer or a refusal (inputs lost in transport or unpaired); "
              f"{warnings()} warning lines logged ({status.get('warnings_not_logged', '?')} held back by the "
              f"throttle); resident memory after the first tenth {min(after_warm_up):.0f}-{max(after_warm_up):.0f} MiB")
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        node_process.stop(process)
    return 0


if __name__ == "__main__":
    sys.exit(main())
