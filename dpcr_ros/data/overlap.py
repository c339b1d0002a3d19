"""Overlap of two clouds under a transform: the one definition the simulator, the loaders and the builder share.

Overlap (of a pair under its ground truth, or of a wrong hypothesis, paper Sec. 3.2) is the fraction of source
points that land within ``distance_m`` of some target point once the source is moved into the target frame. It is
asymmetric (measured on the source), as in the manifest of ../shared/data and PREDATOR's split files.

Default distances: 5 cm indoor (the 3DMatch voxel; on full-resolution fragments this gives 0.835 for redkitchen
1 -> 0, whose official overlap is 0.80) and 30 cm outdoor (the KITTI voxel).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import validate_cloud
from dpcr_ros.geometry import transform_points, validate_transform

INDOOR_OVERLAP_DISTANCE_M = 0.05
OUTDOOR_OVERLAP_DISTANCE_M = 0.30


def overlap_ratio(source: np.ndarray, target: np.ndarray, transform: np.ndarray | None = None,
                  distance_m: float = INDOOR_OVERLAP_DISTANCE_M, target_tree: cKDTree | None = None) -> float:
    """Fraction in [0, 1] of ``source`` points within ``distance_m`` metres of ``target`` after ``transform``.

    ``target_tree`` (a cKDTree over ``target``) may be passed to reuse it across many transforms.
    """
    if not distance_m > 0:
        raise ValueError(f"overlap distance must be > 0 m, got {distance_m}")
    source = validate_cloud(source, "source")
    if transform is not None:
        source = transform_points(validate_transform(transform), source)
    tree = target_tree if target_tree is not None else cKDTree(validate_cloud(target, "target"))
    distances, _ = tree.query(source, k=1, distance_upper_bound=distance_m)
    return float(np.mean(np.isfinite(distances)))


def overlap_ratios(source: np.ndarray, target_tree: cKDTree, hypotheses: np.ndarray,
                   distance_m: float = INDOOR_OVERLAP_DISTANCE_M) -> np.ndarray:
    """:func:`overlap_ratio` of one source for each of a (K, 4, 4) stack of hypotheses, against a prebuilt tree."""
    source = validate_cloud(source, "source")
    hypotheses = np.asarray(hypotheses, dtype=np.float64).reshape(-1, 4, 4)
    ratios = np.empty(len(hypotheses))
    for k, transform in enumerate(hypotheses):
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        distances, _ = target_tree.query(moved, k=1, distance_upper_bound=distance_m)
        ratios[k] = np.mean(np.isfinite(distances))
    return ratios
