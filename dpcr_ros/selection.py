"""Algorithm 1 of Decision PCR (hypothesis selection) over an abstract scorer, and rule-based baseline scorers.

Algorithm 1 (paper Sec. 3.3, docs/METHOD.md section 6): walk the hypotheses in the front end's order (SC2: by inlier
count), keep those the sight-view constraint passes until ``max_kept`` (the paper's m) are kept, score the kept ones
in order, return at once the first whose score exceeds ``score_threshold``, else the best-scored one.

A :class:`Scorer` does its per-pair work once in ``for_pair`` (KD-trees, subsampling); the returned
:class:`PairScorer` scores batches of hypotheses in rank order. The decision model (model.py) is one scorer; the
baselines here are the usual rule-based ones: SC2's inlier count, ICP fitness after a few ICP steps (the loop-closure
check of LIO-SAM style systems), and a truncated chamfer distance. Their scores are not calibrated probabilities, so
run them with ``score_threshold=inf`` ("score all m, take the best"); only the decision model's calibrated score makes
the early stop meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import (DegenerateCorrespondencesError, DpcrError, InvalidTransformError, NoHypothesesError,
                             VerificationCancelled)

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
                      score_threshold: float = 0.6, batch_size: int = 16, cancel=None) -> Selection:
    """Algorithm 1: SVC filter up to ``max_kept`` hypotheses in order, score them in order, stop early above
    ``score_threshold``, else return the best-scored one.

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


# ---------------------------------------------------------------------------------------------------------------
# Rule-based baseline scorers.  Clouds are the (voxelised) clouds of the pair, N x 3 metres.


def _moved(hypotheses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k, N, 3): ``points`` under each of the (k, 4, 4) hypotheses."""
    return np.einsum("kij,nj->kni", hypotheses[:, :3, :3], points) + hypotheses[:, None, :3, 3]


class InlierCountScorer:
    """SC2's own criterion: number of correspondences with residual ||T p - q|| < ``inlier_threshold_m``."""

    name = "inlier_count"
    needs_correspondences = True  # counts residuals of the pair's FPFH matches

    def __init__(self, inlier_threshold_m: float = 0.10):
        if not inlier_threshold_m > 0:
            raise ValueError(f"inlier_threshold_m must be > 0 m, got {inlier_threshold_m}")
        self.inlier_threshold_m = float(inlier_threshold_m)

    def for_pair(self, source, target, correspondences=None) -> "_InlierCountPairScorer":
        if correspondences is None or len(correspondences) == 0:
            raise DegenerateCorrespondencesError("InlierCountScorer needs the pair's correspondences")
        return _InlierCountPairScorer(np.asarray(correspondences.source_points, dtype=np.float64),
                                      np.asarray(correspondences.target_points, dtype=np.float64),
                                      self.inlier_threshold_m)


class _InlierCountPairScorer:
    def __init__(self, source_points: np.ndarray, target_points: np.ndarray, inlier_threshold_m: float):
        self.source_points, self.target_points = source_points, target_points
        self.inlier_threshold_m = inlier_threshold_m

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        residuals = np.linalg.norm(_moved(hypotheses, self.source_points) - self.target_points, axis=2)
        return (residuals < self.inlier_threshold_m).sum(axis=1).astype(np.float64)


class ChamferScorer:
    """Negative symmetric chamfer distance with each nearest-neighbour distance truncated at ``truncation_m``:
    score = -(mean_p min(d(Tp, Q), tau) + mean_q min(d(T^-1 q, P), tau)) / 2, in metres (0 is perfect)."""

    name = "chamfer"
    needs_correspondences = False

    def __init__(self, truncation_m: float = 0.10):
        if not truncation_m > 0:
            raise ValueError(f"truncation_m must be > 0 m, got {truncation_m}")
        self.truncation_m = float(truncation_m)

    def for_pair(self, source, target, correspondences=None) -> "_ChamferPairScorer":
        return _ChamferPairScorer(validate_cloud(source, "source"), validate_cloud(target, "target"),
                                  self.truncation_m)


class _ChamferPairScorer:
    def __init__(self, source: np.ndarray, target: np.ndarray, truncation_m: float):
        self.source, self.target, self.truncation_m = source, target, truncation_m
        self.source_tree, self.target_tree = cKDTree(source), cKDTree(target)

    def _mean_truncated(self, tree: cKDTree, points: np.ndarray) -> float:
        distances, _ = tree.query(points, k=1, distance_upper_bound=self.truncation_m)
        return float(np.minimum(distances, self.truncation_m).mean())  # misses come back as inf

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        scores = np.empty(len(hypotheses))
        for k, hypothesis in enumerate(hypotheses):
            rotation, translation = hypothesis[:3, :3], hypothesis[:3, 3]
            forward = self._mean_truncated(self.target_tree, self.source @ rotation.T + translation)
            backward = self._mean_truncated(self.source_tree, (self.target - translation) @ rotation)
            scores[k] = -0.5 * (forward + backward)
        return scores


