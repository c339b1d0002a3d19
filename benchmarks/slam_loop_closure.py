"""KISS-SLAM on simulated drives with three loop-closure gates: its own (stock), dpcr_ros's decision model (dpcr)
and none (odometry only). Prints, per drive and gate, ATE / RPE against ground truth (evo), closures proposed /
checked / accepted right and false, and seconds per closure check; per drive kind and gate, the mean and worst ATE
and the closures accepted over all drives; then both gates on each drive's planted closures (its look-alike laid
onto every pass through the original, and the real revisits; right or false by the transform each gate would put
into the pose graph); writes the tables, the figures as JSON and a plot of the trajectories.

    python benchmarks/slam_loop_closure.py --out slam_results                 # the ten drives of the model card
    python benchmarks/slam_loop_closure.py --out slam_quick --drives town:0 --gates stock dpcr

MapClosures' proposals are checked from ``--min-inliers`` BEV inliers (default 3; KISS-SLAM's own default is 5,
from which it proposed no false closure on these drives), so that its look-alike proposals reach the gates.

Drives (dpcr_ros.data.simulator.drives / building): ``town:SEED`` (a town block lapped both ways and a twin of its
first street, HDL-32E), ``corridors:SEED`` (a building's corridor ring and a twin wing, VLP-16). Needs the pip
extra ``slam`` (kiss-slam, evo). Each (drive, gate) run is saved under --out as it finishes, named by a key of the
gate, the model checkpoint's bytes, the configuration and the code version (common.cache_key), and skipped when run
again with the same key, so an interrupted benchmark resumes and a changed one runs again.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
from common import cache_key

from dpcr_ros.integrations.kiss_slam import LOCAL_MAP_M, MIN_INLIERS  # the same for every gate

GATES = ("stock", "dpcr", "none")
# five drives of each kind, apart from the gate calibration's held-out seeds (slam_gate_calibration: 10-16)
DEFAULT_DRIVES = tuple(f"town:{seed}" for seed in range(5)) + tuple(f"corridors:{seed}" for seed in range(5))


def make_drive(spec: str):
    from dpcr_ros.integrations.local_maps import drive_from_spec
    from dpcr_ros.errors import DpcrError

    try:
        return drive_from_spec(spec)
    except DpcrError as error:
        raise SystemExit(str(error)) from error


def make_gate(name: str, config, model_path: str | None, kind: str, weight: str = "kiss_slam"):
    from dpcr_ros.integrations.kiss_slam import DecisionGate, NoClosureGate, StockGate

    if name == "stock":
        return StockGate(config)
    if name == "none":
        return NoClosureGate()
    icp_voxel_m = config.loop_closer.detector.density_map_resolution  # KISS-SLAM's own check's voxel
    if model_path:
        from dpcr_ros.scoring import load_decision_model

        return DecisionGate.from_scorer(load_decision_model(model_path), kind, icp_voxel_m,  # its stored threshold
                                        weight=weight)
    # the gate's own model for the drive's kind (kiss_slam.GATE_MODELS), at its threshold for that kind
    return DecisionGate.shipped(icp_voxel_m=icp_voxel_m, drive_kind=kind, weight=weight)


def _write_atomic(path: Path, write) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(handle)
    try:
        write(temporary)
        os.chmod(temporary, 0o644)  # mkstemp makes it private
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


def run_stem(out: Path, drive_name: str, gate_name: str, model_path, kind: str, min_inliers: int,
             weight: str = "kiss_slam") -> Path:
    """Where a (drive, gate) run is saved: named by a key of everything it depends on (the gate, the model's bytes,
    the local-map length, the decision gate's closure weight, the code version), so that a changed gate or model is
    run again, not reprinted."""
    from dpcr_ros.integrations.kiss_slam import gate_model_path

    model = (model_path or gate_model_path(kind)) if gate_name == "dpcr" else None
    configuration = [drive_name, gate_name, LOCAL_MAP_M[kind], min_inliers] + ([weight] if gate_name == "dpcr" else [])
    key = cache_key(configuration, model)
    return out / f"{drive_name}_{gate_name}_{key}"


def run_or_load(out: Path, drive, kind: str, gate_name: str, model_path, scans, min_inliers: int,
                weight: str = "kiss_slam") -> dict:
    """The saved run of (drive, gate) under ``out``, or a new run saved there."""
    from dpcr_ros.integrations.kiss_slam import kiss_slam_config
    from dpcr_ros.integrations.slam_evaluation import run_drive

    from dpcr_ros.integrations.slam_evaluation import DriveRun

    stem = run_stem(out, drive.name, gate_name, model_path, kind, min_inliers, weight)
    if stem.with_suffix(".json").exists() and stem.with_suffix(".npy").exists():
        stored = json.loads(stem.with_suffix(".json").read_text())
        run = DriveRun(drive.name, gate_name, np.load(stem.with_suffix(".npy")), stored["proposals"],
                       stored["figures"]["odometry_s"])
        return {"poses": run.poses, "figures": run.figures(drive.poses), "proposals": run.proposals}
    config = kiss_slam_config(kind, LOCAL_MAP_M[kind], inliers_threshold=min_inliers)
    run = run_drive(drive, make_gate(gate_name, config, model_path, kind, weight), config, scans, progress=True)
    figures = run.figures(drive.poses)
    record = {"figures": figures, "proposals": run.proposals}
    _write_atomic(stem.with_suffix(".npy"), lambda name: np.save(open(name, "wb"), run.poses))
    _write_atomic(stem.with_suffix(".json"), lambda name: Path(name).write_text(json.dumps(record, indent=1)))
    return {"poses": run.poses, **record}


def planted_rows(drive, kind: str, model_path, scans) -> list[dict]:
    """Both gates on the drive's planted closures (slam_evaluation.planted_closures: its look-alike laid onto
    every pass through the original, and the real revisits), each judged by the transform the gate returns."""
    from dpcr_ros.integrations.kiss_slam import kiss_slam_config
    from dpcr_ros.integrations.slam_evaluation import look_alike_scans, planted_closures

    config = kiss_slam_config(kind, LOCAL_MAP_M[kind])
    if scans is None:  # only the look-alikes' scans are needed
        scans = look_alike_scans(drive)
    gates = {name: make_gate(name, config, model_path, kind) for name in ("stock", "dpcr")}
    rows = []
    voxel_m = config.loop_closer.detector.density_map_resolution
    for closure in planted_closures(drive, scans, voxel_m, twin_onto_every_pass=True):
        row = {"drive": drive.name, "closure": closure.name, "right": closure.right}
        for name, gate in gates.items():
            check = gate.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
            row[f"{name}_accepted"], row[f"{name}_score"] = bool(check.accepted), float(check.score)
            row[f"{name}_right"] = closure.judge(check.transform)["correct"]
        rows.append(row)
    return rows


def verdict_of(row: dict, gate: str) -> str:
    """A gate's verdict on a planted closure, with a note when its ICP moved the transform across right / false."""
    verdict = "accepts" if row[f"{gate}_accepted"] else "refuses"
    judged = row.get(f"{gate}_right", row["right"])
    if row[f"{gate}_accepted"] and judged != row["right"]:
        verdict += f" (its transform is {'right' if judged else 'false'})"
    return verdict


