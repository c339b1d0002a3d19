"""The Decision PCR dataset builder (paper Sec. 3.2, docs/METHOD.md section 5).

For every pair with more than ``min_overlap`` overlap: voxelise, FPFH correspondences (deliberately weak, to get
hard negatives), SC2-PCR hypotheses ranked by inlier count, labels by RE / TE against the ground truth, and a capped,
diverse choice of correct and wrong transforms, written as merged clouds {T P, Q} with per-point tags.

Definitions (all documented in the manifest's ``parameters``):

* correct: RE < ``re_threshold_deg`` and TE < ``te_threshold_m`` (15 deg / 30 cm indoor; KITTI 5 deg / 60 cm).
* overlap of a transform T: the fraction of voxelised source points within ``overlap_distance_m`` (1.5 voxels:
  7.5 cm indoor) of the voxelised target after T (data.overlap.overlap_ratio). The pair's own overlap under the
  ground truth is measured the same way and stored with every sample of the pair.
* a wrong transform has LARGE overlap when its overlap is at least ``large_overlap_fraction`` (0.5) of the pair's
  ground-truth overlap and at least ``large_overlap_min`` (0.05): it explains half as much as the truth does, so an
  overlap- or inlier-based rule is easily fooled by it; otherwise SMALL overlap.
* a wrong transform has SMALL error when RE <= ``small_error_factor`` (2) x the RE threshold and TE <= 2 x the TE
  threshold (a near miss: 15 - 30 deg or 30 - 60 cm indoor); otherwise LARGE error.

Per pair at most ``max_per_pair`` samples: ``correct_fraction`` of them correct (SC2's correct hypotheses, topped up
with ground-truth-jittered transforms when SC2 finds too few), the rest wrong, split evenly over the four kinds.
Within a kind, hypotheses are drawn favouring high inlier counts (those are what a verifier sees first and must
reject), skipping near duplicates; a kind SC2 did not produce passes its quota on to the others, and small-error
kinds may be topped up with near-miss perturbations of the ground truth (``near_miss_fill``). Optionally a share
of pairs that do not overlap at all (false loop closures, docs/METHOD.md section 1) contribute wrong samples only;
``non_overlap_share`` 1 makes every non-overlapping pair a false loop and uses no overlapping pair (a benchmark of
self-similar false loops, ``simulate --fragments-per-scene 0 --self-similar-loops K``).

The label boundary (``boundary_share``, default 0: off): a share of each overlapping pair's samples are
perturbations of the ground truth on both sides of the thresholds, half of them just inside (correct: RE in
[``boundary_re_from`` x, 1) x the RE threshold and / or TE in [``boundary_te_from`` x, 1) x the TE threshold;
5 - 15 deg / 15 - 30 cm indoor) and half just outside (wrong: RE in (1, ``small_error_factor``] x the threshold
and / or TE likewise, 15 - 30 deg / 30 - 60 cm, the other error anywhere under its threshold). The near misses a
real scan's verifier accepts most often are of this kind (median 12 deg / 40 cm). They are drawn after every other
sample of the pair, so a build without them is the build of earlier versions.
``high_overlap_ratio`` optionally thins out pairs of overlap >= 0.3 to that many per pair of 0.1 - 0.3 (3DMatch /
3DLoMatch are about 1 : 1; a simulated scene yields mostly high-overlap pairs).

One shard per pair (``shard_PPPPPP.npz``, shards.write_shard, atomic) with a JSON sidecar of per-sample details;
a pair is done when its sidecar exists, so a build resumes where it stopped, and every pair draws from its own
generator seeded by (seed, pair index): an interrupted and restarted build equals an uninterrupted one, whatever
the number of workers or ``--shard k/n`` machines. ``manifest.json`` is assembled from the sidecars present.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros import files
from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.data.overlap import overlap_ratio, overlap_ratios
from dpcr_ros.data.shards import KIND_NAMES, MergedCloud, write_manifest, write_shard
from dpcr_ros.errors import DegenerateCorrespondencesError, DpcrError
from dpcr_ros.geometry import perturb_transform, transform_errors, transform_points

CORRECT = 0
WRONG_LARGE_OVERLAP_LARGE_ERROR = 1
WRONG_LARGE_OVERLAP_SMALL_ERROR = 2
WRONG_SMALL_OVERLAP_LARGE_ERROR = 3
WRONG_SMALL_OVERLAP_SMALL_ERROR = 4
_WRONG_KINDS = (1, 2, 3, 4)

# where a sample's transform came from (sidecars and manifest)
ORIGINS = ("sc2", "gt_jitter", "near_miss", "false_loop_sc2", "boundary")


@dataclass(frozen=True)
class BuilderConfig:
    """Every parameter of a build; distances in metres, angles in degrees. Defaults: indoor (3DMatch)."""

    voxel_m: float = 0.05
    min_overlap: float = 0.10
    re_threshold_deg: float = 15.0
    te_threshold_m: float = 0.30
    overlap_distance_m: float = 0.075
    large_overlap_fraction: float = 0.5
    large_overlap_min: float = 0.05
    small_error_factor: float = 2.0
    max_per_pair: int = 12
    correct_fraction: float = 0.25
    max_hypotheses: int = 500          # only the first hypotheses by inlier count are candidates
    jitter_fraction: float = 0.6       # GT jitter for correct samples: up to this share of each threshold
    near_miss_fill: bool = True
    non_overlap_share: float = 0.0     # share of pairs drawn from non-overlapping pairs (false loop closures)
    high_overlap_ratio: float | None = None  # at most this many pairs >= 0.3 per pair of 0.1 - 0.3 (None: all)
    max_false_overlap: float = 0.02    # a pair below this overlap counts as non-overlapping
    boundary_share: float = 0.0        # share of a pair's samples drawn around the label boundary (docstring)
    boundary_re_from: float = 1.0 / 3.0  # inside band starts at this share of the RE threshold (5 of 15 deg)
    boundary_te_from: float = 0.5      # ... and of the TE threshold (15 of 30 cm)
    boundary_outside_factor: float = 0.0  # the outside band reaches this x the thresholds (0: small_error_factor)
    duplicate_re_deg: float = 1.0      # two hypotheses closer than this and duplicate_te_m are one
    duplicate_te_m: float = 0.02
    preset: str = "indoor"
    max_correspondences: int = 0       # FPFH correspondences for SC2 (0: the preset's, FeatureConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.voxel_m > 0 and self.overlap_distance_m > 0 and self.re_threshold_deg > 0
                and self.te_threshold_m > 0):
            raise DpcrError("voxel, overlap distance and RE / TE thresholds must be > 0")
        if self.max_per_pair < 1 or not 0.0 <= self.correct_fraction <= 1.0:
            raise DpcrError(f"max_per_pair must be >= 1 and correct_fraction in [0, 1], got {self.max_per_pair}, "
                            f"{self.correct_fraction}")
        if not 0.0 <= self.non_overlap_share <= 1.0:
            raise DpcrError(f"non_overlap_share must be in [0, 1], got {self.non_overlap_share}")
        if not (0.0 <= self.boundary_share <= 1.0 and 0.0 <= self.boundary_re_from < 1.0
                and 0.0 <= self.boundary_te_from < 1.0 and self.small_error_factor > 1.0
                and (self.boundary_outside_factor == 0.0 or self.boundary_outside_factor > 1.0)):
            raise DpcrError("boundary_share must be in [0, 1], boundary_re_from / boundary_te_from in [0, 1), "
                            "small_error_factor > 1 and boundary_outside_factor 0 or > 1")
        if self.preset not in ("indoor", "outdoor"):
            raise DpcrError(f"preset must be 'indoor' or 'outdoor', got {self.preset!r}")

    @classmethod
    def indoor(cls, **overrides) -> "BuilderConfig":
        return cls(**overrides)

    @classmethod
    def outdoor(cls, **overrides) -> "BuilderConfig":
        """KITTI: 30 cm voxel, RE 5 deg / TE 60 cm, overlap within 45 cm (correspondences: FeatureConfig.outdoor)."""
        values = dict(voxel_m=0.30, re_threshold_deg=5.0, te_threshold_m=0.60, overlap_distance_m=0.45,
                      duplicate_te_m=0.1, preset="outdoor")
        values.update(overrides)
        return cls(**values)


@dataclass
class PairResult:
    """What one pair contributed: its samples and a JSON-able summary."""

    samples: list
    summary: dict = field(default_factory=dict)


def classify(re_deg: np.ndarray, te_m: np.ndarray, overlaps: np.ndarray, gt_overlap: float,
             config: BuilderConfig) -> np.ndarray:
    """KIND_NAMES index of each transform from its errors and overlap (definitions in the module docstring)."""
    re_deg, te_m, overlaps = np.asarray(re_deg), np.asarray(te_m), np.asarray(overlaps)
    correct = (re_deg < config.re_threshold_deg) & (te_m < config.te_threshold_m)
    small_error = ((re_deg <= config.small_error_factor * config.re_threshold_deg)
                   & (te_m <= config.small_error_factor * config.te_threshold_m))
    large_overlap = overlaps >= max(config.large_overlap_fraction * gt_overlap, config.large_overlap_min)
    kinds = np.where(large_overlap, np.where(small_error, WRONG_LARGE_OVERLAP_SMALL_ERROR,
                                             WRONG_LARGE_OVERLAP_LARGE_ERROR),
                     np.where(small_error, WRONG_SMALL_OVERLAP_SMALL_ERROR, WRONG_SMALL_OVERLAP_LARGE_ERROR))
    return np.where(correct, CORRECT, kinds).astype(np.uint8)


def _pick(candidates: np.ndarray, count: int, hypotheses: np.ndarray, chosen: list, rng: np.random.Generator,
          config: BuilderConfig) -> list:
    """Up to ``count`` of ``candidates`` (indices in rank order), favouring high ranks, skipping near duplicates of
    anything in ``chosen`` (a list of 4 x 4 transforms, extended in place)."""
    picked = []
    if count <= 0 or len(candidates) == 0:
        return picked
    weights = 1.0 / (1.0 + np.arange(len(candidates)) / 20.0)  # rank-biased: the top of SC2's list first
    order = rng.choice(len(candidates), size=len(candidates), replace=False, p=weights / weights.sum())
    for position in order:
        transform = hypotheses[candidates[position]]
        if chosen:
            re_deg, te_m = transform_errors(np.stack(chosen), transform)
            if np.any((re_deg < config.duplicate_re_deg) & (te_m < config.duplicate_te_m)):
                continue
        chosen.append(transform)
        picked.append(int(candidates[position]))
        if len(picked) == count:
            break
    return picked


def _viewpoint_origin(viewpoint) -> np.ndarray | None:
    return None if viewpoint is None else np.asarray(viewpoint.pose)[:3, 3]


def build_pair(pair, pair_id: int, config: BuilderConfig, false_loop: bool = False) -> PairResult:
    """Samples of one RegistrationPair (``false_loop``: a non-overlapping pair, wrong samples only)."""
    import torch

    from dpcr_ros.features import FeatureConfig, find_correspondences
    from dpcr_ros.sc2 import SC2Config, generate_hypotheses

    started = time.perf_counter()
    rng = np.random.default_rng([config.seed, pair_id])
    source = voxel_downsample(pair.source, config.voxel_m)
    target = voxel_downsample(pair.target, config.voxel_m)
    target_tree = cKDTree(target)
    transform_gt = np.asarray(pair.transform_gt, dtype=np.float64)
    gt_overlap = overlap_ratio(source, target, transform_gt, config.overlap_distance_m, target_tree)
    feature_config = FeatureConfig.indoor() if config.preset == "indoor" else FeatureConfig.outdoor()
    if feature_config.voxel_m != config.voxel_m or config.max_correspondences:
        feature_config = FeatureConfig.for_voxel(config.voxel_m, config.max_correspondences
                                                 or feature_config.max_correspondences)
    sc2_config = SC2Config.indoor() if config.preset == "indoor" else SC2Config.outdoor()
    torch.set_num_threads(1)
    try:
        correspondences = find_correspondences(source, target, feature_config, rng,
                                               _viewpoint_origin(pair.source_viewpoint),
                                               _viewpoint_origin(pair.target_viewpoint))
        inliers = np.linalg.norm(transform_points(transform_gt, correspondences.source_points)
                                 - correspondences.target_points, axis=1) < sc2_config.inlier_threshold
        hypothesis_set = generate_hypotheses(correspondences, sc2_config)
        hypotheses = hypothesis_set.hypotheses[:config.max_hypotheses]
        inlier_ratio = float(inliers.mean())
    except DegenerateCorrespondencesError:
        hypotheses, inlier_ratio, correspondences = np.zeros((0, 4, 4)), 0.0, None
    # the front end's matches as indices into every merged cloud of the pair (source rows first): the evidence
    # inputs (evidence.py) a scorer computes from the same matches
    matches = (np.zeros((0, 2), np.int64) if correspondences is None else
               np.stack([correspondences.source_indices, len(source) + correspondences.target_indices], axis=1))
    re_deg, te_m = transform_errors(hypotheses, transform_gt) if len(hypotheses) else (np.zeros(0), np.zeros(0))
    overlaps = overlap_ratios(source, target_tree, hypotheses, config.overlap_distance_m) if len(hypotheses) \
        else np.zeros(0)
    kinds = classify(re_deg, te_m, overlaps, gt_overlap, config)

    chosen_transforms: list = []
    picks: list = []  # (transform, origin, rank)
    n_boundary = 0 if false_loop else int(round(config.max_per_pair * config.boundary_share))
    n_correct = 0 if false_loop else int(round((config.max_per_pair - n_boundary) * config.correct_fraction))
    n_wrong = config.max_per_pair - n_boundary - n_correct
    if n_correct:
        sc2_correct = _pick(np.nonzero(kinds == CORRECT)[0], n_correct, hypotheses, chosen_transforms, rng, config)
        picks += [(hypotheses[k], "sc2", k) for k in sc2_correct]
        for _ in range(n_correct - len(sc2_correct)):  # top up with small perturbations of the ground truth
            jittered = perturb_transform(transform_gt, rng.uniform(0, config.jitter_fraction * config.re_threshold_deg),
                                         rng.uniform(0, config.jitter_fraction * config.te_threshold_m), rng)
            chosen_transforms.append(jittered)
            picks.append((jittered, "gt_jitter", -1))
    # wrong: an even split over the four kinds; a short kind passes its quota on to the kinds that have more
    pools = {kind: np.nonzero(kinds == kind)[0] for kind in _WRONG_KINDS}
    quotas = {kind: n_wrong // 4 + (1 if i < n_wrong % 4 else 0)
              for i, kind in enumerate(rng.permutation(_WRONG_KINDS))}
    wrong_picks: dict = {}
    spare = 0
    for kind in _WRONG_KINDS:
        wrong_picks[kind] = _pick(pools[kind], quotas[kind], hypotheses, chosen_transforms, rng, config)
        spare += quotas[kind] - len(wrong_picks[kind])
    near_misses = []
    # near misses are what SC2 rarely makes and a verifier most needs: fill the small-error kinds' shortfall
    if spare and config.near_miss_fill and not false_loop:
        short_small = sum(quotas[k] - len(wrong_picks[k]) for k in (WRONG_LARGE_OVERLAP_SMALL_ERROR,
                                                                      WRONG_SMALL_OVERLAP_SMALL_ERROR))
        for _ in range(short_small):
            near_misses.append(_near_miss(transform_gt, rng, config))
        spare -= len(near_misses)
    for kind in sorted(_WRONG_KINDS, key=lambda k: -len(pools[k])):  # spare quota to the richest kinds
        if spare <= 0:
            break
        more = _pick(np.setdiff1d(pools[kind], wrong_picks[kind], assume_unique=True), spare, hypotheses,
                     chosen_transforms, rng, config)
        wrong_picks[kind] += more
        spare -= len(more)
    origin = "false_loop_sc2" if false_loop else "sc2"
    for kind in _WRONG_KINDS:
        picks += [(hypotheses[k], origin, k) for k in sorted(wrong_picks[kind])]
    picks += [(transform, "near_miss", -1) for transform in near_misses]
    # last, so that a build without them draws exactly what earlier versions drew
    picks += [(boundary_transform(transform_gt, k % 2 == 0, rng, config), "boundary", -1) for k in range(n_boundary)]

    samples, details = [], []
    pair_overlap = float(pair.overlap) if np.isfinite(pair.overlap) else gt_overlap
    for transform, origin_name, rank in picks:
        sample_re, sample_te = transform_errors(transform, transform_gt)
        sample_overlap = overlap_ratio(source, target, transform, config.overlap_distance_m, target_tree)
        kind = int(classify(sample_re, sample_te, sample_overlap, gt_overlap, config))
        points, tags = merge_clouds(transform_points(transform, source), target)
        samples.append(MergedCloud(points=points, tags=tags, label=int(kind == CORRECT), kind=kind,
                                   re_deg=float(sample_re), te_m=float(sample_te), overlap=pair_overlap,
                                   pair_id=pair_id, matches=matches))
        details.append({"kind": kind, "origin": origin_name, "rank": int(rank), "re_deg": round(float(sample_re), 4),
                        "te_m": round(float(sample_te), 5), "overlap": round(float(sample_overlap), 5),
                        "points": int(len(points))})
    counts = {name: sum(d["kind"] == k for d in details) for k, name in enumerate(KIND_NAMES)}
    summary = {
        "pair_id": pair_id, "name": pair.name, "false_loop": false_loop, "pair_overlap": pair_overlap,
        "gt_overlap_voxel": gt_overlap, "source_points": int(len(source)), "target_points": int(len(target)),
        "inlier_ratio": inlier_ratio, "hypotheses": int(len(hypotheses)),
        "hypotheses_correct": int(np.sum(kinds == CORRECT)),
        "top1_correct": bool(len(kinds) and kinds[0] == CORRECT),
        "top10_correct": bool(np.any(kinds[:10] == CORRECT)), "top100_correct": bool(np.any(kinds[:100] == CORRECT)),
        "hypothesis_kinds": {name: int(np.sum(kinds == k)) for k, name in enumerate(KIND_NAMES)},
        "counts": counts, "origins": {o: sum(d["origin"] == o for d in details) for o in ORIGINS},
        "samples": details, "seconds": round(time.perf_counter() - started, 3)}
    return PairResult(samples, summary)


def _near_miss(transform_gt: np.ndarray, rng: np.random.Generator, config: BuilderConfig) -> np.ndarray:
    """A wrong transform just past the thresholds: RE in (1, factor] x threshold or TE in (1, factor] x threshold."""
    factor = config.small_error_factor
    if rng.random() < 0.5:
        angle = rng.uniform(1.05, factor) * config.re_threshold_deg
        shift = rng.uniform(0.0, factor) * config.te_threshold_m
    else:
        angle = rng.uniform(0.0, factor) * config.re_threshold_deg
        shift = rng.uniform(1.05, factor) * config.te_threshold_m
    return perturb_transform(transform_gt, angle, shift, rng)


def boundary_transform(transform_gt: np.ndarray, correct: bool, rng: np.random.Generator,
                       config: BuilderConfig) -> np.ndarray:
    """A perturbation of ``transform_gt`` next to the label boundary: just inside it when ``correct`` (RE in
    [boundary_re_from, 1) x the RE threshold or TE in [boundary_te_from, 1) x the TE threshold, or both; the other
    error under the band), else just outside (RE in (1, small_error_factor] x the threshold or TE likewise, or
    both; the other error in the inside band or under it). Which errors are in their band is drawn 1 : 1 : 1."""
    margin = 1e-3  # keeps RE / TE, recomputed from the matrix, on the intended side of the threshold
    re_max, te_max = config.re_threshold_deg, config.te_threshold_m
    inside_re, inside_te = (config.boundary_re_from * re_max, (1 - margin) * re_max), \
        (config.boundary_te_from * te_max, (1 - margin) * te_max)
    if correct:
        re_band, te_band = inside_re, inside_te
        re_rest, te_rest = (0.0, inside_re[0]), (0.0, inside_te[0])
    else:
        factor = config.boundary_outside_factor or config.small_error_factor
        re_band = ((1 + margin) * re_max, factor * re_max)
        te_band = ((1 + margin) * te_max, factor * te_max)
        re_rest, te_rest = (0.0, inside_re[1]), (0.0, inside_te[1])
    which = int(rng.integers(3))  # 0: RE in its band, 1: TE in its band, 2: both
    angle = rng.uniform(*(re_band if which in (0, 2) else re_rest))
    shift = rng.uniform(*(te_band if which in (1, 2) else te_rest))
    return perturb_transform(transform_gt, angle, shift, rng)


# ------------------------------------------------------------------------------------------------ the whole build
def select_pairs(entries: list, config: BuilderConfig) -> list[tuple[int, bool]]:
    """(loader index, false_loop) of the pairs a build uses: every pair with overlap >= min_overlap, plus a seeded
    draw of non-overlapping pairs making ``non_overlap_share`` of the total, in a seeded shuffled order (so that
    the first N pairs of a partial build are a fair sample of all scenes). The position in this list is the pair id.

    Pairs with unknown overlap (NaN) are kept as overlapping ones; the builder measures their overlap itself.
    """
    rng = np.random.default_rng([config.seed, 991])
    if config.non_overlap_share >= 1.0:  # false loops only: every non-overlapping pair
        disjoint = [k for k, e in enumerate(entries) if e.overlap < config.max_false_overlap]
        return [(disjoint[k], True) for k in rng.permutation(len(disjoint))]
    overlapping = [k for k, e in enumerate(entries) if not (e.overlap < config.min_overlap)]
    if config.high_overlap_ratio is not None:
        # 3DMatch's test pairs are half 3DMatch (> 0.3), half 3DLoMatch (0.1 - 0.3); a simulated scene makes far
        # more high-overlap pairs, so thin those out to keep the hard, low-overlap regime well represented
        high = [k for k in overlapping if entries[k].overlap >= 0.3]
        low = [k for k in overlapping if not entries[k].overlap >= 0.3]
        keep = int(round(config.high_overlap_ratio * len(low)))
        if len(high) > keep:
            high = sorted(rng.permutation(high)[:keep].tolist())
        overlapping = sorted(low + high)
    selected = [(k, False) for k in overlapping]
    if config.non_overlap_share > 0:
        disjoint = [k for k, e in enumerate(entries) if e.overlap < config.max_false_overlap]
        wanted = int(round(config.non_overlap_share / (1 - config.non_overlap_share) * len(overlapping)))
        chosen = sorted(rng.permutation(disjoint)[:wanted].tolist()) if disjoint else []
        selected += [(k, True) for k in chosen]
    return [selected[k] for k in rng.permutation(len(selected))]


def _shard_path(out: Path, pair_id: int) -> Path:
    return out / f"shard_{pair_id:06d}.npz"


def _sidecar_path(out: Path, pair_id: int) -> Path:
    return out / f"shard_{pair_id:06d}.json"


def _run_one(task) -> dict:
    loader, loader_index, pair_id, false_loop, config, out = task
    result = build_pair(loader[loader_index], pair_id, config, false_loop)
    write_shard(_shard_path(out, pair_id), result.samples)
    sidecar = _sidecar_path(out, pair_id)  # written last: its presence means the pair is done
    files.write_text(sidecar, json.dumps(result.summary))
    return result.summary


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def build_dataset(loader, out: str | os.PathLike, config: BuilderConfig, workers: int = 1,
                  shard: tuple[int, int] = (0, 1), max_pairs: int | None = None, progress: bool = True,
                  source_description: str = "", stop_after: int | None = None) -> dict:
    """Build (or resume) a dataset from ``loader`` into ``out``; returns the manifest.

    ``shard=(k, n)`` builds only the pairs whose position in the selection is k mod n (array jobs / machines).
    ``stop_after`` processes at most that many new pairs and returns (for tests of interruption).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    index, count = shard
    if not 0 <= index < count:
        raise DpcrError(f"shard must be k/n with 0 <= k < n, got {index}/{count}")
    selection = select_pairs(loader.entries, config)
    if max_pairs is not None:
        selection = selection[:max_pairs]
    tasks = [(loader, loader_index, pair_id, false_loop, config, out)
             for pair_id, (loader_index, false_loop) in enumerate(selection)
             if pair_id % count == index and not _sidecar_path(out, pair_id).is_file()]
    if stop_after is not None:
        tasks = tasks[:stop_after]
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc="pairs", unit="pair", disable=not progress)
    if workers <= 1:
        _worker_init()
        for task in tasks:
            _run_one(task)
            bar.update()
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
            for _ in pool.imap_unordered(_run_one, tasks):
                bar.update()
    bar.close()
    return write_dataset_manifest(out, loader, selection, config, source_description)