class ICPFitnessScorer:
    """ICP fitness after a few point-to-point ICP steps from the hypothesis (open3d), as loop-closure checks of
    LIO-SAM style systems do: fitness = share of source points with a target point within
    ``max_correspondence_m`` after ``iterations`` steps; ties broken by lower inlier RMSE.

    The score is the fitness ICP reaches from the hypothesis, but Algorithm 1 returns the hypothesis itself: the
    selection is about the hypothesis the front end proposed (and SVC checked). Refining the selected one is the
    verifier's refinement stage (refinement.py), the same for every scorer.
    """

    name = "icp_fitness"
    needs_correspondences = False

    def __init__(self, max_correspondence_m: float = 0.10, iterations: int = 3):
        if not max_correspondence_m > 0:
            raise ValueError(f"max_correspondence_m must be > 0 m, got {max_correspondence_m}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.max_correspondence_m = float(max_correspondence_m)
        self.iterations = int(iterations)

    def for_pair(self, source, target, correspondences=None) -> "_ICPPairScorer":
        return _ICPPairScorer(validate_cloud(source, "source"), validate_cloud(target, "target"),
                              self.max_correspondence_m, self.iterations)


class _ICPPairScorer:
    def __init__(self, source: np.ndarray, target: np.ndarray, max_correspondence_m: float, iterations: int):
        import open3d as o3d

        self._registration = o3d.pipelines.registration
        self.source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
        self.target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
        self.max_correspondence_m = max_correspondence_m
        self.criteria = self._registration.ICPConvergenceCriteria(max_iteration=iterations)
        # Fitness moves in steps of 1 / N, so an RMSE term below half a step only breaks ties.
        self._tie_weight = 0.5 / len(source)

    def _icp(self, hypothesis: np.ndarray):
        return self._registration.registration_icp(
            self.source, self.target, self.max_correspondence_m, hypothesis,
            self._registration.TransformationEstimationPointToPoint(), self.criteria)

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        scores = np.empty(len(hypotheses))
        for k, hypothesis in enumerate(np.asarray(hypotheses, dtype=np.float64)):
            result = self._icp(hypothesis)
            rmse = result.inlier_rmse / self.max_correspondence_m if result.fitness > 0 else 1.0
            scores[k] = result.fitness - self._tie_weight * rmse
        return scores


# ----------------------------------------------------------------------------------- LiDAR SLAM stacks' own gates
# The checks two ROS LiDAR SLAM stacks run on a loop-closure candidate, with their defaults. Each is a
# scorer (Algorithm 1 can rank hypotheses by it) and a gate (``accepts``: the stack's own accept rule on one
# candidate). Both refine the candidate by ICP first; as with ICPFitnessScorer, Algorithm 1 returns the hypothesis
# itself, and ``refined(hypothesis)`` gives the pose the stack would put into its pose graph.


class LioSamFitnessScorer:
    """LIO-SAM's loop check (mapOptimization.cpp, performLoopClosure): PCL point-to-point ICP from the candidate
    (max correspondence distance 2 x historyKeyframeSearchRadius = 30 m, 100 iterations, transformation and
    Euclidean fitness epsilons 1e-6, no RANSAC), then PCL's ``getFitnessScore()``: the mean SQUARED distance from
    each moved source point to its nearest target point, over all points (m^2). Accepted when ICP converged and
    the fitness score is <= historyKeyframeFitnessScore (0.3). PCL's ICP reports convergence also when it stops at
    its iteration limit, so in practice only the fitness score decides; open3d's ICP stands in for PCL's.

    Score = -fitness score (higher is better), so ``accepts(score)`` is ``-score <= fitness_gate_m2``."""

    name = "lio_sam_fitness"
    needs_correspondences = False

    def __init__(self, fitness_gate_m2: float = 0.3, max_correspondence_m: float = 30.0, iterations: int = 100):
        if not (fitness_gate_m2 > 0 and max_correspondence_m > 0 and iterations >= 1):
            raise ValueError("fitness_gate_m2 and max_correspondence_m must be > 0 and iterations >= 1")
        self.fitness_gate_m2 = float(fitness_gate_m2)
        self.max_correspondence_m = float(max_correspondence_m)
        self.iterations = int(iterations)

    @property
    def accept_threshold(self) -> float:
        """The gate on the score: accepted when score >= this (-historyKeyframeFitnessScore)."""
        return -self.fitness_gate_m2

    def accepts(self, score: float) -> bool:
        return bool(np.isfinite(score) and score >= self.accept_threshold)

    def for_pair(self, source, target, correspondences=None) -> "_LioSamPairScorer":
        return _LioSamPairScorer(validate_cloud(source, "source"), validate_cloud(target, "target"), self)


class _LioSamPairScorer:
    def __init__(self, source: np.ndarray, target: np.ndarray, scorer: LioSamFitnessScorer):
        import open3d as o3d

        self._registration = o3d.pipelines.registration
        self.source_points, self.target_tree = source, cKDTree(target)
        self.source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
        self.target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
        self.scorer = scorer
        self.criteria = self._registration.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                                                  max_iteration=scorer.iterations)

    def refined(self, hypothesis: np.ndarray) -> np.ndarray:
        return np.asarray(self._registration.registration_icp(
            self.source, self.target, self.scorer.max_correspondence_m, np.asarray(hypothesis, np.float64),
            self._registration.TransformationEstimationPointToPoint(), self.criteria).transformation)

    def fitness_score(self, transform: np.ndarray) -> float:
        """PCL's getFitnessScore(): mean squared nearest-neighbour distance of the moved source points (m^2)."""
        distances, _ = self.target_tree.query(self.source_points @ transform[:3, :3].T + transform[:3, 3], k=1)
        return float(np.mean(distances ** 2))

    def check(self, hypothesis: np.ndarray) -> tuple[np.ndarray, float]:
        """The stack's check of one candidate: (ICP's pose, score of that pose)."""
        refined = self.refined(hypothesis)
        return refined, -self.fitness_score(refined)

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        return np.array([self.check(h)[1] for h in np.asarray(hypotheses, np.float64)])


