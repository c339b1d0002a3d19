"""Ray-cast views of small box scenes with known sensor poses (for SVC tests and benchmarks/bench_svc.py).

Unlike a cropped point sample, a rendered view has real visibility: every point is the first surface along its
ray, so the free space in front of it is really free. Simpler than the procedural scenes (fixed room, boxes only,
no dropout, no quantisation) so that SVC thresholds can be checked on known geometry. Two flavours:

* indoor: a 5 x 4 x 2.6 m room with furniture boxes seen by a Kinect-like pinhole camera (585 px focal length,
  640 x 480, 0.4-4.5 m), single frames or "fragments" fused from a short camera trajectory (3DMatch-style: the
  fragment is expressed in the camera frame of its first frame);
* outdoor: a street (ground, building blocks, cars, poles) scanned by a 32-beam spinning LiDAR.

Clouds are in their sensor (first-frame) frame; ``transform_gt`` maps source into target.
"""

from __future__ import annotations


import numpy as np

from dpcr_ros.data.registration import RegistrationPair
from dpcr_ros.data.simulator.scene import Scene, _look_rotation, _MeshBuilder, _yaw_matrix
from dpcr_ros.geometry import invert_transform, make_transform, transform_points


def _box_scene(kind: str, boxes: list) -> Scene:
    """A Scene of axis-aligned boxes given as (low corner, size) in metres; no sensor path, no dropout."""
    mesh = _MeshBuilder()
    for low, size in boxes:
        mesh.box(np.asarray(low, float) + 0.5 * np.asarray(size, float), size)
    return Scene(kind=kind, parts=mesh.parts, path_samples=np.zeros((0, 3)), seed=-1)


def _room_scene(rng: np.random.Generator) -> Scene:
    """A closed 5 x 4 x 2.6 m room (walls, floor, ceiling) with a table, a shelf and random boxes."""
    walls = [([-0.1, -0.1, -0.1], [5.2, 4.2, 0.1]), ([-0.1, -0.1, 2.6], [5.2, 4.2, 0.1]),
             ([-0.1, -0.1, 0], [0.1, 4.2, 2.6]), ([5.0, -0.1, 0], [0.1, 4.2, 2.6]),
             ([0, -0.1, 0], [5.0, 0.1, 2.6]), ([0, 4.0, 0], [5.0, 0.1, 2.6])]
    furniture = [([1.5, 1.2, 0.72], [1.4, 0.8, 0.04])]  # a table top
    furniture += [([1.5 + dx, 1.2 + dy, 0], [0.05, 0.05, 0.72]) for dx in (0, 1.35) for dy in (0, 0.75)]
    furniture += [([0, 2.5, 0.4 + 0.45 * level], [0.4, 1.2, 0.03]) for level in range(4)]  # shelf boards
    for _ in range(8):
        size = rng.uniform([0.2, 0.2, 0.2], [0.8, 0.8, 1.4])
        furniture.append((np.append(rng.uniform([0.1, 0.1], [4.9 - size[0], 3.9 - size[1]]), 0.0), size))
    return _box_scene("indoor", walls + furniture)


