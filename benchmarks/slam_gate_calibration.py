"""The decision gate's accept threshold for KISS-SLAM's local maps, from held-out simulated drives.

A checkpoint's accept threshold is set on the merged clouds it was calibrated on (single LiDAR scans for the
outdoor model; for the gate's own model, local maps built from the ground truth); KISS-SLAM's gate judges the local
maps KISS-SLAM builds (many scans fused on its voxels, with odometry's drift). This scores, with the gate, every
closure KISS-SLAM's detector proposed on drives that the SLAM benchmark does not use (their seeds differ), checked
from ``--min-inliers`` BEV inliers (default 3, under KISS-SLAM's 5, so that MapClosures' look-alike proposals reach
the gate), and the planted closures of their look-alikes (slam_evaluation.planted_closures: the twin laid onto
every pass through its original, and the real revisits). A closure is right or false by the transform the gate
would put into the pose graph (2 m / 5 degrees). It prints the scores of right and false closures and, for each of
the gate's accept rules (kiss_slam.ACCEPT_RULES), the lowest threshold that accepts none of the false ones, over
all drives and per drive kind.

    python benchmarks/slam_gate_calibration.py --out slam_calibration [--model CHECKPOINT] \
        [--write CHECKPOINT_OUT]

``--calibrate platt`` first fits, per drive kind, a Platt map of the model's margin (of the kept rule's score) to
the closures' truth (``--calibrate-on``: by default on the closures MapClosures proposed, KISS-SLAM's own maps), so that the gate's confidence reads as the probability that a closure of that kind is right
(the model's own calibration was fitted on single scans or ground-truth-built maps); the thresholds are then in
those units, and ``--write`` stores the maps too (``local_map_calibration``, read by kiss_slam.DecisionGate.
from_scorer). ``--held-out DIR ...``: folders of benchmarks/slam_loop_closure.py runs (drives apart from these)
whose dpcr proposals give the calibration's reliability on closures it was not fitted on (a table and
``reliability.png`` per kind).

``--write`` stores the thresholds of the kept rule (selection_and_published), one per drive kind (infinite, so that
the gate refuses every closure, for a kind where the threshold accepts none of the right closures), in a copy of the
model checkpoint as ``local_map_accept_threshold`` with what they were fitted on
(``local_map_accept_threshold_fitted_on``): the thresholds DecisionGate.shipped / from_scorer use
(kiss_slam.local_map_threshold); ``local_map_veto_threshold``, the consensus gate's (fit_veto); and
``local_map_accept_threshold_guarded``, the same rule over the closures a
kiss_slam.DriftGuard lets through (every proposal records its correction of the graph; the planted closures all
stay), which a gate behind the guard uses (``DecisionGate.shipped(guarded=True)``). Each drive is saved under --out as it finishes, keyed by the model's bytes
and the code version (common.cache_key), and skipped when run again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dpcr_ros.integrations.kiss_slam import ACCEPT_RULES, LOCAL_MAP_M, MIN_INLIERS

from common import cache_key
from slam_loop_closure import _write_atomic, make_drive

# seeds apart from the SLAM benchmark's (slam_loop_closure.DEFAULT_DRIVES: 0-4) and from the tests'
HELD_OUT_DRIVES = tuple(f"town:{seed}" for seed in range(10, 17)) + tuple(f"corridors:{seed}" for seed in range(10, 15))
MARGIN = 0.02  # above the highest false closure's score
CALIBRATED_FLOOR = 0.5  # with a kind's calibration, no threshold under this (a probability of being right)


def score_drive(spec: str, model_path: str | None = None, min_inliers: int = MIN_INLIERS) -> list[dict]:
    from dpcr_ros.integrations.kiss_slam import DecisionGate, StockGate, kiss_slam_config
    from dpcr_ros.integrations.slam_evaluation import planted_closures, run_drive

    drive, kind = make_drive(spec)
    config = kiss_slam_config(kind, LOCAL_MAP_M[kind], inliers_threshold=min_inliers)
    voxel_m = config.loop_closer.detector.density_map_resolution
    from dpcr_ros.scoring import load_decision_model

    # accepting none: every proposal is scored, and the odometry and proposals are those of KISS-SLAM alone
    gate = DecisionGate.from_scorer(load_decision_model(model_path), kind, voxel_m, accept_threshold=float("inf"))
    stock = StockGate(config)
    scans = [drive.scan(k) for k in range(len(drive))]
    run = run_drive(drive, gate, config, scans, progress=True)
    rows = [{"drive": drive.name, "kind": kind, "source": "proposed",
             "name": f"map {p['reference_id']} -> {p['query_id']}", "inliers": p["inliers"], "right": p["correct"],
             "te_m": p["te_m"], **p["details"], "stock_accepted": None, "stock_right": None}
            for p in run.proposals if p["checked"]]
    for closure in planted_closures(drive, scans, voxel_m, twin_onto_every_pass=True):
        check = gate.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
        stock_check = stock.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
        judged = closure.judge(check.transform)
        rows.append({"drive": drive.name, "kind": kind, "source": "planted", "name": closure.name, "inliers": None,
                     "right": judged["correct"], "te_m": judged["te_m"], **check.details,
                     "stock_accepted": stock_check.accepted,
                     "stock_right": closure.judge(stock_check.transform)["correct"]})
    return rows


def kept_margins(rows: list[dict], model_calibration) -> np.ndarray:
    """The model's margins of the kept rule's score (selection_and_published) of closure rows."""
    scores = np.array([min(r["selection"], r["published"]) for r in rows], np.float64)
    return model_calibration.margins(scores)


CALIBRATE_ON = ("proposed", "all")


def fit_kind_calibrations(rows: list[dict], model_calibration, on: str = "proposed") -> dict:
    """Per drive kind, a Platt map of the kept rule's margin to the closures' truth (calibration.fit_platt), fitted
    on ``on``: "proposed", the closures MapClosures proposed on KISS-SLAM's own maps (what the gate judges in use;
    the planted closures are ground-truth-built maps, and their look-alikes are over-represented against what
    MapClosures proposes), or, for a kind whose proposals are not both right and false, on all its closures;
    "all", every closure, planted too."""
    from dpcr_ros.calibration import fit_platt

    fitted = {}
    for kind in sorted({r["kind"] for r in rows}):
        mine = [r for r in rows if r["kind"] == kind]
        proposed = [r for r in mine if r["source"] == "proposed"]
        if on == "proposed" and len({bool(r["right"]) for r in proposed}) == 2:
            mine = proposed
        elif on == "proposed":
            print(f"{kind}: the proposals are not both right and false; its calibration is fitted on all its "
                  "closures, planted too", file=sys.stderr)
        fitted[kind] = fit_platt(kept_margins(mine, model_calibration), np.array([r["right"] for r in mine]))
    return fitted


def recalibrated(rows: list[dict], model_calibration, calibrations: dict) -> list[dict]:
    """The rows with selection / published in the gate's units (each kind's map of the model's margin)."""
    moved = []
    for r in rows:
        calibration = calibrations[r["kind"]]
        moved.append({**r, **{key: float(calibration.scores(model_calibration.margins(r[key])))
                              for key in ("selection", "published")}})
    return moved


