"""Registration metrics (docs/METHOD.md section 1): RE / TE, RR, Top-m RR, mean errors over successful pairs, and
the decision-version figures over pooled hypotheses (ROC-AUC, share of correct hypotheses accepted at 1 % false
accepts). Plain numpy; state the criterion next to every table (``RegistrationCriterion.describe()``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import transform_errors


@dataclass(frozen=True)
class RegistrationCriterion:
    """A transform is correct when RE < max_re_deg and TE < max_te_m (3DMatch / ETH: 15 deg, 30 cm)."""

    max_re_deg: float = 15.0
    max_te_m: float = 0.30

    @classmethod
    def kitti(cls) -> "RegistrationCriterion":
        """KITTI odometry: 5 deg, 60 cm."""
        return cls(5.0, 0.60)

    def is_correct(self, re_deg, te_m) -> np.ndarray:
        """Element-wise: RE < max_re_deg and TE < max_te_m (NaN errors are wrong)."""
        return (np.asarray(re_deg) < self.max_re_deg) & (np.asarray(te_m) < self.max_te_m)

    def labels(self, hypotheses: np.ndarray, transform_gt: np.ndarray) -> np.ndarray:
        """(K,) bool: which of the (K, 4, 4) hypotheses are correct against ``transform_gt``."""
        return self.is_correct(*transform_errors(np.asarray(hypotheses, dtype=np.float64), transform_gt))

    def describe(self) -> str:
        return f"RE < {self.max_re_deg:g} deg, TE < {self.max_te_m * 100:g} cm"


def registration_errors(transforms: Sequence[np.ndarray | None], transforms_gt: Sequence[np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(RE deg, TE m) per pair; a pair with no transform (None, nothing selected) gets NaN errors."""
    if len(transforms) != len(transforms_gt):
        raise DpcrError(f"{len(transforms)} transforms for {len(transforms_gt)} ground truths")
    re_deg, te_m = np.full(len(transforms), np.nan), np.full(len(transforms), np.nan)
    for i, (transform, transform_gt) in enumerate(zip(transforms, transforms_gt)):
        if transform is not None:
            re_deg[i], te_m[i] = transform_errors(transform, transform_gt)
    return re_deg, te_m


def registration_recall(re_deg, te_m, criterion: RegistrationCriterion = RegistrationCriterion()) -> float:
    """RR: fraction of pairs whose selected transform is correct (NaN errors count as failures)."""
    re_deg = np.asarray(re_deg, dtype=np.float64)
    if re_deg.size == 0:
        raise DpcrError("registration recall of zero pairs is undefined")
    return float(criterion.is_correct(re_deg, te_m).mean())


def mean_errors_of_successes(re_deg, te_m, criterion: RegistrationCriterion = RegistrationCriterion()
                             ) -> tuple[float, float]:
    """(mean RE deg, mean TE m) over the successful pairs only, as papers report them; NaN when none succeeded."""
    re_deg, te_m = np.asarray(re_deg, dtype=np.float64), np.asarray(te_m, dtype=np.float64)
    success = criterion.is_correct(re_deg, te_m)
    if not success.any():
        return float("nan"), float("nan")
    return float(re_deg[success].mean()), float(te_m[success].mean())


def top_m_recall(hypotheses_per_pair: Sequence[np.ndarray], transforms_gt: Sequence[np.ndarray], m: int,
                 criterion: RegistrationCriterion = RegistrationCriterion()) -> float:
    """Top-m RR: fraction of pairs with a correct transform among their first ``m`` hypotheses (the ceiling of any
    selector that looks at m hypotheses). A pair with no hypothesis counts as a failure."""
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    if len(hypotheses_per_pair) != len(transforms_gt) or len(transforms_gt) == 0:
        raise DpcrError(f"need one hypothesis list per ground truth, got {len(hypotheses_per_pair)} and "
                        f"{len(transforms_gt)}")
    hits = [len(hypotheses) > 0 and bool(criterion.labels(np.asarray(hypotheses)[:m], transform_gt).any())
            for hypotheses, transform_gt in zip(hypotheses_per_pair, transforms_gt)]
    return float(np.mean(hits))


