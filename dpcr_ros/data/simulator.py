"""Procedural scenes scanned by simulated sensors: training scans with exact poses and viewpoints.

3DMatch cannot be downloaded here, so the Decision PCR dataset (paper Sec. 3.2, ALGORITHMS.md section 5) is built
from scans of procedural scenes instead:

* indoor scenes: rooms of varied size (walls with doors and windows, floor, ceiling, wall fixtures) furnished with
  cabinets, tables, desks, shelves, chairs, sofas, beds, cylinders, organic "blobs" (plants, cushions, bags) and
  clutter; scanned by a hand-held RGB-D camera (Kinect-like pinhole, fx = 585 at 640 x 480) moving along a smooth
  trajectory. A stretch of frames is fused into one fragment expressed in the frame of its FIRST camera, like a
  3DMatch fragment (ALGORITHMS.md section 3: its viewpoint is the origin looking along +z).
* outdoor scenes: a road through ground with relief, building facades with fixtures, trees, bushes, poles, parked
  cars; scanned by a spinning LiDAR (HDL-64E-like by default) driven along the road; one fragment is one scan in the
  sensor frame (x forward, y left, z up), like a KITTI scan.

Sensor effects: Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, disparity quantisation (1/8
pixel, i.e. a depth step of 2.85e-3 z^2 m), random dropout, grazing-angle dropout, per-object dropout (dark or
shiny materials, foliage), range limits; LiDAR range noise and 2 mm range quantisation.

Everything is deterministic for a seed: scenes, trajectories and sensor noise draw from numpy Generators only.
Ray casting is open3d's RaycastingScene, single-threaded (``nthreads=1``) so that worker processes do not fight
over the cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.overlap import INDOOR_OVERLAP_DISTANCE_M, OUTDOOR_OVERLAP_DISTANCE_M, overlap_ratio
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import invert_transform, transform_points

SCENE_KINDS = ("indoor", "outdoor")
OUTDOOR_LANE_OFFSET_M = 3.5  # a drive the other way is one lane over


# ----------------------------------------------------------------------------------------------------------- sensors
@dataclass(frozen=True)
class PinholeCamera:
    """A Kinect-like depth camera. ``stride`` casts one ray per ``stride`` pixels in each direction (speed).

    Ranges are depths along the optical axis in metres.
    """

    width: int = 640
    height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    min_range_m: float = 0.8   # Kinect v1's default near limit; 3DMatch fragments keep 0.8 - 3.5 m
    max_range_m: float = 3.5
    stride: int = 4

    def as_dict(self) -> dict:
        return {"model": "pinhole", "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "min_range_m": self.min_range_m, "max_range_m": self.max_range_m}


@dataclass(frozen=True)
class SpinningLidar:
    """A spinning multi-beam LiDAR (HDL-64E-like defaults: 64 beams from +2 to -24.8 deg, 360 deg azimuth)."""

    beams: int = 64
    azimuth_steps: int = 1800
    elevation_min_deg: float = -24.8
    elevation_max_deg: float = 2.0
    min_range_m: float = 2.5
    max_range_m: float = 100.0

    def as_dict(self) -> dict:
        return {"model": "spherical", "beams": self.beams, "azimuth_steps": self.azimuth_steps,
                "elevation_min_deg": self.elevation_min_deg, "elevation_max_deg": self.elevation_max_deg,
                "min_range_m": self.min_range_m, "max_range_m": self.max_range_m}


# Spinning LiDARs that ROS users drive with (vertical field of view and azimuth resolution at 10 Hz from the
# makers' data sheets): Velodyne VLP-16, HDL-32E, HDL-64E (KITTI) and a 128-beam Ouster OS1-128.
LIDAR_MODELS = {
    "vlp16": SpinningLidar(beams=16, azimuth_steps=1800, elevation_min_deg=-15.0, elevation_max_deg=15.0,
                           min_range_m=1.0, max_range_m=100.0),
    "hdl32": SpinningLidar(beams=32, azimuth_steps=2170, elevation_min_deg=-30.67, elevation_max_deg=10.67,
                           min_range_m=1.0, max_range_m=100.0),
    "hdl64": SpinningLidar(),
    "os128": SpinningLidar(beams=128, azimuth_steps=1024, elevation_min_deg=-22.5, elevation_max_deg=22.5,
                           min_range_m=0.8, max_range_m=120.0),
}


@dataclass(frozen=True)
class SensorEffects:
    """Noise and missing returns. Depth noise sigma(z) = a + b (z - z0)^2 metres (Kinect-like; LiDAR: a only)."""

    noise_a_m: float = 0.0012
    noise_b_per_m: float = 0.0019
    noise_z0_m: float = 0.4
    disparity_step: float = 2.85e-3  # depth step = disparity_step * z^2 m (1/8 px disparity, f b = 43.9 px m)
    range_step_m: float = 0.0        # LiDAR range quantisation
    dropout: float = 0.03            # random missing returns
    grazing_start_deg: float = 70.0  # incidence angle where grazing dropout starts ...
    grazing_full_deg: float = 85.0   # ... and where no return survives

    @classmethod
    def kinect(cls) -> "SensorEffects":
        return cls()

    @classmethod
    def lidar(cls) -> "SensorEffects":
        # HDL-64E: ~2 cm range accuracy, 2 mm range resolution; almost no grazing losses before 80 deg
        return cls(noise_a_m=0.02, noise_b_per_m=0.0, disparity_step=0.0, range_step_m=0.002, dropout=0.05,
                   grazing_start_deg=80.0, grazing_full_deg=89.0)


# ------------------------------------------------------------------------------------------------------------ scenes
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


# ---------------------------------------------------------------------------------------------------- indoor scenes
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


def make_indoor_scene(seed: int) -> Scene:
    """A furnished room of random size, with its own hand-held camera path (an outward-looking loop)."""
    rng = np.random.default_rng([seed, 1])
    width, depth, height = rng.uniform(3.2, 8.0), rng.uniform(3.2, 9.0), rng.uniform(2.4, 3.2)
    mesh = _MeshBuilder()
    mesh.box([width / 2, depth / 2, -0.05], [width + 0.4, depth + 0.4, 0.1])           # floor
    mesh.box([width / 2, depth / 2, height + 0.05], [width + 0.4, depth + 0.4, 0.1])   # ceiling

    # camera loop: an ellipse around the room centre; furniture keeps clear of it
    # a small loop keeps the camera 1.5 - 4 m from what it looks at, as in 3DMatch (median depth ~2 m)
    semi_x = max(0.25, rng.uniform(0.05, 0.2) * width)
    semi_y = max(0.25, rng.uniform(0.05, 0.2) * depth)
    angles = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    wobble = 0.15
    loop = np.stack([width / 2 + semi_x * np.cos(angles), depth / 2 + semi_y * np.sin(angles)], axis=1)
    footprints = _Footprints()
    for point in loop:
        footprints.take(point, 0.35 + wobble)

    doors = _walls(mesh, rng, width, depth, height, footprints)
    if rng.random() < 0.3:  # a partial partition wall makes an L-shaped or two-part room
        along_x = rng.random() < 0.5
        length = rng.uniform(0.8, 0.45 * (width if along_x else depth))
        if along_x:
            center = [rng.choice([length / 2, width - length / 2]), depth * rng.choice([0.2, 0.8])]
            size = [length, 0.1, height]
        else:
            center = [width * rng.choice([0.2, 0.8]), rng.choice([length / 2, depth - length / 2])]
            size = [0.1, length, height]
        if footprints.free(center, 0.5 * length):
            mesh.box([center[0], center[1], height / 2], size)
            footprints.take(center, 0.5 * length)
    _ceiling_fixtures(mesh, rng, width, depth, height)

    tops: list = []  # surfaces (center xy, z, half extents, yaw) where clutter can stand
    for _ in range(int(rng.integers(0, 3))):  # kitchen / office counters: runs of cabinets along a wall
        _counter(mesh, rng, width, depth, height, footprints, doors, tops)
    # clutter density varies per scene: sparse, planar rooms are where FPFH fails most (hard negatives)
    density = float(rng.uniform(0.2, 1.0))
    wanted = int(round(density * rng.integers(12, 32)))
    for _ in range(wanted * 4):
        if wanted == 0:
            break
        kind = rng.choice(["cabinet", "table", "desk", "shelf", "chair", "sofa", "bed", "cylinder", "blob", "box"],
                          p=[0.14, 0.12, 0.1, 0.12, 0.14, 0.06, 0.04, 0.1, 0.1, 0.08])
        if _place_furniture(mesh, rng, kind, width, depth, height, footprints, doors, tops):
            wanted -= 1
    for center, z, half, yaw in tops:  # clutter on tables, desks and shelf boards
        for _ in range(int(rng.integers(0, 1 + round(6 * density)))):
            local = rng.uniform(-1, 1, 2) * np.maximum(np.asarray(half) - 0.08, 0.0)
            xy = np.asarray(center) + _yaw_matrix(yaw)[:2, :2] @ local
            _clutter_item(mesh, rng, [xy[0], xy[1], z])
    for _ in range(int(rng.integers(0, 1 + round(7 * density)))):  # clutter on the floor
        xy = [rng.uniform(0.3, width - 0.3), rng.uniform(0.3, depth - 0.3)]
        if footprints.free(xy, 0.15):
            footprints.take(xy, 0.15)
            _clutter_item(mesh, rng, [xy[0], xy[1], 0.0], scale=1.5)

    params = {"kind": "indoor", "width_m": width, "depth_m": depth, "height_m": height, "clutter_density": density,
              "loop_semi_axes_m": [semi_x, semi_y]}
    camera_height = rng.uniform(1.2, 1.7)
    params.update(_indoor_path_params(rng, camera_height))
    samples = np.concatenate([loop, np.full((len(loop), 1), camera_height)], axis=1)
    return Scene(kind="indoor", parts=mesh.parts, path_samples=samples, seed=seed, params=params)


def _walls(mesh: _MeshBuilder, rng, width, depth, height, footprints) -> list:
    """Four walls with doors and windows (holes; a door may open onto a corridor wall), plus wall fixtures."""
    doors = []
    thickness = 0.1
    walls = [((0, 0), (width, 0), (0, 1)), ((width, 0), (width, depth), (-1, 0)),
             ((width, depth), (0, depth), (0, -1)), ((0, depth), (0, 0), (1, 0))]
    for start, stop, inward in walls:
        start, stop, inward = np.array(start, float), np.array(stop, float), np.array(inward, float)
        length = np.linalg.norm(stop - start)
        direction = (stop - start) / length
        yaw = math.atan2(direction[1], direction[0])
        openings = []  # (from, to, bottom, top) along the wall, metres
        position = rng.uniform(0.3, 1.0)
        while position < length - 1.2:
            kind = rng.choice(["door", "window", "none"], p=[0.2, 0.2, 0.6])
            span = rng.uniform(0.8, 1.0) if kind == "door" else rng.uniform(0.6, 1.5)
            if kind != "none" and position + span < length - 0.3:
                bottom, top = (0.0, rng.uniform(2.0, min(2.2, height - 0.1))) if kind == "door" else \
                    (rng.uniform(0.7, 1.0), rng.uniform(1.8, min(2.3, height - 0.15)))
                openings.append((position, position + span, bottom, top))
                if kind == "door":
                    doors.append(start + direction * (position + span / 2))
                    center = start + direction * (position + span / 2) + inward * 0.3
                    footprints.take(center, 0.55)
                    if rng.random() < 0.6:  # a corridor wall seen through the door
                        behind = start + direction * (position + span / 2) - inward * rng.uniform(1.0, 2.0)
                        mesh.box([behind[0], behind[1], height / 2], [span + 2.0, 0.1, height], yaw)
                position += span
            position += rng.uniform(0.4, 2.0)
        # solid wall pieces between the openings: full-height columns, and lintels / sills over / under openings
        edges = [0.0] + [v for o in openings for v in o[:2]] + [length]
        for a, b in zip(edges[0::2], edges[1::2]):
            if b - a > 1e-3:
                center = start + direction * (a + b) / 2 - inward * thickness / 2
                mesh.box([center[0], center[1], height / 2], [b - a, thickness, height], yaw)
        for a, b, bottom, top in openings:
            center = start + direction * (a + b) / 2 - inward * thickness / 2
            if bottom > 0:
                mesh.box([center[0], center[1], bottom / 2], [b - a, thickness, bottom], yaw)
            mesh.box([center[0], center[1], (top + height) / 2], [b - a, thickness, height - top], yaw)
            frame = start + direction * (a + b) / 2 + inward * 0.01  # door / window frame
            for edge in (a, b):
                post = start + direction * edge + inward * 0.01
                mesh.box([post[0], post[1], (bottom + top) / 2], [0.05, 0.04, top - bottom], yaw)
            mesh.box([frame[0], frame[1], top], [b - a + 0.05, 0.04, 0.05], yaw)
        # fixtures: skirting board, pictures / boards, radiators, wall cabinets, switches
        skirting = start + direction * length / 2 + inward * 0.01
        if rng.random() < 0.6:
            mesh.box([skirting[0], skirting[1], 0.04], [length, 0.02, 0.08], yaw)
        for _ in range(int(rng.integers(0, 4))):
            along = rng.uniform(0.4, length - 0.4)
            if any(a - 0.3 < along < b + 0.3 for a, b, _, _ in openings):
                continue
            item = rng.choice(["picture", "radiator", "wall_cabinet", "switch"])
            size = {"picture": [rng.uniform(0.3, 1.2), rng.uniform(0.02, 0.05), rng.uniform(0.3, 0.9)],
                    "radiator": [rng.uniform(0.6, 1.4), rng.uniform(0.08, 0.12), rng.uniform(0.4, 0.6)],
                    "wall_cabinet": [rng.uniform(0.5, 1.5), rng.uniform(0.3, 0.4), rng.uniform(0.5, 0.8)],
                    "switch": [0.08, 0.02, 0.08]}[item]
            z = {"picture": rng.uniform(1.2, 1.8), "radiator": 0.45, "wall_cabinet": rng.uniform(1.6, 2.0),
                 "switch": 1.1}[item]
            center = start + direction * along + inward * size[1] / 2
            mesh.box([center[0], center[1], z], size, yaw, dropout=0.5 if item == "picture" and rng.random() < 0.3
                     else 0.0)
    return doors


def _ceiling_fixtures(mesh: _MeshBuilder, rng, width, depth, height) -> None:
    for _ in range(int(rng.integers(0, 5))):  # lamps and beams
        xy = [rng.uniform(0.5, width - 0.5), rng.uniform(0.5, depth - 0.5)]
        if rng.random() < 0.5:
            mesh.box([xy[0], xy[1], height - 0.03], [rng.uniform(0.3, 1.2), rng.uniform(0.2, 0.6), 0.06])
        else:
            mesh.cylinder([xy[0], xy[1], height - 0.3], rng.uniform(0.1, 0.25), 0.2, dropout=0.3)
            mesh.cylinder([xy[0], xy[1], height - 0.1], 0.01, 0.1)


def _place_furniture(mesh: _MeshBuilder, rng, kind: str, width, depth, height, footprints, doors, tops) -> bool:
    """Try to place one piece of furniture; returns whether it fit."""
    size = {"cabinet": [rng.uniform(0.4, 1.4), rng.uniform(0.35, 0.65), rng.uniform(0.5, 2.1)],
            "table": [rng.uniform(0.7, 1.9), rng.uniform(0.6, 1.1), rng.uniform(0.68, 0.78)],
            "desk": [rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.8), rng.uniform(0.7, 0.76)],
            "shelf": [rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.45), rng.uniform(0.8, 2.2)],
            "chair": [0.45, 0.45, 0.45],
            "sofa": [rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0), 0.45],
            "bed": [rng.uniform(1.0, 1.8), rng.uniform(1.9, 2.1), 0.5],
            "cylinder": [0.0, 0.0, 0.0], "blob": [0.0, 0.0, 0.0],
            "box": [rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.7), rng.uniform(0.15, 0.7)]}[kind]
    radius = 0.5 * math.hypot(size[0], size[1]) if kind not in ("cylinder", "blob") else rng.uniform(0.1, 0.45)
    if rng.random() < 0.6 and kind not in ("blob",):  # against a wall, back to it
        wall = int(rng.integers(4))
        offset = size[1] / 2 + 0.02 if kind not in ("cylinder",) else radius + 0.02
        along = rng.uniform(radius, (width if wall % 2 == 0 else depth) - radius)
        center, yaw = [(along, offset), (width - offset, along), (width - along, depth - offset),
                       (offset, depth - along)][wall], [0.0, np.pi / 2, np.pi, -np.pi / 2][wall]
        check_radius = min(radius, max(size[1] / 2, 0.2))  # a wall-aligned piece only reaches into the room by depth
    else:
        center = (rng.uniform(radius + 0.1, width - radius - 0.1), rng.uniform(radius + 0.1, depth - radius - 0.1))
        yaw = rng.uniform(-np.pi, np.pi)
        check_radius = radius
    if not footprints.free(center, check_radius) or any(np.hypot(*(np.asarray(center) - d)) < radius + 0.6
                                                         for d in doors):
        return False
    footprints.take(center, check_radius)
    x, y = center
    rot = _yaw_matrix(yaw)[:2, :2]

    def at(local_x: float, local_y: float) -> list:
        offset = rot @ np.array([local_x, local_y])
        return [x + offset[0], y + offset[1]]

    dark = 0.6 if rng.random() < 0.1 else 0.0  # black / shiny surfaces often return nothing to a Kinect
    sx, sy, sz = size
    if kind == "cabinet" or kind == "box":
        mesh.box([x, y, sz / 2], size, yaw, dark)
        if kind == "cabinet" and rng.random() < 0.7:  # doors / drawer fronts and handles
            rows = int(rng.integers(1, 4))
            for r in range(rows):
                z = sz * (r + 0.5) / rows
                mesh.box(at(0.0, -sy / 2 - 0.01) + [z], [sx - 0.04, 0.02, sz / rows - 0.03], yaw)
                mesh.box(at(0.0, -sy / 2 - 0.03) + [z], [min(0.15, sx / 3), 0.02, 0.02], yaw)
        tops.append((center, sz, [sx / 2, sy / 2], yaw))
    elif kind in ("table", "desk"):
        thickness = rng.uniform(0.025, 0.05)
        mesh.box([x, y, sz - thickness / 2], [sx, sy, thickness], yaw, dark)
        leg = rng.uniform(0.03, 0.06)
        round_legs = rng.random() < 0.4
        for lx, ly in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            foot = at(lx * (sx / 2 - leg), ly * (sy / 2 - leg))
            if round_legs:
                mesh.cylinder(foot + [0.0], leg / 2, sz - thickness, segments=8)
            else:
                mesh.box(foot + [(sz - thickness) / 2], [leg, leg, sz - thickness], yaw)
        if kind == "desk":
            mesh.box(at(sx / 2 - 0.22, 0.0) + [sz / 2 - 0.05], [0.4, sy - 0.06, sz - 0.12], yaw)  # drawers
            if rng.random() < 0.7:  # a monitor
                mesh.box(at(0.0, sy / 4) + [sz + 0.25], [rng.uniform(0.45, 0.7), 0.03, rng.uniform(0.3, 0.4)], yaw,
                         0.7)
                mesh.box(at(0.0, sy / 4 + 0.05) + [sz + 0.05], [0.2, 0.15, 0.02], yaw)
        tops.append((center, sz, [sx / 2, sy / 2], yaw))
    elif kind == "shelf":
        board = 0.025
        for side in (-1, 1):
            mesh.box(at(side * (sx / 2 - board / 2), 0.0) + [sz / 2], [board, sy, sz], yaw)
        if rng.random() < 0.7:
            mesh.box(at(0.0, sy / 2 - 0.005) + [sz / 2], [sx, 0.01, sz], yaw)
        levels = int(rng.integers(3, 7))
        for level in range(levels):
            z = 0.05 + (sz - 0.05) * level / (levels - 1)
            mesh.box([x, y, z], [sx - 2 * board, sy, board], yaw)
            tops.append((center, z + board / 2, [sx / 2 - board, sy / 2], yaw))
    elif kind == "chair":
        seat = rng.uniform(0.42, 0.5)
        mesh.box([x, y, seat], [sx, sy, 0.04], yaw, dark)
        mesh.box(at(0.0, sy / 2 - 0.02) + [seat + 0.25], [sx, 0.03, rng.uniform(0.3, 0.5)], yaw, dark)
        for lx, ly in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            mesh.box(at(lx * (sx / 2 - 0.03), ly * (sy / 2 - 0.03)) + [seat / 2], [0.03, 0.03, seat], yaw)
    elif kind == "sofa":
        mesh.box([x, y, 0.22], [sx, sy, 0.44], yaw, dark)
        mesh.box(at(0.0, sy / 2 - 0.1) + [0.6], [sx, 0.2, 0.35], yaw, dark)
        for side in (-1, 1):
            mesh.box(at(side * (sx / 2 - 0.1), 0.0) + [0.55], [0.2, sy, 0.25], yaw, dark)
        for _ in range(int(rng.integers(0, 3))):  # cushions
            mesh.blob(rng, at(rng.uniform(-sx / 3, sx / 3), sy / 4) + [0.6], [0.2, 0.08, 0.18], 0.2)
    elif kind == "bed":
        mesh.box([x, y, 0.25], [sx, sy, 0.5], yaw)
        mesh.box(at(0.0, sy / 2 + 0.03) + [0.5], [sx, 0.06, 1.0], yaw)
        mesh.blob(rng, at(0.0, sy / 2 - 0.3) + [0.55], [sx / 3, 0.2, 0.08], 0.2)  # pillow
    elif kind == "cylinder":  # bins, pillars, drums, floor lamps
        mesh.cylinder([x, y, 0.0], radius, rng.uniform(0.3, min(2.0, height)), segments=20, dropout=dark)
    elif kind == "blob":  # plants in pots, bags, bean bags
        pot = rng.uniform(0.2, 0.5)
        mesh.cylinder([x, y, 0.0], radius * 0.6, pot, segments=14)
        mesh.blob(rng, [x, y, pot + radius], [radius, radius, radius * rng.uniform(0.8, 2.0)], 0.5,
                  dropout=rng.uniform(0.0, 0.3))
    return True


def _counter(mesh: _MeshBuilder, rng, width, depth, height, footprints, doors, tops) -> None:
    """A run of base cabinets with a worktop (and often wall cabinets above) along one wall."""
    wall = int(rng.integers(4))
    wall_length = width if wall % 2 == 0 else depth
    run = rng.uniform(1.2, min(4.0, wall_length - 0.4))
    along = rng.uniform(run / 2 + 0.1, wall_length - run / 2 - 0.1)
    counter_depth, counter_height = rng.uniform(0.55, 0.65), rng.uniform(0.85, 0.95)
    offset = counter_depth / 2 + 0.01
    center, yaw = [(along, offset), (width - offset, along), (width - along, depth - offset),
                   (offset, depth - along)][wall], [0.0, np.pi / 2, np.pi, -np.pi / 2][wall]
    # the run is a chain of discs along the wall for the free-space check
    direction = np.array([math.cos(yaw), math.sin(yaw)])
    discs = [np.asarray(center) + direction * d for d in np.arange(-run / 2, run / 2 + 1e-6, counter_depth)]
    if not all(footprints.free(d, counter_depth / 2) for d in discs) or any(
            np.hypot(*(d - door)) < 0.9 for d in discs for door in doors):
        return
    for d in discs:
        footprints.take(d, counter_depth / 2)
    rot = _yaw_matrix(yaw)
    mesh.box([center[0], center[1], (counter_height - 0.04) / 2], [run, counter_depth - 0.04, counter_height - 0.04],
             yaw)
    front = -counter_depth / 2 - 0.005
    units = max(1, int(run / rng.uniform(0.4, 0.8)))
    for unit in range(units):  # doors with gaps between them, handles
        x_local = -run / 2 + (unit + 0.5) * run / units
        door = np.asarray(center) + (rot[:2, :2] @ np.array([x_local, front]))
        mesh.box([door[0], door[1], counter_height / 2], [run / units - 0.01, 0.02, counter_height - 0.15], yaw)
        handle = np.asarray(center) + (rot[:2, :2] @ np.array([x_local, front - 0.02]))
        mesh.box([handle[0], handle[1], counter_height - 0.15], [0.12, 0.02, 0.02], yaw)
    top = np.asarray(center) + rot[:2, :2] @ np.array([0.0, -0.02])
    mesh.box([top[0], top[1], counter_height - 0.02], [run + 0.02, counter_depth + 0.04, 0.04], yaw)
    tops.append((tuple(center), counter_height, [run / 2, counter_depth / 2], yaw))
    if rng.random() < 0.7:
        upper = np.asarray(center) + rot[:2, :2] @ np.array([0.0, 0.15])
        mesh.box([upper[0], upper[1], counter_height + 0.95], [run * rng.uniform(0.6, 1.0), 0.33, 0.7], yaw)
    if rng.random() < 0.5:  # a sink or a hob: a recess is not possible with boxes, so a raised block / tap
        spot = np.asarray(center) + rot[:2, :2] @ np.array([rng.uniform(-run / 3, run / 3), 0.1])
        mesh.cylinder([spot[0], spot[1], counter_height], 0.015, 0.3, segments=8)
        mesh.box([spot[0], spot[1], counter_height + 0.3], [0.03, 0.2, 0.03], yaw)


def _clutter_item(mesh: _MeshBuilder, rng, base, scale: float = 1.0) -> None:
    """A small object standing on ``base``: box (book, carton), cylinder (cup, bottle, can) or blob (bag, toy)."""
    kind = rng.choice(["box", "cylinder", "blob"], p=[0.45, 0.35, 0.2])
    if kind == "box":
        size = rng.uniform([0.05, 0.05, 0.03], [0.35, 0.3, 0.3]) * scale
        mesh.box([base[0], base[1], base[2] + size[2] / 2], size, rng.uniform(-np.pi, np.pi))
    elif kind == "cylinder":
        mesh.cylinder(base, rng.uniform(0.03, 0.08) * scale, rng.uniform(0.08, 0.35) * scale, segments=12,
                      dropout=0.5 if rng.random() < 0.2 else 0.0)  # glass / metal
    else:
        radius = rng.uniform(0.05, 0.15) * scale
        mesh.blob(rng, [base[0], base[1], base[2] + radius * 0.8], [radius, radius * rng.uniform(0.6, 1.2),
                                                                     radius * rng.uniform(0.5, 1.0)], 0.3)


def _indoor_path_params(rng, camera_height: float) -> dict:
    return {"camera_height_m": camera_height, "wave_seeds": rng.integers(0, 2**31, size=5).tolist(),
            "yaw_wobble_rad": rng.uniform(0.2, 0.7), "pitch_mean_rad": -rng.uniform(0.25, 0.6),
            "pitch_wobble_rad": rng.uniform(0.05, 0.2), "height_wobble_m": rng.uniform(0.0, 0.2),
            "roll_wobble_rad": rng.uniform(0.0, 0.08), "sensor_variation": _sensor_variation(rng)}


def _sensor_variation(rng) -> dict:
    """Per-scene sensor differences (3DMatch mixes Kinect v1, Structure sensor, RealSense and Xtion scenes)."""
    return {"noise_scale": float(rng.uniform(0.7, 1.6)), "dropout": float(rng.uniform(0.01, 0.08)),
            "step_scale": float(rng.uniform(0.8, 1.25)), "grazing_start_deg": float(rng.uniform(60.0, 75.0))}


def _scene_effects(scene: Scene, effects: SensorEffects) -> SensorEffects:
    """``effects`` adjusted by the scene's sensor variation (none for scenes without one)."""
    variation = scene.params.get("sensor_variation")
    if not variation:
        return effects
    return replace(effects, noise_a_m=effects.noise_a_m * variation["noise_scale"],
                   noise_b_per_m=effects.noise_b_per_m * variation["noise_scale"], dropout=variation["dropout"],
                   disparity_step=effects.disparity_step * variation["step_scale"],
                   range_step_m=effects.range_step_m * variation["step_scale"],
                   grazing_start_deg=min(variation["grazing_start_deg"], effects.grazing_full_deg - 1.0))


