"""Real pairs for training and for held-out validation, by recipe, from a pool of real scans with poses (a folder
with ``manifest.json``: scans, sequences, checked pairs; the layout is in docs/REAL_DATA.md).

    python -m dpcr_ros.data "pool:../shared/data/real_pool?kind=outdoor" --out real_outdoor
    build_dataset --format shared --data real_outdoor/train --preset outdoor ...     # training merged clouds
    evaluate --preset outdoor --pairs real_outdoor/held_out ...                      # judged on unseen sources

Both folders have the layout ``evaluate --pairs`` and ``build_dataset --format shared`` read (clouds as .npy, pairs
with ``T_src_to_tgt``, ``overlap_gt``, viewpoints and ``false_loop``). They hold clouds derived from the pool's
scans: write them outside the package, whose releases must not contain them.

**Three splits.** The scans of each kind come from a few sources (repositories). One source per kind is kept out
of training whole (``HELD_OUT``): everything of it goes to ``held_out``, the set whose figures are reported. Of
every other sequence of at least ``calibration_min_scans`` scans, the last ``calibration_share`` of its scans go to
``calibration``, and so do whole sources named in ``CALIBRATION_SOURCES`` (indoors: no sequence is long enough):
pairs for fitting the accept threshold and the calibration, apart from both training and the reported figures. The
rest is ``train``. A pair's two scans are always of one split. One-scan pairs draw their scan source by source, so
every sensor counts alike however many scans it brought.

**Pairs** (deterministic from ``seed``; overlap = share of the source's voxels within a distance of the target's
under the ground truth, data.overlap: 5 cm on 2 cm voxels indoors, 45 cm on 30 cm voxels for LiDAR):

* ``posed``: a pair of two scans whose relative pose the pool checked (``quality`` verified, verified after ICP, or
  for indoor scans plausible: its label errors of 1-3 deg lie far inside the 15 deg criterion); whole scans.
* ``posed_cut``: the same pair, each scan narrowed to a view (below) until the overlap lies in a wanted band: real
  low-overlap pairs of two independent scans.
* ``one_scan``: ONE scan, two overlapping views of it; every point of the scan goes to one side at random, and
  each side is resampled on its own (a voxel grid of its own offset, then a random dropout), so that the two sides
  share no point; the source is moved by a random rigid offset. No pose is needed: the ground truth is the offset
  undone.
* ``false_loop_one_scan``: two disjoint views of one scan (a gap between them), resampled apart and offset: no
  hypothesis is correct, whatever the two views have in common (a room's repeated walls, a street's facades).
* ``false_loop_two_scans``: views of two scans of one sequence that see different places (overlap under the ground
  truth below ``max_false_loop_overlap``), the source offset.

**Views** narrow what the sensor saw without cutting through it (the reason is in real_validation.py): a spinning
LiDAR keeps an azimuth sector about its vertical axis, an RGB-D frame a band of image columns or rows of its
camera (a fused fragment: of its reference camera). The viewpoint of a narrowed view stays exact for SVC.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.registration import RegistrationPair
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import invert_transform, make_transform, project_to_rotation, random_rotation, transform_points
from dpcr_ros.svc import Viewpoint

KINDS = ("indoor", "outdoor")
SOURCES = {"indoor": ("regtr_3dmatch", "nvblox_3dmatch", "apc_vision_toolbox", "slambook2_rgbd", "arc_robot_vision",
                      "icp_camera_tracking"),
           "outdoor": ("balm_realworld", "scancontext_kitti00", "apollo_southbay_lrb", "av2_api_testdata",
                       "ouster_sdk", "mlcc_livox", "mmdet3d_nuscenes", "vreloc_sample")}
# one source of each kind never seen in training: an unseen building (Kinect frames) and an unseen LiDAR (HDL-64E)
HELD_OUT = {"indoor": ("nvblox_3dmatch",), "outdoor": ("scancontext_kitti00",)}
# whole sources whose every scan goes to the calibration split (indoors no sequence is long enough to give its last
# scans to it: the home frames of a Kinect-type camera calibrate the indoor model instead)
CALIBRATION_SOURCES = {"indoor": ("slambook2_rgbd",), "outdoor": ()}
POSITIVE_QUALITY = {"indoor": ("verified", "verified_after_icp", "plausible"),
                    "outdoor": ("verified", "verified_after_icp")}
# fragments are fused in the camera frame of their first depth frame; 3DMatch's intrinsics
FRAGMENT_CAMERA = {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
MIN_DEPTH_M = 0.1


@dataclass(frozen=True)
class PoolRecipe:
    """How many pairs of which kind, for one kind of scan (``indoor`` RGB-D, ``outdoor`` spinning LiDAR)."""

    kind: str = "outdoor"
    seed: int = 0
    held_out: tuple[str, ...] = ()                  # () = HELD_OUT[kind]
    calibration_sources: tuple[str, ...] | None = None  # None = CALIBRATION_SOURCES[kind]; () = none
    posed_per_stride: int = 80                      # posed pairs kept per distinct stride of a sequence (0: all)
    cut_bands: tuple[tuple[float, float], ...] = ((0.10, 0.25), (0.25, 0.50))
    cuts_per_band: int = 150
    one_scan_bands: tuple[tuple[float, float], ...] = ((0.10, 0.25), (0.25, 0.50), (0.50, 0.90))
    one_scan_per_band: int = 40
    false_loops_one_scan: int = 60
    false_loops_two_scans: int = 60
    held_out_scale: float = 0.1                     # the held-out source gets this share of each count (at least 3)
    calibration_share: float = 0.15                 # the last scans of each long sequence: the calibration split
    calibration_min_scans: int = 10
    calibration_scale: float = 0.15                 # the calibration split's share of each count
    max_false_loop_overlap: float = 0.01
    sector_deg: tuple[float, float] = (60.0, 220.0)  # LiDAR views: azimuth sector widths
    band_share: tuple[float, float] = (0.3, 0.7)    # RGB-D views: band width as a share of the image side
    rows_share: float = 0.3                         # share of RGB-D bands cut as rows instead of columns
    gap_deg: float = 30.0                           # between the two sectors of a LiDAR false loop of one scan
    gap_share: float = 0.12                         # ... and between two bands of an RGB-D one (share of the side)
    resample_cell_m: float = 0.0                    # one-scan resampling grid (0: 2 cm indoor, 8 cm LiDAR)
    dropout: tuple[float, float] = (0.1, 0.3)       # share of each resampled side's points dropped
    min_points: int = 0                             # per view (0: 1500 indoor, 3000 LiDAR)
    max_attempts: int = 300

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise DatasetError(f"kind must be one of {KINDS}, got {self.kind!r}")

    @property
    def held_out_sources(self) -> tuple[str, ...]:
        return tuple(self.held_out) or HELD_OUT[self.kind]

    @property
    def whole_calibration_sources(self) -> tuple[str, ...]:
        return CALIBRATION_SOURCES[self.kind] if self.calibration_sources is None else tuple(self.calibration_sources)

    @property
    def overlap_voxel_m(self) -> float:
        return 0.02 if self.kind == "indoor" else 0.30

    @property
    def overlap_distance_m(self) -> float:
        return 0.05 if self.kind == "indoor" else 0.45

    @property
    def overlap_key(self) -> str:
        return "5cm" if self.kind == "indoor" else "45cm"

    @property
    def cell_m(self) -> float:
        return self.resample_cell_m or (0.02 if self.kind == "indoor" else 0.08)

    @property
    def view_min_points(self) -> int:
        return self.min_points or (1500 if self.kind == "indoor" else 3000)


@dataclass
class PoolScan:
    """One scan of the pool: points in its sensor frame, its pose in its sequence's world frame, its camera."""

    key: str
    source: str
    sequence: str
    points: np.ndarray
    world_from_scan: np.ndarray
    camera: dict | None          # pinhole intrinsics (RGB-D frames and fragments); None: a spinning LiDAR
    search: np.ndarray = field(init=False, repr=False)  # voxelised for overlap measurements

    def view_coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: (u, v) pixel coordinates of the scan's camera (NaN behind it), or (azimuth deg, 0) for a
        LiDAR."""
        if self.camera is None:
            return np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360.0, np.zeros(len(points))
        z = points[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(z > MIN_DEPTH_M, self.camera["fx"] * points[:, 0] / z + self.camera["cx"], np.nan)
            v = np.where(z > MIN_DEPTH_M, self.camera["fy"] * points[:, 1] / z + self.camera["cy"], np.nan)
        return u, v


@dataclass(frozen=True)
class View:
    """What a narrowed scan keeps: a LiDAR's azimuth sector [start, start + width) degrees (axis "azimuth"), or a
    band [start, stop) of an RGB-D camera's image columns or rows (pixels)."""

    axis: str          # "azimuth", "columns", "rows", or "all"
    start: float = 0.0
    stop: float = 360.0

    def mask(self, scan: PoolScan, points: np.ndarray) -> np.ndarray:
        if self.axis == "all":
            return np.ones(len(points), bool)
        u, v = scan.view_coordinates(points)
        if self.axis == "azimuth":
            return (u - self.start) % 360.0 < (self.stop - self.start)
        coordinate = u if self.axis == "columns" else v
        with np.errstate(invalid="ignore"):
            return (coordinate >= self.start) & (coordinate < self.stop)

    def viewpoint(self, scan: PoolScan, pose: np.ndarray) -> Viewpoint:
        """The sensor of the narrowed view (exact for a single frame and a LiDAR), at ``pose`` in the cloud frame."""
        if scan.camera is None:
            return Viewpoint.spherical(pose)
        camera = scan.camera
        if self.axis == "columns":
            return Viewpoint.pinhole(pose, camera["fx"], camera["fy"], camera["cx"] - self.start, camera["cy"],
                                     int(round(self.stop - self.start)), camera["height"])
        if self.axis == "rows":
            return Viewpoint.pinhole(pose, camera["fx"], camera["fy"], camera["cx"], camera["cy"] - self.start,
                                     camera["width"], int(round(self.stop - self.start)))
        return Viewpoint.pinhole(pose, camera["fx"], camera["fy"], camera["cx"], camera["cy"], camera["width"],
                                 camera["height"])


