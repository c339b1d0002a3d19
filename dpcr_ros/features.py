"""FPFH features and feature matching: clouds -> putative correspondences (docs/METHOD.md section 2).

The front end of Decision PCR is deliberately plain: FPFH on a voxel grid, each source point matched to its nearest
target feature (no mutual check, no ratio test), at most 8000 correspondences. Such correspondences carry many
outliers (inlier ratios of 1-40 %); SC2-PCR (sc2.py) turns them into ranked hypotheses.

:func:`find_correspondences` works on clouds that are ALREADY voxelised: the caller runs
``clouds.voxel_downsample(points, config.voxel_m)`` first, so that the same downsampled clouds can be reused by
SVC and the scorers without being recomputed here.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import estimate_normals, validate_cloud
from dpcr_ros.errors import DegenerateCorrespondencesError, InvalidCloudError

FPFH_DIMENSION = 33


@dataclass(frozen=True)
class FeatureConfig:
    """FPFH and matching parameters; distances in metres.

    Defaults are the indoor (3DMatch) values of docs/METHOD.md section 2: 5 cm voxel, normals over 10 cm / 30
    neighbours, FPFH over 25 cm / 100 neighbours, at most 8000 correspondences.
    """

    voxel_m: float = 0.05
    normal_radius_m: float = 0.10
    normal_max_neighbours: int = 30
    fpfh_radius_m: float = 0.25
    fpfh_max_neighbours: int = 100
    max_correspondences: int = 8000

    def __post_init__(self) -> None:
        for name in ("voxel_m", "normal_radius_m", "fpfh_radius_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"FeatureConfig.{name} must be a finite distance > 0 m, got {value}")
        for name in ("normal_max_neighbours", "fpfh_max_neighbours", "max_correspondences"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def for_voxel(cls, voxel_m: float, max_correspondences: int = 8000) -> "FeatureConfig":
        """Radii scaled with the voxel: normals over 2 voxels, FPFH over 5 voxels (the 3DMatch ratios)."""
        return cls(voxel_m=voxel_m, normal_radius_m=2.0 * voxel_m, fpfh_radius_m=5.0 * voxel_m,
                   max_correspondences=max_correspondences)

    @classmethod
    def indoor(cls) -> "FeatureConfig":
        """3DMatch / RGB-D fragments: 5 cm voxel, normals 10 cm, FPFH 25 cm."""
        return cls.for_voxel(0.05)

    @classmethod
    def outdoor(cls) -> "FeatureConfig":
        """KITTI-like LiDAR scans: 30 cm voxel, normals 60 cm, FPFH 1.5 m; 2000 correspondences. Set when SC2's
        second-order product ran in int8 (5 s with 2000, 132 s with 4000 on a simulated 64-beam pair, 1 core); in
        float32 it takes 0.7 / 2.0 / 9.1 s for 2000 / 4000 / 8000 synthetic correspondences (1 core), so the 8000
        of the reference figures (../shared/data README) are now within reach, not yet re-measured end to end."""
        return cls.for_voxel(0.30, max_correspondences=2000)


def compute_fpfh(points: np.ndarray, config: FeatureConfig, viewpoint: np.ndarray | None = None) -> np.ndarray:
    """FPFH descriptors (N, 33) float32 with L2-normalised rows, one per point of ``points`` (N x 3, metres).

    Normals come from open3d's PCA over ``config.normal_radius_m`` / ``normal_max_neighbours`` and are oriented
    towards ``viewpoint`` (the sensor position, origin by default): FPFH depends on the normal sign, so both clouds
    must orient theirs the same way for the descriptors to match. A point with no neighbour in the FPFH radius gets
    an all-zero row (it matches nothing well).
    """
    import open3d as o3d

    points = validate_cloud(points, name="cloud for FPFH")
    normals = estimate_normals(points, config.normal_radius_m, config.normal_max_neighbours, viewpoint)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=config.fpfh_radius_m, max_nn=config.fpfh_max_neighbours)
    features = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(cloud, search).data).T
    features = np.ascontiguousarray(features, dtype=np.float32)
    norms = np.linalg.norm(features, axis=1, keepdims=True)
    # L2 normalisation (docs/METHOD.md section 2) makes the Euclidean nearest neighbour a cosine-similarity match.
    np.divide(features, norms, out=features, where=norms > 0)
    return features


def match_features(source_features: np.ndarray, target_features: np.ndarray, max_correspondences: int,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """Nearest target feature for every source feature: (M, 2) int64 array of (source index, target index).

    No mutual check (docs/METHOD.md section 2). When there are more than ``max_correspondences`` source points, a
    random subset of that size (drawn with ``rng``, without replacement) is kept, sorted by source index.
    """
    source_features = np.asarray(source_features, dtype=np.float32)
    target_features = np.asarray(target_features, dtype=np.float32)
    for name, features in (("source features", source_features), ("target features", target_features)):
        if features.ndim != 2 or features.shape[0] == 0:
            raise InvalidCloudError(f"{name} must be a non-empty N x D array, got shape {features.shape}")
        if not np.all(np.isfinite(features)):
            raise InvalidCloudError(f"{name} hold NaN or Inf")
    if source_features.shape[1] != target_features.shape[1]:
        raise InvalidCloudError(f"feature dimensions differ: source {source_features.shape[1]}, "
                                f"target {target_features.shape[1]}")
    if max_correspondences < 1:
        raise ValueError(f"max_correspondences must be >= 1, got {max_correspondences}")
    source_indices = np.arange(source_features.shape[0])
    if source_indices.size > max_correspondences:
        rng = np.random.default_rng(0) if rng is None else rng
        source_indices = np.sort(rng.choice(source_indices, size=max_correspondences, replace=False))
    _, target_indices = cKDTree(target_features).query(source_features[source_indices], k=1, workers=-1)
    return np.stack([source_indices, np.asarray(target_indices, dtype=np.int64)], axis=1).astype(np.int64)


@dataclass
class Correspondences:
    """Putative correspondences (source_points[i] <-> target_points[i]), metres, with their indices into the
    (voxelised) clouds they were found in."""

    source_points: np.ndarray  # (M, 3) float64
    target_points: np.ndarray  # (M, 3) float64
    source_indices: np.ndarray  # (M,) int64
    target_indices: np.ndarray  # (M,) int64

    def __len__(self) -> int:
        return int(self.source_points.shape[0])

    @classmethod
    def from_points(cls, source_points: np.ndarray, target_points: np.ndarray) -> "Correspondences":
        """Correspondences given directly as two (M, 3) arrays of matched points (indices 0..M-1)."""
        source_points = np.asarray(source_points, dtype=np.float64)
        target_points = np.asarray(target_points, dtype=np.float64)
        if source_points.ndim != 2 or source_points.shape[1] != 3 or source_points.shape != target_points.shape:
            raise DegenerateCorrespondencesError(
                f"matched points must be two M x 3 arrays of equal shape, got {source_points.shape} and "
                f"{target_points.shape}")
        indices = np.arange(source_points.shape[0], dtype=np.int64)
        return cls(source_points, target_points, indices, indices.copy())


def find_correspondences(source: np.ndarray, target: np.ndarray, config: FeatureConfig,
                         rng: np.random.Generator | None = None,
                         source_viewpoint_origin: np.ndarray | None = None,
                         target_viewpoint_origin: np.ndarray | None = None,
                         timer: Callable[[str], AbstractContextManager] | None = None) -> Correspondences:
    """FPFH + nearest-neighbour matching between two ALREADY voxelised clouds (N x 3, metres).

    The caller voxelises with ``clouds.voxel_downsample(cloud, config.voxel_m)``; this function does not, so that
    the indices it returns refer to the clouds it was given. Viewpoint origins (sensor positions, each in its own
    cloud's frame, origin by default) orient the normals. Raises InvalidCloudError for empty / non-finite clouds
    and DegenerateCorrespondencesError when a cloud has fewer than 3 points (no rigid transform can follow).
    ``timer(stage)``, when given, is a context manager that times the "features" (FPFH) and "matching" stages (the
    pipeline's per-stage latencies).
    """
    timer = timer if timer is not None else (lambda stage: nullcontext())
    # Non-finite points are an error here, not silently dropped: dropping them would shift the returned indices.
    source = validate_cloud(source, name="source", drop_non_finite=False)
    target = validate_cloud(target, name="target", drop_non_finite=False)
    for name, cloud in (("source", source), ("target", target)):
        if cloud.shape[0] < 3:
            raise DegenerateCorrespondencesError(
                f"{name} has {cloud.shape[0]} points after voxelising at {config.voxel_m} m; at least 3 are needed "
                f"for a rigid transform")
    with timer("features"):
        source_features = compute_fpfh(source, config, source_viewpoint_origin)
        target_features = compute_fpfh(target, config, target_viewpoint_origin)
    with timer("matching"):
        pairs = match_features(source_features, target_features, config.max_correspondences, rng)
    return Correspondences(source_points=source[pairs[:, 0]], target_points=target[pairs[:, 1]],
                           source_indices=pairs[:, 0].copy(), target_indices=pairs[:, 1].copy())
