"""The on-disk format of a Decision PCR dataset: labelled merged clouds in sharded .npz files plus a manifest.

Layout of a dataset directory::

    manifest.json        {"format": "dpcr-merged-clouds", "version": 1, "voxel_m": ..., "shards": [...], ...}
    shard_00000.npz      one shard, arrays below (no pickles: read with allow_pickle=False)

Arrays of a shard holding S merged clouds with N points in all:

    points   float32 (N, 3)  merged cloud points in the target frame, metres, already voxelised
    tags     uint8   (N,)    1 = source point (moved by the hypothesis), 0 = target point
    offsets  int64   (S + 1) cloud s is points[offsets[s]:offsets[s + 1]]
    labels   uint8   (S,)    1 = correct hypothesis (RE / TE under the thresholds), 0 = wrong
    kinds    uint8   (S,)    KIND_NAMES index: correct or one of the paper's four kinds of hard wrong transforms
    re_deg, te_m, overlap  float32 (S,)  errors against ground truth and the overlap of the pair
    pair_ids int32   (S,)    index of the source pair in the manifest's "pairs" list

Version 2 adds the front end's correspondences (the evidence inputs of evidence.py), optional per shard:

    matches        int32 (C, 2)   per match, (source point, target point) as indices into its merged cloud
    match_offsets  int64 (S + 1)  cloud s has matches[match_offsets[s]:match_offsets[s + 1]]

A version-1 shard (or one written without matches) reads with ``matches`` None for every sample.

Shards are written atomically (temp file + rename) so an interrupted build never leaves a half shard.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dpcr_ros import files

from dpcr_ros.errors import DatasetError

FORMAT_NAME = "dpcr-merged-clouds"
FORMAT_VERSION = 2
KIND_NAMES = (
    "correct",
    "wrong_large_overlap_large_error",
    "wrong_large_overlap_small_error",
    "wrong_small_overlap_large_error",
    "wrong_small_overlap_small_error",
)
_ARRAYS = ("points", "tags", "offsets", "labels", "kinds", "re_deg", "te_m", "overlap", "pair_ids")
_MATCH_ARRAYS = ("matches", "match_offsets")
MAX_SHARD_POINTS = 200_000_000


@dataclass
class MergedCloud:
    """One labelled sample: a merged cloud with tags and its label."""

    points: np.ndarray
    tags: np.ndarray
    label: int
    kind: int = 0
    re_deg: float = float("nan")
    te_m: float = float("nan")
    overlap: float = float("nan")
    pair_id: int = -1
    matches: np.ndarray | None = None  # (C, 2) int: the front end's matches as indices into points, or None


def write_shard(path: str | os.PathLike, samples: list[MergedCloud]) -> None:
    """Write samples to one .npz shard atomically."""
    path = Path(path)
    sizes = np.array([len(sample.points) for sample in samples], dtype=np.int64)
    arrays = {
        "points": np.concatenate([s.points for s in samples]).astype(np.float32) if samples
        else np.zeros((0, 3), np.float32),
        "tags": np.concatenate([s.tags for s in samples]).astype(np.uint8) if samples else np.zeros(0, np.uint8),
        "offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "labels": np.array([s.label for s in samples], np.uint8),
        "kinds": np.array([s.kind for s in samples], np.uint8),
        "re_deg": np.array([s.re_deg for s in samples], np.float32),
        "te_m": np.array([s.te_m for s in samples], np.float32),
        "overlap": np.array([s.overlap for s in samples], np.float32),
        "pair_ids": np.array([s.pair_id for s in samples], np.int32),
    }
    if samples and all(s.matches is not None for s in samples):
        matches = [np.asarray(s.matches, np.int64).reshape(-1, 2) for s in samples]
        for sample, own in zip(samples, matches):
            if len(own) and (own.min() < 0 or own.max() >= len(sample.points)):
                raise DatasetError("a sample's matches index outside its merged cloud")
        arrays["matches"] = np.concatenate(matches).astype(np.int32)
        arrays["match_offsets"] = np.concatenate([[0], np.cumsum([len(m) for m in matches])]).astype(np.int64)
    with files.atomic_path(path) as temporary, open(temporary, "wb") as handle:
        np.savez(handle, **arrays)


def read_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read and check one shard; raises DatasetError naming the file on anything malformed."""
    path = Path(path)
    _shard_layout(path)  # every array there, sizes consistent
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in _ARRAYS}
            if all(name in archive.files for name in _MATCH_ARRAYS):
                arrays.update({name: archive[name] for name in _MATCH_ARRAYS})
    except Exception as error:
        raise DatasetError(f"shard {path} could not be read: {error}") from error
    if "matches" in arrays:
        offsets, matches = arrays["match_offsets"], arrays["matches"]
        if (len(offsets) != len(arrays["labels"]) + 1 or (len(offsets) and offsets[0] != 0)
                or offsets[-1] != len(matches) or np.any(np.diff(offsets) < 0)
                or matches.ndim != 2 or matches.shape[1] != 2):
            raise DatasetError(f"shard {path} has inconsistent match offsets / sizes")
        sizes = np.diff(arrays["offsets"])
        owner = np.repeat(np.arange(len(sizes)), np.diff(offsets))
        if len(matches) and (matches.min() < 0 or np.any(matches.max(axis=1) >= sizes[owner])):
            raise DatasetError(f"shard {path} has matches outside their merged clouds")
    return arrays


