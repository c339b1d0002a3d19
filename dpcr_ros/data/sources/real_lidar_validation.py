"""A real LiDAR validation set built by recipe from the shared real scans (docs/REAL_DATA.md): the two real HDL-64E
scans in KITTI format (``kitti_like``), as the whole pair, as low-overlap pairs and as false loops. For reporting,
not fitting.

    python -m dpcr_ros.data real-lidar-validation:../shared/data --out real_lidar_val
    evaluate --checkpoint dpcr_ros/weights/decision_kpcnn_outdoor.pt --preset outdoor --pairs real_lidar_val

**Lower overlap by narrowing the scanner's azimuth, not by plane cuts** (the reason of real_validation.py, for a
spinning LiDAR): each cloud keeps the points whose bearing about its scanner's vertical axis lies in a sector. The
cut surfaces are vertical half-planes through the scanner, so within the sector the cloud holds everything the
scanner saw, and its viewpoint (spherical, at the origin of the scan) stays exact for SVC.

Pairs (deterministic from ``seed``; overlap = share of the source's 30 cm voxels within 45 cm of the target's under
the ground truth, data.overlap, recorded as ``overlap_gt["45cm"]``):

* ``whole``: the pair as scanned (consecutive scans, ~0.7 m apart; overlap ~0.9);
* ``sector``: a sector of each scan (widths ``sector_deg``), drawn until the overlap lies in the wanted band of
  overlap (10-25 % and 25-50 % by default);
* ``false_loop``: two sectors that see different parts of the street (overlap under the ground truth below
  ``max_false_loop_overlap``): no hypothesis of them is correct, whatever SC2 aligns (a street's repeated facades,
  parked cars and kerbs look alike in both).

The shared scans' ground truth is a pseudo ground truth from ICP (their README), fine at the KITTI criterion (5 deg /
60 cm). The clouds are written outside the package (the scans' licence forbids shipping them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.registration import RegistrationPair
from dpcr_ros.data.overlap import OUTDOOR_OVERLAP_DISTANCE_M, overlap_ratio
from dpcr_ros.errors import DatasetError
from dpcr_ros.svc import Viewpoint

PAIR_NAME = "kitti_like_1_to_0"
_VOXEL_M = 0.30  # overlap measured on clouds voxelised like the outdoor preset's


@dataclass(frozen=True)
class LidarRecipe:
    seed: int = 0
    overlap_bands: tuple[tuple[float, float], ...] = ((0.10, 0.25), (0.25, 0.50))
    pairs_per_band: tuple[int, ...] = (5, 4)
    false_loops: int = 6
    sector_deg: tuple[float, float] = (60.0, 200.0)
    max_false_loop_overlap: float = 0.01
    min_points: int = 3000
    max_attempts: int = 400



def _bearing_deg(points: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360.0


def sector_mask(points: np.ndarray, start_deg: float, width_deg: float) -> np.ndarray:
    """Points whose bearing about the scanner's z axis lies in [start, start + width) degrees (wrapping)."""
    return (_bearing_deg(points) - start_deg) % 360.0 < width_deg


def build_lidar_validation(shared_root: str | Path, recipe: LidarRecipe = LidarRecipe()) -> list[RegistrationPair]:
    shared_root = Path(shared_root)
    manifest_path = shared_root / "manifest.json"
    if not manifest_path.is_file():
        raise DatasetError(f"{manifest_path} does not exist: point --shared at ../shared/data")
    manifest = json.loads(manifest_path.read_text())
    entry = next((p for p in manifest["pairs"] if p["name"] == PAIR_NAME), None)
    if entry is None:
        raise DatasetError(f"{manifest_path} has no pair {PAIR_NAME}")
    source = np.load(shared_root / manifest["clouds"][entry["src"]]["file"], allow_pickle=False).astype(np.float64)
    target = np.load(shared_root / manifest["clouds"][entry["tgt"]]["file"], allow_pickle=False).astype(np.float64)
    transform_gt = np.asarray(entry["T_src_to_tgt"], np.float64)
    source_voxels, target_voxels = voxel_downsample(source, _VOXEL_M), voxel_downsample(target, _VOXEL_M)

    def overlap(source_sector, target_sector) -> float:
        kept_source = source_voxels[sector_mask(source_voxels, *source_sector)]
        kept_target = target_voxels[sector_mask(target_voxels, *target_sector)]
        if len(kept_source) == 0 or len(kept_target) == 0:
            return 0.0
        return overlap_ratio(kept_source, kept_target, transform_gt, OUTDOOR_OVERLAP_DISTANCE_M)

    viewpoint = Viewpoint.spherical()  # each scan is in its scanner's frame
    dataset = "derived from the shared real scans by dpcr_ros.data.sources.real_lidar_validation"

    def make(name, kind, source_sector, target_sector, value) -> RegistrationPair:
        return RegistrationPair(name, source[sector_mask(source, *source_sector)],
                                target[sector_mask(target, *target_sector)], transform_gt, value, viewpoint,
                                viewpoint, false_loop=kind == "false_loop", kind=kind,
                                group=f"real_lidar_validation/{kind}",
                                details={"source": {"dataset": dataset, "sector_deg": list(source_sector)},
                                         "target": {"dataset": dataset, "sector_deg": list(target_sector)}})

    rng = np.random.default_rng(recipe.seed)
    whole = (0.0, 360.0)
    pairs = [make(f"{PAIR_NAME}_whole", "whole", whole, whole, overlap(whole, whole))]

    def draw(accept, count, kind, label):
        found = 0
        for _ in range(recipe.max_attempts):
            if found == count:
                return
            sectors = [(float(rng.uniform(0, 360)), float(rng.uniform(*recipe.sector_deg))) for _ in range(2)]
            if min(sector_mask(source, *sectors[0]).sum(), sector_mask(target, *sectors[1]).sum()) < recipe.min_points:
                continue
            value = overlap(*sectors)
            if accept(value):
                pairs.append(make(f"{PAIR_NAME}_{label}_{found}", kind, *sectors, value))
                found += 1
        raise DatasetError(f"found only {found} of {count} {label} pairs in {recipe.max_attempts} draws")

    for (low, high), count in zip(recipe.overlap_bands, recipe.pairs_per_band):
        draw(lambda v, low=low, high=high: low <= v < high, count, "sector", f"sector_{round(100 * low)}")
    draw(lambda v: v < recipe.max_false_loop_overlap, recipe.false_loops, "false_loop", "false_loop")
    return pairs
