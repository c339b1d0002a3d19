"""3DMatch scene folders: ``cloud_bin_k.{ply,npy,npz,pcd}`` (or PREDATOR's ``.pth``, a pickle, only with
``trust_pickle=True``), ``gt.log`` (Redwood: a line ``i j n`` then a 4 x 4 matrix that maps fragment j into
fragment i, so source = j, target = i; checked against the real redkitchen pair), ``gt_overlap.log``
(``i j overlap``, comma or space separated; optional), ``viewpoints.json`` (ours; optional: without it a fragment's
viewpoint is its first camera, the origin looking along +z). Pickles are read only on explicit opt-in, by an
unpickler that accepts nothing but numpy arrays and builtins."""

from __future__ import annotations

import io
import json
import os
import pickle
import re
from pathlib import Path

import numpy as np

from dpcr_ros import files
from dpcr_ros.clouds import load_cloud, validate_cloud
from dpcr_ros.data.registration import (CLOUD_SUFFIXES, FALSE_LOOP_MAX_OVERLAP, PairEntry, RegistrationPair, _PairLoader, read_text,
                                         viewpoint_from_dict)
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import project_to_rotation, validate_transform


def read_redwood_log(path: str | os.PathLike) -> list[tuple[int, int, int, np.ndarray]]:
    """Entries (i, j, n, T) of a Redwood / 3DMatch ``gt.log``: T (4 x 4) maps fragment j into fragment i.

    Rotations are projected to the nearest rotation (3DMatch logs are orthonormal only to ~2e-4, which alone puts
    a 1.4 deg floor under RE).
    """
    path = Path(path)
    lines = [line.split() for line in read_text(path, "log file").splitlines() if line.strip()]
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
    files.write_text(Path(path), "\n".join(lines) + "\n")


def read_overlap_log(path: str | os.PathLike) -> dict[tuple[int, int], float]:
    """``gt_overlap.log``: {(i, j): overlap}, lines ``i j overlap`` separated by commas and / or spaces."""
    path = Path(path)
    overlaps = {}
    for number, line in enumerate(read_text(path, "overlap log").splitlines(), start=1):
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
    files.write_text(Path(path), "".join(f"{i},{j},{v:.6f}\n" for (i, j), v in overlaps.items()))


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
                self.viewpoints = json.loads(read_text(viewpoints_path, "viewpoints file"))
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
        for suffix in CLOUD_SUFFIXES + (".pth",):
            candidate = self.root / f"{stem}{suffix}"
            if candidate.is_file():
                return candidate
        raise DatasetError(f"fragment {stem} not found in {self.root} (looked for {CLOUD_SUFFIXES + ('.pth',)})")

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
                                self.viewpoint(entry.target),
                                false_loop=bool(entry.overlap < FALSE_LOOP_MAX_OVERLAP))  # NaN (unknown) is not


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
