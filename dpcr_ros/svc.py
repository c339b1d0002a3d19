"""Sight-view constraint (SVC): reject hypotheses that put one cloud inside the free space the other sensor saw.

docs/METHOD.md section 3 (our design; the SVC paper's exact test is not public). A sensor sees through free space:
along each viewing direction, everything nearer than the first surface it measured is empty. If a hypothesis moves
source points into that empty space of the target sensor, the hypothesis is physically impossible, whatever the
correspondences say. SVC only REJECTS such impossibilities; it never picks a winner (paper Alg. 1 filters with it).

The test, per pair (the depth buffers are built once) and vectorised over hypotheses:

1. Depth buffer of each cloud seen from its own sensor: viewing directions are binned (pinhole: square blocks of
   ``pinhole_bin_px`` pixels; spherical: azimuth x elevation cells), each bin keeps the nearest range (metres).
   A min-filter over ``neighbourhood_bins`` around each bin makes the test conservative at depth edges, where a
   surface seen in one bin by one sensor lands in the next bin for the other.
2. Source points, moved by the hypothesis into the target frame and then into the target sensor frame, are
   projected. A point is *checked* when it lands in a bin the target observed (own bin occupied, range >=
   ``min_range_m``); it *violates* when its range is shorter than the (filtered) target range r there minus the
   margin delta(r) = ``margin_m`` + ``margin_per_range`` * r. Mirrored: target points moved by the inverse
   hypothesis and seen from the source sensor.
3. violation ratio = violating / max(checked, ``min_checked_points``), the larger of the two directions. Points
   behind the target surface (occluded) count as checked: at low overlap and the right pose most checked points are
   occluded, and a denominator of "points near the surface" would let a handful of noisy points reject the ground
   truth. The ``min_checked_points`` floor keeps a few points of thin evidence from rejecting anything.
   A hypothesis passes when its ratio <= ``max_violation_ratio``.

Fragments fused from a moving camera (3DMatch) are only approximately single-view: a surface seen by a later frame
may be missing from the first frame's view and appear "in front" of it; depth noise and the displacement caused by
a small rotation error grow with range. Hence a margin with a range-proportional part and a ratio above zero.
If a cloud's viewpoint is unknown, do not guess: leave SVC off (pipeline.Verifier does).

Measured with ``python benchmarks/bench_svc.py`` (2-core CPU; clouds voxelised at 5 cm / 30 cm; mirror on). Indoor
preset (delta = 10 cm + 2 % of range, rho = 0.10) on 18 pairs: 3 real (3DMatch redkitchen Kinect frames 10 -> 0 and
49 -> 0 with their exact pinhole, fused fragments 1 -> 0 with a pinhole at the origin), 9 simulated TSDF fragment
pairs (dpcr_ros.data.simulator, overlap 0.08-0.6) and 6 ray-cast single-frame pairs (data/simulator/box_views.py):

    ground truth rejected              0 / 18 pairs (largest ground-truth violation ratio 0.003; real 0.002)
    SC2 hypotheses, precise            0.3 % rejected (RE < 3 deg and TE < 10 cm; real pairs 0.0 %)
    SC2 hypotheses, correct            8.1 % rejected (RE < 15 deg, TE < 30 cm; real: 0.7 % frames, 3.7 % fragments;
                                       the imprecise ones: a 5 deg error moves points 25 cm at 3 m)
    SC2 hypotheses, wrong              83.3 % rejected (real: 97.8 % frames, 92.6 % fragments)
    GT perturbed 20-90 deg / 0.5-2 m   49.0 % rejected (the rest mostly leave the other sensor's view: no evidence)
    pairs losing every correct hypothesis from the 100 that Algorithm 1 keeps: 0 / 16

Outdoor preset (delta = 60 cm + 2 % of range, rho = 0.10, min range 2 m, 1 deg bins) on 10 pairs (the real
KITTI-format HDL-64E pair with a spherical viewpoint at the origin, 9 simulated LiDAR pairs): ground truth rejected
0 / 10 (largest ratio 0.016; real 0.000), SC2 precise (RE < 1 deg, TE < 30 cm) 0.0 %, SC2 correct (5 deg / 60 cm)
8.9 %, SC2 wrong 90.0 % (real 83.1 %), GT perturbed 20-90 deg / 0.5-2 m 94.4 %, top-100 lost 0 / 4.
Cost: about 1.2 ms per hypothesis (both directions, 5000 points each), so ~0.15 s for Algorithm 1's first ~120.
The script also prints the sweep over delta and rho behind this choice: e.g. rho 0.2 rejects only 1-2 % of the
correct SC2 hypotheses but 15-25 percentage points fewer of the wrong ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import minimum_filter

from dpcr_ros.clouds import validate_cloud
from dpcr_ros.errors import DpcrError, InvalidTransformError
from dpcr_ros.geometry import invert_transform, validate_transform

PINHOLE = "pinhole"
SPHERICAL = "spherical"


@dataclass(frozen=True, eq=False)
class Viewpoint:
    """Where a cloud was seen from and through which sensor model.

    ``pose`` is the 4 x 4 sensor pose in the cloud's frame (sensor-frame point -> cloud-frame point); identity for a
    cloud expressed in its sensor frame (a 3DMatch fragment, a PointCloud2 in the sensor frame).
    Pinhole (RGB-D): camera looks along +z, x right, y down; intrinsics in pixels (defaults: Kinect, 585 / 585 /
    320 / 240, 640 x 480). Spherical (LiDAR): bins of ``azimuth_resolution_deg`` x ``elevation_resolution_deg``
    over the full sphere, azimuth about +z from +x.
    """

    model: str = PINHOLE
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    width: int = 640
    height: int = 480
    azimuth_resolution_deg: float = 1.0
    elevation_resolution_deg: float = 1.0

    def __post_init__(self) -> None:
        if self.model not in (PINHOLE, SPHERICAL):
            raise DpcrError(f"Viewpoint.model must be {PINHOLE!r} or {SPHERICAL!r}, got {self.model!r}")
        pose = validate_transform(self.pose, "viewpoint pose").copy()
        pose.setflags(write=False)  # frozen means frozen: the pose array cannot be edited in place either
        object.__setattr__(self, "pose", pose)
        if self.model == PINHOLE:
            if not (self.fx > 0 and self.fy > 0 and self.width >= 1 and self.height >= 1):
                raise DpcrError(f"pinhole intrinsics must be positive, got fx={self.fx} fy={self.fy} "
                                 f"size={self.width}x{self.height}")
        elif not (self.azimuth_resolution_deg > 0 and self.elevation_resolution_deg > 0):
            raise DpcrError("spherical bin sizes must be > 0 deg")

    def _key(self) -> tuple:
        return (self.model, self.pose.tobytes(), self.fx, self.fy, self.cx, self.cy, self.width, self.height,
                self.azimuth_resolution_deg, self.elevation_resolution_deg)

    def __eq__(self, other) -> bool:
        return isinstance(other, Viewpoint) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @classmethod
    def pinhole(cls, pose: np.ndarray | None = None, fx: float = 585.0, fy: float = 585.0, cx: float = 320.0,
                cy: float = 240.0, width: int = 640, height: int = 480) -> "Viewpoint":
        """A depth camera at ``pose`` (identity: the cloud is in the camera frame)."""
        return cls(PINHOLE, np.eye(4) if pose is None else pose, fx, fy, cx, cy, width, height)

    @classmethod
    def spherical(cls, pose: np.ndarray | None = None, azimuth_resolution_deg: float = 1.0,
                  elevation_resolution_deg: float = 1.0) -> "Viewpoint":
        """A spinning LiDAR at ``pose`` (identity: the cloud is in the scanner frame)."""
        return cls(SPHERICAL, np.eye(4) if pose is None else pose,
                   azimuth_resolution_deg=azimuth_resolution_deg, elevation_resolution_deg=elevation_resolution_deg)

    def grid_shape(self, pinhole_bin_px: int) -> tuple[int, int]:
        """(rows, columns) of the depth buffer."""
        if self.model == PINHOLE:
            return -(-self.height // pinhole_bin_px), -(-self.width // pinhole_bin_px)
        return int(np.ceil(180.0 / self.elevation_resolution_deg)), int(np.ceil(360.0 / self.azimuth_resolution_deg))

    def project(self, points_sensor: np.ndarray, pinhole_bin_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bin of each point (..., 3) given in the SENSOR frame: (flat bin index, range m, in-view mask)."""
        rows, columns = self.grid_shape(pinhole_bin_px)
        x, y, z = points_sensor[..., 0], points_sensor[..., 1], points_sensor[..., 2]
        ranges = np.sqrt(x * x + y * y + z * z)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.model == PINHOLE:
                in_front = z > 1e-6
                u = np.where(in_front, self.fx * x / z + self.cx, -1.0)
                v = np.where(in_front, self.fy * y / z + self.cy, -1.0)
                in_view = in_front & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
                row = np.floor(v / pinhole_bin_px)
                column = np.floor(u / pinhole_bin_px)
            else:
                in_view = ranges > 1e-6
                azimuth = np.degrees(np.arctan2(y, x)) + 180.0  # [0, 360]
                elevation = np.degrees(np.arcsin(np.clip(z / np.maximum(ranges, 1e-12), -1.0, 1.0))) + 90.0
                row = np.minimum(np.floor(elevation / self.elevation_resolution_deg), rows - 1)
                column = np.floor(azimuth / self.azimuth_resolution_deg) % columns
        row = np.where(in_view, row, 0).astype(np.int64)
        column = np.where(in_view, column, 0).astype(np.int64)
        return row * columns + column, ranges, in_view


