"""Scoring many hypotheses of one pair with the decision model: the scorer Algorithm 1 calls (selection.Scorer).

Default path (MergedPairScorer): per hypothesis the merged cloud {T P, Q} is prepared exactly as training prepares a
stored sample (point budget and fit features included), the target's pyramid once per pair, a batch's neighbours
searched at once.

Reuse path (DecisionPairScorer): per pair, each cloud is scaled, grid-subsampled at every level in its OWN frame and
its own neighbour lists (conv and pooling) and neighbour indices are computed once. Per hypothesis only the moved
source points and the cross-cloud neighbours are computed (source queries against the target's index in the target
frame, target queries against the source's index in the source frame), and each query's own and cross lists are
merged into its nearest ``cap``. This equals building the merged cloud's inputs from scratch with
:func:`dpcr_ros.kpconv.kpcnn.prepare_merged` (the reference path, test_model.py checks it) because the model defines
the merged cloud's levels as the union of its parts' own subsamplings (see kpcnn.py).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from dpcr_ros.checkpoint import default_model_path, load_checkpoint
from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import InvalidTransformError
from dpcr_ros.kpconv import ops
from dpcr_ros.kpconv.kpcnn import (KPCNNBatch, PreparedCloud, budgeted_parts, budgeted_pyramids, cloud_pyramid,
                                   collate, collate_merged)
from dpcr_ros.model import DecisionModel


def _validate_hypotheses(hypotheses: np.ndarray) -> np.ndarray:
    hypotheses = np.asarray(hypotheses, dtype=np.float64)
    if hypotheses.ndim == 2:
        hypotheses = hypotheses[None]
    if hypotheses.ndim != 3 or hypotheses.shape[1:] != (4, 4):
        raise InvalidTransformError(f"hypotheses must be a (k, 4, 4) stack, got shape {hypotheses.shape}")
    if not np.all(np.isfinite(hypotheses)):
        raise InvalidTransformError("hypotheses hold NaN or Inf")
    return hypotheses


def _shift(indices: np.ndarray, offset: int) -> np.ndarray:
    return np.where(indices == ops.MISSING, ops.MISSING, indices + offset)


class _BatchedPairScorer:
    """Scores hypotheses of one pair in batches through the network; subclasses say how a batch of merged clouds is
    prepared (``prepare_batch(transforms) -> KPCNNBatch``). ``timings`` accumulates seconds per stage (benchmarks read it)."""

    model: DecisionModel
    batch_size: int
    device: str | torch.device
    timings: dict

    def prepare_batch(self, transforms: np.ndarray) -> KPCNNBatch:
        """The network's batch of the merged clouds of several hypotheses."""
        raise NotImplementedError

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        """Score = softmax(v)_t in [0, 1] of each hypothesis ((k, 4, 4), mapping source into target)."""
        hypotheses = _validate_hypotheses(hypotheses)
        scores = np.zeros(len(hypotheses))
        for start in range(0, len(hypotheses), self.batch_size):
            began = time.perf_counter()
            transforms = hypotheses[start:start + self.batch_size]
            batch = self.prepare_batch(transforms).to(self.device)
            searched = time.perf_counter()
            scores[start:start + len(transforms)] = self.model.scores(batch).cpu().numpy()
            self.timings["neighbours_s"] += searched - began
            self.timings["network_s"] += time.perf_counter() - searched
        return scores