def _street_scene(rng: np.random.Generator) -> Scene:
    """A 120 m street: ground, building blocks on both sides, parked cars and poles."""
    boxes = [([-60, -30, -0.1], [120, 60, 0.1])]
    for side in (-1, 1):
        x = -60.0
        while x < 60:
            length = rng.uniform(8, 20)
            depth, height = rng.uniform(6, 12), rng.uniform(5, 15)
            setback = rng.uniform(7, 10)
            y = setback if side > 0 else -setback - depth
            boxes.append(([x, y, 0], [length, depth, height]))
            x += length + rng.uniform(1, 6)
    for _ in range(14):
        side = rng.choice([-1, 1])
        boxes.append(([rng.uniform(-55, 55), side * 4.5 - 0.9, 0], [4.2, 1.8, 1.5]))
    for _ in range(10):
        boxes.append(([rng.uniform(-55, 55), rng.choice([-6.0, 6.0]), 0], [0.2, 0.2, 4.0]))
    return _box_scene("outdoor", boxes)


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of a pinhole camera (+z forward, x right, y down) at ``position`` facing ``target``."""
    return make_transform(_look_rotation(np.asarray(target, float) - position), position)


def _render_pinhole(scene: Scene, world_from_camera: np.ndarray, rng: np.random.Generator, stride_px: int = 4,
                    fx: float = 585.0, fy: float = 585.0, cx: float = 320.0, cy: float = 240.0, width: int = 640,
                    height: int = 480, depth_range_m=(0.4, 4.5), noise_m: float = 0.003) -> np.ndarray:
    """Depth-camera points in the camera frame: every ``stride_px``-th pixel, depth noise growing with depth^2."""
    u, v = np.meshgrid(np.arange(0, width, stride_px) + 0.5, np.arange(0, height, stride_px) + 0.5)
    rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
    directions = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    distance, _, _ = scene.cast(world_from_camera[:3, 3], directions @ world_from_camera[:3, :3].T)
    points = directions * distance[:, None]
    depth = points[:, 2]
    keep = np.isfinite(depth) & (depth > depth_range_m[0]) & (depth < depth_range_m[1])
    points, depth = points[keep], depth[keep]
    # Kinect-like axial noise (about 3 mm at 1 m, 2.7 cm at 3 m), along the ray.
    return points * (1.0 + rng.normal(0.0, noise_m, (len(depth), 1)) * depth[:, None])


def _render_lidar(scene: Scene, world_from_lidar: np.ndarray, rng: np.random.Generator, beams: int = 32,
                  elevation_deg=(-25.0, 3.0), azimuth_step_deg: float = 0.4, range_m=(1.5, 80.0),
                  noise_m: float = 0.02) -> np.ndarray:
    """Spinning-LiDAR points in the scanner frame."""
    elevation = np.radians(np.linspace(*elevation_deg, beams))
    azimuth = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    elevation, azimuth = np.meshgrid(elevation, azimuth)
    directions = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                           np.sin(elevation)], axis=-1).reshape(-1, 3)
    distance, _, _ = scene.cast(world_from_lidar[:3, 3], directions @ world_from_lidar[:3, :3].T)
    keep = np.isfinite(distance) & (distance > range_m[0]) & (distance < range_m[1])
    distance = distance[keep] + rng.normal(0.0, noise_m, keep.sum())
    return directions[keep] * distance[:, None]


def _random_room_pose(rng: np.random.Generator) -> np.ndarray:
    """A camera somewhere in the room at head height, looking at a random point of the room."""
    position = rng.uniform([0.6, 0.6, 1.2], [4.4, 3.4, 1.9])
    target = rng.uniform([0.3, 0.3, 0.2], [4.7, 3.7, 1.5])
    while np.linalg.norm(target - position) < 1.2:
        target = rng.uniform([0.3, 0.3, 0.2], [4.7, 3.7, 1.5])
    return _look_at(position, target)


def _nearby_pose(rng: np.random.Generator, world_from_camera: np.ndarray, move_m: float, turn_m: float) -> np.ndarray:
    """A second camera up to ``move_m`` from the first, looking at a point up to ``turn_m`` from where it looked."""
    position = world_from_camera[:3, 3]
    looked_at = position + 2.0 * world_from_camera[:3, 2]
    new_position = np.clip(position + rng.uniform(-move_m, move_m, 3), [0.4, 0.4, 0.8], [4.6, 3.6, 2.2])
    return _look_at(new_position, looked_at + rng.uniform(-turn_m, turn_m, 3))


def _render_fragment(scene: Scene, world_from_cameras: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """Several depth frames fused into the frame of the first camera (a 3DMatch-style fragment)."""
    first_from_world = invert_transform(world_from_cameras[0])
    parts = [transform_points(first_from_world @ pose, _render_pinhole(scene, pose, rng, stride_px=8))
             for pose in world_from_cameras]
    return np.concatenate(parts)


def _trajectory(rng: np.random.Generator, start: np.ndarray, frames: int, step_m: float = 0.05,
                step_deg: float = 3.0) -> list[np.ndarray]:
    """A short smooth hand-held camera path starting at ``start`` (camera-to-world poses)."""
    poses = [start]
    for _ in range(frames - 1):
        pose = poses[-1]
        looked_at = pose[:3, 3] + 2.0 * pose[:3, 2] + rng.normal(0, np.radians(step_deg) * 2.0, 3)
        poses.append(_look_at(pose[:3, 3] + rng.normal(0, step_m, 3), looked_at))
    return poses


def indoor_frame_pair(seed: int, move_m: float = 0.8, turn_m: float = 0.8) -> RegistrationPair:
    """Two single depth frames of one room from nearby cameras."""
    rng = np.random.default_rng(seed)
    scene = _room_scene(rng)
    target_pose = _random_room_pose(rng)
    source_pose = _nearby_pose(rng, target_pose, move_m, turn_m)
    return RegistrationPair(f"indoor_frames_{seed}", _render_pinhole(scene, source_pose, rng),
                            _render_pinhole(scene, target_pose, rng), invert_transform(target_pose) @ source_pose)


def indoor_fragment_pair(seed: int, frames: int = 10, move_m: float = 1.0, turn_m: float = 1.0) -> RegistrationPair:
    """Two fused fragments (``frames`` frames each) of one room; each in the frame of its first camera."""
    rng = np.random.default_rng(seed)
    scene = _room_scene(rng)
    target_path = _trajectory(rng, _random_room_pose(rng), frames)
    source_path = _trajectory(rng, _nearby_pose(rng, target_path[0], move_m, turn_m), frames)
    return RegistrationPair(f"indoor_fragments_{seed}", _render_fragment(scene, source_path, rng),
                            _render_fragment(scene, target_path, rng), invert_transform(target_path[0]) @ source_path[0])


def outdoor_scan_pair(seed: int, distance_m: float = 5.0) -> RegistrationPair:
    """Two LiDAR scans ``distance_m`` apart along the street (sensor 1.7 m above the ground, small yaw change)."""
    rng = np.random.default_rng(seed)
    scene = _street_scene(rng)
    start = rng.uniform(-30, 30)
    yaw = np.radians(rng.uniform(-10, 10))
    target_pose = make_transform(np.eye(3), [start, rng.uniform(-1.5, 1.5), 1.7])
    source_pose = make_transform(_yaw_matrix(yaw), [start + distance_m, rng.uniform(-1.5, 1.5), 1.7])
    return RegistrationPair(f"outdoor_scans_{seed}", _render_lidar(scene, source_pose, rng),
                            _render_lidar(scene, target_pose, rng), invert_transform(target_pose) @ source_pose)
