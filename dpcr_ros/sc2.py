"""SC2-PCR (Chen et al., CVPR 2022): putative correspondences -> ALL rigid hypotheses, ranked by inlier count.

Implements docs/METHOD.md section 2 in PyTorch (CPU by default, ``device="cuda"`` when asked):

1. pairwise length consistency d_ij = | ||p_i - p_j|| - ||q_i - q_j|| | of every two correspondences; soft
   S_ij = max(0, 1 - d_ij^2 / d_thr^2), hard C_ij = [d_ij < d_thr], tight C'_ij = [d_ij < d_thr / 2];
2. seed scores: the leading eigenvector of S (power iteration);
3. seeds: non-maximum suppression among correspondences whose SOURCE points lie within ``nms_radius``; local maxima
   first, by score, then (to fill the quota, as the public implementation does) the other correspondences by score,
   ``seed_ratio`` of all correspondences in total;
4. second-order compatibility of each seed row: SC2_sj = C_sj * #{k : C'_sk and C'_kj};
5. per seed, its k1 most SC2-compatible correspondences, pruned to k2 by the same SC2 measure computed inside that
   set; weights: leading eigenvector of the local soft matrix with a zero diagonal, normalised to sum 1;
6. weighted Kabsch (SVD, reflection fixed) -> one hypothesis per seed;
7. optional refinement of the best ``max_refined`` hypotheses: inliers -> weighted Kabsch with weights
   1 / (1 + (d / tau)^2), tau = inlier_threshold, until the inlier set stops changing (at most
   ``max_refine_iterations``);
8. inlier count (residual < inlier_threshold) of every hypothesis; the whole list is returned sorted by it, because
   Decision PCR verifies hypotheses further down the list too (paper Sec. 3, Alg. 1).

Degenerate input: fewer than 3 correspondences, or correspondences whose source or target points are collinear (or
all equal), raise DegenerateCorrespondencesError before any matrix is built. A seed whose weighted local consensus
set is itself collinear yields no hypothesis (its rotation about the line is undetermined); if that happens to every
seed (a handful of mutually incompatible correspondences), DegenerateCorrespondencesError is raised, so a returned
HypothesisSet is never empty.

Measured (benchmarks/bench_registration.py, 2 shared CPU cores): on the four real pairs of ../shared/data the first
hypothesis is correct on all four (redkitchen_1_to_0: RE 0.40 deg, TE 1.3 cm; kitti_like: 0.02 deg, 1.0 cm), with
the same hypothesis counts as the public implementation (20 % of M before merging) but about twice as many correct
ones (redkitchen_1_to_0: 960 of 1028 against 480 of 1026), because the seed quota is filled with the best-scored
non-maxima rather than in arbitrary order.

Memory: the M x M soft matrix is float32 (M = 8000: 256 MB) plus two M x M boolean masks (64 MB each); every other
large product is computed in row / column chunks. ``SC2Config.max_matrix_bytes`` bounds this before allocating.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dpcr_ros.errors import DegenerateCorrespondencesError, DpcrError
from dpcr_ros.features import Correspondences

# Second singular value of a centred point set, relative to the first, below which the set counts as collinear:
# a perpendicular spread under 0.1 % of the extent leaves the rotation about the line to noise.
_COLLINEAR_TOLERANCE = 1e-3
# Elements per chunk for the chunked M x M / K x M computations (float32: 16 MB per temporary).
_CHUNK_ELEMENTS = 4_000_000


@dataclass(frozen=True)
class SC2Config:
    """SC2-PCR parameters; distances in metres. Defaults: the indoor (3DMatch) preset.

    inlier_threshold: residual below which a correspondence is an inlier of a hypothesis (counting and refinement).
    d_thr: length-consistency threshold of the compatibility matrices.
    nms_radius: source-point radius of the seed non-maximum suppression.
    power_iterations: power-iteration steps for the global seed scores (10 indoor, 20 outdoor).
    seed_ratio: fraction of the correspondences that become seeds (one hypothesis each).
    k1, k2: sizes of the first and second consensus sets around a seed.
    refine: refine every hypothesis on its inliers (docs/METHOD.md section 2, "optional refinement").
    max_refine_iterations: cap on refinement iterations.
    max_refined: how many hypotheses (the best by their first inlier count) are refined; the rest stay as Kabsch
        gave them. Refinement turns near-correct hypotheses into accurate ones and leaves wrong ones wrong.
    merge_duplicates: drop a hypothesis whose 4 x 4 entries all lie within ``duplicate_tolerance`` (rotation entries;
        metres for the translation; 1e-3 is ~0.06 deg / 1 mm) of a better-ranked one with the same inlier count.
        Refinement makes many such near-copies: seeds on one surface converge on the same inlier set.
    max_matrix_bytes: refuse correspondence sets whose M x M matrices would need more memory than this.
    """

    inlier_threshold: float = 0.10
    d_thr: float = 0.10
    nms_radius: float = 0.10
    power_iterations: int = 10
    seed_ratio: float = 0.2
    k1: int = 30
    k2: int = 20
    refine: bool = True
    max_refine_iterations: int = 20
    max_refined: int = 100
    merge_duplicates: bool = True
    duplicate_tolerance: float = 1e-3
    max_matrix_bytes: int = 4 * 1024 ** 3

    def __post_init__(self) -> None:
        for name in ("inlier_threshold", "d_thr", "nms_radius"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SC2Config.{name} must be a finite distance > 0 m, got {value}")
        if not 0.0 < self.seed_ratio <= 1.0:
            raise ValueError(f"SC2Config.seed_ratio must be in (0, 1], got {self.seed_ratio}")
        if self.k1 < 3 or self.k2 < 3 or self.k2 > self.k1:
            raise ValueError(f"SC2Config needs 3 <= k2 <= k1, got k1={self.k1}, k2={self.k2}")
        if self.power_iterations < 1 or self.max_refine_iterations < 0:
            raise ValueError("SC2Config.power_iterations must be >= 1 and max_refine_iterations >= 0")

    @classmethod
    def indoor(cls) -> "SC2Config":
        """3DMatch preset: 10 cm inlier threshold, d_thr and NMS radius; 10 power iterations."""
        return cls(inlier_threshold=0.10, d_thr=0.10, nms_radius=0.10, power_iterations=10)

    @classmethod
    def outdoor(cls) -> "SC2Config":
        """KITTI preset: 60 cm inlier threshold, d_thr and NMS radius; 20 power iterations."""
        return cls(inlier_threshold=0.60, d_thr=0.60, nms_radius=0.60, power_iterations=20)


@dataclass
class HypothesisSet:
    """Hypotheses (K, 4, 4) float64 mapping source into target, sorted by inlier count (K,) int64, descending."""

    hypotheses: np.ndarray
    inlier_counts: np.ndarray

    def __len__(self) -> int:
        return int(self.hypotheses.shape[0])

    def top(self, m: int) -> "HypothesisSet":
        """The first ``m`` hypotheses (all of them when there are fewer)."""
        if m < 0:
            raise ValueError(f"m must be >= 0, got {m}")
        return HypothesisSet(self.hypotheses[:m].copy(), self.inlier_counts[:m].copy())


def generate_hypotheses(correspondences: Correspondences, config: SC2Config | None = None,
                        device: str | torch.device = "cpu") -> HypothesisSet:
    """Run SC2-PCR on ``correspondences`` and return every hypothesis, best inlier count first.

    Raises DegenerateCorrespondencesError for fewer than 3 correspondences, non-finite points, or collinear point
    sets, and DpcrError when the M x M matrices would exceed ``config.max_matrix_bytes``.
    """
    config = SC2Config() if config is None else config
    source_points, target_points = _validated_points(correspondences)
    count = source_points.shape[0]
    seed_count = max(1, int(count * config.seed_ratio))
    # S (float32) + two boolean masks, plus the K x M second-order rows (float32 copy and counts).
    needed = count * count * (4 + 1 + 1) + seed_count * count * (4 + 4)
    if needed > config.max_matrix_bytes:
        raise DpcrError(f"{count} correspondences need about {needed / 1024 ** 3:.1f} GiB for SC2's matrices, more "
                        f"than SC2Config.max_matrix_bytes = {config.max_matrix_bytes / 1024 ** 3:.1f} GiB; "
                        f"cap them (FeatureConfig.max_correspondences)")
    device = torch.device(device)
    # Centre each side: float32 distances of 100 m-scale coordinates would otherwise lose millimetres.
    source_mean, target_mean = source_points.mean(0), target_points.mean(0)
    source = torch.as_tensor(source_points - source_mean, dtype=torch.float32, device=device)
    target = torch.as_tensor(target_points - target_mean, dtype=torch.float32, device=device)

    with torch.no_grad():
        soft, tight, near = _compatibility(source, target, config)
        scores = _leading_eigenvector(soft, config.power_iterations)
        seeds = _select_seeds(scores, near, seed_count)
        del near
        second_order = _second_order_rows(soft[seeds] > 0, tight, seeds)
        del soft, tight
        members, weights = _consensus_sets(second_order, seeds, source, target, config)
        del second_order
        # Kabsch and refinement in float64 on the centred coordinates; undone below.
        source64 = torch.as_tensor(source_points - source_mean, dtype=torch.float64, device=device)
        target64 = torch.as_tensor(target_points - target_mean, dtype=torch.float64, device=device)
        transforms, valid = _weighted_kabsch(source64[members], target64[members], weights.double())
        transforms, seeds = transforms[valid], seeds[valid]
        if transforms.shape[0] == 0:
            raise DegenerateCorrespondencesError(
                f"none of the {len(valid)} SC2 seeds has a consensus set that fixes a rigid transform (its weight "
                f"sits on collinear correspondences, or on fewer than 3): the {count} correspondences hold no "
                f"consistent rigid motion")
        inlier_counts = _inlier_counts(transforms, source, target, config.inlier_threshold)
        if config.refine and config.max_refine_iterations > 0 and config.max_refined > 0:
            # Refine the best max_refined only: Algorithm 1 looks at the first m (100) anyway, and refining all
            # K = M / 5 hypotheses would cost more than the rest of SC2 together.
            best = torch.argsort(inlier_counts, descending=True, stable=True)[:config.max_refined]
            transforms[best] = _refine(transforms[best], source64, target64, config)
            inlier_counts[best] = _inlier_counts(transforms[best], source, target, config.inlier_threshold)

    # A transform of the centred clouds, q - mu_q = R (p - mu_p) + t_c, is q = R p + (t_c + mu_q - R mu_p).
    hypotheses = transforms.cpu().numpy()
    hypotheses[:, :3, 3] += target_mean - hypotheses[:, :3, :3] @ source_mean
    inlier_counts = inlier_counts.cpu().numpy().astype(np.int64)
    # Stable sort: among equal inlier counts the better seed (earlier in seed order) stays first.
    order = np.argsort(-inlier_counts, kind="stable")
    hypotheses, inlier_counts = hypotheses[order], inlier_counts[order]
    if config.merge_duplicates:
        keep = _distinct(hypotheses, inlier_counts, config.duplicate_tolerance)
        hypotheses, inlier_counts = hypotheses[keep], inlier_counts[keep]
    return HypothesisSet(np.ascontiguousarray(hypotheses), inlier_counts)


def _distinct(hypotheses: np.ndarray, inlier_counts: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices (ascending) of the hypotheses that differ from every earlier kept one by more than ``tolerance`` in
    some matrix entry. Only hypotheses with equal inlier counts are compared: near-copies come from seeds whose
    consensus sets (or refinements) agree, and those have the same count. Memory O(K), time O(K^2) at worst."""
    flat = hypotheses.reshape(len(hypotheses), 16)
    keep = np.zeros(len(hypotheses), dtype=bool)
    for count in np.unique(inlier_counts):
        kept: list[int] = []
        for index in np.flatnonzero(inlier_counts == count):
            if kept and np.any(np.abs(flat[kept] - flat[index]).max(axis=1) <= tolerance):
                continue
            kept.append(int(index))
        keep[kept] = True
    return np.flatnonzero(keep)


