"""Registration pairs of simulated fragments: a requested overlap, a small sample set, low-overlap plane cuts."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.data.simulator.fragments import (FragmentConfig, fragment_overlap, make_scene, overlap_distance_m,
                                               relative_transform, scan_fragment)
from dpcr_ros.data.simulator.scene import Scene
from dpcr_ros.data.simulator.sensors import Fragment, PinholeCamera, SpinningLidar
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import transform_points


@dataclass
class SimulatedPair:
    source: Fragment
    target: Fragment
    transform_gt: np.ndarray
    overlap: float
    requested_overlap: float | None = None
    look_alike_transform: np.ndarray | None = None  # self-similar false loops: the transform that makes them alike
    place: str = ""                                  # self-similar false loops: one of SELF_SIMILAR_PLACES


def make_pair_with_overlap(scene: Scene, overlap: float, rng: np.random.Generator,
                           config: FragmentConfig = FragmentConfig(), tolerance: float = 0.04,
                           max_scans: int = 10, reverse: bool = False) -> SimulatedPair:
    """A fragment pair of ``scene`` whose overlap is close to the requested one (0 gives non-overlapping pairs).
    Outdoor, ``reverse`` scans the source driving the other way (a revisit in the opposite direction).

    The source starts further along the sensor path than the target; the gap is bisected (each trial scans the
    source again; the target is scanned once) until the overlap is within ``tolerance`` or ``max_scans`` is spent.
    The pair returned is the closest seen; its ``overlap`` is the measured value.
    """
    if not 0.0 <= overlap <= 1.0:
        raise DpcrError(f"overlap must be in [0, 1], got {overlap}")
    distance = overlap_distance_m(scene.kind)
    start = float(rng.uniform(0.0, 1.0)) if scene.kind == "indoor" else float(rng.uniform(0.0, 0.6))
    stretch = float(rng.uniform(config.stretch_min, config.stretch_max))
    target = scan_fragment(scene, start, rng, config, stretch)
    max_gap = 0.5 if scene.kind == "indoor" else min(0.4, 1.0 - start)
    low, high = 0.0, max_gap
    best = None
    for _ in range(max_scans):
        gap = 0.5 * (low + high)
        source = scan_fragment(scene, (start + gap) if scene.kind == "outdoor" else (start + gap) % 1.0, rng,
                               config, stretch, reverse=reverse)
        measured = fragment_overlap(source, target, distance)
        if best is None or abs(measured - overlap) < abs(best.overlap - overlap):
            best = SimulatedPair(source, target, relative_transform(source, target), measured, overlap)
        if abs(measured - overlap) <= tolerance:
            break
        if measured > overlap:
            low = gap
        else:
            high = gap
    return best


def make_sample_pairs(seed: int = 0, overlaps: tuple = (0.7, 0.35, 0.15, 0.0), kind: str = "indoor",
                      config: FragmentConfig | None = None):
    """A few small simulated registration pairs (benchmarks.RegistrationPair) for demos and tests.

    One pair per requested overlap, from one scene; defaults give a 3DMatch-like, two 3DLoMatch-like and one
    non-overlapping pair. Clouds are at 2 cm (indoor) so the sample stays small.
    """
    from dpcr_ros.data.registration import RegistrationPair

    if config is None:
        config = FragmentConfig(frames=6, camera=PinholeCamera(stride=8), resolution_m=0.02) if kind == "indoor" \
            else FragmentConfig(lidar=SpinningLidar(beams=32, azimuth_steps=900))
    scene = make_scene(kind, seed)
    rng = np.random.default_rng([seed, 3])
    pairs = []
    for k, wanted in enumerate(overlaps):
        pair = make_pair_with_overlap(scene, float(wanted), rng, config)
        pairs.append(RegistrationPair(
            name=f"sim_{kind}_{seed}_{k}", source=pair.source.points, target=pair.target.points,
            transform_gt=pair.transform_gt, overlap=pair.overlap, source_viewpoint=pair.source.viewpoint(),
            target_viewpoint=pair.target.viewpoint()))
    return pairs


def make_plane_cut_pair(scene: Scene, overlap: float, rng: np.random.Generator,
                        config: FragmentConfig = FragmentConfig(), tolerance: float = 0.03) -> SimulatedPair:
    """A low-overlap pair cut from two nearby scans by a vertical plane (how low-overlap LiDAR benchmarks are cut):
    the target keeps the points on one side of the plane, the source those on the other side, and both keep a
    slab of half-width w about it; w is bisected until the overlap is within ``tolerance`` of ``overlap``.

    The plane passes between the two sensors' positions with a random horizontal normal, so each cut scan keeps
    its own sensor position on its side or near it (its viewpoint stays physical for SVC)."""
    if not 0.0 < overlap < 1.0:
        raise DpcrError(f"a plane cut needs an overlap in (0, 1), got {overlap}")
    if scene.kind != "outdoor":
        raise DpcrError("plane cuts are made of outdoor scans")
    start = float(rng.uniform(0.05, 0.9))
    target = scan_fragment(scene, start, rng, config)
    along = float(np.clip(start + rng.uniform(2.0, 15.0) / scene.params["length_m"], 0.0, 1.0))
    source = scan_fragment(scene, along, rng, config, reverse=bool(rng.random() < config.reverse_probability))
    transform_gt = relative_transform(source, target)
    source_in_target = transform_points(transform_gt, source.points)
    bearing = rng.uniform(0.0, 2 * np.pi)
    normal = np.array([math.cos(bearing), math.sin(bearing), 0.0])
    middle = 0.5 * (transform_gt[:3, 3] + 0.0)  # halfway between the two sensors, in the target frame
    target_side = (target.points - middle) @ normal
    source_side = (source_in_target - middle) @ normal
    distance = overlap_distance_m(scene.kind)
    low, high, best = 0.0, 60.0, None
    for _ in range(12):
        width = 0.5 * (low + high)
        cut_target, cut_source = target.points[target_side < width], source.points[source_side > -width]
        if len(cut_target) < 100 or len(cut_source) < 100:
            low = width
            continue
        measured = overlap_ratio(cut_source, cut_target, transform_gt, distance)
        if best is None or abs(measured - overlap) < abs(best[0] - overlap):
            best = (measured, cut_source, cut_target)
        if abs(measured - overlap) <= tolerance:
            break
        if measured > overlap:
            high = width
        else:
            low = width
    if best is None:
        raise DpcrError("the plane cut left too few points (check the scene and sensor)")
    measured, cut_source, cut_target = best
    return SimulatedPair(replace(source, points=cut_source), replace(target, points=cut_target), transform_gt,
                         measured, requested_overlap=overlap, place="plane_cut")
