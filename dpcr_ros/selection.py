"""Algorithm 1 of Decision PCR (hypothesis selection) over an abstract scorer.

Algorithm 1 (paper Sec. 3.3, docs/METHOD.md section 6): walk the hypotheses in the front end's order (SC2: by inlier
count), keep those the sight-view constraint passes until ``max_kept`` (the paper's m) are kept, score the kept ones
in order, return at once the first whose score exceeds ``score_threshold``, else the best-scored one.

A :class:`Scorer` does its per-pair work once in ``for_pair`` (KD-trees, subsampling); the returned
:class:`PairScorer` scores batches of hypotheses in rank order. The decision model (scoring.DecisionScorer) is one scorer; the
rule-based baselines and the SLAM stacks' loop checks are in scorers/. Their scores are not calibrated
probabilities, so run them with ``score_threshold=inf`` ("score all m, take the best"); only the decision model's
calibrated score makes the early stop meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dpcr_ros.errors import DpcrError, InvalidTransformError, NoHypothesesError, VerificationCancelled

# Why a hypothesis got no score (Selection.drop_reasons); "" means it was scored.
SCORED = ""
DROPPED_BY_SVC = "svc"
NOT_REACHED = "not_reached"
INVALID = "invalid"

_RIGID_TOLERANCE = 1e-3  # max |R^T R - I| entry of a hypothesis still treated as a rotation (float32 round trips)


@runtime_checkable
class PairScorer(Protocol):
    """Scores hypotheses of one pair (source, target); higher is better."""

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        """(k, 4, 4) hypotheses -> (k,) float scores; NaN means "could not score this one"."""
        ...


@runtime_checkable
class Scorer(Protocol):
    """Builds a :class:`PairScorer` for one pair; ``name`` labels it in reports and benchmarks."""

    name: str
    # Optional attribute, read with getattr(scorer, "needs_correspondences", False): True when for_pair needs the
    # pair's putative correspondences, which pipeline.Verifier then computes even for given hypotheses.

    def for_pair(self, source: np.ndarray, target: np.ndarray, correspondences=None) -> PairScorer:
        ...


@dataclass
class Selection:
    """Outcome of Algorithm 1 over K hypotheses, with what happened to each one.

    ``index`` / ``transform`` / ``score`` describe the selected hypothesis (None / None / NaN when no hypothesis
    survived validation and SVC, or none got a finite score). Per hypothesis: ``scores`` (NaN where not scored),
    ``violation_ratios`` (SVC's, NaN where not checked) and ``drop_reasons``: "" scored, "svc" rejected by the
    sight-view constraint, "not_reached" beyond the m kept or after the early stop, "invalid" non-finite or
    non-rigid. ``early_stopped`` is True when a score exceeded the threshold.
    """

    index: int | None
    transform: np.ndarray | None
    score: float
    scores: np.ndarray
    drop_reasons: list[str]
    early_stopped: bool
    violation_ratios: np.ndarray
    kept_indices: np.ndarray  # hypotheses kept after SVC (at most m), in order; scored up to the early stop


class SharedScores:
    """A pair scorer that scores near-identical hypotheses once: a hypothesis within ``re_deg`` and ``te_m`` of
    one already scored for this pair (earlier, or earlier in the same batch) takes that one's score, so the front
    end's repeats (SC2's first 100 hypotheses of a full pair are often a handful of poses) cost nothing. The radius
    is a small share of the criterion (presets: a tenth), inside which a stable score moves by far less than any
    decision needs. ``duplicates`` counts the hypotheses that took another's score."""

    def __init__(self, inner: PairScorer, re_deg: float, te_m: float):
        self.inner, self.re_deg, self.te_m = inner, float(re_deg), float(te_m)
        self.scored, self.scores = np.zeros((0, 4, 4)), np.zeros(0)
        self.duplicates = 0

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        from dpcr_ros.geometry import transform_errors

        hypotheses = np.asarray(hypotheses, np.float64).reshape(-1, 4, 4)
        source = np.full(len(hypotheses), -1)  # per hypothesis: the index (in the scored ones) whose score it takes
        fresh: list[int] = []
        for k, hypothesis in enumerate(hypotheses):
            known = np.concatenate([self.scored, hypotheses[fresh]])
            if len(known):
                re_deg, te_m = transform_errors(known, hypothesis)
                near = np.flatnonzero((re_deg <= self.re_deg) & (te_m <= self.te_m))
                if near.size:
                    source[k] = near[0]
                    continue
            source[k] = len(self.scored) + len(fresh)
            fresh.append(k)
        if fresh:
            self.scores = np.concatenate([self.scores, np.asarray(self.inner.score(hypotheses[fresh]), np.float64)
                                          .reshape(-1)])
            self.scored = np.concatenate([self.scored, hypotheses[fresh]])
        self.duplicates += len(hypotheses) - len(fresh)
        return self.scores[source]


