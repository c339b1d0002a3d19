"""Scoring many hypotheses of one pair with the decision model: the scorer Algorithm 1 calls (selection.Scorer).

MergedPairScorer: per hypothesis the merged cloud {T P, Q} is prepared exactly as training prepares a stored sample
(point budget, fit features, the evidence and the rigid inputs included), what the hypothesis does not change once
per pair (the target's grid and pyramid, the fit features' trees, the matches, the source's own grid with the rigid
inputs), a batch's neighbours searched at once. A second path that kept each cloud's own neighbour lists per pair and
merged them with cross-cloud lists per hypothesis was removed: it measured 1.44x slower on 2 cores (the per
hypothesis merge in numpy cost more than one batched radius search in open3d saved) and it could not build the
point budget's, the fit features' or the evidence's inputs.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dpcr_ros.checkpoint import default_model_path, load_checkpoint, model_from_payload
from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import DpcrError, InvalidTransformError
from dpcr_ros.kpconv import ops
from dpcr_ros.evidence import Evidence, residuals_of
from dpcr_ros.features import Correspondences
from dpcr_ros.kpconv.kpcnn import (KPCNNBatch, PreparedCloud, budgeted_parts, budgeted_pyramids, cloud_pyramid,
                                   collate, collate_merged)
from dpcr_ros.model import DecisionModel
from dpcr_ros.point_budget import SCORING_SEED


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
        return np.asarray(self.model.calibration.scores(self.margins(hypotheses)), np.float64)

    def margins(self, hypotheses: np.ndarray) -> np.ndarray:
        """The network's logit margins (uncalibrated) of each hypothesis, in batches."""
        hypotheses = _validate_hypotheses(hypotheses)
        margins = np.zeros(len(hypotheses))
        for start in range(0, len(hypotheses), self.batch_size):
            began = time.perf_counter()
            transforms = hypotheses[start:start + self.batch_size]
            batch = self.prepare_batch(transforms).to(self.device)
            searched = time.perf_counter()
            margins[start:start + len(transforms)] = self.model.margins(batch).cpu().numpy()
            self.timings["neighbours_s"] += searched - began
            self.timings["network_s"] += time.perf_counter() - searched
        return margins