def _checked_scores(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    if scores.shape != labels.shape:
        raise DpcrError(f"{scores.size} scores for {labels.size} labels")
    if not np.all(np.isfinite(scores)):
        raise DpcrError("scores hold NaN or Inf: drop unscored hypotheses before pooling")
    if labels.all() or not labels.any():
        raise DpcrError("pooled hypotheses need both correct and wrong ones for ROC figures")
    return scores, labels


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve of pooled hypotheses: the probability that a random correct hypothesis scores
    higher than a random wrong one (ties count one half; Mann-Whitney U with mid-ranks)."""
    scores, labels = _checked_scores(scores, labels)
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(scores.size)
    # Mid-ranks (1-based) so tied scores share the average of their ranks.
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    ranks[order] = np.repeat(first + (counts + 1) / 2.0, counts)
    positives, negatives = labels.sum(), (~labels).sum()
    return float((ranks[labels].sum() - positives * (positives + 1) / 2.0) / (positives * negatives))


def accepted_at_false_accept_rate(scores, labels, max_false_accept_rate: float = 0.01) -> tuple[float, float]:
    """Decision version with ONE threshold over pooled hypotheses: the largest share of correct hypotheses accepted
    (score >= threshold) while at most ``max_false_accept_rate`` of the wrong ones are. Returns (true accept rate,
    threshold); the threshold is +inf when no threshold keeps false accepts low enough."""
    if not 0 <= max_false_accept_rate <= 1:
        raise ValueError(f"max_false_accept_rate must be in [0, 1], got {max_false_accept_rate}")
    scores, labels = _checked_scores(scores, labels)
    thresholds = np.unique(scores)[::-1]  # candidate thresholds, strictest first
    # Counts of scores >= each threshold, per class.
    correct_sorted = np.sort(scores[labels])
    wrong_sorted = np.sort(scores[~labels])
    true_accepts = correct_sorted.size - np.searchsorted(correct_sorted, thresholds, side="left")
    false_accepts = wrong_sorted.size - np.searchsorted(wrong_sorted, thresholds, side="left")
    allowed = false_accepts <= max_false_accept_rate * wrong_sorted.size
    if not allowed.any():
        return 0.0, float("inf")
    best = np.flatnonzero(allowed)[np.argmax(true_accepts[allowed])]
    return float(true_accepts[best] / correct_sorted.size), float(thresholds[best])


# ---------------------------------------------------------------------------------------------------------------
# Calibration (docs/METHOD.md section 9): is a score of 0.8 right 80 % of the time?

CALIBRATION_BINS = 15  # equal-width bins of the score over [0, 1], as in Guo et al. (ICML 2017)


def reliability_bins(scores, labels, bins: int = CALIBRATION_BINS) -> dict:
    """The reliability diagram's data: ``bins`` equal-width bins of the score over [0, 1] (a score of exactly 1
    falls in the last), per bin the number of hypotheses, their mean score and the fraction of them that is correct
    (NaN for an empty bin). The score is read as the probability that the hypothesis is correct."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    if scores.shape != labels.shape:
        raise DpcrError(f"{scores.size} scores for {labels.size} labels")
    if scores.size == 0 or not np.all((scores >= 0) & (scores <= 1)):
        raise DpcrError("reliability bins need at least one score, every one in [0, 1]")
    edges = np.linspace(0.0, 1.0, bins + 1)
    index = np.minimum((scores * bins).astype(np.int64), bins - 1)
    counts = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore"):
        mean_score = np.bincount(index, weights=scores, minlength=bins) / counts
        fraction_correct = np.bincount(index, weights=labels.astype(np.float64), minlength=bins) / counts
    return {"edges": edges, "counts": counts, "mean_score": mean_score, "fraction_correct": fraction_correct}


def expected_calibration_error(scores, labels, bins: int = CALIBRATION_BINS) -> float:
    """ECE: the bin-weighted mean of |fraction correct - mean score| over ``bins`` equal-width score bins
    (reliability_bins); 0 for a perfectly calibrated score."""
    figures = reliability_bins(scores, labels, bins)
    filled = figures["counts"] > 0
    gaps = np.abs(figures["fraction_correct"][filled] - figures["mean_score"][filled])
    return float(np.sum(figures["counts"][filled] * gaps) / figures["counts"].sum())


# ---------------------------------------------------------------------------------------------------------------
# Labelled merged clouds (paper Table 1): class accuracies at a threshold, precision / recall


def table1_metrics(scores: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """Correct accuracy (correct merged clouds scored > threshold), wrong accuracy (wrong ones <= threshold) and the
    paper's "average", which is the accuracy over all samples (91.7 / 98.2 / 96.8 % at 1 : 3.7); also the balanced
    mean of the two class accuracies."""
    predicted = scores > threshold
    correct, wrong = labels == 1, labels == 0
    correct_accuracy = float(predicted[correct].mean()) if correct.any() else float("nan")
    wrong_accuracy = float((~predicted[wrong]).mean()) if wrong.any() else float("nan")
    return {"correct_accuracy": correct_accuracy, "wrong_accuracy": wrong_accuracy,
            "average_accuracy": float((predicted == correct).mean()) if len(labels) else float("nan"),
            "balanced_accuracy": float(np.nanmean([correct_accuracy, wrong_accuracy])),
            "samples": int(len(labels)), "correct_samples": int(correct.sum()), "wrong_samples": int(wrong.sum())}


def precision_recall(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Precision and recall of "correct" for every threshold (descending scores) and the average precision."""
    order = np.argsort(-scores, kind="mergesort")
    positives = labels[order] == 1
    true_positives = np.cumsum(positives)
    precision = true_positives / np.arange(1, len(scores) + 1)
    recall = true_positives / max(1, positives.sum())
    average_precision = float(np.sum(precision[positives]) / max(1, positives.sum()))
    return precision, recall, average_precision


def confusion_matrix(scores: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> list[list[int]]:
    """[[correct judged correct, correct judged wrong], [wrong judged correct, wrong judged wrong]] at threshold."""
    predicted = scores > threshold
    correct = labels == 1
    return [[int((predicted & correct).sum()), int((~predicted & correct).sum())],
            [int((predicted & ~correct).sum()), int((~predicted & ~correct).sum())]]
