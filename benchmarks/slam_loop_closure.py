"""KISS-SLAM on simulated drives with three loop-closure gates: its own (stock), dpcr_ros's decision model (dpcr)
and none (odometry only). Prints, per drive and gate, ATE / RPE against ground truth (evo), closures proposed /
checked / accepted right and false, and seconds per closure check; per drive kind and gate, the mean and worst ATE
and the closures accepted over all drives; then both gates on each drive's planted closures (its look-alike laid
onto every pass through the original, and the real revisits; right or false by the transform each gate would put
into the pose graph); writes the tables, the figures as JSON and a plot of the trajectories.

    python benchmarks/slam_loop_closure.py --out slam_results                 # the ten drives of the model card
    python benchmarks/slam_loop_closure.py --out slam_quick --drives town:0 --gates stock dpcr
    python benchmarks/slam_loop_closure.py --out slam_guard --gates stock dpcr dpcr+guard icp+guard --no-planted
    python benchmarks/slam_loop_closure.py --out slam_new --model outdoor=NEW_STREET.pt indoor=NEW_CORRIDOR.pt

Further gates: ``icp`` accepts every proposal with KISS-SLAM's ICP; ``consensus`` is KISS-SLAM's own check with the
decision model's veto after it (kiss_slam.ConsensusGate; ``--consensus-handoff``); ``GATE+guard`` puts
kiss_slam.DriftGuard after a gate (a closure whose correction odometry's drift cannot explain is refused), so ``icp+guard`` is the guard
alone. Every checked proposal records the correction it asks of the graph, and the last table compares right and
false proposals' corrections with the guard's budget (``--fit-guard`` prints rates fitted on the drives run).
``--handoff better`` hands the graph the better (by voxel overlap) of the verdict's transform and KISS-SLAM's ICP
from it. open3d runs on one OpenMP thread (its parallel sums otherwise make two runs of a drive differ).

MapClosures' proposals are checked from ``--min-inliers`` BEV inliers (default 3; KISS-SLAM's own default is 5,
from which it proposed no false closure on these drives), so that its look-alike proposals reach the gates.

Drives (dpcr_ros.data.simulator.drives / building): ``town:SEED`` (a town block lapped both ways and a twin of its
first street, HDL-32E), ``corridors:SEED`` (a building's corridor ring and a twin wing, VLP-16). Needs the pip
extra ``slam`` (kiss-slam, evo). Each (drive, gate) run is saved under --out as it finishes, named by a key of the
gate, the model checkpoint's bytes, the configuration and the code version (common.cache_key), and skipped when run
again with the same key, so an interrupted benchmark resumes and a changed one runs again.
"""

from __future__ import annotations

import os

# open3d's OpenMP (its ICP sums in threads) on one thread, before anything loads it: parallel sums differ in their
# last bits from run to run, ICP carries that into the transform, and a score near the threshold flips a closure
# (two runs of one drive gave 0.531 and 0.437 m ATE). torch has its own OpenMP, set by --threads.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from common import cache_key

from dpcr_ros.integrations.kiss_slam import LOCAL_MAP_M, MIN_INLIERS  # the same for every gate

GATES = ("stock", "dpcr", "none")
# further gates: "icp" (every proposal accepted with KISS-SLAM's ICP), and any gate with "+guard" (a DriftGuard after
# it: closures odometry's drift cannot explain are refused), e.g. --gates stock dpcr dpcr+guard icp+guard
MORE_GATES = ("icp", "consensus")
MODEL_GATES = ("dpcr", "consensus")  # the gates that run the decision model: their runs are keyed by its bytes
# five drives of each kind, apart from the gate calibration's held-out seeds (slam_gate_calibration: 10-16)
DEFAULT_DRIVES = tuple(f"town:{seed}" for seed in range(5)) + tuple(f"corridors:{seed}" for seed in range(5))


def make_drive(spec: str):
    from dpcr_ros.integrations.local_maps import drive_from_spec
    from dpcr_ros.errors import DpcrError

    try:
        return drive_from_spec(spec)
    except DpcrError as error:
        raise SystemExit(str(error)) from error


def gate_name(text: str) -> str:
    """A --gates entry checked: one of GATES or MORE_GATES, optionally with "+guard"."""
    base = text.removesuffix("+guard")
    if base not in GATES + MORE_GATES:
        raise argparse.ArgumentTypeError(f"unknown gate {text!r} (use {', '.join(GATES + MORE_GATES)}, each "
                                         "optionally with +guard)")
    return text


