"""The whole verification of one pair: voxelise, FPFH + SC2 hypotheses, SVC, Algorithm 1 over a scorer, refinement.

Used by the ROS node, the ``register`` CLI and the evaluator, so they all make the same decision:

    verifier = Verifier(VerifierConfig.indoor(), scorer)
    verdict = verifier.verify(source, target, source_viewpoint=Viewpoint.pinhole(), target_viewpoint=...)
    verdict.transform, verdict.score, verdict.accepted, verdict.timings_s     # what to publish
    verdict.selection.transform, verdict.selection.score, verdict.refinement  # Algorithm 1's pick, ICP's result

SVC runs only when both viewpoints are given (and ``use_svc``): an unknown viewpoint switches it off rather than
being guessed (docs/METHOD.md section 3).
"""

from __future__ import annotations

import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import numpy as np

from dpcr_ros.clouds import validate_cloud, voxel_downsample
from dpcr_ros.errors import DpcrError
from dpcr_ros.features import Correspondences, FeatureConfig, find_correspondences
from dpcr_ros.presets import UNCALIBRATED_ACCEPT_THRESHOLD
from dpcr_ros.refinement import Refinement, RefinementConfig, refine_and_check
from dpcr_ros.sc2 import HypothesisSet, SC2Config, generate_hypotheses
from dpcr_ros.selection import (DROPPED_BY_SVC, INVALID, SCORED, Scorer, Selection, SharedScores, check_hypotheses,
                                raise_if_cancelled, select_hypothesis)
from dpcr_ros.svc import SightViewConstraint, SVCConfig, Viewpoint

STAGES = ("downsample", "features", "matching", "sc2", "svc", "scoring", "refine", "total")


@dataclass
class VerifierConfig:
    """Everything one verification needs; presets ``indoor()`` (3DMatch, 5 cm) and ``outdoor()`` (KITTI, 30 cm).

    max_kept: the paper's m (hypotheses kept after SVC and scored). accept_threshold: the one decision threshold of
    the decision version: the published transform is accepted when its score >= it. score_threshold: Algorithm 1's
    early stop, which is never below the accept threshold (``stop_threshold``; use inf for the uncalibrated
    baseline scorers: score all m, take the best). device: SC2's torch device. refinement: ICP from Algorithm 1's
    selection, re-scored by the same scorer (refinement.py).

    Why the stop is tied to the accept threshold: the paper stops at the first score above 0.5-0.6 and returns it.
    With an accept threshold above that, a stop below it returns a hypothesis that is then rejected, although a
    later one might have passed (test_pipeline.py's test of the early stop shows it on data). Stopping at the
    accept threshold makes every early stop an accept, and a walk
    that finds no score above it returns the best scored hypothesis, which is then rejected only if no kept
    hypothesis reached the threshold. The price is scoring further on pairs whose best score is between the two.
    """

    features: FeatureConfig = field(default_factory=FeatureConfig.indoor)
    sc2: SC2Config = field(default_factory=SC2Config.indoor)
    svc: SVCConfig = field(default_factory=SVCConfig.indoor)
    use_svc: bool = True
    max_kept: int = 100
    score_threshold: float = 0.0     # raises the early stop above the accept threshold when set higher
    accept_threshold: float = UNCALIBRATED_ACCEPT_THRESHOLD  # presets.with_thresholds sets the scorer's own
    device: str = "cpu"
    refinement: RefinementConfig = field(default_factory=RefinementConfig.indoor)
    duplicate_re_deg: float = 1.5    # a hypothesis this close (and duplicate_te_m) to a scored one takes its score
    duplicate_te_m: float = 0.03     # (selection.SharedScores; a tenth of the criterion; 0: every one scored)

    @property
    def stop_threshold(self) -> float:
        """Algorithm 1's early stop: the first kept score above this ends the walk; never below the accept
        threshold, so an early stop is always an accept (class docstring)."""
        return max(float(self.score_threshold), float(self.accept_threshold))

    def __post_init__(self) -> None:
        if int(self.max_kept) < 1:
            raise DpcrError(f"VerifierConfig.max_kept (the paper's m) must be >= 1, got {self.max_kept}")
        for name in ("score_threshold", "accept_threshold"):
            if np.isnan(getattr(self, name)):
                raise DpcrError(f"VerifierConfig.{name} must be a number (inf allowed), got NaN")

    @classmethod
    def indoor(cls) -> "VerifierConfig":
        return cls()

    @classmethod
    def outdoor(cls) -> "VerifierConfig":
        return cls(features=FeatureConfig.outdoor(), sc2=SC2Config.outdoor(), svc=SVCConfig.outdoor(),
                   refinement=RefinementConfig.outdoor(), duplicate_re_deg=0.5, duplicate_te_m=0.06)


