"""The point budget of the decision model: the merged cloud limited to where the two scans meet, at a size that
scores within a loop-closure budget. The model is trained with the budget of its checkpoint and scores
with the same one, so training and scoring see the same kind of cloud.

A LiDAR scan reaches 100 m and holds tens of thousands of points even at the model's first cell; most of it is
far from the other scan and says nothing about whether the two fit. In the merged cloud {T P, Q} (target frame,
model units, each part already on the model's first-cell grid, kpcnn.cloud_pyramid's level 0) the budget drops,
in this order:

1. ``radius_m``: points farther than this from the target frame's origin, horizontally (the target's sensor: a
   LiDAR scan is published in its sensor frame; for a target that is a map, publish it in the frame of the
   sensor position the loop was detected at). The source's points are measured after the hypothesis moves them,
   so a hypothesis that puts the source far away keeps little of it.
2. ``meeting_cell_m``: points whose column (a horizontal cell of this edge, bird's-eye view: LiDAR scenes are 2.5D
   and scanners differ in vertical field of view) has, in it or in one of its 8 neighbours, no point of the other
   part: what lies where only one scan looked (beyond the other's range, behind a plane cut, around a corner).
   What is left is where the two scans meet, plus one to two columns of margin.
3. ``max_points``: if more are left, a random subset of this many (uniform over the merged cloud, so each part
   keeps its share and the density stays even); scoring draws with a fixed seed, so a score is repeatable. With
   ``priorities`` (one random number per point of each part, drawn once per pair: the rigid inputs of
   model.DecisionModelConfig) the subset is the points of highest priority instead, so two hypotheses that keep
   nearly the same points keep nearly the same subset, and a small change of the pose does not redraw it.

If the meeting region would keep fewer than ``min_points`` points, it is skipped (2 is then not applied): a
hypothesis that makes the scans meet nowhere still shows the model two clouds, side by side.

An inactive budget (the default: every field 0) keeps everything: the indoor model has none.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dpcr_ros.errors import DpcrError

_NEIGHBOUR_OFFSETS = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], np.int64)
SCORING_SEED = 0  # the fixed seed of the random subset at scoring time


@dataclass(frozen=True)
class PointBudget:
    """What the model's merged cloud is limited to (module docstring); lengths in the model's units (after its
    ``scale``); 0 switches a limit off."""

    radius_m: float = 0.0
    meeting_cell_m: float = 0.0
    max_points: int = 0
    min_points: int = 200

    def __post_init__(self) -> None:
        if self.radius_m < 0 or self.meeting_cell_m < 0 or self.max_points < 0 or self.min_points < 0:
            raise DpcrError(f"point budget limits must be >= 0, got {self}")
        if self.max_points and self.max_points < self.min_points:
            raise DpcrError(f"point budget max_points ({self.max_points}) is below min_points ({self.min_points})")

    @property
    def active(self) -> bool:
        return bool(self.radius_m or self.meeting_cell_m or self.max_points)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict | None) -> "PointBudget":
        values = dict(values or {})
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise DpcrError(f"unknown point budget keys {sorted(unknown)}")
        return cls(radius_m=float(values.get("radius_m", 0.0)), meeting_cell_m=float(values.get("meeting_cell_m", 0.0)),
                   max_points=int(values.get("max_points", 0)), min_points=int(values.get("min_points", 200)))


def _columns(points: np.ndarray, cell_m: float) -> np.ndarray:
    """Horizontal cells (bird's-eye-view columns) of the points as (N, 2) integers."""
    return np.floor(points[:, :2] / cell_m).astype(np.int64)


def _pack(columns: np.ndarray) -> np.ndarray:
    """(N, 2) integer columns -> one int64 each."""
    return (columns[:, 0] << 32) + columns[:, 1]


def _near_other(own: np.ndarray, other: np.ndarray, cell_m: float) -> np.ndarray:
    """Which points of ``own`` have a point of ``other`` in their column or one of its 8 neighbours."""
    columns = _columns(own, cell_m)
    _, first, inverse = np.unique(_pack(columns), return_index=True, return_inverse=True)
    other_columns = np.unique(_pack(_columns(other, cell_m)))
    around = _pack((columns[first][:, None, :] + _NEIGHBOUR_OFFSETS[None]).reshape(-1, 2))
    slot = np.minimum(np.searchsorted(other_columns, around), len(other_columns) - 1)
    met = (other_columns[slot] == around).reshape(len(first), len(_NEIGHBOUR_OFFSETS)).any(axis=1)
    return met[inverse.reshape(-1)]


def apply_budget(source: np.ndarray, target: np.ndarray, budget: PointBudget,
                 rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The two parts of a merged cloud (moved source, target; (N, 3), target frame, model units, on the first-cell
    grid) limited by ``budget``; ``rng`` draws the random subset (None: the fixed scoring seed)."""
    if not budget.active:
        return source, target
    source_kept, target_kept = budget_masks(source, target, budget, rng)
    return np.asarray(source, np.float64)[source_kept], np.asarray(target, np.float64)[target_kept]


def budget_masks(source: np.ndarray, target: np.ndarray, budget: PointBudget,
                 rng: np.random.Generator | None = None,
                 priorities: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which points of each part (as for apply_budget) the budget keeps: two boolean masks. ``priorities``: per
    part, one number per point; the subset of step 3 keeps the highest (module docstring) instead of drawing."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    source_kept, target_kept = np.ones(len(source), bool), np.ones(len(target), bool)
    if not budget.active:
        return source_kept, target_kept
    if budget.radius_m:
        source_kept &= np.einsum("ij,ij->i", source[:, :2], source[:, :2]) <= budget.radius_m ** 2
        target_kept &= np.einsum("ij,ij->i", target[:, :2], target[:, :2]) <= budget.radius_m ** 2
    if budget.meeting_cell_m and source_kept.any() and target_kept.any():
        source_met = _near_other(source[source_kept], target[target_kept], budget.meeting_cell_m)
        target_met = _near_other(target[target_kept], source[source_kept], budget.meeting_cell_m)
        if source_met.sum() + target_met.sum() >= budget.min_points:
            source_kept[np.flatnonzero(source_kept)[~source_met]] = False
            target_kept[np.flatnonzero(target_kept)[~target_met]] = False
    total = int(source_kept.sum() + target_kept.sum())
    if budget.max_points and total > budget.max_points:
        keep = np.zeros(total, bool)
        if priorities is not None:
            eligible = np.concatenate([np.asarray(priorities[0])[source_kept], np.asarray(priorities[1])[target_kept]])
            keep[np.argpartition(-eligible, budget.max_points - 1)[:budget.max_points]] = True
        else:
            rng = np.random.default_rng(SCORING_SEED) if rng is None else rng
            keep[rng.choice(total, budget.max_points, replace=False)] = True
        source_count = int(source_kept.sum())
        source_kept[np.flatnonzero(source_kept)[~keep[:source_count]]] = False
        target_kept[np.flatnonzero(target_kept)[~keep[source_count:]]] = False
    return source_kept, target_kept