def models_by_kind(values: list[str] | None) -> dict:
    """``--model`` values -> {drive kind: checkpoint}: ``PATH`` for every kind, or ``KIND=PATH`` per kind
    (outdoor: town drives, indoor: corridor drives); a kind not named gets the shipped gate model of its kind."""
    from dpcr_ros.integrations.kiss_slam import GATE_MODELS

    chosen = {}
    for value in values or []:
        kind, separator, path = value.partition("=")
        if not separator:
            chosen.update(dict.fromkeys(GATE_MODELS, value))
        elif kind in GATE_MODELS:
            chosen[kind] = path
        else:
            raise SystemExit(f"--model {value!r}: the kind must be one of {sorted(GATE_MODELS)}")
    return chosen


def make_gate(name: str, config, model_path: str | None, kind: str, weight: str = "kiss_slam",
              handoff: str = "better", guarded: bool = False, consensus_handoff: str = "stock"):
    from dpcr_ros.integrations.kiss_slam import ConsensusGate, DecisionGate, IcpGate, NoClosureGate, StockGate

    if name == "consensus":
        return ConsensusGate(StockGate(config), make_gate("dpcr", config, model_path, kind, weight, handoff, guarded),
                             handoff=consensus_handoff)
    if name == "icp":
        return IcpGate(config.loop_closer.detector.density_map_resolution)
    if name == "stock":
        return StockGate(config)
    if name == "none":
        return NoClosureGate()
    icp_voxel_m = config.loop_closer.detector.density_map_resolution  # KISS-SLAM's own check's voxel
    if model_path:
        from dpcr_ros.scoring import load_decision_model

        return DecisionGate.from_scorer(load_decision_model(model_path), kind, icp_voxel_m,  # its stored threshold
                                        weight=weight, handoff=handoff, guarded=guarded)
    # the gate's own model for the drive's kind (kiss_slam.GATE_MODELS), at its threshold for that kind (behind the
    # drift guard: its threshold for the closures the guard lets through)
    return DecisionGate.shipped(icp_voxel_m=icp_voxel_m, drive_kind=kind, weight=weight, handoff=handoff,
                                guarded=guarded)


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
             weight: str = "kiss_slam", handoff: str = "better", consensus_handoff: str = "stock") -> Path:
    """Where a (drive, gate) run is saved: named by a key of everything it depends on (the gate, the model's bytes,
    the local-map length, the decision gate's closure weight and handoff, the guard, the code version), so that a changed gate or model is
    run again, not reprinted."""
    from dpcr_ros.integrations.kiss_slam import DriftGuard, gate_model_path

    base = gate_name.removesuffix("+guard")
    model = (model_path or gate_model_path(kind)) if base in MODEL_GATES else None
    configuration = [drive_name, gate_name, LOCAL_MAP_M[kind], min_inliers]
    if base in MODEL_GATES:
        configuration += [weight, handoff]
    if base == "consensus":
        configuration.append(consensus_handoff)
    if gate_name.endswith("+guard"):
        configuration.append(dataclasses.asdict(DriftGuard()))
    key = cache_key(configuration, model)
    return out / f"{drive_name}_{gate_name}_{key}"


def run_or_load(out: Path, drive, kind: str, gate_name: str, model_path, scans, min_inliers: int,
                weight: str = "kiss_slam", handoff: str = "better", consensus_handoff: str = "stock") -> dict:
    """The saved run of (drive, gate) under ``out``, or a new run saved there."""
    from dpcr_ros.integrations.kiss_slam import kiss_slam_config
    from dpcr_ros.integrations.slam_evaluation import DriveRun, run_drive

    stem = run_stem(out, drive.name, gate_name, model_path, kind, min_inliers, weight, handoff, consensus_handoff)
    if stem.with_suffix(".json").exists() and stem.with_suffix(".npy").exists():
        stored = json.loads(stem.with_suffix(".json").read_text())
        run = DriveRun(drive.name, gate_name, np.load(stem.with_suffix(".npy")), stored["proposals"],
                       stored["figures"]["odometry_s"])
        return {"poses": run.poses, "figures": run.figures(drive.poses), "proposals": run.proposals}
    from dpcr_ros.integrations.kiss_slam import DriftGuard

    config = kiss_slam_config(kind, LOCAL_MAP_M[kind], inliers_threshold=min_inliers)
    base = gate_name.removesuffix("+guard")
    guard = DriftGuard() if gate_name.endswith("+guard") else None
    gate = make_gate(base, config, model_path, kind, weight, handoff, guarded=guard is not None,
                     consensus_handoff=consensus_handoff)
    run = run_drive(drive, gate, config, scans, progress=True, guard=guard)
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
    # each decision gate at its own threshold and at its threshold behind the drift guard (a planted closure has no
    # graph for the guard to judge, so only the threshold differs)
    gates = {"stock": make_gate("stock", config, model_path, kind), "dpcr": make_gate("dpcr", config, model_path, kind),
             "dpcr+guard": make_gate("dpcr", config, model_path, kind, guarded=True),
             "consensus": make_gate("consensus", config, model_path, kind),
             "consensus+guard": make_gate("consensus", config, model_path, kind, guarded=True)}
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
    consensus = bool(rows) and all("consensus_accepted" in r for r in rows)
    lines = ["| drive | planted closure | right | stock gate | dpcr gate (confidence) |"
             + (" consensus gate (confidence) |" if consensus else ""), "|---|---|---|---|---|" + ("---|" * consensus)]
    for r in rows:
        lines.append(f"| {r['drive']} | {r['closure']} | {'yes' if r['right'] else 'no'} | "
                     f"{verdict_of(r, 'stock')} | {verdict_of(r, 'dpcr')} ({r['dpcr_score']:.2f}) |"
                     + (f" {verdict_of(r, 'consensus')} ({_score_cell(r['consensus_score'])}) |" if consensus else ""))
    return "\n".join(lines)