def reliability(rows: list[dict], model_calibration, calibrations: dict, out: Path, bins: int = 5) -> str:
    """Per kind, the gate's confidence against how often closures at that confidence were right (equal-count
    bins), as a table and reliability.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted({r["kind"] for r in rows})
    lines = ["| kind | bin | closures | mean confidence | right |", "|---|---|---|---|---|"]
    figure, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 4.5), squeeze=False)
    for axis, kind in zip(axes[0], kinds):
        mine = [r for r in rows if r["kind"] == kind]
        confidence = calibrations[kind].scores(kept_margins(mine, model_calibration)) if kind in calibrations \
            else np.array([min(r["selection"], r["published"]) for r in mine])
        right = np.array([r["right"] for r in mine], float)
        order = np.argsort(confidence)
        points = []
        for k, chunk in enumerate(np.array_split(order, min(bins, len(order)))):
            if len(chunk):
                points.append((confidence[chunk].mean(), right[chunk].mean()))
                lines.append(f"| {kind} | {k + 1} | {len(chunk)} | {points[-1][0]:.3f} | {points[-1][1]:.2f} |")
        ece = sum(len(c) * abs(confidence[c].mean() - right[c].mean())
                  for c in np.array_split(order, min(bins, len(order))) if len(c)) / max(1, len(order))
        lines.append(f"| {kind} | ECE | {len(order)} | | {ece:.3f} |")
        axis.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
        axis.plot(*zip(*points), marker="o")
        axis.set_title(f"{kind} drives: {len(order)} closures, ECE {ece:.3f}")
        axis.set_xlabel("gate confidence")
        axis.set_ylabel("share right")
    figure.tight_layout()
    _write_atomic(out / "reliability.png", lambda name: figure.savefig(name, dpi=100, format="png"))
    return "\n".join(lines)


def held_out_rows(folders: list[str]) -> list[dict]:
    """Checked proposals of slam_loop_closure.py's saved dpcr runs (any guard), as closure rows."""
    rows = []
    for folder in folders:
        for path in sorted(Path(folder).glob("*_dpcr*.json")):
            drive = path.name.split("_dpcr")[0]
            kind = "indoor" if drive.startswith("corridors") else "outdoor"
            for p in json.loads(path.read_text())["proposals"]:
                if p["checked"] and "selection" in p.get("details", {}):
                    rows.append({"drive": drive, "kind": kind, "right": p["correct"],
                                 "selection": p["details"]["selection"], "published": p["details"]["published"]})
    return rows