class DecisionPairScorer(_BatchedPairScorer):
    """Scores hypotheses of one (source, target) pair; per-pair work done once at construction."""

    def __init__(self, model: DecisionModel, source: np.ndarray, target: np.ndarray, batch_size: int = 16,
                 device: str | torch.device = "cpu"):
        self.model, self.batch_size, self.device = model, max(1, int(batch_size)), device
        config = model.config.network
        scale = model.config.scale
        self.config, self.scale = config, scale
        self.source_levels = cloud_pyramid(validate_cloud(source, "source") * scale, config)
        self.target_levels = cloud_pyramid(validate_cloud(target, "target") * scale, config)
        self.source_indices = [ops.NeighbourIndex(points, config.radius_m(level))
                               for level, points in enumerate(self.source_levels)]
        self.target_indices = [ops.NeighbourIndex(points, config.radius_m(level))
                               for level, points in enumerate(self.target_levels)]
        # per level, per cloud: own conv lists and own pooling lists (queries of the next level), as
        # (distances, indices in the merged cloud's numbering, valid counts); target rows come after source rows
        self.source_own, self.target_own = [], []
        for level in range(config.num_levels):
            cap = config.neighbour_caps[level]
            for levels, indices, own, offset in ((self.source_levels, self.source_indices, self.source_own, 0),
                                                 (self.target_levels, self.target_indices, self.target_own,
                                                  len(self.source_levels[level]))):
                lists = [indices[level].query(levels[query], cap)
                         for query in (level, level + 1) if query < config.num_levels]
                own.append([(d, _shift(i, offset), (i != ops.MISSING).sum(axis=1)) for d, i in lists])
        # time spent per stage of score(), seconds (benchmarks read it)
        self.timings = {"neighbours_s": 0.0, "network_s": 0.0}

    def _merged_lists(self, level: int, moved_source: np.ndarray, target_in_source: np.ndarray, source_own,
                      target_own) -> np.ndarray:
        """Neighbour lists of merged query points (moved source rows, then target rows; ``*_own`` their own-cloud
        lists) into level ``level``'s merged points: own lists + cross lists searched for this hypothesis."""
        cap = self.config.neighbour_caps[level]
        offset = len(self.source_levels[level])  # target rows come after source rows in the union
        rows, distances, indices = ops.knn_within_near(self.target_indices[level], moved_source, cap)
        source_rows = ops.merge_neighbour_lists(*source_own, rows, distances, _shift(indices, offset), cap)
        rows, distances, indices = ops.knn_within_near(self.source_indices[level], target_in_source, cap)
        target_rows = ops.merge_neighbour_lists(*target_own, rows, distances, indices, cap)
        return ops.trim_missing_columns(np.concatenate([source_rows, target_rows]))

    def prepare(self, transform: np.ndarray) -> PreparedCloud:
        """Network inputs of the merged cloud {T P, Q} (scaled), reusing the per-pair structures."""
        rotation, translation = transform[:3, :3], transform[:3, 3] * self.scale
        moved = [points @ rotation.T + translation for points in self.source_levels]
        # target points expressed in the source frame: R^T (q - t), for searching the source's own trees
        target_in_source = [(points - translation) @ rotation for points in self.target_levels]
        neighbours, pools = [], []
        for level in range(self.config.num_levels):
            source_lists, target_lists = self.source_own[level], self.target_own[level]
            neighbours.append(self._merged_lists(level, moved[level], target_in_source[level], source_lists[0],
                                                 target_lists[0]))
            if level + 1 < self.config.num_levels:
                pools.append(self._merged_lists(level, moved[level + 1], target_in_source[level + 1],
                                                source_lists[1], target_lists[1]))
        points = [np.concatenate([m, t]).astype(np.float32) for m, t in zip(moved, self.target_levels)]
        tags = np.concatenate([np.ones(len(moved[0]), np.uint8), np.zeros(len(self.target_levels[0]), np.uint8)])
        return PreparedCloud(points, neighbours, pools, tags)

    def prepare_batch(self, transforms: np.ndarray) -> KPCNNBatch:
        return collate([self.prepare(transform) for transform in transforms])


class MergedPairScorer(_BatchedPairScorer):
    """Scores the hypotheses of one pair exactly as train.py prepares its samples: per hypothesis, the merged cloud
    {T P, Q} in the target frame (float32, as a dataset shard stores it), scaled, each part subsampled on its own grid
    in the target frame (kpcnn.prepare_tagged). This is the default: it matches training.

    What does not depend on the hypothesis is done once per pair: the target's pyramid (the target never moves).
    The neighbours of a whole batch are searched at once (kpcnn.collate_merged), which measured faster on a 2-core CPU
    than DecisionPairScorer's reuse (benchmarks/bench_scoring.py), whose source grid lies in the source frame.
    With a point budget (the model's ``budget``) each hypothesis's merged cloud is limited by it, as in training;
    the target's pyramid then depends on the hypothesis, its first level does not. With fit features (the model's
    ``fit``) each point's distance to the other part is searched per hypothesis in trees built once per pair (the
    target's in the target frame, the source's in the source frame)."""

    def __init__(self, model: DecisionModel, source: np.ndarray, target: np.ndarray, batch_size: int = 16,
                 device: str | torch.device = "cpu"):
        from scipy.spatial import cKDTree

        self.model, self.batch_size, self.device = model, max(1, int(batch_size)), device
        self.source = validate_cloud(source, "source")
        self.target = validate_cloud(target, "target")
        stored_target = self._as_stored(self.target)
        self.target_levels = cloud_pyramid(stored_target, model.config.network)
        self.budget = model.config.budget if model.config.budget.active else None
        self.fit = model.config.fit if model.config.fit.active else None
        if self.fit is not None:
            scale = model.config.scale
            self.stored_target = stored_target
            self.target_grid = ops.grid_subsample(stored_target, model.config.network.cell_m(0))
            self.target_tree = cKDTree(stored_target)
            self.source_tree = cKDTree(self.source * scale)  # source frame, model units
        self.timings = {"neighbours_s": 0.0, "network_s": 0.0}

    def _as_stored(self, points: np.ndarray) -> np.ndarray:
        """Points as a merged cloud of the dataset holds them (float32), then scaled, in float64."""
        return np.asarray(points, np.float32).astype(np.float64) * self.model.config.scale

    def _parts(self, transform: np.ndarray) -> list[list[np.ndarray]]:
        """The pyramids of the moved source and of the target for one hypothesis."""
        moved = self._as_stored(self.source @ transform[:3, :3].T + transform[:3, 3])
        if self.budget is None:
            return [cloud_pyramid(moved, self.model.config.network), self.target_levels]
        return budgeted_pyramids(moved, None, self.model.config.network, self.budget,
                                 target_level0=self.target_levels[0])

    def _fitted_parts(self, transform: np.ndarray) -> tuple[list[list[np.ndarray]], list[np.ndarray]]:
        """The pyramids and first-level fit features of the moved source and of the target for one hypothesis."""
        scale = self.model.config.scale
        rotation, shift = transform[:3, :3], transform[:3, 3] * scale
        moved = self._as_stored(self.source @ rotation.T + transform[:3, 3])
        fit = self.fit

        def source_values(kept: np.ndarray) -> np.ndarray:
            return fit.values(fit.distances(moved[kept], self.target_tree, -1))

        def target_values(kept: np.ndarray) -> np.ndarray:  # searched in the source frame: R^T (q - t s)
            return fit.values(fit.distances((self.stored_target[kept] - shift) @ rotation, self.source_tree, -1))

        return budgeted_parts(moved, self.stored_target, self.model.config.network, self.budget, source_values,
                              target_values, target_grid=self.target_grid)

    def prepare_batch(self, transforms: np.ndarray) -> KPCNNBatch:
        if self.fit is not None:
            parts = [self._fitted_parts(transform) for transform in transforms]
            return collate_merged([p[0] for p in parts], [1, 0], self.model.config.network,
                                  extras=[p[1] for p in parts])
        return collate_merged([self._parts(transform) for transform in transforms], [1, 0],
                              self.model.config.network)