@dataclass(frozen=True)
class SVCConfig:
    """Parameters of the sight-view constraint (docs/METHOD.md section 3).

    margin_m: delta, metres a point must be in FRONT of the observed surface to violate free space (noise, GT error,
        multi-frame fusion). margin_per_range: extra margin per metre of the observed range (dimensionless; depth
        noise and the displacement of a small rotation error grow with range): delta(r) = margin_m +
        margin_per_range * r. max_violation_ratio: rho, the largest violation ratio a hypothesis may have and pass.
    min_range_m: points nearer to a sensor than this are neither binned nor checked (sensors see nothing there).
    pinhole_bin_px: side of a pinhole depth-buffer bin, pixels (a 5 cm voxel spans ~10-30 px at 1-3 m).
    neighbourhood_bins: radius of the min-filter over the depth buffer, bins (1 = 3 x 3).
    min_checked_points: floor of the ratio's denominator (thin evidence does not reject).
    max_points: at most this many points per cloud are checked (a fixed random subset); all are binned.
    mirror: also check the target seen from the source viewpoint.
    """

    margin_m: float = 0.10
    margin_per_range: float = 0.02
    max_violation_ratio: float = 0.10
    min_range_m: float = 0.30
    pinhole_bin_px: int = 8
    neighbourhood_bins: int = 1
    min_checked_points: int = 50
    max_points: int = 5000
    mirror: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.margin_m) and self.margin_m >= 0):
            raise DpcrError(f"SVCConfig.margin_m must be a distance >= 0 m, got {self.margin_m}")
        if not (np.isfinite(self.margin_per_range) and 0 <= self.margin_per_range < 1):
            raise DpcrError(f"SVCConfig.margin_per_range must be in [0, 1), got {self.margin_per_range}")
        if not 0 <= self.max_violation_ratio <= 1:
            raise DpcrError(f"SVCConfig.max_violation_ratio must be in [0, 1], got {self.max_violation_ratio}")
        if not self.min_range_m >= 0:
            raise DpcrError(f"SVCConfig.min_range_m must be >= 0 m, got {self.min_range_m}")
        if self.pinhole_bin_px < 1 or self.neighbourhood_bins < 0 or self.min_checked_points < 1 or self.max_points < 1:
            raise DpcrError("SVCConfig: pinhole_bin_px, min_checked_points, max_points must be >= 1 and "
                             "neighbourhood_bins >= 0")

    @classmethod
    def indoor(cls) -> "SVCConfig":
        """RGB-D frames and fused 3DMatch-style fragments."""
        return cls()

    @classmethod
    def outdoor(cls) -> "SVCConfig":
        """LiDAR scans voxelised at ~30 cm."""
        return cls(margin_m=0.60, margin_per_range=0.02, min_range_m=2.0)


