"""A point-sampled room corner with boxes and two partial views of it with a known pose: exact geometry, no sensor.

Unlike the ray-cast scenes, points are drawn uniformly on every surface (no visibility, no sensor noise model):
the two views are independent samples of one layout, cropped to overlapping halves, so correspondence and
SC2 tests know exactly which surfaces both views share. Kept small: about 9k points per view at a 5 cm voxel,
3-4k at 8 cm, so FPFH + SC2 run in a second or two on two cores.
"""

from __future__ import annotations


import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.registration import RegistrationPair
from dpcr_ros.geometry import invert_transform, make_transform, random_rotation, transform_points


def _sample_rectangle(rng: np.random.Generator, corner: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray,
                      density_per_m2: float) -> np.ndarray:
    area = np.linalg.norm(np.cross(edge_u, edge_v))
    count = max(1, int(area * density_per_m2))
    u, v = rng.random((2, count, 1))
    return corner + u * edge_u + v * edge_v


def _box_faces(rng: np.random.Generator, low: np.ndarray, size: np.ndarray, density: float) -> list[np.ndarray]:
    x, y, z = np.diag(size)
    faces = [(low, x, y), (low + z, x, y), (low, x, z), (low + y, x, z), (low, y, z), (low + x, y, z)]
    return [_sample_rectangle(rng, corner, u, v, density) for corner, u, v in faces]


def room_corner_points(layout_rng: np.random.Generator, sample_rng: np.random.Generator,
                       density_per_m2: float = 1500.0) -> np.ndarray:
    """Points on a 3 x 3 x 1.6 m room corner (floor and two walls) holding a few boxes and a shelf.

    ``layout_rng`` draws the boxes, ``sample_rng`` the surface samples: two calls with equal layout seeds and other
    sample seeds give two independent scans of one scene.
    """
    boxes = []
    for _ in range(7):
        size = layout_rng.uniform([0.2, 0.2, 0.15], [0.7, 0.6, 0.8])
        boxes.append((np.append(layout_rng.uniform(0.2, 3.0 - size[:2] - 0.1), 0.0), size))
    boxes.append((np.array([0.0, 1.2, 0.9]), np.array([0.35, 0.8, 0.05])))  # a shelf on one wall
    parts = [
        _sample_rectangle(sample_rng, np.zeros(3), np.array([3.0, 0, 0]), np.array([0, 3.0, 0]), density_per_m2),
        _sample_rectangle(sample_rng, np.zeros(3), np.array([3.0, 0, 0]), np.array([0, 0, 1.6]), density_per_m2),
        _sample_rectangle(sample_rng, np.zeros(3), np.array([0, 3.0, 0]), np.array([0, 0, 1.6]), density_per_m2),
    ]
    for low, size in boxes:
        parts += _box_faces(sample_rng, low, size, density_per_m2)
    return np.concatenate(parts)


def room_corner_pair(seed: int = 0, voxel_m: float = 0.05, noise_m: float = 0.004) -> RegistrationPair:
    """Two overlapping partial views (x < 2.0 m and x > 1.0 m of the room), independently sampled and noised,
    voxelised to ``voxel_m``; the source is expressed in its own frame, moved by a random pose."""
    rng = np.random.default_rng(seed + 7919)
    view_a = room_corner_points(np.random.default_rng(seed), rng)
    view_b = room_corner_points(np.random.default_rng(seed), rng)
    view_a = view_a[view_a[:, 0] < 2.0]
    view_b = view_b[view_b[:, 0] > 1.0]
    view_a = view_a + rng.normal(scale=noise_m, size=view_a.shape)
    view_b = view_b + rng.normal(scale=noise_m, size=view_b.shape)
    transform_gt = make_transform(random_rotation(rng), rng.uniform(-1.0, 1.0, 3))
    # The source frame is the world moved by inverse(transform_gt), so transform_gt maps source into the target.
    source = transform_points(invert_transform(transform_gt), view_a)
    return RegistrationPair(f"room_corner_{seed}", voxel_downsample(source, voxel_m),
                            voxel_downsample(view_b, voxel_m), transform_gt)
