"""Decision models side by side on the planted closures of the SLAM gate's held-out drives: each drive's twin laid
onto every pass through its original (false) and its later passes laid onto the first (right), scored by the
decision gate (its confidence, accepting none), and per drive kind the ROC-AUC of right against false closures,
the lowest right and the highest false score. Only the look-alikes' scans are made, so this is minutes, not the
hour of the SLAM benchmark; it says whether a model separates look-alikes on local maps, before any threshold.

    python benchmarks/slam_planted_auc.py MODEL [MODEL ...] [--drives town:10 ... corridors:14]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from slam_gate_calibration import HELD_OUT_DRIVES


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="decision model checkpoints")
    parser.add_argument("--drives", nargs="+", default=list(HELD_OUT_DRIVES))
    args = parser.parse_args(argv)
    from dpcr_ros.metrics import roc_auc

    from dpcr_ros.integrations.local_maps import VOXEL_M, drive_from_spec
    from dpcr_ros.integrations.kiss_slam import DecisionGate
    from dpcr_ros.integrations.slam_evaluation import look_alike_scans, planted_closures
    from dpcr_ros.scoring import load_decision_model

    scorers = {path: load_decision_model(path) for path in args.models}
    gates = {(name, kind): DecisionGate(scorer, icp_voxel_m=VOXEL_M[kind], accept_threshold=float("inf"))
             for name, scorer in scorers.items() for kind in VOXEL_M}
    rows = []
    for spec in args.drives:
        drive, kind = drive_from_spec(spec)
        for closure in planted_closures(drive, look_alike_scans(drive), VOXEL_M[kind], twin_onto_every_pass=True):
            row = {"drive": drive.name, "kind": kind, "closure": closure.name, "right": closure.right}
            for name in scorers:
                check = gates[(name, kind)].check(closure.reference, closure.query, closure.transform,
                                                  closure.query_trajectory)
                row[name] = float(check.score)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    print("| kind | model | right | false | ROC-AUC | lowest right | highest false |\n|---|---|---|---|---|---|---|")
    for kind in sorted({r["kind"] for r in rows}, reverse=True):
        mine = [r for r in rows if r["kind"] == kind]
        labels = np.array([r["right"] for r in mine])
        for name in scorers:
            scores = np.array([r[name] for r in mine])
            print(f"| {kind} | {name} | {labels.sum()} | {(~labels).sum()} | {roc_auc(scores, labels):.3f} | "
                  f"{scores[labels].min():.3f} | {scores[~labels].max():.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