def _indoor_camera_poses(scene: Scene, u: np.ndarray) -> np.ndarray:
    """Camera -> scene poses along the indoor loop at path parameters ``u`` (one lap = 1)."""
    p = scene.params
    waves = [_smooth_wave(np.random.default_rng(s), terms=3, max_frequency=5) for s in p["wave_seeds"]]
    angle = 2 * np.pi * np.asarray(u, float)
    semi_x, semi_y = p["loop_semi_axes_m"]
    radial = 1.0 + 0.3 * waves[3](u)
    x = p["width_m"] / 2 + semi_x * radial * np.cos(angle)
    y = p["depth_m"] / 2 + semi_y * radial * np.sin(angle)
    z = p["camera_height_m"] + p["height_wobble_m"] * waves[2](u)
    u = np.asarray(u, float)
    yaw = angle + p["yaw_wobble_rad"] * 2 * waves[0](u)  # looking outwards, towards walls and furniture
    pitch = p["pitch_mean_rad"] + p["pitch_wobble_rad"] * 2 * waves[1](u)
    poses = np.tile(np.eye(4), (len(angle), 1, 1))
    for k in range(len(angle)):
        forward = np.array([math.cos(yaw[k]) * math.cos(pitch[k]), math.sin(yaw[k]) * math.cos(pitch[k]),
                            math.sin(pitch[k])])
        roll = p.get("roll_wobble_rad", 0.0) * 2 * waves[4](u[k]) if len(waves) > 4 else 0.0
        c, s_ = math.cos(roll), math.sin(roll)
        poses[k, :3, :3] = _look_rotation(forward) @ np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        poses[k, :3, 3] = [x[k], y[k], z[k]]
    return poses


