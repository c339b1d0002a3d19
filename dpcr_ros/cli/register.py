"""``register``: register two cloud files with FPFH + SC2 (+ SVC + a scorer) and print the verdict.

    register source.ply target.ply --preset indoor --json verdict.json

Reads .ply / .pcd / .npy / .npz (clouds.load_cloud), runs ``pipeline.Verifier`` (voxel grid, FPFH, matching,
SC2-PCR, SVC, Algorithm 1 over the chosen scorer, refinement) and prints the selected hypothesis with its score,
its ICP refinement with the refined score (``--no-refine`` skips it), the published transform (source -> target)
and whether it is accepted, and the seconds spent in each stage. Its defaults are the node's (presets.py): the
preset's shipped decision model, its own accept threshold, and no sight-view constraint, since a viewpoint is
not known unless given. ``--svc`` assumes each cloud is expressed in its own sensor frame (the 3DMatch fragment /
KITTI scan convention: sensor at the origin, a pinhole camera looking along +z indoors, a spinning LiDAR
outdoors) and checks SVC with those viewpoints; never pass it when that is not true (docs/METHOD.md section 3).
Exit status: 0 when a hypothesis was selected, 1 when none survived, 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from dpcr_ros.errors import DpcrError
from dpcr_ros import files

from dpcr_ros.presets import SCORERS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="register", description="Register two cloud files with FPFH + SC2 (+ SVC + a scorer) and print the "
        "selected transform (source -> target), its score and the seconds spent in each stage. Defaults are the "
        "node's: the decision model, no SVC unless --svc says each cloud is in its own sensor frame.")
    parser.add_argument("source", type=Path, help="source cloud file (.ply, .pcd, .npy, .npz), metres")
    parser.add_argument("target", type=Path, help="target cloud file")
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor",
                        help="indoor (default): 3DMatch-like RGB-D fragments, 5 cm voxel; outdoor: KITTI-like "
                             "LiDAR scans, 30 cm voxel")
    parser.add_argument("--voxel", type=float, default=None, metavar="M",
                        help="voxel size in metres (FPFH radii scale with it); default: the preset's")
    parser.add_argument("--scorer", choices=SCORERS, default="decision",
                        help="how Algorithm 1 scores hypotheses: the decision model (default, as the node), SC2's "
                             "inlier count, ICP fitness, truncated chamfer, LIO-SAM's / KISS-SLAM's loop checks")
    parser.add_argument("--model", type=Path, default=None,
                        help="decision model checkpoint for --scorer decision (default: the preset's shipped model)")
    parser.add_argument("--svc", action=argparse.BooleanOptionalAction, default=False,
                        help="check the sight-view constraint, assuming each cloud is in its own sensor frame "
                             "(default: off, as the node without viewpoints)")
    parser.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                        help="refine the selected hypothesis by coarse-to-fine point-to-plane ICP and re-score it "
                             "with the same scorer (default: the preset's RefinementConfig.enabled)")
    parser.add_argument("--max-kept", type=int, default=None, metavar="M",
                        help="hypotheses kept after SVC and scored (the paper's m); default: the preset's")
    parser.add_argument("--transform-gt", type=Path, default=None, metavar="FILE",
                        help="optional 4 x 4 ground truth (.npy or text) to print RE / TE against")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the verdict as JSON")
    parser.add_argument("--device", default="cpu",
                        help="torch device for SC2 and the decision model: cpu (default), cuda")
    return parser


def _verifier_config(args: argparse.Namespace):
    from dpcr_ros import presets

    if args.voxel is not None and not (math.isfinite(args.voxel) and args.voxel > 0):
        raise DpcrError(f"--voxel must be a distance > 0 m, got {args.voxel}")
    return presets.verifier_config(args.preset, args.voxel or 0.0, args.max_kept or 0, args.device, args.svc,
                                   None if args.refine is None else {"enabled": args.refine})


def _viewpoints(args: argparse.Namespace):
    if not args.svc:
        return None, None
    from dpcr_ros.svc import Viewpoint

    make = Viewpoint.spherical if args.preset == "outdoor" else Viewpoint.pinhole
    return make(), make()


def _load_transform(path: Path) -> np.ndarray:
    from dpcr_ros.geometry import validate_transform

    try:
        matrix = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path)
    except (OSError, ValueError) as error:
        raise DpcrError(f"ground truth {path} could not be read: {error}") from error
    return validate_transform(np.asarray(matrix, dtype=np.float64).reshape(-1)[:16].reshape(4, 4)
                              if np.size(matrix) == 16 else matrix, name=f"ground truth in {path}")


def run(args: argparse.Namespace) -> dict:
    """Load, verify, and return the report (a JSON-ready dict)."""
    from dpcr_ros.clouds import load_cloud
    from dpcr_ros.pipeline import Verifier

    from dpcr_ros import presets

    config = _verifier_config(args)
    started = time.perf_counter()
    source, target = load_cloud(args.source), load_cloud(args.target)
    load_s = time.perf_counter() - started
    scorer = presets.make_scorer(args.scorer, config, args.preset, args.model, args.device)
    config = presets.with_thresholds(config, scorer)  # the scorer's own accept threshold; the early stop at it
    source_viewpoint, target_viewpoint = _viewpoints(args)
    verdict = Verifier(config, scorer).verify(source, target, source_viewpoint=source_viewpoint,
                                              target_viewpoint=target_viewpoint)
    selection = verdict.selection
    index = selection.index
    report = {
        "source": str(args.source), "target": str(args.target), "preset": args.preset,
        "voxel_m": config.features.voxel_m, "scorer": getattr(scorer, "name", args.scorer),
        "svc": config.use_svc and source_viewpoint is not None,
        "points": {"source": int(len(source)), "target": int(len(target))},
        "selected_index": index,
        # the published transform and score: the refinement's when it was published, else the selection's
        "transform": None if verdict.transform is None else np.asarray(verdict.transform).tolist(),
        "score": _number(verdict.score),
        "selection": {"transform": None if selection.transform is None else np.asarray(selection.transform).tolist(),
                      "score": _number(selection.score)},
        "refinement": _refinement_report(verdict.refinement),
        # The accept threshold is a calibrated probability: it means something for the decision model only.
        # an accept decision only where the threshold means something: the decision model's calibrated one, a SLAM
        # stack's own gate
        "accepted": bool(verdict.accepted) if presets.has_own_threshold(scorer) else None,
        "inlier_count": (None if index is None or verdict.inlier_counts is None
                         else int(verdict.inlier_counts[index])),
        "early_stopped": bool(selection.early_stopped),
        "counts": {key: int(value) for key, value in verdict.counts.items()},
        "timings_s": {"load": load_s, **{key: float(value) for key, value in verdict.timings_s.items()}},
    }
    if args.transform_gt is not None and selection.transform is not None:
        from dpcr_ros.geometry import transform_errors

        transform_gt = _load_transform(args.transform_gt)
        for part, transform in ((report, verdict.transform), (report["selection"], selection.transform),
                                (report["refinement"], None if verdict.refinement is None
                                 else verdict.refinement.transform)):
            if transform is not None:
                re_deg, te_m = transform_errors(transform, transform_gt)
                part["re_deg"], part["te_m"] = float(re_deg), float(te_m)
    return report


def _number(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def _refinement_report(refinement) -> dict | None:
    if refinement is None:
        return None
    return {"transform": np.asarray(refinement.transform).tolist(), "score": _number(refinement.score),
            "published": bool(refinement.published), "fitness": float(refinement.fitness),
            "inlier_rmse_m": float(refinement.inlier_rmse_m), "correction_deg": float(refinement.correction_deg),
            "correction_m": float(refinement.correction_m), "seconds": float(refinement.seconds)}


def _decision_text(accepted: bool | None) -> str:
    if accepted is None:
        return "no accept decision (the score of a rule-based scorer is not calibrated)"
    # a published refinement needs the unrefined score to reach the threshold too (RefinementConfig.lifts_accept)
    return "ACCEPTED" if accepted else "REJECTED (score, or the unrefined score, below the accept threshold)"


def _errors_text(part: dict) -> str:
    return f" (RE {part['re_deg']:.3f} deg, TE {100 * part['te_m']:.2f} cm)" if "re_deg" in part else ""


def format_report(report: dict) -> str:
    lines = [f"source {report['source']} ({report['points']['source']} points) -> target {report['target']} "
             f"({report['points']['target']} points); preset {report['preset']}, voxel {report['voxel_m']:.3f} m, "
             f"scorer {report['scorer']}, SVC {'on' if report['svc'] else 'off'}"]
    counts = report["counts"]
    lines.append(f"hypotheses {counts.get('hypotheses', 0)}, invalid {counts.get('invalid', 0)}, "
                 f"rejected by SVC {counts.get('svc_rejected', 0)}, kept {counts.get('after_svc', 0)}, "
                 f"scored {counts.get('scored', 0)}")
    if report["transform"] is None:
        lines.append("no hypothesis survived: nothing selected")
    else:
        refinement = report["refinement"]
        lines.append(f"selected hypothesis #{report['selected_index']} (SC2 inliers {report['inlier_count']}), "
                     f"unrefined score {report['selection']['score']}{_errors_text(report['selection'])}"
                     f"{' (early stop)' if report['early_stopped'] else ''}")
        if refinement is None:
            lines.append("refinement: off")
        else:
            lines.append(f"refined (ICP): score {refinement['score']}{_errors_text(refinement)}, fitness "
                         f"{refinement['fitness']:.3f}, inlier RMSE {100 * refinement['inlier_rmse_m']:.2f} cm, moved "
                         f"{refinement['correction_deg']:.3f} deg / {100 * refinement['correction_m']:.2f} cm, "
                         f"{'published' if refinement['published'] else 'NOT published (the unrefined one is)'}")
        published = "refined" if refinement is not None and refinement["published"] else "unrefined"
        lines.append(f"published: {published}, score {report['score']}, {_decision_text(report['accepted'])}")
        lines.append("transform (source -> target):")
        lines += ["  " + " ".join(f"{value:+.6f}" for value in row) for row in report["transform"]]
    if "re_deg" in report:
        lines.append(f"against ground truth: RE {report['re_deg']:.3f} deg, TE {report['te_m'] * 100:.2f} cm")
    lines.append("seconds per stage: " + ", ".join(f"{stage} {seconds:.3f}"
                                                   for stage, seconds in report["timings_s"].items()))
    return "\n".join(lines)


def _write_json(path: Path, report: dict) -> None:
    files.write_json(path, report, indent=2)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = run(args)
    except DpcrError as error:
        print(f"register: error: {error}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json is not None:
        _write_json(args.json, report)
    return 0 if report["transform"] is not None else 1


if __name__ == "__main__":
    sys.exit(main())
