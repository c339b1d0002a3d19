"""Point clouds: validation, voxel grid, normals, and file I/O (ply / pcd / npy / npz).

A *cloud* is an N x 3 float array of points in metres.  Every function that takes a cloud from outside validates it
first with :func:`validate_cloud`, so bad input fails here with a clear message, never deep inside numpy or open3d.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dpcr_ros import files

from dpcr_ros.errors import InvalidCloudError

# Refuse clouds larger than this before allocating anything for them (a 64-beam LiDAR scan is ~130k points,
# a full-resolution 3DMatch fragment ~300k).
MAX_CLOUD_POINTS = 20_000_000


def validate_cloud(points: np.ndarray, name: str = "cloud", drop_non_finite: bool = True) -> np.ndarray:
    """Return ``points`` as a float64 N x 3 array with non-finite rows removed.

    Raises InvalidCloudError (naming ``name``) when the array is not N x 3, is too large, or has no finite point.
    With ``drop_non_finite=False`` a NaN / Inf point is an error instead of being dropped.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidCloudError(f"{name} must be an N x 3 array of points, got shape {points.shape}")
    if points.shape[0] > MAX_CLOUD_POINTS:
        raise InvalidCloudError(f"{name} has {points.shape[0]} points, more than the limit of {MAX_CLOUD_POINTS}")
    if not np.issubdtype(points.dtype, np.number):
        raise InvalidCloudError(f"{name} must hold numbers, got dtype {points.dtype}")
    points = points.astype(np.float64, copy=False)
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.all():
        if not drop_non_finite:
            raise InvalidCloudError(f"{name} holds {int((~finite).sum())} points with NaN or Inf coordinates")
        points = points[finite]
    if points.shape[0] == 0:
        raise InvalidCloudError(f"{name} is empty (no finite points)")
    return points


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel of edge ``voxel_m`` metres: the mean of the points inside it."""
    if not voxel_m > 0:
        raise ValueError(f"voxel size must be > 0 m, got {voxel_m}")
    points = validate_cloud(points)
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def estimate_normals(points: np.ndarray, radius_m: float, max_neighbours: int = 30,
                     viewpoint: np.ndarray | None = None) -> np.ndarray:
    """Unit normals by PCA over a hybrid radius / k neighbourhood (open3d), oriented towards ``viewpoint``."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(validate_cloud(points)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_neighbours))
    cloud.orient_normals_towards_camera_location(np.zeros(3) if viewpoint is None else np.asarray(viewpoint))
    return np.asarray(cloud.normals)


def load_cloud(path: str | os.PathLike) -> np.ndarray:
    """Read an N x 3 cloud from .ply / .pcd (open3d), .npy, or .npz (array ``points``, else the first array).

    Raises InvalidCloudError naming the file when it is missing, unreadable or holds no valid cloud.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidCloudError(f"cloud file {path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix in (".ply", ".pcd", ".xyz", ".pts"):
            import open3d as o3d

            points = np.asarray(o3d.io.read_point_cloud(str(path)).points)
        elif suffix == ".npy":
            points = np.load(path, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                if not archive.files:
                    raise InvalidCloudError(f"cloud file {path} holds no arrays")
                points = archive["points"] if "points" in archive.files else archive[archive.files[0]]
        else:
            raise InvalidCloudError(f"cloud file {path}: unknown format {suffix!r} (use .ply, .pcd, .npy or .npz)")
    except InvalidCloudError:
        raise
    except Exception as error:  # open3d / numpy raise many types for a corrupt file
        raise InvalidCloudError(f"cloud file {path} could not be read: {error}") from error
    if points.ndim == 2 and points.shape[1] > 3:
        points = points[:, :3]
    return validate_cloud(points, name=f"cloud in {path}")


def save_cloud(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write an N x 3 cloud atomically (temp file + rename) as .ply / .pcd (open3d) or .npy."""
    path = Path(path)
    points = validate_cloud(points)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".pcd", ".npy"):
        raise InvalidCloudError(f"cannot write clouds as {suffix!r} (use .ply, .pcd or .npy)")
    with files.atomic_path(path, suffix=path.suffix) as temporary:  # open3d picks the format by the extension
        if suffix == ".npy":
            with open(temporary, "wb") as handle:
                np.save(handle, points.astype(np.float32))
        else:
            import open3d as o3d

            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            if not o3d.io.write_point_cloud(str(temporary), cloud):
                raise OSError(f"open3d could not write {temporary}")


# Per-point tag of a merged cloud (docs/METHOD.md section 4): the input feature that says where a point came from.
SOURCE_TAG = 1
TARGET_TAG = 0


def merge_clouds(source_in_target: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The merged cloud {T P, Q} of the paper: points (float32, N x 3) and tags (uint8, 1 = source, 0 = target).

    ``source_in_target`` is the source already moved into the target frame by a hypothesis.
    """
    points = np.concatenate([source_in_target, target], axis=0).astype(np.float32)
    tags = np.concatenate([np.full(len(source_in_target), SOURCE_TAG, np.uint8),
                           np.full(len(target), TARGET_TAG, np.uint8)])
    return points, tags
