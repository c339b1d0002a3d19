"""KPCNN over merged clouds (docs/METHOD.md section 4; KPConv's ModelNet40 classifier, paper Sec. 3.3).

Architecture (levels l = 0 .. L-1, cell of level l = first_cell_m * 2^l, conv radius 2.5 cells, kernel extent 1.2
cells)::

    simple, resnetb                           level 0, widths[0]  (simple outputs widths[0] / 2)
    [resnetb_strided, resnetb x blocks]       levels 1 .. L-1, widths[l]
    global average -> unary head -> 2 logits (v_t, v_f)

The paper's network is ``KPCNNConfig.paper()``: 5 cm, widths 64 -> 1024, head 1024 (about 6 M parameters).

Inputs: a merged cloud is made of *parts* (the moved source and the target), and every part is grid-subsampled ON
ITS OWN at every level; a level of the merged cloud is the union of its parts' points at that level. Neighbour lists
are searched over the union. Training (train.py) and scoring (scoring.py) both build inputs this way, so there is no
train / test mismatch. With ``rigid_inputs`` the source is subsampled on a grid in its own frame (a rigid motion of
the hypothesis then moves the same points), otherwise on a grid aligned with the target frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import nn

from dpcr_ros.geometry import invert_transform
from dpcr_ros.kpconv import ops
from dpcr_ros.kpconv.layers import ResnetBottleneckBlock, SimpleBlock, UnaryBlock, global_average
from dpcr_ros.fit_features import cell_means
from dpcr_ros.point_budget import SCORING_SEED, PointBudget, apply_budget, budget_masks


@dataclass(frozen=True)
class KPCNNConfig:
    """KPCNN architecture and input geometry; lengths in metres of the (scaled) merged cloud."""

    first_cell_m: float = 0.08
    widths: tuple[int, ...] = (32, 64, 128, 256)
    blocks_per_level: int = 2            # resnetb blocks after each strided block (paper: 2)
    head_width: int = 256                # paper: 1024
    conv_radius_cells: float = 2.5
    kernel_extent_cells: float = 1.2
    in_features: int = 2                 # [1, tag], and the fit features when the model has them (4)
    num_classes: int = 2                 # (v_t, v_f)
    bn_momentum: float = 0.05
    context_features: int = 0            # per-cloud features joined to the global feature before the head (evidence)
    # neighbour caps per level (conv lists; pooling lists into the level use the same cap); calibrate on data
    neighbour_caps: tuple[int, ...] = (40, 40, 40, 40)

    def __post_init__(self):
        if not self.first_cell_m > 0:
            raise ValueError(f"first_cell_m must be > 0, got {self.first_cell_m}")
        if len(self.widths) < 1 or any(w % 4 for w in self.widths):
            raise ValueError(f"widths must be a non-empty list of multiples of 4, got {self.widths}")
        if len(self.neighbour_caps) != len(self.widths):
            raise ValueError(f"need one neighbour cap per level: {len(self.widths)} levels, caps "
                             f"{self.neighbour_caps}")

    @property
    def num_levels(self) -> int:
        return len(self.widths)

    def cell_m(self, level: int) -> float:
        return self.first_cell_m * 2 ** level

    def radius_m(self, level: int) -> float:
        return self.conv_radius_cells * self.cell_m(level)

    @classmethod
    def paper(cls) -> "KPCNNConfig":
        """The paper's KPCNN: 5 cm first cell, 5 levels 64 -> 1024, head 1024."""
        return cls(first_cell_m=0.05, widths=(64, 128, 256, 512, 1024), head_width=1024,
                   neighbour_caps=(40, 40, 40, 40, 40))

    def to_dict(self) -> dict:
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> "KPCNNConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown KPCNN config keys {sorted(unknown)}")
        return cls(**{key: tuple(value) if isinstance(value, list) else value for key, value in values.items()})


# ---------------------------------------------------------------------------------------------------------------
# Inputs: per-part pyramids, neighbour lists of one merged cloud, stacking into a batch


def cloud_pyramid(points: np.ndarray, config: KPCNNConfig) -> list[np.ndarray]:
    """One cloud's points at every level (float64), each level the grid subsampling of the previous one."""
    levels = []
    current = np.asarray(points, dtype=np.float64)
    for level in range(config.num_levels):
        current, _ = ops.grid_subsample(current, config.cell_m(level))
        levels.append(current)
    return levels