# --------------------------------------------------------------------------------------------------- outdoor scenes
# Places a LiDAR drives through, as the share of roadside segments that are buildings / trees / open ground /
# car parks, and the buildings' frontage, setback and height ranges (m).
OUTDOOR_STYLES = {
    "street": {"segments": (0.5, 0.35, 0.15, 0.0), "frontage": (8, 25), "setback": (3, 12), "height": (4, 20)},
    "suburb": {"segments": (0.45, 0.45, 0.1, 0.0), "frontage": (8, 14), "setback": (6, 16), "height": (3, 8)},
    "campus": {"segments": (0.35, 0.3, 0.25, 0.1), "frontage": (20, 45), "setback": (12, 30), "height": (8, 25)},
    "parking": {"segments": (0.2, 0.15, 0.15, 0.5), "frontage": (15, 40), "setback": (20, 35), "height": (4, 12)},
}


def make_outdoor_scene(seed: int, style: str | None = None) -> Scene:
    """A road through rolling ground with buildings, trees, bushes, poles and parked cars beside it.

    ``style`` (one of OUTDOOR_STYLES; default drawn from the seed) sets what lines the road: a city street, a
    suburb of small houses, a campus of large buildings with lawns, or car parks with rows of parked cars."""
    rng = np.random.default_rng([seed, 2])
    if style is None:
        style = str(np.random.default_rng([seed, 5]).choice(list(OUTDOOR_STYLES)))
    if style not in OUTDOOR_STYLES:
        raise DpcrError(f"unknown outdoor style {style!r} (use one of {tuple(OUTDOOR_STYLES)})")
    look = OUTDOOR_STYLES[style]
    length = rng.uniform(80.0, 160.0)
    amplitude, wavelength, phase = rng.uniform(0, 12), rng.uniform(100, 250), rng.uniform(0, 2 * np.pi)
    slope = rng.uniform(-0.03, 0.03)

    def road_y(x):
        return amplitude * np.sin(2 * np.pi * np.asarray(x) / wavelength + phase)

    bumps = [(rng.uniform(-length / 2 - 40, length / 2 + 40), rng.uniform(-50, 50), rng.uniform(-2.5, 2.5),
              rng.uniform(5, 20)) for _ in range(int(rng.integers(5, 20)))]

    def ground(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        relief = sum(h * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * s ** 2)) for bx, by, h, s in bumps)
        off_road = np.clip((np.abs(y - road_y(x)) - 5.0) / 12.0, 0.0, 1.0)
        return slope * x + relief * off_road

    mesh = _MeshBuilder()
    xs = np.arange(-length / 2 - 50, length / 2 + 50.01, 2.0)
    ys = np.arange(-60, 60.01, 2.0)
    grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
    mesh.height_field(xs, ys, ground(grid_x, grid_y) - 0.0)
    road_half_width = rng.uniform(3.5, 7.0)
    for x in np.arange(-length / 2 - 50, length / 2 + 50, 4.0):  # curbs along both road edges
        yaw = math.atan2(road_y(x + 4) - road_y(x), 4.0)
        for side in (-1, 1):
            y = road_y(x + 2) + side * road_half_width
            mesh.box([x + 2, y, ground(x + 2, y) + 0.05], [4.05, 0.3, 0.2], yaw)

    for side in (-1, 1):
        x = -length / 2 - 50
        while x < length / 2 + 50:
            segment = rng.uniform(10, 40)
            use = rng.choice(["buildings", "trees", "open", "parking"], p=look["segments"])
            if use == "buildings":
                _building_row(mesh, rng, x, x + segment, side, road_y, ground, road_half_width, look)
            elif use == "parking":
                _car_park(mesh, rng, x, x + segment, side, road_y, ground, road_half_width)
            elif use == "trees":
                for _ in range(int(segment / rng.uniform(3, 8))):
                    tx = rng.uniform(x, x + segment)
                    ty = road_y(tx) + side * rng.uniform(road_half_width + 2, road_half_width + 25)
                    _tree(mesh, rng, [tx, ty, ground(tx, ty)])
            x += segment
        for x in np.arange(-length / 2 - 40, length / 2 + 40, rng.uniform(15, 40)):  # poles, lamps and signs
            px = x + rng.uniform(-3, 3)
            py = road_y(px) + side * (road_half_width + rng.uniform(0.5, 1.5))
            height = rng.uniform(3, 9)
            mesh.cylinder([px, py, ground(px, py)], rng.uniform(0.06, 0.15), height, segments=10)
            if rng.random() < 0.5:
                mesh.box([px, py - side * 0.7, ground(px, py) + height], [0.2, 1.4, 0.15])
            elif rng.random() < 0.5:
                mesh.box([px, py, ground(px, py) + height * 0.7], [0.05, 0.7, 0.6])
        for x in np.arange(-length / 2 - 40, length / 2 + 40, 5.0):  # parked cars
            if rng.random() < 0.3:
                cx = x + rng.uniform(-1, 1)
                cy = road_y(cx) + side * (road_half_width - 1.2)
                _car(mesh, rng, [cx, cy, ground(cx, cy)], math.atan2(road_y(cx + 1) - road_y(cx), 1.0))
        for _ in range(int(rng.integers(5, 25))):  # bushes, hedges, rocks
            bx = rng.uniform(-length / 2 - 40, length / 2 + 40)
            by = road_y(bx) + side * rng.uniform(road_half_width + 1, road_half_width + 20)
            r = rng.uniform(0.3, 1.5)
            mesh.blob(rng, [bx, by, ground(bx, by) + r * 0.5], [r * rng.uniform(1, 2.5), r, r * 0.8], 0.4,
                      dropout=rng.uniform(0.1, 0.4))
    variation = {"noise_scale": float(rng.uniform(0.5, 1.5)), "dropout": float(rng.uniform(0.02, 0.1)),
                 "step_scale": 1.0, "grazing_start_deg": float(rng.uniform(75.0, 85.0))}
    params = {"kind": "outdoor", "style": style, "sensor_variation": variation, "length_m": length,
              "road_amplitude_m": amplitude, "road_wavelength_m": wavelength, "road_phase_rad": phase, "ground_slope": slope, "bumps": bumps, "sensor_height_m": 1.73}
    path_x = np.linspace(-length / 2, length / 2, 100)
    samples = np.stack([path_x, road_y(path_x), ground(path_x, road_y(path_x)) + 1.73], axis=1)
    return Scene(kind="outdoor", parts=mesh.parts, path_samples=samples, seed=seed, params=params)