def _score_cell(score: float) -> str:
    """A confidence, or who refused unscored (the consensus gate scores only what KISS-SLAM's check accepts)."""
    return "KISS-SLAM's check refuses, unscored" if np.isnan(score) else f"{score:.2f}"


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
    gates = list(dict.fromkeys(r["gate"] for r in rows))
    for kind in sorted({kind_of(r["drive"]) for r in rows}):
        for gate in gates:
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


def drift_rows(runs: dict) -> list[dict]:
    """Every checked proposal's correction to the pose graph (kiss_slam.DriftGuard.judge, recorded for every gate)
    and the graph path it was measured over, with its truth; ``clean``: no false closure was accepted before it in
    that run (after one, the graph itself is wrong, and so is the correction a right closure asks of it)."""
    rows = []
    for drive, gates in runs.items():
        for gate, record in gates.items():
            clean = True
            for proposal in record["proposals"]:
                drift = proposal.get("details", {}).get("drift")
                if proposal["checked"] and drift:
                    rows.append({"drive": drive, "gate": gate, "correct": proposal["correct"], "clean": clean,
                                 **drift})
                clean = clean and not (proposal["accepted"] and not proposal["correct"])
    return rows


def fit_guard(rows: list[dict], margin: float = 1.5) -> dict:
    """The drift guard's rates from right closures on clean graphs (drift_rows): with the floors of DriftGuard's
    defaults, the smallest rates (m / m, deg / m) that take every such closure's correction, times ``margin``."""
    from dpcr_ros.integrations.kiss_slam import DriftGuard

    floors = DriftGuard()
    right = [r for r in rows if r["correct"] and r["clean"] and np.isfinite(r["path_m"]) and r["path_m"] > 0]
    per_m = max([(r["correction_m"] - floors.translation_m) / r["path_m"] for r in right] + [0.0])
    deg_per_m = max([(r["correction_deg"] - floors.rotation_deg) / r["path_m"] for r in right] + [0.0])
    return {"translation_m": floors.translation_m, "translation_per_m": margin * per_m,
            "rotation_deg": floors.rotation_deg, "rotation_deg_per_m": margin * deg_per_m, "right_closures": len(right)}