def threshold_above(false_scores, floor: float = 0.0) -> float:
    """The threshold rule: MARGIN above the highest false closure's score, at least ``floor``."""
    return max(float(np.max(false_scores)) + MARGIN, floor)


def fit(rows: list[dict], floor: float = 0.0) -> dict:
    """Per accept rule: the highest false closure's score, the threshold (it plus MARGIN, at least ``floor``) and
    the right closures it accepts."""
    summary = {"right": sum(r["right"] for r in rows), "false": sum(not r["right"] for r in rows)}
    for rule in ACCEPT_RULES:
        right = np.array([r[rule] for r in rows if r["right"]])
        false = np.array([r[rule] for r in rows if not r["right"]])
        threshold = threshold_above(false, floor) if len(false) else float("nan")
        summary[rule] = {"highest_false": float(false.max()) if len(false) else None, "threshold": threshold,
                         "right_accepted": int((right >= threshold).sum())}
    return summary


def fit_veto(rows: list[dict], floor: float = 0.0) -> dict:
    """kiss_slam.ConsensusGate's veto threshold: above the highest score of a closure KISS-SLAM's own check accepted
    that is false by its transform (the planted look-alikes that fit: the proposals carry no stock decision), at
    least ``floor``; with the right closures the stock check accepted that it would veto."""
    kept = "selection_and_published"
    false = [r[kept] for r in rows if r.get("stock_accepted") and not r.get("stock_right")]
    right = [r[kept] for r in rows if r.get("stock_accepted") and r.get("stock_right")]
    if not false:
        return {"highest_false": None, "threshold": None, "stock_accepted_false": 0, "right_vetoed": 0}
    threshold = threshold_above(false, floor)
    return {"highest_false": float(max(false)), "threshold": threshold, "stock_accepted_false": len(false),
            "stock_accepted_right": len(right), "right_vetoed": int(sum(score < threshold for score in right)),
            "right_proposals_under": int(sum(r[kept] < threshold for r in rows
                                             if r["source"] == "proposed" and r["right"]))}