@dataclass
class Verdict:
    """What ``Verifier.verify`` decided and why: the selection (Algorithm 1's pick among the hypotheses, with
    per-hypothesis scores and drop reasons), the hypotheses it chose from, SC2's inlier counts (None when the
    caller gave the hypotheses), the refinement of the selection (None when refinement is disabled or nothing was
    selected), ``accepted`` (score >= accept_threshold, and unless RefinementConfig.lifts_accept the selection's
    score too when the refinement is published), seconds per stage (STAGES) and counts ("hypotheses",
    "invalid", "svc_rejected", "after_svc" = kept for scoring, "scored", "duplicates" = scored hypotheses that took
    a near one's score, "pruned" = scored by the model's cascade without the network).

    ``transform`` / ``score`` are the PUBLISHED ones: the refined transform and its score when the refinement was
    published (``refinement.published``), else the selection's; ``selection.transform`` / ``selection.score``
    always stay Algorithm 1's unrefined pick."""

    selection: Selection
    hypotheses: np.ndarray
    inlier_counts: np.ndarray | None
    accepted: bool
    timings_s: dict[str, float]
    counts: dict[str, int]
    refinement: Refinement | None = None

    @property
    def transform(self) -> np.ndarray | None:
        published = self.refinement is not None and self.refinement.published
        return self.refinement.transform if published else self.selection.transform

    @property
    def score(self) -> float:
        published = self.refinement is not None and self.refinement.published
        return self.refinement.score if published else self.selection.score


class _StageTimer:
    """Accumulates wall-clock seconds per stage."""

    def __init__(self):
        self.seconds = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start


class _Timed:
    """Wraps an SVC or a pair scorer so the time Algorithm 1 spends in it lands in one stage."""

    def __init__(self, inner, timer: _StageTimer, stage: str):
        self.inner, self.timer, self.stage = inner, timer, stage

    def check(self, hypotheses):
        with self.timer(self.stage):
            return self.inner.check(hypotheses)

    def score(self, hypotheses):
        with self.timer(self.stage):
            return self.inner.score(hypotheses)