class MergedPairScorer(_BatchedPairScorer):
    """Scores the hypotheses of one pair exactly as train.py prepares its samples: per hypothesis, the merged cloud
    {T P, Q} in the target frame (float32, as a dataset shard stores it), scaled, each part subsampled on its own grid
    in the target frame (kpcnn.prepare_tagged). This is the default: it matches training.

    What does not depend on the hypothesis is done once per pair: the target's pyramid (the target never moves).
    The neighbours of a whole batch are searched at once (kpcnn.collate_merged).
    With a point budget (the model's ``budget``) each hypothesis's merged cloud is limited by it, as in training;
    the target's pyramid then depends on the hypothesis, its first level does not. With fit features (the model's
    ``fit``) each point's distance to the other part is searched per hypothesis in trees built once per pair (the
    target's in the target frame, the source's in the source frame). With the evidence (the model's
    ``evidence``) the residuals of the pair's matches (``correspondences``, indices into these clouds; None: the
    scorer's own FPFH matches, evidence.Evidence) give each hypothesis its scalars and marks. With the rigid inputs
    the source's grid lies in the source frame and moves with the hypothesis, and the budget's priorities are
    drawn once per pair."""

    def __init__(self, model: DecisionModel, source: np.ndarray, target: np.ndarray, batch_size: int = 16,
                 device: str | torch.device = "cpu", correspondences=None, cascade: "Cascade | None" = None,
                 views: "ScoringViews | None" = None):
        from scipy.spatial import cKDTree

        self.model, self.batch_size, self.device = model, max(1, int(batch_size)), device
        self.views, self._views = views, None
        self.confirmed = 0  # hypotheses scored in every view
        config = model.config
        self.source = validate_cloud(source, "source")
        self.target = validate_cloud(target, "target")
        self.timings = {"neighbours_s": 0.0, "network_s": 0.0, "evidence_s": 0.0}
        self.cascade = cascade if config.evidence.active else None
        self.pruned = 0  # hypotheses the cascade scored without the network
        self.evidence = config.evidence if config.evidence.active else None
        if self.evidence is not None:
            if correspondences is None:
                correspondences = own_matches(self.source, self.target, self.evidence)
            self.matches = (np.asarray(correspondences.source_indices, np.int64),
                            np.asarray(correspondences.target_indices, np.int64))
            self.matched = (np.asarray(correspondences.source_points, np.float64),
                            np.asarray(correspondences.target_points, np.float64))  # metres
        if not config.geometry:
            return
        stored_target = self._as_stored(self.target)
        self.target_levels = cloud_pyramid(stored_target, config.network)
        self.budget = config.budget if config.budget.active else None
        self.fit = config.fit if config.fit.active else None
        self.per_point = self.fit is not None or self.evidence is not None or config.rigid_inputs
        if self.per_point:
            cell = config.network.cell_m(0)
            self.stored_target = stored_target
            self.target_grid = ops.grid_subsample(stored_target, cell)
        if self.fit is not None:
            self.target_tree = cKDTree(stored_target)
            self.source_tree = cKDTree(self.source * config.scale)  # source frame, model units
        self.source_grid, self.priorities = None, None
        if config.rigid_inputs:
            self.source_grid = ops.grid_subsample(self._as_stored(self.source), config.network.cell_m(0))
            draw = np.random.default_rng(SCORING_SEED)
            self.priorities = (draw.random(len(self.source_grid[0])), draw.random(len(self.target_grid[0])))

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

    def _evidence(self, transforms: np.ndarray) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
        """The evidence scalars (k, E) of a batch of hypotheses and, per hypothesis, the marks of the source's and
        the target's points."""
        scale = self.model.config.scale
        residuals = residuals_of(transforms, *self.matched, scale)
        scalars = self.evidence.scalars(residuals, self.matched[1] * scale)
        marks = []
        for row in residuals:
            inlier = row < self.evidence.inlier_m
            source_marks, target_marks = np.zeros((len(self.source), 1), np.float32), \
                np.zeros((len(self.target), 1), np.float32)
            source_marks[self.matches[0][inlier], 0] = 1.0
            target_marks[self.matches[1][inlier], 0] = 1.0
            marks.append((source_marks, target_marks))
        return scalars, marks

    def _per_point_parts(self, transform: np.ndarray, marks: tuple[np.ndarray, np.ndarray] | None
                         ) -> tuple[list[list[np.ndarray]], list[np.ndarray] | None]:
        """The pyramids and first-level per-point features (fit features, evidence marks) of the moved source and
        of the target for one hypothesis."""
        config = self.model.config
        scale = config.scale
        rotation, shift = transform[:3, :3], transform[:3, 3] * scale
        moved = self._as_stored(self.source @ rotation.T + transform[:3, 3])
        fit = self.fit

        def source_values(kept: np.ndarray) -> np.ndarray:
            columns = [] if fit is None else [fit.values(fit.distances(moved[kept], self.target_tree, -1))]
            return np.concatenate(columns + ([] if marks is None else [marks[0][kept]]), axis=1)

        def target_values(kept: np.ndarray) -> np.ndarray:  # searched in the source frame: R^T (q - t s)
            columns = [] if fit is None else [
                fit.values(fit.distances((self.stored_target[kept] - shift) @ rotation, self.source_tree, -1))]
            return np.concatenate(columns + ([] if marks is None else [marks[1][kept]]), axis=1)

        valued = fit is not None or marks is not None
        if not config.rigid_inputs:
            return budgeted_parts(moved, self.stored_target, config.network, self.budget,
                                  source_values if valued else None, target_values if valued else None,
                                  target_grid=self.target_grid)
        frame = np.array(transform, np.float64)
        frame[:3, 3] *= scale
        return budgeted_parts(self.source_grid[0], self.stored_target, config.network, self.budget,
                              source_values if valued else None, target_values if valued else None,
                              target_grid=self.target_grid, source_frame=frame, source_grid=self.source_grid,
                              priorities=self.priorities)

    def score(self, hypotheses: np.ndarray) -> np.ndarray:
        """Score = softmax(v)_t in [0, 1] of each hypothesis ((k, 4, 4), mapping source into target). With a
        cascade, a hypothesis whose evidence-only score is under its ``prune_below`` keeps that score (a calibrated
        probability too, far under any accept threshold) and the network scores only the others. With ``views``
        (ScoringViews), a hypothesis whose first score reaches ``views.confirm_from`` is scored again in the other
        views and gets the calibrated mean of its margins."""
        hypotheses = _validate_hypotheses(hypotheses)
        scores = np.zeros(len(hypotheses))
        margins = np.zeros(len(hypotheses))
        networked = np.ones(len(hypotheses), bool)  # False: scored by the cascade alone
        for start in range(0, len(hypotheses), self.batch_size):
            transforms = hypotheses[start:start + self.batch_size]
            if self.cascade is None:
                margins[start:start + len(transforms)] = self.margins(transforms)
                continue
            began = time.perf_counter()
            scalars, marks = self._evidence(transforms)
            cheap = self.cascade.model.scores(collate([PreparedCloud([], [], [], np.zeros(0, np.uint8), evidence=row)
                                                       for row in scalars]).to(self.device)).cpu().numpy()
            scores[start:start + len(transforms)] = cheap
            survivors = np.flatnonzero(cheap >= self.cascade.prune_below)
            networked[start:start + len(transforms)] = cheap >= self.cascade.prune_below
            self.pruned += len(transforms) - len(survivors)
            evidenced = time.perf_counter()
            self.timings["evidence_s"] += evidenced - began
            if len(survivors):
                batch = self.prepare_batch(transforms[survivors], (scalars[survivors],
                                                                   [marks[k] for k in survivors])).to(self.device)
                searched = time.perf_counter()
                margins[start + survivors] = self.model.margins(batch).cpu().numpy()
                self.timings["neighbours_s"] += searched - evidenced
                self.timings["network_s"] += time.perf_counter() - searched
        calibration = self.model.calibration
        scores[networked] = np.asarray(calibration.scores(margins[networked]), np.float64)
        if self.views is not None and self.views.count > 1:
            confirm = np.flatnonzero(networked & (scores >= self.views.confirm_from))
            if len(confirm):
                scores[confirm] = np.asarray(calibration.scores(self._view_margins(hypotheses[confirm],
                                                                                   margins[confirm])), np.float64)
                self.confirmed += len(confirm)
        return scores

    def _view_margins(self, hypotheses: np.ndarray, first: np.ndarray) -> np.ndarray:
        """The mean margin of ``hypotheses`` over every view: ``first``, the margins of view 0 (as given), and the
        margins of the same merged clouds turned by each further view's frame (ScoringViews.frames)."""
        if self._views is None:
            target_turned = []
            for frame in self.views.frames(self.model.config.network.cell_m(0) / self.model.config.scale)[1:]:
                target = self.target @ frame[:3, :3].T + frame[:3, 3]
                matches = None
                if self.evidence is not None:
                    matches = Correspondences(self.matched[0], self.matched[1] @ frame[:3, :3].T + frame[:3, 3],
                                              self.matches[0], self.matches[1])
                view = MergedPairScorer(self.model, self.source, target, self.batch_size, self.device, matches)
                view.timings = self.timings  # one account of the pair's time
                target_turned.append((frame, view))
            self._views = target_turned
        total = np.array(first, np.float64)
        for frame, view in self._views:
            total += view.margins(frame[None] @ hypotheses)
        return total / self.views.count

    def prepare_batch(self, transforms: np.ndarray, evidence: tuple | None = None) -> KPCNNBatch:
        """The network's batch of the merged clouds of ``transforms``; ``evidence``: their (scalars, marks) when
        already computed."""
        if evidence is not None:
            scalars, marks = evidence
        else:
            scalars, marks = self._evidence(transforms) if self.evidence is not None else (None, None)
        if not self.model.config.geometry:
            return collate([PreparedCloud([], [], [], np.zeros(0, np.uint8), evidence=row) for row in scalars])
        evidence = None if scalars is None else list(scalars)
        if self.per_point:
            parts = [self._per_point_parts(transform, None if marks is None else marks[k])
                     for k, transform in enumerate(transforms)]
            extras = None if parts[0][1] is None else [p[1] for p in parts]
            return collate_merged([p[0] for p in parts], [1, 0], self.model.config.network, extras=extras,
                                  evidence=evidence)
        return collate_merged([self._parts(transform) for transform in transforms], [1, 0],
                              self.model.config.network, evidence=evidence)