def _building_row(mesh: _MeshBuilder, rng, x0, x1, side, road_y, ground, road_half_width, look: dict) -> None:
    x = x0
    while x < x1:
        frontage = rng.uniform(*look["frontage"])
        setback = road_half_width + rng.uniform(*look["setback"])
        depth, height = rng.uniform(8, 20), rng.uniform(*look["height"])
        cx = x + frontage / 2
        yaw = math.atan2(road_y(cx + 1) - road_y(cx), 1.0)
        cy = road_y(cx) + side * (setback + depth / 2)
        base = float(min(ground(cx + dx, cy + dy) for dx in (-frontage / 2, frontage / 2)
                         for dy in (-depth / 2, depth / 2))) - 0.5
        mesh.box([cx, cy, base + height / 2], [frontage, depth, height], yaw)
        facade = np.array([cx, cy]) - side * (depth / 2) * np.array([-math.sin(yaw), math.cos(yaw)])
        along = np.array([math.cos(yaw), math.sin(yaw)])
        outward = -side * np.array([-math.sin(yaw), math.cos(yaw)])
        storeys = max(1, int((height - 0.5) / 3.0))
        columns = max(1, int(frontage / rng.uniform(2.5, 4.5)))
        style = rng.choice(["frames", "balconies", "plain"], p=[0.5, 0.3, 0.2])
        for storey in range(storeys):
            for column in range(columns):
                if style == "plain" or rng.random() < 0.15:
                    continue
                offset = (column + 0.5) / columns * frontage - frontage / 2
                center = facade + along * offset + outward * 0.1
                z = base + 0.5 + 3.0 * storey + 1.6
                if style == "frames":  # window frames and sills protrude from the wall (glass returns nothing)
                    mesh.box([center[0], center[1], z], [1.3, 0.2, 1.5], yaw, dropout=0.8)
                    mesh.box([center[0], center[1], z - 0.8], [1.5, 0.35, 0.1], yaw)
                else:
                    ledge = facade + along * offset + outward * 0.6
                    mesh.box([ledge[0], ledge[1], z - 1.1], [2.0, 1.2, 0.15], yaw)
                    mesh.box([ledge[0] + outward[0] * 0.55, ledge[1] + outward[1] * 0.55, z - 0.55],
                             [2.0, 0.06, 1.0], yaw, dropout=0.3)
        x += frontage + rng.uniform(0, 8)