class DecisionScorer:
    """The decision model as a selection.Scorer: ``for_pair(source, target)`` -> MergedPairScorer (default, the
    training path) or, with ``reuse_per_pair``, DecisionPairScorer (not for a model with a point budget or fit
    features, whose merged clouds it cannot build: that model always scores through MergedPairScorer)."""

    name = "decision_kpcnn"
    needs_correspondences = False  # the model looks only at the merged cloud

    def __init__(self, model: DecisionModel, device: str | torch.device = "cpu", batch_size: int = 16,
                 metadata: dict | None = None, reuse_per_pair: bool = False):
        self.model = model.to(device).eval()
        self.device, self.batch_size = device, batch_size
        self.reuse_per_pair = reuse_per_pair
        self.metadata = dict(metadata or {})

    def for_pair(self, source: np.ndarray, target: np.ndarray, correspondences=None) -> DecisionPairScorer:
        """Per-pair precomputation; correspondences are not used (the model looks only at the merged cloud)."""
        del correspondences
        if self.reuse_per_pair and not self.model.config.budget.active and not self.model.config.fit.active:
            return DecisionPairScorer(self.model, source, target, self.batch_size, self.device)
        return MergedPairScorer(self.model, source, target, self.batch_size, self.device)

    def warm_up(self) -> float:
        """Score one batch of a small synthetic pair (a floor and a wall, 4 m across) once, so that the first real
        pair does not pay for lazy initialisation (open3d's search, torch's thread pool and allocator); returns the
        seconds it took. Raises RuntimeError if the model's scores are not probabilities."""
        began = time.perf_counter()
        lattice = np.stack(np.meshgrid(np.arange(0.0, 4.0, 0.05), np.arange(0.0, 4.0, 0.05), indexing="ij"),
                           axis=-1).reshape(-1, 2)
        room = np.concatenate([np.column_stack([lattice, np.zeros(len(lattice))]),
                               np.column_stack([lattice[:, 0], np.zeros(len(lattice)), lattice[:, 1] / 2])])
        hypotheses = np.repeat(np.eye(4)[None], self.batch_size, axis=0)
        hypotheses[:, 0, 3] = np.linspace(0.0, 1.0, self.batch_size)
        scores = self.for_pair(room, room).score(hypotheses)
        if not np.all((scores >= 0.0) & (scores <= 1.0)):
            raise RuntimeError(f"the decision model gives scores outside [0, 1] on a synthetic pair: {scores[:4]}")
        return time.perf_counter() - began

    def score_prepared(self, prepared: list[PreparedCloud]) -> np.ndarray:
        """Scores of already prepared merged clouds (e.g. a labelled dataset), in batches."""
        scores = []
        for start in range(0, len(prepared), self.batch_size):
            batch = collate(prepared[start:start + self.batch_size]).to(self.device)
            scores.append(self.model.scores(batch).cpu().numpy())
        return np.concatenate(scores) if scores else np.zeros(0)


def load_decision_model(path: str | os.PathLike | None = None, device: str | torch.device = "cpu",
                        batch_size: int = 16) -> DecisionScorer:
    """The decision scorer of a checkpoint (default: the shipped model, default_model_path())."""
    path = Path(path) if path is not None else default_model_path()
    model, payload = load_checkpoint(path, device)
    metadata = {key: payload.get(key) for key in ("package_version", "training_data", "validation_metrics",
                                                   "first_cell_m", "scale", "neighbour_caps", "calibration",
                                                   "accept_threshold", "local_map_accept_threshold")}
    metadata["path"] = str(path)
    return DecisionScorer(model, device, batch_size, metadata)
