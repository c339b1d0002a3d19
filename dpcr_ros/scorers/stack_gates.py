"""The checks two ROS LiDAR SLAM stacks run on a loop-closure candidate, with their defaults: LIO-SAM's ICP fitness
and KISS-SLAM's voxel overlap. Each is a scorer (Algorithm 1 can rank hypotheses by it) and a gate (``accepts``:
the stack's own accept rule on one candidate). Both refine the candidate by ICP first; as with
baselines.ICPFitnessScorer, Algorithm 1 returns the hypothesis itself, and ``refined(hypothesis)`` gives the pose
the stack would put into its pose graph.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import validate_cloud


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