def _car_park(mesh: _MeshBuilder, rng, x0, x1, side, road_y, ground, road_half_width) -> None:
    """Rows of parked cars beside the road (2.5 m bays, 5 m deep, an aisle between rows), some bays empty, a light
    pole at the end of each row: the repeated structure that makes false loops."""
    rows = int(rng.integers(1, 4))
    occupancy = rng.uniform(0.5, 0.95)
    for row in range(rows):
        offset = road_half_width + 4.0 + row * 11.0
        for bx in np.arange(x0 + 1.5, x1 - 1.5, 2.5):
            for facing in (0.0, 5.5):  # two rows of bays back to back
                if rng.random() > occupancy:
                    continue
                cy = road_y(bx) + side * (offset + facing)
                heading = math.atan2(road_y(bx + 1) - road_y(bx), 1.0) + math.pi / 2 + rng.normal(0, 0.05)
                _car(mesh, rng, [bx + rng.normal(0, 0.15), cy, ground(bx, cy)], heading)
        py = road_y(x1) + side * (offset + 2.75)
        mesh.cylinder([x1 - 1.0, py, ground(x1 - 1.0, py)], 0.12, rng.uniform(6, 10), segments=10)


def _tree(mesh: _MeshBuilder, rng, base) -> None:
    trunk = rng.uniform(2.0, 5.0)
    mesh.cylinder(base, rng.uniform(0.1, 0.4), trunk, segments=10)
    for _ in range(int(rng.integers(1, 4))):  # foliage is porous: many rays pass through
        radius = rng.uniform(1.0, 3.0)
        center = np.asarray(base) + [rng.uniform(-1, 1), rng.uniform(-1, 1), trunk + radius * 0.7]
        mesh.blob(rng, center, [radius, radius * rng.uniform(0.8, 1.2), radius * rng.uniform(0.7, 1.3)], 0.5,
                  dropout=rng.uniform(0.3, 0.6))