def write_dataset_manifest(out: Path, loader, selection: list, config: BuilderConfig, source_description: str = "")\
        -> dict:
    """Assemble manifest.json from the sidecars present (counts per kind and origin, pairs, parameters)."""
    summaries = []
    for pair_id in range(len(selection)):
        sidecar = _sidecar_path(out, pair_id)
        if sidecar.is_file():
            summaries.append(json.loads(sidecar.read_text()))
    counts = {name: sum(s["counts"][name] for s in summaries) for name in KIND_NAMES}
    origins = {o: sum(s["origins"].get(o, 0) for s in summaries) for o in ORIGINS}  # older sidecars lack new ones
    pairs = []
    for pair_id, (loader_index, false_loop) in enumerate(selection):
        entry = loader.entries[loader_index]
        group = entry.name.split("/")[0] if "/" in entry.name else entry.name  # the scene: split train / val by it
        pairs.append({"pair_id": pair_id, "name": entry.name, "group": group, "source": entry.source,
                      "target": entry.target,
                      "overlap": None if not np.isfinite(entry.overlap) else float(entry.overlap),
                      "false_loop": false_loop, "transform_gt": np.asarray(entry.transform_gt).tolist()})
    manifest = {
        "voxel_m": config.voxel_m, "source": source_description, "parameters": asdict(config),
        "definitions": {
            "correct": f"RE < {config.re_threshold_deg} deg and TE < {config.te_threshold_m} m",
            "overlap": f"fraction of voxelised source points within {config.overlap_distance_m} m of the target",
            "large_overlap": f"overlap >= max({config.large_overlap_fraction} x pair GT overlap, "
                             f"{config.large_overlap_min})",
            "small_error": f"RE <= {config.small_error_factor * config.re_threshold_deg} deg and TE <= "
                           f"{config.small_error_factor * config.te_threshold_m} m"},
        "counts": counts, "correct": counts["correct"], "wrong": sum(counts.values()) - counts["correct"],
        "origins": origins, "pairs_done": len(summaries), "pairs_total": len(selection),
        "shards": [_shard_path(out, s["pair_id"]).name for s in summaries], "pairs": pairs}
    write_manifest(out, manifest)
    return manifest


