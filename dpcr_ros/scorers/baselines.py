"""The rule-based baseline scorers Algorithm 1 can select with (selection.Scorer): SC2's inlier count, ICP fitness
after a few ICP steps, a truncated chamfer distance. Clouds are the (voxelised) clouds of the pair, N x 3 metres.
Their scores are not calibrated probabilities: run them with ``score_threshold=inf`` (score all m, take the best).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import DegenerateCorrespondencesError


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