def write_manifest(root: str | os.PathLike, manifest: dict) -> None:
    """Write manifest.json atomically, stamping the format name and version."""
    root = Path(root)
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **manifest}
    files.write_text(root / "manifest.json", json.dumps(manifest, indent=1))


def read_manifest(root: str | os.PathLike) -> dict:
    """Read manifest.json of a dataset directory; raises DatasetError when absent or of another format."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{path} does not exist: not a Decision PCR dataset directory")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path} is not valid JSON: {error}") from error
    if manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path} is not a {FORMAT_NAME} manifest (format = {manifest.get('format')!r})")
    return manifest


def _shard_layout(path: Path) -> dict[str, np.ndarray]:
    """A shard's small per-sample arrays (offsets, labels, kinds, overlap, pair_ids), after checking from the array
    headers alone (no point data read) that every array is there and that the sizes agree; DatasetError names the
    file."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = [name for name in _ARRAYS if name not in archive.files]
            if missing:
                raise DatasetError(f"shard {path} lacks arrays {missing}")
            shapes = {}
            for name in ("points", "tags"):
                with archive.zip.open(f"{name}.npy") as member:
                    version = np.lib.format.read_magic(member)
                    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                        np.lib.format.read_array_header_2_0
                    shapes[name] = read_header(member)[0]
            small = {name: archive[name] for name in ("offsets", "labels", "kinds", "overlap", "pair_ids")}
    except DatasetError:
        raise
    except Exception as error:
        raise DatasetError(f"shard {path} could not be read: {error}") from error
    count, offsets = len(small["labels"]), small["offsets"]
    points = shapes["points"][0] if len(shapes["points"]) == 2 and shapes["points"][1] == 3 else -1
    if (len(offsets) != count + 1 or any(len(small[name]) != count for name in ("kinds", "overlap", "pair_ids"))
            or (count and offsets[0] != 0)
            or offsets[-1] != points or shapes["tags"] != (points,) or np.any(np.diff(offsets) < 0)):
        raise DatasetError(f"shard {path} has inconsistent offsets / sizes")
    return small


def _has_matches(path: Path) -> bool:
    with np.load(path, allow_pickle=False) as archive:
        return all(name in archive.files for name in _MATCH_ARRAYS)


def _renumbered(manifest: dict, directory: Path, position: int, offset: int) -> dict:
    """A directory's manifest as part of a joint dataset: its path noted, pair ids shifted by ``offset``, scene
    groups prefixed with the directory's position."""
    pairs = []
    for entry in manifest.get("pairs", []):
        if isinstance(entry, dict):
            entry = dict(entry)
            if isinstance(entry.get("pair_id"), int) and entry["pair_id"] >= 0:
                entry["pair_id"] += offset
            if "group" in entry:
                entry["group"] = f"{position}/{entry['group']}"
        pairs.append(entry)
    return {**manifest, "path": files.data_name(directory), "pairs": pairs}


