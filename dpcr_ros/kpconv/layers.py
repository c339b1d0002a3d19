"""KPConv layers in pure PyTorch (Thomas et al., ICCV 2019; docs/METHOD.md section 4): rigid kernel point convolution,
unary / simple / resnetb / resnetb_strided blocks, max pooling and the global average per cloud.

A layer sees its points only through index arrays made by ops.py: ``neighbours`` (M, H) rows into the support points,
where the shadow index ``len(supports)`` means "no neighbour". The shadow point sits far away (influence 0) and
carries a zero feature, so padding never changes a result and the output of a query does not depend on the order of
its neighbours or of the points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

NUM_KERNEL_POINTS = 15
#: the shadow point of KPConv: far enough that its influence on every kernel point is zero
_SHADOW_COORDINATE = 1.0e6
_LEAKY_SLOPE = 0.1  # KPConv's leaky ReLU slope


def kernel_points(radius: float) -> np.ndarray:
    """The 15 rigid kernel points (float32 (15, 3), metres) of a KPConv of conv radius ``radius``.

    Our own fixed, deterministic arrangement (no optimisation, no seed): one point at the centre and 14 on a shell of
    radius 0.64 * ``radius`` along the 14 vertex directions of a rhombic dodecahedron, i.e. the 6 axis directions
    (+-1, 0, 0)... and the 8 cube diagonals (+-1, +-1, +-1) / sqrt(3). Neighbouring shell directions are 54.7 or
    70.5 degrees apart, so with the influence radius of 1.2 cells (conv radius 2.5 cells) the shell covers the ball
    nearly evenly; the centre point covers the query's own surface patch. The arrangement is symmetric under the
    cube's rotations, which keeps the kernel from preferring one half-space.
    """
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    diagonals = np.array([[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)], dtype=np.float64)
    diagonals /= math.sqrt(3.0)
    shell = np.concatenate([axes, diagonals]) * 0.64 * radius
    return np.concatenate([np.zeros((1, 3)), shell]).astype(np.float32)


#: queries per chunk of the influence / convolution work. Queries are sorted by how many neighbours they have, so
#: each chunk is only as wide as its own longest list (padding to the level's cap would compute ~1.5x the entries),
#: and a chunk's (m, K, H) temporaries stay in cache instead of streaming tens of MB per batch through memory.
CHUNK_ROWS = 512


@dataclass
class Neighbourhood:
    """One level's neighbour structure as the convolutions use it, computed once and shared by the level's convs.

    The queries are walked in chunks, sorted by list length; per chunk,
    ``influence`` (m, K, h): linear influence max(0, 1 - ||y_h - x - k_k|| / sigma) of neighbour h on kernel point
    k of query m, zero for shadow neighbours, h the chunk's longest list; ``rows`` (m * h,): the support row of
    every neighbour, with the shadow replaced by row 0 (its influence is zero, so the features need no padding row).
    ``inverse`` puts the chunks' concatenated outputs back in query order.
    """

    influence: list[torch.Tensor]
    rows: list[torch.Tensor]
    inverse: torch.Tensor


def kernel_influence(queries: torch.Tensor, supports: torch.Tensor, neighbours: torch.Tensor,
                     kernel: torch.Tensor, sigma: float, chunk_rows: int = CHUNK_ROWS) -> Neighbourhood:
    """The Neighbourhood of queries (M, 3) with neighbour lists (M, H) into supports (N, 3) (shadow index N), for
    a kernel (K, 3) of influence distance sigma. Pure geometry (no gradient).

    Dense per chunk on purpose: only ~7 % of the influence entries are nonzero, but on a CPU a gather + index_add
    over the nonzero entries measured 1.3-2.7x slower (forward + backward) than the dense batched matmul.
    ``chunk_rows`` <= 0 means one chunk (a GPU prefers few large kernels).
    """
    with torch.no_grad():
        count, width = neighbours.shape
        valid = neighbours < len(supports)
        # each list's extent: one past its last real neighbour (lists are filled from the left, shadow after)
        extent = (valid * torch.arange(1, width + 1, device=neighbours.device)).amax(dim=1) if count else \
            torch.zeros(0, dtype=torch.int64, device=neighbours.device)
        order = torch.argsort(extent, descending=True, stable=True)
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(count, device=order.device)
        shadow = torch.full((1, 3), _SHADOW_COORDINATE, dtype=supports.dtype, device=supports.device)
        padded = torch.cat([supports, shadow])
        # squared distances |o - k|^2 = |o|^2 - 2 o.k + |k|^2 as ONE matmul of augmented rows: [o, |o|^2, 1] per
        # neighbour offset o against [-2 k, 1, |k|^2] per kernel point k (no (m, h, K, 3) temporary, fewer passes)
        kernel_rows = torch.cat([-2.0 * kernel, torch.ones_like(kernel[:, :1]), (kernel * kernel).sum(-1)[:, None]],
                                dim=1)                                                          # (K, 5)
        step = count if chunk_rows <= 0 else chunk_rows
        extents = extent[order].tolist()
        influences, rows = [], []
        for start in range(0, count, max(step, 1)):
            members = order[start:start + step]
            chunk = neighbours.index_select(0, members)[:, :max(int(extents[start]), 1)]
            offsets = padded.index_select(0, chunk.reshape(-1)).reshape(*chunk.shape, 3)
            offsets -= queries.index_select(0, members)[:, None, :]                              # (m, h, 3)
            augmented = torch.cat([offsets, (offsets * offsets).sum(-1, keepdim=True),
                                   torch.ones_like(offsets[..., :1])], dim=-1)                   # (m, h, 5)
            squared = torch.matmul(kernel_rows, augmented.transpose(1, 2))                      # (m, K, h)
            # max(0, 1 - d / sigma), in place (clamp first: rounding can make a tiny squared distance negative)
            influences.append(squared.clamp_(min=0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_(min=0.0))
            rows.append(torch.where(chunk < len(supports), chunk, 0).reshape(-1))
        return Neighbourhood(influences, rows, inverse)


class KPConv(nn.Module):
    """Rigid kernel point convolution: linear influence max(0, 1 - d / sigma), sum over neighbours and kernel points.

    out(x) = sum_h sum_k max(0, 1 - ||y_h - x - k_k|| / sigma) * f(y_h) W_k,   for neighbours y_h of x within radius.
    The influence (kernel_influence) is computed by the caller, once per level and shared by the level's convs.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma = float(radius), float(sigma)
        self.register_buffer("kernel", torch.from_numpy(kernel_points(radius)), persistent=False)
        self.weights = nn.Parameter(torch.empty(NUM_KERNEL_POINTS, in_channels, out_channels))
        # Kaiming-uniform over the fan-in of all kernel points, as for an ordinary convolution
        nn.init.kaiming_uniform_(self.weights.view(NUM_KERNEL_POINTS * in_channels, out_channels).T, a=math.sqrt(5))

    def influence(self, queries: torch.Tensor, supports: torch.Tensor, neighbours: torch.Tensor) -> Neighbourhood:
        chunk_rows = CHUNK_ROWS if queries.device.type == "cpu" else 0
        return kernel_influence(queries, supports, neighbours, self.kernel, self.sigma, chunk_rows)

    def forward(self, neighbourhood: Neighbourhood, features: torch.Tensor) -> torch.Tensor:
        """features (N, C_in) of the supports -> (M, C_out) at the queries."""
        channels = features.shape[1]
        weights = self.weights.reshape(-1, self.out_channels)
        outputs = []
        for influence, rows in zip(neighbourhood.influence, neighbourhood.rows):
            # index_select rather than fancy indexing: its backward is an index_add, not a (slower) index_put
            gathered = features.index_select(0, rows).reshape(influence.shape[0], influence.shape[2], channels)
            # (m, K * C_in) @ (K * C_in, C_out) per chunk: only the narrow outputs are concatenated and reordered
            outputs.append((influence @ gathered).reshape(influence.shape[0], -1) @ weights)
        if not outputs:
            return features.new_zeros((0, self.out_channels))
        return torch.cat(outputs).index_select(0, neighbourhood.inverse)


