"""Self-describing checkpoints of the decision model: the network's config, scale, input features, point budget,
fit features, calibration and accept threshold beside the weights, written atomically and read with
torch.load(weights_only=True), so a checkpoint alone rebuilds the model and nothing in it runs code."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

import dpcr_ros
from dpcr_ros import files
from dpcr_ros.calibration import TemperatureCalibration, calibration_from_dict
from dpcr_ros.errors import CheckpointError, DpcrError
from dpcr_ros.model import DecisionModel, DecisionModelConfig

CHECKPOINT_FORMAT = "dpcr-decision-model"
CHECKPOINT_VERSION = 1


# the shipped model of each preset, in dpcr_ros/weights (MODEL_CARD.md); local_map: KISS-SLAM's loop-closure gate
# (integrations/kiss_slam.py), the outdoor network fine-tuned on local maps, run with the outdoor preset
SHIPPED_MODELS = {"indoor": "decision_kpcnn.pt", "outdoor": "decision_kpcnn_outdoor.pt",
                  "local_map": "decision_kpcnn_local_map.pt", "local_map_indoor": "decision_kpcnn_local_map_indoor.pt"}


def default_model_path(preset: str = "indoor") -> Path:
    """The shipped model of a preset (or of the SLAM gate: local_map, local_map_indoor) inside the installed package
    (SHIPPED_MODELS)."""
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
    return model_from_payload(payload, path).to(device).eval(), payload


def model_from_payload(payload: dict, path) -> DecisionModel:
    """The model of a payload's ``config``, ``calibration`` and ``state_dict`` (a checkpoint's, or the cascade
    inside one); CheckpointError names ``path`` and what is wrong."""
    for key in ("config", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"checkpoint {path} lacks its {key!r} entry")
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
    return model.eval()