@dataclass
class PreparedCloud:
    """Network inputs of one merged cloud, indices local to it (ops.MISSING = no neighbour)."""

    points: list[np.ndarray]       # per level, float32 (n_l, 3)
    neighbours: list[np.ndarray]   # per level, int64 (n_l, H_l) into level l
    pools: list[np.ndarray]        # per level l < L-1, int64 (n_{l+1}, H) into level l
    tags: np.ndarray               # uint8 (n_0,), 1 = source, 0 = target
    label: int = -1
    extra: np.ndarray | None = None  # float32 (n_0, F): input features after [1, tag] (fit_features), or None
    evidence: np.ndarray | None = None  # float32 (E,): the front end's evidence scalars (evidence.py), or None
    weight: float = 1.0            # the sample's loss weight (training)

    @property
    def sizes(self) -> list[int]:
        return [len(p) for p in self.points]


def prepare_merged(part_pyramids: list[list[np.ndarray]], part_tags: list[int], config: KPCNNConfig,
                   label: int = -1, extras: list[np.ndarray] | None = None,
                   evidence: np.ndarray | None = None) -> PreparedCloud:
    """Inputs of one merged cloud from its parts' pyramids: union per level, one neighbour search per level.
    ``extras``: per part, its first level's further input features (fit_features), or None.

    This is the direct path (training, and the reference the fast per-pair path of scoring.py must equal).
    """
    points, neighbours, pools = [], [], []
    for level in range(config.num_levels):
        union = np.concatenate([pyramid[level] for pyramid in part_pyramids])
        points.append(union)
    for level in range(config.num_levels):
        cap, index = config.neighbour_caps[level], ops.NeighbourIndex(points[level], config.radius_m(level))
        neighbours.append(ops.trim_missing_columns(index.query_indices(points[level], cap)))
        if level + 1 < config.num_levels:
            pools.append(ops.trim_missing_columns(index.query_indices(points[level + 1], cap)))
    tags = np.concatenate([np.full(len(pyramid[0]), tag, np.uint8) for pyramid, tag in zip(part_pyramids, part_tags)])
    extra = None if extras is None else np.concatenate(extras).astype(np.float32)
    evidence = None if evidence is None else np.asarray(evidence, np.float32)
    return PreparedCloud([p.astype(np.float32) for p in points], neighbours, pools, tags, label, extra, evidence)


def budgeted_pyramids(source: np.ndarray, target: np.ndarray, config: KPCNNConfig, budget: PointBudget | None,
                      rng: np.random.Generator | None = None,
                      target_level0: np.ndarray | None = None) -> list[list[np.ndarray]]:
    """The pyramids of a merged cloud's two parts (moved source, target; model units, target frame), the parts
    limited by ``budget`` (point_budget.apply_budget) on the first level's grid before the other levels are built.
    ``target_level0``: the target's first level when already known (it does not depend on the hypothesis)."""
    if budget is None or not budget.active:
        return [cloud_pyramid(source, config), cloud_pyramid(target, config)]
    cell = config.cell_m(0)
    if target_level0 is None:
        target_level0 = ops.grid_subsample(target, cell)[0]
    parts = apply_budget(ops.grid_subsample(source, cell)[0], target_level0, budget, rng)
    return [cloud_pyramid(part, config) for part in parts]  # level 0 is already on the grid: it stays as it is