#: elements (queries x neighbours x channels) gathered at a time by max_pool: about 1 MB, so each chunk's gather stays
#: in cache (one (M, H, C) gather of the first pooling measured 1.5-3x slower than chunks on 2 CPU cores)
POOL_CHUNK_ELEMENTS = 1 << 18


def max_pool(features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """Max of each query's neighbour features (M, C); shadow entries are ignored. Every pooling query has a real
    neighbour (the points of its own coarse cell lie within the pooling radius), so the -inf padding never wins."""
    padded = torch.cat([features, torch.full((1, features.shape[1]), -torch.inf, dtype=features.dtype,
                                             device=features.device)])
    count, width = neighbours.shape
    step = count if features.device.type != "cpu" else max(1, POOL_CHUNK_ELEMENTS // max(1, width * features.shape[1]))
    pooled = [padded.index_select(0, neighbours[start:start + step].reshape(-1))
              .reshape(-1, width, features.shape[1]).amax(dim=1) for start in range(0, count, step)]
    if not pooled:
        return features.new_zeros((0, features.shape[1]))
    return torch.cat(pooled) if len(pooled) > 1 else pooled[0]


def global_average(features: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mean feature of each cloud of a stacked batch: (N, C) with lengths (B,) -> (B, C)."""
    cloud_of_point = torch.repeat_interleave(torch.arange(len(lengths), device=features.device), lengths)
    sums = torch.zeros((len(lengths), features.shape[1]), dtype=features.dtype, device=features.device)
    sums.index_add_(0, cloud_of_point, features)
    return sums / lengths.clamp(min=1).to(features.dtype)[:, None]


class UnaryBlock(nn.Module):
    """Pointwise linear layer + batch norm + leaky ReLU (KPConv's 'unary')."""

    def __init__(self, in_channels: int, out_channels: int, batch_norm: bool = True, relu: bool = True,
                 bn_momentum: float = 0.05):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=not batch_norm)
        self.norm = nn.BatchNorm1d(out_channels, momentum=bn_momentum) if batch_norm else nn.Identity()
        self.relu = nn.LeakyReLU(_LEAKY_SLOPE) if relu else nn.Identity()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.relu(self.norm(self.linear(features)))


class SimpleBlock(nn.Module):
    """KPConv + batch norm + leaky ReLU; outputs half of ``out_channels`` (KPCNN's first block)."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, bn_momentum: float = 0.05):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels // 2, radius, sigma)
        self.norm = nn.BatchNorm1d(out_channels // 2, momentum=bn_momentum)
        self.relu = nn.LeakyReLU(_LEAKY_SLOPE)

    def forward(self, neighbourhood: Neighbourhood, features: torch.Tensor) -> torch.Tensor:
        return self.relu(self.norm(self.conv(neighbourhood, features)))


class ResnetBottleneckBlock(nn.Module):
    """KPConv's 'resnetb': unary down to C/4, KPConv, unary up to C, plus a shortcut; 'resnetb_strided' when
    ``strided``: the KPConv and a max-pooled shortcut go from a level's points to the next coarser level's."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, strided: bool,
                 bn_momentum: float = 0.05):
        super().__init__()
        middle = out_channels // 4
        self.strided = strided
        self.down = (UnaryBlock(in_channels, middle, bn_momentum=bn_momentum) if in_channels != middle
                     else nn.Identity())
        self.conv = KPConv(middle, middle, radius, sigma)
        self.norm = nn.BatchNorm1d(middle, momentum=bn_momentum)
        self.relu = nn.LeakyReLU(_LEAKY_SLOPE)
        self.up = UnaryBlock(middle, out_channels, relu=False, bn_momentum=bn_momentum)
        self.shortcut = (UnaryBlock(in_channels, out_channels, relu=False, bn_momentum=bn_momentum)
                         if in_channels != out_channels else nn.Identity())

    def forward(self, neighbourhood: Neighbourhood, neighbours: torch.Tensor, features: torch.Tensor
                ) -> torch.Tensor:
        """Non-strided: the level's own neighbourhood; strided: the coarser level's pooling neighbourhood into this
        level (``neighbours``, the raw lists with the shadow, serve the max-pooled shortcut)."""
        hidden = self.relu(self.norm(self.conv(neighbourhood, self.down(features))))
        hidden = self.up(hidden)
        shortcut = max_pool(features, neighbours) if self.strided else features
        return self.relu(hidden + self.shortcut(shortcut))
