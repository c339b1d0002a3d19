"""Indoor scenes: furnished rooms of random size with a hand-held camera's loop through them.

Walls with doors and windows, floor, ceiling and wall fixtures; cabinets, tables, desks, shelves, chairs, sofas,
beds, cylinders, organic "blobs" (plants, cushions, bags) and clutter; the camera path is an outward-looking loop
(one lap = path parameter 0 to 1).
"""

from __future__ import annotations

import math

import numpy as np

from dpcr_ros.data.simulator.scene import Scene, _Footprints, _look_rotation, _MeshBuilder, _smooth_wave, _yaw_matrix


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
