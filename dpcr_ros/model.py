"""The decision model (paper Sec. 3.3, docs/METHOD.md section 4): KPCNN over merged clouds, self-describing checkpoints,
and fast scoring of many hypotheses of one pair.

Score = softmax(v)_t where v = (v_t, v_f) are the network's two logits (column 0 = "correct"). Input features per
point: [1, tag] (tag 1 = source, 0 = target). The merged cloud is multiplied by ``scale`` before anything else
(paper Sec. 4.5: 0.4 for ETH-like outdoor scans), so cell sizes are in the model's units.

Fast path (DecisionPairScorer): per pair, each cloud is scaled, grid-subsampled at every level in its OWN frame and
its own neighbour lists (conv and pooling) and neighbour indices are computed once. Per hypothesis only the moved source
points and the cross-cloud neighbours are computed (source queries against the target's index in the target frame,
target queries against the source's index in the source frame), and each query's own and cross lists are merged into
its nearest ``cap``. This equals building the merged cloud's inputs from scratch with
:func:`dpcr_ros.kpconv.kpcnn.prepare_merged` (the reference path, test_model.py checks it) because the model defines
the merged cloud's levels as the union of its parts' own subsamplings (see kpcnn.py).

Calibration (docs/METHOD.md section 9): a checkpoint may carry a temperature T fitted on held-out simulated scenes
(``python -m dpcr_ros.calibrate``); the model then gives Score = sigmoid((v_t - v_f) / T), which is softmax(v / T)_t.
Every score the package emits goes through :meth:`DecisionModel.scores`, so every score is the calibrated one.
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import dpcr_ros
from dpcr_ros import files
from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import CheckpointError, DpcrError, InvalidTransformError
from dpcr_ros.kpconv import ops
from dpcr_ros.fit_features import FIT_FEATURE_NAMES, FitFeatures
from dpcr_ros.kpconv.kpcnn import (KPCNN, KPCNNBatch, KPCNNConfig, PreparedCloud, budgeted_parts, budgeted_pyramids,
                                   cloud_pyramid, collate, collate_merged)
from dpcr_ros.point_budget import PointBudget

CHECKPOINT_FORMAT = "dpcr-decision-model"
CHECKPOINT_VERSION = 1
INPUT_FEATURES = ("one", "tag")
CORRECT_CLASS = 0  # logits are (v_t, v_f): column 0 is "the hypothesis is correct"


@dataclass(frozen=True)
class DecisionModelConfig:
    """Everything needed to rebuild the model and feed it: network, scale, input features."""

    network: KPCNNConfig = field(default_factory=KPCNNConfig)
    scale: float = 1.0                      # merged cloud multiplied by this before scoring (paper: 0.4 on ETH)
    input_features: tuple[str, ...] = INPUT_FEATURES
    budget: PointBudget = field(default_factory=PointBudget)  # what the merged cloud is limited to (point_budget.py)
    fit: FitFeatures = field(default_factory=FitFeatures)     # the fit features' distances (fit_features.py)

    def __post_init__(self):
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")
        expected = INPUT_FEATURES + (FIT_FEATURE_NAMES if self.fit.active else ())
        if tuple(self.input_features) != expected:
            raise ValueError(f"input features must be {expected}, got {self.input_features}")
        if self.network.in_features != len(expected):
            raise ValueError(f"the network takes {self.network.in_features} input features, the model gives "
                             f"{len(expected)} ({', '.join(expected)})")

    @classmethod
    def with_fit(cls, network: KPCNNConfig, scale: float, budget: PointBudget, fit: FitFeatures
                 ) -> "DecisionModelConfig":
        """The config of a model with (or, ``fit`` inactive, without) the fit features, its network widened to
        take them."""
        names = INPUT_FEATURES + (FIT_FEATURE_NAMES if fit.active else ())
        network = KPCNNConfig.from_dict({**network.to_dict(), "in_features": len(names)})
        return cls(network=network, scale=scale, input_features=names, budget=budget, fit=fit)

    def to_dict(self) -> dict:
        values = {"network": self.network.to_dict(), "scale": float(self.scale),
                  "input_features": list(self.input_features), "point_budget": self.budget.to_dict()}
        if self.fit.active:
            values["fit_features"] = self.fit.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "DecisionModelConfig":
        # checkpoints written before the point budget have none (an inactive budget), before the fit features none
        return cls(network=KPCNNConfig.from_dict(dict(values["network"])), scale=float(values["scale"]),
                   input_features=tuple(values["input_features"]),
                   budget=PointBudget.from_dict(values.get("point_budget")),
                   fit=FitFeatures.from_dict(values.get("fit_features")))


@dataclass(frozen=True)
class TemperatureCalibration:
    """Temperature scaling of the two logits (Guo et al., ICML 2017): Score = sigmoid(margin / T), margin = v_t - v_f.

    T > 1 softens an over-confident model, T = 1 is the identity. Monotone: it changes no ranking and no decision at
    0.5, only what a score means. Stored in a checkpoint as plain values (``to_dict``), readable with
    torch.load(weights_only=True)."""

    temperature: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"temperature must be a finite number > 0, got {self.temperature}")

    @property
    def is_identity(self) -> bool:
        return self.temperature == 1.0

    def scores(self, margins):
        """Calibrated scores of logit margins v_t - v_f (numpy array or torch tensor, computed in float64)."""
        if isinstance(margins, torch.Tensor):
            return torch.sigmoid(margins.double() / self.temperature)
        return 1.0 / (1.0 + np.exp(-np.asarray(margins, dtype=np.float64) / self.temperature))

    def margins(self, scores) -> np.ndarray:
        """The logit margins behind calibrated ``scores`` (the inverse of ``scores``; scores are clipped to
        [1e-15, 1 - 1e-15], i.e. margins within about +-34.5 T)."""
        scores = np.clip(np.asarray(scores, dtype=np.float64), 1e-15, 1.0 - 1e-15)
        return self.temperature * np.log(scores / (1.0 - scores))

    def to_dict(self) -> dict:
        return {"method": "temperature", "temperature": float(self.temperature)}

    @classmethod
    def from_dict(cls, values: dict) -> "TemperatureCalibration":
        if values.get("method") != "temperature":
            raise ValueError(f"unknown calibration method {values.get('method')!r} (this dpcr_ros reads 'temperature')")
        return cls(float(values["temperature"]))


@dataclass(frozen=True)
class PlattCalibration:
    """Platt scaling of the logit margin (Platt 1999): Score = sigmoid(slope * margin + intercept), fitted by NLL.

    Where a temperature cannot help (a prior shift: the model's scores all too low or too high on real scans), the
    intercept can. Monotone for slope > 0: it changes no ranking, only what a score means and where 0.5 lies."""

    slope: float = 1.0
    intercept: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.slope) and self.slope > 0 and np.isfinite(self.intercept)):
            raise ValueError(f"Platt scaling needs a finite slope > 0 and a finite intercept, got {self}")

    @property
    def is_identity(self) -> bool:
        return self.slope == 1.0 and self.intercept == 0.0

    def scores(self, margins):
        if isinstance(margins, torch.Tensor):
            return torch.sigmoid(margins.double() * self.slope + self.intercept)
        return 1.0 / (1.0 + np.exp(-(np.asarray(margins, dtype=np.float64) * self.slope + self.intercept)))

    def margins(self, scores) -> np.ndarray:
        """The logit margins behind calibrated ``scores`` (the inverse of ``scores``, scores clipped as for
        TemperatureCalibration)."""
        scores = np.clip(np.asarray(scores, dtype=np.float64), 1e-15, 1.0 - 1e-15)
        return (np.log(scores / (1.0 - scores)) - self.intercept) / self.slope

    def to_dict(self) -> dict:
        return {"method": "platt", "slope": float(self.slope), "intercept": float(self.intercept)}


def calibration_from_dict(values: dict):
    """The calibration a checkpoint stores: ``method`` temperature or platt."""
    if values.get("method") == "platt":
        return PlattCalibration(float(values["slope"]), float(values["intercept"]))
    return TemperatureCalibration.from_dict(values)


def fit_platt(margins: np.ndarray, labels: np.ndarray) -> PlattCalibration:
    """Slope and intercept minimising the NLL of ``labels`` (1 = correct) under sigmoid(slope * margin +
    intercept), with Platt's smoothed targets (N+ + 1) / (N+ + 2) and 1 / (N- + 2) against over-confidence."""
    from scipy.optimize import minimize

    margins = np.asarray(margins, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1) == 1
    if margins.shape != labels.shape or margins.size == 0 or not np.all(np.isfinite(margins)):
        raise ValueError("fit_platt needs finite margins, one per label")
    if labels.all() or not labels.any():
        raise ValueError("fit_platt needs both correct and wrong samples")
    positives, negatives = labels.sum(), (~labels).sum()
    targets = np.where(labels, (positives + 1.0) / (positives + 2.0), 1.0 / (negatives + 2.0))

    def nll(parameters):
        log_slope, intercept = parameters
        z = margins * np.exp(log_slope) + intercept
        # -[t log s(z) + (1 - t) log(1 - s(z))] = log(1 + e^z) - t z
        return float(np.mean(np.logaddexp(0.0, z) - targets * z))

    result = minimize(nll, x0=np.array([0.0, 0.0]), method="Nelder-Mead",
                      options={"xatol": 1e-7, "fatol": 1e-10, "maxiter": 4000})
    return PlattCalibration(float(np.exp(result.x[0])), float(result.x[1]))


def temperature_nll(margins: np.ndarray, labels: np.ndarray, temperature: float) -> float:
    """Mean negative log-likelihood of ``labels`` (True / 1 = correct) under sigmoid(margin / temperature)."""
    margins = np.asarray(margins, dtype=np.float64).reshape(-1)
    signed = np.where(np.asarray(labels).reshape(-1) == 1, margins, -margins)
    return float(np.mean(np.logaddexp(0.0, -signed / temperature)))


def fit_temperature(margins: np.ndarray, labels: np.ndarray) -> TemperatureCalibration:
    """The temperature that minimises the negative log-likelihood of ``labels`` (1 = correct) under
    sigmoid(margin / T): a one-dimensional convex problem in 1 / T, solved over log T in [1e-2, 1e2]."""
    from scipy.optimize import minimize_scalar

    margins = np.asarray(margins, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1) == 1
    if margins.shape != labels.shape or margins.size == 0 or not np.all(np.isfinite(margins)):
        raise ValueError("fit_temperature needs finite margins, one per label")
    if labels.all() or not labels.any():
        raise ValueError("fit_temperature needs both correct and wrong samples")
    result = minimize_scalar(lambda log_t: temperature_nll(margins, labels, np.exp(log_t)),
                             bounds=(np.log(1e-2), np.log(1e2)), method="bounded", options={"xatol": 1e-6})
    return TemperatureCalibration(float(np.exp(result.x)))


def class_targets(labels: torch.Tensor) -> torch.Tensor:
    """Dataset labels (1 = correct) -> class indices of the logits (0 = correct)."""
    return torch.where(labels == 1, CORRECT_CLASS, 1 - CORRECT_CLASS)


class DecisionModel(nn.Module):
    """The KPCNN classifier of merged clouds plus its config."""

    def __init__(self, config: DecisionModelConfig | None = None,
                 calibration: TemperatureCalibration | PlattCalibration | None = None):
        super().__init__()
        self.config = config or DecisionModelConfig()
        self.network = KPCNN(self.config.network)
        self.calibration = calibration or TemperatureCalibration()  # identity unless a checkpoint carries one

    def forward(self, batch: KPCNNBatch) -> torch.Tensor:
        """Two logits (v_t, v_f) per merged cloud of the batch."""
        return self.network(batch)

    @torch.no_grad()
    def margins(self, batch: KPCNNBatch) -> torch.Tensor:
        """Logit margin v_t - v_f per merged cloud (uncalibrated softmax(v)_t = sigmoid(margin))."""
        logits = self.network(batch)
        return logits[:, CORRECT_CLASS] - logits[:, 1 - CORRECT_CLASS]

    @torch.no_grad()
    def scores(self, batch: KPCNNBatch) -> torch.Tensor:
        """Score = softmax(v / T)_t per merged cloud, in [0, 1] (T = the checkpoint's temperature, else 1)."""
        return self.calibration.scores(self.margins(batch))


# ---------------------------------------------------------------------------------------------------------------
# Checkpoints


# the shipped model of each preset, in dpcr_ros/weights (MODEL_CARD.md)
SHIPPED_MODELS = {"indoor": "decision_kpcnn.pt", "outdoor": "decision_kpcnn_outdoor.pt"}


def default_model_path(preset: str = "indoor") -> Path:
    """The shipped model of a preset inside the installed package (SHIPPED_MODELS)."""
    if preset not in SHIPPED_MODELS:
        raise DpcrError(f"no shipped model for preset {preset!r} (use one of {tuple(SHIPPED_MODELS)})")
    return Path(dpcr_ros.__file__).resolve().parent / "weights" / SHIPPED_MODELS[preset]


def save_checkpoint(path: str | os.PathLike, model: DecisionModel, training_data: dict | None = None,
                    validation_metrics: dict | None = None, extra: dict | None = None) -> None:
    """Write a self-describing checkpoint atomically (temp file + os.replace).

    ``extra`` holds anything else that torch.load(weights_only=True) can read back (train.py stores its optimiser,
    scheduler, iteration and RNG state there for resuming).
    """
    network = model.config.network
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "package_version": dpcr_ros.__version__,
        "config": model.config.to_dict(),
        # the most asked-for facts, readable without rebuilding the config
        "first_cell_m": float(network.first_cell_m),
        "input_features": list(model.config.input_features),
        "scale": float(model.config.scale),
        "neighbour_caps": list(network.neighbour_caps),
        "training_data": dict(training_data or {}),
        "validation_metrics": dict(validation_metrics or {}),
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    if not model.calibration.is_identity:
        payload["calibration"] = model.calibration.to_dict()
    write_payload(path, payload)


def write_payload(path: str | os.PathLike, payload: dict) -> None:
    """Write a checkpoint payload atomically (temp file + fsync + os.replace)."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    files.write_bytes(path, buffer.getvalue(), sync=True)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check a checkpoint's payload (weights_only=True); CheckpointError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, garbage bytes, disallowed pickle globals
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt and could not be read: {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"checkpoint {path} is not a {CHECKPOINT_FORMAT} checkpoint (format = {found!r})")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {payload.get('format_version')}, this "
                              f"dpcr_ros {dpcr_ros.__version__} reads version {CHECKPOINT_VERSION}")
    for key in ("config", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"checkpoint {path} lacks its {key!r} entry")
    return payload


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[DecisionModel, dict]:
    """Rebuild the model a checkpoint describes and load its weights; returns (model in eval mode, payload)."""
    payload = read_checkpoint(path)
    try:
        config = DecisionModelConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path} has an invalid model config: {error}") from error
    try:
        calibration = (calibration_from_dict(dict(payload["calibration"])) if "calibration" in payload
                       else TemperatureCalibration())
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path} has an invalid calibration: {error}") from error
    model = DecisionModel(config, calibration)
    expected = model.state_dict()
    stored = payload["state_dict"]
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    mismatched = sorted(key for key in set(expected) & set(stored)
                        if tuple(expected[key].shape) != tuple(stored[key].shape))
    if missing or unexpected or mismatched:
        raise CheckpointError(f"checkpoint {path} does not match the model its config describes: missing "
                              f"{missing[:5]}, unexpected {unexpected[:5]}, wrong shapes {mismatched[:5]}")
    broken = sorted(key for key, value in stored.items()
                    if torch.is_floating_point(value) and not bool(torch.isfinite(value).all()))
    if broken:  # e.g. a diverged training run: it would load, then give NaN for every hypothesis
        raise CheckpointError(f"checkpoint {path} holds NaN or Inf in {len(broken)} tensors, e.g. {broken[:3]}")
    model.load_state_dict(stored)
    return model.to(device).eval(), payload


# ---------------------------------------------------------------------------------------------------------------
# Scoring many hypotheses of one pair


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
        moved = self._as_stored(self.source @ transform[:3, :3].T + transform[:3, 3])
        # the target's points in the source frame (model units): R^T (q - t s)
        target_in_source = (self.stored_target - transform[:3, 3] * scale) @ transform[:3, :3]
        source_values = self.fit.values(self.fit.distances(moved, self.target_tree))
        target_values = self.fit.values(self.fit.distances(target_in_source, self.source_tree))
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
                                                   "accept_threshold")}
    metadata["path"] = str(path)
    return DecisionScorer(model, device, batch_size, metadata)
