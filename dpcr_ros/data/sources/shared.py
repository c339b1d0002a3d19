"""The shared-samples layout: ``manifest.json`` with clouds (.npy) and pairs (``T_src_to_tgt``), as the real sample
pairs beside the checkout and the sets derived in that layout (real_validation, real_lidar_validation, real_pool;
docs/REAL_DATA.md)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

import dpcr_ros
from dpcr_ros import files
from dpcr_ros.clouds import load_cloud
from dpcr_ros.data.registration import PairEntry, RegistrationPair, _PairLoader, read_text, viewpoint_from_dict
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import project_to_rotation, validate_transform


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
            self.manifest = json.loads(read_text(path, "samples manifest"))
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
        infos = {role: {k: v for k, v in clouds[key].items() if k not in ("file", "n_points")}
                 for role, key in (("source", entry.source), ("target", entry.target))}
        extra = {k: v for k, v in pair.items() if k not in _ENTRY_FIELDS}
        return RegistrationPair(entry.name, load_cloud(self.root / clouds[entry.source]["file"]),
                                load_cloud(self.root / clouds[entry.target]["file"]), entry.transform_gt.copy(),
                                entry.overlap, source_viewpoint, target_viewpoint, bool(pair.get("false_loop", False)),
                                kind=pair.get("kind", ""), group=pair.get("group", ""),
                                quality=pair.get("quality", ""), details={**infos, **({"entry": extra} if extra else {})})


# the manifest fields of a pair that RegistrationPair holds itself; the others go to its details["entry"]
_ENTRY_FIELDS = ("name", "src", "tgt", "T_src_to_tgt", "overlap_gt", "source_viewpoint", "target_viewpoint",
                 "false_loop", "kind", "group", "quality")


def write_pairs(out: str | os.PathLike, recipe: dict, pairs, overlap_key: str) -> Path:
    """Write RegistrationPairs in the shared-samples layout (write_pair_folder), each pair's overlap under
    ``overlap_key`` (``5cm`` indoors, ``45cm`` for LiDAR: manifest_overlap), its kind, group, quality, viewpoints
    and details with it, so that SharedSamples reads back the same pairs."""
    from dpcr_ros.data.registration import viewpoint_to_dict

    def entry(pair) -> dict:
        fields = {"name": pair.name, "false_loop": bool(pair.false_loop),
                  "T_src_to_tgt": np.asarray(pair.transform_gt).tolist(),
                  "overlap_gt": {overlap_key: round(float(pair.overlap), 4)}}
        fields.update({key: value for key, value in (("kind", pair.kind), ("group", pair.group),
                                                     ("quality", pair.quality)) if value})
        for key in ("source_viewpoint", "target_viewpoint"):
            if getattr(pair, key) is not None:
                fields[key] = viewpoint_to_dict(getattr(pair, key))
        return {**fields, **pair.details.get("entry", {})}

    return write_pair_folder(out, recipe, ((entry(pair), pair.source, pair.target, pair.details.get("source", {}),
                                            pair.details.get("target", {})) for pair in pairs))


def write_pair_folder(out: str | os.PathLike, recipe: dict, pairs) -> Path:
    """Write pairs in the shared-samples layout (what SharedSamples, ``evaluate --pairs`` and ``build_dataset
    --format shared`` read), into a temporary folder renamed into place once complete (an existing ``out`` is
    replaced only then). ``recipe``: how the pairs were made (stored as the manifest's ``recipe``). ``pairs``: per
    pair (entry, source points, target points, source cloud info, target cloud info); the entry holds the pair's
    manifest fields (``name``, ``T_src_to_tgt``, ``overlap_gt``, ``false_loop``, viewpoints, ...) and gets ``src`` /
    ``tgt``; each cloud is written as float32 ``clouds/<name>_<role>.npy`` with its info beside it."""
    out = Path(out)
    temporary = out.with_name(f".{out.name}.partial")
    if temporary.exists():
        shutil.rmtree(temporary)
    (temporary / "clouds").mkdir(parents=True)
    manifest = {"recipe": {"package_version": dpcr_ros.__version__, **recipe}, "clouds": {}, "pairs": []}
    for entry, source, target, source_info, target_info in pairs:
        name, stem = entry["name"], entry["name"].replace("/", "__")
        for role, points, info in (("source", source, source_info), ("target", target, target_info)):
            file = f"clouds/{stem}_{role}.npy"
            np.save(temporary / file, np.ascontiguousarray(points, dtype=np.float32))
            manifest["clouds"][f"{name}/{role}"] = {**info, "n_points": int(len(points)), "file": file}
        manifest["pairs"].append({**entry, "src": f"{name}/source", "tgt": f"{name}/target"})
    files.write_json(temporary / "manifest.json", manifest)
    files.replace_folder(temporary, out)
    return out / "manifest.json"