class KissSlamOverlapScorer:
    """KISS-SLAM's loop check (kiss_slam.loop_closer.LoopCloser.validate_closure): point-to-plane ICP between the
    two local maps from the candidate (open3d, max correspondence distance sqrt(3) x voxel, relative RMSE 1e-4),
    then the voxel overlap: both maps put into one voxel map of ``voxel_m`` (MapClosures' density-map resolution,
    0.5 m), overlap = (source voxels + target points - union voxels) / min(source voxels, target points).
    Accepted when overlap > ``overlap_gate`` (0.4). KISS-SLAM's local maps are voxel maps of that size with a
    normal per voxel; here both clouds are voxelised at ``voxel_m`` and the target's normals estimated from 30
    neighbours within 3 voxels. (KISS-SLAM only gets here once MapClosures found >= 5 BEV feature inliers; the
    candidates given here stand in for what that detector proposes.)

    Score = the overlap, so ``accepts(score)`` is ``score > overlap_gate``."""

    name = "kiss_slam_overlap"
    needs_correspondences = False

    def __init__(self, overlap_gate: float = 0.4, voxel_m: float = 0.5):
        if not (0.0 < overlap_gate < 1.0 and voxel_m > 0):
            raise ValueError("overlap_gate must be in (0, 1) and voxel_m > 0")
        self.overlap_gate, self.voxel_m = float(overlap_gate), float(voxel_m)

    @property
    def accept_threshold(self) -> float:
        """The gate on the score (KISS-SLAM accepts overlap > it; the node's rule is score >= it)."""
        return self.overlap_gate

    def accepts(self, score: float) -> bool:
        return bool(np.isfinite(score) and score > self.overlap_gate)

    def for_pair(self, source, target, correspondences=None) -> "_KissSlamPairScorer":
        return _KissSlamPairScorer(validate_cloud(source, "source"), validate_cloud(target, "target"), self)


class _KissSlamPairScorer:
    def __init__(self, source: np.ndarray, target: np.ndarray, scorer: KissSlamOverlapScorer):
        import open3d as o3d

        from dpcr_ros.clouds import voxel_downsample

        self._registration = o3d.pipelines.registration
        self.scorer = scorer
        self.source_points = voxel_downsample(source, scorer.voxel_m)
        self.target_points = voxel_downsample(target, scorer.voxel_m)
        self.source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.source_points))
        self.target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.target_points))
        self.target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * scorer.voxel_m, max_nn=30))
        self.criteria = self._registration.ICPConvergenceCriteria(relative_rmse=1e-4)
        self.target_voxels = set(map(tuple, np.floor(self.target_points / scorer.voxel_m).astype(np.int64)))

    def refined(self, hypothesis: np.ndarray) -> np.ndarray:
        return np.asarray(self._registration.registration_icp(
            self.source, self.target, float(np.sqrt(3.0) * self.scorer.voxel_m), np.asarray(hypothesis, np.float64),
            self._registration.TransformationEstimationPointToPlane(), self.criteria).transformation)

    def overlap(self, transform: np.ndarray) -> float:
        moved = self.source_points @ transform[:3, :3].T + transform[:3, 3]
        source_voxels = set(map(tuple, np.floor(moved / self.scorer.voxel_m).astype(np.int64)))
        target_count = len(self.target_points)
        union = len(source_voxels | self.target_voxels)
        return (len(source_voxels) + target_count - union) / max(1, min(len(source_voxels), target_count))

    def check(self, hypothesis: np.ndarray) -> tuple[np.ndarray, float]:
        """The stack's check of one candidate: (ICP's pose, voxel overlap at that pose)."""
        refined = self.refined(hypothesis)
        return refined, self.overlap(refined)

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        return np.array([self.check(h)[1] for h in np.asarray(hypotheses, np.float64)])