def summarise(rows: list[dict], drives: list, min_inliers: int, floor: float = 0.0) -> dict:
    """Prints the closures' scores as a table and returns the fit (fit, thresholds at least ``floor``) over all
    drives and per drive kind."""
    for r in rows:  # the score each accept rule compares (kiss_slam.ACCEPT_RULES)
        r["selection_and_published"] = min(r["selection"], r["published"])
    print("| drive | source | closure | inliers | right | selection | published | stock gate |\n"
          "|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: -r["published"]):
        stock = {True: "accepts", False: "refuses"}.get(r.get("stock_accepted"), "")
        if r.get("stock_accepted"):
            stock += " (right)" if r.get("stock_right") else " (false)"
        print(f"| {r['drive']} | {r['source']} | {r['name']} | {r['inliers'] or ''} | {'yes' if r['right'] else 'no'}"
              f" | {r['selection']:.3f} | {r['published']:.3f} | {stock} |")
    summary = {"drives": list(drives), "min_inliers": min_inliers, "floor": floor, **fit(rows, floor),
               "per_kind": {kind: fit([r for r in rows if r["kind"] == kind], floor)
                            for kind in sorted({r["kind"] for r in rows})},
               "veto": {kind: fit_veto([r for r in rows if r["kind"] == kind], floor)
                        for kind in sorted({r["kind"] for r in rows})},
               "planted_false_stock_accepted": sum(bool(r.get("stock_accepted")) and not r.get("stock_right")
                                                   for r in rows if r["source"] == "planted")}
    print(json.dumps(summary, indent=1))
    return summary


def write_thresholds(model_path: str, out_path: str, summary: dict, calibrations: dict | None = None) -> None:
    """A copy of the checkpoint at ``model_path`` with the kept rule's threshold per drive kind (and each kind's
    calibration, when fitted: the thresholds are then in its units)."""
    from dpcr_ros.checkpoint import read_checkpoint, write_payload

    kept = "selection_and_published"  # DecisionGate's default accept rule
    payload = read_checkpoint(model_path)
    # the kinds fitted here replace their entries; a kind not among these drives keeps what the checkpoint holds
    fitted_kinds = summary["per_kind"]
    stored = payload.get("local_map_calibration") or {}
    stored = {kind: values for kind, values in stored.items() if kind not in fitted_kinds}
    stored.update({kind: c.to_dict() for kind, c in (calibrations or {}).items()})
    payload.pop("local_map_calibration", None)
    if stored:
        payload["local_map_calibration"] = stored
    # a kind whose threshold keeps none of the held-out drives' right closures gets none: the gate refuses every
    # closure there (a threshold just above the false closures seen would still let an unseen one through)
    def kept_threshold(fitted: dict) -> float:
        return fitted[kept]["threshold"] if fitted[kept]["right_accepted"] else float("inf")

    _merge_per_kind(payload, "local_map_accept_threshold",
                    {kind: kept_threshold(fitted) for kind, fitted in fitted_kinds.items()})
    _merge_per_kind(payload, "local_map_accept_threshold_guarded",
                    {kind: kept_threshold(fitted) for kind, fitted in summary["guarded"].items()
                     if kind in fitted_kinds})
    _merge_per_kind(payload, "local_map_veto_threshold",
                    {kind: fitted["threshold"] for kind, fitted in summary["veto"].items()
                     if kind in fitted_kinds and fitted["threshold"] is not None})
    before = payload.get("local_map_accept_threshold_fitted_on") or {}
    per_kind = {kind: values for kind, values in (before.get("per_kind") or {}).items() if kind not in fitted_kinds}
    per_kind.update({kind: {"drives": [d for d in summary["drives"] if _kind_of_spec(d) == kind],
                            "right": fitted["right"], "false": fitted["false"],
                            "highest_false": fitted[kept]["highest_false"], "threshold": fitted[kept]["threshold"],
                            "right_accepted": fitted[kept]["right_accepted"],
                            "guarded": summary["guarded"].get(kind, {}).get(kept),
                            "veto": summary["veto"].get(kind),
                            "calibration": calibrations[kind].to_dict() if calibrations else None}
                     for kind, fitted in fitted_kinds.items()})
    payload["local_map_accept_threshold_fitted_on"] = {
        "drives": sorted(set(before.get("drives", [])) | set(summary["drives"])),
        "min_inliers": summary["min_inliers"], "accept_rule": kept, "per_kind": per_kind,
        "rule": f"per drive kind, the highest false closure's score plus {MARGIN} (in the units of the kind's "
                f"local_map_calibration when it has one, and then at least {summary['floor']}): every closure "
                "KISS-SLAM checked on the drives and their planted closures, right or false by the gate's "
                "transform (benchmarks/slam_gate_calibration.py); infinite (every closure refused) for a kind "
                "where that threshold accepts none of the right closures"}
    write_payload(out_path, payload)
    print(f"wrote {out_path} with local_map_accept_threshold {payload['local_map_accept_threshold']}")


def _merge_per_kind(payload: dict, key: str, values: dict) -> None:
    """``payload[key]`` (a value per drive kind) with ``values`` replacing their kinds' entries; an older
    checkpoint's single number there is dropped."""
    stored = payload.get(key)
    payload[key] = {**(stored if isinstance(stored, dict) else {}), **values}


def _kind_of_spec(spec: str) -> str:
    return "indoor" if spec.startswith("corridors") else "outdoor"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="slam_calibration")
    parser.add_argument("--drives", nargs="+", default=list(HELD_OUT_DRIVES))
    parser.add_argument("--model", default=None,
                        help="decision model checkpoint (default: the shipped street-map gate model, "
                             "kiss_slam.GATE_MODELS['outdoor'])")
    parser.add_argument("--min-inliers", type=int, default=MIN_INLIERS,
                        help="BEV inliers from which a proposal is checked (KISS-SLAM's default: 5)")
    parser.add_argument("--write", default=None, help="write a copy of the checkpoint with the fitted threshold")
    parser.add_argument("--calibrate", choices=("none", "platt"), default="none",
                        help="fit each kind's map of the model's margin first (module docstring)")
    parser.add_argument("--calibrate-on", choices=CALIBRATE_ON, default=CALIBRATE_ON[0],
                        help="the closures each kind's calibration is fitted on (fit_kind_calibrations)")
    parser.add_argument("--held-out", nargs="*", default=[],
                        help="folders of slam_loop_closure.py runs on other drives: the reliability there")
    args = parser.parse_args(argv)
    from dpcr_ros.integrations.kiss_slam import gate_model_path

    model_path = args.model or str(gate_model_path("outdoor"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in args.drives:
        key = cache_key([spec, LOCAL_MAP_M, args.min_inliers], model_path)
        path = out / f"{spec.replace(':', '_')}_{key}.json"
        if not path.exists():
            scored = score_drive(spec, model_path, args.min_inliers)
            _write_atomic(path, lambda name: Path(name).write_text(json.dumps(scored, indent=1)))
        rows.extend(json.loads(path.read_text()))
    calibrations = {}
    if args.calibrate == "platt":
        from dpcr_ros.scoring import load_decision_model

        model_calibration = load_decision_model(model_path).model.calibration
        calibrations = fit_kind_calibrations(rows, model_calibration, args.calibrate_on)
        print("per kind, the gate's calibration of the model's margin:",
              {kind: c.to_dict() for kind, c in calibrations.items()})
        rows = recalibrated(rows, model_calibration, calibrations)
    # calibrated, a confidence reads as the probability that the closure is right: accept from 0.5 (more likely
    # right than not), and above every false closure seen
    floor = CALIBRATED_FLOOR if calibrations else 0.0
    summary = summarise(rows, args.drives, args.min_inliers, floor)
    # behind the drift guard the model decides only the closures the guard lets through: the proposals whose
    # correction of the graph odometry's drift can explain (kiss_slam.DriftGuard, recorded with every proposal; the
    # planted closures have no graph, and all stay)
    guarded = [r for r in rows if (r.get("drift") or {}).get("within", True)]
    summary["guarded"] = {kind: fit([r for r in guarded if r["kind"] == kind], floor)
                          for kind in sorted({r["kind"] for r in guarded})}
    refused = [r for r in rows if r not in guarded]
    summary["guarded_refused"] = {"right": sum(r["right"] for r in refused), "false": sum(not r["right"] for r in refused)}
    print("behind the drift guard:", json.dumps(summary["guarded"], indent=1), "refused by it:",
          summary["guarded_refused"])
    _write_atomic(out / "summary.json", lambda name: Path(name).write_text(json.dumps(summary, indent=1)))
    if args.held_out:
        from dpcr_ros.scoring import load_decision_model

        print(reliability(held_out_rows(args.held_out), load_decision_model(model_path).model.calibration,
                          calibrations, out))
    if args.write:
        write_thresholds(model_path, args.write, summary, calibrations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
