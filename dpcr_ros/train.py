"""`train`: train the decision model on a Decision PCR dataset (paper Sec. 3.3; docs/METHOD.md sections 4-5).

    train --data DATASET_DIR --out RUN_DIR [--config config/train_default.yaml] [--set key=value ...]
    torchrun --nproc_per_node 2 -m dpcr_ros.train --data ... --out ...       (DistributedDataParallel)

One readable loop: split (80 / 20 by source pair, seeded), augment (rotation of the whole merged cloud, small scaling,
jitter), class balance (weighted loss or balanced sampler: the paper's set is 1 : 3.7 correct : wrong), forward, loss,
step, a checkpoint every N iterations (model + optimiser + scheduler + position + RNG, atomically) so a killed run
resumes where it stopped, the paper's Table 1 metrics on the validation split after every epoch (metrics.csv /
metrics.json, printed as a table), and the best checkpoint kept as best.pt. Augmentation and batch order are pure
functions of (seed, epoch, sample), so a resumed run reaches the same final state as an uninterrupted one.

Fine-tuning: ``--set init_from=CHECKPOINT`` (the shipped model, say) starts from that checkpoint's network, neighbour
caps, scale and weights, with a fresh optimiser and schedule, on your own dataset.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files
from dpcr_ros.data.shards import KIND_NAMES, MergedCloudDataset
from dpcr_ros.evidence import Evidence
from dpcr_ros.errors import CheckpointError, DatasetError
from dpcr_ros.kpconv import ops
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, PreparedCloud, collate, prepare_tagged
from dpcr_ros.fit_features import FitFeatures
from dpcr_ros.point_budget import PointBudget
from dpcr_ros import metrics as metrics_module
from dpcr_ros.metrics import roc_auc
from dpcr_ros.checkpoint import read_checkpoint, save_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig, class_targets

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "config" / "train_default.yaml"
# validation figures that can pick best.pt; all are "higher is better"
BEST_METRICS = ("roc_auc", "average_accuracy", "balanced_accuracy", "correct_accuracy", "wrong_accuracy")


@dataclass
class TrainConfig:
    """Training settings; lengths in metres, angles in degrees."""

    data: str | list = ""                # dataset directory, or a list of them read as one
    out: str = "runs/decision_kpcnn"
    seed: int = 0
    validation_fraction: float = 0.2
    epochs: int = 4
    max_iterations: int = 0              # stop after this many optimiser steps in all (0: no limit)
    max_minutes: float = 0.0             # end this process's run (validate + checkpoint) after so long (0: no limit)
    batch_size: int = 8
    learning_rate: float = 2e-3
    final_learning_rate_fraction: float = 0.05  # exponential decay to this fraction over the whole run
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    balance: str = "weighted_loss"       # weighted_loss | sampler | none
    rotation: str = "z"                  # z | so3 | none: random rotation of the whole merged cloud
    scaling: float = 0.05                # uniform scale factor in [1 - s, 1 + s]
    jitter_m: float = 0.003              # Gaussian noise per point (model units)
    checkpoint_every: int = 50           # iterations between resumable checkpoints
    num_workers: int = 1                 # DataLoader workers preparing neighbour structures
    threads: int = 2                     # torch intra-op threads per process
    device: str = "auto"                 # auto | cpu | cuda | cuda:N
    calibration_samples: int = 100       # merged clouds measured to calibrate the neighbour caps
    cap_percentile: float = 90.0         # KPConv keeps ~90 % of neighbourhoods untouched
    model: dict = field(default_factory=lambda: {"first_cell_m": 0.10, "widths": [32, 64, 128, 256],
                                                 "head_width": 256, "blocks_per_level": 2, "scale": 1.0})
    best_metric: str = "roc_auc"         # validation figure that picks best.pt (one of BEST_METRICS)
    init_from: str = ""                  # fine-tune: start from this checkpoint's network and weights
    init_evidence_from: str = ""         # with model.evidence_head: start the evidence encoder and its head from
                                         # this evidence-only checkpoint (the same evidence settings)
    kind_weights: dict = field(default_factory=dict)  # loss weight per sample kind (KIND_NAMES), e.g. near misses

    def check(self) -> None:
        if self.balance not in ("weighted_loss", "sampler", "none"):
            raise ValueError(f"balance must be weighted_loss, sampler or none, got {self.balance!r}")
        if self.rotation not in ("z", "so3", "none"):
            raise ValueError(f"rotation must be z, so3 or none, got {self.rotation!r}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in (0, 1), got {self.validation_fraction}")
        if self.best_metric not in BEST_METRICS:
            raise ValueError(f"best_metric must be one of {', '.join(BEST_METRICS)}, got {self.best_metric!r}")
        unknown = set(self.kind_weights) - set(KIND_NAMES)
        if unknown or any(not float(w) > 0 for w in self.kind_weights.values()):
            raise ValueError(f"kind_weights takes weights > 0 for {', '.join(KIND_NAMES)}, got {self.kind_weights}")


def load_config(path: str | os.PathLike | None, overrides: list[str]) -> TrainConfig:
    """TrainConfig from a YAML file plus ``key=value`` overrides (values parsed as YAML; ``model.x=`` nests)."""
    import yaml  # the "train" extra (pyyaml)

    values: dict = {}
    if path is not None:
        values = yaml.safe_load(Path(path).read_text()) or {}
    config = TrainConfig()
    known = {f.name for f in fields(TrainConfig)}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not key=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw)
        if key.startswith("model."):
            values.setdefault("model", dict(config.model))[key[len("model."):]] = value
        else:
            values[key] = value
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"unknown training settings {sorted(unknown)}")
    model = {**config.model, **values.pop("model", {})}
    config = TrainConfig(**{**asdict(config), **values, "model": model})
    config.check()
    return config


# ---------------------------------------------------------------------------------------------------------------
# Data


def split_indices(dataset: MergedCloudDataset, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """80 / 20 split fixed by ``seed``: by scene group when the manifest's pairs name one (the dataset builder's
    "group"), else by source pair id, so validation scenes / pairs are unseen in training; else by sample.

    Several dataset directories read as one are split each on its own, with the same seed: the joint split is the
    union of the directories' own splits. So a model trained on A and fine-tuned on A + B (same seed) never trains on
    A's validation scenes, and the validation metrics stay those of unseen scenes.
    """
    group_of_pair = {entry["pair_id"]: str(entry["group"]) for entry in dataset.manifest.get("pairs", [])
                     if isinstance(entry, dict) and "pair_id" in entry and "group" in entry}
    validation = np.zeros(len(dataset), bool)
    for part in np.unique(dataset.parts):
        members = np.flatnonzero(dataset.parts == part)
        validation[members] = _held_out(dataset.pair_ids[members], group_of_pair, fraction, seed)
    return np.flatnonzero(~validation), np.flatnonzero(validation)


def _held_out(pair_ids: np.ndarray, group_of_pair: dict, fraction: float, seed: int) -> np.ndarray:
    """The validation mask of one directory's samples (see split_indices)."""
    rng = np.random.default_rng(seed)
    if np.all(pair_ids >= 0) and all(int(p) in group_of_pair for p in np.unique(pair_ids)):
        keys = np.array([group_of_pair[int(p)] for p in pair_ids])
    else:
        keys = pair_ids
    if np.all(pair_ids >= 0) and len(np.unique(keys)) >= 2:
        unique_keys = rng.permutation(np.unique(keys))
        return np.isin(keys, unique_keys[: max(1, int(round(fraction * len(unique_keys))))])
    validation = np.zeros(len(pair_ids), bool)
    validation[rng.permutation(len(pair_ids))[: max(1, int(round(fraction * len(pair_ids))))]] = True
    return validation


