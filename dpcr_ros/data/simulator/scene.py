"""The mesh scene the simulated sensors scan, the builder that makes it, and shape helpers the scenes share.

A Scene is triangle-mesh parts (z up, metres) with per-part dropout rates and the sensor path through it; ray
casting is open3d's RaycastingScene, single-threaded (``nthreads=1``) so that worker processes do not fight over
the cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scene:
    """A triangle-mesh scene (z up, metres) with per-part dropout rates and the sensor path through it.

    ``parts`` is a list of (vertices (V, 3) float32, triangles (F, 3) uint32, dropout in [0, 1]). The sensor path
    is defined by ``params`` (indoor: a loop, one lap = path parameter 0 to 1; outdoor: the road, start 0 to end 1);
    ``path_samples`` are positions along it (metres, scene frame).
    """

    kind: str
    parts: list
    path_samples: np.ndarray                  # (M, 3) positions the sensor path passes (for checks / plots)
    seed: int
    params: dict = field(default_factory=dict)
    _raycaster: object = field(default=None, repr=False, compare=False)
    _dropouts: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def triangle_count(self) -> int:
        return int(sum(len(part[1]) for part in self.parts))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays; returns (t_hit (N,) in units of |direction|, inf on a miss; unit normals (N, 3);
        per-ray dropout rate of the part hit (N,))."""
        import open3d as o3d

        if self._raycaster is None:
            raycaster = o3d.t.geometry.RaycastingScene()
            dropouts = []
            for vertices, triangles, dropout in self.parts:
                raycaster.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                        o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)))
                dropouts.append(dropout)
            self._raycaster, self._dropouts = raycaster, np.array(dropouts + [1.0])
        rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1).astype(np.float32)
        answer = self._raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t_hit = answer["t_hit"].numpy().astype(np.float64)
        normals = answer["primitive_normals"].numpy().astype(np.float64)
        geometry = answer["geometry_ids"].numpy().astype(np.int64)
        geometry = np.where((geometry >= 0) & (geometry < len(self.parts)), geometry, len(self.parts))
        return t_hit, normals, self._dropouts[geometry]

    def __getstate__(self):  # the open3d raycaster cannot be pickled (worker processes rebuild it)
        state = self.__dict__.copy()
        state["_raycaster"], state["_dropouts"] = None, None
        return state


class _MeshBuilder:
    """Collects triangle-mesh parts (boxes, cylinders, blobs, height fields)."""

    def __init__(self) -> None:
        self.parts: list = []

    def add(self, vertices: np.ndarray, triangles: np.ndarray, dropout: float = 0.0) -> None:
        self.parts.append((np.asarray(vertices, np.float32), np.asarray(triangles, np.uint32), float(dropout)))

    def box(self, center, size, yaw: float = 0.0, dropout: float = 0.0) -> None:
        """An axis-aligned box of ``size`` (x, y, z) metres centred at ``center``, turned by ``yaw`` rad about z."""
        corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
        vertices = corners * np.asarray(size, float)
        vertices = vertices @ _yaw_matrix(yaw).T + np.asarray(center, float)
        self.add(vertices, _BOX_TRIANGLES, dropout)

    def cylinder(self, base, radius: float, height: float, segments: int = 16, dropout: float = 0.0) -> None:
        """A closed vertical cylinder standing on ``base`` (x, y, z)."""
        angles = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(segments)], axis=1)
        vertices = np.concatenate([ring, ring + [0, 0, height], [[0, 0, 0], [0, 0, height]]]) + np.asarray(base)
        i = np.arange(segments)
        j = (i + 1) % segments
        bottom, top = 2 * segments, 2 * segments + 1
        triangles = np.concatenate([np.stack([i, j, i + segments], 1), np.stack([j, j + segments, i + segments], 1),
                                    np.stack([np.full(segments, bottom), j, i], 1),
                                    np.stack([np.full(segments, top), i + segments, j + segments], 1)])
        self.add(vertices, triangles, dropout)

    def blob(self, rng: np.random.Generator, center, radii, roughness: float = 0.25, dropout: float = 0.0) -> None:
        """An organic closed shape: an ellipsoid whose surface is displaced by smooth random bumps."""
        vertices, triangles = _unit_sphere()
        bumps = np.zeros(len(vertices))
        for _ in range(6):  # a few random low-order spherical "waves" make a smooth irregular surface
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            bumps += rng.uniform(-1, 1) * np.cos(rng.integers(1, 4) * np.arccos(np.clip(vertices @ axis, -1, 1))
                                                 + rng.uniform(0, 2 * np.pi))
        scale = 1.0 + roughness * bumps / 3.0
        self.add(vertices * scale[:, None] * np.asarray(radii, float) + np.asarray(center, float), triangles, dropout)

    def height_field(self, xs: np.ndarray, ys: np.ndarray, heights: np.ndarray, dropout: float = 0.0) -> None:
        """A ground surface z = heights[i, j] over the grid xs[i], ys[j]."""
        grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
        vertices = np.stack([grid_x, grid_y, heights], axis=-1).reshape(-1, 3)
        nx, ny = len(xs), len(ys)
        index = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
        triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        self.add(vertices, triangles, dropout)


_BOX_TRIANGLES = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                           [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
_SPHERE_CACHE: dict = {}


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    if "sphere" not in _SPHERE_CACHE:
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=10)
        _SPHERE_CACHE["sphere"] = (np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy())
    return _SPHERE_CACHE["sphere"]


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _smooth_wave(rng: np.random.Generator, terms: int = 3, max_frequency: float = 3.0):
    """A random smooth periodic function on [0, 1) with values roughly in [-1, 1] (a short Fourier series)."""
    frequencies = rng.integers(1, int(max_frequency) + 1, size=terms)
    phases = rng.uniform(0, 2 * np.pi, size=terms)
    amplitudes = rng.uniform(0.3, 1.0, size=terms) / terms

    def wave(u):
        u = np.asarray(u, float)[..., None]
        return np.sum(amplitudes * np.sin(2 * np.pi * frequencies * u + phases), axis=-1)

    return wave


def _look_rotation(forward: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera -> scene rotation of an optical frame (x right, y down, z forward) looking along ``forward``."""
    z_axis = forward / np.linalg.norm(forward)
    x_axis = np.cross(z_axis, up)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=1)


@dataclass
class _Footprints:
    """Occupied discs on the floor plan, so furniture neither collides nor blocks the camera path."""

    centers: list = field(default_factory=list)
    radii: list = field(default_factory=list)

    def free(self, center, radius: float) -> bool:
        return all(np.hypot(*(np.asarray(center) - c)) > radius + r for c, r in zip(self.centers, self.radii))

    def take(self, center, radius: float) -> None:
        self.centers.append(np.asarray(center, float))
        self.radii.append(radius)
