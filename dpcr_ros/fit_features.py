"""Fit features: per point of a merged cloud, how close the other part comes, as two input features of the decision
model beside [1, tag].

The network sees the merged cloud on cells of its first level (10 cm indoors, 1 m for LiDAR), coarser than the
errors it must tell apart: a LiDAR hypothesis 60 cm off is right by KITTI's criterion, 1.2 m off wrong, and both
look aligned on 1 m cells. Before the merged cloud is subsampled, each point (at the resolution it is stored and
scored at: the preset's voxel) gets the distance d to the nearest point of the other part, and two features

    fit_near = 1 - min(d / near_m, 1),    fit_far = 1 - min(d / far_m, 1)

(1: the other part touches it; 0: nothing within the distance). A cell of the first level carries the mean of its
points' features. ``near_m`` is about the voxel (surfaces that coincide), ``far_m`` about twice the translation
criterion (a near miss). Distances are in the model's units (after its ``scale``).

The features depend only on the merged cloud, so training (train.py, on stored merged clouds) and scoring
(scoring.MergedPairScorer, per hypothesis) compute them alike; a checkpoint carries its two distances.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.errors import DpcrError

FIT_FEATURE_NAMES = ("fit_near", "fit_far")


@dataclass(frozen=True)
class FitFeatures:
    """The two distances of the fit features (model units); both 0: no fit features (the model of earlier
    versions, whose inputs are [1, tag] only)."""

    near_m: float = 0.0
    far_m: float = 0.0

    def __post_init__(self) -> None:
        if self.near_m < 0 or self.far_m < 0 or (self.active and not 0 < self.near_m < self.far_m):
            raise DpcrError(f"fit features need 0 < near_m < far_m (or both 0: off), got {self}")

    @property
    def active(self) -> bool:
        return bool(self.near_m or self.far_m)

    @property
    def count(self) -> int:
        return len(FIT_FEATURE_NAMES) if self.active else 0

    def values(self, distances: np.ndarray) -> np.ndarray:
        """(N, 2) float32 features of nearest-neighbour distances (inf: nothing near)."""
        distances = np.asarray(distances, np.float64)[:, None]
        scales = np.array([self.near_m, self.far_m])[None]
        return (1.0 - np.minimum(distances / scales, 1.0)).astype(np.float32)

    def distances(self, queries: np.ndarray, tree: cKDTree, workers: int = 1) -> np.ndarray:
        """Distance of each query to the nearest point of ``tree`` (inf beyond far_m); ``workers`` threads (-1: all
        cores; a scorer's latency, not a training data worker's, which shares the cores with the network)."""
        if len(queries) == 0:
            return np.zeros(0)
        if tree.n == 0:
            return np.full(len(queries), np.inf)
        distances, _ = tree.query(queries, k=1, distance_upper_bound=self.far_m, workers=workers)
        return distances

    def of_parts(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The features of the moved source's and the target's points (same frame, model units)."""
        return (self.values(self.distances(source, cKDTree(target))),
                self.values(self.distances(target, cKDTree(source))))

    def of_merged(self, points: np.ndarray, tags: np.ndarray) -> np.ndarray:
        """The features of a stored merged cloud's points ((N, 3) and tags, 1 = source), in its order."""
        points, source = np.asarray(points, np.float64), np.asarray(tags) == 1
        values = np.zeros((len(points), len(FIT_FEATURE_NAMES)), np.float32)
        values[source], values[~source] = self.of_parts(points[source], points[~source])
        return values

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict | None) -> "FitFeatures":
        values = dict(values or {})
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise DpcrError(f"unknown fit feature keys {sorted(unknown)}")
        return cls(near_m=float(values.get("near_m", 0.0)), far_m=float(values.get("far_m", 0.0)))


def cell_means(inverse: np.ndarray, cells: int, values: np.ndarray) -> np.ndarray:
    """Mean of ``values`` (N, F) over the points of each cell (``inverse``: the cell of each point)."""
    counts = np.maximum(np.bincount(inverse, minlength=cells), 1)
    sums = np.stack([np.bincount(inverse, weights=values[:, k], minlength=cells) for k in range(values.shape[1])],
                    axis=1) if values.shape[1] else np.zeros((cells, 0))
    return (sums / counts[:, None]).astype(np.float32)
