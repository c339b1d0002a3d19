"""Outdoor scenes: a road through ground with relief, lined with buildings, trees, bushes, poles and parked cars,
and the pose of a LiDAR driven along it (path parameter: road start 0 to end 1)."""

from __future__ import annotations

import math

import numpy as np

from dpcr_ros.data.simulator.scene import Scene, _MeshBuilder, _yaw_matrix
from dpcr_ros.errors import DpcrError

OUTDOOR_LANE_OFFSET_M = 3.5  # a drive the other way is one lane over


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
            _roadside_segment(mesh, rng, x, segment, side, road_y, ground, road_half_width, look, tree_reach_m=25.0)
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
              "road_amplitude_m": amplitude, "road_wavelength_m": wavelength, "road_phase_rad": phase,
              "ground_slope": slope, "bumps": bumps, "sensor_height_m": 1.73}
    path_x = np.linspace(-length / 2, length / 2, 100)
    samples = np.stack([path_x, road_y(path_x), ground(path_x, road_y(path_x)) + 1.73], axis=1)
    return Scene(kind="outdoor", parts=mesh.parts, path_samples=samples, seed=seed, params=params)


def _roadside_segment(mesh: _MeshBuilder, rng, x, segment, side, road_y, ground, road_half_width, look: dict,
                      tree_reach_m: float) -> None:
    """One stretch of roadside, ``segment`` m from ``x`` on ``side``: buildings, trees (up to ``tree_reach_m``
    beyond the road's edge), open ground or a car park, drawn with the style's shares (OUTDOOR_STYLES)."""
    use = rng.choice(["buildings", "trees", "open", "parking"], p=look["segments"])
    if use == "buildings":
        _building_row(mesh, rng, x, x + segment, side, road_y, ground, road_half_width, look)
    elif use == "parking":
        _car_park(mesh, rng, x, x + segment, side, road_y, ground, road_half_width)
    elif use == "trees":
        for _ in range(int(segment / rng.uniform(3, 8))):
            tx = rng.uniform(x, x + segment)
            ty = road_y(tx) + side * rng.uniform(road_half_width + 2, road_half_width + tree_reach_m)
            _tree(mesh, rng, [tx, ty, ground(tx, ty)])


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
