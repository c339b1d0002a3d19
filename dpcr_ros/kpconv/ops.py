"""Point operations KPConv needs, in numpy + scipy (ALGORITHMS.md section 4): grid subsampling and radius neighbours.

Everything here runs on the CPU before the network (in DataLoader workers during training, once per pair plus a
little per hypothesis during scoring); the network itself (layers.py) only gathers with the index arrays made here.

Conventions:

* a *batch* of clouds is stacked: ``points`` (N, 3) with ``lengths`` (B,) giving how many consecutive rows belong to
  each cloud;
* a neighbour list is an int64 (M, H) array of row indices into the support points; a missing neighbour is the
  *shadow* index ``len(supports)`` (one past the last row): the network appends a shadow point far away with a zero
  feature there, so padding contributes nothing (KPConv's convention);
* at most ``cap`` neighbours are kept per query, the nearest ones; the cap is calibrated on data
  (:func:`calibrate_cap`) and stored in the model config.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: stands for "no neighbour" in the per-cloud lists that are stacked later (stack_neighbours maps it to the shadow)
MISSING = -1


def grid_subsample(points: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied cell of edge ``cell_m``: the barycentre of the points inside (KPConv's subsampling).

    Returns (subsampled points float64 (M, 3), cell of each input point int64 (N,)). Integer cell keys are packed
    into one int64 so a single ``np.unique`` finds the cells; sums are accumulated with ``np.add.at`` (index_add).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    keys = np.floor(points / cell_m).astype(np.int64)
    keys -= keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    packed = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
    _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None], inverse


def knn_within(tree: cKDTree, queries: np.ndarray, radius: float, cap: int,
               workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The (at most ``cap``) nearest support points of ``tree`` within ``radius`` of each query, nearest first.

    Returns (distances float64 (M, cap), indices int64 (M, cap)); missing entries have distance inf and index
    MISSING. ``cKDTree.query(k, distance_upper_bound)`` gives exactly these padded lists.
    """
    queries = np.asarray(queries, dtype=np.float64)
    if len(queries) == 0 or tree.n == 0:
        return np.full((len(queries), cap), np.inf), np.full((len(queries), cap), MISSING, np.int64)
    distances, indices = tree.query(queries, k=cap, distance_upper_bound=radius, workers=workers)
    distances = np.asarray(distances, dtype=np.float64).reshape(len(queries), cap)
    indices = np.asarray(indices, dtype=np.int64).reshape(len(queries), cap)
    indices[indices >= tree.n] = MISSING
    return distances, indices


def merge_neighbour_lists(distances_a: np.ndarray, indices_a: np.ndarray, distances_b: np.ndarray,
                          indices_b: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray]:
    """Merge two padded nearest-first lists of the same queries into the ``cap`` nearest of their union.

    This is what lets per-cloud neighbours be computed once per pair: the nearest ``cap`` points of a merged cloud
    are the nearest ``cap`` of (nearest ``cap`` of the own cloud) + (nearest ``cap`` of the other cloud).
    """
    distances = np.concatenate([distances_a, distances_b], axis=1)
    indices = np.concatenate([indices_a, indices_b], axis=1)
    order = np.argsort(distances, axis=1, kind="stable")[:, :cap]
    return np.take_along_axis(distances, order, axis=1), np.take_along_axis(indices, order, axis=1)


def trim_missing_columns(indices: np.ndarray) -> np.ndarray:
    """Drop trailing columns that are MISSING for every query (they would only cost time in the network)."""
    if indices.size == 0:
        return indices[:, :1] if indices.shape[1] else np.full((len(indices), 1), MISSING, np.int64)
    used = np.flatnonzero((indices != MISSING).any(axis=0))
    width = int(used[-1]) + 1 if len(used) else 1
    return indices[:, :width]


def stack_neighbours(lists: list[np.ndarray], query_lengths: list[int], support_lengths: list[int]) -> np.ndarray:
    """Stack per-cloud neighbour lists (indices local to each cloud, MISSING padding) into one batch list.

    Local indices are shifted by each cloud's support offset; MISSING becomes the shadow index (total supports).
    Widths may differ between clouds: narrower lists are padded with the shadow.
    """
    shadow = int(sum(support_lengths))
    width = max(max((lst.shape[1] for lst in lists), default=1), 1)
    total = int(sum(query_lengths))
    stacked = np.full((total, width), shadow, dtype=np.int64)
    row = 0
    offset = 0
    for lst, queries, supports in zip(lists, query_lengths, support_lengths):
        block = stacked[row:row + queries, :lst.shape[1]]
        block[...] = np.where(lst == MISSING, shadow, lst + offset)
        row += queries
        offset += supports
    return stacked


def calibrate_cap(counts: np.ndarray, percentile: float = 99.0, minimum: int = 8) -> int:
    """A neighbour cap from measured neighbour counts: their ``percentile``-th percentile (KPConv calibrates its
    neighbourhood limits the same way, so that almost no neighbourhood is truncated while padding stays small)."""
    counts = np.asarray(counts)
    if counts.size == 0:
        return minimum
    return max(minimum, int(np.ceil(np.percentile(counts, percentile))))