def _validated_points(correspondences: Correspondences) -> tuple[np.ndarray, np.ndarray]:
    """(source, target) matched points as float64 M x 3, or DegenerateCorrespondencesError saying what is wrong."""
    source = np.asarray(correspondences.source_points, dtype=np.float64)
    target = np.asarray(correspondences.target_points, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape:
        raise DegenerateCorrespondencesError(
            f"correspondences need two M x 3 point arrays of equal shape, got {source.shape} and {target.shape}")
    if source.shape[0] < 3:
        raise DegenerateCorrespondencesError(
            f"{source.shape[0]} correspondences: at least 3 are needed to fix a rigid transform")
    if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
        raise DegenerateCorrespondencesError("correspondences hold NaN or Inf coordinates")
    for name, points in (("source", source), ("target", target)):
        singular = np.linalg.svd(points - points.mean(0), compute_uv=False)
        if singular[0] <= 1e-12 or singular[1] <= _COLLINEAR_TOLERANCE * singular[0]:
            raise DegenerateCorrespondencesError(
                f"the {name} points of the {source.shape[0]} correspondences are collinear or coincide: "
                f"their rotation about that line is undetermined")
    return source, target


def _row_chunk(count: int, columns: int) -> int:
    return max(1, min(count, _CHUNK_ELEMENTS // max(columns, 1)))


def _compatibility(source: torch.Tensor, target: torch.Tensor,
                   config: SC2Config) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft matrix S (float32), tight mask C' (bool) and source-neighbour mask (bool), all M x M, by row chunks.

    The hard mask C is S > 0 (d < d_thr exactly), so it is not stored separately.
    """
    count = source.shape[0]
    soft = torch.empty((count, count), dtype=torch.float32, device=source.device)
    tight = torch.empty((count, count), dtype=torch.bool, device=source.device)
    near = torch.empty((count, count), dtype=torch.bool, device=source.device)
    step = _row_chunk(count, count)
    for start in range(0, count, step):
        stop = min(count, start + step)
        # Direct differences, not the |a|^2 + |b|^2 - 2ab shortcut: that one loses millimetres in float32.
        source_lengths = torch.cdist(source[start:stop], source, compute_mode="donot_use_mm_for_euclid_dist")
        target_lengths = torch.cdist(target[start:stop], target, compute_mode="donot_use_mm_for_euclid_dist")
        near[start:stop] = source_lengths < config.nms_radius
        consistency = (source_lengths - target_lengths).abs_()
        tight[start:stop] = consistency < config.d_thr / 2.0
        soft[start:stop] = torch.clamp_(1.0 - consistency.square_() / config.d_thr ** 2, min=0.0)
    return soft, tight, near


def _leading_eigenvector(matrix: torch.Tensor, iterations: int) -> torch.Tensor:
    """Leading eigenvector of a non-negative symmetric matrix (or batch) by power iteration from all-ones.

    A zero matrix (nothing compatible) gives uniform values instead of NaN.
    """
    vector = torch.ones(matrix.shape[:-1], dtype=matrix.dtype, device=matrix.device)
    for _ in range(iterations):
        product = (matrix @ vector.unsqueeze(-1)).squeeze(-1)
        norm = product.norm(dim=-1, keepdim=True)
        vector = torch.where(norm > 1e-12, product / norm.clamp_min(1e-12), vector)
    return vector


def _select_seeds(scores: torch.Tensor, near: torch.Tensor, seed_count: int) -> torch.Tensor:
    """Seed indices: NMS local maxima of ``scores`` among source neighbours first, then the rest, by score."""
    count = scores.shape[0]
    local_max = torch.empty(count, dtype=torch.bool, device=scores.device)
    step = _row_chunk(count, count)
    for start in range(0, count, step):
        stop = min(count, start + step)
        neighbour_scores = torch.where(near[start:stop], scores.unsqueeze(0), torch.full_like(scores, -1.0))
        local_max[start:stop] = scores[start:stop] >= neighbour_scores.max(dim=1).values
    # Rank key: local maxima above every non-maximum (scores are in [0, 1] up to rounding), each group by score.
    key = scores.double() + local_max.double() * 2.0
    order = torch.argsort(key, descending=True, stable=True)
    return order[:seed_count]


def _second_order_rows(seed_hard: torch.Tensor, tight: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """SC2_sj = C_sj * #{k : C'_sk and C'_kj} for the seed rows s (K x M float32).

    The count is the K x M x M product C'[seeds] @ C', the most expensive step of SC2, done in float32 by column
    chunks (exact: integer sums < 2^24). torch's int8 product (torch._int_mm) was tried and dropped: on the
    project's CPUs (no int8 matrix units) it took 144 s for 1,028 x 5,140 x 5,140, float32 0.6 s.
    """
    seed_tight = tight[seeds].float()
    counts = torch.empty(seed_hard.shape, dtype=torch.float32, device=tight.device)
    count = tight.shape[0]
    step = _row_chunk(count, count)
    for start in range(0, count, step):
        stop = min(count, start + step)
        counts[:, start:stop] = seed_tight @ tight[:, start:stop].float()
    return counts.mul_(seed_hard)


def _pairwise_consistency(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """d_ij for batches of point sets (..., n, 3) -> (..., n, n)."""
    source_lengths = (source.unsqueeze(-2) - source.unsqueeze(-3)).norm(dim=-1)
    target_lengths = (target.unsqueeze(-2) - target.unsqueeze(-3)).norm(dim=-1)
    return (source_lengths - target_lengths).abs()


def _top_with_seed_first(values: torch.Tensor, seed_column: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest values per row, with the seed's own column forced first."""
    values = values.clone()
    values.scatter_(1, seed_column.unsqueeze(1), float("inf"))
    return torch.topk(values, k, dim=1).indices


def _consensus_sets(second_order: torch.Tensor, seeds: torch.Tensor, source: torch.Tensor, target: torch.Tensor,
                    config: SC2Config) -> tuple[torch.Tensor, torch.Tensor]:
    """Per seed: the k2 member correspondences (K x k2 indices) and their normalised eigenvector weights."""
    count = source.shape[0]
    k1 = min(config.k1, count)
    k2 = min(config.k2, k1)
    # Stage 1: the k1 most SC2-compatible correspondences of each seed (the seed itself first).
    candidates = _top_with_seed_first(second_order, seeds, k1)
    # Stage 2: SC2 ranking of the seed's row computed inside the k1 set (docs/METHOD.md section 2).
    consistency = _pairwise_consistency(source[candidates], target[candidates])  # K x k1 x k1
    hard = (consistency < config.d_thr).float()
    tight = (consistency < config.d_thr / 2.0).float()
    local_rank = (tight[:, :1, :] @ tight).squeeze(1) * hard[:, 0, :]  # row of the seed (position 0)
    positions = _top_with_seed_first(local_rank, torch.zeros_like(seeds), k2)
    members = torch.gather(candidates, 1, positions)
    # Weights: leading eigenvector of the local soft matrix with a zero diagonal, normalised to sum 1.
    consistency = _pairwise_consistency(source[members], target[members])  # K x k2 x k2
    soft = torch.clamp(1.0 - consistency.square() / config.d_thr ** 2, min=0.0)
    soft.diagonal(dim1=-2, dim2=-1).zero_()
    weights = _leading_eigenvector(soft, 20)
    weights = weights / weights.sum(dim=1, keepdim=True).clamp_min(1e-12)
    return members, weights


def _moments(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Weighted moments of batched point sets (B, n, 3) with weights (B, n): sum w, sum w p, sum w q,
    sum w p q^T, sum w p p^T."""
    weighted_source = weights.unsqueeze(-1) * source
    return (weights.sum(dim=1), weighted_source.sum(dim=1), (weights.unsqueeze(-1) * target).sum(dim=1),
            weighted_source.transpose(1, 2) @ target, weighted_source.transpose(1, 2) @ source)


def _kabsch_from_moments(weight_sum: torch.Tensor, source_sum: torch.Tensor, target_sum: torch.Tensor,
                         cross: torch.Tensor, scatter: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid transforms (B, 4, 4) minimising sum w ||R p + t - q||^2, from the weighted moments (_moments).

    Also returns a (B,) mask, False where the weighted source points are collinear (rotation about that line
    undetermined) or carry no weight.
    """
    total = weight_sum.clamp_min(1e-300).view(-1, 1)
    source_centre = source_sum / total
    target_centre = target_sum / total
    covariance = cross / total.unsqueeze(-1) - source_centre.unsqueeze(-1) * target_centre.unsqueeze(-2)
    source_scatter = scatter / total.unsqueeze(-1) - source_centre.unsqueeze(-1) * source_centre.unsqueeze(-2)
    u, _, vh = torch.linalg.svd(covariance)
    # R = V diag(1, 1, det(V U^T)) U^T: the sign fix turns a reflection into the nearest rotation.
    v = vh.transpose(1, 2)
    sign = torch.sign(torch.linalg.det(v @ u.transpose(1, 2)))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    fix = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], dim=1))
    rotation = v @ fix @ u.transpose(1, 2)
    translation = target_centre - (rotation @ source_centre.unsqueeze(-1)).squeeze(-1)
    transforms = torch.eye(4, dtype=rotation.dtype, device=rotation.device).repeat(rotation.shape[0], 1, 1)
    transforms[:, :3, :3] = rotation
    transforms[:, :3, 3] = translation
    # Weighted singular values of the centred source set, descending; collinear when the second one vanishes.
    spread = torch.linalg.eigvalsh(source_scatter).flip(-1).clamp_min(0.0).sqrt()
    valid = (weight_sum > 0) & (spread[:, 0] > 1e-9) & (spread[:, 1] > _COLLINEAR_TOLERANCE * spread[:, 0])
    valid &= torch.isfinite(transforms).all(dim=2).all(dim=1)
    return transforms, valid


def _weighted_kabsch(source: torch.Tensor, target: torch.Tensor,
                     weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted Kabsch over batches of point sets (B, n, 3); see _kabsch_from_moments."""
    return _kabsch_from_moments(*_moments(source, target, weights))


def _squared_residuals(transforms: torch.Tensor, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """||R p_i + t - q_i||^2 for every hypothesis and correspondence: (B, M), in the dtype of ``source``.

    Squared, because both the inlier test and the refinement weights need only d^2 (no square root)."""
    transforms = transforms.to(source.dtype)
    # One (M x 3) @ (3 x 3B) product instead of B small batched ones.
    rotations = transforms[:, :3, :3].transpose(1, 2).permute(1, 0, 2).reshape(3, -1)
    moved = (source @ rotations).view(source.shape[0], -1, 3) + transforms[:, :3, 3].unsqueeze(0)
    return (moved - target.unsqueeze(1)).square_().sum(dim=-1).transpose(0, 1)


def _inlier_counts(transforms: torch.Tensor, source: torch.Tensor, target: torch.Tensor,
                   threshold: float) -> torch.Tensor:
    """Number of correspondences with residual < ``threshold`` metres under each hypothesis: (B,) int64."""
    counts = torch.empty(transforms.shape[0], dtype=torch.int64, device=transforms.device)
    step = _row_chunk(transforms.shape[0], source.shape[0] * 3)
    for start in range(0, transforms.shape[0], step):
        stop = min(transforms.shape[0], start + step)
        squared = _squared_residuals(transforms[start:stop], source, target)
        counts[start:stop] = (squared < threshold ** 2).sum(dim=1)
    return counts


def _refine(transforms: torch.Tensor, source: torch.Tensor, target: torch.Tensor, config: SC2Config) -> torch.Tensor:
    """Iteratively reweighted Kabsch of every hypothesis on its inliers, weights 1 / (1 + (d / tau)^2) with tau =
    inlier_threshold (docs/METHOD.md section 2), until its inlier set stops changing. A hypothesis whose inliers
    become fewer than 3 or collinear keeps its last good transform.

    ``source`` / ``target`` are float64 (M, 3); residuals are evaluated in float32 (centred coordinates: sub-micron
    error), the moments in float64.
    """
    tau = config.inlier_threshold
    source32, target32 = source.float(), target.float()
    # Per point: [1, p, q, p q^T, p p^T] flattened, so the moments of B weight vectors are one (B x M) @ (M x 25).
    per_point = torch.cat([torch.ones_like(source[:, :1]), source, target,
                           (source.unsqueeze(-1) * target.unsqueeze(-2)).reshape(-1, 9),
                           (source.unsqueeze(-1) * source.unsqueeze(-2)).reshape(-1, 9)], dim=1)
    refined = transforms.clone()
    step = _row_chunk(transforms.shape[0], source.shape[0] * 3)
    for start in range(0, transforms.shape[0], step):
        stop = min(transforms.shape[0], start + step)
        current = refined[start:stop]
        index = torch.arange(current.shape[0], device=current.device)
        previous_inliers = None
        for _ in range(config.max_refine_iterations):
            squared = _squared_residuals(current[index], source32, target32)
            inliers = squared < tau ** 2
            if previous_inliers is not None:
                changed = (inliers != previous_inliers).any(dim=1)
                index, squared, inliers = index[changed], squared[changed], inliers[changed]
                if index.numel() == 0:
                    break
            # weights 1 / (1 + (d / tau)^2) on inliers, 0 elsewhere
            weights = torch.where(inliers, 1.0 / (1.0 + squared / tau ** 2), 0.0)
            moments = weights.double() @ per_point
            candidate, valid = _kabsch_from_moments(
                moments[:, 0], moments[:, 1:4], moments[:, 4:7], moments[:, 7:16].view(-1, 3, 3),
                moments[:, 16:25].view(-1, 3, 3))
            valid &= inliers.sum(dim=1) >= 3
            current[index[valid]] = candidate[valid]
            # Hypotheses that could not be refined stop here with their last good transform.
            index, inliers = index[valid], inliers[valid]
            previous_inliers = inliers
            if index.numel() == 0:
                break
        refined[start:stop] = current
    return refined
