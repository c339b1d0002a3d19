"""A pose covariance for a verdict, so a pose-graph back end can weigh a loop closure by how sure the verdict is.

The mapping (docs/ROS_INTERFACE.md, "The stamped verdict"), in the order of geometry_msgs/PoseWithCovariance
(x, y, z in metres, then rotations about x, y, z in radians):

    fit residual  r   = RMS distance (m) of the source points that have a target point within ``max_distance_m``
                        after the transform (the refinement's own residual when it ran)
    translation   s_t = max(r, floor_m)                      (the fit cannot be trusted beyond the grid it ran on)
    rotation      s_r = s_t / max(lever_arm_m, s_t)           (the rotation that moves those points by s_t, rad)
    covariance    diag(s_t^2, s_t^2, s_t^2, s_r^2, s_r^2, s_r^2) / p,   p = max(confidence, min_confidence)

LIO-SAM feeds its ICP fitness score into the loop factor's noise in the same spirit; here the fit gives the size of
a right answer's error and the confidence inflates it when the verdict is unsure: a 0.5-confidence verdict counts
half as much in the graph as a sure one with the same fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import validate_cloud, voxel_downsample
from dpcr_ros.geometry import transform_points

MIN_CONFIDENCE = 1e-3  # a NaN or zero confidence still gives a finite (huge) covariance


@dataclass(frozen=True)
class Fit:
    """How well the transformed source lies on the target: ``fitness`` (share of source points with a target point
    within max_distance_m), ``rmse_m`` (RMS distance of those points, metres), ``lever_arm_m`` (RMS distance of
    those points from their centroid, metres: the arm over which a rotation error shows)."""

    fitness: float
    rmse_m: float
    lever_arm_m: float


def fit_of(source: np.ndarray, target: np.ndarray, transform: np.ndarray, max_distance_m: float) -> Fit:
    """The fit of ``transform`` (4 x 4, source -> target) between two clouds (N x 3 metres, e.g. voxelised)."""
    if not max_distance_m > 0:
        raise ValueError(f"max_distance_m must be > 0 m, got {max_distance_m}")
    moved = transform_points(np.asarray(transform, dtype=np.float64), validate_cloud(source, "source"))
    distances, _ = cKDTree(validate_cloud(target, "target")).query(moved, k=1, distance_upper_bound=max_distance_m)
    inliers = np.isfinite(distances)
    if not inliers.any():
        return Fit(0.0, float("inf"), 0.0)
    lever = moved[inliers] - moved[inliers].mean(axis=0)
    return Fit(fitness=float(inliers.mean()), rmse_m=float(np.sqrt(np.mean(distances[inliers] ** 2))),
               lever_arm_m=float(np.sqrt(np.mean(np.sum(lever ** 2, axis=1)))))


def pose_covariance(confidence: float, fit: Fit, floor_m: float) -> np.ndarray:
    """6 x 6 covariance (x, y, z, rot x, rot y, rot z; m^2 and rad^2) of a verdict; see the module docstring."""
    if not floor_m > 0:
        raise ValueError(f"floor_m must be > 0 m, got {floor_m}")
    confidence = float(confidence) if np.isfinite(confidence) else 0.0
    weight = min(1.0, max(confidence, MIN_CONFIDENCE))
    sigma_t = max(fit.rmse_m, floor_m) if np.isfinite(fit.rmse_m) else 1e3 * floor_m
    sigma_r = sigma_t / max(fit.lever_arm_m, sigma_t)
    return np.diag([sigma_t ** 2] * 3 + [sigma_r ** 2] * 3) / weight


def verdict_covariance(verdict, source: np.ndarray, target: np.ndarray, voxel_m: float,
                       score_is_probability: bool = True) -> tuple[np.ndarray, Fit]:
    """(6 x 6 covariance, fit) of a pipeline.Verdict's published transform: the fit on the ``voxel_m`` grid within
    2 voxels, floored at half a voxel; a baseline's score is not a probability (``score_is_probability`` False),
    so its covariance is the fit's alone. Raises ValueError when the verdict has no transform."""
    if verdict.transform is None:
        raise ValueError("the verdict selected no transform: there is no pose to give a covariance")
    fit = fit_of(voxel_downsample(source, voxel_m), voxel_downsample(target, voxel_m), verdict.transform,
                 max_distance_m=2.0 * voxel_m)
    confidence = verdict.score if score_is_probability else 1.0
    return pose_covariance(confidence, fit, floor_m=0.5 * voxel_m), fit