@dataclass(frozen=True)
class ScoringViews:
    """Test-time views of a merged cloud: ``count`` copies of it turned about the target's vertical axis (evenly
    spaced turns) and shifted within one first-level cell, the same augmentation training draws (train.augment's
    turn about z), each laid on the network's grids afresh. A score on one grid moves when a point crosses a cell
    border (a sub-cell shift or a small jitter of the pose), and the views' mean margin moves less. Only hypotheses
    whose first score reaches ``confirm_from`` are scored in the other views (they are the ones an accept can
    turn on), so a pair pays for the views of a few hypotheses, not of all. ``count`` 1: one view, today's."""

    count: int = 1
    confirm_from: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.count) < 1:
            raise DpcrError(f"scoring views: count must be >= 1, got {self.count}")
        if not 0.0 <= float(self.confirm_from) <= 1.0:
            raise DpcrError(f"scoring views: confirm_from must be a probability, got {self.confirm_from}")

    def frames(self, cell_m: float) -> list[np.ndarray]:
        """The views' frames (4 x 4, in the target's frame, metres): the identity, then turns of 2 pi v / count
        about z with a shift within ``cell_m``, fixed by ``seed`` (a score repeats)."""
        draw = np.random.default_rng(self.seed)
        frames = [np.eye(4)]
        for view in range(1, int(self.count)):
            angle = 2.0 * np.pi * view / self.count
            frame = np.eye(4)
            frame[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
            frame[:3, 3] = draw.uniform(0.0, cell_m, size=3)
            frames.append(frame)
        return frames


def own_matches(source: np.ndarray, target: np.ndarray, evidence: Evidence):
    """The pair's FPFH matches as the preset's front end finds them (evidence.Evidence's voxel and count), for a
    caller that gives only poses: indices into ``source`` / ``target`` as given."""
    from dpcr_ros.features import FeatureConfig, find_correspondences

    config = FeatureConfig.for_voxel(evidence.voxel_m, evidence.max_matches)
    return find_correspondences(source, target, config)


@dataclass
class Cascade:
    """The cheap first stage of a decision model (checkpoint.load_cascade): an evidence-only model, calibrated,
    whose score of a hypothesis under ``prune_below`` stands as the hypothesis's score without the network
    (fitted so that few right hypotheses of the calibration split fall under it)."""

    model: DecisionModel
    prune_below: float


class DecisionScorer:
    """The decision model as a selection.Scorer: ``for_pair(source, target)`` -> MergedPairScorer (the training
    path), with the model's cascade when it has one."""

    name = "decision_kpcnn"

    def __init__(self, model: DecisionModel, device: str | torch.device = "cpu", batch_size: int = 16,
                 metadata: dict | None = None, cascade: Cascade | None = None, views: ScoringViews | None = None):
        self.model = model.to(device).eval()
        self.views = views
        self.device, self.batch_size = device, batch_size
        self.metadata = dict(metadata or {})
        self.cascade = cascade
        if cascade is not None:
            cascade.model.to(device).eval()

    @property
    def needs_correspondences(self) -> bool:
        """True for a model with the front end's evidence: the pipeline then gives it the pair's FPFH matches
        (else it finds its own); a geometry-only model looks only at the merged cloud."""
        return self.model.config.evidence.active

    def for_pair(self, source: np.ndarray, target: np.ndarray, correspondences=None) -> MergedPairScorer:
        """Per-pair precomputation; ``correspondences`` (features.Correspondences into these clouds) feed a model
        with the evidence (None: its own FPFH matches), and are not used by a geometry-only model."""
        config = self.model.config
        return MergedPairScorer(self.model, source, target, self.batch_size, self.device,
                                correspondences if config.evidence.active else None, self.cascade,
                                self.views if config.geometry else None)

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
                                                   "accept_threshold", "local_map_accept_threshold",
                                                   "local_map_calibration", "local_map_accept_threshold_guarded",
                                                   "local_map_veto_threshold")}
    metadata["path"] = str(path)
    cascade = load_cascade(payload, path)
    return DecisionScorer(model, device, batch_size, metadata, cascade=cascade)


def load_cascade(payload: dict, path) -> Cascade | None:
    """The cascade a checkpoint carries (``cascade``: an evidence-only model's config, weights, calibration and
    ``prune_below``, written by ``python -m dpcr_ros.calibrate --cascade``), or None."""
    stored = payload.get("cascade")
    if stored is None:
        return None
    from dpcr_ros.errors import CheckpointError

    try:
        prune_below = float(stored["prune_below"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path} has a cascade without a valid prune_below: {error}") from error
    cheap = model_from_payload(stored, f"{path} (its cascade)")
    if cheap.config.geometry or not cheap.config.evidence.active:
        raise CheckpointError(f"checkpoint {path}: its cascade must be an evidence-only model")
    return Cascade(cheap, prune_below)