def budgeted_parts(source: np.ndarray, target: np.ndarray, config: KPCNNConfig, budget: PointBudget | None,
                   source_values, target_values, rng: np.random.Generator | None = None,
                   target_grid: tuple[np.ndarray, np.ndarray] | None = None, source_frame: np.ndarray | None = None,
                   source_grid: tuple[np.ndarray, np.ndarray] | None = None,
                   priorities: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[list[list[np.ndarray]], list[np.ndarray] | None]:
    """Like budgeted_pyramids, with per-point further input features (fit_features, evidence marks): each
    first-level cell carries the mean of its points' values, and the budget keeps the values of the cells it keeps.
    ``*_values``: the values, (N, F), or a function of point indices giving the values of those points only, so
    that a scorer computes them just for the points of the cells the budget keeps (the same figures: a kept cell's
    mean is over all its points); None for no further features. ``target_grid``: the target's (first level, cell
    of each point) when already known. Returns (pyramids, first-level values per part, or None).

    The rigid inputs (``source_frame`` given: model.DecisionModelConfig.rigid_inputs): ``source`` lies in the frame
    its grid is laid in, and ``source_frame`` (4 x 4) maps that frame into the merged cloud's. The source's pyramid
    is built there and moved rigidly, so a small change of the pose moves its cells instead of regridding them;
    ``source_grid`` is its (first level, cell of each point) in that frame when already known. The budget's subset
    then keeps the cells of highest ``priorities`` (per part, per first-level cell; None: drawn from ``rng``, or
    from the fixed scoring seed)."""
    cell = config.cell_m(0)
    grids = [source_grid if source_grid is not None else ops.grid_subsample(source, cell),
             target_grid if target_grid is not None else ops.grid_subsample(target, cell)]
    frame = None if source_frame is None else np.asarray(source_frame, np.float64)
    placed = grids[0][0] if frame is None else grids[0][0] @ frame[:3, :3].T + frame[:3, 3]
    if frame is not None and priorities is None:
        draw = rng if rng is not None else np.random.default_rng(SCORING_SEED)
        priorities = (draw.random(len(grids[0][0])), draw.random(len(grids[1][0])))
    if budget is not None and budget.active:
        masks = budget_masks(placed, grids[1][0], budget, rng, priorities if frame is not None else None)
    else:
        masks = [np.ones(len(level0), bool) for level0, _ in grids]
    parts, extras = [], []
    for (level0, inverse), mask, values in zip(grids, masks, (source_values, target_values)):
        parts.append(level0[mask])
        if values is None:
            continue
        kept_points = np.flatnonzero(mask[inverse])  # the points of the kept cells
        kept_values = values(kept_points) if callable(values) else np.asarray(values)[kept_points]
        renumbered = np.cumsum(mask) - 1  # a kept cell's index among the kept ones
        extras.append(cell_means(renumbered[inverse[kept_points]], int(mask.sum()), kept_values))
    pyramids = [cloud_pyramid(part, config) for part in parts]
    if frame is not None:
        pyramids[0] = [level @ frame[:3, :3].T + frame[:3, 3] for level in pyramids[0]]
    return pyramids, (extras if extras else None)


def grid_frame(rng: np.random.Generator, cell_m: float) -> np.ndarray:
    """A random frame to lay a part's grid in (training's rigid inputs): a turn about z and a shift within a cell,
    as arbitrary against the other part's grid as a source's own frame is at scoring time."""
    angle = rng.uniform(0.0, 2.0 * np.pi)
    frame = np.eye(4)
    frame[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    frame[:3, 3] = rng.uniform(0.0, cell_m, size=3)
    return frame


def prepare_tagged(points: np.ndarray, tags: np.ndarray, config: KPCNNConfig, label: int = -1,
                   budget: PointBudget | None = None, rng: np.random.Generator | None = None,
                   values: np.ndarray | None = None, source_grid_frame: np.ndarray | None = None,
                   evidence: np.ndarray | None = None) -> PreparedCloud:
    """Inputs of a stored merged cloud (points + tags, as in a dataset shard): split by tag, limit the parts by
    ``budget`` (None: no limit; ``rng`` draws its random subset), subsample each part. ``values``: per point, the
    further input features (fit_features.FitFeatures.of_merged, evidence marks), or None for [1, tag] alone.
    ``source_grid_frame`` (4 x 4, the rigid inputs): the frame the source's grid is laid in, as a map from the
    merged cloud's frame (budgeted_parts). ``evidence``: the cloud's evidence scalars (evidence.py), or None."""
    points = np.asarray(points, dtype=np.float64)
    tags = np.asarray(tags)
    part_tags = [1, 0]  # source first, as in scoring.py's fast path
    if values is None and source_grid_frame is None:
        pyramids = budgeted_pyramids(points[tags == 1], points[tags == 0], config, budget, rng)
        return prepare_merged(pyramids, part_tags, config, label, evidence=evidence)
    source, frame = points[tags == 1], None
    if source_grid_frame is not None:
        grid = np.asarray(source_grid_frame, np.float64)
        source, frame = source @ grid[:3, :3].T + grid[:3, 3], invert_transform(grid)
    values = None if values is None else np.asarray(values, np.float32)
    pyramids, extras = budgeted_parts(source, points[tags == 0], config, budget,
                                      None if values is None else values[tags == 1],
                                      None if values is None else values[tags == 0], rng, source_frame=frame)
    return prepare_merged(pyramids, part_tags, config, label, extras, evidence)


@dataclass
class KPCNNBatch:
    """A stacked batch of merged clouds as torch tensors (shadow index = number of points of the level)."""

    points: list[torch.Tensor]
    neighbours: list[torch.Tensor]
    pools: list[torch.Tensor]
    lengths: list[torch.Tensor]
    features: torch.Tensor
    labels: torch.Tensor
    evidence: torch.Tensor | None = None  # (B, E): the front end's evidence scalars (evidence.py), or None
    weights: torch.Tensor | None = None   # (B,): the samples' loss weights (training), or None

    def to(self, device: str | torch.device) -> "KPCNNBatch":
        move = lambda tensors: [t.to(device, non_blocking=True) for t in tensors]  # noqa: E731
        optional = lambda tensor: None if tensor is None else tensor.to(device)  # noqa: E731
        return KPCNNBatch(move(self.points), move(self.neighbours), move(self.pools), move(self.lengths),
                          self.features.to(device), self.labels.to(device), optional(self.evidence),
                          optional(self.weights))

    def __len__(self) -> int:
        return len(self.labels)


def input_features(tags: torch.Tensor, extra: np.ndarray | None = None) -> torch.Tensor:
    """The network's input features [1, tag] per point (paper Sec. 4) from float tags (1 = source), followed by
    ``extra`` (N, F) when the model has further ones (fit_features)."""
    features = torch.stack([torch.ones_like(tags), tags], dim=1)
    if extra is None:
        return features
    return torch.cat([features, torch.from_numpy(np.ascontiguousarray(extra, dtype=np.float32))], dim=1)


def collate(clouds: list[PreparedCloud]) -> KPCNNBatch:
    """Stack prepared merged clouds of different sizes into one batch (points + lengths per level)."""
    num_levels = len(clouds[0].points)
    sizes = [cloud.sizes for cloud in clouds]
    points, neighbours, pools, lengths = [], [], [], []
    for level in range(num_levels):
        level_sizes = [s[level] for s in sizes]
        points.append(torch.from_numpy(np.concatenate([c.points[level] for c in clouds])))
        lengths.append(torch.tensor(level_sizes, dtype=torch.int64))
        neighbours.append(torch.from_numpy(ops.stack_neighbours([c.neighbours[level] for c in clouds],
                                                                level_sizes, level_sizes)))
        if level + 1 < num_levels:
            pools.append(torch.from_numpy(ops.stack_neighbours([c.pools[level] for c in clouds],
                                                               [s[level + 1] for s in sizes], level_sizes)))
    tags = torch.from_numpy(np.concatenate([c.tags for c in clouds]).astype(np.float32))
    labels = torch.tensor([c.label for c in clouds], dtype=torch.int64)
    extra = None if clouds[0].extra is None else np.concatenate([c.extra for c in clouds])
    return KPCNNBatch(points, neighbours, pools, lengths, input_features(tags, extra), labels,
                      stack_evidence([c.evidence for c in clouds]),
                      torch.tensor([c.weight for c in clouds], dtype=torch.float32))


def stack_evidence(evidence: list[np.ndarray | None] | None) -> torch.Tensor | None:
    """The batch's (B, E) evidence tensor from one vector per cloud (None when the clouds carry none)."""
    if not evidence or evidence[0] is None:
        return None
    return torch.from_numpy(np.stack(evidence).astype(np.float32))


def collate_merged(clouds: list[list[list[np.ndarray]]], part_tags: list[int], config: KPCNNConfig,
                   labels: list[int] | None = None, extras: list[list[np.ndarray]] | None = None,
                   evidence: list[np.ndarray] | None = None) -> KPCNNBatch:
    """The batch of several merged clouds straight from their parts' pyramids (``clouds[b][part][level]``):
    equal to ``collate([prepare_merged(parts, part_tags, config) for parts in clouds])``, with one neighbour index
    and one search per level for the whole batch instead of one per cloud.

    For the search only, every cloud is moved along x to its own stretch of space, farther from the others than
    any radius, so no list reaches into another cloud; the network gets the points where they are.
    ``extras[b][part]``: that part's first-level further input features (fit_features), or None; ``evidence[b]``:
    the cloud's evidence scalars, or None.
    """
    num_levels = config.num_levels
    unions = [[np.concatenate([parts[i][level] for i in range(len(parts))]) for level in range(num_levels)]
              for parts in clouds]
    sizes = [[len(union[level]) for level in range(num_levels)] for union in unions]
    starts = [float(union[0][:, 0].min()) if len(union[0]) else 0.0 for union in unions]
    widths = [float(np.ptp(union[0][:, 0])) if len(union[0]) else 0.0 for union in unions]
    spacing = max(widths) + 4.0 * config.radius_m(num_levels - 1) + 1.0
    shifts = [spacing * b - start for b, start in enumerate(starts)]
    stacked = [np.concatenate([union[level] for union in unions]) for level in range(num_levels)]
    moved = [points + np.column_stack([np.repeat(shifts, [size[level] for size in sizes]), np.zeros((len(points), 2))])
             for level, points in enumerate(stacked)]
    points, neighbours, pools, lengths = [], [], [], []
    for level in range(num_levels):
        cap, index = config.neighbour_caps[level], ops.NeighbourIndex(moved[level], config.radius_m(level))
        shadow = len(stacked[level])
        as_batch = lambda lists: torch.from_numpy(np.where(lists == ops.MISSING, shadow, lists))  # noqa: E731
        points.append(torch.from_numpy(stacked[level].astype(np.float32)))
        lengths.append(torch.tensor([size[level] for size in sizes], dtype=torch.int64))
        neighbours.append(as_batch(ops.trim_missing_columns(index.query_indices(moved[level], cap))))
        if level + 1 < num_levels:
            pools.append(as_batch(ops.trim_missing_columns(index.query_indices(moved[level + 1], cap))))
    tags = torch.from_numpy(np.concatenate([np.concatenate([np.full(len(parts[i][0]), tag, np.float32)
                                                            for i, tag in enumerate(part_tags)])
                                            for parts in clouds]))
    labels = torch.tensor(labels if labels is not None else [-1] * len(clouds), dtype=torch.int64)
    extra = None if extras is None else np.concatenate([np.concatenate(parts) for parts in extras])
    return KPCNNBatch(points, neighbours, pools, lengths, input_features(tags, extra), labels,
                      stack_evidence(evidence))


# ---------------------------------------------------------------------------------------------------------------
# The network


class KPCNN(nn.Module):
    """KPConv classifier of merged clouds; forward gives (B, num_classes) logits."""

    def __init__(self, config: KPCNNConfig):
        super().__init__()
        self.config = config
        sigma = lambda level: config.kernel_extent_cells * config.cell_m(level)  # noqa: E731
        momentum = config.bn_momentum
        self.simple = SimpleBlock(config.in_features, config.widths[0], config.radius_m(0), sigma(0), momentum)
        self.first = ResnetBottleneckBlock(config.widths[0] // 2, config.widths[0], config.radius_m(0), sigma(0),
                                           strided=False, bn_momentum=momentum)
        self.levels = nn.ModuleList()
        for level in range(1, config.num_levels):
            # the strided block convolves with the finer level's kernel (radius, extent), as KPConv does
            blocks = [ResnetBottleneckBlock(config.widths[level - 1], config.widths[level],
                                            config.radius_m(level - 1), sigma(level - 1), strided=True,
                                            bn_momentum=momentum)]
            blocks += [ResnetBottleneckBlock(config.widths[level], config.widths[level], config.radius_m(level),
                                             sigma(level), strided=False, bn_momentum=momentum)
                       for _ in range(config.blocks_per_level)]
            self.levels.append(nn.ModuleList(blocks))
        self.head = nn.Sequential(UnaryBlock(config.widths[-1] + config.context_features, config.head_width,
                                             batch_norm=False),
                                  nn.Linear(config.head_width, config.num_classes))

    def forward(self, batch: KPCNNBatch, context: torch.Tensor | None = None) -> torch.Tensor:
        """(B, num_classes) logits; ``context`` (B, context_features) joins the global feature before the head."""
        points, neighbours, pools = batch.points, batch.neighbours, batch.pools
        # one influence tensor per neighbour structure, shared by every convolution that uses it
        influence = self.first.conv.influence(points[0], points[0], neighbours[0])
        features = self.simple(influence, batch.features)
        features = self.first(influence, neighbours[0], features)
        for level, blocks in enumerate(self.levels, start=1):
            influence = blocks[0].conv.influence(points[level], points[level - 1], pools[level - 1])
            features = blocks[0](influence, pools[level - 1], features)
            if len(blocks) > 1:
                influence = blocks[1].conv.influence(points[level], points[level], neighbours[level])
            for block in blocks[1:]:
                features = block(influence, neighbours[level], features)
        pooled = global_average(features, batch.lengths[-1])
        if self.config.context_features:
            if context is None or context.shape != (pooled.shape[0], self.config.context_features):
                raise ValueError(f"the network takes {self.config.context_features} context features per cloud")
            pooled = torch.cat([pooled, context], dim=1)
        return self.head(pooled)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["KPCNNConfig", "KPCNN", "KPCNNBatch", "PreparedCloud", "cloud_pyramid", "prepare_merged",
           "prepare_tagged", "budgeted_pyramids", "budgeted_parts", "grid_frame", "collate", "collate_merged",
           "count_parameters", "stack_evidence"]
