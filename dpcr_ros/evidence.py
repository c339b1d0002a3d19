"""The front end's evidence about a hypothesis, as inputs of the decision model beside the merged cloud's geometry.

The paper's network sees only the merged cloud. The front end knows more: its putative correspondences (FPFH
matches, features.py), and under a hypothesis each match either agrees (residual ||T p - q|| under SC2's inlier
threshold tau) or not. On real scans SC2's plain inlier count separates right from wrong hypotheses across pairs
better than the geometry alone does, so the model sees what the matches say, in two ways:

* **scalars** (``EVIDENCE_NAMES``, one vector per hypothesis, into the head beside the network's global feature):
  the inlier count at tau, tau / 2 and tau / 4 (a right hypothesis's inliers crowd near zero residual, chance
  agreement spreads over the ball: 1 / 8 of the chance inliers at tau lie within tau / 2), the inlier ratio,
  the number of matches, and how many cells of ``5 tau`` the inliers' target points occupy (a right hypothesis is
  backed all over the overlap, a look-alike by one patch). Counts enter as log(1 + n) / 5.
* **a per-point mark** (``POINT_EVIDENCE_NAMES``, an input feature beside [1, tag] and the fit features): 1 for a
  point that is an endpoint of an inlier match at tau, else 0; a first-level cell carries the mean of its points'
  marks, so the network sees where the agreement lies.

Both come from the merged cloud and the matches alone (residual = distance between a match's two points in the
merged cloud, the source already moved by the hypothesis), so training (stored merged clouds with their matches,
data/shards.py) and scoring (scoring.MergedPairScorer, per hypothesis) compute them alike. A caller that gives
only poses (a SLAM detector's guess) gets the scorer's own FPFH matches of the pair (``voxel_m``,
``max_matches``: the preset's front end), the same ones the dataset builder stored.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dpcr_ros.errors import DpcrError

EVIDENCE_NAMES = ("inliers", "inliers_half", "inliers_quarter", "inlier_ratio", "matches", "inlier_cells")
POINT_EVIDENCE_NAMES = ("inlier_endpoint",)
_LOG_SCALE = 5.0        # log(1 + n) / 5: 0 .. ~2 for up to 20k
_CELL_FACTOR = 5.0      # inlier cells are 5 tau on a side


@dataclass(frozen=True)
class Evidence:
    """What the evidence is computed with: ``inlier_m`` (SC2's inlier threshold, model units; 0: no evidence, the
    model of earlier versions) and the front end that finds the matches when a caller gives none (FPFH on a voxel
    of ``voxel_m`` metres, at most ``max_matches``)."""

    inlier_m: float = 0.0
    voxel_m: float = 0.0
    max_matches: int = 0

    def __post_init__(self) -> None:
        if self.inlier_m < 0 or self.voxel_m < 0 or self.max_matches < 0:
            raise DpcrError(f"evidence settings must be >= 0, got {self}")
        if self.active and not (self.voxel_m > 0 and self.max_matches > 0):
            raise DpcrError(f"evidence needs the front end's voxel_m and max_matches, got {self}")

    @property
    def active(self) -> bool:
        return self.inlier_m > 0

    @property
    def size(self) -> int:
        return len(EVIDENCE_NAMES) if self.active else 0

    def scalars(self, residuals: np.ndarray, target_points: np.ndarray) -> np.ndarray:
        """(k, len(EVIDENCE_NAMES)) float32 of the residuals (k, M) of M matches under k hypotheses, and the
        matches' target points (M, 3) (same units)."""
        residuals = np.atleast_2d(np.asarray(residuals, np.float64))
        count = residuals.shape[1]
        tau = self.inlier_m
        inliers = residuals < tau
        values = np.zeros((len(residuals), len(EVIDENCE_NAMES)), np.float32)
        if count == 0:
            return values
        values[:, 0] = np.log1p(inliers.sum(axis=1)) / _LOG_SCALE
        values[:, 1] = np.log1p((residuals < tau / 2).sum(axis=1)) / _LOG_SCALE
        values[:, 2] = np.log1p((residuals < tau / 4).sum(axis=1)) / _LOG_SCALE
        values[:, 3] = inliers.mean(axis=1)
        values[:, 4] = np.log1p(count) / _LOG_SCALE
        cells = np.floor(np.asarray(target_points, np.float64) / (_CELL_FACTOR * tau)).astype(np.int64)
        _, cell_of_match = np.unique(cells, axis=0, return_inverse=True)
        cell_of_match = cell_of_match.reshape(-1)
        for row, mask in enumerate(inliers):
            values[row, 5] = np.log1p(len(np.unique(cell_of_match[mask]))) / _LOG_SCALE
        return values

    def marks(self, residuals: np.ndarray, matches: np.ndarray, count: int) -> np.ndarray:
        """(count, 1) float32: 1 for the points (indices ``matches`` (M, 2) into a cloud of ``count`` points) that
        are an endpoint of an inlier match (``residuals`` (M,)), else 0."""
        marks = np.zeros((count, len(POINT_EVIDENCE_NAMES)), np.float32)
        inlier = np.asarray(matches)[np.asarray(residuals) < self.inlier_m]
        marks[inlier.reshape(-1), 0] = 1.0
        return marks

    def of_merged(self, points: np.ndarray, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The scalars (len(EVIDENCE_NAMES),) and per-point marks (N, 1) of a stored merged cloud (points in model
        units) whose ``matches`` index its points (source point, target point)."""
        points, matches = np.asarray(points, np.float64), np.asarray(matches, np.int64).reshape(-1, 2)
        residuals = np.linalg.norm(points[matches[:, 0]] - points[matches[:, 1]], axis=1)
        return self.scalars(residuals[None], points[matches[:, 1]])[0], self.marks(residuals, matches, len(points))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict | None) -> "Evidence":
        values = dict(values or {})
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise DpcrError(f"unknown evidence keys {sorted(unknown)}")
        return cls(inlier_m=float(values.get("inlier_m", 0.0)), voxel_m=float(values.get("voxel_m", 0.0)),
                   max_matches=int(values.get("max_matches", 0)))


def residuals_of(hypotheses: np.ndarray, source_points: np.ndarray, target_points: np.ndarray,
                 scale: float = 1.0) -> np.ndarray:
    """(k, M) residuals ||T p - q|| (times ``scale``: model units) of M matches (p, q) under k hypotheses."""
    moved = np.einsum("kij,mj->kmi", hypotheses[:, :3, :3], source_points) + hypotheses[:, None, :3, 3]
    return np.linalg.norm(moved - target_points[None], axis=2) * scale
