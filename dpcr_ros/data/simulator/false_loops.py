"""Self-similar false loop closures: pairs from different places that look like one place (twin rooms, halves of
one scan placed apart, a parallel street, another street of the same style)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from dpcr_ros.data.simulator.fragments import (FragmentConfig, fragment_overlap, overlap_distance_m,
                                               relative_transform, scan_fragment)
from dpcr_ros.data.simulator.outdoor import make_outdoor_scene
from dpcr_ros.data.simulator.pairs import SimulatedPair
from dpcr_ros.data.simulator.scene import Scene, _yaw_matrix
from dpcr_ros.errors import DpcrError

# False loop closures a verifier must refuse although the two clouds look alike (docs/METHOD.md section 1): scans of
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
