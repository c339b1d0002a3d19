"""The decision model (paper Sec. 3.3, docs/METHOD.md section 4): the KPCNN over merged clouds, what it is fed
(DecisionModelConfig: network, scale, input features, point budget, fit features) and its calibrated score.

Score = softmax(v)_t where v = (v_t, v_f) are the network's two logits (column 0 = "correct"). Input features per
point: [1, tag] (tag 1 = source, 0 = target), and the fit features when the model has them (fit_features.py). The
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

from dpcr_ros.calibration import PlattCalibration, TemperatureCalibration
from dpcr_ros.fit_features import FIT_FEATURE_NAMES, FitFeatures
from dpcr_ros.kpconv.kpcnn import KPCNN, KPCNNBatch, KPCNNConfig
from dpcr_ros.point_budget import PointBudget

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