def _car(mesh: _MeshBuilder, rng, base, yaw: float) -> None:
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.6, 1.9)
    mesh.box([base[0], base[1], base[2] + 0.65], [length, width, 0.7], yaw)
    shift = _yaw_matrix(yaw)[:2, :2] @ np.array([rng.uniform(-0.5, 0.0), 0.0])
    mesh.box([base[0] + shift[0], base[1] + shift[1], base[2] + 1.25], [length * 0.5, width * 0.9, 0.5], yaw,
             dropout=0.5)  # windows
    for lx in (-1, 1):
        for ly in (-1, 1):
            wheel = _yaw_matrix(yaw)[:2, :2] @ np.array([lx * length * 0.32, ly * width * 0.42])
            mesh.box([base[0] + wheel[0], base[1] + wheel[1], base[2] + 0.3], [0.6, 0.22, 0.6], yaw, dropout=0.3)


def _outdoor_sensor_pose(scene: Scene, u: float, reverse: bool = False, lane_m: float = 0.0) -> np.ndarray:
    """LiDAR -> scene pose (x forward, y left, z up) at path parameter u in [0, 1] along the road, driving in the
    road's direction or, with ``reverse``, against it; ``lane_m`` to the left of the road's centre line."""
    p = scene.params
    x = (u - 0.5) * p["length_m"]

    def road_y(value):
        return p["road_amplitude_m"] * np.sin(2 * np.pi * value / p["road_wavelength_m"] + p["road_phase_rad"])

    def ground(gx, gy):
        return p["ground_slope"] * gx  # the road itself is flat apart from the slope (see make_outdoor_scene)

    heading = math.atan2(road_y(x + 1.0) - road_y(x - 1.0), 2.0)
    y = road_y(x) + lane_m / math.cos(heading)
    if reverse:
        heading += math.pi
    pose = np.eye(4)
    pitch = -math.atan(p["ground_slope"] * math.cos(heading))
    c, s = math.cos(pitch), math.sin(pitch)
    pose[:3, :3] = _yaw_matrix(heading) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    pose[:3, 3] = [x, y, ground(x, y) + p["sensor_height_m"]]
    return pose


# ---------------------------------------------------------------------------------------------------------- scanning
@dataclass
class Fragment:
    """One simulated scan: points in the fragment frame and everything known about how they were taken.

    ``pose`` maps fragment-frame points into the scene frame. ``sensor_pose`` is the pose of the (first) sensor in
    the fragment frame (identity here: RGB-D fragments live in their first camera's frame, LiDAR scans in the
    sensor frame); ``sensor_trajectory`` (F, 4, 4) are all fused sensor poses in the fragment frame.
    """

    points: np.ndarray
    pose: np.ndarray
    sensor: PinholeCamera | SpinningLidar
    sensor_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    sensor_trajectory: np.ndarray | None = None
    name: str = ""

    def viewpoint_dict(self) -> dict:
        """The sensor model and pose as plain JSON values (the viewpoints.json entry of this fragment)."""
        return {**self.sensor.as_dict(), "pose": self.sensor_pose.tolist()}

    def viewpoint(self):
        """The svc.Viewpoint of this fragment."""
        from dpcr_ros.data.benchmarks import viewpoint_from_dict

        return viewpoint_from_dict(self.viewpoint_dict())


