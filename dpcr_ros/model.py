"""The decision model (paper Sec. 3.3, docs/METHOD.md section 4): the KPCNN over merged clouds, what it is fed
(DecisionModelConfig: network, scale, input features, point budget, fit features) and its calibrated score.

Score = softmax(v)_t where v = (v_t, v_f) are the network's two logits (column 0 = "correct"). Input features per
point: [1, tag] (tag 1 = source, 0 = target), the fit features when the model has them (fit_features.py), and the
evidence mark when it has the front end's evidence (evidence.py), whose scalars then join the network's global
feature before its head through a small encoder (``EVIDENCE_WIDTH``). A model without geometry (``geometry``
False: the evidence-only ablation) is that encoder and a linear head alone; with ``evidence_head`` a model with both
adds that head's logits to the network's, so the evidence reaches the decision directly and the network learns
what the geometry adds to it (the head can start from an evidence-only model). With ``rigid_inputs`` the source is
gridded in a frame of its own and moved rigidly, and the point budget keeps points by fixed priorities
(kpcnn.budgeted_parts), so that a score does not jump under changes of the pose far inside the criterion. The
merged cloud is multiplied by ``scale`` before anything else (paper Sec. 4.5: 0.4 for ETH-like outdoor scans), so
cell sizes are in the model's units. A checkpoint may carry a calibration of the logit margin (calibration.py,
fitted by ``python -m dpcr_ros.calibrate``); every score the package emits goes through
:meth:`DecisionModel.scores`, so every score is the calibrated one. Checkpoints: checkpoint.py; scoring the
hypotheses of a pair: scoring.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

import numpy as np

from dpcr_ros.calibration import PlattCalibration, TemperatureCalibration
from dpcr_ros.evidence import EVIDENCE_NAMES, POINT_EVIDENCE_NAMES, Evidence
from dpcr_ros.fit_features import FIT_FEATURE_NAMES, FitFeatures
from dpcr_ros.kpconv.kpcnn import KPCNN, KPCNNBatch, KPCNNConfig, PreparedCloud, grid_frame, prepare_tagged
from dpcr_ros.point_budget import SCORING_SEED, PointBudget

INPUT_FEATURES = ("one", "tag")
CORRECT_CLASS = 0  # logits are (v_t, v_f): column 0 is "the hypothesis is correct"
EVIDENCE_WIDTH = 32  # the evidence encoder's output, joined to the network's global feature


def feature_names(fit: FitFeatures, evidence: Evidence) -> tuple[str, ...]:
    """The per-point input features of a model with these fit features and evidence."""
    return (INPUT_FEATURES + (FIT_FEATURE_NAMES if fit.active else ())
            + (POINT_EVIDENCE_NAMES if evidence.active else ()))


@dataclass(frozen=True)
class DecisionModelConfig:
    """Everything needed to rebuild the model and feed it: network, scale, input features."""

    network: KPCNNConfig = field(default_factory=KPCNNConfig)
    scale: float = 1.0                      # merged cloud multiplied by this before scoring (paper: 0.4 on ETH)
    input_features: tuple[str, ...] = INPUT_FEATURES
    budget: PointBudget = field(default_factory=PointBudget)  # what the merged cloud is limited to (point_budget.py)
    fit: FitFeatures = field(default_factory=FitFeatures)     # the fit features' distances (fit_features.py)
    evidence: Evidence = field(default_factory=Evidence)      # the front end's evidence (evidence.py)
    geometry: bool = True        # False: the evidence-only ablation (no network over the merged cloud)
    rigid_inputs: bool = False   # the source gridded in its own frame, the budget by fixed priorities
    evidence_head: bool = False  # with the geometry too: the evidence's own linear head, its logits added to the
                                 # network's (the evidence-only model's head, so that one can start it)

    def __post_init__(self):
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")
        expected = feature_names(self.fit, self.evidence)
        if tuple(self.input_features) != expected:
            raise ValueError(f"input features must be {expected}, got {self.input_features}")
        if self.network.in_features != len(expected):
            raise ValueError(f"the network takes {self.network.in_features} input features, the model gives "
                             f"{len(expected)} ({', '.join(expected)})")
        context = EVIDENCE_WIDTH if self.evidence.active else 0
        if self.network.context_features != context:
            raise ValueError(f"the network's head takes {self.network.context_features} context features, the "
                             f"evidence gives {context}")
        if not self.geometry and not self.evidence.active:
            raise ValueError("a model without geometry needs the evidence")
        if self.evidence_head and not (self.geometry and self.evidence.active):
            raise ValueError("evidence_head adds the evidence's logits to the network's: it needs both the evidence "
                             "and the geometry (a model without geometry has that head alone)")

    @classmethod
    def with_fit(cls, network: KPCNNConfig, scale: float, budget: PointBudget, fit: FitFeatures,
                 evidence: Evidence | None = None, geometry: bool = True, rigid_inputs: bool = False,
                 evidence_head: bool = False) -> "DecisionModelConfig":
        """The config of a model with (or, inactive, without) the fit features and the evidence, its network
        widened to take them."""
        evidence = evidence or Evidence()
        names = feature_names(fit, evidence)
        network = KPCNNConfig.from_dict({**network.to_dict(), "in_features": len(names),
                                         "context_features": EVIDENCE_WIDTH if evidence.active else 0})
        return cls(network=network, scale=scale, input_features=names, budget=budget, fit=fit, evidence=evidence,
                   geometry=geometry, rigid_inputs=rigid_inputs, evidence_head=evidence_head)

    def to_dict(self) -> dict:
        values = {"network": self.network.to_dict(), "scale": float(self.scale),
                  "input_features": list(self.input_features), "point_budget": self.budget.to_dict()}
        if self.fit.active:
            values["fit_features"] = self.fit.to_dict()
        if self.evidence.active:
            values["evidence"] = self.evidence.to_dict()
        if not self.geometry:
            values["geometry"] = False
        if self.rigid_inputs:
            values["rigid_inputs"] = True
        if self.evidence_head:
            values["evidence_head"] = True
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "DecisionModelConfig":
        # checkpoints written before the point budget have none (an inactive budget), before the fit features none,
        # before the evidence none (and geometry, fixed grids)
        return cls(network=KPCNNConfig.from_dict(dict(values["network"])), scale=float(values["scale"]),
                   input_features=tuple(values["input_features"]),
                   budget=PointBudget.from_dict(values.get("point_budget")),
                   fit=FitFeatures.from_dict(values.get("fit_features")),
                   evidence=Evidence.from_dict(values.get("evidence")),
                   geometry=bool(values.get("geometry", True)), rigid_inputs=bool(values.get("rigid_inputs", False)),
                   evidence_head=bool(values.get("evidence_head", False)))

    def prepare(self, points: np.ndarray, tags: np.ndarray, matches: np.ndarray | None = None, label: int = -1,
                rng: np.random.Generator | None = None, moved: np.ndarray | None = None) -> PreparedCloud:
        """The network inputs of a stored merged cloud (points in model units, tags, the front end's ``matches``
        as indices into it), as training prepares a sample and scoring prepares a hypothesis: the fit features and
        evidence marks per point, the evidence scalars, the budget and, with ``rigid_inputs``, the source's grid in
        a frame of its own (drawn from ``rng``; None: validation, the fixed frame of the scoring seed). ``moved``:
        the same points augmented (training), which the network then sees, while the per-point features and the
        evidence are those of ``points``. A model without geometry gets the evidence scalars alone."""
        points = np.asarray(points, np.float64)
        scalars, marks = None, None
        if self.evidence.active:
            if matches is None:
                raise ValueError("this model needs the front end's matches of every merged cloud (a dataset built "
                                 "by this version's build_dataset stores them)")
            scalars, marks = self.evidence.of_merged(points, matches)
        if not self.geometry:
            return PreparedCloud([], [], [], np.zeros(0, np.uint8), label, None, scalars)
        values = [] if not self.fit.active else [self.fit.of_merged(points, tags)]
        if marks is not None:
            values.append(marks)
        frame = None
        if self.rigid_inputs:
            frame = grid_frame(rng if rng is not None else np.random.default_rng(SCORING_SEED),
                               self.network.cell_m(0))
        return prepare_tagged(points if moved is None else moved, tags, self.network, label=label,
                              budget=self.budget if self.budget.active
                              else None, rng=rng, values=np.concatenate(values, axis=1) if values else None,
                              source_grid_frame=frame, evidence=scalars)


def class_targets(labels: torch.Tensor) -> torch.Tensor:
    """Dataset labels (1 = correct) -> class indices of the logits (0 = correct)."""
    return torch.where(labels == 1, CORRECT_CLASS, 1 - CORRECT_CLASS)


class DecisionModel(nn.Module):
    """The KPCNN classifier of merged clouds plus its config."""

    def __init__(self, config: DecisionModelConfig | None = None,
                 calibration: TemperatureCalibration | PlattCalibration | None = None):
        super().__init__()
        self.config = config or DecisionModelConfig()
        if self.config.evidence.active:
            self.evidence = nn.Sequential(nn.Linear(len(EVIDENCE_NAMES), EVIDENCE_WIDTH), nn.LeakyReLU(0.1),
                                          nn.Linear(EVIDENCE_WIDTH, EVIDENCE_WIDTH), nn.LeakyReLU(0.1))
        if self.config.geometry:
            self.network = KPCNN(self.config.network)
        if not self.config.geometry or self.config.evidence_head:
            self.evidence_head = nn.Linear(EVIDENCE_WIDTH, self.config.network.num_classes)
        self.calibration = calibration or TemperatureCalibration()  # identity unless a checkpoint carries one

    def forward(self, batch: KPCNNBatch) -> torch.Tensor:
        """Two logits (v_t, v_f) per merged cloud of the batch."""
        context = None
        if self.config.evidence.active:
            if batch.evidence is None:
                raise ValueError("this model needs the front end's evidence of every merged cloud")
            context = self.evidence(batch.evidence)
        if not self.config.geometry:
            return self.evidence_head(context)
        logits = self.network(batch, context)
        if self.config.evidence_head:
            logits = logits + self.evidence_head(context)
        return logits

    @torch.no_grad()
    def margins(self, batch: KPCNNBatch) -> torch.Tensor:
        """Logit margin v_t - v_f per merged cloud (uncalibrated softmax(v)_t = sigmoid(margin))."""
        logits = self(batch)
        return logits[:, CORRECT_CLASS] - logits[:, 1 - CORRECT_CLASS]

    @torch.no_grad()
    def scores(self, batch: KPCNNBatch) -> torch.Tensor:
        """Score = softmax(v / T)_t per merged cloud, in [0, 1] (T = the checkpoint's temperature, else 1)."""
        return self.calibration.scores(self.margins(batch))
