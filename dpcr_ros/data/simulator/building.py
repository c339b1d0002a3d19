"""An indoor drive: a LiDAR carried at hip height through a building's corridor ring, a twin wing and back.

The floor is a rectangular ring of corridors around a core block, with offices off both sides: open doors show a
furnished room behind, closed doors are a leaf in the wall, and pilasters, ceiling beams, radiators, notice boards,
cabinets and bins stand along the walls, so that scan matching has structure along a corridor (a long corridor of
bare walls is the case where LiDAR odometry degenerates: nothing fixes the motion along it). No two office modules
are alike: widths, doors, rooms and furniture are drawn per module.

The look-alike is a "twin wing": the ring's south corridor (walls, doors, offices, objects) built again from the
same random draw, a parallel corridor further south, reached by two connecting corridors. Its shell (walls, door
leaves, pilasters, beams, lights) is copied whole, as in a real building whose wings are built to one plan; its
contents (furniture and the objects along the walls) go through ``_twin_of``, so TWIN_CHANGES of them are left out.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dpcr_ros.data.simulator.drives import (BLOCK_ROUTE_LEGS, Drive, _place, _scans_along, _twin_of, block_route,
                                            path_poses)
from dpcr_ros.data.simulator.indoor import _clutter_item
from dpcr_ros.data.simulator.scene import Scene, _MeshBuilder
from dpcr_ros.data.simulator.sensors import LIDAR_MODELS, SensorEffects
from dpcr_ros.errors import DpcrError

WALL_M = 0.2  # wall thickness


def _wing(rng: np.random.Generator, length: float, half_width: float, height: float, rooms) -> tuple:
    """A straight corridor ``length`` m long in its own frame (centre line y = 0 from x = 0 to ``length``), its
    walls at y = +-``half_width`` from x = ``half_width`` to ``length`` - ``half_width`` (the ends are the
    crossings, left open). ``rooms`` per side (left, right): None (no rooms behind the wall: doors there are
    closed) or (min depth, max depth, margin): offices up to that deep, none within ``margin`` of either end (where
    they would run into the next wing's rooms).

    Returns (shell, contents) builders: the shell is walls, doors, pilasters, beams and lights; the contents are
    furniture and the objects along the walls (what a look-alike copy may leave out)."""
    shell, contents = _MeshBuilder(), _MeshBuilder()
    h, x0, x1 = half_width, half_width, length - half_width
    for x in np.arange(x0 + rng.uniform(0.5, 2.0), x1 - 0.5, rng.uniform(2.4, 3.6)):  # ceiling lights
        shell.box([x, rng.uniform(-0.1, 0.1), height - 0.04], [rng.choice([0.6, 1.2]), 0.3, 0.08])
    for x in np.arange(x0 + rng.uniform(2.0, 5.0), x1 - 1.0, rng.uniform(5.0, 9.0)):  # down-stand beams
        if rng.random() < 0.7:
            depth = rng.uniform(0.25, 0.45)
            shell.box([x, 0.0, height - depth / 2], [rng.uniform(0.25, 0.4), 2 * h, depth])
    for side, room in zip((1, -1), rooms):
        y_back = side * (h + WALL_M)

        # A wall finish per side (a hand rail, a dado panel or none): horizontal edges at the sensor's height, where
        # a spinning LiDAR 1 m up sees the walls beside it (from about 0.7 to 1.3 m; the floor only from 3.7 m on).
        # (They do not stop KISS-ICP's slow pitch drift here: that drift is as large in noise-free scans.)
        finish = str(rng.choice(["rail", "dado", "none"], p=[0.5, 0.35, 0.15]))
        finish_z = float(rng.uniform(0.85, 1.15))

        def wall(xa, xb, z0=0.0, z1=height):
            if xb - xa > 0.01:
                shell.box([(xa + xb) / 2, side * (h + WALL_M / 2), (z0 + z1) / 2], [xb - xa, WALL_M, z1 - z0])
                if z0 == 0.0 and finish == "rail" and xb - xa > 0.3:
                    shell.box([(xa + xb) / 2, side * (h - 0.04), finish_z], [xb - xa - 0.1, 0.08, 0.06])
                elif z0 == 0.0 and finish == "dado":
                    shell.box([(xa + xb) / 2, side * (h - 0.015), finish_z / 2], [xb - xa, 0.03, finish_z])

        def against_wall(xa, xb):  # an object in the free wall stretch [xa, xb] (corridor side), if it fits
            room_for = xb - xa
            kind = rng.choice(["radiator", "board", "cabinet", "bin", "extinguisher", "bench", "plant", "none"],
                              p=[0.2, 0.18, 0.15, 0.14, 0.08, 0.08, 0.07, 0.1])
            if kind == "radiator" and room_for > 1.0:
                size = rng.uniform([0.8, 0.08, 0.4], [min(1.8, room_for - 0.1), 0.14, 0.7])
                contents.box([(xa + xb) / 2, side * (h - size[1] / 2 - 0.04), 0.15 + size[2] / 2], size)
            elif kind == "board" and room_for > 0.8:
                size = rng.uniform([0.6, 0.02, 0.5], [min(1.6, room_for - 0.1), 0.04, 1.0])
                contents.box([(xa + xb) / 2, side * (h - size[1] / 2), rng.uniform(1.2, 1.6) + size[2] / 2], size)
            elif kind == "cabinet" and room_for > 0.7:
                size = rng.uniform([0.5, 0.35, 0.8], [min(1.2, room_for - 0.1), 0.5, 2.0])
                contents.box([(xa + xb) / 2, side * (h - size[1] / 2 - 0.02), size[2] / 2], size)
            elif kind == "bin" and room_for > 0.6:
                radius = rng.uniform(0.15, 0.25)
                contents.cylinder([rng.uniform(xa + radius, xb - radius), side * (h - radius - 0.05), 0.0], radius,
                                  rng.uniform(0.4, 0.9), segments=12)
            elif kind == "extinguisher" and room_for > 0.4:
                x = rng.uniform(xa + 0.15, xb - 0.15)
                contents.cylinder([x, side * (h - 0.1), rng.uniform(0.1, 0.4)], 0.08, 0.55, segments=10)
                contents.box([x, side * (h - 0.02), 1.9], [0.25, 0.04, 0.25])  # its sign
            elif kind == "bench" and room_for > 1.4:
                size = rng.uniform([1.2, 0.35, 0.42], [min(2.0, room_for - 0.1), 0.45, 0.48])
                contents.box([(xa + xb) / 2, side * (h - size[1] / 2 - 0.05), size[2] - 0.03],
                             [size[0], size[1], 0.06])
                for end in (-1, 1):
                    contents.box([(xa + xb) / 2 + end * (size[0] / 2 - 0.1), side * (h - size[1] / 2 - 0.05),
                                  (size[2] - 0.06) / 2], [0.06, size[1], size[2] - 0.06])
            elif kind == "plant" and room_for > 0.6:
                x = rng.uniform(xa + 0.25, xb - 0.25)
                contents.cylinder([x, side * (h - 0.25), 0.0], 0.2, 0.4, segments=12)
                contents.blob(rng, [x, side * (h - 0.25), 0.4 + rng.uniform(0.3, 0.5)],
                              rng.uniform([0.2, 0.2, 0.3], [0.28, 0.28, 0.6]), 0.4)

        x = x0
        while x1 - x > 0.3:
            width = rng.uniform(2.5, 5.5)
            if x1 - x - width < 2.5:
                width = x1 - x
            xs, xe = x, x + width
            x = xe
            may_room = room is not None and xs >= x0 + room[2] and xe <= x1 - room[2]
            kind = str(rng.choice(["office", "closed", "blank", "recess"], p=[0.45, 0.25, 0.2, 0.1]))
            if kind == "office" and not may_room:
                kind = "closed"
            if kind in ("office", "closed") and width < 2.0:
                kind = "blank"
            if rng.random() < 0.45:  # a pilaster at the module's start
                size = [rng.uniform(0.3, 0.5), rng.uniform(0.12, 0.25), height]
                shell.box([xs + size[0] / 2 + 0.05, side * (h - size[1] / 2 + 0.01), height / 2], size)
                xs_free = xs + size[0] + 0.1
            else:
                xs_free = xs
            if kind in ("office", "closed"):
                door_w, door_h = rng.uniform(0.9, 1.2), rng.uniform(2.0, 2.2)
                da = xs_free + rng.uniform(0.3, max(0.31, xe - xs_free - door_w - 0.3))
                db = da + door_w
                wall(xs, da)
                wall(da, db, door_h, height)
                wall(db, xe)
                for jamb in (da - 0.03, db + 0.03):  # door frames: vertical edges scan matching can hold on to
                    shell.box([jamb, side * (h - 0.01), door_h / 2], [0.06, 0.06, door_h])
                shell.box([(da + db) / 2, side * (h - 0.01), door_h + 0.03], [door_w + 0.12, 0.06, 0.06])
                if kind == "closed":
                    inset = rng.uniform(0.05, 0.15)
                    shell.box([(da + db) / 2, side * (h + inset), door_h / 2], [door_w, 0.04, door_h])
                    contents.box([db - 0.1, side * (h + inset - 0.04), 1.05], [0.12, 0.05, 0.03])  # its handle
                else:
                    depth = rng.uniform(room[0], room[1])
                    y_far = side * (h + WALL_M + depth)
                    shell.box([xs, (y_back + y_far) / 2, height / 2], [0.12, depth, height])
                    shell.box([xe, (y_back + y_far) / 2, height / 2], [0.12, depth, height])
                    shell.box([(xs + xe) / 2, y_far + side * 0.06, height / 2], [width + 0.12, 0.12, height])
                    swing = rng.uniform(0.3, 1.5)  # the leaf opened into the room, hinged at the door's start
                    leaf_center = np.array([da, y_back]) + 0.45 * door_w * np.array([math.cos(swing),
                                                                                        side * math.sin(swing)])
                    shell.box([leaf_center[0], leaf_center[1], door_h / 2 - 0.01], [door_w * 0.9, 0.04, door_h - 0.02],
                              yaw=side * swing)
                    _office(contents, rng, xs, xe, y_back, y_far, side, (da, db))
            elif kind == "recess":
                ra = xs_free + rng.uniform(0.2, 0.6)
                rb = min(ra + rng.uniform(1.0, 2.2), xe - 0.2)
                deep = rng.uniform(0.3, 0.6)
                wall(xs, ra)
                wall(rb, xe)
                shell.box([(ra + rb) / 2, side * (h + deep + WALL_M / 2), height / 2], [rb - ra + 0.2, WALL_M, height])
                for edge in (ra - 0.05, rb + 0.05):
                    shell.box([edge, side * (h + deep / 2), height / 2], [0.1, deep, height])
                if rng.random() < 0.7:  # a vending machine or a water fountain in the niche
                    size = rng.uniform([0.6, 0.4, 0.9], [min(1.0, rb - ra - 0.1), 0.7, 1.9])
                    contents.box([(ra + rb) / 2, side * (h + deep - size[1] / 2), size[2] / 2], size)
                da = db = rb
            else:
                wall(xs, xe)
                da = db = xe
            if kind != "recess":  # objects in the stretches of wall beside the door
                if da - xs_free > 0.8:
                    against_wall(xs_free + 0.1, da - 0.2)
                if xe - db > 0.8:
                    against_wall(db + 0.2, xe - 0.1)
    return shell, contents


def _office(mesh: _MeshBuilder, rng: np.random.Generator, xs, xe, y_back, y_far, side, door) -> None:
    """Furniture in the office between x = ``xs`` .. ``xe`` and the walls at ``y_back`` (corridor wall) and
    ``y_far``: desks with a chair and clutter, a cabinet or shelf on the far wall, now and then a plant; none in
    front of the door, so the LiDAR sees into the room's depth."""
    depth = abs(y_far - y_back)

    def y_at(distance_from_corridor_wall):
        return y_back + side * distance_from_corridor_wall

    for _ in range(int(rng.integers(1, 3))):
        size = rng.uniform([1.2, 0.6, 0.72], [1.7, 0.8, 0.76])
        x = rng.uniform(xs + size[0] / 2 + 0.1, max(xs + size[0] / 2 + 0.11, xe - size[0] / 2 - 0.1))
        y = y_at(rng.uniform(min(1.4, depth - 0.5), max(min(1.4, depth - 0.5), depth - size[1] / 2 - 0.1)))
        mesh.box([x, y, size[2] - 0.02], [size[0], size[1], 0.04])
        for dx in (-1, 1):  # a desk's side panels
            mesh.box([x + dx * (size[0] / 2 - 0.02), y, (size[2] - 0.04) / 2], [0.04, size[1], size[2] - 0.04])
        for _ in range(int(rng.integers(0, 4))):
            _clutter_item(mesh, rng, [x + rng.uniform(-0.5, 0.5) * size[0], y + rng.uniform(-0.3, 0.3) * size[1],
                                      size[2]])
        chair = [x + rng.uniform(-0.3, 0.3), y - side * (size[1] / 2 + 0.35), 0.0]
        mesh.cylinder(chair, 0.05, 0.45, segments=8)
        mesh.cylinder([chair[0], chair[1], 0.45], 0.24, 0.06, segments=12)
        mesh.box([chair[0], chair[1] - side * 0.22, 0.75], [0.42, 0.05, 0.5])
    if rng.random() < 0.8:
        size = rng.uniform([0.8, 0.35, 1.0], [min(1.6, xe - xs - 0.3), 0.45, 2.1])
        mesh.box([rng.uniform(xs + size[0] / 2 + 0.1, max(xs + size[0] / 2 + 0.11, xe - size[0] / 2 - 0.1)),
                  y_far - side * (size[1] / 2 + 0.02), size[2] / 2], size)
    if rng.random() < 0.4:
        x = rng.choice([xs + 0.35, xe - 0.35])
        if not door[0] - 0.4 < x < door[1] + 0.4:
            mesh.cylinder([x, y_at(0.35), 0.0], 0.18, 0.35, segments=12)
            mesh.blob(rng, [x, y_at(0.35), 0.9], [0.3, 0.3, 0.5], 0.4)


def corridor_drive(seed: int = 0, lidar: str = "vlp16", spacing_m: float = 0.3) -> Drive:
    """A LiDAR carried (1 m above the floor) through a building's corridors (the module's docstring), scanned by
    ``lidar`` (LIDAR_MODELS, its range cut to 0.3 - 40 m: indoors the walls are 1.2 m away and a pilaster or a
    cabinet closer) every ``spacing_m``.

    The ring's corridor centre line is a 37 m x 21 m rectangle; the twin of its south corridor is 14 m further
    south, joined to the ring's south-west and south-east corners by connecting corridors. Order: lap the ring
    counter-clockwise from its south-west corner; the south corridor again, east; down the east connector; the
    twin wing, west; up the west connector; lap the ring clockwise. So the drive revisits the south corridor the
    same way and the whole ring the other way round, and passes the twin of the south corridor."""
    if lidar not in LIDAR_MODELS:
        raise DpcrError(f"unknown LiDAR {lidar!r} (use one of {tuple(LIDAR_MODELS)})")
    rng = np.random.default_rng([seed, 41, 0])
    h = float(rng.uniform(1.1, 1.3))           # corridor half width
    height = float(rng.uniform(2.8, 3.2))      # ceiling
    w, d, south = 37.0, 21.0, -14.0
    mesh = _MeshBuilder()
    margin = 10.0  # floor and ceiling reach past the outermost office
    for z in (-0.05, height + 0.05):
        mesh.box([w / 2, (d + south) / 2, z], [w + 2 * margin, d - south + 2 * margin, 0.1])
    inner, outer = (2.5, 3.5, 4.5), (3.0, 4.5, 0.0)  # rooms (depth, depth, margin): the core's, the outside's
    south_shell, south_contents = _wing(np.random.default_rng([seed, 41, 1]), w, h, height, (inner, outer))
    for part_list in (south_shell.parts, south_contents.parts):
        mesh.parts.extend(part_list)
    for k, (start, end) in enumerate([((w, 0), (w, d)), ((w, d), (0, d)), ((0, d), (0, 0)),
                                      ((w, 0), (w, south)), ((0, south), (0, 0))]):
        rooms = (inner, outer) if k < 3 else (None, None)  # the connectors: closed doors only
        shell, contents = _wing(np.random.default_rng([seed, 41, 2 + k]), math.dist(start, end), h, height, rooms)
        _place(mesh, shell.parts + contents.parts, start, end)
    offset = (0.0, south)
    shift = np.array([offset[0], offset[1], 0.0], np.float32)
    mesh.parts.extend((vertices + shift, triangles, dropout) for vertices, triangles, dropout in south_shell.parts)
    mesh.parts.extend(_twin_of(south_contents.parts, np.random.default_rng([seed, 41, 8]), offset))
    t = WALL_M
    for cx, cy, open_south in ((0, 0, True), (w, 0, True), (w, d, False), (0, d, False),
                               (0, south, False), (w, south, False)):
        sx = -1 if cx == 0 else 1        # the corner square's outer walls: west or east ...
        sy = -1 if cy in (0, south) else 1  # ... and south or north (the ring's south corners open to the connectors)
        mesh.box([cx + sx * (h + t / 2), cy, height / 2], [t, 2 * h + 2 * t, height])
        if not open_south:
            mesh.box([cx, cy + sy * (h + t / 2), height / 2], [2 * h + 2 * t, t, height])
    waypoints = block_route(w, d, south)
    poses = path_poses(waypoints, spacing_m, 1.0, 1.0, 0.0)
    scene = Scene(kind="indoor", parts=mesh.parts, path_samples=poses[::10, :3, 3].copy(), seed=seed,
                  params={"kind": "indoor", "drive": "corridors", "ring_m": [w, d], "twin_offset_m": list(offset),
                          "corridor_half_width_m": h, "ceiling_m": height, "legs": list(BLOCK_ROUTE_LEGS),
                          "waypoints": [list(map(float, p)) for p in waypoints]})
    keep = h + 1.0  # the stretch of the south corridor between its crossings
    look_alikes = [{"name": "twin_wing",
                    "original": _scans_along(poses, (keep, 0.0), (w - keep, 0.0), h),
                    "twin": _scans_along(poses, (keep, south), (w - keep, south), h)}]
    model = LIDAR_MODELS[lidar]
    model = dataclasses.replace(model, min_range_m=min(model.min_range_m, 0.3),
                                max_range_m=min(model.max_range_m, 40.0))
    return Drive(name=f"corridors_{seed}", scene=scene, poses=poses, lidar=model, effects=SensorEffects.lidar(),
                 look_alikes=look_alikes, seed=seed)
