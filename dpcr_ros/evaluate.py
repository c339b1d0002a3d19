"""`evaluate`: the decision model on labelled merged clouds (paper Table 1) and on registration pairs (Algorithm 1).

    evaluate --checkpoint RUN/best.pt --data DATASET_DIR [--split validation|all] --out REPORT_DIR
    evaluate --checkpoint RUN/best.pt --pairs ../shared/data/manifest.json --out REPORT_DIR

Labelled merged clouds: Table 1 (correct / wrong / average accuracy at 0.5), the confusion matrix at 0.5, a score
histogram per class and a precision-recall curve; written as report.md, report.json, scores_histogram.png,
precision_recall.png. Registration pairs: one SC2 hypothesis list per pair (dpcr_ros.pipeline.Verifier), then every
scorer (decision model, inlier count, ICP fitness, Chamfer) selects from the same list; RR, mean RE / TE of the
successful pairs, Top-m RR, time per pair and the pooled decision figures of dpcr_ros.metrics (ROC-AUC, share of
correct hypotheses accepted at 1 % false accepts), in one table. With ``--refine``, the decision model's choice is
also refined (dpcr_ros.refinement) and re-scored, and its row "<model> + refinement" (RR, RE / TE, accepts) stands
beside the unrefined one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files
from dpcr_ros.errors import CheckpointError, DatasetError, DpcrError
from dpcr_ros import metrics
from dpcr_ros.metrics import CALIBRATION_BINS
from dpcr_ros.calibration import TemperatureCalibration
from dpcr_ros.checkpoint import load_checkpoint
from dpcr_ros.scoring import DecisionScorer
from dpcr_ros.selection import choose

THRESHOLD = 0.5  # the paper's decision threshold for Table 1 and the confusion matrix (Sec. 4.6)
ACCEPT_THRESHOLDS = (0.5, 0.8, 0.9, 0.95, 0.98)  # rows of the accept-threshold table of a dataset report
# a pair (of a layout without a false_loop flag) whose ground-truth overlap is below this is a false loop closure
FALSE_LOOP_MAX_OVERLAP = 0.01
# bands of a pair's ground-truth overlap: false loop closures, 3DLoMatch-like, 3DMatch-like
OVERLAP_BANDS = {"< 0.1": (-np.inf, 0.1), "0.1 - 0.3": (0.1, 0.3), ">= 0.3": (0.3, np.inf)}


# ---------------------------------------------------------------------------------------------------------------
# Labelled merged clouds


def score_dataset(model, config_payload: dict, data: list[str], split: str, batch_size: int, num_workers: int,
                  device: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scores (the model's calibrated ones), labels, kinds and pair overlaps of a dataset's merged clouds (all, or
    the checkpoint's own validation split)."""
    margins, labels, kinds, overlaps = dataset_margins(model, config_payload, data, split, batch_size, num_workers,
                                                       device)
    return model.calibration.scores(margins), labels, kinds, overlaps


