"""Registration benchmarks on disk: one small adapter per format, all behind one interface (docs/METHOD.md section 8).

Every loader is a sequence of :class:`RegistrationPair`: ``len(loader)``, ``loader[i]`` (loads the two clouds), and
``loader.entries[i]`` (a :class:`PairEntry`: name, ground truth and overlap, without touching the clouds, so that a
builder can filter pairs by overlap cheaply). ``transform_gt`` always maps SOURCE points into the TARGET frame.

Formats:

* :class:`ThreeDMatchScene` - a 3DMatch scene folder: ``cloud_bin_k.{ply,npy,npz,pcd}`` (or PREDATOR's ``.pth``, a
  pickle, only with ``trust_pickle=True``), ``gt.log`` (Redwood: a line ``i j n`` then a 4 x 4 matrix that maps
  fragment j into fragment i, so source = j, target = i; checked against the real redkitchen pair),
  ``gt_overlap.log`` (``i j overlap``, comma or space separated; optional), ``viewpoints.json`` (ours; optional:
  without it a fragment's viewpoint is its first camera, the origin looking along +z).
* :class:`PredatorSplit` - PREDATOR's ``3DMatch.pkl`` / ``3DLoMatch.pkl`` (``src``, ``tgt``, ``rot``, ``trans``,
  ``overlap``; (rot, trans) maps src into tgt). These are pickles: loading one can run code, so they are read only
  with ``trust_pickle=True``, and even then by an unpickler that accepts nothing but numpy arrays and builtins.
* :class:`ETHScene` - an ETH scene folder (``Hokuyo_k.ply``, ``gt.log`` in the same convention,
  ``overlapMatrix.csv``); viewpoints are unknown (None: SVC must stay off).
* :class:`KittiPairs` - KITTI odometry: ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance), camera poses
  (``poses/SS.txt``, 3 x 4 per line) and the velodyne-to-camera calibration ``Tr``; pairs from a list / file or all
  frames at least ``min_distance_m`` apart (FCGF / PREDATOR use 10 m). Raw KITTI poses are not exact; papers refine
  them by ICP.
* :class:`SharedSamples` - the real sample pairs of ../shared/data (``manifest.json``).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dpcr_ros import files
from dpcr_ros.clouds import MAX_CLOUD_POINTS, load_cloud, validate_cloud
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import invert_transform, make_transform, project_to_rotation, validate_transform

_CLOUD_SUFFIXES = (".ply", ".npy", ".npz", ".pcd")
_MAX_LOG_BYTES = 256 * 1024 * 1024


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


# ------------------------------------------------------------------------------------------------ log files
def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise DatasetError(f"{what} {path} does not exist")
    if path.stat().st_size > _MAX_LOG_BYTES:
        raise DatasetError(f"{what} {path} is {path.stat().st_size} bytes, more than {_MAX_LOG_BYTES}: not a log")
    return path.read_text()


def read_redwood_log(path: str | os.PathLike) -> list[tuple[int, int, int, np.ndarray]]:
    """Entries (i, j, n, T) of a Redwood / 3DMatch ``gt.log``: T (4 x 4) maps fragment j into fragment i.

    Rotations are projected to the nearest rotation (3DMatch logs are orthonormal only to ~2e-4, which alone puts
    a 1.4 deg floor under RE).
    """
    path = Path(path)
    lines = [line.split() for line in _read_text(path, "log file").splitlines() if line.strip()]
    if len(lines) % 5:
        raise DatasetError(f"{path}: {len(lines)} non-empty lines; a Redwood log has 5 per entry (header + 4 x 4)")
    entries = []
    for k in range(0, len(lines), 5):
        header = lines[k]
        try:
            if len(header) < 2:
                raise ValueError("header needs 'i j n'")
            i, j = int(header[0]), int(header[1])
            n = int(header[2]) if len(header) > 2 else -1
            matrix = np.array([[float(v) for v in row] for row in lines[k + 1:k + 5]])
        except ValueError as error:
            raise DatasetError(f"{path}: entry at line {k + 1} is malformed ({error})") from error
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            raise DatasetError(f"{path}: entry {i} {j} at line {k + 1} has no finite 4 x 4 matrix")
        matrix[:3, :3] = project_to_rotation(matrix[:3, :3])
        try:
            validate_transform(matrix, f"{path} entry {i} {j}")
        except Exception as error:
            raise DatasetError(str(error)) from error
        entries.append((i, j, n, matrix))
    return entries


def write_redwood_log(path: str | os.PathLike, entries: list[tuple[int, int, int, np.ndarray]]) -> None:
    """Write a Redwood ``gt.log`` atomically; each entry (i, j, n, T) with T mapping fragment j into fragment i."""
    lines = []
    for i, j, n, matrix in entries:
        lines.append(f"{int(i)}\t{int(j)}\t{int(n)}")
        lines.extend(" ".join(f"{v:.9e}" for v in row) for row in np.asarray(matrix, float))
    _write_atomic(Path(path), "\n".join(lines) + "\n")


def read_overlap_log(path: str | os.PathLike) -> dict[tuple[int, int], float]:
    """``gt_overlap.log``: {(i, j): overlap}, lines ``i j overlap`` separated by commas and / or spaces."""
    path = Path(path)
    overlaps = {}
    for number, line in enumerate(_read_text(path, "overlap log").splitlines(), start=1):
        fields = [f for f in re.split(r"[,\s]+", line.strip()) if f]
        if not fields:
            continue
        try:
            i, j, value = int(fields[0]), int(fields[1]), float(fields[2])
        except (ValueError, IndexError) as error:
            raise DatasetError(f"{path}:{number}: expected 'i j overlap', got {line!r}") from error
        overlaps[(i, j)] = value
    return overlaps


def write_overlap_log(path: str | os.PathLike, overlaps: dict[tuple[int, int], float]) -> None:
    """Write ``gt_overlap.log`` atomically (``i,j,overlap`` per line)."""
    _write_atomic(Path(path), "".join(f"{i},{j},{v:.6f}\n" for (i, j), v in overlaps.items()))


def _write_atomic(path: Path, text: str) -> None:
    files.write_text(path, text)


# ------------------------------------------------------------------------------------------------ pickles
class _ArraysOnlyUnpickler(pickle.Unpickler):
    """Accepts numpy arrays, numpy scalars and builtin containers only: a defence in depth even for trusted files."""

    _ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"), ("numpy", "ndarray"),
                ("numpy", "dtype"), ("collections", "OrderedDict"), ("builtins", "slice")}

    def find_class(self, module: str, name: str):
        if (module, name) in self._ALLOWED or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        raise DatasetError(f"pickle asks for {module}.{name}, which a split file of arrays never needs: refused")


def _refuse_pickle(path: Path) -> DatasetError:
    return DatasetError(
        f"{path} is a pickle: loading a pickle can execute arbitrary code. Only if you trust where it came from, "
        f"pass trust_pickle=True (CLI: --trust-pickle); it is then read accepting numpy arrays only")


def load_trusted_pickle(path: str | os.PathLike, trust_pickle: bool = False):
    """Read a pickle of numpy arrays / builtins (PREDATOR split files) only when the user trusts it explicitly."""
    path = Path(path)
    if not trust_pickle:
        raise _refuse_pickle(path)
    data = path.read_bytes() if path.is_file() else None
    if data is None:
        raise DatasetError(f"pickle file {path} does not exist")
    try:
        return _ArraysOnlyUnpickler(io.BytesIO(data), encoding="latin1").load()
    except DatasetError:
        raise
    except Exception as error:
        raise DatasetError(f"pickle file {path} could not be read: {error}") from error


def _load_pth_cloud(path: Path, trust_pickle: bool) -> np.ndarray:
    """A PREDATOR ``.pth`` fragment (torch.save of an N x 3 array): torch.load(weights_only=True), numpy allowed."""
    if not trust_pickle:
        raise _refuse_pickle(path)
    import torch

    numpy_globals = [np.ndarray, np.dtype, np.dtypes.Float32DType, np.dtypes.Float64DType]
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct
    numpy_globals.append(_reconstruct)
    try:
        with torch.serialization.safe_globals(numpy_globals):
            points = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise DatasetError(f"fragment {path} could not be read as an array: {error}") from error
    if isinstance(points, torch.Tensor):
        points = points.numpy()
    return validate_cloud(np.asarray(points)[:, :3] if np.ndim(points) == 2 else np.asarray(points),
                          name=f"cloud in {path}")


# ------------------------------------------------------------------------------------------------ 3DMatch
class ThreeDMatchScene(_PairLoader):
    """A 3DMatch-layout scene folder (also what the ``simulate`` entry point writes).

    ``min_overlap`` / ``max_overlap`` select pairs by gt_overlap.log (pairs without an overlap entry are kept only
    when ``min_overlap`` is 0). ``default_viewpoint`` applies when viewpoints.json is absent: ``"pinhole"`` (a
    3DMatch fragment is in its first camera's frame) or ``None``.
    """

    def __init__(self, root: str | os.PathLike, min_overlap: float = 0.0, max_overlap: float = 1.0,
                 trust_pickle: bool = False, default_viewpoint: str | None = "pinhole", log_name: str = "gt.log"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"3DMatch scene folder {self.root} does not exist")
        self.trust_pickle = trust_pickle
        overlap_path = self.root / "gt_overlap.log"
        overlaps = read_overlap_log(overlap_path) if overlap_path.is_file() else {}
        viewpoints_path = self.root / "viewpoints.json"
        self.viewpoints = {}
        if viewpoints_path.is_file():
            try:
                self.viewpoints = json.loads(_read_text(viewpoints_path, "viewpoints file"))
            except json.JSONDecodeError as error:
                raise DatasetError(f"{viewpoints_path} is not valid JSON: {error}") from error
        self.default_viewpoint = default_viewpoint
        self.entries = []
        for i, j, _, matrix in read_redwood_log(self.root / log_name):
            overlap = overlaps.get((i, j), overlaps.get((j, i), float("nan")))
            if np.isnan(overlap) and min_overlap > 0:
                continue
            if not np.isnan(overlap) and not min_overlap <= overlap <= max_overlap:
                continue
            # gt.log maps fragment j into fragment i: the source is j, the target i
            self.entries.append(PairEntry(f"{self.root.name}/{j}_to_{i}", f"cloud_bin_{j}", f"cloud_bin_{i}",
                                          matrix, overlap))

    def fragment_path(self, stem: str) -> Path:
        for suffix in _CLOUD_SUFFIXES + (".pth",):
            candidate = self.root / f"{stem}{suffix}"
            if candidate.is_file():
                return candidate
        raise DatasetError(f"fragment {stem} not found in {self.root} (looked for {_CLOUD_SUFFIXES + ('.pth',)})")

    def load_fragment(self, stem: str) -> np.ndarray:
        path = self.fragment_path(stem)
        return _load_pth_cloud(path, self.trust_pickle) if path.suffix == ".pth" else load_cloud(path)

    def viewpoint(self, stem: str):
        if stem in self.viewpoints:
            return viewpoint_from_dict(self.viewpoints[stem])
        if self.default_viewpoint == "pinhole":
            from dpcr_ros.svc import Viewpoint

            return Viewpoint.pinhole()
        return None

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        return RegistrationPair(entry.name, self.load_fragment(entry.source), self.load_fragment(entry.target),
                                entry.transform_gt.copy(), entry.overlap, self.viewpoint(entry.source),
                                self.viewpoint(entry.target))


def three_d_match_scenes(root: str | os.PathLike, **options) -> list[ThreeDMatchScene]:
    """Every scene folder (holding a gt.log) under ``root``, sorted by name; ``root`` itself when it is one."""
    root = Path(root)
    if (root / "gt.log").is_file():
        return [ThreeDMatchScene(root, **options)]
    scenes = [ThreeDMatchScene(folder, **options) for folder in sorted(root.iterdir())
              if (folder / "gt.log").is_file()] if root.is_dir() else []
    if not scenes:
        raise DatasetError(f"no scene folder with a gt.log under {root}")
    return scenes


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


# ------------------------------------------------------------------------------------------------ PREDATOR
class PredatorSplit(_PairLoader):
    """PREDATOR's 3DMatch / 3DLoMatch split (``.pkl``); fragment paths are relative to ``root``.

    The split file and its ``.pth`` fragments are pickles: pass ``trust_pickle=True`` only for files from a source
    you trust (they are still read accepting numpy arrays only).
    """

    def __init__(self, split_path: str | os.PathLike, root: str | os.PathLike, trust_pickle: bool = False,
                 min_overlap: float = 0.0):
        self.split_path, self.root, self.trust_pickle = Path(split_path), Path(root), trust_pickle
        split = load_trusted_pickle(self.split_path, trust_pickle)
        if not isinstance(split, dict) or not {"src", "tgt", "rot", "trans"} <= set(split):
            raise DatasetError(f"{self.split_path} is not a PREDATOR split (a dict with src, tgt, rot, trans)")
        count = len(split["src"])
        rotations = np.asarray(split["rot"], dtype=np.float64).reshape(count, 3, 3)
        translations = np.asarray(split["trans"], dtype=np.float64).reshape(count, 3)
        overlaps = np.asarray(split.get("overlap", np.full(count, np.nan)), dtype=np.float64).reshape(count)
        if len(split["tgt"]) != count:
            raise DatasetError(f"{self.split_path}: {count} src paths but {len(split['tgt'])} tgt paths")
        self.entries = []
        for k in range(count):
            if overlaps[k] < min_overlap:
                continue
            transform = make_transform(project_to_rotation(rotations[k]), translations[k])
            source, target = str(split["src"][k]), str(split["tgt"][k])
            self.entries.append(PairEntry(f"{source}->{target}", source, target, transform, float(overlaps[k])))

    def _load(self, relative: str) -> np.ndarray:
        path = self.root / relative
        if not path.is_file():
            raise DatasetError(f"fragment {path} of split {self.split_path} does not exist")
        return _load_pth_cloud(path, self.trust_pickle) if path.suffix == ".pth" else load_cloud(path)

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        from dpcr_ros.svc import Viewpoint

        # PREDATOR's fragments are 3DMatch fragments: each in its first camera's frame
        return RegistrationPair(entry.name, self._load(entry.source), self._load(entry.target),
                                entry.transform_gt.copy(), entry.overlap, Viewpoint.pinhole(), Viewpoint.pinhole())


# ------------------------------------------------------------------------------------------------ ETH
class ETHScene(_PairLoader):
    """An ETH scene folder: ``Hokuyo_k.ply``, ``gt.log`` (T maps scan j into scan i), ``overlapMatrix.csv``."""

    def __init__(self, root: str | os.PathLike, min_overlap: float = 0.0):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"ETH scene folder {self.root} does not exist")
        matrix_path = self.root / "overlapMatrix.csv"
        overlap_matrix = None
        if matrix_path.is_file():
            rows = [[float(v) for v in re.split(r"[,\s]+", line.strip()) if v]
                    for line in _read_text(matrix_path, "overlap matrix").splitlines() if line.strip()]
            if not rows or any(len(row) != len(rows) for row in rows):
                raise DatasetError(f"{matrix_path} is not a square matrix of numbers")
            overlap_matrix = np.array(rows)
        self.entries = []
        for i, j, _, matrix in read_redwood_log(self.root / "gt.log"):
            overlap = float("nan")
            if overlap_matrix is not None:
                if max(i, j) >= len(overlap_matrix):
                    raise DatasetError(f"{matrix_path} is {len(overlap_matrix)} x {len(overlap_matrix)}, but gt.log "
                                       f"names scans {i} and {j}")
                overlap = float(overlap_matrix[i, j])
            if not np.isnan(overlap) and overlap < min_overlap:
                continue
            self.entries.append(PairEntry(f"{self.root.name}/{j}_to_{i}", f"Hokuyo_{j}", f"Hokuyo_{i}", matrix,
                                          overlap))

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        return RegistrationPair(entry.name, load_cloud(self.root / f"{entry.source}.ply"),
                                load_cloud(self.root / f"{entry.target}.ply"), entry.transform_gt.copy(),
                                entry.overlap, None, None)


# ------------------------------------------------------------------------------------------------ KITTI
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
    for number, line in enumerate(_read_text(path, what).splitlines(), start=1):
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
    for line in _read_text(path, "calibration file").splitlines():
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
                pairs = [tuple(int(v) for v in line.split()[:2]) for line in _read_text(path, "pairs file")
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


# ------------------------------------------------------------------------------------------------ shared samples
def manifest_overlap(pair: dict) -> float:
    """A shared-samples pair's overlap at its benchmark's own distance (``overlap_gt``): 5 cm indoors; for LiDAR
    30 cm (the KITTI-format scans of ../shared/data) or 45 cm (the derived sets, real_lidar_validation and
    real_pool); NaN when none is recorded."""
    overlaps = pair.get("overlap_gt", {})
    if not overlaps:
        return float("nan")
    preferred = ("30cm", "45cm", "5cm") if pair.get("group", "").startswith("kitti") else ("5cm", "45cm", "30cm")
    key = next((k for k in preferred if k in overlaps), next(iter(overlaps)))
    return float(overlaps[key])


class SharedSamples(_PairLoader):
    """The real pairs of ../shared/data: ``manifest.json`` with clouds (.npy) and pairs (``T_src_to_tgt``), and the
    sets derived in that layout (real_validation, real_lidar_validation, real_pool), whose pairs carry their own
    viewpoints and ``false_loop``.

    ``groups``: keep only pairs whose group starts with one of these. ``min_overlap``: keep only pairs with at least
    this overlap (pairs without one are kept only when it is 0, as in ThreeDMatchScene). ``group_viewpoints``: a
    pair without viewpoints of its own gets its group's sensor at the origin (3DMatch pinhole, KITTI spherical);
    False leaves it without (SVC off)."""

    def __init__(self, root: str | os.PathLike, groups: tuple[str, ...] | None = None, min_overlap: float = 0.0,
                 group_viewpoints: bool = True):
        self.root = Path(root)
        self.group_viewpoints = group_viewpoints
        path = self.root / "manifest.json"
        try:
            self.manifest = json.loads(_read_text(path, "samples manifest"))
        except json.JSONDecodeError as error:
            raise DatasetError(f"{path} is not valid JSON: {error}") from error
        if "clouds" not in self.manifest or "pairs" not in self.manifest:
            raise DatasetError(f"{path} lacks 'clouds' or 'pairs'")
        self.entries, self._groups, self._pairs = [], {}, {}
        for pair in self.manifest["pairs"]:
            if groups is not None and not any(pair.get("group", "").startswith(g) for g in groups):
                continue
            for key in (pair["src"], pair["tgt"]):
                if key not in self.manifest["clouds"]:
                    raise DatasetError(f"{path}: pair {pair['name']} names cloud {key}, which is not listed")
            transform = np.asarray(pair["T_src_to_tgt"], dtype=np.float64)
            transform[:3, :3] = project_to_rotation(transform[:3, :3])
            overlap = manifest_overlap(pair)
            if (np.isnan(overlap) and min_overlap > 0) or overlap < min_overlap:
                continue
            self.entries.append(PairEntry(pair["name"], pair["src"], pair["tgt"],
                                          validate_transform(transform, pair["name"]), overlap))
            self._groups[pair["name"]] = pair.get("group", "")
            self._pairs[pair["name"]] = pair

    def _viewpoint(self, group: str):
        from dpcr_ros.svc import Viewpoint

        if group.startswith("3dmatch"):
            return Viewpoint.pinhole()  # fragment / frame in the (first) camera frame
        if group.startswith("kitti"):
            return Viewpoint.spherical()
        return None  # the bunny's scanner is no pinhole we know

    def _load_pair(self, entry: PairEntry) -> RegistrationPair:
        clouds = self.manifest["clouds"]
        pair = self._pairs[entry.name]
        # a pair's own viewpoints (derived sets: narrowed views), else the group's sensor at the cloud's origin
        viewpoint = self._viewpoint(self._groups[entry.name]) if self.group_viewpoints else None
        source_viewpoint, target_viewpoint = (viewpoint_from_dict(pair[key]) if key in pair else viewpoint
                                              for key in ("source_viewpoint", "target_viewpoint"))
        return RegistrationPair(entry.name, load_cloud(self.root / clouds[entry.source]["file"]),
                                load_cloud(self.root / clouds[entry.target]["file"]), entry.transform_gt.copy(),
                                entry.overlap, source_viewpoint, target_viewpoint, bool(pair.get("false_loop", False)))


# ------------------------------------------------------------------------------------------------ any layout
def load_pairs(path: str | os.PathLike, min_overlap: float = 0.0, trust_pickle: bool = False) -> _PairLoader:
    """The registration pairs at ``path``, whatever its layout:

    * a shared-samples folder (``manifest.json`` with ``clouds`` and ``pairs``, as ../shared/data), or that
      manifest.json itself -> :class:`SharedSamples`;
    * a 3DMatch-layout scene folder (``gt.log``) -> :class:`ThreeDMatchScene`;
    * a benchmark root whose subfolders are 3DMatch scenes -> :class:`ConcatenatedPairs` of them, by folder name.

    ``min_overlap`` keeps pairs with at least that overlap (those without a known overlap only when it is 0);
    ``trust_pickle`` lets ThreeDMatchScene read PREDATOR's .pth fragments. Raises DatasetError for anything else.
    """
    if not 0.0 <= float(min_overlap) <= 1.0:
        raise DatasetError(f"min_overlap must be within [0, 1], got {min_overlap}")
    path = Path(path)
    if path.name == "manifest.json" and path.is_file():
        path = path.parent
    if not path.is_dir():
        raise DatasetError(f"registration pairs {path}: no such folder (or manifest.json)")
    if (path / "manifest.json").is_file():
        return SharedSamples(path, min_overlap=min_overlap)
    if (path / "gt.log").is_file() or any((folder / "gt.log").is_file() for folder in path.iterdir()):
        scenes = three_d_match_scenes(path, min_overlap=min_overlap, trust_pickle=trust_pickle)
        return scenes[0] if (path / "gt.log").is_file() else ConcatenatedPairs(scenes)
    raise DatasetError(f"registration pairs {path}: not a shared-samples folder (manifest.json), a 3DMatch scene "
                       f"folder (gt.log) or a benchmark root with 3DMatch scene subfolders")
