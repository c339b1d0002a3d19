"""Point operations KPConv needs, in numpy + scipy (docs/METHOD.md section 4): grid subsampling and radius neighbours.

Everything here runs on the CPU before the network (in DataLoader workers during training, once per pair plus a
little per hypothesis during scoring); the network itself (layers.py) only gathers with the index arrays made here.

Conventions:

* a *batch* of clouds is stacked: ``points`` (N, 3) with ``lengths`` (B,) giving how many consecutive rows belong to
  each cloud;
* a neighbour list is an int64 (M, H) array of row indices into the support points; a missing neighbour is the
  *shadow* index ``len(supports)`` (one past the last row): the network appends a shadow point far away with a zero
  feature there, so padding contributes nothing (KPConv's convention);
* at most ``cap`` neighbours within the radius are kept per query, the nearest ones (NeighbourIndex); the cap is
  calibrated on data (:func:`calibrate_cap`) and stored in the model config.
"""

from __future__ import annotations

import numpy as np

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


class NeighbourIndex:
    """Support points indexed for radius-bounded k-nearest search: open3d's hybrid search (C++, multi-threaded),
    which measured 2.5-2.9x faster than ``cKDTree.query(k, distance_upper_bound)`` on a 3DMatch-sized merged cloud
    with identical neighbour sets. ``radius`` is fixed when the index is built, as hybrid search requires."""

    def __init__(self, supports: np.ndarray, radius: float):
        supports = np.ascontiguousarray(supports, dtype=np.float64).reshape(-1, 3)
        self.n, self.radius = len(supports), float(radius)
        self._search = None
        if self.n:
            import open3d as o3d

            self._search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(supports))
            if not self._search.hybrid_index(self.radius):
                raise RuntimeError("open3d could not build the hybrid neighbour index")

    def query(self, queries: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray]:
        """The (at most ``cap``) nearest supports within the radius of each query, nearest first: (distances
        float64 (M, cap), indices int64 (M, cap)), missing entries inf / MISSING."""
        indices, squared = self._search_within(queries, cap)
        distances = np.sqrt(squared)
        distances[indices == MISSING] = np.inf
        return distances, indices

    def query_indices(self, queries: np.ndarray, cap: int) -> np.ndarray:
        """Like ``query``, indices only (int64 (M, cap), MISSING-padded): no distances converted."""
        return self._search_within(queries, cap, with_distances=False)[0]

    def _search_within(self, queries: np.ndarray, cap: int, with_distances: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None]:
        """(indices int64 (M, cap) MISSING-padded, squared distances float64 (M, cap) or None)."""
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if len(queries) == 0 or self.n == 0:
            return np.full((len(queries), cap), MISSING, np.int64), np.full((len(queries), cap), np.inf)
        import open3d as o3d

        indices, squared, _ = self._search.hybrid_search(o3d.core.Tensor(queries), self.radius, int(cap))
        indices = indices.numpy().astype(np.int64, copy=False).reshape(len(queries), cap)
        indices[indices < 0] = MISSING
        if not with_distances:
            return indices, None
        return indices, squared.numpy().astype(np.float64).reshape(len(queries), cap)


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
