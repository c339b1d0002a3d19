"""KITTI odometry: ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance), camera poses (``poses/SS.txt``, 3 x 4
per line) and the velodyne-to-camera calibration ``Tr``; pairs from a list / file or all frames at least
``min_distance_m`` apart (FCGF / PREDATOR use 10 m). Raw KITTI poses are not exact; papers refine them by ICP."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dpcr_ros.clouds import MAX_CLOUD_POINTS, validate_cloud
from dpcr_ros.data.registration import PairEntry, RegistrationPair, _PairLoader, read_text
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import invert_transform, project_to_rotation, validate_transform


def read_velodyne_bin(path: str | os.PathLike) -> np.ndarray:
    """x, y, z (metres) of a KITTI ``.bin`` scan (float32 x, y, z, reflectance), size checked before reading."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"velodyne scan {path} does not exist")
    size = path.stat().st_size
    if size == 0 or size % 16:
        raise DatasetError(f"velodyne scan {path} has {size} bytes, not a positive multiple of 16 (4 float32 per point)")
    if size // 16 > MAX_CLOUD_POINTS:
        raise DatasetError(f"velodyne scan {path} holds {size // 16} points, more than {MAX_CLOUD_POINTS}")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]
    return validate_cloud(points, name=f"scan {path}")


def _read_pose_lines(path: Path, what: str) -> np.ndarray:
    rows = []
    for number, line in enumerate(read_text(path, what).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as error:
            raise DatasetError(f"{path}:{number}: not numbers") from error
        if len(values) != 12:
            raise DatasetError(f"{path}:{number}: a KITTI pose line has 12 numbers (3 x 4), got {len(values)}")
        pose = np.eye(4)
        pose[:3] = np.array(values).reshape(3, 4)
        pose[:3, :3] = project_to_rotation(pose[:3, :3])
        rows.append(pose)
    if not rows:
        raise DatasetError(f"{path} holds no poses")
    return np.stack(rows)


def read_kitti_calibration(path: str | os.PathLike) -> np.ndarray:
    """The velodyne -> camera-0 transform ``Tr`` of a KITTI odometry ``calib.txt``."""
    path = Path(path)
    for line in read_text(path, "calibration file").splitlines():
        if line.startswith("Tr:"):
            values = [float(v) for v in line.split()[1:]]
            if len(values) != 12:
                raise DatasetError(f"{path}: Tr has {len(values)} numbers, expected 12")
            transform = np.eye(4)
            transform[:3] = np.array(values).reshape(3, 4)
            transform[:3, :3] = project_to_rotation(transform[:3, :3])
            return transform
    raise DatasetError(f"{path} has no 'Tr:' line (velodyne -> camera calibration)")


class KittiPairs(_PairLoader):
    """KITTI odometry scan pairs of one sequence.

    ``sequence_dir`` holds ``velodyne/NNNNNN.bin``; ``poses`` is the sequence's camera-0 pose file; ``calibration``
    a calib.txt path or the 4 x 4 velodyne -> camera matrix (identity: poses are already velodyne poses).
    ``pairs``: a list of (source frame, target frame), or a text file with lines ``source target``, or None for
    every frame paired with the next one at least ``min_distance_m`` metres away (as FCGF / PREDATOR).
    """

    def __init__(self, sequence_dir: str | os.PathLike, poses: str | os.PathLike,
                 calibration: str | os.PathLike | np.ndarray | None = None, pairs=None, min_distance_m: float = 10.0):
        self.root = Path(sequence_dir)
        camera_poses = _read_pose_lines(Path(poses), "pose file")
        if calibration is None:
            velo_to_camera = np.eye(4)
        elif isinstance(calibration, (str, os.PathLike)):
            velo_to_camera = read_kitti_calibration(calibration)
        else:
            velo_to_camera = validate_transform(np.asarray(calibration, float), "calibration")
        # velodyne pose in the sequence frame: P_k Tr
        self.scan_poses = camera_poses @ velo_to_camera
        if pairs is None:
            positions = self.scan_poses[:, :3, 3]
            pairs, k = [], 0
            while k < len(positions):
                distances = np.linalg.norm(positions[k + 1:] - positions[k], axis=1)
                far = np.nonzero(distances >= min_distance_m)[0]
                if not len(far):
                    break
                pairs.append((k, k + 1 + int(far[0])))
                k = k + 1 + int(far[0])
        elif isinstance(pairs, (str, os.PathLike)):
            path = Path(pairs)
            try:
                pairs = [tuple(int(v) for v in line.split()[:2]) for line in read_text(path, "pairs file")
                         .splitlines() if line.strip() and not line.startswith("#")]
            except ValueError as error:
                raise DatasetError(f"{path}: lines must be 'source_frame target_frame'") from error
        self.entries = []
        for source, target in pairs:
            for frame in (source, target):
                if not 0 <= frame < len(self.scan_poses):
                    raise DatasetError(f"frame {frame} has no pose ({len(self.scan_poses)} poses)")
            transform = invert_transform(self.scan_poses[target]) @ self.scan_poses[source]
            self.entries.append(PairEntry(f"{self.root.name}/{source}_to_{target}", f"{source:06d}",
                                          f"{target:06d}", transform))

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        from dpcr_ros.svc import Viewpoint

        return RegistrationPair(entry.name, read_velodyne_bin(self.root / "velodyne" / f"{entry.source}.bin"),
                                read_velodyne_bin(self.root / "velodyne" / f"{entry.target}.bin"),
                                entry.transform_gt.copy(), entry.overlap, Viewpoint.spherical(),
                                Viewpoint.spherical())
