"""Drives: LiDAR scan sequences with a ground-truth pose per scan, long enough to come back to places, for running
a whole SLAM system (benchmarks/slam_loop_closure.py) rather than scoring pairs.

A drive is a scene, a path through it (a polyline with rounded corners, sampled at the sensor's spacing: about
1 m at a spinning LiDAR's 10 Hz) and the LiDAR that scans it. Each drive revisits places in the same and in the
opposite direction (the other lane), and passes a planted look-alike place: a copy of a street (or corridor wing)
built from the same random draw with ``TWIN_CHANGES`` of its parts left out, somewhere else. A loop closure from
the look-alike to its original is false; ``Drive.look_alikes`` names both stretches of scans.

* ``town_drive``: a rectangular block of four streets (OUTDOOR_STYLES' roadside), lapped counter-clockwise, its
  first street driven again the same way, then a twin of that street one block south, then the block lapped the
  other way round.
* ``corridor_drive`` (building.py): a LiDAR carried through a building's corridor ring and a twin wing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dpcr_ros.data.simulator.outdoor import OUTDOOR_STYLES, _car, _roadside_segment
from dpcr_ros.data.simulator.scene import Scene, _MeshBuilder, _yaw_matrix
from dpcr_ros.data.simulator.sensors import LIDAR_MODELS, SensorEffects, SpinningLidar, scan_lidar
from dpcr_ros.errors import DpcrError

TWIN_CHANGES = 0.3  # share of a look-alike copy's parts left out (as false_loops' twin_street)


@dataclass
class Drive:
    """A scan sequence through ``scene``: ``poses`` (N, 4, 4) LiDAR -> scene, one per scan, in driving order.

    ``look_alikes``: planted look-alike places, each {"name", "original": [scan indices], "twin": [scan
    indices]}; scans in "twin" see a copy of what scans in "original" see, placed elsewhere."""

    name: str
    scene: Scene
    poses: np.ndarray
    lidar: SpinningLidar
    effects: SensorEffects
    look_alikes: list = field(default_factory=list)
    seed: int = 0

    def __len__(self) -> int:
        return len(self.poses)

    def scan(self, index: int) -> np.ndarray:
        """Scan ``index`` in the sensor frame (x forward, y left, z up), N x 3 metres; deterministic per index."""
        if not 0 <= index < len(self.poses):
            raise DpcrError(f"drive {self.name!r} has {len(self.poses)} scans, not scan {index}")
        rng = np.random.default_rng([self.seed, 11, index])
        return scan_lidar(self.scene, self.poses[index], rng, self.lidar, self.effects).points

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1).sum())


def path_poses(waypoints, spacing_m: float, corner_radius_m: float, height_m: float,
               lane_m: float = 0.0) -> np.ndarray:
    """Sensor poses (M, 4, 4; x forward, y left, z up) every ``spacing_m`` along a 2-D polyline whose corners are
    rounded (a moving average over 2 x ``corner_radius_m`` of path), ``lane_m`` to the left of it, at
    ``height_m`` above z = 0. Driving on the right is ``lane_m`` < 0, so a pass the other way uses the other
    lane."""
    waypoints = np.asarray(waypoints, float)
    if waypoints.ndim != 2 or waypoints.shape[1] != 2 or len(waypoints) < 2:
        raise DpcrError("a path needs at least two (x, y) waypoints")
    step = 0.1
    dense = [waypoints[0]]
    for start, end in zip(waypoints[:-1], waypoints[1:]):
        count = max(1, int(math.ceil(np.linalg.norm(end - start) / step)))
        dense.extend(start + (end - start) * t for t in np.arange(1, count + 1) / count)
    dense = np.asarray(dense)
    half = max(1, int(corner_radius_m / step))
    padded = np.concatenate([np.repeat(dense[:1], half, 0), dense, np.repeat(dense[-1:], half, 0)])
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    smooth = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))])
    stations = np.arange(0.0, arc[-1], spacing_m)
    xy = np.stack([np.interp(stations, arc, smooth[:, k]) for k in range(2)], axis=1)
    ahead = np.stack([np.interp(np.minimum(stations + 0.5, arc[-1]), arc, smooth[:, k]) for k in range(2)], 1)
    behind = np.stack([np.interp(np.maximum(stations - 0.5, 0.0), arc, smooth[:, k]) for k in range(2)], 1)
    tangent = ahead - behind
    headings = np.arctan2(tangent[:, 1], tangent[:, 0])
    poses = np.tile(np.eye(4), (len(stations), 1, 1))
    for pose, position, heading in zip(poses, xy, headings):
        pose[:3, :3] = _yaw_matrix(float(heading))
        left = np.array([-math.sin(heading), math.cos(heading)])
        pose[:2, 3] = position + lane_m * left
        pose[2, 3] = height_m
    return poses


BLOCK_ROUTE_LEGS = ("lap_ccw", "south_again", "east_connector", "twin_west", "west_connector", "lap_cw")


def block_route(width_m: float, depth_m: float, south_m: float) -> list:
    """The waypoints (x, y) of a drive around a ``width_m`` x ``depth_m`` block with its south-west corner at the
    origin and a twin of its south side at y = ``south_m`` (< 0), leg by leg (BLOCK_ROUTE_LEGS): lap the block
    counter-clockwise, its south side again eastwards, down the east connector, the twin westwards, up the west
    connector, lap the block clockwise. One polyline, so the corners between legs are rounded too."""
    w, d, south = width_m, depth_m, south_m
    legs = [[(0, 0), (w, 0), (w, d), (0, d), (0, 0)], [(0, 0), (w, 0)], [(w, 0), (w, south)],
            [(w, south), (0, south)], [(0, south), (0, 0)], [(0, 0), (0, d), (w, d), (w, 0), (0, 0)]]
    waypoints = []
    for points in legs:
        waypoints.extend(points if not waypoints else points[1:])
    return waypoints


def _street(mesh: _MeshBuilder, rng: np.random.Generator, start, end, look: dict, road_half_width: float,
            keep_clear_m: float) -> None:
    """Roadside objects along the straight street from ``start`` to ``end`` (x, y), both sides, none within
    ``keep_clear_m`` of either end (the crossings stay open), built in the street's frame and placed."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = float(np.linalg.norm(end - start))
    local = _MeshBuilder()

    def road_y(x):
        return np.zeros_like(np.asarray(x, float))

    def ground(x, y):
        return np.zeros(np.broadcast(np.asarray(x, float), np.asarray(y, float)).shape)

    x0, x1 = keep_clear_m, length - keep_clear_m
    for side in (-1, 1):
        x = x0
        while x < x1:
            segment = min(rng.uniform(10, 40), x1 - x)
            _roadside_segment(local, rng, x, segment, side, road_y, ground, road_half_width, look, tree_reach_m=20.0)
            x += segment
        for x in np.arange(x0, x1, rng.uniform(15, 40)):  # poles, lamps and signs
            height = rng.uniform(3, 9)
            position = [x + rng.uniform(-3, 3), side * (road_half_width + rng.uniform(0.5, 1.5)), 0.0]
            local.cylinder(position, rng.uniform(0.06, 0.15), height, segments=10)
            if rng.random() < 0.5:
                local.box([position[0], position[1] - side * 0.7, height], [0.2, 1.4, 0.15])
        for x in np.arange(x0, x1, 5.0):  # parked cars
            if rng.random() < 0.3:
                _car(local, rng, [x + rng.uniform(-1, 1), side * (road_half_width - 1.2), 0.0], 0.0)
        for x in np.arange(x0, x1, 4.0):  # curbs
            local.box([x + 2.0, side * road_half_width, 0.05], [4.05, 0.3, 0.2])
    # a building row may overshoot its segment: nothing may stand in the crossing street
    _place(mesh, [part for part in local.parts if part[0][:, 0].min() >= road_half_width + 1.0
                  and part[0][:, 0].max() <= length - road_half_width - 1.0], start, end)