def planted_table(rows: list[dict]) -> str:
    lines = ["| drive | planted closure | right | stock gate | dpcr gate (confidence) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['drive']} | {r['closure']} | {'yes' if r['right'] else 'no'} | "
                     f"{verdict_of(r, 'stock')} | {verdict_of(r, 'dpcr')} ({r['dpcr_score']:.2f}) |")
    return "\n".join(lines)


def kind_of(drive_name: str) -> str:
    return drive_name.split("_")[0]


def summary_table(rows: list[dict], planted: list[dict]) -> str:
    """Per drive kind and gate, over its drives: mean and worst ATE, the drives where the gate's ATE is above the
    stock gate's, proposed right closures accepted, false closures accepted (proposed; planted, judged by the
    gate's own transform)."""
    lines = ["| drives | gate | mean ATE (m) | worst ATE (m) | drives with ATE above stock's | right proposals "
             "accepted | false proposals accepted | planted false accepted | planted right accepted |",
             "|---|---|---|---|---|---|---|---|---|"]
    stock = {r["drive"]: r["ate_m"] for r in rows if r["gate"] == "stock"}
    for kind in sorted({kind_of(r["drive"]) for r in rows}):
        for gate in GATES:
            mine = [r for r in rows if r["gate"] == gate and kind_of(r["drive"]) == kind]
            if not mine:
                continue
            ate = np.array([r["ate_m"] for r in mine])
            above = sum(r["ate_m"] > stock[r["drive"]] for r in mine if r["drive"] in stock)
            right = sum(r["right_proposals"] for r in mine)
            mine_planted = [p for p in planted if kind_of(p["drive"]) == kind and f"{gate}_accepted" in p]
            planted_false = sum(p[f"{gate}_accepted"] and not p[f"{gate}_right"] for p in mine_planted)
            planted_right = sum(p[f"{gate}_accepted"] and p[f"{gate}_right"] for p in mine_planted)
            planted_cells = (f"{planted_false} of {sum(not p['right'] for p in mine_planted)} | "
                             f"{planted_right} of {sum(p['right'] for p in mine_planted)}") if mine_planted else " | "
            lines.append(f"| {kind} ({len(mine)}) | {gate} | {ate.mean():.3f} | {ate.max():.3f} | "
                         f"{above if gate != 'stock' else ''} | {sum(r['accepted_right'] for r in mine)} of {right} | "
                         f"{sum(r['accepted_false'] for r in mine)} | {planted_cells} |")
    return "\n".join(lines)


