"""Registration benchmarks on disk: one small adapter per format, all behind one interface (ALGORITHMS.md section 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RegistrationPair:
    """A pair of clouds with ground truth: ``transform_gt`` maps ``source`` points into the ``target`` frame."""

    name: str
    source: np.ndarray
    target: np.ndarray
    transform_gt: np.ndarray
    overlap: float = float("nan")
    source_viewpoint: object | None = None
    target_viewpoint: object | None = None


def viewpoint_from_dict(entry: dict):
    """An svc.Viewpoint from a viewpoints.json entry (``model`` pinhole / spherical, ``pose`` 4 x 4, intrinsics)."""
    from dpcr_ros.svc import Viewpoint

    pose = np.asarray(entry.get("pose", np.eye(4)), dtype=np.float64)
    if entry.get("model") == "pinhole":
        return Viewpoint.pinhole(pose, fx=float(entry.get("fx", 585.0)), fy=float(entry.get("fy", 585.0)),
                                 cx=float(entry.get("cx", 320.0)), cy=float(entry.get("cy", 240.0)),
                                 width=int(entry.get("width", 640)), height=int(entry.get("height", 480)))
    return Viewpoint.spherical(pose)
