"""Refinement of the selected hypothesis: coarse-to-fine ICP (open3d), re-scored by the scorer that selected it.

Algorithm 1 picks one of the front end's hypotheses; a hypothesis is only as precise as the correspondences behind
it, and a near miss (5-30 deg, 0.15-0.6 m off) often lies in the basin of the right pose (docs/METHOD.md section 9).
``refine`` runs ICP from the selected transform over a schedule of levels, coarse to fine (each level: a voxel
size for both clouds, a maximum correspondence distance, a number of iterations), point-to-plane with normals
estimated by open3d on the target, then scores the refined transform with the SAME pair scorer Algorithm 1 used,
so the refined transform's score is comparable with the selection's.

    refinement = refine(source, target, selection.transform, RefinementConfig.indoor(), pair_scorer)
    refinement.transform, refinement.score, refinement.fitness, refinement.correction_deg

Whether the verifier publishes the refined transform instead of the selection is ``should_publish``'s decision
(``RefinementConfig.score_margin``, SVC), which pipeline.Verifier and ``evaluate --pairs`` both apply.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import make_transform, project_to_rotation, transform_errors, validate_transform


@dataclass
class RefinementConfig:
    """The coarse-to-fine ICP schedule and the publishing policy; presets ``indoor()`` / ``outdoor()`` follow the
    FeatureConfig voxel of VerifierConfig.indoor() / outdoor() (``for_voxel``).

    enabled: run refinement after Algorithm 1. voxel_sizes_m / max_correspondence_distances_m / iterations: one
    entry per level, coarse first (voxel 0 = the clouds as given, i.e. the verifier's voxelised clouds).
    point_to_plane: point-to-plane ICP (target normals over ``normal_radius_m`` / ``normal_max_neighbours`` at
    each level), else point-to-point. score_margin: the verifier publishes the refined transform when its score is
    at least the selection's minus this margin (in the scorer's units; inf: any score) and it passes SVC;
    require_svc: when SVC did not run (no viewpoints), publish it only if this is False. lifts_accept: whether a
    published refinement's score alone may accept a pair; when False (default) the selection's own score must
    reach the accept threshold too, so refinement never turns a rejection into an accept.

    Defaults from benchmarks/bench_refinement.py (weights/MODEL_CARD.md, "Refinement"): on, with SVC's check
    (require_svc: without it ICP slides low-overlap clouds into more overlap than they have; it broke 14-17 of 26
    correct near hypotheses of the real validation set, with the check 1) and without lifts_accept (ICP manufactures
    agreement: it lifted a false loop over 0.9 on the real validation set, 0.85 -> 0.97, and on simulated scenes,
    0.68 -> 0.91); score_margin 0.05, because with 0 a better fit often lost by 1e-5 (simulated: RE 2.7 against
    0.8 deg). So configured, it accepted no pair more than the unrefined selection on any of the three sets
    measured, and lowered the RE / TE of the correct ones 1.6-4.7 times.
    """

    enabled: bool = True
    voxel_sizes_m: tuple[float, ...] = (0.10, 0.05, 0.0)
    max_correspondence_distances_m: tuple[float, ...] = (0.30, 0.15, 0.075)
    iterations: tuple[int, ...] = (30, 30, 30)
    point_to_plane: bool = True
    normal_radius_m: float = 0.10
    normal_max_neighbours: int = 30
    score_margin: float = 0.05  # right answers' scores saturate near 1: with 0, better fits lost by 1e-5
    require_svc: bool = True
    lifts_accept: bool = False

    def __post_init__(self) -> None:
        self.voxel_sizes_m = tuple(float(v) for v in self.voxel_sizes_m)
        self.max_correspondence_distances_m = tuple(float(d) for d in self.max_correspondence_distances_m)
        self.iterations = tuple(int(i) for i in self.iterations)
        levels = len(self.max_correspondence_distances_m)
        if levels < 1 or len(self.voxel_sizes_m) != levels or len(self.iterations) != levels:
            raise DpcrError("RefinementConfig: voxel_sizes_m, max_correspondence_distances_m and iterations need one "
                            f"entry per level (at least one), got {len(self.voxel_sizes_m)}, {levels} and "
                            f"{len(self.iterations)}")
        if not all(np.isfinite(d) and d > 0 for d in self.max_correspondence_distances_m):
            raise DpcrError(f"RefinementConfig.max_correspondence_distances_m must be > 0 m, got "
                            f"{self.max_correspondence_distances_m}")
        if not all(np.isfinite(v) and v >= 0 for v in self.voxel_sizes_m):
            raise DpcrError(f"RefinementConfig.voxel_sizes_m must be >= 0 m, got {self.voxel_sizes_m}")
        if not all(i >= 1 for i in self.iterations):
            raise DpcrError(f"RefinementConfig.iterations must be >= 1 per level, got {self.iterations}")
        if not (self.normal_radius_m > 0 and self.normal_max_neighbours >= 3):
            raise DpcrError("RefinementConfig: normal_radius_m must be > 0 m and normal_max_neighbours >= 3")
        if np.isnan(self.score_margin):
            raise DpcrError("RefinementConfig.score_margin must be a number (inf allowed), got NaN")

    @classmethod
    def for_voxel(cls, voxel_m: float, **overrides) -> "RefinementConfig":
        """The schedule in voxel multiples: clouds at 2, 1, 1 voxels (the last level: as given), correspondences
        within 6, 3, 1.5 voxels, normals over 2 voxels (FeatureConfig's ratio)."""
        values = dict(voxel_sizes_m=(2.0 * voxel_m, voxel_m, 0.0),
                      max_correspondence_distances_m=(6.0 * voxel_m, 3.0 * voxel_m, 1.5 * voxel_m),
                      normal_radius_m=2.0 * voxel_m)
        values.update(overrides)
        return cls(**values)

    @classmethod
    def indoor(cls, **overrides) -> "RefinementConfig":
        """RGB-D fragments, 5 cm voxel: correspondences within 30, 15, 7.5 cm."""
        return cls.for_voxel(0.05, **overrides)

    @classmethod
    def outdoor(cls, **overrides) -> "RefinementConfig":
        """LiDAR scans, 30 cm voxel: correspondences within 1.8, 0.9, 0.45 m."""
        return cls.for_voxel(0.30, **overrides)


@dataclass
class Refinement:
    """The refined transform and how it was reached.

    transform: 4 x 4, source -> target. score: the pair scorer's score of it (NaN when no scorer was given).
    fitness: open3d's fitness at the finest level (share of source points with a target point within the finest
    correspondence distance); inlier_rmse_m: RMSE of those correspondences. correction_deg / correction_m: how far
    refinement moved the starting transform (RE / TE between the two). seconds: ICP plus scoring. published: set by
    the verifier: whether the verdict publishes this transform rather than the selection's.
    """

    transform: np.ndarray
    score: float
    fitness: float
    inlier_rmse_m: float
    correction_deg: float
    correction_m: float
    seconds: float
    published: bool = False


def refine(source: np.ndarray, target: np.ndarray, transform: np.ndarray, config: RefinementConfig,
           pair_scorer=None) -> Refinement:
    """Coarse-to-fine ICP of ``source`` onto ``target`` (N x 3 metres) from ``transform`` (4 x 4, source ->
    target), then the score of the result by ``pair_scorer`` (a selection.PairScorer for this pair; the one that
    selected ``transform``). ``config.enabled`` is not looked at here: the caller decides whether to refine."""
    import open3d as o3d

    started = time.perf_counter()
    registration = o3d.pipelines.registration
    transform = validate_transform(np.asarray(transform, dtype=np.float64), name="transform to refine")
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(validate_cloud(source, "source")))
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(validate_cloud(target, "target")))
    estimation = (registration.TransformationEstimationPointToPlane() if config.point_to_plane
                  else registration.TransformationEstimationPointToPoint())
    current = transform.copy()
    result = None
    for voxel_m, distance_m, iterations in zip(config.voxel_sizes_m, config.max_correspondence_distances_m,
                                               config.iterations):
        level_source = source_cloud.voxel_down_sample(voxel_m) if voxel_m > 0 else source_cloud
        level_target = target_cloud.voxel_down_sample(voxel_m) if voxel_m > 0 else target_cloud
        if config.point_to_plane:
            # Normals over at least two of this level's cells, so a coarse level still sees a surface, not noise.
            radius_m = max(config.normal_radius_m, 2.0 * voxel_m)
            level_target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m,
                                                                                max_nn=config.normal_max_neighbours))
        result = registration.registration_icp(level_source, level_target, distance_m, current, estimation,
                                                registration.ICPConvergenceCriteria(max_iteration=iterations))
        if result.fitness > 0:  # no correspondence within reach: ICP returns its input; keep the last good one
            current = np.asarray(result.transformation, dtype=np.float64).copy()
    # ICP's products drift off SO(3) by ~1e-12 per step
    current = make_transform(project_to_rotation(current[:3, :3]), current[:3, 3])
    score = float("nan")
    if pair_scorer is not None:
        score = float(np.asarray(pair_scorer.score(current[None]), dtype=np.float64).reshape(-1)[0])
    correction_deg, correction_m = transform_errors(current, transform)
    return Refinement(transform=current, score=score, fitness=float(result.fitness),
                      inlier_rmse_m=float(result.inlier_rmse), correction_deg=float(correction_deg),
                      correction_m=float(correction_m), seconds=time.perf_counter() - started)