@dataclass
class PoolSequence:
    """One sequence of the pool in the shape of a simulated drive (name, poses, scan): what KISS-SLAM runs on
    (integrations.slam_evaluation.run_drive) and what closures are planted from (planted_revisits)."""

    name: str
    poses: np.ndarray
    scans: list
    look_alikes: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.poses)

    def scan(self, index: int) -> np.ndarray:
        return self.scans[index]

    def head(self, count: int, name: str | None = None) -> "PoolSequence":
        """Its first ``count`` scans."""
        return PoolSequence(name or f"{self.name}_0-{count - 1}", self.poses[:count], self.scans[:count])

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1).sum())


def load_sequence(pool_root: str | Path, source: str, kind: str = "outdoor", split: str | None = None) -> PoolSequence:
    """The scans of ``source`` (one sequence, e.g. balm_realworld) in key order, posed in its world frame; with
    ``split`` (train, calibration, held_out), only its scans of that split (split_of_scans, the default recipe)."""
    scans, _ = load_pool(pool_root, kind, (source,))  # a sequence's splits depend on its own scans only
    keys = sorted(key for key, scan in scans.items() if scan.source == source)
    if split is not None:
        split_of = split_of_scans(scans, PoolRecipe(kind=kind))
        keys = [key for key in keys if split_of[key] == split]
    if not keys:
        raise DatasetError(f"no {source} scans{f' of the {split} split' if split else ''} under {pool_root}")
    poses = np.stack([scans[key].world_from_scan for key in keys])
    return PoolSequence("real_" + source, poses, [scans[key].points for key in keys])