def drift_table(rows: list[dict]) -> str:
    """Right and false proposals' corrections against the guard's budget (one row per drive kind and truth), on
    clean graphs only (drift_rows)."""
    from dpcr_ros.integrations.kiss_slam import DriftGuard

    guard = DriftGuard()
    lines = [f"drift guard {dataclasses.asdict(guard)}", "",
             "| drives | proposals | count | correction m (median / max) | correction deg (median / max) | "
             "path m (median) | within the budget |", "|---|---|---|---|---|---|---|"]
    unique = {(r["drive"], r["correct"], round(r["correction_m"], 3), round(r["path_m"], 1)): r for r in rows
              if r["clean"]}
    for kind in sorted({kind_of(r["drive"]) for r in rows}):
        for correct in (True, False):
            mine = [r for (drive, right, _, _), r in unique.items() if kind_of(drive) == kind and right == correct]
            if not mine:
                continue
            metres = np.array([r["correction_m"] for r in mine])
            degrees = np.array([r["correction_deg"] for r in mine])
            within = sum(m <= guard.budget(r["path_m"])[0] and d <= guard.budget(r["path_m"])[1]
                         for m, d, r in zip(metres, degrees, mine))
            lines.append(f"| {kind} | {'right' if correct else 'false'} | {len(mine)} | {np.median(metres):.2f} / "
                         f"{metres.max():.2f} | {np.median(degrees):.2f} / {degrees.max():.2f} | "
                         f"{np.median([r['path_m'] for r in mine]):.0f} | {within} of {len(mine)} |")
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
    parser.add_argument("--gates", nargs="+", default=list(GATES), type=gate_name,
                        help=f"of {', '.join(GATES + MORE_GATES)}, each optionally with +guard (default: "
                             f"{' '.join(GATES)})")
    parser.add_argument("--model", nargs="+", default=None, metavar="[KIND=]CHECKPOINT",
                        help="decision model checkpoint for every drive, or per drive kind (outdoor=A.pt "
                             "indoor=B.pt; default: the shipped gate model of each drive's kind, "
                             "kiss_slam.GATE_MODELS)")
    parser.add_argument("--min-inliers", type=int, default=MIN_INLIERS,
                        help="BEV inliers from which a proposal is checked (KISS-SLAM's default: 5)")
    from dpcr_ros.integrations.kiss_slam import CLOSURE_WEIGHTS

    parser.add_argument("--weight", default=CLOSURE_WEIGHTS[0], choices=CLOSURE_WEIGHTS,
                        help="an accepted decision closure's weight in the pose graph (DecisionGate's weight)")
    from dpcr_ros.integrations.kiss_slam import HANDOFFS

    parser.add_argument("--handoff", default=HANDOFFS[0], choices=HANDOFFS,
                        help="the transform an accepted decision closure hands the graph (DecisionGate's handoff)")
    from dpcr_ros.integrations.kiss_slam import CONSENSUS_HANDOFFS

    parser.add_argument("--consensus-handoff", default=CONSENSUS_HANDOFFS[0], choices=CONSENSUS_HANDOFFS,
                        help="the transform the consensus gate hands the graph (ConsensusGate's handoff)")
    parser.add_argument("--fit-guard", action="store_true",
                        help="print the drift guard's rates fitted on these drives' right closures (fit on drives "
                             "apart from those its figures are reported on)")
    parser.add_argument("--no-planted", action="store_true", help="skip the planted closures")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (the decision model)")
    args = parser.parse_args(argv)
    models = models_by_kind(args.model)
    import torch

    torch.set_num_threads(args.threads)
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
            stem = run_stem(out, drive.name, gate, models.get(kind), kind, args.min_inliers, args.weight,
                            args.handoff, args.consensus_handoff)
            if scans is None and not stem.with_suffix(".json").exists():
                from tqdm import tqdm

                scans = [drive.scan(k).astype(np.float32) for k in tqdm(range(len(drive)), desc="scanning")]
            record = run_or_load(out, drive, kind, gate, models.get(kind), scans, args.min_inliers, args.weight,
                                 args.handoff, args.consensus_handoff)
            runs[drive.name][gate] = record
            rows.append(record["figures"])
        key = run_stem(out, drive.name, "dpcr", models.get(kind), kind, args.min_inliers).name.rsplit("_", 1)[-1]
        planted_path = out / f"{drive.name}_planted_{key}.json"
        if args.no_planted:
            continue
        if not planted_path.exists():
            scored = planted_rows(drive, kind, models.get(kind), scans)
            _write_atomic(planted_path, lambda name: Path(name).write_text(json.dumps(scored, indent=1)))
        planted.extend(json.loads(planted_path.read_text()))
    drift = drift_rows(runs)
    text = (f"proposals checked from {args.min_inliers} BEV inliers\n\n" + summary_table(rows, planted) + "\n\n" +
            table(rows) + "\n\n" + planted_table(planted) + "\n\n" + drift_table(drift))
    if args.fit_guard:
        text += f"\n\nthe guard fitted on these drives' right closures (margin 1.5): {fit_guard(drift)}"
    print(text)
    _write_atomic(out / "table.md", lambda name: Path(name).write_text(text + "\n"))
    _write_atomic(out / "results.json",
                  lambda name: Path(name).write_text(json.dumps({"runs": rows, "planted": planted}, indent=1)))
    plot(out / "trajectories.png", drives, runs)
    print(f"wrote {out / 'table.md'}, {out / 'results.json'}, {out / 'trajectories.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