def dataset_margins(model, config_payload: dict, data: list[str], split: str, batch_size: int, num_workers: int,
                    device: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """As score_dataset, but the logit margins v_t - v_f (what a calibration is fitted to) instead of scores."""
    from dpcr_ros.data.shards import MergedCloudDataset
    from dpcr_ros.kpconv.kpcnn import collate
    from dpcr_ros.train import PreparedDataset, TrainConfig, split_indices, worker_context

    dataset = MergedCloudDataset(data)
    indices = np.arange(len(dataset))
    if split == "validation":
        train_config = config_payload.get("training_data", {}).get("train_config", {})
        _, indices = split_indices(dataset, float(train_config.get("validation_fraction", 0.2)),
                                   int(train_config.get("seed", 0)))
    # as training's validation prepares them: the model's point budget and fit features applied
    prepared = PreparedDataset(dataset, model.config.network, model.config.scale, TrainConfig(), training=False,
                               budget=model.config.budget if model.config.budget.active else None,
                               fit=model.config.fit)
    batches = [indices[s:s + batch_size].tolist() for s in range(0, len(indices), batch_size)]
    loader = torch.utils.data.DataLoader(prepared, batch_sampler=batches, collate_fn=collate,
                                         num_workers=num_workers, multiprocessing_context=worker_context(num_workers))
    margins, labels = [], []
    from tqdm import tqdm

    for batch in tqdm(loader, total=len(batches), desc="merged clouds", unit="batch"):
        margins.append(model.margins(batch.to(device)).double().cpu().numpy())
        labels.append(batch.labels.numpy())
    return np.concatenate(margins), np.concatenate(labels), dataset.kinds[indices], dataset.overlaps[indices]


def plot_dataset(scores: np.ndarray, labels: np.ndarray, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    bins = np.linspace(0.0, 1.0, 41)
    axis.hist(scores[labels == 1], bins=bins, alpha=0.6, label=f"correct ({(labels == 1).sum()})", color="tab:green")
    axis.hist(scores[labels == 0], bins=bins, alpha=0.6, label=f"wrong ({(labels == 0).sum()})", color="tab:red")
    axis.axvline(THRESHOLD, color="k", linestyle="--", linewidth=1)
    axis.set_xlabel("score = softmax(v)_t")
    axis.set_ylabel("merged clouds")
    axis.set_yscale("log")
    axis.legend()
    figure.tight_layout()
    _save_figure(figure, out / "scores_histogram.png")
    precision, recall, average_precision = metrics.precision_recall(scores, labels)
    figure, axis = plt.subplots(figsize=(5, 5))
    axis.plot(recall, precision)
    axis.set_xlabel("recall (correct)")
    axis.set_ylabel("precision (correct)")
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1.02)
    axis.set_title(f"average precision {average_precision:.3f}")
    figure.tight_layout()
    _save_figure(figure, out / "precision_recall.png")
    plt.close("all")


def plot_reliability(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> None:
    """Reliability diagram: per score bin (metrics.reliability_bins), the fraction of correct hypotheses against the
    mean score, one line per named (scores, labels); the diagonal is a perfectly calibrated score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dpcr_ros.metrics import expected_calibration_error, reliability_bins

    figure, (axis, counts_axis) = plt.subplots(2, 1, figsize=(5, 6.5), sharex=True,
                                               gridspec_kw={"height_ratios": [3, 1]})
    axis.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="calibrated")
    for name, (scores, labels) in curves.items():
        bins = reliability_bins(scores, labels)
        filled = bins["counts"] > 0
        line, = axis.plot(bins["mean_score"][filled], bins["fraction_correct"][filled], marker="o", markersize=3,
                          label=f"{name}: ECE {expected_calibration_error(scores, labels):.3f}")
        centres = (bins["edges"][:-1] + bins["edges"][1:]) / 2
        counts_axis.step(centres, np.maximum(bins["counts"], 0.5), where="mid", color=line.get_color())
    axis.set_ylabel("fraction correct")
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1)
    axis.set_title(title, fontsize=9)
    axis.legend(fontsize=7, loc="upper left")
    counts_axis.set_yscale("log")
    counts_axis.set_xlabel(f"score ({CALIBRATION_BINS} equal-width bins)")
    counts_axis.set_ylabel("count")
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def _save_figure(figure, path: Path) -> None:
    with files.atomic_path(path, suffix=".png") as temporary:
        figure.savefig(temporary, dpi=110)


def _kind_rows(scores: np.ndarray, labels: np.ndarray, kinds: np.ndarray, overlaps: np.ndarray) -> list[dict]:
    """Per kind of sample and band of its pair's overlap: how many, the share judged right at 0.5, and the share the
    node's default accept_threshold would accept."""
    from dpcr_ros.data.shards import KIND_NAMES
    from dpcr_ros.pipeline import VerifierConfig

    accept = VerifierConfig().accept_threshold
    rows = []
    for kind, name in enumerate(KIND_NAMES):
        for band, (low, high) in OVERLAP_BANDS.items():
            chosen = (kinds == kind) & (overlaps >= low) & (overlaps < high)
            if not chosen.any():
                continue
            judged_correct = scores[chosen] > THRESHOLD
            rows.append({"kind": name, "pair_overlap": band, "samples": int(chosen.sum()),
                         "judged_right": float((judged_correct == (labels[chosen] == 1)).mean()),
                         "accept_threshold": accept, "accepted": float((scores[chosen] >= accept).mean())})
    return rows


def dataset_report(scores: np.ndarray, labels: np.ndarray, kinds: np.ndarray | None = None,
                   overlaps: np.ndarray | None = None, uncalibrated_scores: np.ndarray | None = None) -> dict:
    from dpcr_ros.metrics import accepted_at_false_accept_rate, roc_auc

    report = {"table1": metrics.table1_metrics(scores, labels, THRESHOLD), "confusion_matrix_at_0.5": {
        "rows": ["true correct", "true wrong"], "columns": ["judged correct", "judged wrong"],
        "counts": metrics.confusion_matrix(scores, labels, THRESHOLD)},
        "average_precision": metrics.precision_recall(scores, labels)[2]}
    if (labels == 1).any() and (labels == 0).any():
        report["roc_auc"] = roc_auc(scores, labels == 1)
        # the decision version (docs/METHOD.md section 1): ONE accept threshold; what it keeps at 1 % false accepts
        rate, threshold = accepted_at_false_accept_rate(scores, labels == 1, 0.01)
        report["accepted_at_1pct_false_accepts"] = {"correct_accepted": rate, "threshold": threshold}
    # what the node's accept_threshold would let through: shares of correct / wrong clouds scoring at or above it
    report["accepted_at_thresholds"] = [
        {"threshold": t, "correct_accepted": float((scores[labels == 1] >= t).mean()) if (labels == 1).any() else None,
         "wrong_accepted": float((scores[labels == 0] >= t).mean()) if (labels == 0).any() else None}
        for t in ACCEPT_THRESHOLDS]
    if kinds is not None and overlaps is not None:
        report["by_kind"] = _kind_rows(scores, labels, kinds, overlaps)
    report["calibration"] = calibration_report(scores, labels, uncalibrated_scores)
    return report


def calibration_report(scores: np.ndarray, labels: np.ndarray, uncalibrated_scores: np.ndarray | None = None) -> dict:
    """ECE and the reliability diagram's bins of the scores (and of the uncalibrated ones, when given)."""
    from dpcr_ros.metrics import expected_calibration_error, reliability_bins

    report = {"bins": CALIBRATION_BINS, "ece": expected_calibration_error(scores, labels == 1),
              "reliability": {key: value.tolist() for key, value in reliability_bins(scores, labels == 1).items()}}
    if uncalibrated_scores is not None:
        report["ece_uncalibrated"] = expected_calibration_error(uncalibrated_scores, labels == 1)
    return report


def dataset_markdown(report: dict, title: str) -> str:
    table, counts = report["table1"], report["confusion_matrix_at_0.5"]["counts"]
    return "\n".join([
        f"## {title}", "",
        f"{table['samples']} merged clouds ({table['correct_samples']} correct, {table['wrong_samples']} wrong); "
        f"threshold {THRESHOLD}. \"Average\" is the accuracy over all samples, as in the paper's Table 1.", "",
        "| correct acc % | wrong acc % | average % | balanced % | ROC-AUC | average precision |",
        "|---|---|---|---|---|---|",
        f"| {100 * table['correct_accuracy']:.1f} | {100 * table['wrong_accuracy']:.1f} | "
        f"{100 * table['average_accuracy']:.1f} | {100 * table['balanced_accuracy']:.1f} | "
        f"{report.get('roc_auc', float('nan')):.4f} | {report['average_precision']:.4f} |", "",
        _false_accept_line(report),
        *_threshold_table(report),
        "Confusion matrix at 0.5:", "",
        "| | judged correct | judged wrong |", "|---|---|---|",
        f"| true correct | {counts[0][0]} | {counts[0][1]} |",
        f"| true wrong | {counts[1][0]} | {counts[1][1]} |", "",
        *_kind_table(report),
        *_calibration_lines(report),
        "![score histogram](scores_histogram.png) ![precision-recall](precision_recall.png) "
        "![reliability](reliability.png)", ""])


def _calibration_lines(report: dict) -> list[str]:
    figures = report.get("calibration")
    if figures is None:
        return []
    before = (f" (uncalibrated: {figures['ece_uncalibrated']:.4f})" if "ece_uncalibrated" in figures else "")
    return [f"Expected calibration error (|fraction correct - mean score| weighted over {figures['bins']} "
            f"equal-width score bins): {figures['ece']:.4f}{before}.", ""]


def _threshold_table(report: dict) -> list[str]:
    rows = report.get("accepted_at_thresholds", [])
    percent = lambda value: "-" if value is None else f"{100 * value:.1f} %"  # noqa: E731
    return (["Accepted at each threshold (the node's `accept_threshold`: a score at or above it is accepted):", "",
             "| threshold | correct accepted | wrong accepted |", "|---|---|---|"]
            + [f"| {row['threshold']} | {percent(row['correct_accepted'])} | {percent(row['wrong_accepted'])} |"
               for row in rows] + [""]) if rows else []


def _kind_table(report: dict) -> list[str]:
    rows = report.get("by_kind", [])
    if not rows:
        return []
    return ([f"By kind and pair overlap (the builder's kinds; accepted = scored at or above the node's default "
             f"accept_threshold {rows[0]['accept_threshold']}):", "",
             "| kind | pair overlap | samples | judged right at 0.5 | accepted |", "|---|---|---|---|---|"]
            + [f"| {row['kind']} | {row['pair_overlap']} | {row['samples']} | {100 * row['judged_right']:.1f} % | "
               f"{100 * row['accepted']:.1f} % |" for row in rows] + [""])


def _false_accept_line(report: dict) -> str:
    figures = report.get("accepted_at_1pct_false_accepts")
    if figures is None:
        return ""
    return (f"At 1 % false accepts (one threshold for all samples): {100 * figures['correct_accepted']:.1f} % of the "
            f"correct merged clouds accepted, threshold {figures['threshold']:.4f}.\n")


# ---------------------------------------------------------------------------------------------------------------
# Registration pairs


def load_pairs(path: str | os.PathLike, min_overlap: float = 0.0) -> list:
    """Registration pairs from a manifest.json in the layout of ../shared/data (clouds as .npy, pairs with src,
    tgt, T_src_to_tgt, optionally viewpoints and ``false_loop``, as dpcr_ros.data.real_validation writes), or any
    other layout dpcr_ros.data.load_pairs reads (a 3DMatch scene folder, a root of such scenes; there a
    pair of overlap below FALSE_LOOP_MAX_OVERLAP is a false loop). ``min_overlap``: keep pairs with at least this
    overlap (unknown overlap only at 0)."""
    from dpcr_ros.data.datasets import load_pairs
    from dpcr_ros.data.datasets.shared import SharedSamples

    path = Path(path)
    manifest_path = path / "manifest.json" if path.is_dir() else path
    if manifest_path.name == "manifest.json" and manifest_path.is_file():
        manifest = json.loads(manifest_path.read_text())
        if "pairs" in manifest and "clouds" in manifest:  # the shared-samples layout: its pairs say false_loop
            try:  # viewpoints only where a pair has its own: SVC runs on exact views, never on guesses
                return list(SharedSamples(manifest_path.parent, min_overlap=min_overlap,
                                                     group_viewpoints=False))
            except (KeyError, OSError) as error:
                raise DatasetError(f"pairs of {manifest_path}: {error}") from error
    pairs = list(load_pairs(path, min_overlap=min_overlap))
    for pair in pairs:  # layouts without a false_loop flag: a pair that does not overlap is a false loop closure
        pair.false_loop = bool(pair.overlap < FALSE_LOOP_MAX_OVERLAP)  # NaN (unknown) is not
    return pairs


class _Capturing:
    """A scorer that remembers the (voxelised source, target, correspondences) it was given, then delegates."""

    def __init__(self, inner):
        self.inner, self.name, self.clouds = inner, inner.name, None
        self.needs_correspondences = getattr(inner, "needs_correspondences", False)

    def for_pair(self, source, target, correspondences=None):
        self.clouds = (source, target, correspondences)
        self.pair_scorer = self.inner.for_pair(source, target, correspondences)
        return self.pair_scorer


# a stack's gate checks one candidate, the front end's first hypothesis; as scorers, the stacks' checks
# (ICP first: ~0.4-0.7 s a hypothesis on a LiDAR pair) rank only the first GATE_RANKED kept hypotheses
GATE_RANKED = 10


def evaluate_pairs(decision: DecisionScorer, pairs: list, max_kept: int, use_svc: bool, device: str,
                   refinement=None, preset: str = "indoor") -> dict:
    """Every scorer selects from the same SC2 hypotheses of each pair; returns per-scorer figures. With
    ``refinement`` (a refinement.RefinementConfig), the decision model's Algorithm 1 choice is also refined and
    re-scored by the same pair scorer, as pipeline.Verifier does, and reported as its own row
    ("<model> + refinement": the published transform and score) beside the unrefined one.

    ``preset`` outdoor: the outdoor front end (30 cm voxel), KITTI's criterion (5 deg / 60 cm), and as baselines
    the LiDAR SLAM stacks' own checks (scorers.stack_gates), twice each: as
    scorers ranking the m hypotheses, and as the stacks run them ("... gate" rows): ICP from the front end's first
    hypothesis, the refined pose published, accepted by the stack's own rule. As scorers they rank only the first
    GATE_RANKED hypotheses SVC keeps (their ICP makes them slow)."""
    from dpcr_ros import metrics, presets
    from dpcr_ros.pipeline import Verifier
    from dpcr_ros.selection import select_hypothesis
    from dpcr_ros.svc import SightViewConstraint

    config = dataclasses.replace(presets.verifier_config(preset, max_kept=max_kept, device=device, use_svc=use_svc,
                                                         refinement={"enabled": False}),
                                 score_threshold=float("inf"))  # score all m; Algorithm 1 replayed below
    refined_name = f"{decision.name} + refinement" if refinement is not None else None
    baselines = ("inlier_count", "lio_sam_fitness", "kiss_slam_overlap") if preset == "outdoor" else \
        ("inlier_count", "icp_fitness", "chamfer")
    scorers = [decision] + [presets.make_scorer(name, config, preset) for name in baselines]
    gates = [scorer for scorer in scorers if getattr(scorer, "accept_threshold", None) is not None]
    criterion = metrics.RegistrationCriterion.kitti() if preset == "outdoor" else metrics.RegistrationCriterion()
    gate_names = {f"{gate.name} gate": gate for gate in gates}
    # a calibrated model is also reported as it was before calibration, from the same scores (no second scoring)
    calibrated = not decision.model.calibration.is_identity
    uncalibrated = f"{decision.name} (uncalibrated)" if calibrated else None
    decision_names = {decision.name, uncalibrated} - {None}
    names = ([scorer.name for scorer in scorers] + ([uncalibrated] if calibrated else [])
             + ([refined_name] if refined_name else []) + list(gate_names))
    results = {name: {"transforms": [], "seconds": [], "scores": [], "labels": [], "selected": []} for name in names}
    accept_thresholds = {decision.name: presets.own_accept_threshold(decision)}
    accept_thresholds.update({name: float("nan") for name in gate_names})  # the gates decide themselves
    if calibrated:
        accept_thresholds[uncalibrated] = presets.UNCALIBRATED_ACCEPT_THRESHOLD
    if refined_name is not None:
        accept_thresholds[refined_name] = accept_thresholds[decision.name]
    hypotheses_per_pair, front_end_s = [], []
    from tqdm import tqdm

    for pair in tqdm(pairs, desc="pairs", unit="pair"):
        # the decision model's run makes the pair's hypotheses (FPFH + SC2) and keeps what for_pair was given
        capture = _Capturing(decision)
        verdict = Verifier(config, capture).verify(pair.source, pair.target, None, pair.source_viewpoint,
                                                   pair.target_viewpoint)
        hypotheses = verdict.hypotheses
        hypotheses_per_pair.append(hypotheses)
        front_end_s.append(sum(verdict.timings_s[s] for s in ("downsample", "features", "matching", "sc2")))
        selections = {decision.name: (verdict.selection, verdict.timings_s["scoring"] + verdict.timings_s["svc"])}
        for scorer in scorers[1:]:
            # the baselines select from the same hypotheses, with the same voxelised clouds and correspondences
            began = time.perf_counter()
            svc = (SightViewConstraint(*capture.clouds[:2], pair.source_viewpoint, pair.target_viewpoint,
                                       config.svc) if config.use_svc and pair.source_viewpoint is not None
                   and pair.target_viewpoint is not None else None)
            kept = min(max_kept, GATE_RANKED) if scorer in gates else max_kept
            selection = select_hypothesis(hypotheses, scorer.for_pair(*capture.clouds), svc, kept, float("inf"))
            selections[scorer.name] = (selection, time.perf_counter() - began)
        if uncalibrated is not None:  # the same model's scores before its calibration (monotone: same ranking)
            selection = verdict.selection
            scores = np.full(len(selection.scores), np.nan)
            scored = np.isfinite(selection.scores)
            margins = decision.model.calibration.margins(selection.scores[scored])
            scores[scored] = TemperatureCalibration().scores(margins)
            selections[uncalibrated] = (dataclasses.replace(selection, scores=scores), selections[decision.name][1])
        if refined_name is not None:
            _refine_choice(results[refined_name], verdict, capture, hypotheses, pair, refinement, criterion,
                           selections[decision.name][1], config.use_svc, config.svc, accept_thresholds[decision.name])
        for name, gate in gate_names.items():
            _stack_gate(results[name], gate, capture, hypotheses, pair, criterion)
        for name, (selection, seconds) in selections.items():
            # the decision model's Algorithm 1 replayed, its early stop at its accept threshold (pipeline.py)
            chosen = (choose(selection.scores, selection.kept_indices, accept_thresholds[name])
                      if name in decision_names else selection.index)
            entry = results[name]
            entry["transforms"].append(None if chosen is None else hypotheses[chosen])
            entry["seconds"].append(seconds)
            scored = np.isfinite(selection.scores)
            entry["scores"].append(selection.scores[scored])
            # a false loop has no correct hypothesis: whatever is accepted of it is a false accept
            labels = (np.zeros(int(scored.sum()), bool) if getattr(pair, "false_loop", False)
                      else criterion.labels(hypotheses[scored], pair.transform_gt))
            entry["labels"].append(labels)
            entry["selected"].append({"score": float("nan") if chosen is None else float(selection.scores[chosen]),
                                      "correct": chosen is not None and not getattr(pair, "false_loop", False)
                                      and bool(criterion.labels(hypotheses[chosen][None], pair.transform_gt)[0])})
    # RR and Top-m RR over the pairs that overlap; false loops are counted by what is accepted of them
    real = [k for k, pair in enumerate(pairs) if not getattr(pair, "false_loop", False)]
    transforms_gt = [pairs[k].transform_gt for k in real]
    overlaps = np.array([pairs[k].overlap for k in real])
    report = {"pairs": len(pairs), "false_loops": len(pairs) - len(real), "criterion": criterion.describe(),
              "max_kept": max_kept, "svc": use_svc,
              "top_m_rr": metrics.top_m_recall([hypotheses_per_pair[k] for k in real], transforms_gt, max_kept,
                                               criterion) if real else float("nan"),
              # SC2's first hypothesis (the front end's own choice, before SVC)
              "sc2_first_rr": float(np.mean([len(hypotheses_per_pair[k]) > 0 and bool(criterion.labels(
                  hypotheses_per_pair[k][:1], pairs[k].transform_gt)[0]) for k in real])) if real else float("nan"),
              "front_end_s_per_pair": float(np.mean(front_end_s)), "scorers": {}}
    if refined_name is not None:
        report["refinement"] = _refinement_counts(results[decision.name], results[refined_name], refinement)
    for name, entry in results.items():
        if name in accept_thresholds:
            report["scorers"].setdefault(name, {}).update(_accept_figures(
                entry, real, overlaps, accept_thresholds[name], len(pairs)))
        entry["transforms"] = [entry["transforms"][k] for k in real]
        re_deg, te_m = metrics.registration_errors(entry["transforms"], transforms_gt)
        mean_re, mean_te = metrics.mean_errors_of_successes(re_deg, te_m, criterion)
        figures = {"rr": metrics.registration_recall(re_deg, te_m, criterion), "mean_re_deg": mean_re,
                   "mean_te_m": mean_te, "scoring_s_per_pair": float(np.mean(entry["seconds"]))}
        scores, labels = np.concatenate(entry["scores"]), np.concatenate(entry["labels"])
        try:
            figures["pooled_roc_auc"] = metrics.roc_auc(scores, labels)
            figures["accepted_at_1pct_false_accepts"] = metrics.accepted_at_false_accept_rate(scores, labels)[0]
        except DpcrError:  # pooled hypotheses all correct or all wrong: no ROC figures
            figures["pooled_roc_auc"] = figures["accepted_at_1pct_false_accepts"] = float("nan")
        if name in decision_names and len(scores):  # probabilities: how well calibrated, pooled
            figures["ece"] = metrics.expected_calibration_error(scores, labels)
            figures["reliability"] = {key: value.tolist() for key, value in
                                      metrics.reliability_bins(scores, labels).items()}
            figures["pooled"] = {"scores": scores, "labels": labels}  # for the diagram; dropped before writing
        report["scorers"][name] = {**report["scorers"].get(name, {}), **figures}
    return report


def _refine_choice(entry: dict, verdict, capture: _Capturing, hypotheses: np.ndarray, pair, refinement, criterion,
                   scoring_s: float, use_svc: bool, svc_config, accept_threshold: float) -> None:
    """The decision model's Algorithm 1 choice, refined and re-scored by its own pair scorer and published or not
    by the Verifier's policy (refinement.refine_and_check, SVC included when it runs), appended to ``entry``."""
    from dpcr_ros.refinement import refine_and_check
    from dpcr_ros.svc import SightViewConstraint

    began = time.perf_counter()
    chosen = choose(verdict.selection.scores, verdict.selection.kept_indices, accept_threshold)
    transform, score, published = None, float("nan"), False
    if chosen is not None:
        source, target = capture.clouds[:2]
        unrefined_score = float(verdict.selection.scores[chosen])
        svc = (SightViewConstraint(source, target, pair.source_viewpoint, pair.target_viewpoint, svc_config)
               if use_svc and pair.source_viewpoint is not None and pair.target_viewpoint is not None else None)
        result = refine_and_check(source, target, hypotheses[chosen], unrefined_score, refinement,
                                  capture.pair_scorer, svc)
        published = result.published
        transform, score = (result.transform, result.score) if published else (hypotheses[chosen], unrefined_score)
        if published and not refinement.lifts_accept:  # the score the Verifier's accept is decided on
            score = min(score, unrefined_score)
    false_loop = getattr(pair, "false_loop", False)
    entry["transforms"].append(transform)
    entry["seconds"].append(scoring_s + time.perf_counter() - began)
    scored = np.isfinite(verdict.selection.scores)  # the pooled figures are the same hypotheses' as the model's
    entry["scores"].append(verdict.selection.scores[scored])
    entry["labels"].append(np.zeros(int(scored.sum()), bool) if false_loop
                           else criterion.labels(hypotheses[scored], pair.transform_gt))
    entry["selected"].append({"score": score, "published": published, "correct": transform is not None
                              and not false_loop and bool(criterion.labels(transform[None], pair.transform_gt)[0])})


def _stack_gate(entry: dict, gate, capture: _Capturing, hypotheses: np.ndarray, pair, criterion) -> None:
    """A LiDAR SLAM stack's loop check on the pair, as the stack runs it: ICP from the front end's first
    hypothesis (the stack's candidate), that refined pose published, accepted by the stack's own rule; appended to
    ``entry``. Pooled figures: the gate's score of the refined pose of each of the first m hypotheses is not
    computed here (that is the scorer row); this row pools its one candidate."""
    began = time.perf_counter()
    false_loop = getattr(pair, "false_loop", False)
    transform, score, accepted = None, float("nan"), False
    if len(hypotheses):
        pair_scorer = gate.for_pair(*capture.clouds[:2])
        transform, score = pair_scorer.check(hypotheses[0])  # one ICP: its pose and the stack's score of it
        score = float(score)
        accepted = gate.accepts(score)
    correct = transform is not None and not false_loop and bool(criterion.labels(transform[None],
                                                                                  pair.transform_gt)[0])
    entry["transforms"].append(transform)
    entry["seconds"].append(time.perf_counter() - began)
    entry["scores"].append(np.array([score]) if transform is not None else np.zeros(0))
    entry["labels"].append(np.array([correct]) if transform is not None else np.zeros(0, bool))
    entry["selected"].append({"score": score, "accepted": accepted, "correct": correct})


def _refinement_counts(unrefined: dict, refined: dict, refinement) -> dict:
    """Pairs whose selection refinement turned correct / wrong, and how often the refined transform was published."""
    before = np.array([s["correct"] for s in unrefined["selected"]], bool)
    after = np.array([s["correct"] for s in refined["selected"]], bool)
    return {"config": dataclasses.asdict(refinement), "published": int(sum(s["published"] for s in refined["selected"])),
            "wrong_to_correct": int((~before & after).sum()), "correct_to_wrong": int((before & ~after).sum())}


# bands of a pair's overlap for the accept figures (3DMatch-like, 3DLoMatch-like, below)
ACCEPT_BANDS = {">= 0.25": (0.25, np.inf), "0.10 - 0.25": (0.10, 0.25), "< 0.10": (-np.inf, 0.10)}


def _accept_figures(entry: dict, real: list[int], overlaps: np.ndarray, threshold: float, pairs: int) -> dict:
    """What one accept threshold lets through, per pair's selected hypothesis: correct selections accepted by band
    of overlap, wrong selections accepted (share of all pairs), false loops accepted."""
    selected = entry["selected"]
    # NaN (nothing selected) is never accepted; a stack's gate says itself ("accepted")
    accepted = np.array([s["accepted"] if "accepted" in s else s["score"] >= threshold for s in selected])
    correct = np.array([s["correct"] for s in selected])
    is_real = np.zeros(len(selected), bool)
    is_real[real] = True
    bands = {}
    for band, (low, high) in ACCEPT_BANDS.items():
        chosen = np.zeros(len(selected), bool)
        chosen[real] = (overlaps >= low) & (overlaps < high)
        bands[band] = {"pairs": int(chosen.sum()), "correct_selected": int((chosen & correct).sum()),
                       "correct_accepted": int((chosen & correct & accepted).sum())}
    return {"accept_threshold": threshold, "accepted_by_band": bands,
            "wrong_selections_accepted": int((is_real & ~correct & accepted).sum()),
            "false_loops_accepted": int((~is_real & accepted).sum()), "pairs_for_accepts": pairs}


def pairs_markdown(report: dict) -> str:
    lines = [f"## Registration ({report['pairs']} pairs, {report['criterion']}, m = {report['max_kept']}, "
             f"SVC {'on' if report['svc'] else 'off'})", "",
             f"Top-{report['max_kept']} RR (ceiling of any selector): {100 * report['top_m_rr']:.1f} %; SC2's first "
             f"hypothesis: RR {100 * report.get('sc2_first_rr', float('nan')):.1f} %; front end "
             f"(FPFH + SC2) {report['front_end_s_per_pair']:.2f} s per pair. Mean RE / TE over successful pairs.",
             f"RR over the {report['pairs'] - report.get('false_loops', 0)} overlapping pairs; the "
             f"{report.get('false_loops', 0)} false loops count only as all-wrong hypotheses in the pooled figures.",
             "The decision model selects by Algorithm 1 (early stop at its accept threshold); baselines take the best of all m; a "
             "\"gate\" row is a SLAM stack's own check as the stack runs it (ICP from SC2's first hypothesis, that "
             "pose published, accepted by the stack's rule).", "",
             "| scorer | RR % | RE deg | TE cm | scoring s / pair | pooled ROC-AUC | accepted at 1 % false accepts |",
             "|---|---|---|---|---|---|---|"]
    for name, f in report["scorers"].items():
        lines.append(f"| {name} | {100 * f['rr']:.1f} | {f['mean_re_deg']:.2f} | {100 * f['mean_te_m']:.1f} | "
                     f"{f['scoring_s_per_pair']:.2f} | {f['pooled_roc_auc']:.3f} | "
                     f"{100 * f['accepted_at_1pct_false_accepts']:.1f} % |")
    if "refinement" in report:
        counts = report["refinement"]
        lines += ["", f"Refinement (coarse-to-fine ICP of the decision model's choice, re-scored by the model; the "
                  f"\"+ refinement\" row is what is published): refined transform published on {counts['published']} "
                  f"pairs; selections turned correct {counts['wrong_to_correct']}, turned wrong "
                  f"{counts['correct_to_wrong']}."]
    accepting = {name: f for name, f in report["scorers"].items() if "accepted_by_band" in f}
    if accepting:
        bands = list(next(iter(accepting.values()))["accepted_by_band"])
        lines += ["", "Decision scores as probabilities: ECE over the pooled scored hypotheses "
                  f"({CALIBRATION_BINS} equal-width bins), and what each model's accept threshold lets through "
                  "(accepted = the selected hypothesis scores at or above it). Correct selections accepted / correct "
                  "selections, by the pair's ground-truth overlap:", "",
                  "| scorer | ECE | accept threshold | " + " | ".join(f"correct accepted, overlap {b}" for b in bands)
                  + " | wrong selections accepted | false loops accepted |",
                  "|---|---|---|" + "---|" * (len(bands) + 2)]
        for name, f in accepting.items():
            cells = [f"{f['accepted_by_band'][b]['correct_accepted']} / {f['accepted_by_band'][b]['correct_selected']}"
                     for b in bands]
            threshold = "its own rule" if np.isnan(f["accept_threshold"]) else f"{f['accept_threshold']:.4f}"
            lines.append(f"| {name} | {f.get('ece', float('nan')):.3f} | {threshold} | "
                         + " | ".join(cells) + f" | {f['wrong_selections_accepted']} / "
                         f"{report['pairs'] - report.get('false_loops', 0)} | {f['false_loops_accepted']} / "
                         f"{report.get('false_loops', 0)} |")
    return "\n".join(lines + [""])


# ---------------------------------------------------------------------------------------------------------------


def _write_atomic(path: Path, text: str) -> None:
    files.write_text(path, text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="evaluate", description="Evaluate the Decision PCR decision model.")
    parser.add_argument("--checkpoint", required=True, help="checkpoint (e.g. RUN/best.pt or the shipped model)")
    parser.add_argument("--data", nargs="+", help="dataset directory of labelled merged clouds (several: read as "
                        "one, as train reads them)")
    parser.add_argument("--split", choices=("all", "validation"), default="all",
                        help="validation: only the checkpoint's own validation split of --data")
    parser.add_argument("--pairs", help="registration pairs: a manifest.json like ../shared/data's, a 3DMatch-layout "
                        "scene folder (gt.log), or a root of such scene folders")
    parser.add_argument("--min-overlap", type=float, default=0.0,
                        help="with --pairs: only pairs with at least this overlap (e.g. 0.3 for 3DMatch)")
    parser.add_argument("--max-pairs", type=int, default=0,
                        help="with --pairs: at most this many pairs, evenly spaced over the list (0: all)")
    parser.add_argument("--out", default="evaluation", help="report directory")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--max-kept", type=int, default=100, help="Algorithm 1's m")
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor",
                        help="front end, criterion and baselines of --pairs: indoor (5 cm, 15 deg / 30 cm; inlier "
                             "count, ICP fitness, chamfer) or outdoor (30 cm, 5 deg / 60 cm; inlier count and the "
                             "LIO-SAM / KISS-SLAM loop checks)")
    parser.add_argument("--no-svc", action="store_true")
    parser.add_argument("--refine", action="store_true",
                        help="with --pairs: also refine the decision model's choice (RefinementConfig.indoor(), "
                             "enabled) and report it beside the unrefined one")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if not args.data and not args.pairs:
        parser.error("give --data and / or --pairs")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    try:
        model, payload = load_checkpoint(args.checkpoint, args.device)
        out.mkdir(parents=True, exist_ok=True)
        report: dict = {"checkpoint": str(Path(args.checkpoint).resolve()), "package_version":
                        payload.get("package_version"), "model": payload.get("config")}
        markdown = [f"# Decision model evaluation\n\ncheckpoint `{args.checkpoint}` (dpcr_ros "
                    f"{payload.get('package_version')}), first cell {payload.get('first_cell_m')} m, scale "
                    f"{payload.get('scale')}\n"]
        if args.data:
            began = time.perf_counter()
            margins, labels, kinds, overlaps = dataset_margins(model, payload, args.data, args.split, args.batch_size,
                                                               args.num_workers, args.device)
            scores = model.calibration.scores(margins)
            uncalibrated = None if model.calibration.is_identity else TemperatureCalibration().scores(margins)
            paths = [str(Path(d).resolve()) for d in args.data]
            report["dataset"] = {"path": paths[0] if len(paths) == 1 else paths, "split": args.split, **dataset_report(
                scores, labels, kinds, overlaps, uncalibrated), "seconds": time.perf_counter() - began}
            plot_dataset(scores, labels, out)
            curves = {"this model": (scores, labels == 1)}
            if uncalibrated is not None:
                curves["uncalibrated"] = (uncalibrated, labels == 1)
            plot_reliability(curves, out / "reliability.png", f"merged clouds of {' + '.join(args.data)}")
            markdown.append(dataset_markdown(report["dataset"], f"Labelled merged clouds ({args.split} of "
                                                                f"{' + '.join(args.data)})"))
        if args.pairs:
            scorer = DecisionScorer(model, args.device, args.batch_size,
                                    metadata={"accept_threshold": payload.get("accept_threshold")})
            scorer.warm_up()  # so the first pair's time per pair is not the process's lazy initialisation
            from dpcr_ros.refinement import RefinementConfig

            refinement = dataclasses.replace(RefinementConfig.outdoor() if args.preset == "outdoor" else
                                             RefinementConfig.indoor(), enabled=True) if args.refine else None
            pairs = load_pairs(args.pairs, args.min_overlap)
            if 0 < args.max_pairs < len(pairs):
                pairs = [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, args.max_pairs).round()]
            report["registration"] = evaluate_pairs(scorer, pairs, args.max_kept, not args.no_svc, args.device,
                                                    refinement, args.preset)
            curves = {}
            for name, figures in report["registration"]["scorers"].items():
                pooled = figures.pop("pooled", None)  # arrays: drawn, not written to report.json
                if pooled is not None:
                    curves[name] = (pooled["scores"], pooled["labels"])
            if curves:
                plot_reliability(curves, out / "pairs_reliability.png", f"pooled hypotheses of {args.pairs}")
            markdown.append(pairs_markdown(report["registration"]))
    except (CheckpointError, DatasetError, DpcrError) as error:
        print(f"evaluate: error: {error}", file=sys.stderr)
        return 2
    text = "\n".join(markdown)
    _write_atomic(out / "report.md", text)
    _write_atomic(out / "report.json", json.dumps(report, indent=1, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