# ---------------------------------------------------------------------------------------------------------------
def load_pool(pool_root: str | Path, kind: str, sources: tuple[str, ...] | None = None
              ) -> tuple[dict[str, PoolScan], list[dict]]:
    """The pool's scans of one kind (``sources``: of these sources only) and its declared pairs between them."""
    root = Path(pool_root)
    path = root / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{path} does not exist: point --pool at a real_pool folder")
    manifest = json.loads(path.read_text())
    scans = {}
    for key, entry in manifest["scans"].items():
        source = entry["path"].split("/")[1]
        if source not in SOURCES[kind] or (sources is not None and source not in sources):
            continue
        sequence = manifest["sequences"].get(entry["sequence"], {})
        if kind == "outdoor":
            camera = None
        elif "intrinsics" in sequence or "intrinsics_color" in sequence:
            camera = dict(sequence.get("intrinsics") or sequence["intrinsics_color"])
        else:
            camera = dict(FRAGMENT_CAMERA)
        points = np.load(root / entry["path"], allow_pickle=False).astype(np.float64)
        world = np.asarray(entry["T_world_scan"], np.float64)
        world[:3, :3] = project_to_rotation(world[:3, :3])
        scan = PoolScan(key, source, entry["sequence"], points, world, camera)
        scan.search = voxel_downsample(points, 0.02 if kind == "indoor" else 0.30)
        scans[key] = scan
    pairs = [p for p in manifest["pairs"] if p["src"] in scans and p["tgt"] in scans]
    return scans, pairs


