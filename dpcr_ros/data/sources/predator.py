"""PREDATOR's ``3DMatch.pkl`` / ``3DLoMatch.pkl`` split files (``src``, ``tgt``, ``rot``, ``trans``, ``overlap``;
(rot, trans) maps src into tgt). These are pickles: loading one can run code, so they are read only with
``trust_pickle=True``, and even then by an unpickler that accepts nothing but numpy arrays and builtins."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dpcr_ros.data.registration import PairEntry, RegistrationPair, _PairLoader
from dpcr_ros.data.sources.threedmatch import _load_pth_cloud, load_trusted_pickle
from dpcr_ros.errors import DatasetError
from dpcr_ros.clouds import load_cloud
from dpcr_ros.geometry import make_transform, project_to_rotation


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