def augment(points: np.ndarray, config: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Random rotation of the whole merged cloud about the target frame's origin, small scaling about it, jitter
    (model units). About the origin, a rotation about z keeps every point's horizontal distance from the target's
    sensor, which the point budget's radius measures; the network does not see translations."""
    centre = np.zeros(3)
    if config.rotation == "z":
        angle = rng.uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    elif config.rotation == "so3":
        from dpcr_ros.geometry import random_rotation

        rotation = random_rotation(rng)
    else:
        rotation = np.eye(3)
    factor = rng.uniform(1.0 - config.scaling, 1.0 + config.scaling) if config.scaling > 0 else 1.0
    moved = (points - centre) @ rotation.T * factor + centre
    if config.jitter_m > 0:
        moved = moved + rng.normal(0.0, config.jitter_m, size=moved.shape)
    return moved


class PreparedDataset(torch.utils.data.Dataset):
    """Merged clouds -> network inputs (scaled, augmented when training; model.DecisionModelConfig.prepare); runs
    in DataLoader workers. ``kind_weights``: each sample's loss weight by its kind (KIND_NAMES; default 1)."""

    def __init__(self, dataset: MergedCloudDataset, model_config: DecisionModelConfig, config: TrainConfig,
                 training: bool):
        self.dataset, self.model_config, self.config, self.training = dataset, model_config, config, training
        self.kind_weights = np.array([float(config.kind_weights.get(name, 1.0)) for name in KIND_NAMES])
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> PreparedCloud:
        sample = self.dataset[index]
        points = np.asarray(sample.points, dtype=np.float64) * self.model_config.scale
        rng, moved = None, None  # validation: the point budget's subset drawn as at scoring time
        if self.training:
            # a pure function of (seed, epoch, sample): resumed runs see the same augmentation
            rng = np.random.default_rng([self.config.seed, self.epoch, index])
            moved = augment(points, self.config, rng)
        # the fit features and the evidence of the merged cloud as stored (as scoring sees it), before the
        # augmentation's jitter; the network sees the augmented cloud
        prepared = self.model_config.prepare(points, sample.tags, sample.matches, label=sample.label, rng=rng,
                                             moved=moved)
        prepared.weight = float(self.kind_weights[sample.kind])
        return prepared


def model_config_of(settings: dict, dataset: MergedCloudDataset, train_indices: np.ndarray,
                    config: TrainConfig) -> DecisionModelConfig:
    """A new model's config from the training config's ``model`` settings (network, scale, point_budget,
    fit_features, evidence, geometry, rigid_inputs), its neighbour caps calibrated on training samples."""
    extras = ("scale", "point_budget", "fit_features", "evidence", "geometry", "rigid_inputs", "evidence_head")
    network = KPCNNConfig.from_dict({k: v for k, v in settings.items() if k not in extras}
                                    | {"neighbour_caps": [40] * len(settings["widths"])})
    scale = float(settings.get("scale", 1.0))
    budget = PointBudget.from_dict(settings.get("point_budget"))
    geometry = bool(settings.get("geometry", True))
    if geometry:
        network = KPCNNConfig.from_dict({**network.to_dict(), "neighbour_caps": list(
            calibrate_caps(dataset, train_indices, network, scale, config, budget))})
    return DecisionModelConfig.with_fit(network, scale, budget, FitFeatures.from_dict(settings.get("fit_features")),
                                        Evidence.from_dict(settings.get("evidence")), geometry,
                                        bool(settings.get("rigid_inputs", False)),
                                        bool(settings.get("evidence_head", False)))


def widened_config(start: DecisionModelConfig, settings: dict) -> DecisionModelConfig:
    """A fine-tune's config: the start's network, caps, scale and budget, widened by what the training config's
    ``model`` settings add where the start has none (fit features, the evidence, the evidence's own head) and with
    its rigid_inputs."""
    fit = start.fit if start.fit.active else FitFeatures.from_dict(settings.get("fit_features"))
    evidence = start.evidence if start.evidence.active else Evidence.from_dict(settings.get("evidence"))
    rigid = start.rigid_inputs or bool(settings.get("rigid_inputs", False))
    head = start.evidence_head or bool(settings.get("evidence_head", False))
    return DecisionModelConfig.with_fit(start.network, start.scale, start.budget, fit, evidence, start.geometry,
                                        rigid, head)


def widened_state(start: dict, fresh: dict) -> dict:
    """The weights of ``start`` for a model whose first convolution takes more input features or whose head takes
    the evidence: a tensor whose input axis grew gets the new rows as zeros (so the widened model first gives the
    start's outputs); a module the start lacks keeps its fresh weights (the evidence encoder) or, the evidence's own
    head, zeros (its logits add to the network's, so the widened model first gives the start's outputs); every other
    tensor must match."""
    lacking = {prefix for prefix in ("evidence.", "evidence_head.") if not any(k.startswith(prefix) for k in start)}
    state = {}
    for key, value in fresh.items():
        stored = start.get(key)
        module = next((prefix for prefix in lacking if key.startswith(prefix)), None)
        if stored is None and module is not None:
            state[key] = torch.zeros_like(value) if module == "evidence_head." else value
            continue
        if stored is None:
            raise CheckpointError(f"init_from: the start checkpoint lacks {key}")
        if tuple(stored.shape) == tuple(value.shape):
            state[key] = stored
            continue
        grown = [axis for axis in range(value.dim()) if stored.shape[axis] != value.shape[axis]]
        if (len(grown) != 1 or stored.dim() != value.dim()
                or stored.shape[grown[0]] > value.shape[grown[0]]):
            raise CheckpointError(f"init_from: {key} has shape {tuple(stored.shape)}, the model {tuple(value.shape)}")
        widened = torch.zeros_like(value)
        widened.narrow(grown[0], 0, stored.shape[grown[0]]).copy_(stored)
        state[key] = widened
    return state


def evidence_state(path: str, model_config: DecisionModelConfig, state: dict) -> dict:
    """``state`` with its evidence encoder and the evidence's own head taken from the evidence-only checkpoint at
    ``path`` (``init_evidence_from``): the start of a model that adds the evidence's logits to the network's."""
    other = read_checkpoint(path)
    evidence_only = DecisionModelConfig.from_dict(other["config"])
    if evidence_only.geometry or not model_config.evidence_head:
        raise CheckpointError(f"init_evidence_from: {files.data_name(path)} must be an evidence-only model "
                              f"(model.geometry=false) and this model needs model.evidence_head=true")
    if evidence_only.evidence != model_config.evidence:
        raise CheckpointError(f"init_evidence_from: {files.data_name(path)} has other evidence settings "
                              f"({evidence_only.evidence.to_dict()} against {model_config.evidence.to_dict()})")
    taken = {key: value for key, value in other["state_dict"].items()
             if key.startswith(("evidence.", "evidence_head."))}
    return {**state, **taken}


def weighted_loss(logits: torch.Tensor, targets: torch.Tensor, class_weights: torch.Tensor | None,
                  sample_weights: torch.Tensor | None) -> torch.Tensor:
    """Cross entropy weighted per class and per sample (its kind's weight), normalised by the weights' sum: with
    every sample weight 1 it is torch's class-weighted cross entropy."""
    weights = torch.ones_like(logits[:, 0]) if class_weights is None else class_weights[targets]
    if sample_weights is not None:
        weights = weights * sample_weights
    losses = torch.nn.functional.cross_entropy(logits, targets, reduction="none")
    return (weights * losses).sum() / weights.sum()


def worker_context(num_workers: int) -> str | None:
    """DataLoader workers are spawned, not forked: a worker forked after the training steps inherits torch's used
    OpenMP thread pool, and the first OpenMP region in it (open3d's neighbour search, ops.NeighbourIndex) hangs."""
    return "spawn" if num_workers > 0 else None


def epoch_batches(indices: np.ndarray, labels: np.ndarray, config: TrainConfig, epoch: int, rank: int,
                  world: int) -> list[list[int]]:
    """The batches of one epoch for one rank: shuffled (or class-balanced draws), split across ranks."""
    rng = np.random.default_rng([config.seed, 1_000_003, epoch])
    if config.balance == "sampler":
        weights = np.where(labels[indices] == 1, 1.0 / max(1, (labels[indices] == 1).sum()),
                           1.0 / max(1, (labels[indices] == 0).sum()))
        order = rng.choice(indices, size=len(indices), replace=True, p=weights / weights.sum())
    else:
        order = rng.permutation(indices)
    per_step = config.batch_size * world
    steps = len(order) // per_step
    if steps == 0:
        raise DatasetError(f"{len(order)} training samples cannot fill one step of {per_step} "
                           f"(batch_size {config.batch_size} x {world} processes)")
    return [order[s * per_step:(s + 1) * per_step][rank::world].tolist() for s in range(steps)]


def calibrate_caps(dataset: MergedCloudDataset, indices: np.ndarray, network: KPCNNConfig, scale: float,
                   config: TrainConfig, budget: PointBudget | None = None) -> tuple[int, ...]:
    """Neighbour caps per level: the ``cap_percentile``-th percentile of neighbour counts on training samples."""
    generous = KPCNNConfig.from_dict({**network.to_dict(), "neighbour_caps": [256] * network.num_levels})
    rng = np.random.default_rng(config.seed)
    chosen = rng.choice(indices, size=min(len(indices), config.calibration_samples), replace=False)
    counts: list[list[np.ndarray]] = [[] for _ in range(network.num_levels)]
    for index in chosen:
        sample = dataset[int(index)]
        prepared = prepare_tagged(np.asarray(sample.points, np.float64) * scale, sample.tags, generous,
                                  budget=budget)
        for level, lists in enumerate(prepared.neighbours):
            counts[level].append((lists != ops.MISSING).sum(axis=1))
    return tuple(ops.calibrate_cap(np.concatenate(c), config.cap_percentile) for c in counts)


# ---------------------------------------------------------------------------------------------------------------
# Metrics (paper Table 1)


def format_table(rows: list[dict]) -> str:
    header = "| epoch | iteration | train loss | correct acc % | wrong acc % | average % | balanced % | ROC-AUC |"
    lines = [header, "|" + "---|" * 8]
    for row in rows:
        lines.append(f"| {row['epoch']} | {row['iteration']} | {row['train_loss']:.4f} | "
                     f"{100 * row['correct_accuracy']:.1f} | {100 * row['wrong_accuracy']:.1f} | "
                     f"{100 * row['average_accuracy']:.1f} | {100 * row['balanced_accuracy']:.1f} | "
                     f"{row.get('roc_auc', float('nan')):.4f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# The loop


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _device(config: TrainConfig, local_rank: int) -> torch.device:
    if config.device == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(config.device)


@torch.no_grad()
def predict(model: torch.nn.Module, loader, device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """Scores and labels of every batch of a loader."""
    model.eval()
    scores, labels = [], []
    for batch in loader:
        logits = model(batch.to(device))
        scores.append(torch.softmax(logits, dim=1)[:, 0].cpu().numpy())
        labels.append(batch.labels.numpy())
    return (np.concatenate(scores), np.concatenate(labels)) if scores else (np.zeros(0), np.zeros(0, int))


def _write_metrics(out: Path, history: list[dict]) -> None:
    files.write_text(out / "metrics.json", json.dumps(history, indent=1))
    with files.atomic_path(out / "metrics.csv") as temporary, open(temporary, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)


def run(config: TrainConfig, stop_after_iterations: int | None = None, progress: bool = True) -> dict:
    """Train (or resume from ``out``/last.pt); returns the final validation metrics.

    ``stop_after_iterations`` stops this process abruptly after that many steps, without any extra checkpoint, as a
    kill would (tests use it to check resuming).
    """
    from tqdm import tqdm

    rank, world, local_rank = _distributed()
    torch.set_num_threads(max(1, config.threads))
    device = _device(config, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = MergedCloudDataset(config.data if isinstance(config.data, str) else [str(d) for d in config.data])
    labels = dataset.labels.astype(np.int64)
    train_indices, validation_indices = split_indices(dataset, config.validation_fraction, config.seed)

    last_path = out / "last.pt"
    stored = read_checkpoint(last_path) if last_path.is_file() else None  # resume where a killed run stopped
    state = stored["extra"] if stored is not None else None
    start = None
    if stored is not None:
        model_config = DecisionModelConfig.from_dict(stored["config"])
    elif config.init_from:
        start = read_checkpoint(config.init_from)  # CheckpointError names the file and what is wrong
        model_config = widened_config(DecisionModelConfig.from_dict(start["config"]), config.model)
        if rank == 0:
            caps = list(model_config.network.neighbour_caps)
            print(f"train: fine-tuning {config.init_from}: its network, caps {caps} and scale {model_config.scale} "
                  f"(of the config's model settings only the fit features, the evidence, evidence_head and "
                  f"rigid_inputs are used, where the start has none)", file=sys.stderr)
    else:
        model_config = model_config_of(config.model, dataset, train_indices, config)
    torch.manual_seed(config.seed)
    model = DecisionModel(model_config)
    if start is not None:
        model.load_state_dict(widened_state(start["state_dict"], model.state_dict()))
    if stored is None and config.init_evidence_from:  # a fine-tune's or a new model's start (a resume has its own)
        model.load_state_dict(evidence_state(config.init_evidence_from, model_config, model.state_dict()))
    model = model.to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps_per_epoch = len(epoch_batches(train_indices, labels, config, 0, rank, world))
    total_steps = steps_per_epoch * config.epochs
    if config.max_iterations > 0:
        total_steps = min(total_steps, config.max_iterations)
    decay = config.final_learning_rate_fraction ** (1.0 / max(1, total_steps))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=decay)
    epoch, step_in_epoch, iteration, history, best = 0, 0, 0, [], -math.inf
    if stored is not None:
        model.load_state_dict(stored["state_dict"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        epoch, step_in_epoch, iteration = state["epoch"], state["step_in_epoch"], state["iteration"]
        history, best = list(state["history"]), float(state["best"])
        torch.set_rng_state(state["torch_rng"])
    # running figures of the current epoch (kept in checkpoints so a resumed epoch reports the same loss)
    losses, hits, seen = (list(state["losses"]), int(state["hits"]), int(state["seen"])) if state else ([], 0, 0)
    ddp = (torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda"
                                                     else None) if world > 1 else model)

    train_labels = labels[train_indices]
    counts = np.array([(train_labels == 1).sum(), (train_labels == 0).sum()], np.float64)  # classes (correct, wrong)
    class_weights = (torch.tensor(counts.sum() / (2.0 * np.maximum(counts, 1)), dtype=torch.float32, device=device)
                     if config.balance == "weighted_loss" else None)
    if model_config.evidence.active and not dataset.has_matches:
        raise DatasetError("the model takes the front end's evidence, but the dataset's shards hold no matches "
                           "(rebuild it with this version's build_dataset)")
    training_set = PreparedDataset(dataset, model_config, config, training=True)
    validation_set = PreparedDataset(dataset, model_config, config, training=False)
    validation_batches = [validation_indices[s:s + config.batch_size].tolist()
                          for s in range(0, len(validation_indices), config.batch_size)][rank::world]
    loader_options = {"collate_fn": collate, "num_workers": config.num_workers, "persistent_workers": False,
                      "pin_memory": device.type == "cuda",
                      "multiprocessing_context": worker_context(config.num_workers)}
    description = {"dataset": (files.data_name(dataset.root) if len(dataset.roots) == 1 else
                               [files.data_name(root) for root in dataset.roots]),
                   "manifest": {k: v for k, v in dataset.manifest.items() if k != "shards" and k != "pairs"},
                   "train_samples": int(len(train_indices)), "validation_samples": int(len(validation_indices)),
                   "train_correct": int(counts[0]), "train_wrong": int(counts[1]), "split_seed": config.seed,
                   "train_config": {**asdict(config), "data": (files.data_name(config.data) if isinstance(
                       config.data, str) else [files.data_name(d) for d in config.data]),
                                    "out": files.data_name(config.out), "init_from": files.data_name(config.init_from)
                                    if config.init_from else "",
                                    "init_evidence_from": files.data_name(config.init_evidence_from)
                                    if config.init_evidence_from else ""}}
    if start is not None:  # what the fine-tuned model started from (a resumed run keeps it from its last.pt)
        description["init_from"] = {"checkpoint": files.data_name(config.init_from),
                                    "training_data": start.get("training_data", {}),
                                    "validation_metrics": start.get("validation_metrics", {})}
    elif stored is not None and "init_from" in stored.get("training_data", {}):
        description["init_from"] = stored["training_data"]["init_from"]

    def checkpoint(path: Path, metrics: dict | None = None) -> None:
        if rank != 0:
            return
        extra = {"optimiser": optimiser.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch,
                 "step_in_epoch": step_in_epoch, "iteration": iteration, "history": history, "best": best,
                 "torch_rng": torch.get_rng_state(), "losses": list(losses), "hits": hits, "seen": seen}
        save_checkpoint(path, model, training_data=description, validation_metrics=metrics or
                        (history[-1] if history else {}), extra=extra)

    finished = iteration >= total_steps
    started = time.time()
    while epoch < config.epochs and not finished:
        training_set.epoch = epoch
        batches = epoch_batches(train_indices, labels, config, epoch, rank, world)[step_in_epoch:]
        loader = torch.utils.data.DataLoader(training_set, batch_sampler=batches, **loader_options)
        bar = tqdm(loader, total=len(batches), desc=f"epoch {epoch}", disable=not progress or rank != 0,
                   dynamic_ncols=True)
        ddp.train()
        for batch in bar:
            batch = batch.to(device)
            targets = class_targets(batch.labels)
            logits = ddp(batch)
            loss = weighted_loss(logits, targets, class_weights, batch.weights)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimiser.step()
            scheduler.step()
            iteration += 1
            step_in_epoch += 1
            losses.append(loss.item())
            hits += int((logits.argmax(1) == targets).sum())
            seen += len(targets)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", acc=f"{hits / seen:.3f}")
            if stop_after_iterations is not None and iteration >= stop_after_iterations:
                return {"stopped_at_iteration": iteration}
            if iteration % config.checkpoint_every == 0:
                checkpoint(last_path)
            if iteration >= total_steps or (config.max_minutes > 0
                                            and time.time() - started > 60.0 * config.max_minutes):
                finished = True
                break
        # end of epoch (or of the run): Table 1 metrics on the validation split
        loader = torch.utils.data.DataLoader(validation_set, batch_sampler=validation_batches, **loader_options)
        scores, val_labels = predict(model, loader, device)
        if world > 1:
            gathered = [None] * world
            torch.distributed.all_gather_object(gathered, (scores, val_labels))
            scores = np.concatenate([g[0] for g in gathered])
            val_labels = np.concatenate([g[1] for g in gathered])
        metrics = {"epoch": epoch, "iteration": iteration, "train_loss": float(np.mean(losses)) if losses else
                   float("nan"), **metrics_module.table1_metrics(scores, val_labels),
                   "roc_auc": roc_auc(scores, val_labels == 1) if 0 < val_labels.sum() < len(val_labels) else math.nan}
        history.append(metrics)
        if step_in_epoch >= steps_per_epoch:  # a run ended early (step cap, time budget) resumes mid-epoch
            epoch, step_in_epoch = epoch + 1, 0
            losses, hits, seen = [], 0, 0
        if rank == 0:
            _write_metrics(out, history)
            print(format_table(history), flush=True)
            if metrics[config.best_metric] > best:  # False for NaN (a validation split of one class)
                best = metrics[config.best_metric]
                checkpoint(out / "best.pt", metrics)
            elif not (out / "best.pt").is_file():  # a run whose figure is NaN still leaves a best.pt
                checkpoint(out / "best.pt", metrics)
        checkpoint(last_path)
    if world > 1:
        torch.distributed.barrier()
    return history[-1] if history else {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="train", description="Train the Decision PCR decision model (KPCNN).")
    parser.add_argument("--data", nargs="+", help="dataset directory (manifest.json + shard_*.npz); several are "
                        "read as one dataset (your own scans next to simulated ones, say)")
    parser.add_argument("--out", help="run directory: last.pt (resumable), best.pt, metrics.csv / .json")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else None,
                        help="YAML training config (default: config/train_default.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a setting, e.g. --set epochs=2 --set model.widths=[32,64,128]")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--device")
    parser.add_argument("--num-workers", type=int)
    parser.add_argument("--init-from", metavar="CHECKPOINT",
                        help="fine-tune: start from this checkpoint's network and weights (e.g. the shipped model)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.data:
        overrides.append(f"data={args.data[0] if len(args.data) == 1 else json.dumps(args.data)}")
    for key, value in (("out", args.out), ("epochs", args.epochs),
                       ("batch_size", args.batch_size), ("device", args.device), ("num_workers", args.num_workers),
                       ("init_from", args.init_from)):
        if value is not None:
            overrides.append(f"{key}={value}")
    try:
        config = load_config(args.config, overrides)
        if not config.data:
            raise ValueError("no dataset: pass --data DATASET_DIR")
        started = time.time()
        metrics = run(config, progress=not args.no_progress)
    except (ValueError, CheckpointError, DatasetError) as error:
        print(f"train: error: {error}", file=sys.stderr)
        return 2
    if _distributed()[0] == 0:
        print(f"finished in {time.time() - started:.0f} s; final validation metrics: {json.dumps(metrics)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