def _overlap_of(source: np.ndarray, target: np.ndarray, transform: np.ndarray, distance_m: float) -> float:
    """data.overlap's figure on already voxelised clouds (0 when either is empty)."""
    if len(source) == 0 or len(target) == 0:
        return 0.0
    distances, _ = cKDTree(target).query(transform_points(transform, source), k=1, distance_upper_bound=distance_m)
    return float(np.mean(np.isfinite(distances)))


def _index_of(key: str) -> int:
    """The frame number in a scan's key (``.../full012`` -> 12, ``.../scene-0000_frame-000007`` -> 7)."""
    digits = "".join(ch for ch in key.rsplit("/", 1)[-1].rsplit("_", 1)[-1] if ch.isdigit())
    return int(digits) if digits else 0


def _pose_of(pair: dict) -> np.ndarray:
    transform = np.asarray(pair[pair["recommended_pose"]], np.float64)
    transform[:3, :3] = project_to_rotation(transform[:3, :3])
    return transform


class _Builder:
    """Draws the pairs of one split (the scans of some sources) following a recipe."""

    def __init__(self, scans: dict[str, PoolScan], declared: list[dict], recipe: PoolRecipe, scale: float,
                 rng: np.random.Generator, split: str):
        self.scans, self.recipe, self.rng, self.split = scans, recipe, rng, split
        self.scale = scale
        self.declared = [p for p in declared if p.get("recommended_pose") and p["quality"] in
                         POSITIVE_QUALITY[recipe.kind]]
        self.pairs: list[RegistrationPair] = []
        self.shortfalls: dict[str, int] = {}
        self._trees: dict[str, cKDTree] = {}

    def count(self, number: int) -> int:
        return number if self.scale >= 1.0 else max(3, int(round(number * self.scale)))

    # ----------------------------------------------------------------------------------------- helpers
    def _group(self, scan: PoolScan) -> str:
        """Train / validation unit: a stretch of a sequence (LiDAR: 22 scans, RGB-D: 5 frames), or the scene."""
        if scan.source == "regtr_3dmatch":
            return f"{scan.source}-{scan.sequence.rsplit('/', 1)[-1].split('-')[1]}"
        return f"{scan.source}-{_index_of(scan.key) // (22 if scan.camera is None else 5)}"

    def _random_view(self, scan: PoolScan, axis: str | None = None) -> View:
        recipe, rng = self.recipe, self.rng
        if scan.camera is None:
            width = rng.uniform(*recipe.sector_deg)
            start = rng.uniform(0.0, 360.0)
            return View("azimuth", start, start + width)
        axis = axis or ("rows" if rng.random() < recipe.rows_share else "columns")
        u, v = scan.view_coordinates(scan.search)
        coordinate = u if axis == "columns" else v
        low, high = np.nanpercentile(coordinate, [1, 99])
        width = rng.uniform(*recipe.band_share) * (high - low)
        start = rng.uniform(low, high - width)
        return View(axis, start, start + width)

    def _disjoint_views(self, scan: PoolScan) -> tuple[View, View]:
        """Two views of one scan with a gap between them."""
        recipe, rng = self.recipe, self.rng
        if scan.camera is None:
            room = 360.0 - 2 * recipe.gap_deg
            first_width = rng.uniform(recipe.sector_deg[0], min(recipe.sector_deg[1], room - recipe.sector_deg[0]))
            second_width = rng.uniform(recipe.sector_deg[0] / 2, room - first_width)
            start = rng.uniform(0.0, 360.0)
            second_start = start + first_width + recipe.gap_deg
            return View("azimuth", start, start + first_width), View("azimuth", second_start,
                                                                    second_start + second_width)
        axis = "rows" if rng.random() < recipe.rows_share else "columns"
        u, v = scan.view_coordinates(scan.search)
        coordinate = u if axis == "columns" else v
        low, high = np.nanpercentile(coordinate, [1, 99])
        gap = recipe.gap_share * (high - low)
        cut = rng.uniform(low + 0.3 * (high - low), high - 0.3 * (high - low))
        return View(axis, low, cut - gap / 2), View(axis, cut + gap / 2, high)

    def _tree(self, key: str) -> cKDTree:
        if key not in self._trees:
            self._trees[key] = cKDTree(self.scans[key].search)
        return self._trees[key]

    def _overlap(self, source: PoolScan, source_view: View, target: PoolScan, target_view: View,
                 transform: np.ndarray) -> float:
        """Overlap of the two views under ``transform`` (source scan frame -> target scan frame)."""
        return _overlap_of(source.search[source_view.mask(source, source.search)],
                           target.search[target_view.mask(target, target.search)], transform,
                           self.recipe.overlap_distance_m)

    def _measured_overlap(self, source: np.ndarray, target: np.ndarray, transform: np.ndarray) -> float:
        voxel = self.recipe.overlap_voxel_m
        return _overlap_of(voxel_downsample(source, voxel), voxel_downsample(target, voxel), transform,
                           self.recipe.overlap_distance_m)

    def _enough(self, scan: PoolScan, view: View) -> bool:
        return int(view.mask(scan, scan.points).sum()) >= self.recipe.view_min_points

    def _offset(self) -> np.ndarray:
        """A random rigid motion of a derived source: about the sensor's vertical axis (LiDAR z; RGB-D camera y,
        image-down), a small tilt, and a shift."""
        rng = self.rng
        angle = rng.uniform(-np.pi, np.pi)
        if self.recipe.kind == "outdoor":
            rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
            shift = np.append(rng.normal(size=2), 0.0)
            shift *= rng.uniform(1.0, 5.0) / np.linalg.norm(shift)
        else:
            rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
            shift = rng.normal(size=3)
            shift *= rng.uniform(0.2, 1.0) / np.linalg.norm(shift)
        return make_transform(random_rotation(rng, 10.0) @ rotation, shift)

    def _resample(self, points: np.ndarray) -> np.ndarray:
        """A grid of its own offset, then a random dropout."""
        cell = self.recipe.cell_m
        origin = self.rng.uniform(0.0, cell, size=3)
        points = voxel_downsample(points + origin, cell) - origin
        keep = self.rng.random(len(points)) >= self.rng.uniform(*self.recipe.dropout)
        return points[keep]

    def _add(self, kind: str, source: PoolScan, source_view: View, target: PoolScan, target_view: View,
             transform_true: np.ndarray, overlap: float, one_scan: bool, quality: str = "") -> None:
        """Cut, resample (one scan), offset and record a pair; ``transform_true`` maps the source scan's frame
        into the target scan's."""
        source_kept = source_view.mask(source, source.points)
        target_kept = target_view.mask(target, target.points)
        if one_scan:  # every measured point goes to one side only, then each side is resampled on its own grid
            to_source = self.rng.random(len(source.points)) < 0.5
            source_kept &= to_source
            target_kept &= ~to_source
        source_points, target_points = source.points[source_kept], target.points[target_kept]
        if one_scan:
            source_points, target_points = self._resample(source_points), self._resample(target_points)
        if one_scan:  # what the resampled sides really share (the drawn figure was measured before the split)
            overlap = self._measured_overlap(source_points, target_points, transform_true)
        offset = self._offset() if (one_scan or kind.startswith("false_loop")) else np.eye(4)
        name = f"{self.split}_{kind}_{len(self.pairs):04d}"
        self.pairs.append(RegistrationPair(
            name=f"{self._group(target)}/{name}", source=transform_points(offset, source_points).astype(np.float32),
            target=target_points.astype(np.float32), transform_gt=transform_true @ invert_transform(offset),
            overlap=overlap, source_viewpoint=source_view.viewpoint(source, offset),
            target_viewpoint=target_view.viewpoint(target, np.eye(4)), false_loop=kind.startswith("false_loop"),
            kind=kind, group=self._group(target), quality=quality,
            details={"source": {"scan": source.key, "view": asdict(source_view)},
                     "target": {"scan": target.key, "view": asdict(target_view)}}))

    # ----------------------------------------------------------------------------------------- kinds of pair
    def posed(self) -> None:
        recipe, rng = self.recipe, self.rng
        by_stride: dict = {}
        for pair in self.declared:  # a sequence's pairs by how many scans apart they are
            stride = abs(_index_of(pair["tgt"]) - _index_of(pair["src"]))
            by_stride.setdefault((self.scans[pair["src"]].sequence, stride), []).append(pair)
        everything = View("all")
        for _, pairs in sorted(by_stride.items()):
            keep = len(pairs) if not recipe.posed_per_stride else self.count(recipe.posed_per_stride)
            for index in sorted(rng.permutation(len(pairs))[:keep]):
                pair = pairs[index]
                source, target = self.scans[pair["src"]], self.scans[pair["tgt"]]
                transform = _pose_of(pair)
                self._add("posed", source, everything, target, everything, transform,
                          self._overlap(source, everything, target, everything, transform), False, pair["quality"])

    def posed_cuts(self) -> None:
        if not self.declared:
            return
        for low, high in self.recipe.cut_bands:
            for _ in range(self.count(self.recipe.cuts_per_band)):
                self._draw(lambda: self._posed_cut(low, high), f"posed_cut {low}-{high}")

    def _posed_cut(self, low: float, high: float) -> bool:
        pair = self.declared[int(self.rng.integers(len(self.declared)))]
        source, target = self.scans[pair["src"]], self.scans[pair["tgt"]]
        source_view, target_view = self._random_view(source), self._random_view(target)
        if not (self._enough(source, source_view) and self._enough(target, target_view)):
            return False
        transform = _pose_of(pair)
        overlap = self._overlap(source, source_view, target, target_view, transform)
        if not low <= overlap < high:
            return False
        self._add("posed_cut", source, source_view, target, target_view, transform, overlap, False, pair["quality"])
        return True

    def one_scan(self) -> None:
        for low, high in self.recipe.one_scan_bands:
            for _ in range(self.count(self.recipe.one_scan_per_band)):
                self._draw(lambda: self._one_scan(low, high), f"one_scan {low}-{high}")

    def _random_scan(self) -> PoolScan:
        """A source drawn uniformly, then one of its scans: each sensor counts alike, however many scans it
        brought (a long sequence of one LiDAR would otherwise make nearly every one-scan pair)."""
        sources = sorted({scan.source for scan in self.scans.values()})
        source = sources[int(self.rng.integers(len(sources)))]
        keys = sorted(key for key, scan in self.scans.items() if scan.source == source)
        return self.scans[keys[int(self.rng.integers(len(keys)))]]

    def _one_scan(self, low: float, high: float) -> bool:
        scan = self._random_scan()
        first = self._random_view(scan)
        second = self._random_view(scan, first.axis if scan.camera is not None else None)
        if not (self._enough(scan, first) and self._enough(scan, second)):
            return False
        overlap = self._overlap(scan, first, scan, second, np.eye(4))
        if not low <= overlap < high:
            return False
        self._add("one_scan", scan, first, scan, second, np.eye(4), overlap, True)
        return True

    def false_loops(self) -> None:
        for _ in range(self.count(self.recipe.false_loops_one_scan)):
            self._draw(self._false_loop_one_scan, "false_loop_one_scan")
        sequences = {}
        for scan in self.scans.values():
            sequences.setdefault(scan.sequence, []).append(scan.key)
        if any(len(keys) >= 2 for keys in sequences.values()):
            for _ in range(self.count(self.recipe.false_loops_two_scans)):
                self._draw(lambda: self._false_loop_two_scans(sequences), "false_loop_two_scans")

    def _false_loop_one_scan(self) -> bool:
        scan = self._random_scan()
        first, second = self._disjoint_views(scan)
        if not (self._enough(scan, first) and self._enough(scan, second)):
            return False
        overlap = self._overlap(scan, first, scan, second, np.eye(4))
        if overlap >= self.recipe.max_false_loop_overlap:
            return False
        self._add("false_loop_one_scan", scan, first, scan, second, np.eye(4), overlap, True)
        return True

    def _false_loop_two_scans(self, sequences: dict) -> bool:
        rng = self.rng
        keys = [k for k in sorted(sequences) if len(sequences[k]) >= 2]
        members = sequences[keys[int(rng.integers(len(keys)))]]
        first, second = rng.choice(len(members), 2, replace=False)
        source, target = self.scans[members[first]], self.scans[members[second]]
        source_view, target_view = self._random_view(source), self._random_view(target)
        if not (self._enough(source, source_view) and self._enough(target, target_view)):
            return False
        transform = invert_transform(target.world_from_scan) @ source.world_from_scan
        overlap = self._overlap(source, source_view, target, target_view, transform)
        if overlap >= self.recipe.max_false_loop_overlap:
            return False
        self._add("false_loop_two_scans", source, source_view, target, target_view, transform, overlap, False)
        return True

    def _draw(self, attempt, what: str) -> None:
        """Up to max_attempts draws for one pair; a pair not found is counted in ``shortfalls`` (a small split
        may not hold it, e.g. two nearly equal frames cut to 5 % overlap)."""
        for _ in range(self.recipe.max_attempts):
            if attempt():
                return
        self.shortfalls[what] = self.shortfalls.get(what, 0) + 1


