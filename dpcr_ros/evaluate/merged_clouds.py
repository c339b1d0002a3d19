"""The decision model on labelled merged clouds (paper Table 1): scores and logit margins of a dataset's merged
clouds (all, or the checkpoint's own validation split), the figures of a dataset report, and its plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files, metrics
from dpcr_ros.metrics import CALIBRATION_BINS

THRESHOLD = 0.5  # the paper's decision threshold for Table 1 and the confusion matrix (Sec. 4.6)
ACCEPT_THRESHOLDS = (0.5, 0.8, 0.9, 0.95, 0.98)  # rows of the accept-threshold table of a dataset report
# a pair (of a layout without a false_loop flag) whose ground-truth overlap is below this is a false loop closure
# bands of a pair's ground-truth overlap: false loop closures, 3DLoMatch-like, 3DMatch-like
OVERLAP_BANDS = {"< 0.1": (-np.inf, 0.1), "0.1 - 0.3": (0.1, 0.3), ">= 0.3": (0.3, np.inf)}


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
    prepared = PreparedDataset(dataset, model.config, TrainConfig(), training=False)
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


def _kind_rows(scores: np.ndarray, labels: np.ndarray, kinds: np.ndarray, overlaps: np.ndarray,
               accept: float) -> list[dict]:
    """Per kind of sample and band of its pair's overlap: how many, the share judged right at 0.5, and the share the
    model's own accept threshold ``accept`` accepts."""
    from dpcr_ros.data.shards import KIND_NAMES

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
                   overlaps: np.ndarray | None = None, uncalibrated_scores: np.ndarray | None = None,
                   accept_threshold: float | None = None) -> dict:
    """Table 1, ROC-AUC, kept at 1 % false accepts, calibration and, with ``kinds`` and ``overlaps``, the figures
    per kind, the accepted share at ``accept_threshold`` (the model's own, presets.own_accept_threshold; None: the
    one a checkpoint without its own gets)."""
    from dpcr_ros import presets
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
    # what a few accept thresholds let through: shares of correct / wrong clouds scoring at or above each
    report["accepted_at_thresholds"] = [
        {"threshold": t, "correct_accepted": float((scores[labels == 1] >= t).mean()) if (labels == 1).any() else None,
         "wrong_accepted": float((scores[labels == 0] >= t).mean()) if (labels == 0).any() else None}
        for t in ACCEPT_THRESHOLDS]
    if kinds is not None and overlaps is not None:
        report["by_kind"] = _kind_rows(scores, labels, kinds, overlaps, presets.UNCALIBRATED_ACCEPT_THRESHOLD
                                       if accept_threshold is None else float(accept_threshold))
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