class _DepthBuffer:
    """Nearest range per viewing-direction bin of one cloud seen from its viewpoint."""

    def __init__(self, cloud: np.ndarray, viewpoint: Viewpoint, config: SVCConfig):
        self.viewpoint, self.config = viewpoint, config
        self.sensor_from_cloud = invert_transform(viewpoint.pose)
        self.shape = viewpoint.grid_shape(config.pinhole_bin_px)
        points_sensor = cloud @ self.sensor_from_cloud[:3, :3].T + self.sensor_from_cloud[:3, 3]
        bins, ranges, in_view = viewpoint.project(points_sensor, config.pinhole_bin_px)
        keep = in_view & (ranges >= config.min_range_m)
        nearest = np.full(self.shape[0] * self.shape[1], np.inf)
        np.minimum.at(nearest, bins[keep], ranges[keep])
        self.occupied = np.isfinite(nearest)
        size = 2 * config.neighbourhood_bins + 1
        # Azimuth wraps around on a spherical buffer; beyond a pinhole image there is nothing (inf).
        modes = ("constant", "wrap") if viewpoint.model == SPHERICAL else "constant"
        nearest = minimum_filter(nearest.reshape(self.shape), size=size, mode=modes, cval=np.inf).reshape(-1)
        # A point violates free space when nearer than this (metres, inf where unobserved).
        self.free_until = nearest * (1.0 - config.margin_per_range) - config.margin_m

    def count_violations(self, cloud_from_points: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For (k, 4, 4) transforms that move ``points`` into this buffer's cloud frame: (violating, checked)."""
        sensor_from_points = (self.sensor_from_cloud @ cloud_from_points).astype(np.float32)
        # float32 batched matmul: ranges up to ~100 m keep sub-millimetre precision, at half the memory traffic.
        moved = np.matmul(points.astype(np.float32, copy=False), np.swapaxes(sensor_from_points[:, :3, :3], 1, 2))
        moved += sensor_from_points[:, None, :3, 3]
        bins, ranges, in_view = self.viewpoint.project(moved, self.config.pinhole_bin_px)
        checked = in_view & (ranges >= self.config.min_range_m) & self.occupied[bins]
        violating = checked & (ranges < self.free_until[bins])
        return violating.sum(axis=1), checked.sum(axis=1)


class SightViewConstraint:
    """SVC for one pair: build both depth buffers once, then test many hypotheses (source -> target transforms)."""

    _POINTS_PER_CHUNK = 2_000_000  # hypotheses x points moved at once (bounds memory to ~100 MB)

    def __init__(self, source: np.ndarray, target: np.ndarray, source_viewpoint: Viewpoint,
                 target_viewpoint: Viewpoint, config: SVCConfig | None = None):
        self.config = SVCConfig() if config is None else config
        source = validate_cloud(source, "source")
        target = validate_cloud(target, "target")
        self.target_buffer = _DepthBuffer(target, target_viewpoint, self.config)
        self.source_buffer = _DepthBuffer(source, source_viewpoint, self.config)
        rng = np.random.default_rng(0)  # fixed subset: the same hypotheses always get the same ratio
        self.source_points = self._subset(source, rng)
        self.target_points = self._subset(target, rng)

    def _subset(self, cloud: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if len(cloud) <= self.config.max_points:
            return cloud
        return cloud[np.sort(rng.choice(len(cloud), self.config.max_points, replace=False))]

    def violation_ratios(self, hypotheses: np.ndarray) -> np.ndarray:
        """(K,) violation ratio of each (K, 4, 4) hypothesis, the larger of the two directions."""
        hypotheses = np.asarray(hypotheses, dtype=np.float64)
        if hypotheses.ndim == 2:
            hypotheses = hypotheses[None]
        if hypotheses.ndim != 3 or hypotheses.shape[1:] != (4, 4) or not np.all(np.isfinite(hypotheses)):
            raise InvalidTransformError(f"SVC needs finite (K, 4, 4) hypotheses, got shape {hypotheses.shape}")
        ratios = np.empty(len(hypotheses))
        chunk = max(1, self._POINTS_PER_CHUNK // max(len(self.source_points), len(self.target_points)))
        for start in range(0, len(hypotheses), chunk):
            block = hypotheses[start:start + chunk]
            ratios[start:start + chunk] = self._ratio(self.target_buffer, block, self.source_points)
            if self.config.mirror:
                mirror = self._ratio(self.source_buffer, invert_transform(block), self.target_points)
                ratios[start:start + chunk] = np.maximum(ratios[start:start + chunk], mirror)
        return ratios

    def _ratio(self, buffer: _DepthBuffer, transforms: np.ndarray, points: np.ndarray) -> np.ndarray:
        violating, checked = buffer.count_violations(transforms, points)
        return violating / np.maximum(checked, self.config.min_checked_points)

    def passes(self, hypotheses: np.ndarray) -> np.ndarray:
        """(K,) bool: True where the hypothesis is physically possible (ratio <= max_violation_ratio)."""
        return self.check(hypotheses)[1]

    def check(self, hypotheses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(violation ratios (K,), passes (K,) bool) in one pass over the hypotheses."""
        ratios = self.violation_ratios(hypotheses)
        return ratios, ratios <= self.config.max_violation_ratio