def _place(mesh: _MeshBuilder, parts: list, start, end) -> None:
    """Add ``parts`` built in a street's or corridor's frame (x from ``start`` towards ``end``, y to the left) to
    ``mesh``."""
    rotation = _yaw_matrix(math.atan2(end[1] - start[1], end[0] - start[0]))
    shift = np.array([start[0], start[1], 0.0])
    for vertices, triangles, dropout in parts:
        mesh.add(vertices @ rotation.T + shift, triangles, dropout)


def _twin_of(parts: list, rng: np.random.Generator, offset) -> list:
    """A look-alike copy of ``parts`` moved by ``offset`` (x, y): the same draw with TWIN_CHANGES of them left
    out."""
    shift = np.array([offset[0], offset[1], 0.0], np.float32)
    return [(vertices + shift, triangles, dropout) for vertices, triangles, dropout in parts
            if rng.random() >= TWIN_CHANGES]


def town_drive(seed: int = 0, width_m: float = 120.0, depth_m: float = 70.0, lidar: str = "hdl32",
               spacing_m: float = 1.0, style: str | None = None) -> Drive:
    """A drive around a town block (its docstring in the module's): ``width_m`` x ``depth_m`` streets, the twin
    of the first street ``depth_m`` + 30 m south of it, scanned by ``lidar`` (LIDAR_MODELS) every ``spacing_m``.

    Order: lap the block counter-clockwise from its south-west corner; the south street again, east; down the
    east connector; the twin street, west; up the west connector; lap the block clockwise. So the drive revisits
    the south street the same way and the whole block the other way, and passes the twin of the south street."""
    if lidar not in LIDAR_MODELS:
        raise DpcrError(f"unknown LiDAR {lidar!r} (use one of {tuple(LIDAR_MODELS)})")
    rng = np.random.default_rng([seed, 31])
    style = style or str(rng.choice(["street", "suburb", "campus"]))
    look = OUTDOOR_STYLES[style]
    road_half_width = float(rng.uniform(4.0, 6.0))
    keep_clear = road_half_width + 6.0
    w, d, south = float(width_m), float(depth_m), -(float(depth_m) + 30.0)
    mesh = _MeshBuilder()
    extent = (-60.0, w + 60.0, south - 60.0, d + 60.0)
    xs = np.arange(extent[0], extent[1] + 0.01, 4.0)
    ys = np.arange(extent[2], extent[3] + 0.01, 4.0)
    mesh.height_field(xs, ys, np.zeros((len(xs), len(ys))))
    first_street = _MeshBuilder()
    _street(first_street, np.random.default_rng([seed, 32]), (0, 0), (w, 0), look, road_half_width, keep_clear)
    mesh.parts.extend(first_street.parts)
    for k, (start, end) in enumerate([((w, 0), (w, d)), ((w, d), (0, d)), ((0, d), (0, 0)),
                                      ((w, 0), (w, south)), ((0, south), (0, 0))]):
        _street(mesh, np.random.default_rng([seed, 33, k]), start, end, look, road_half_width, keep_clear)
    mesh.parts.extend(_twin_of(first_street.parts, np.random.default_rng([seed, 34]), (0.0, south)))
    corner = min(10.0, road_half_width + 4.0)
    lane = -road_half_width / 2
    poses = path_poses(block_route(w, d, south), spacing_m, corner, 1.73, lane)
    scene = Scene(kind="outdoor", parts=mesh.parts, path_samples=poses[::10, :3, 3].copy(), seed=seed,
                  params={"kind": "outdoor", "style": style, "drive": "town", "width_m": w, "depth_m": d,
                          "twin_offset_m": [0.0, south], "road_half_width_m": road_half_width})
    look_alikes = [{"name": "twin_street",
                    "original": _scans_along(poses, (keep_clear, 0.0), (w - keep_clear, 0.0), road_half_width),
                    "twin": _scans_along(poses, (keep_clear, south), (w - keep_clear, south), road_half_width)}]
    effects = SensorEffects.lidar()
    return Drive(name=f"town_{style}_{seed}", scene=scene, poses=poses, lidar=LIDAR_MODELS[lidar], effects=effects,
                 look_alikes=look_alikes, seed=seed)


def _scans_along(poses: np.ndarray, start, end, half_width_m: float) -> list:
    """Indices of the scans taken on the straight stretch from ``start`` to ``end`` (x, y) within
    ``half_width_m`` of it."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    direction = (end - start) / np.linalg.norm(end - start)
    relative = poses[:, :2, 3] - start
    along = relative @ direction
    across = np.abs(relative @ np.array([-direction[1], direction[0]]))
    inside = (along >= 0) & (along <= np.linalg.norm(end - start)) & (across <= half_width_m)
    return [int(k) for k in np.flatnonzero(inside)]