def scan_rgbd(scene: Scene, camera_poses: np.ndarray, rng: np.random.Generator,
              camera: PinholeCamera = PinholeCamera(), effects: SensorEffects = SensorEffects.kinect(),
              resolution_m: float | None = 0.01, fusion: str = "tsdf") -> Fragment:
    """Fuse the depth frames taken at ``camera_poses`` (F, 4, 4; camera -> scene, optical frame) into one fragment
    in the frame of the first camera.

    ``fusion="tsdf"`` integrates the noisy depth images into a TSDF volume of ``resolution_m`` voxels and extracts
    its surface points, as 3DMatch built its fragments (50 Kinect frames, TSDF, ~6 mm): averaging over frames
    thins the noise and removes the disparity banding. ``fusion="points"`` keeps every back-projected depth pixel
    (voxelised at ``resolution_m`` when given): the raw per-frame sensor model.
    """
    if fusion not in ("tsdf", "points"):
        raise DpcrError(f"fusion must be 'tsdf' or 'points', got {fusion!r}")
    if fusion == "tsdf" and not resolution_m:
        raise DpcrError("TSDF fusion needs a voxel size (resolution_m > 0)")
    camera_poses = np.asarray(camera_poses, float).reshape(-1, 4, 4)
    us, vs = np.meshgrid(np.arange(camera.stride / 2, camera.width, camera.stride),
                         np.arange(camera.stride / 2, camera.height, camera.stride))
    rays_camera = np.stack([(us.ravel() - camera.cx) / camera.fx, (vs.ravel() - camera.cy) / camera.fy,
                            np.ones(us.size)], axis=1)  # z component 1: the hit distance is the depth
    first_inverse = invert_transform(camera_poses[0])
    trajectory = np.einsum("ij,kjl->kil", first_inverse, camera_poses)  # camera poses in the fragment frame
    fused, volume = [], None
    if fusion == "tsdf":
        import open3d as o3d

        volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=resolution_m, sdf_trunc=max(0.04, 4 * resolution_m),
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor)
        intrinsic = o3d.camera.PinholeCameraIntrinsic(us.shape[1], us.shape[0], camera.fx / camera.stride,
                                                      camera.fy / camera.stride,
                                                      (camera.cx - camera.stride / 2) / camera.stride,
                                                      (camera.cy - camera.stride / 2) / camera.stride)
        blank = o3d.geometry.Image(np.zeros((*us.shape, 3), np.uint8))
    for pose, pose_in_fragment in zip(camera_poses, trajectory):
        directions = rays_camera @ pose[:3, :3].T
        depth, normals, dropout = scene.cast(pose[:3, 3], directions)
        keep = np.isfinite(depth) & (depth >= camera.min_range_m) & (depth <= camera.max_range_m)
        keep &= _survives(rng, directions, normals, dropout, effects)
        z = depth[keep]
        z = z + rng.normal(size=z.size) * (effects.noise_a_m + effects.noise_b_per_m * (z - effects.noise_z0_m) ** 2)
        if effects.disparity_step > 0:  # Kinect depth comes from quantised disparity: steps grow with z^2
            z = _quantise_disparity(z, effects.disparity_step)
        if volume is not None:
            image = np.zeros(us.size, np.float32)  # 0 = no return
            image[keep] = z
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                blank, o3d.geometry.Image(image.reshape(us.shape)), depth_scale=1.0,
                depth_trunc=camera.max_range_m + 0.5, convert_rgb_to_intensity=False)
            volume.integrate(rgbd, intrinsic, invert_transform(pose_in_fragment))
        else:
            fused.append(transform_points(pose_in_fragment, rays_camera[keep] * z[:, None]))
    if volume is not None:
        points = np.asarray(volume.extract_point_cloud().points, dtype=np.float64)
    else:
        points = np.concatenate(fused) if fused else np.zeros((0, 3))
        if len(points) and resolution_m:
            points = voxel_downsample(points, resolution_m)
    if len(points) == 0:
        raise DpcrError("the simulated camera saw nothing (empty fragment): check the scene and poses")
    return Fragment(points=points, pose=camera_poses[0].copy(), sensor=camera, sensor_pose=np.eye(4),
                    sensor_trajectory=trajectory)


def _quantise_disparity(z: np.ndarray, step: float) -> np.ndarray:
    """Round depth to the Kinect's disparity levels: disparity ~ 1 / z in units where one level is ``step`` z^2."""
    levels = np.round(1.0 / (step * np.maximum(z, 1e-3)))
    return 1.0 / (step * np.maximum(levels, 1.0))


def _survives(rng, directions, normals, dropout, effects: SensorEffects) -> np.ndarray:
    """Which returns survive random, per-material and grazing-angle dropout."""
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.clip(np.abs(np.sum(unit * normals, axis=1)), 0.0, 1.0)))
    grazing = np.clip((incidence - effects.grazing_start_deg) / (effects.grazing_full_deg - effects.grazing_start_deg),
                      0.0, 1.0)
    survive = (1.0 - effects.dropout) * (1.0 - np.minimum(dropout, 1.0)) * (1.0 - grazing)
    return rng.random(len(directions)) < survive


def scan_lidar(scene: Scene, sensor_pose: np.ndarray, rng: np.random.Generator,
               lidar: SpinningLidar = SpinningLidar(), effects: SensorEffects = SensorEffects.lidar()) -> Fragment:
    """One 360 deg scan from ``sensor_pose`` (sensor -> scene), returned in the sensor frame."""
    elevations = np.radians(np.linspace(lidar.elevation_max_deg, lidar.elevation_min_deg, lidar.beams))
    elevations = elevations + rng.normal(scale=np.radians(0.02), size=lidar.beams)  # per-beam calibration error
    azimuths = np.linspace(-np.pi, np.pi, lidar.azimuth_steps, endpoint=False) + rng.uniform(0, 2 * np.pi
                                                                                            / lidar.azimuth_steps)
    elevation, azimuth = np.meshgrid(elevations, azimuths, indexing="ij")
    rays_sensor = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                            np.sin(elevation)], axis=-1).reshape(-1, 3)
    sensor_pose = np.asarray(sensor_pose, float)
    distance, normals, dropout = scene.cast(sensor_pose[:3, 3], rays_sensor @ sensor_pose[:3, :3].T)
    keep = np.isfinite(distance) & (distance >= lidar.min_range_m) & (distance <= lidar.max_range_m)
    keep &= _survives(rng, rays_sensor @ sensor_pose[:3, :3].T, normals, dropout, effects)
    distance = distance[keep] + rng.normal(scale=effects.noise_a_m, size=int(keep.sum()))
    if effects.range_step_m > 0:
        distance = np.round(distance / effects.range_step_m) * effects.range_step_m
    points = rays_sensor[keep] * distance[:, None]
    if len(points) == 0:
        raise DpcrError("the simulated LiDAR saw nothing (empty scan): check the scene and pose")
    return Fragment(points=points, pose=sensor_pose.copy(), sensor=lidar, sensor_pose=np.eye(4),
                    sensor_trajectory=np.eye(4)[None])


