"""Registration datasets on disk: one module per format behind one interface (docs/METHOD.md section 8) and one
factory, ``load_pairs(path)``, that recognises the layout. Every loader is a sequence of base.RegistrationPair.

* threedmatch.py - 3DMatch scene folders (gt.log, gt_overlap.log, optional viewpoints.json; PREDATOR's .pth only on
  explicit opt-in);
* predator.py - PREDATOR's split files (pickles: only with trust_pickle);
* eth.py - ETH scene folders;
* kitti.py - KITTI odometry sequences;
* shared.py - the shared-samples layout (manifest.json with clouds and pairs).
"""

from __future__ import annotations

import os
from pathlib import Path

from dpcr_ros.data.datasets.base import (FALSE_LOOP_MAX_OVERLAP, ConcatenatedPairs, PairEntry, PairList,
                                         RegistrationPair, _PairLoader)
from dpcr_ros.data.datasets.shared import SharedSamples
from dpcr_ros.data.datasets.threedmatch import ThreeDMatchScene, three_d_match_scenes
from dpcr_ros.errors import DatasetError

__all__ = ["FALSE_LOOP_MAX_OVERLAP", "ConcatenatedPairs", "PairEntry", "PairList", "RegistrationPair", "SharedSamples", "ThreeDMatchScene",
           "load_pairs"]


def load_pairs(path: str | os.PathLike, min_overlap: float = 0.0, trust_pickle: bool = False,
               group_viewpoints: bool = True) -> _PairLoader:
    """The registration pairs at ``path``, whatever its layout:

    * a shared-samples folder (``manifest.json`` with ``clouds`` and ``pairs``, as ../shared/data), or that
      manifest.json itself -> :class:`SharedSamples`;
    * a 3DMatch-layout scene folder (``gt.log``) -> :class:`ThreeDMatchScene`;
    * a benchmark root whose subfolders are 3DMatch scenes -> :class:`ConcatenatedPairs` of them, by folder name.

    ``min_overlap`` keeps pairs with at least that overlap (those without a known overlap only when it is 0);
    ``trust_pickle`` lets ThreeDMatchScene read PREDATOR's .pth fragments; ``group_viewpoints`` False leaves a
    shared-samples pair without viewpoints of its own without any (SharedSamples). Raises DatasetError for anything
    else. A pair of a layout without a false_loop flag is one when its overlap is under FALSE_LOOP_MAX_OVERLAP.
    """
    if not 0.0 <= float(min_overlap) <= 1.0:
        raise DatasetError(f"min_overlap must be within [0, 1], got {min_overlap}")
    path = Path(path)
    if path.name == "manifest.json" and path.is_file():
        path = path.parent
    if not path.is_dir():
        raise DatasetError(f"registration pairs {path}: no such folder (or manifest.json)")
    if (path / "manifest.json").is_file():
        return SharedSamples(path, min_overlap=min_overlap, group_viewpoints=group_viewpoints)
    if (path / "gt.log").is_file() or any((folder / "gt.log").is_file() for folder in path.iterdir()):
        scenes = three_d_match_scenes(path, min_overlap=min_overlap, trust_pickle=trust_pickle)
        return scenes[0] if (path / "gt.log").is_file() else ConcatenatedPairs(scenes)
    raise DatasetError(f"registration pairs {path}: not a shared-samples folder (manifest.json), a 3DMatch scene "
                       f"folder (gt.log) or a benchmark root with 3DMatch scene subfolders")