def split_of_scans(scans: dict[str, PoolScan], recipe: PoolRecipe) -> dict[str, str]:
    """The split of every scan: ``held_out`` (its source is held out), ``calibration`` (among the last
    ``calibration_share`` of a long sequence's scans) or ``train``."""
    held, calibrating = recipe.held_out_sources, recipe.whole_calibration_sources
    unknown = (set(held) | set(calibrating)) - set(SOURCES[recipe.kind])
    if unknown:
        raise DatasetError(f"held-out / calibration sources {sorted(unknown)} are not {recipe.kind} sources "
                           f"{SOURCES[recipe.kind]}")
    if set(held) & set(calibrating):
        raise DatasetError(f"sources {sorted(set(held) & set(calibrating))} cannot be both held out and calibration")
    sequences: dict = {}
    for scan in scans.values():
        sequences.setdefault(scan.sequence, []).append(scan)
    splits = {}
    for members in sequences.values():
        members = sorted(members, key=lambda scan: _index_of(scan.key))
        first_calibration = (len(members) - int(round(recipe.calibration_share * len(members)))
                             if len(members) >= recipe.calibration_min_scans else len(members))
        for rank, scan in enumerate(members):
            splits[scan.key] = ("held_out" if scan.source in held else
                                "calibration" if rank >= first_calibration or scan.source in calibrating else "train")
    return splits


