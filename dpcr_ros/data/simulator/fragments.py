"""Fragments of a scene: scans taken along its sensor path, their ground-truth transforms and overlaps.

Indoor, a stretch of RGB-D frames is fused into one fragment in the frame of its FIRST camera, like a 3DMatch
fragment; outdoor, one fragment is one LiDAR scan in the sensor frame, like a KITTI scan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dpcr_ros.data.overlap import INDOOR_OVERLAP_DISTANCE_M, OUTDOOR_OVERLAP_DISTANCE_M, overlap_ratio
from dpcr_ros.data.simulator.indoor import _indoor_camera_poses, make_indoor_scene
from dpcr_ros.data.simulator.outdoor import OUTDOOR_LANE_OFFSET_M, _outdoor_sensor_pose, make_outdoor_scene
from dpcr_ros.data.simulator.scene import Scene
from dpcr_ros.data.simulator.sensors import (Fragment, PinholeCamera, SensorEffects, SpinningLidar, _scene_effects,
                                             scan_lidar, scan_rgbd)
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import invert_transform

SCENE_KINDS = ("indoor", "outdoor")


@dataclass(frozen=True)
class FragmentConfig:
    """How a scene is turned into fragments.

    Indoor: ``frames`` depth frames per fragment over ``stretch`` of the loop (a lap = 1; a 3DMatch fragment is
    50 frames over ~0.3 m and ~5 deg); outdoor: one scan per fragment.
    """

    frames: int = 16
    stretch_min: float = 0.01
    stretch_max: float = 0.04
    camera: PinholeCamera = PinholeCamera()
    camera_effects: SensorEffects = SensorEffects.kinect()
    lidar: SpinningLidar = SpinningLidar()
    lidar_effects: SensorEffects = SensorEffects.lidar()
    resolution_m: float = 0.01
    fusion: str = "tsdf"
    vary_sensor: bool = True  # per-scene noise / dropout / quantisation differences (see _sensor_variation)
    step_min: float = 0.015    # indoor: path step between fragments, laps (outdoor: x 100 m)
    step_max: float = 0.09
    revisit_probability: float = 0.2
    reverse_probability: float = 0.5  # outdoor: a revisit drives the other way (in the other lane) this often


def make_scene(kind: str, seed: int) -> Scene:
    """An indoor or outdoor procedural scene for ``seed``."""
    if kind == "indoor":
        return make_indoor_scene(seed)
    if kind == "outdoor":
        return make_outdoor_scene(seed)
    raise DpcrError(f"unknown scene kind {kind!r} (use one of {SCENE_KINDS})")


def scan_fragment(scene: Scene, u: float, rng: np.random.Generator, config: FragmentConfig = FragmentConfig(),
                  stretch: float | None = None, reverse: bool = False) -> Fragment:
    """The fragment that starts at path parameter ``u`` (indoor: a lap = 1; outdoor: road start 0 to end 1).
    Outdoor, ``reverse`` drives against the road's direction, in the other lane (a revisit the other way)."""
    if scene.kind == "indoor":
        if stretch is None:
            stretch = rng.uniform(config.stretch_min, config.stretch_max)
        poses = _indoor_camera_poses(scene, u + np.linspace(0.0, stretch, config.frames))
        # hand-held jitter on top of the smooth path (a few mm, a fraction of a degree per frame)
        for pose in poses[1:]:
            pose[:3, 3] += rng.normal(scale=0.003, size=3)
        effects = _scene_effects(scene, config.camera_effects) if config.vary_sensor else config.camera_effects
        return scan_rgbd(scene, poses, rng, config.camera, effects, config.resolution_m, config.fusion)
    effects = _scene_effects(scene, config.lidar_effects) if config.vary_sensor else config.lidar_effects
    lane_m = -OUTDOOR_LANE_OFFSET_M if reverse else 0.0
    return scan_lidar(scene, _outdoor_sensor_pose(scene, u, reverse, lane_m), rng, config.lidar, effects)


def scene_fragments(scene: Scene, count: int, rng: np.random.Generator,
                    config: FragmentConfig = FragmentConfig()) -> list[Fragment]:
    """``count`` fragments along the scene's sensor path, so that their pairs span all overlaps.

    Like a 3DMatch scan, the sensor moves on by a random step between fragments (``config.step_min`` to
    ``step_max`` of a lap indoor, so a fragment overlaps 1 - 3 others on either side; outdoor that times 100 m) and
    now and then comes back near an earlier place (a revisit, which makes high-overlap and loop-closure pairs).
    """
    if count < 1:
        raise DpcrError(f"a scene needs at least one fragment, got {count}")
    starts = [float(rng.uniform(0.0, 1.0)) if scene.kind == "indoor" else float(rng.uniform(0.0, 0.1))]
    reverse = [False]
    road = scene.params.get("length_m", 1.0)
    for _ in range(count - 1):
        turned = False
        if rng.random() < config.revisit_probability and len(starts) > 2:  # revisit an earlier place
            start = starts[int(rng.integers(len(starts) - 1))] + float(rng.normal(0.0, 0.02 if scene.kind ==
                                                                                   "indoor" else 3.0 / road))
            turned = scene.kind == "outdoor" and rng.random() < config.reverse_probability
        elif scene.kind == "indoor":
            start = starts[-1] + float(rng.uniform(config.step_min, config.step_max))
        else:
            start = starts[-1] + float(rng.uniform(config.step_min, config.step_max)) * 100.0 / road
        starts.append(start % 1.0 if scene.kind == "indoor" else float(np.clip(start, 0.0, 1.0)))
        reverse.append(turned)
    fragments = []
    for k, (u, turned) in enumerate(zip(starts, reverse)):
        fragment = scan_fragment(scene, u, rng, config, reverse=turned)
        fragment.name = f"cloud_bin_{k}"
        fragments.append(fragment)
    return fragments


def overlap_distance_m(kind: str) -> float:
    return INDOOR_OVERLAP_DISTANCE_M if kind == "indoor" else OUTDOOR_OVERLAP_DISTANCE_M


def relative_transform(source: Fragment, target: Fragment) -> np.ndarray:
    """transform_gt mapping source-fragment points into the target fragment's frame."""
    return invert_transform(target.pose) @ source.pose


def fragment_overlap(source: Fragment, target: Fragment, distance_m: float) -> float:
    """Overlap of the pair (source points within ``distance_m`` of the target under the ground truth)."""
    return overlap_ratio(source.points, target.points, relative_transform(source, target), distance_m)
