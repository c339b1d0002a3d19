"""How far the KISS-SLAM gate's confidence moves under changes far inside the closure criterion, on the right
planted closures of simulated drives (each later pass through a look-alike's original laid onto the first, at its
ground truth; slam_evaluation.planted_closures):

* **jitter**: the planted transform and ``--copies`` copies of it perturbed by ``--jitter-deg`` about a random
  axis and ``--jitter-m`` in a random direction (default 0.5 deg / 5 cm; the closure criterion is 5 deg / 2 m);
* **shift**: both local maps (and the query map's trajectory) moved by the same random offset within a voxel of
  the maps, ``--shifts`` times: the same closure on another alignment of every grid.

The spread of a closure is its largest minus its smallest confidence, per gate model and with ``--views`` (the
decision model's test-time views, scoring.ScoringViews; 1: as shipped). Writes ``slam_score_stability.md`` and
``.json`` under ``--out``.

    python benchmarks/slam_score_stability.py --out slam_stability [--drives town:0 town:1 corridors:0] \
        [--views 1 8]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # open3d's ICP sums on one thread: a repeat gives the same score

import argparse
import json
import sys
from pathlib import Path

import numpy as np

WITHIN = 0.05


def closure_spreads(closure, gate, copies: int, jitter: tuple[float, float], shifts: int, voxel_m: float,
                    rng: np.random.Generator) -> dict:
    """The gate's confidence at the planted transform, its jittered copies and its grid shifts."""
    from dpcr_ros.geometry import make_transform, perturb_transform
    from dpcr_ros.integrations.kiss_slam import _positions

    reference, query = _positions(closure.reference), _positions(closure.query)
    trajectory = np.asarray(closure.query_trajectory, float)

    def score(reference_points, query_points, transform, poses):
        return float(gate.check(reference_points, query_points, transform, poses).score)

    jittered = [score(reference, query, closure.transform, trajectory)]
    jittered += [score(reference, query, perturb_transform(closure.transform, jitter[0], jitter[1], rng), trajectory)
                 for _ in range(copies)]
    shifted = []
    for _ in range(shifts):
        offset = rng.uniform(0.0, voxel_m, size=3)
        move = make_transform(np.eye(3), offset)
        carried = move @ closure.transform @ np.linalg.inv(move)
        shifted.append(score(reference + offset, query + offset, carried, move @ trajectory))
    return {"truth": jittered[0], "jitter": float(np.ptp(jittered)), "shift": float(np.ptp(shifted + jittered[:1])),
            "jitter_scores": np.round(jittered, 4).tolist(), "shift_scores": np.round(shifted, 4).tolist()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--drives", nargs="+", default=["town:0", "town:1", "town:2", "corridors:0", "corridors:1"])
    parser.add_argument("--views", nargs="+", type=int, default=[1])
    parser.add_argument("--copies", type=int, default=8)
    parser.add_argument("--shifts", type=int, default=4)
    parser.add_argument("--jitter-deg", type=float, default=0.5)
    parser.add_argument("--jitter-m", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    args = parser.parse_args(argv)
    import torch

    from dpcr_ros import files
    from dpcr_ros.integrations.kiss_slam import DecisionGate, kiss_slam_config
    from dpcr_ros.integrations.local_maps import drive_from_spec
    from dpcr_ros.integrations.slam_evaluation import look_alike_scans, planted_closures
    from dpcr_ros.scoring import ScoringViews

    torch.set_num_threads(args.threads)
    rows = []
    for spec in args.drives:
        drive, kind = drive_from_spec(spec)
        voxel_m = kiss_slam_config(kind).loop_closer.detector.density_map_resolution
        right = [c for c in planted_closures(drive, look_alike_scans(drive), voxel_m, twin_onto_every_pass=True)
                 if c.right]
        for closure in right:
            row = {"drive": drive.name, "kind": kind, "closure": closure.name}
            for count in args.views:
                gate = DecisionGate.shipped(icp_voxel_m=voxel_m, drive_kind=kind)
                gate.verifier.scorer.views = ScoringViews(count) if count > 1 else None
                row[f"views {count}"] = closure_spreads(closure, gate, args.copies, (args.jitter_deg, args.jitter_m),
                                                        args.shifts, voxel_m, np.random.default_rng(args.seed))
            rows.append(row)
            print(json.dumps({k: (v if not isinstance(v, dict) else {t: v[t] for t in ("truth", "jitter", "shift")})
                              for k, v in row.items()}), file=sys.stderr, flush=True)
    lines = [f"The gate's confidence on {len(rows)} right planted closures ({', '.join(args.drives)}): jitter "
             f"{args.jitter_deg:g} deg / {100 * args.jitter_m:g} cm ({args.copies} copies), shifts of both maps within "
             f"a voxel ({args.shifts}).", "",
             f"| kind | views | test | closures | median spread | largest spread | within {WITHIN} |",
             "|---|---|---|---|---|---|---|"]
    for kind in sorted({r["kind"] for r in rows}, reverse=True):
        for count in args.views:
            for test in ("jitter", "shift"):
                spreads = np.array([r[f"views {count}"][test] for r in rows if r["kind"] == kind])
                lines.append(f"| {kind} | {count} | {test} | {len(spreads)} | {np.median(spreads):.3f} | "
                             f"{spreads.max():.3f} | {int((spreads <= WITHIN).sum())} of {len(spreads)} |")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    files.write_text(args.out / "slam_score_stability.md", text + "\n")
    files.write_text(args.out / "slam_score_stability.json", json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
