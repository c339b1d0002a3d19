"""A real validation set built by recipe from the shared real scans (docs/REAL_DATA.md): real RGB-D pairs of low
overlap and false loop closures, each with its exact (narrowed) viewpoints so that SVC can stay on. For reporting,
not fitting.

    python -m dpcr_ros.data real-validation:../shared/data --out real_val
    evaluate --checkpoint dpcr_ros/weights/decision_kpcnn.pt --pairs real_val [--no-svc]

The clouds are derived from the shared scans and written outside the package (their licences forbid shipping them).

**Lower overlap by narrowing the sensor's view, not by plane cuts.** A plane cut leaves a hole where the sensor saw
a surface, and SVC then rightly finds the other cloud in "free space" and rejects the ground truth. Here each cloud
keeps only the points that project into a band of image columns (or rows) of one Kinect camera that saw it (exact
pinhole: fx = fy = 585, cx = 320, cy = 240, 640 x 480), and its viewpoint becomes that camera with the narrowed
image: principal point shifted by the band's start, width (or height) the band's. The cut surfaces are the band's
frustum planes, which pass through that camera's centre, so every bin of the narrowed depth buffer is exactly what
the camera saw and nothing it saw within the band is missing. Cameras:

* the three single Kinect frames (00, 10, 49: frames 8, 18, 57 of redkitchen's fragment 0): their own camera;
* fragment 0 (fused from 50 frames): any of its 50 camera poses (``cloud_bin_0_camera_poses.npy``); a band of a
  later camera keeps the points that camera's narrowed frustum holds, which include what that camera saw;
* fragment 1 (no trajectory shipped): its first camera, the fragment's frame (origin, +z).

The frames are fused into fragment 0, so a frame is never paired with fragment 0 (they share measurements).
Ground truth comes from the shared manifest: frame 00's camera is fragment 0's frame; frames 10 and 49 map into it by
their manifest transforms (equal to cameras 10 and 49 of the trajectory); fragment 1 by redkitchen_1_to_0.

Pairs (deterministic from ``seed``):

* **overlapping pairs**: a random band of the source's camera, then the band of the target's camera whose overlap
  (fraction of source points within 5 cm of the target under the ground truth, dpcr_ros.data.overlap; the recorded
  ``overlap_gt``) falls in the wanted band of overlap: 5-10 %, 10-25 % and 25-50 % by default;
* **false loops of one scan**: two disjoint bands of one cloud's camera (a gap of at least ``min_gap_px``), the
  source moved by a random rigid offset (uniform rotation, 1-3 m) so that they do not truly overlap; its viewpoint
  moves with it;
* **false loops of two scans**: bands of two different clouds that see different parts of the kitchen (overlap
  under the ground truth below ``max_false_loop_overlap``), also moved apart by a random offset.

A false loop is marked ``false_loop: true`` in the manifest: no hypothesis of it is correct (evaluate counts each
accepted one as a false accept). Its ``T_src_to_tgt`` is where the source really lies relative to the target, for
the record only. The scanned bunny and the KITTI-like scans are not used: against an indoor scan their scale or
sensor makes the task trivial, not a false loop a kitchen robot meets.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.clouds import load_cloud, voxel_downsample
from dpcr_ros.data.registration import RegistrationPair
from dpcr_ros.data.overlap import INDOOR_OVERLAP_DISTANCE_M, overlap_ratio
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import invert_transform, make_transform, project_to_rotation, random_rotation, transform_points
from dpcr_ros.svc import Viewpoint

KINECT = {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
MIN_DEPTH_M = 0.1  # points nearer to a camera than this do not project into its image
_SEARCH_VOXEL_M = 0.02  # the band search measures overlap on clouds voxelised at this size (the recorded one: all)


@dataclass(frozen=True)
class RealCloud:
    """A real cloud of ../shared/data, the Kinect cameras that saw it (poses in the cloud's frame) and where the cloud
    frame lies in the common frame (fragment 0's, = frame 00's camera)."""

    key: str
    points: np.ndarray
    camera_poses: np.ndarray            # (C, 4, 4), camera -> cloud frame
    world_from_cloud: np.ndarray        # 4 x 4, cloud frame -> fragment 0's frame
    fused_into: str | None = None       # the fragment this frame is fused into (never paired with it)


@dataclass(frozen=True)
class Band:
    """Image columns (``axis`` "columns") or rows [start, stop) of camera ``camera`` of a RealCloud."""

    camera: int
    axis: str
    start: int
    stop: int

    def viewpoint(self, camera_pose: np.ndarray) -> Viewpoint:
        """The narrowed pinhole: the same camera, an image of only the band (principal point shifted)."""
        if self.axis == "columns":
            return Viewpoint.pinhole(camera_pose, KINECT["fx"], KINECT["fy"], KINECT["cx"] - self.start, KINECT["cy"],
                                     self.stop - self.start, KINECT["height"])
        return Viewpoint.pinhole(camera_pose, KINECT["fx"], KINECT["fy"], KINECT["cx"], KINECT["cy"] - self.start,
                                 KINECT["width"], self.stop - self.start)


@dataclass(frozen=True)
class RecipeConfig:
    """How many pairs of which kind; band sizes in pixels of the 640 x 480 image."""

    seed: int = 0
    overlap_bands: tuple[tuple[float, float], ...] = ((0.05, 0.10), (0.10, 0.25), (0.25, 0.50))
    pairs_per_band: tuple[int, ...] = (12, 12, 8)
    false_loops_one_scan: int = 5
    false_loops_two_scans: int = 5
    column_width_px: tuple[int, int] = (200, 380)
    row_height_px: tuple[int, int] = (180, 300)
    rows_share: float = 0.3                 # share of bands cut as rows instead of columns
    min_gap_px: int = 80                    # between the two bands of a false loop of one scan
    min_search_points: int = 2000           # points of each band at the search voxel (2 cm)
    max_false_loop_overlap: float = 0.01
    offset_translation_m: tuple[float, float] = (1.0, 3.0)
    search_step_px: int = 8
    max_attempts: int = 200



# ---------------------------------------------------------------------------------------------------------------


def load_real_clouds(shared_root: str | os.PathLike) -> dict[str, RealCloud]:
    """The five indoor clouds of ../shared/data with their cameras and ground truth in fragment 0's frame."""
    root = Path(shared_root)
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise DatasetError(f"{manifest_path} does not exist: the real validation set is built from ../shared/data")
    manifest = json.loads(manifest_path.read_text())
    pairs = {pair["name"]: pair for pair in manifest["pairs"]}

    def ground_truth(name: str) -> np.ndarray:
        transform = np.asarray(pairs[name]["T_src_to_tgt"], dtype=np.float64)
        transform[:3, :3] = project_to_rotation(transform[:3, :3])
        return transform

    trajectory = np.load(root / "3dmatch_redkitchen" / "cloud_bin_0_camera_poses.npy", allow_pickle=False)
    if trajectory.shape != (50, 4, 4) or not np.allclose(trajectory[0], np.eye(4), atol=1e-6):
        raise DatasetError("cloud_bin_0_camera_poses.npy should hold 50 poses, the first the fragment's frame")
    single = np.eye(4)[None]
    world = {"3dmatch_rgbd/redkitchen_frames_00": np.eye(4),
             "3dmatch_rgbd/redkitchen_frames_10": ground_truth("redkitchen_frames_10_to_0"),
             "3dmatch_rgbd/redkitchen_frames_49": ground_truth("redkitchen_frames_49_to_0"),
             "3dmatch_redkitchen/cloud_bin_0": np.eye(4),
             "3dmatch_redkitchen/cloud_bin_1": ground_truth("redkitchen_1_to_0")}
    clouds = {}
    for key, world_from_cloud in world.items():
        points = load_cloud(root / manifest["clouds"][key]["file"])
        is_frame = key.startswith("3dmatch_rgbd/")
        cameras = trajectory if key.endswith("cloud_bin_0") else single
        clouds[key] = RealCloud(key, points, cameras, world_from_cloud,
                                "3dmatch_redkitchen/cloud_bin_0" if is_frame else None)
    return clouds


def pixel_coordinates(points: np.ndarray, camera_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, in_image) of cloud-frame points in the full Kinect image of the camera at ``camera_pose``."""
    in_camera = transform_points(invert_transform(camera_pose), points)
    z = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > MIN_DEPTH_M, KINECT["fx"] * in_camera[:, 0] / z + KINECT["cx"], -1.0)
        v = np.where(z > MIN_DEPTH_M, KINECT["fy"] * in_camera[:, 1] / z + KINECT["cy"], -1.0)
    in_image = (z > MIN_DEPTH_M) & (u >= 0) & (u < KINECT["width"]) & (v >= 0) & (v < KINECT["height"])
    return u, v, in_image


def band_mask(points: np.ndarray, camera_pose: np.ndarray, band: Band) -> np.ndarray:
    """Points that project into ``band`` of the camera's image (the narrowed view)."""
    u, v, in_image = pixel_coordinates(points, camera_pose)
    coordinate = u if band.axis == "columns" else v
    return in_image & (coordinate >= band.start) & (coordinate < band.stop)


class _Searchable:
    """A cloud voxelised for the band search, with pixel coordinates per camera computed on demand."""

    def __init__(self, cloud: RealCloud):
        self.cloud = cloud
        self.points = voxel_downsample(cloud.points, _SEARCH_VOXEL_M)
        self._pixels: dict[int, tuple] = {}

    def coordinates(self, camera: int, axis: str) -> np.ndarray:
        if camera not in self._pixels:
            self._pixels[camera] = pixel_coordinates(self.points, self.cloud.camera_poses[camera])
        u, v, in_image = self._pixels[camera]
        return np.where(in_image, u if axis == "columns" else v, -1.0)

    def mask(self, band: Band) -> np.ndarray:
        coordinate = self.coordinates(band.camera, band.axis)
        return (coordinate >= band.start) & (coordinate < band.stop)


def _random_band(rng: np.random.Generator, config: RecipeConfig, cameras: int, axis: str | None = None) -> Band:
    axis = axis or ("rows" if rng.random() < config.rows_share else "columns")
    size, (low, high) = ((KINECT["width"], config.column_width_px) if axis == "columns"
                         else (KINECT["height"], config.row_height_px))
    width = int(rng.integers(low, high + 1))
    start = int(rng.integers(0, size - width + 1))
    return Band(int(rng.integers(cameras)), axis, start, start + width)


def _random_offset(rng: np.random.Generator, config: RecipeConfig) -> np.ndarray:
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return make_transform(random_rotation(rng), direction * rng.uniform(*config.offset_translation_m))


def _overlap_of(moved_source: np.ndarray, target: np.ndarray) -> float:
    distances, _ = cKDTree(target).query(moved_source, k=1, distance_upper_bound=INDOOR_OVERLAP_DISTANCE_M)
    return float(np.mean(np.isfinite(distances)))


def _crop(cloud: RealCloud, band: Band) -> tuple[np.ndarray, Viewpoint]:
    points = cloud.points[band_mask(cloud.points, cloud.camera_poses[band.camera], band)]
    return points, band.viewpoint(cloud.camera_poses[band.camera])


def _target_bands(rng, config: RecipeConfig, target: _Searchable, axis: str):
    """Every band of one random width and camera of ``target`` along ``axis``, by search_step_px."""
    probe = _random_band(rng, config, len(target.cloud.camera_poses), axis)
    width, size = probe.stop - probe.start, KINECT["width" if axis == "columns" else "height"]
    return [Band(probe.camera, axis, start, start + width) for start in range(0, size - width + 1,
                                                                               config.search_step_px)]


def _pair_from_bands(name, kind, source_cloud: RealCloud, target_cloud: RealCloud, source_band: Band,
                     target_band: Band, offset: np.ndarray) -> RegistrationPair:
    source, source_viewpoint = _crop(source_cloud, source_band)
    target, target_viewpoint = _crop(target_cloud, target_band)
    transform_true = invert_transform(target_cloud.world_from_cloud) @ source_cloud.world_from_cloud
    overlap = overlap_ratio(source, target, transform_true)
    # the offset moves the source (and its sensor) elsewhere: points and viewpoint pose by it, ground truth undone
    moved = transform_points(offset, source)
    moved_viewpoint = Viewpoint.pinhole(offset @ source_viewpoint.pose, source_viewpoint.fx, source_viewpoint.fy,
                                        source_viewpoint.cx, source_viewpoint.cy, source_viewpoint.width,
                                        source_viewpoint.height)
    dataset = "derived from the shared real scans by dpcr_ros.data.sources.real_validation"
    return RegistrationPair(name, moved.astype(np.float32), target.astype(np.float32),
                            transform_true @ invert_transform(offset), overlap, moved_viewpoint, target_viewpoint,
                            false_loop=kind != "overlap", kind=kind, group=f"real_validation/{kind}",
                            details={"source": {"dataset": dataset, "from": source_cloud.key,
                                                "band": asdict(source_band)},
                                     "target": {"dataset": dataset, "from": target_cloud.key,
                                                "band": asdict(target_band)},
                                     "entry": {"offset": np.asarray(offset).tolist()}})


def _pairable(clouds: dict[str, RealCloud]) -> list[tuple[str, str]]:
    """Ordered (source, target) of different clouds that share no measurement."""
    return [(a, b) for a in clouds for b in clouds
            if a != b and clouds[a].fused_into != b and clouds[b].fused_into != a]


def build_real_validation(shared_root: str | os.PathLike, config: RecipeConfig = RecipeConfig(),
                          progress: bool = True) -> list[RegistrationPair]:
    """The pairs of the recipe (module docstring); deterministic from ``config.seed``."""
    from tqdm import tqdm

    rng = np.random.default_rng(config.seed)
    clouds = load_real_clouds(shared_root)
    searchable = {key: _Searchable(cloud) for key, cloud in clouds.items()}
    combinations = _pairable(clouds)
    plan = [("overlap", band) for band, count in zip(config.overlap_bands, config.pairs_per_band)
            for _ in range(count)]
    plan += [("false_loop_one_scan", None)] * config.false_loops_one_scan
    plan += [("false_loop_two_scans", None)] * config.false_loops_two_scans
    pairs = []
    for number, (kind, wanted) in enumerate(tqdm(plan, desc="real pairs", unit="pair", disable=not progress)):
        for _ in range(config.max_attempts):
            if kind == "false_loop_one_scan":
                pair = _one_scan_false_loop(rng, config, clouds, searchable, number)
            else:
                source_key, target_key = combinations[int(rng.integers(len(combinations)))]
                pair = _two_cloud_pair(rng, config, clouds[source_key], clouds[target_key], searchable[source_key],
                                       searchable[target_key], kind, wanted, number)
            if pair is not None:
                pairs.append(pair)
                break
        else:
            raise DatasetError(f"no {kind} pair {wanted or ''} found in {config.max_attempts} attempts")
    return pairs


def _two_cloud_pair(rng, config, source_cloud, target_cloud, source, target, kind, wanted, number):
    source_band = _random_band(rng, config, len(source_cloud.camera_poses))
    source_mask = source.mask(source_band)
    if source_mask.sum() < config.min_search_points:
        return None
    transform_true = invert_transform(target_cloud.world_from_cloud) @ source_cloud.world_from_cloud
    moved = transform_points(transform_true, source.points[source_mask])
    candidates = []
    for band in _target_bands(rng, config, target, source_band.axis if rng.random() < 0.8 else
                              ("rows" if source_band.axis == "columns" else "columns")):
        target_mask = target.mask(band)
        if target_mask.sum() < config.min_search_points:
            continue
        overlap = _overlap_of(moved, target.points[target_mask])
        if (kind == "overlap" and wanted[0] <= overlap < wanted[1]) or \
                (kind != "overlap" and overlap < config.max_false_loop_overlap / 2):
            candidates.append(band)
    if not candidates:
        return None
    target_band = candidates[int(rng.integers(len(candidates)))]
    offset = np.eye(4) if kind == "overlap" else _random_offset(rng, config)
    pair = _pair_from_bands(f"real_{number:03d}_{kind}", kind, source_cloud, target_cloud, source_band, target_band,
                            offset)
    in_band = (wanted[0] <= pair.overlap < wanted[1]) if kind == "overlap" else \
        pair.overlap < config.max_false_loop_overlap
    return pair if in_band else None


def _one_scan_false_loop(rng, config, clouds, searchable, number):
    key = list(clouds)[int(rng.integers(len(clouds)))]
    cloud, search = clouds[key], searchable[key]
    first = _random_band(rng, config, len(cloud.camera_poses), "columns")
    width = int(rng.integers(config.column_width_px[0], config.column_width_px[1] + 1))
    free = [(0, first.start - config.min_gap_px), (first.stop + config.min_gap_px, KINECT["width"])]
    free = [(low, high) for low, high in free if high - low >= width]
    if not free:
        return None
    low, high = free[int(rng.integers(len(free)))]
    start = int(rng.integers(low, high - width + 1))
    second = Band(first.camera, "columns", start, start + width)
    if min(search.mask(first).sum(), search.mask(second).sum()) < config.min_search_points:
        return None
    pair = _pair_from_bands(f"real_{number:03d}_false_loop_one_scan", "false_loop_one_scan", cloud, cloud, first,
                            second, _random_offset(rng, config))
    return pair if pair.overlap < config.max_false_loop_overlap else None


# ---------------------------------------------------------------------------------------------------------------