def build_pool_pairs(pool_root: str | Path, recipe: PoolRecipe, progress: bool = True
                     ) -> dict[str, list[RegistrationPair]]:
    """The ``train``, ``calibration`` and ``held_out`` pairs of the recipe (module docstring)."""
    scans, declared = load_pool(pool_root, recipe.kind)
    split_of = split_of_scans(scans, recipe)
    splits = {}
    for number, (split, scale) in enumerate((("train", 1.0), ("calibration", recipe.calibration_scale),
                                             ("held_out", recipe.held_out_scale))):
        members = {key: scan for key, scan in scans.items() if split_of[key] == split}
        if not members:
            raise DatasetError(f"the pool has no {recipe.kind} scans for the {split} split")
        rng = np.random.default_rng([recipe.seed, number])
        builder = _Builder(members, [p for p in declared if p["src"] in members and p["tgt"] in members], recipe,
                           scale, rng, split)
        steps = (builder.posed, builder.posed_cuts, builder.one_scan, builder.false_loops)
        from tqdm import tqdm

        for step in tqdm(steps, desc=f"{split} pairs", unit="kind", disable=not progress):
            step()
        if builder.shortfalls:
            print(f"real_pool: {split}: pairs not found in {recipe.max_attempts} draws: "
                  + ", ".join(f"{what} x{count}" for what, count in sorted(builder.shortfalls.items())),
                  file=sys.stderr)
        splits[split] = builder.pairs
    return splits