class MergedCloudDataset:
    """All samples of a dataset directory (every shard_*.npz), or of several as one, indexable, in bounded memory.

    Construction reads only each shard's small per-sample arrays and checks every shard's layout (so a damaged
    dataset fails at once, naming the file); a shard's points are read when one of its samples is asked for, and
    the ``cached_shards`` most recently used shards stay in memory (each DataLoader worker keeps its own). The
    paper's 124k-cloud set is ~10 GB of points: held whole, once per worker, it would not fit a 24 GB machine.

    Several directories (your own scans next to simulated ones, say) read as one dataset: their pair ids are
    renumbered to stay distinct, and the manifest is a list of theirs (``datasets``) with the pairs of all, each
    scene group prefixed by its directory's position, so a split by pair or scene never mixes two directories' own.
    """

    def __init__(self, root: str | os.PathLike | Sequence[str | os.PathLike], cached_shards: int = 16):
        roots = [Path(r) for r in ([root] if isinstance(root, (str, os.PathLike)) else root)]
        if not roots:
            raise DatasetError("no dataset directory given")
        self.roots, self.root = roots, roots[0]
        self._paths, layouts, manifests, offset, parts = [], [], [], 0, []
        for position, directory in enumerate(roots):
            manifest = read_manifest(directory) if (directory / "manifest.json").exists() else {}
            paths = sorted(directory.glob("shard_*.npz"))
            if not paths:
                raise DatasetError(f"{directory} holds no shard_*.npz files")
            own = [_shard_layout(path) for path in paths]
            if len(roots) > 1:  # renumber this directory's pairs after those of the directories before it
                own_ids = [int(layout["pair_ids"].max()) for layout in own if len(layout["pair_ids"])] + [
                    entry["pair_id"] for entry in manifest.get("pairs", [])
                    if isinstance(entry, dict) and isinstance(entry.get("pair_id"), int)]
                for layout in own:
                    layout["pair_ids"] = np.where(layout["pair_ids"] >= 0, layout["pair_ids"] + offset, -1)
                manifest = _renumbered(manifest, directory, position, offset)
                offset += max(own_ids, default=-1) + 1
            self._paths += paths
            layouts += own
            parts += [np.full(len(layout["labels"]), position, np.int64) for layout in own]
            manifests.append(manifest)
        self.manifest = manifests[0] if len(roots) == 1 else {
            "format": FORMAT_NAME, "version": FORMAT_VERSION,
            "datasets": [{k: v for k, v in m.items() if k not in ("shards", "pairs")} for m in manifests],
            "pairs": [entry for m in manifests for entry in m.get("pairs", [])]}
        self._index = np.concatenate([np.stack([np.full(len(layout["labels"]), number, np.int64),
                                                np.arange(len(layout["labels"]), dtype=np.int64)], axis=1)
                                      for number, layout in enumerate(layouts)])
        self.labels = np.concatenate([layout["labels"] for layout in layouts])          # (S,) uint8, 1 = correct
        self.pair_ids = np.concatenate([layout["pair_ids"] for layout in layouts]).astype(np.int64)
        self.kinds = np.concatenate([layout["kinds"] for layout in layouts]).astype(np.uint8)  # KIND_NAMES index
        self.overlaps = np.concatenate([layout["overlap"] for layout in layouts]).astype(np.float32)  # of the pair
        self.parts = np.concatenate(parts)  # (S,) int64: position in ``roots`` of the directory a sample came from
        self._cached_shards = max(1, int(cached_shards))
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._index)

    def _shard(self, number: int) -> dict[str, np.ndarray]:
        if number in self._cache:
            self._cache.move_to_end(number)
            return self._cache[number]
        shard = read_shard(self._paths[number])
        self._cache[number] = shard
        while len(self._cache) > self._cached_shards:
            self._cache.popitem(last=False)
        return shard

    def __getitem__(self, index: int) -> MergedCloud:
        shard_number, i = (int(value) for value in self._index[index])
        shard = self._shard(shard_number)
        start, stop = shard["offsets"][i], shard["offsets"][i + 1]
        matches = None
        if "matches" in shard:
            matches = shard["matches"][shard["match_offsets"][i]:shard["match_offsets"][i + 1]]
        return MergedCloud(points=shard["points"][start:stop], tags=shard["tags"][start:stop],
                           label=int(shard["labels"][i]), kind=int(shard["kinds"][i]),
                           re_deg=float(shard["re_deg"][i]), te_m=float(shard["te_m"][i]),
                           overlap=float(shard["overlap"][i]), pair_id=int(self.pair_ids[index]), matches=matches)

    @property
    def has_matches(self) -> bool:
        """Whether every shard holds the front end's matches (format version 2 written with them)."""
        return all(_has_matches(path) for path in self._paths)
