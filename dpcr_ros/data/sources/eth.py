"""ETH scene folders (``Hokuyo_k.ply``, ``gt.log`` in the 3DMatch convention, ``overlapMatrix.csv``); viewpoints
are unknown (None: SVC must stay off)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from dpcr_ros.clouds import load_cloud
from dpcr_ros.data.registration import PairEntry, RegistrationPair, _PairLoader, read_text
from dpcr_ros.data.sources.threedmatch import read_redwood_log
from dpcr_ros.errors import DatasetError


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
                    for line in read_text(matrix_path, "overlap matrix").splitlines() if line.strip()]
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