def table(rows: list[dict], rpe_delta_m: float = 20.0) -> str:
    lines = [f"| drive | gate | ATE (m) | RPE / {rpe_delta_m:g} m (m) | proposed | checked (right) | accepted right | "
             "accepted false | s / check |", "|---|---|---|---|---|---|---|---|---|"]
    for f in rows:
        lines.append(f"| {f['drive']} | {f['gate']} | {f['ate_m']:.3f} | {f['rpe_m']:.3f} | {f['proposed']} | "
                     f"{f['checked']} ({f['right_proposals']}) | {f['accepted_right']} | {f['accepted_false']} | "
                     f"{f['seconds_per_check']:.2f} |")
    return "\n".join(lines)


def plot(path: Path, drives: list, runs: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dpcr_ros.geometry import invert_transform

    figure, axes = plt.subplots(2, len(drives), figsize=(6 * len(drives), 9), squeeze=False,
                                gridspec_kw={"height_ratios": [2, 1]})
    colours = {"stock": "tab:red", "dpcr": "tab:blue", "none": "tab:gray"}
    for column, drive in enumerate(drives):
        top, bottom = axes[0, column], axes[1, column]
        truth = invert_transform(drive.poses[0]) @ drive.poses
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))])
        top.plot(truth[:, 0, 3], truth[:, 1, 3], color="black", linewidth=2.5, alpha=0.35, label="ground truth")
        for gate, record in runs[drive.name].items():
            f = record["figures"]
            top.plot(record["poses"][:, 0, 3], record["poses"][:, 1, 3], color=colours.get(gate), linewidth=1,
                     label=f"{gate}: ATE {f['ate_m']:.2f} m, false closures {f['accepted_false']}")
            error = np.linalg.norm(record["poses"][:, :3, 3] - truth[:, :3, 3], axis=1)
            bottom.plot(travelled, error, color=colours.get(gate), linewidth=1, label=gate)
        top.set_title(drive.name)
        top.set_aspect("equal")
        top.set_xlabel("x (m), first scan's frame")
        top.legend(fontsize=8, loc="best")
        bottom.set_xlabel("path travelled (m)")
        bottom.set_ylabel("position error (m), unaligned")
        bottom.legend(fontsize=8, loc="upper left")
    figure.tight_layout()
    _write_atomic(path, lambda name: figure.savefig(name, dpi=110, format="png"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="slam_results", help="folder for runs, table.md, results.json, plot")
    parser.add_argument("--drives", nargs="+", default=list(DEFAULT_DRIVES), help="town:SEED / corridors:SEED")
    parser.add_argument("--gates", nargs="+", default=list(GATES), choices=GATES)
    parser.add_argument("--model", default=None,
                        help="decision model checkpoint for every drive (default: the shipped gate model of each "
                             "drive's kind, kiss_slam.GATE_MODELS)")
    parser.add_argument("--min-inliers", type=int, default=MIN_INLIERS,
                        help="BEV inliers from which a proposal is checked (KISS-SLAM's default: 5)")
    from dpcr_ros.integrations.kiss_slam import CLOSURE_WEIGHTS

    parser.add_argument("--weight", default=CLOSURE_WEIGHTS[0], choices=CLOSURE_WEIGHTS,
                        help="an accepted decision closure's weight in the pose graph (DecisionGate's weight)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    drives, runs, rows, planted = [], {}, [], []
    for spec in args.drives:
        drive, kind = make_drive(spec)
        drives.append(drive)
        print(f"{drive.name}: {len(drive)} scans, {drive.length_m:.0f} m, look-alikes "
              f"{[a['name'] for a in drive.look_alikes]}", file=sys.stderr)
        scans = None
        runs[drive.name] = {}
        for gate in args.gates:
            stem = run_stem(out, drive.name, gate, args.model, kind, args.min_inliers, args.weight)
            if scans is None and not stem.with_suffix(".json").exists():
                from tqdm import tqdm

                scans = [drive.scan(k).astype(np.float32) for k in tqdm(range(len(drive)), desc="scanning")]
            record = run_or_load(out, drive, kind, gate, args.model, scans, args.min_inliers, args.weight)
            runs[drive.name][gate] = record
            rows.append(record["figures"])
        key = run_stem(out, drive.name, "dpcr", args.model, kind, args.min_inliers).name.rsplit("_", 1)[-1]
        planted_path = out / f"{drive.name}_planted_{key}.json"
        if not planted_path.exists():
            scored = planted_rows(drive, kind, args.model, scans)
            _write_atomic(planted_path, lambda name: Path(name).write_text(json.dumps(scored, indent=1)))
        planted.extend(json.loads(planted_path.read_text()))
    text = (f"proposals checked from {args.min_inliers} BEV inliers\n\n" + summary_table(rows, planted) + "\n\n" +
            table(rows) + "\n\n" + planted_table(planted))
    print(text)
    _write_atomic(out / "table.md", lambda name: Path(name).write_text(text + "\n"))
    _write_atomic(out / "results.json",
                  lambda name: Path(name).write_text(json.dumps({"runs": rows, "planted": planted}, indent=1)))
    plot(out / "trajectories.png", drives, runs)
    print(f"wrote {out / 'table.md'}, {out / 'results.json'}, {out / 'trajectories.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
