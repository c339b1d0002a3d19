"""The one pair type of the package, RegistrationPair, and what every source of pairs is: a sequence of them
(``len``, ``loader[i]`` loads the two clouds, ``loader.entries[i]`` a PairEntry with name, ground truth and overlap,
without touching the clouds); ``transform_gt`` always maps SOURCE points into the TARGET frame. Viewpoints as
stored in manifests. Every source (data/sources/, one module each) yields RegistrationPair; data.pairs(spec)
(catalogue.py) is the one way to ask for them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import validate_transform


CLOUD_SUFFIXES = (".ply", ".npy", ".npz", ".pcd")
MAX_LOG_BYTES = 256 * 1024 * 1024


# a pair whose overlap is under this does not overlap: a false loop closure (layouts without a false_loop flag)
FALSE_LOOP_MAX_OVERLAP = 0.01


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
    false_loop: bool = False  # the clouds do not overlap at all: no hypothesis is correct, accepting one is a false loop
    kind: str = ""            # how a recipe made it (real_pool: posed, posed_cut, one_scan, false_loop_...)
    group: str = ""           # the unit a training split keeps together (a scene, a stretch of a sequence)
    quality: str = ""         # how sure its ground truth is (real_pool: verified, verified_after_icp, plausible)
    # what a recipe records beside it: "source" / "target" (each cloud's origin: scan, view, band, sector),
    # "entry" (further manifest fields of the pair)
    details: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PairEntry:
    """What a loader knows about a pair before loading its clouds."""

    name: str
    source: str          # cloud key / file stem of the source
    target: str
    transform_gt: np.ndarray
    overlap: float = float("nan")


class _PairLoader:
    """Shared sequence behaviour: ``entries`` describe the pairs, ``_load_pair`` reads one."""

    entries: list[PairEntry]

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> RegistrationPair:
        if not -len(self.entries) <= index < len(self.entries):
            raise IndexError(f"pair index {index} out of range for {len(self.entries)} pairs")
        return self._load_pair(self.entries[index])

    def __iter__(self):
        for index in range(len(self)):
            yield self[index]

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        raise NotImplementedError


class PairList(_PairLoader):
    """Pairs already in memory (e.g. simulator.make_sample_pairs) behind the same interface."""

    def __init__(self, pairs: list[RegistrationPair]):
        self.pairs = list(pairs)
        self.entries = [PairEntry(p.name, f"{p.name}/source", f"{p.name}/target", np.asarray(p.transform_gt),
                                  float(p.overlap)) for p in self.pairs]

    def __getitem__(self, index: int) -> RegistrationPair:
        return self.pairs[index]


# -------------------------------------------------------------------------------------------------- viewpoints
def viewpoint_from_dict(entry: dict):
    """An svc.Viewpoint from a viewpoints.json entry (``model`` pinhole / spherical, ``pose`` 4 x 4, intrinsics)."""
    from dpcr_ros.svc import Viewpoint

    if not isinstance(entry, dict) or entry.get("model") not in ("pinhole", "spherical"):
        raise DatasetError(f"a viewpoint entry needs model 'pinhole' or 'spherical', got {entry!r:.200}")
    pose = validate_transform(np.asarray(entry.get("pose", np.eye(4)), dtype=np.float64), "viewpoint pose")
    if entry["model"] == "pinhole":
        return Viewpoint.pinhole(pose, fx=float(entry.get("fx", 585.0)), fy=float(entry.get("fy", 585.0)),
                                 cx=float(entry.get("cx", 320.0)), cy=float(entry.get("cy", 240.0)),
                                 width=int(entry.get("width", 640)), height=int(entry.get("height", 480)))
    return Viewpoint.spherical(pose)


def viewpoint_to_dict(viewpoint) -> dict:
    """The viewpoints.json entry of an svc.Viewpoint."""
    entry = {"model": viewpoint.model, "pose": np.asarray(viewpoint.pose).tolist()}
    if viewpoint.model == "pinhole":
        entry.update(fx=viewpoint.fx, fy=viewpoint.fy, cx=viewpoint.cx, cy=viewpoint.cy, width=viewpoint.width,
                     height=viewpoint.height)
    return entry


def read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise DatasetError(f"{what} {path} does not exist")
    if path.stat().st_size > MAX_LOG_BYTES:
        raise DatasetError(f"{what} {path} is {path.stat().st_size} bytes, more than {MAX_LOG_BYTES}: not a log")
    return path.read_text()


class ConcatenatedPairs(_PairLoader):
    """Several loaders as one sequence (e.g. all scenes of a benchmark)."""

    def __init__(self, loaders: list):
        self.loaders = list(loaders)
        self.entries = [entry for loader in self.loaders for entry in loader.entries]
        self._owner = [(loader, k) for loader in self.loaders for k in range(len(loader))]

    def __getitem__(self, index: int) -> RegistrationPair:
        if not -len(self._owner) <= index < len(self._owner):
            raise IndexError(f"pair index {index} out of range for {len(self._owner)} pairs")
        loader, k = self._owner[index]
        return loader[k]
