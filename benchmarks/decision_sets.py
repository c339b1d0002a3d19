"""The decision on sets of pairs, several models and SC2's inlier count side by side on the same hypotheses: the
figures the decision model is judged by (old model beside new, simulated beside real).

    python benchmarks/decision_sets.py --preset outdoor --sets real_kitti=real_outdoor/held_out \
        real_shared=real_lidar_val sim=sim_outdoor_test --models old=dpcr_ros/weights/decision_kpcnn_outdoor.pt \
        new=runs/outdoor/calibrated.pt --out decision_outdoor [--cache cache_outdoor]

Per pair: the front end of the preset (voxel grid, FPFH, SC2) once, its first ``--max-kept`` hypotheses in SC2's
order (SVC off: as a node given no viewpoints; ``--svc`` keeps the first m that SVC passes), labelled by the
preset's criterion (a false loop's are all wrong). Every model scores the same hypotheses. Per set and scorer:

* pooled over all hypotheses: ROC-AUC, share of the correct ones kept at 1 % false accepts (each scorer at its own
  threshold on this set: a threshold-free comparison), ECE (15 equal-width bins) for the models;
* Algorithm 1 at the model's own accept threshold (the early stop at it): correct selections accepted by the pair's
  overlap (>= 25 %, below), wrong selections accepted (share of the overlapping pairs), the near misses among them
  (wrong by at most 3 x the criterion), false loops accepted;
* seconds of scoring per pair, and the share of hypotheses the network did not score (duplicates of a scored one,
  selection.SharedScores as the node runs it; pruned by the model's cascade).

``--compare-cascade`` adds, for a model with a cascade, the same model without it ("NAME (no cascade)"): what the
speed-up costs. ``--no-shared-scores`` scores every hypothesis (duplicates too).

SC2's inlier count selects the best of m (its top-1 is SC2's first hypothesis); it has no accept threshold. Writes
``decision_sets.md``, ``decision_sets.json`` and a reliability diagram per set (``reliability_<set>.png``).
``--cache`` keeps each pair's hypotheses (``<cache>/<set>/<pair>.npz``) so that later runs score the same ones.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files, metrics, presets
from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.errors import DegenerateCorrespondencesError
from dpcr_ros.evaluate.pairs import load_pair_list
from dpcr_ros.features import Correspondences
from dpcr_ros.scoring import load_decision_model
from dpcr_ros.pipeline import VerifierConfig, fpfh_sc2_hypotheses
from dpcr_ros.selection import choose
from dpcr_ros.svc import SightViewConstraint

OVERLAP_BAND = 0.25


def front_end(pair, config: VerifierConfig, cache: Path | None) -> dict:
    """The pair's voxelised clouds, its FPFH matches, its hypotheses in SC2's order and their inlier counts
    (cached)."""
    source = voxel_downsample(pair.source, config.features.voxel_m)
    target = voxel_downsample(pair.target, config.features.voxel_m)
    path = None if cache is None else cache / f"{pair.name.replace('/', '__')}.npz"
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as stored:
            if "matches" in stored.files:  # caches of earlier versions lack the matches: made again
                return {"source": source, "target": target, "hypotheses": stored["hypotheses"],
                        "inlier_counts": stored["inlier_counts"], "front_end_s": float(stored["front_end_s"]),
                        "correspondences": _correspondences(source, target, stored["matches"])}
    began = time.perf_counter()
    origins = [None if v is None else v.pose[:3, 3] for v in (pair.source_viewpoint, pair.target_viewpoint)]
    try:
        found, generated = fpfh_sc2_hypotheses(source, target, config.features, config.sc2, "cpu", *origins)
        hypotheses, inlier_counts = generated.hypotheses, np.asarray(generated.inlier_counts, np.float64)
        matches = np.stack([found.source_indices, found.target_indices], axis=1)
    except DegenerateCorrespondencesError:
        hypotheses, inlier_counts, matches = np.zeros((0, 4, 4)), np.zeros(0), np.zeros((0, 2), np.int64)
    seconds = time.perf_counter() - began
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f".{path.stem}.tmp.npz")
        np.savez(temporary, hypotheses=hypotheses, inlier_counts=inlier_counts, front_end_s=seconds, matches=matches)
        os.replace(temporary, path)
    return {"source": source, "target": target, "hypotheses": hypotheses, "inlier_counts": inlier_counts,
            "front_end_s": seconds, "correspondences": _correspondences(source, target, matches)}


def _correspondences(source: np.ndarray, target: np.ndarray, matches: np.ndarray) -> Correspondences:
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    return Correspondences(source[matches[:, 0]], target[matches[:, 1]], matches[:, 0], matches[:, 1])


def kept_hypotheses(pair, data: dict, config: VerifierConfig, max_kept: int, use_svc: bool) -> np.ndarray:
    """Indices of the first ``max_kept`` hypotheses (that SVC passes, with ``use_svc`` and both viewpoints)."""
    count = len(data["hypotheses"])
    if not (use_svc and pair.source_viewpoint is not None and pair.target_viewpoint is not None) or count == 0:
        return np.arange(min(count, max_kept))
    svc = SightViewConstraint(data["source"], data["target"], pair.source_viewpoint, pair.target_viewpoint,
                              config.svc)
    _, passes = svc.check(data["hypotheses"])
    return np.flatnonzero(passes)[:max_kept]


NEAR_MISS_FACTOR = 3.0  # a wrong selection within this many times the criterion is a near miss


def run_set(pairs: list, models: dict, config: VerifierConfig, criterion, max_kept: int, use_svc: bool,
            cache: Path | None, shared_scores: bool = True) -> dict:
    from tqdm import tqdm

    from dpcr_ros.geometry import transform_errors
    from dpcr_ros.selection import SharedScores

    rows = {name: {"scores": [], "labels": [], "selected": [], "seconds": [], "unscored": [0, 0]}
            for name in [*models, "inlier count"]}
    for pair in tqdm(pairs, desc="pairs", unit="pair"):
        data = front_end(pair, config, cache)
        kept = kept_hypotheses(pair, data, config, max_kept, use_svc)
        hypotheses = data["hypotheses"][kept]
        labels = (np.zeros(len(kept), bool) if pair.false_loop or len(kept) == 0
                  else criterion.labels(hypotheses, pair.transform_gt))
        for name, scorer in models.items():
            began = time.perf_counter()
            scores = np.zeros(0)
            if len(kept):
                raw = scorer.for_pair(data["source"], data["target"], data["correspondences"])
                pair_scorer = (SharedScores(raw, config.duplicate_re_deg, config.duplicate_te_m) if shared_scores
                               else raw)
                scores = pair_scorer.score(hypotheses)
                rows[name]["unscored"][0] += getattr(pair_scorer, "duplicates", 0) + getattr(raw, "pruned", 0)
                rows[name]["unscored"][1] += len(kept)
            seconds = time.perf_counter() - began
            threshold = presets.own_accept_threshold(scorer)
            chosen = choose(scores, np.arange(len(kept)), threshold) if len(kept) else None
            near = False
            if chosen is not None and not pair.false_loop and not labels[chosen]:
                re_deg, te_m = transform_errors(hypotheses[chosen], pair.transform_gt)
                near = bool(re_deg <= NEAR_MISS_FACTOR * criterion.max_re_deg
                            and te_m <= NEAR_MISS_FACTOR * criterion.max_te_m)
            rows[name]["selected"].append({"score": np.nan if chosen is None else float(scores[chosen]),
                                           "correct": chosen is not None and bool(labels[chosen]),
                                           "accepted": chosen is not None and bool(scores[chosen] >= threshold),
                                           "near_miss": near})
            rows[name]["scores"].append(scores)
            rows[name]["labels"].append(labels)
            rows[name]["seconds"].append(seconds)
        counts = data["inlier_counts"][kept]
        chosen = int(np.argmax(counts)) if len(kept) else None
        rows["inlier count"]["selected"].append({"score": np.nan if chosen is None else float(counts[chosen]),
                                                 "correct": chosen is not None and bool(labels[chosen]),
                                                 "accepted": None})
        rows["inlier count"]["scores"].append(counts)
        rows["inlier count"]["labels"].append(labels)
        rows["inlier count"]["seconds"].append(0.0)
    overlapping = np.array([not pair.false_loop for pair in pairs])
    high = overlapping & np.array([pair.overlap >= OVERLAP_BAND for pair in pairs])
    figures = {"pairs": len(pairs), "false_loops": int((~overlapping).sum()), "high_overlap_pairs": int(high.sum())}
    for name, row in rows.items():
        scores, labels = np.concatenate(row["scores"]), np.concatenate(row["labels"]).astype(bool)
        entry = {"hypotheses": int(len(labels)), "correct_hypotheses": int(labels.sum()),
                 "scoring_s_per_pair": float(np.mean(row["seconds"]))}
        if 0 < labels.sum() < len(labels):
            entry["roc_auc"] = metrics.roc_auc(scores, labels)
            entry["kept_at_1pct_false_accepts"] = metrics.accepted_at_false_accept_rate(scores, labels)[0]
        correct = np.array([s["correct"] for s in row["selected"]])
        entry["rr"] = float(correct[overlapping].mean()) if overlapping.any() else np.nan
        if name in models:
            accepted = np.array([s["accepted"] for s in row["selected"]])
            entry["ece"] = metrics.expected_calibration_error(scores, labels)
            entry["reliability"] = {k: v.tolist() for k, v in metrics.reliability_bins(scores, labels).items()}
            entry["accept_threshold"] = presets.own_accept_threshold(models[name])
            entry["correct_accepted_high"] = [int((high & correct & accepted).sum()), int((high & correct).sum())]
            low = overlapping & ~high
            entry["correct_accepted_low"] = [int((low & correct & accepted).sum()), int((low & correct).sum())]
            entry["wrong_selections_accepted"] = [int((overlapping & ~correct & accepted).sum()),
                                                  int(overlapping.sum())]
            near = np.array([s["near_miss"] for s in row["selected"]])
            entry["near_misses_accepted"] = [int((near & accepted).sum()), int(overlapping.sum())]
            entry["unscored_share"] = row["unscored"][0] / max(1, row["unscored"][1])
            entry["false_loops_accepted"] = [int((~overlapping & accepted).sum()), int((~overlapping).sum())]
            selected_scores = np.array([s["score"] for s in row["selected"]], np.float64)
            entry["false_loop_selection_scores"] = sorted(  # how far each false loop is from the threshold
                (float(v) for v in selected_scores[~overlapping] if np.isfinite(v)), reverse=True)
            entry["pooled"] = (scores, labels)
        figures[name] = entry
    return figures


def _ratio(pair) -> str:
    return f"{pair[0]} / {pair[1]}"


def markdown(results: dict, criterion, max_kept: int, use_svc: bool) -> str:
    lines = [f"Criterion {criterion.describe()}; first {max_kept} SC2 hypotheses per pair, SVC "
             f"{'on' if use_svc else 'off'}; kept at 1 % false accepts: share of the correct hypotheses scored at or "
             f"above the threshold that lets 1 % of the wrong ones through, pooled over the set.", ""]
    for set_name, figures in results.items():
        lines += [f"### {set_name}: {figures['pairs']} pairs ({figures['false_loops']} false loops, "
                  f"{figures['high_overlap_pairs']} overlapping pairs with overlap >= {OVERLAP_BAND:.0%})", "",
                  "| scorer | ROC-AUC | kept at 1 % FA | ECE | RR | accept threshold | correct sel. accepted, overlap "
                  f">= {OVERLAP_BAND:.0%} | below | wrong sel. accepted | near misses accepted | false loops accepted "
                  "| scoring s / pair | not scored by the network |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, f in figures.items():
            if not isinstance(f, dict):
                continue
            model = "ece" in f
            lines.append(
                f"| {name} | {f.get('roc_auc', np.nan):.3f} | {100 * f.get('kept_at_1pct_false_accepts', np.nan):.1f} % | "
                + (f"{f['ece']:.3f} | " if model else "- | ") + f"{100 * f['rr']:.1f} % | "
                + (f"{f['accept_threshold']:.3f} | {_ratio(f['correct_accepted_high'])} | "
                   f"{_ratio(f['correct_accepted_low'])} | {_ratio(f['wrong_selections_accepted'])} | "
                   f"{_ratio(f['near_misses_accepted'])} | "
                   f"{_ratio(f['false_loops_accepted'])} | " if model else "- | - | - | - | - | - | ")
                + f"{f['scoring_s_per_pair']:.2f} | "
                + (f"{100 * f['unscored_share']:.0f} % |" if model else "- |"))
        lines.append("")
    return "\n".join(lines)


def plot_reliability(figures: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 5))
    axis.plot([0, 1], [0, 1], color="grey", linestyle="--", label="perfect")
    for name, f in figures.items():
        if isinstance(f, dict) and "reliability" in f:
            bins = f["reliability"]
            centres = np.asarray(bins["mean_score"], np.float64)
            observed = np.asarray(bins["fraction_correct"], np.float64)
            shown = np.asarray(bins["counts"]) > 0
            axis.plot(centres[shown], observed[shown], marker="o", label=f"{name} (ECE {f['ece']:.3f})")
    axis.set_xlabel("score")
    axis.set_ylabel("share correct")
    axis.set_title(title)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor")
    parser.add_argument("--sets", nargs="+", required=True, metavar="NAME[@MAX]=PAIRS",
                        help="pair folders (data.pairs specs) by name; @MAX: at most MAX pairs of that set (every "
                             "len / MAX-th), else --max-pairs")
    parser.add_argument("--models", nargs="+", required=True, metavar="NAME=CHECKPOINT")
    parser.add_argument("--max-kept", type=int, default=100)
    parser.add_argument("--max-pairs", type=int, default=0, help="at most this many pairs per set (0: all)")
    parser.add_argument("--svc", action="store_true")
    parser.add_argument("--compare-cascade", action="store_true",
                        help="also score each model that has a cascade without it")
    parser.add_argument("--no-shared-scores", action="store_true",
                        help="score every hypothesis (the node scores a near duplicate of a scored one once)")
    parser.add_argument("--cache", type=Path, help="folder keeping each pair's hypotheses")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = presets.verifier_config(args.preset)
    criterion = presets.criterion(args.preset)
    models = {}
    for item in args.models:
        name, _, path = item.partition("=")
        models[name] = load_decision_model(path)
        if args.compare_cascade and models[name].cascade is not None:
            models[f"{name} (no cascade)"] = load_decision_model(path)
            models[f"{name} (no cascade)"].cascade = None
    results = {}
    args.out.mkdir(parents=True, exist_ok=True)
    for item in args.sets:
        name, _, folder = item.partition("=")
        name, _, most = name.partition("@")
        most = int(most) if most else args.max_pairs
        pairs = load_pair_list(folder)
        if most:
            pairs = pairs[:: max(1, len(pairs) // most)][:most]
        cache = None if args.cache is None else args.cache / f"{args.preset}_{name}"
        results[name] = run_set(pairs, models, config, criterion, args.max_kept, args.svc, cache,
                                not args.no_shared_scores)
        plot_reliability(results[name], args.out / f"reliability_{name}.png", f"{name} ({args.preset})")
    text = markdown(results, criterion, args.max_kept, args.svc)
    print(text)
    for figures in results.values():
        for f in figures.values():
            if isinstance(f, dict):
                f.pop("pooled", None)
    files.write_text(args.out / "decision_sets.md", text)
    files.write_text(args.out / "decision_sets.json", json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