# ------------------------------------------------------------------------------------------ fragments and pairs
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
    from dpcr_ros.data.benchmarks import RegistrationPair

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


# ------------------------------------------------------------------------------------ self-similar false loops
# False loop closures a verifier must refuse although the two clouds look alike (ALGORITHMS.md section 1): scans of
# two identical rooms (repeated offices: same layout and furniture), and two halves of one scan placed apart.
SELF_SIMILAR_PLACES = ("twin_room", "room_halves")
# Outdoors: a parallel street lined like this one (repeated facades, the same rows of parked cars), and a street
# of another scene of the same style (another place that looks alike).
OUTDOOR_SELF_SIMILAR_PLACES = ("twin_street", "other_street")
OUTDOOR_TWIN_OFFSET_M = 300.0  # beyond a LiDAR's range from the original street


def self_similar_places(kind: str) -> tuple:
    """The self-similar false-loop places simulated for a scene kind."""
    return SELF_SIMILAR_PLACES if kind == "indoor" else OUTDOOR_SELF_SIMILAR_PLACES


def twin_room_placement(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """Scene -> scene transform of an identical copy of the room, placed apart (next door, across a corridor).

    The copy is turned by a multiple of 90 deg about the room's centre and moved so far that the two rooms cannot
    share a point: their centres are the room's diagonal plus 0.2 - 4 m apart, in a random horizontal direction.
    """
    if scene.kind != "indoor":
        raise DpcrError("self-similar false loops are simulated for indoor scenes only")
    width, depth = scene.params["width_m"], scene.params["depth_m"]
    center = np.array([width / 2, depth / 2, 0.0])
    turn = np.eye(4)
    turn[:3, :3] = _yaw_matrix(float(rng.integers(0, 4)) * np.pi / 2)
    bearing = rng.uniform(0.0, 2 * np.pi)
    shift = (math.hypot(width, depth) + rng.uniform(0.2, 4.0)) * np.array([math.cos(bearing), math.sin(bearing), 0])
    placement = turn.copy()
    placement[:3, 3] = center + shift - turn[:3, :3] @ center
    return placement


def make_self_similar_pair(scene: Scene, place: str, rng: np.random.Generator,
                           config: FragmentConfig = FragmentConfig(), half_gap_deg: float = 16.0,
                           twin_changes: float = 0.3) -> SimulatedPair:
    """A false loop closure of ``scene`` that looks like a true one (``place`` in SELF_SIMILAR_PLACES).

    ``twin_room``: the target is scanned in the room, the source a little further along the camera path in a copy
    of the room placed apart (twin_room_placement): same layout and furniture, but each part other than floor and
    ceiling (a wall piece, a piece of furniture, an item of clutter) is left out of the copy with probability
    ``twin_changes``, as two offices of one building differ. With ``twin_changes`` 0 the copy is exact, and no
    merged cloud can tell its false loop from a true revisit (a measure of what gets through, not something a
    classifier can learn). Scanning the copy from a pose gives the points of scanning the room (less the parts
    left out) from that pose, so only the source's pose moves into the copy. The ground truth puts the clouds in
    different rooms (overlap 0), while ``look_alike_transform`` (the source's pose in the original room) overlays
    them as well as a true pair.

    Outdoor places (OUTDOOR_SELF_SIMILAR_PLACES): ``twin_street`` scans a copy of the street placed
    OUTDOOR_TWIN_OFFSET_M to the side (a parallel street: same buildings, car parks and trees, each part other than
    the ground left out with probability ``twin_changes``); ``other_street`` scans another scene of the same style,
    placed as far. Either way the source is a revisit-like scan a few metres from the target's place, possibly
    driving the other way.

    ``room_halves``: one fragment split by bearing (the angle about the first camera's vertical axis) into a left
    and a right part, a wedge of ``half_gap_deg`` between them dropped so that they share no point; the source
    (right part) is then placed apart like a twin room. ``look_alike_transform`` is where the part really was.
    """
    if place not in self_similar_places(scene.kind):
        raise DpcrError(f"unknown {scene.kind} self-similar place {place!r} (use one of "
                        f"{self_similar_places(scene.kind)})")
    if scene.kind == "outdoor":
        return _outdoor_self_similar_pair(scene, place, rng, config, twin_changes)
    placement = twin_room_placement(scene, rng)
    start = float(rng.uniform(0.0, 1.0))
    stretch = float(rng.uniform(config.stretch_min, config.stretch_max))
    if place == "twin_room":
        target = scan_fragment(scene, start, rng, config, stretch)
        kept = [part for k, part in enumerate(scene.parts) if k < 2 or rng.random() >= twin_changes]
        twin = Scene(kind=scene.kind, parts=kept, path_samples=scene.path_samples, seed=scene.seed,
                     params=scene.params)
        # a little further on (up to half the longest step between fragments), as a revisit would see it
        source = scan_fragment(twin, (start + rng.uniform(0.0, 0.5 * config.step_max)) % 1.0, rng, config, stretch)
    else:
        whole = scan_fragment(scene, start, rng, config, 2.0 * stretch)  # wider, so each part is a fragment's size
        bearing = np.arctan2(whole.points[:, 0], whole.points[:, 2])
        middle = float(np.median(bearing))
        half_gap = 0.5 * math.radians(half_gap_deg)
        left, right = bearing < middle - half_gap, bearing > middle + half_gap
        target = replace(whole, points=whole.points[left])
        source = replace(whole, points=whole.points[right], pose=whole.pose.copy())
    look_alike = relative_transform(source, target)
    source.pose = placement @ source.pose
    transform_gt = relative_transform(source, target)
    overlap = fragment_overlap(source, target, overlap_distance_m(scene.kind))
    return SimulatedPair(source, target, transform_gt, overlap, requested_overlap=0.0,
                         look_alike_transform=look_alike, place=place)


def _outdoor_self_similar_pair(scene: Scene, place: str, rng: np.random.Generator, config: FragmentConfig,
                               twin_changes: float) -> SimulatedPair:
    """make_self_similar_pair for an outdoor scene (its docstring)."""
    start = float(rng.uniform(0.05, 0.95))
    target = scan_fragment(scene, start, rng, config)
    if place == "twin_street":
        kept = [part for k, part in enumerate(scene.parts) if k == 0 or rng.random() >= twin_changes]
        other = Scene(kind=scene.kind, parts=kept, path_samples=scene.path_samples, seed=scene.seed,
                      params=scene.params)
    else:
        other = make_outdoor_scene(int(rng.integers(2**31)), style=scene.params.get("style"))
    along = float(np.clip(start + rng.normal(0.0, 4.0) / scene.params["length_m"], 0.0, 1.0))
    source = scan_fragment(other, along, rng, config, reverse=bool(rng.random() < config.reverse_probability))
    look_alike = relative_transform(source, target)
    placement = np.eye(4)
    placement[1, 3] = OUTDOOR_TWIN_OFFSET_M * (1 if rng.random() < 0.5 else -1)
    source.pose = placement @ source.pose
    overlap = fragment_overlap(source, target, overlap_distance_m(scene.kind))
    return SimulatedPair(source, target, relative_transform(source, target), overlap, requested_overlap=0.0,
                         look_alike_transform=look_alike, place=place)


# ------------------------------------------------------------------------------------------ low-overlap plane cuts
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
