"""How far a decision model's score moves under changes far inside the criterion: a right pose jittered, and the
same pair on another grid alignment. Models side by side on the same pairs, in one run.

    python benchmarks/score_stability.py --preset outdoor --pairs real_outdoor/held_out \
        --models v2=dpcr_ros/weights/decision_kpcnn_outdoor.pt v3=runs/outdoor_v3/calibrated.pt --out stability

Per pair that overlaps (false loops have no right pose), at its ground truth:

* **jitter**: the ground truth and ``--copies`` copies of it perturbed by ``--jitter-deg`` about a random axis
  and ``--jitter-m`` in a random direction (defaults per preset: 0.5 deg / 5 cm LiDAR, 0.5 deg / 2 cm RGB-D, a
  tenth of the criterion or less), scored on the pair's voxelised clouds with the pair's FPFH matches;
* **shift**: both clouds moved by the same random offset within the model's first cell, ``--shifts`` times,
  voxelised again and matched again (the same geometry on another alignment of every grid), the ground truth
  carried along; each scored once.

The spread of a pair is the largest score minus the smallest. The table gives, per model and test, the median
and largest spread and the share of pairs within 0.05, over all pairs and over the pairs whose ground truth does
not score above 0.99 (a saturated score hides what it does). Writes ``score_stability.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files, presets
from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.errors import DegenerateCorrespondencesError
from dpcr_ros.evaluate.pairs import load_pair_list
from dpcr_ros.features import find_correspondences
from dpcr_ros.geometry import make_transform, perturb_transform
from dpcr_ros.pipeline import VerifierConfig
from dpcr_ros.scoring import ScoringViews, load_decision_model

JITTER = {"outdoor": (0.5, 0.05), "indoor": (0.5, 0.02)}
WITHIN = 0.05
SATURATED = 0.99


def pair_spreads(pair, models: dict, config: VerifierConfig, copies: int, jitter: tuple[float, float], shifts: int,
                 rng: np.random.Generator) -> dict:
    """Per model: the ground truth's score and the spread under jitter and under shifts."""
    voxel = config.features.voxel_m
    source, target = voxel_downsample(pair.source, voxel), voxel_downsample(pair.target, voxel)
    matches = find_correspondences(source, target, config.features)
    truth = np.asarray(pair.transform_gt, np.float64)
    poses = np.stack([truth] + [perturb_transform(truth, jitter[0], jitter[1], rng) for _ in range(copies)])
    units = [rng.uniform(0.0, 1.0, size=3) for _ in range(shifts)]  # offsets as shares of a model's first cell
    results = {}
    for name, scorer in models.items():
        jittered = scorer.for_pair(source, target, matches).score(poses)
        cell = scorer.model.config.network.cell_m(0) / scorer.model.config.scale
        moved_scores = []
        for unit in units:
            offset = unit * cell
            moved_source = voxel_downsample(pair.source + offset, voxel)
            moved_target = voxel_downsample(pair.target + offset, voxel)
            try:
                moved_matches = find_correspondences(moved_source, moved_target, config.features)
            except DegenerateCorrespondencesError:
                continue
            carried = make_transform(np.eye(3), offset) @ truth @ make_transform(np.eye(3), -offset)
            moved_scores.append(float(scorer.for_pair(moved_source, moved_target, moved_matches)
                                      .score(carried[None])[0]))
        results[name] = {"truth": float(jittered[0]), "jitter": float(np.ptp(jittered)),
                         "shift": float(np.ptp(moved_scores)) if moved_scores else float("nan"),
                         "jitter_scores": jittered.round(4).tolist(), "shift_scores": np.round(moved_scores, 4).tolist()}
    return results


def summary(rows: list[dict], models: list[str]) -> list[dict]:
    table = []
    for name in models:
        for test in ("jitter", "shift"):
            for subset, chosen in (("all", rows), ("not saturated", [r for r in rows if r[name]["truth"] <= SATURATED])):
                spreads = np.array([r[name][test] for r in chosen if np.isfinite(r[name][test])])
                table.append({"model": name, "test": test, "pairs": subset, "count": int(len(spreads)),
                              "median": float(np.median(spreads)) if len(spreads) else float("nan"),
                              "max": float(spreads.max()) if len(spreads) else float("nan"),
                              "within": float((spreads <= WITHIN).mean()) if len(spreads) else float("nan")})
    return table


def markdown(table: list[dict], header: str) -> str:
    lines = [header, "", f"| model | test | pairs | count | median spread | largest spread | within {WITHIN} |",
             "|---|---|---|---|---|---|---|"]
    for row in table:
        lines.append(f"| {row['model']} | {row['test']} | {row['pairs']} | {row['count']} | {row['median']:.3f} | "
                     f"{row['max']:.3f} | {100 * row['within']:.0f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="outdoor")
    parser.add_argument("--pairs", nargs="+", required=True, help="pair folders (evaluate --pairs layout)")
    parser.add_argument("--models", nargs="+", required=True, metavar="NAME=CHECKPOINT[@VIEWS]",
                        help="checkpoints; @VIEWS scores every pose in that many views (scoring.ScoringViews)")
    parser.add_argument("--max-pairs", type=int, default=30, help="at most this many overlapping pairs per folder")
    parser.add_argument("--copies", type=int, default=24)
    parser.add_argument("--shifts", type=int, default=8)
    parser.add_argument("--jitter-deg", type=float)
    parser.add_argument("--jitter-m", type=float)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    config = presets.verifier_config(args.preset)
    jitter = (args.jitter_deg if args.jitter_deg is not None else JITTER[args.preset][0],
              args.jitter_m if args.jitter_m is not None else JITTER[args.preset][1])
    models = {}
    for name, _, spec in (item.partition("=") for item in args.models):
        path, _, views = spec.partition("@")
        models[name] = load_decision_model(path)
        models[name].views = ScoringViews(int(views)) if views else None
    rng = np.random.default_rng(args.seed)
    rows = []
    for folder in args.pairs:
        pairs = [pair for pair in load_pair_list(folder) if not pair.false_loop]
        pairs = pairs[:: max(1, len(pairs) // args.max_pairs)][:args.max_pairs]
        for pair in tqdm(pairs, desc=Path(folder).name, unit="pair"):
            rows.append({"pair": pair.name, "overlap": float(pair.overlap),
                         **pair_spreads(pair, models, config, args.copies, jitter, args.shifts, rng)})
    table = summary(rows, list(models))
    header = (f"Score spread (largest minus smallest score) of a pair's right pose: jitter {jitter[0]:g} deg / "
              f"{100 * jitter[1]:g} cm ({args.copies} copies), shift of both clouds within the first cell "
              f"({args.shifts} offsets); {len(rows)} pairs of {', '.join(Path(f).name for f in args.pairs)}, "
              f"preset {args.preset}. Not saturated: the ground truth scores at most {SATURATED}.")
    text = markdown(table, header)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    files.write_text(args.out / "score_stability.md", text)
    files.write_text(args.out / "score_stability.json", json.dumps({"table": table, "pairs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
