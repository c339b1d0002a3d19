"""SE(3) helpers: transforms, quaternions, and the paper's rotation / translation errors.

Conventions used across the package:

* A *transform* is a 4 x 4 homogeneous matrix ``T`` (float64) mapping source-frame points into the target frame:
  ``p_target = R @ p_source + t``.  A *hypothesis* is such a transform proposed by a front end; a stack of them is a
  ``(K, 4, 4)`` array.
* Quaternions are ``(x, y, z, w)``, as in ``geometry_msgs/Quaternion``.
* RE is in degrees, TE in metres (docs/METHOD.md section 1).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dpcr_ros.errors import InvalidTransformError

_ORTHONORMAL_TOLERANCE = 1e-3


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a 4 x 4 transform from a 3 x 3 rotation and a translation (metres)."""
    transform = np.eye(4)
    transform[:3, :3] = np.asarray(rotation, dtype=np.float64)
    transform[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return transform


def split_transform(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (rotation 3 x 3, translation 3) of a 4 x 4 transform (or of a stack, with leading axes)."""
    transform = np.asarray(transform, dtype=np.float64)
    return transform[..., :3, :3], transform[..., :3, 3]


def validate_transform(transform: np.ndarray, name: str = "transform") -> np.ndarray:
    """Check that ``transform`` is a finite rigid 4 x 4 matrix; return it as float64.

    Raises InvalidTransformError naming ``name`` and the problem.
    """
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise InvalidTransformError(f"{name} must be 4 x 4, got shape {transform.shape}")
    if not np.all(np.isfinite(transform)):
        raise InvalidTransformError(f"{name} holds NaN or Inf")
    rotation = transform[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > _ORTHONORMAL_TOLERANCE or np.linalg.det(rotation) < 0:
        raise InvalidTransformError(f"{name} has a rotation block that is not a proper rotation")
    if not np.allclose(transform[3], [0.0, 0.0, 0.0, 1.0]):
        raise InvalidTransformError(f"{name} last row must be [0, 0, 0, 1], got {transform[3].tolist()}")
    return transform


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or of a stack of them)."""
    rotation, translation = split_transform(transform)
    inverse = np.zeros(np.shape(transform))
    inverse[..., :3, :3] = np.swapaxes(rotation, -1, -2)
    inverse[..., :3, 3] = -np.einsum("...ji,...j->...i", rotation, translation)
    inverse[..., 3, 3] = 1.0
    return inverse


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to an N x 3 array of points."""
    rotation, translation = split_transform(transform)
    return np.asarray(points) @ rotation.T + translation


def quaternion_to_rotation(quaternion_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of an (x, y, z, w) quaternion, normalised first.

    Raises InvalidTransformError for NaN / Inf components or a (near) zero norm: such a quaternion names no rotation.
    """
    quaternion = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(-1)
    if quaternion.shape != (4,):
        raise InvalidTransformError(f"a quaternion has 4 components, got {quaternion.size}")
    if not np.all(np.isfinite(quaternion)):
        raise InvalidTransformError(f"quaternion {quaternion.tolist()} holds NaN or Inf")
    norm = np.linalg.norm(quaternion)
    if norm < 1e-6:
        raise InvalidTransformError(f"quaternion {quaternion.tolist()} has (near) zero norm")
    return Rotation.from_quat(quaternion / norm).as_matrix()


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion of a 3 x 3 rotation, with w >= 0."""
    quaternion = Rotation.from_matrix(project_to_rotation(rotation)).as_quat()
    return quaternion if quaternion[3] >= 0 else -quaternion


def project_to_rotation(matrix: np.ndarray) -> np.ndarray:
    """Nearest proper rotation to a 3 x 3 matrix (SVD, reflection fixed)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ fix @ vt


def rotation_error_deg(rotation: np.ndarray, rotation_gt: np.ndarray) -> np.ndarray:
    """RE = arccos((trace(R^T R*) - 1) / 2) in degrees (docs/METHOD.md section 1); works on stacks."""
    rotation = np.asarray(rotation, dtype=np.float64)
    rotation_gt = np.asarray(rotation_gt, dtype=np.float64)
    trace = np.einsum("...ij,...ij->...", rotation, rotation_gt)  # trace(R^T R*)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def translation_error_m(translation: np.ndarray, translation_gt: np.ndarray) -> np.ndarray:
    """TE = ||t - t*|| in metres; works on stacks."""
    return np.linalg.norm(np.asarray(translation) - np.asarray(translation_gt), axis=-1)


def transform_errors(transform: np.ndarray, transform_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(RE in degrees, TE in metres) of one transform or a (K, 4, 4) stack against a ground truth."""
    rotation, translation = split_transform(transform)
    rotation_gt, translation_gt = split_transform(transform_gt)
    return rotation_error_deg(rotation, rotation_gt), translation_error_m(translation, translation_gt)


def random_rotation(rng: np.random.Generator, max_angle_deg: float | None = None) -> np.ndarray:
    """A random rotation: uniform over SO(3), or about a uniform axis by an angle uniform in [0, max_angle_deg]."""
    if max_angle_deg is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


def perturb_transform(
    transform: np.ndarray, angle_deg: float, translation_m: float, rng: np.random.Generator
) -> np.ndarray:
    """``transform`` with its rotation turned by exactly ``angle_deg`` about a random axis and its translation moved
    by exactly ``translation_m`` in a random direction, so that its RE / TE against ``transform`` are those values."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rotation, translation = split_transform(transform)
    turn = Rotation.from_rotvec(axis * np.radians(angle_deg)).as_matrix()
    return make_transform(turn @ rotation, translation + direction * translation_m)
