"""KISS-SLAM on the real LiDAR sequence of ../shared/data/real_pool (177 scans, 0.5 s apart, 74 m of path round a
small place; its poses are pseudo ground truth: the initial poses of BALM's bundle adjustment) with the stock gate,
the decision gate and no closures: odometry and trajectory error against those poses, the closures MapClosures
proposed and what each gate did with them, the seconds per check; then both gates on closures planted from the
sequence's own scans (slam_evaluation.planted_revisits: stretches that pass the same place, laid at their pose and
at wrong poses of the same place).

    python benchmarks/slam_real_sequence.py --out slam_real [--model CHECKPOINT] [--min-inliers 3]

KISS-ICP assumes about 10 scans a second (a constant-velocity prediction); this sequence has 2, and it turns by
up to 46 degrees between two scans. Run whole, the odometry loses track at scan 66 (a 41 degree turn) and never
finds it again, so KISS-SLAM runs on the scans before the first turn above ``--max-turn-deg`` (35) between two
scans (scans 0-65 here; it tracks through turns of 29 degrees before them); the planted closures use the whole sequence.

The decision model was trained on single scans of the first 85 % of this sequence (docs/REAL_DATA.md: the last
15 % is the calibration split), so this is a check of the gate on real local maps, not a held-out figure. The
sequence is small (scan ranges: median 6 m, 95 % within 15 m), so KISS-SLAM runs with its indoor configuration
(kiss_slam_config("indoor"): 0.25 m voxels) and local maps of ``--local-map-m`` (default 5 m); the decision gate
accepts at the checkpoint's local-map threshold of ``--threshold-kind`` (default outdoor: the indoor kind's is
off, fitted on VLP-16 corridors, and this is a spinning LiDAR).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common import SHARED, cache_key
from slam_loop_closure import MODEL_GATES, _write_atomic, make_gate, planted_table, table

SOURCE = "balm_realworld"
RPE_DELTA_M = 5.0     # the tracked stretch is short
STRETCH_SCANS = 16    # scans per planted local map (8 s, about 7 m of path)
MAX_TURN_DEG = 35.0   # KISS-SLAM runs on the scans before the first turn above this between two scans
PLANTED_GATES = ("stock", "dpcr", "consensus")  # consensus: KISS-SLAM's check, the decision model's veto


def trackable_prefix(poses: np.ndarray, max_turn_deg: float) -> int:
    """The number of scans before the first whose rotation from the one before exceeds ``max_turn_deg``."""
    from dpcr_ros.geometry import invert_transform, transform_errors

    for index in range(1, len(poses)):
        turn, _ = transform_errors(invert_transform(poses[index - 1]) @ poses[index], np.eye(4))
        if turn > max_turn_deg:
            return index
    return len(poses)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="slam_real")
    parser.add_argument("--pool", default=str(SHARED / "real_pool"))
    parser.add_argument("--model", default=None,
                        help="decision model checkpoint (default: the shipped gate model of --threshold-kind, "
                             "kiss_slam.GATE_MODELS)")
    parser.add_argument("--local-map-m", type=float, default=5.0)
    parser.add_argument("--min-inliers", type=int, default=3,
                        help="BEV inliers from which a proposal is checked (KISS-SLAM's default: 5)")
    parser.add_argument("--gates", nargs="+", default=["stock", "dpcr", "none"])
    parser.add_argument("--max-turn-deg", type=float, default=MAX_TURN_DEG)
    parser.add_argument("--threshold-kind", default="outdoor", choices=("outdoor", "indoor"))
    args = parser.parse_args(argv)
    from dpcr_ros.integrations.kiss_slam import gate_model_path, kiss_slam_config
    from dpcr_ros.integrations.slam_evaluation import DriveRun, planted_revisits, run_drive

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from dpcr_ros.data.sources.real_pool import load_sequence

    sequence = load_sequence(Path(args.pool), SOURCE)
    tracked = trackable_prefix(sequence.poses, args.max_turn_deg)
    prefix = sequence.head(tracked)
    print(f"{sequence.name}: {len(sequence)} scans, {sequence.length_m:.0f} m; KISS-SLAM on scans 0-{tracked - 1} "
          f"({prefix.length_m:.0f} m)", file=sys.stderr)
    config = kiss_slam_config("indoor", args.local_map_m, inliers_threshold=args.min_inliers)
    model_path = args.model or str(gate_model_path(args.threshold_kind))
    rows, runs = [], {}
    for gate_name in args.gates:
        key = cache_key([prefix.name, gate_name, args.local_map_m, args.min_inliers, args.threshold_kind],
                        model_path if gate_name in MODEL_GATES else None)
        stem = out / f"{prefix.name}_{gate_name}_{key}"
        if stem.with_suffix(".json").exists():
            stored = json.loads(stem.with_suffix(".json").read_text())
            run = DriveRun(prefix.name, gate_name, np.load(stem.with_suffix(".npy")), stored["proposals"],
                           stored["odometry_s"])
        else:
            gate = make_gate(gate_name, config, args.model, args.threshold_kind)
            run = run_drive(prefix, gate, config, progress=True)
            _write_atomic(stem.with_suffix(".npy"), lambda name: np.save(open(name, "wb"), run.poses))
            _write_atomic(stem.with_suffix(".json"), lambda name: Path(name).write_text(json.dumps(
                {"proposals": run.proposals, "odometry_s": run.odometry_s}, indent=1)))
        runs[gate_name] = run
        rows.append(run.figures(prefix.poses, RPE_DELTA_M))
    proposals = ["| proposal (reference -> query map) | inliers | right (te m) | " +
                 " | ".join(f"{gate} gate" for gate in runs if gate != "none") + " |",
                 "|---|---|---|" + "---|" * sum(gate != "none" for gate in runs)]
    first = next(iter(runs.values()))
    for index, proposal in enumerate(first.proposals):
        verdicts = []
        for gate, run in runs.items():
            if gate == "none":
                continue
            p = run.proposals[index] if index < len(run.proposals) else None
            if p is None or not p["checked"]:
                verdicts.append("not checked")
            else:
                verdicts.append(("accepts" if p["accepted"] else "refuses") +
                                ("" if np.isnan(p["score"]) else f" ({p['score']:.2f})"))
        proposals.append(f"| {proposal['reference_id']} -> {proposal['query_id']} | {proposal['inliers']} | "
                         f"{'yes' if proposal['correct'] else 'no'} ({proposal['te_m']:.2f}) | "
                         + " | ".join(verdicts) + " |")
    planted_key = cache_key([sequence.name, "planted", STRETCH_SCANS, args.threshold_kind], model_path)
    planted_path = out / f"{sequence.name}_planted_{planted_key}.json"
    if not planted_path.exists():
        voxel_m = config.loop_closer.detector.density_map_resolution
        gates = {name: make_gate(name, config, args.model, args.threshold_kind) for name in PLANTED_GATES}
        planted = []
        for closure in planted_revisits(sequence, sequence.scans, STRETCH_SCANS, voxel_m):
            row = {"drive": sequence.name, "closure": closure.name}
            for name, gate in gates.items():
                check = gate.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
                judged = closure.judge(check.transform)
                row[f"{name}_accepted"], row[f"{name}_score"] = bool(check.accepted), float(check.score)
                row[f"{name}_right"] = judged["correct"]
            row["right"] = closure.right
            planted.append(row)
        _write_atomic(planted_path, lambda name: Path(name).write_text(json.dumps(planted, indent=1)))
    planted = json.loads(planted_path.read_text())
    false_accepted = {gate: sum(r[f"{gate}_accepted"] and not r[f"{gate}_right"] for r in planted)
                      for gate in PLANTED_GATES}
    right_accepted = {gate: sum(r[f"{gate}_accepted"] and r[f"{gate}_right"] for r in planted)
                      for gate in PLANTED_GATES}
    lines = [f"real sequence {sequence.name}: {len(sequence)} scans, {sequence.length_m:.0f} m; KISS-SLAM on scans "
             f"0-{tracked - 1} ({prefix.length_m:.0f} m, before the first turn above {args.max_turn_deg:g} degrees "
             f"between scans), local maps of {args.local_map_m:g} m, proposals checked from {args.min_inliers} BEV "
             f"inliers; decision gate at the {args.threshold_kind} local-map threshold; trajectory error against "
             "pseudo ground truth", "", table(rows, RPE_DELTA_M), "", "\n".join(proposals), "",
             planted_table(planted), "",
             f"planted: {sum(r['right'] for r in planted)} right, {sum(not r['right'] for r in planted)} false; "
             + "; ".join(f"{gate} gate accepts {right_accepted[gate]} right and {false_accepted[gate]} false "
                         "(judged by its own transform)" for gate in PLANTED_GATES)]
    text = "\n".join(lines)
    print(text)
    _write_atomic(out / "table.md", lambda name: Path(name).write_text(text + "\n"))
    _write_atomic(out / "results.json", lambda name: Path(name).write_text(json.dumps(
        {"runs": rows, "planted": planted}, indent=1)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