class Verifier:
    """Verification of one pair with a fixed configuration and scorer (the decision model or a baseline)."""

    def __init__(self, config: VerifierConfig, scorer: Scorer):
        self.config, self.scorer = config, scorer

    def verify(self, source: np.ndarray, target: np.ndarray, hypotheses: np.ndarray | None = None,
               source_viewpoint: Viewpoint | None = None, target_viewpoint: Viewpoint | None = None,
               cancel=None) -> Verdict:
        """Verify the pair (source, target: N x 3 metres, any resolution). Without ``hypotheses`` (K, 4, 4), FPFH
        + SC2 generate them; given ones are checked (an empty list raises NoHypothesesError; NaN / non-rigid ones
        are marked "invalid"); a scorer with ``needs_correspondences`` (InlierCountScorer) then still gets the pair's
        FPFH matches. SVC runs when both viewpoints are given and ``config.use_svc``. ``cancel`` (anything with
        ``is_set()``, e.g. a threading.Event) is checked between stages and between Algorithm 1's batches; once it
        is set, errors.VerificationCancelled is raised. With ``config.refinement.enabled``, the selection is then
        refined and re-scored (refinement.refine_and_check)."""
        config, timer = self.config, _StageTimer()
        started = time.perf_counter()
        _check_viewpoints(source_viewpoint, target_viewpoint)
        if hypotheses is not None:
            hypotheses, _ = check_hypotheses(hypotheses)
        with timer("downsample"):
            source = voxel_downsample(validate_cloud(source, "source"), config.features.voxel_m)
            target = voxel_downsample(validate_cloud(target, "target"), config.features.voxel_m)
        correspondences, inlier_counts = None, None
        raise_if_cancelled(cancel)
        if hypotheses is None:
            correspondences, generated = fpfh_sc2_hypotheses(
                source, target, config.features, config.sc2, config.device, _origin(source_viewpoint),
                _origin(target_viewpoint), timer)
            hypotheses, inlier_counts = generated.hypotheses, generated.inlier_counts
        elif getattr(self.scorer, "needs_correspondences", False):
            # Given hypotheses bring no correspondences, but a correspondence scorer (InlierCountScorer) needs the
            # pair's own FPFH matches (docs/METHOD.md section 2), the same ones SC2 would have been given.
            correspondences = find_correspondences(source, target, config.features, None, _origin(source_viewpoint),
                                                   _origin(target_viewpoint), timer)
        raise_if_cancelled(cancel)
        svc = None
        if config.use_svc and source_viewpoint is not None and target_viewpoint is not None:
            with timer("svc"):
                svc = _Timed(SightViewConstraint(source, target, source_viewpoint, target_viewpoint, config.svc),
                             timer, "svc")
        with timer("scoring"):
            raw = self.scorer.for_pair(source, target, correspondences)
        shared = (SharedScores(raw, config.duplicate_re_deg, config.duplicate_te_m)
                  if config.duplicate_re_deg > 0 and config.duplicate_te_m > 0 else None)
        pair_scorer = _Timed(raw if shared is None else shared, timer, "scoring")
        selection = select_hypothesis(hypotheses, pair_scorer, svc, config.max_kept, config.stop_threshold,
                                      cancel=cancel)
        refinement = None
        if config.refinement.enabled and selection.transform is not None:
            raise_if_cancelled(cancel)
            with timer("refine"):  # the refined pose is scored afresh, never by a near one's score
                refinement = refine_and_check(source, target, selection.transform, selection.score,
                                              config.refinement, raw, None if svc is None else svc.inner)
        counts = _counts(selection)
        counts["duplicates"] = 0 if shared is None else shared.duplicates
        counts["pruned"] = int(getattr(raw, "pruned", 0))
        verdict = Verdict(selection, hypotheses, inlier_counts, accepted=False, timings_s=timer.seconds,
                          counts=counts, refinement=refinement)
        verdict.accepted = bool(verdict.score >= config.accept_threshold)  # NaN (nothing kept) -> False
        if refinement is not None and refinement.published and not config.refinement.lifts_accept:
            # ICP manufactures agreement (it pulls even a false loop into overlap): refinement may keep or lose an
            # accept, never win one the selection did not reach (RefinementConfig.lifts_accept)
            verdict.accepted = verdict.accepted and bool(selection.score >= config.accept_threshold)
        timer.seconds["total"] = time.perf_counter() - started
        return verdict


def fpfh_sc2_hypotheses(source: np.ndarray, target: np.ndarray, features: FeatureConfig, sc2: SC2Config,
                        device: str = "cpu", source_origin: np.ndarray | None = None,
                        target_origin: np.ndarray | None = None,
                        timer=None) -> tuple[Correspondences, HypothesisSet]:
    """The front end on two ALREADY voxelised clouds (N x 3, metres): FPFH matches, then SC2's ranked hypotheses
    (docs/METHOD.md section 2). Origins: sensor positions (each in its cloud's frame) that orient the normals.
    ``timer(stage)`` (optional context manager) times "features", "matching" and "sc2"."""
    timer = timer if timer is not None else (lambda stage: nullcontext())
    correspondences = find_correspondences(source, target, features, None, source_origin, target_origin, timer)
    with timer("sc2"):
        generated = generate_hypotheses(correspondences, sc2, device)
    return correspondences, generated


def _check_viewpoints(*viewpoints) -> None:
    for viewpoint in viewpoints:
        if viewpoint is not None and not isinstance(viewpoint, Viewpoint):
            raise DpcrError(f"a viewpoint must be an svc.Viewpoint or None, got {type(viewpoint).__name__}")


def _origin(viewpoint: Viewpoint | None) -> np.ndarray | None:
    return None if viewpoint is None else viewpoint.pose[:3, 3]


def _counts(selection: Selection) -> dict[str, int]:
    reasons = selection.drop_reasons
    return {"hypotheses": len(reasons), "invalid": reasons.count(INVALID),
            "svc_rejected": reasons.count(DROPPED_BY_SVC), "after_svc": len(selection.kept_indices), "scored": reasons.count(SCORED)}
