"""Calibration of the decision model's score (docs/METHOD.md section 9): a monotone map of the logit margin
v_t - v_f to a probability, fitted by NLL on held-out data (``python -m dpcr_ros.calibrate``) and stored in the
checkpoint as plain values. Temperature scaling softens (or sharpens) a model whose ranking is right but whose
confidence is not; Platt scaling also shifts it, for a prior shift a temperature cannot fix. Neither changes a
ranking."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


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