def summary_table(manifest: dict) -> str:
    """The dataset statistics in the paper's format (Sec. 3.2: correct / wrong counts), per kind and origin."""
    counts = manifest["counts"]
    total = max(1, sum(counts.values()))
    labels = {"correct": "correct", "wrong_large_overlap_large_error": "wrong: large overlap, large error",
              "wrong_large_overlap_small_error": "wrong: large overlap, small error",
              "wrong_small_overlap_large_error": "wrong: small overlap, large error",
              "wrong_small_overlap_small_error": "wrong: small overlap, small error"}
    lines = [f"Decision PCR dataset: {manifest['pairs_done']} / {manifest['pairs_total']} pairs",
             f"{'merged clouds':<36}{'count':>10}{'share':>9}"]
    lines += [f"{labels[name]:<36}{counts[name]:>10,}{counts[name] / total:>9.1%}" for name in KIND_NAMES]
    lines.append(f"{'correct (total)':<36}{manifest['correct']:>10,}{manifest['correct'] / total:>9.1%}")
    lines.append(f"{'wrong (total)':<36}{manifest['wrong']:>10,}{manifest['wrong'] / total:>9.1%}")
    lines.append(f"{'all':<36}{sum(counts.values()):>10,}")
    lines.append("by origin: " + ", ".join(f"{o} {n:,}" for o, n in manifest["origins"].items()))
    lines.append("(paper, 3DMatch train: 26,605 correct / 97,794 wrong)")
    return "\n".join(lines)