def refine_and_check(source: np.ndarray, target: np.ndarray, transform: np.ndarray, unrefined_score: float,
                     config: RefinementConfig, pair_scorer, svc=None) -> Refinement:
    """``refine`` from ``transform`` (a selection whose score was ``unrefined_score``), then its ``published`` flag
    set by ``should_publish``, SVC's check of the refined transform included when ``svc`` (a
    svc.SightViewConstraint of this pair, or None when SVC did not run) is given. What pipeline.Verifier and
    ``evaluate --pairs --refine`` both do."""
    refinement = refine(source, target, transform, config, pair_scorer)
    passes_svc = None if svc is None else bool(np.asarray(svc.check(refinement.transform[None])[1])[0])
    refinement.published = should_publish(refinement, unrefined_score, config, passes_svc)
    return refinement


def should_publish(refinement: Refinement, unrefined_score: float, config: RefinementConfig,
                   passes_svc: bool | None) -> bool:
    """The publishing policy: the refined transform replaces the selection when it passes SVC (``passes_svc``; None
    when SVC did not run, then only without ``config.require_svc``: ICP may slide a cloud into the other's free
    space, and that is not a pose the sensors allow, docs/METHOD.md section 3) and its score is at least the
    unrefined one's minus ``config.score_margin``."""
    svc_ok = (not config.require_svc) if passes_svc is None else bool(passes_svc)
    return bool(svc_ok and refinement.score >= unrefined_score - config.score_margin)