def check_hypotheses(hypotheses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a hypothesis stack: returns (float64 (K, 4, 4) array, bool (K,) mask of the rigid, finite ones).

    A single 4 x 4 is promoted to a stack of one. Raises NoHypothesesError for an empty list and
    InvalidTransformError when the array is not (K, 4, 4); a NaN or non-rigid hypothesis is only marked invalid,
    so one bad hypothesis from a front end does not cost the whole pair.
    """
    hypotheses = np.asarray(hypotheses)
    if hypotheses.size == 0:
        raise NoHypothesesError("the hypothesis list is empty: there is nothing to select from")
    if not np.issubdtype(hypotheses.dtype, np.number):
        raise InvalidTransformError(f"hypotheses must be numbers, got dtype {hypotheses.dtype}")
    hypotheses = hypotheses.astype(np.float64)
    if hypotheses.shape == (4, 4):
        hypotheses = hypotheses[None]
    if hypotheses.ndim != 3 or hypotheses.shape[1:] != (4, 4):
        raise InvalidTransformError(f"hypotheses must be a (K, 4, 4) stack, got shape {hypotheses.shape}")
    finite = np.all(np.isfinite(hypotheses), axis=(1, 2))
    safe = np.where(finite[:, None, None], hypotheses, np.eye(4))  # keep NaN out of the checks below
    rotation = safe[:, :3, :3]
    orthonormal = np.abs(np.swapaxes(rotation, 1, 2) @ rotation - np.eye(3)).max(axis=(1, 2)) <= _RIGID_TOLERANCE
    proper = np.linalg.det(rotation) > 0
    last_row = np.all(np.abs(safe[:, 3] - [0.0, 0.0, 0.0, 1.0]) <= 1e-9, axis=1)
    return hypotheses, finite & orthonormal & proper & last_row


def select_hypothesis(hypotheses: np.ndarray, pair_scorer: PairScorer, svc=None, max_kept: int = 100,
                      score_threshold: float = float("inf"), batch_size: int = 16, cancel=None) -> Selection:
    """Algorithm 1: SVC filter up to ``max_kept`` hypotheses in order, score them in order, stop early above
    ``score_threshold`` (the verifier passes its accept threshold; default inf: score all m), else return the
    best-scored one.

    ``svc`` is a svc.SightViewConstraint (anything with ``.check(hypotheses) -> (ratios, passes)``) or None (no
    filter). SVC is evaluated only as far as needed to keep ``max_kept``. Scoring runs in batches of
    ``batch_size``; when a score exceeds the threshold, that hypothesis is returned and no further batch is scored
    (hypotheses later in the same batch keep the scores they got: they were computed, so they are reported).

    ``cancel`` (anything with ``is_set()``, e.g. a threading.Event) is checked before each SVC chunk and each scoring
    batch; once set, VerificationCancelled is raised, so a caller that is shutting down waits one batch at most.
    """
    if max_kept < 1:
        raise ValueError(f"max_kept (the paper's m) must be >= 1, got {max_kept}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    hypotheses, valid = check_hypotheses(hypotheses)
    count = hypotheses.shape[0]
    drop_reasons = np.where(valid, NOT_REACHED, INVALID).astype(object)
    violation_ratios = np.full(count, np.nan)
    scores = np.full(count, np.nan)

    # While count < m: keep the hypotheses SVC passes, in order. Checked in chunks of "as many as are still missing",
    # so SVC never looks at more hypotheses than Algorithm 1 would.
    candidates = np.flatnonzero(valid)
    kept: list[int] = []
    position = 0
    while len(kept) < max_kept and position < candidates.size:
        raise_if_cancelled(cancel)
        chunk = candidates[position:position + max_kept - len(kept)]
        position += chunk.size
        if svc is None:
            kept.extend(chunk.tolist())
            continue
        ratios, passed = svc.check(hypotheses[chunk])
        violation_ratios[chunk] = ratios
        passed = np.asarray(passed, dtype=bool)
        drop_reasons[chunk[~passed]] = DROPPED_BY_SVC
        kept.extend(chunk[passed].tolist())

    # Score in order; the first score > threshold ends the search (the paper's truncation).
    early_stopped = False
    for start in range(0, len(kept), batch_size):
        raise_if_cancelled(cancel)
        batch = np.asarray(kept[start:start + batch_size])
        batch_scores = np.asarray(pair_scorer.score(hypotheses[batch]), dtype=np.float64).reshape(-1)
        if batch_scores.shape != (batch.size,):
            raise DpcrError(f"the scorer returned {batch_scores.size} scores for {batch.size} hypotheses")
        scores[batch] = batch_scores
        drop_reasons[batch] = SCORED
        above = np.flatnonzero(batch_scores > score_threshold)
        if above.size:
            early_stopped = True
            break
    best = choose(scores, np.asarray(kept, dtype=np.int64), score_threshold)

    return Selection(index=best, transform=None if best is None else hypotheses[best].copy(),
                     score=float("nan") if best is None else float(scores[best]), scores=scores,
                     drop_reasons=[str(reason) for reason in drop_reasons], early_stopped=early_stopped,
                     violation_ratios=violation_ratios, kept_indices=np.asarray(kept, dtype=np.int64))


def choose(scores: np.ndarray, kept_indices: np.ndarray, score_threshold: float) -> int | None:
    """Algorithm 1's pick from the scores of the kept hypotheses (NaN: not scored): the first kept one, in order,
    whose score exceeds ``score_threshold``, else the best scored one; None when none has a finite score. Scoring
    all m and choosing afterwards gives what the early stop gives (evaluate replays it so)."""
    kept = [int(i) for i in kept_indices if np.isfinite(scores[i])]
    if not kept:
        return None
    for index in kept:
        if scores[index] > score_threshold:
            return index
    return max(kept, key=lambda i: scores[i])


def raise_if_cancelled(cancel) -> None:
    """Raise VerificationCancelled when ``cancel`` (None or anything with ``is_set()``) is set."""
    if cancel is not None and cancel.is_set():
        raise VerificationCancelled("the verification was cancelled")
