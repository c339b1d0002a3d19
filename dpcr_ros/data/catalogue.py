"""The one catalogue of registration pairs: ``dpcr_ros.data.pairs(spec)``, whatever made them. Every source is a
module of data/sources/ yielding registration.RegistrationPair; build_dataset, evaluate, calibrate and the
benchmarks ask for pairs only here.

A spec is ``[SOURCE:]WHERE[?KEY=VALUE&...]``:

* a folder (no prefix): a shared-samples folder (``manifest.json``: ../shared/data and every set this package
  writes), a 3DMatch scene folder (``gt.log``) or a benchmark root whose subfolders are scenes;
* ``shared:FOLDER``, ``3dmatch:FOLDER`` (a scene or a root of scenes; ``trust_pickle`` reads PREDATOR's .pth),
  ``eth:FOLDER``, ``kitti:SEQUENCE?poses=FILE&calib=FILE&pairs=FILE``, ``predator:ROOT?split=FILE`` (a pickle:
  only with ``trust_pickle``): the file formats of sources/threedmatch.py, eth.py, kitti.py, predator.py,
  shared.py;
* ``pool:ROOT?kind=outdoor&split=held_out[&seed=0&cuts_per_band=50...]``: the real pool's recipe
  (sources/real_pool.py, any PoolRecipe field as JSON), in memory;
* ``real-validation:SHARED`` / ``real-lidar-validation:SHARED``: the recipes on ../shared/data
  (sources/real_validation.py, real_lidar_validation.py), in memory;
* ``samples:indoor`` / ``samples:outdoor``: the demo's sample pairs (sources/samples.py).

The simulator writes scene folders (``simulate --out``), read as folders. Local maps of SLAM drives come from KISS-SLAM
(integrations/local_maps.py writes them as a shared-samples folder): the data layer needs no SLAM stack.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import parse_qsl

from dpcr_ros.data.registration import (FALSE_LOOP_MAX_OVERLAP, ConcatenatedPairs, PairEntry, PairList,
                                        RegistrationPair, _PairLoader)
from dpcr_ros.errors import DatasetError

__all__ = ["FALSE_LOOP_MAX_OVERLAP", "ConcatenatedPairs", "PairEntry", "PairList", "RegistrationPair", "pairs",
           "SOURCES"]

SOURCES = ("shared", "3dmatch", "eth", "kitti", "predator", "pool", "real-validation", "real-lidar-validation",
           "samples")


def parse_spec(spec: str | os.PathLike) -> tuple[str, str, dict[str, str]]:
    """(source, where, options) of a spec; source "" for a bare folder."""
    text = os.fspath(spec)
    where, _, query = text.partition("?")
    source, colon, rest = where.partition(":")
    if colon and source in SOURCES:
        where = rest
    else:
        source = ""
    return source, where, dict(parse_qsl(query, keep_blank_values=True))


def pairs(spec: str | os.PathLike, min_overlap: float = 0.0, trust_pickle: bool = False,
          group_viewpoints: bool = True) -> _PairLoader:
    """The registration pairs ``spec`` names (module docstring), as a sequence of RegistrationPair.

    ``min_overlap`` keeps pairs with at least that overlap (those without a known overlap only when it is 0);
    ``trust_pickle`` lets the 3DMatch and PREDATOR readers unpickle (only for files you trust);
    ``group_viewpoints`` False leaves a shared-samples pair without viewpoints of its own without any (SVC off).
    Raises DatasetError for a spec that names nothing readable. A pair of a layout without a false_loop flag is one
    when its overlap is under FALSE_LOOP_MAX_OVERLAP.
    """
    if not 0.0 <= float(min_overlap) <= 1.0:
        raise DatasetError(f"min_overlap must be within [0, 1], got {min_overlap}")
    source, where, options = parse_spec(spec)
    trust_pickle = trust_pickle or options.get("trust_pickle", "") in ("1", "true", "yes")
    if source in ("pool", "real-validation", "real-lidar-validation", "samples"):
        made = _recipe(source, where, options)
        return PairList([pair for pair in made if not (pair.overlap < min_overlap)])
    path = Path(where)
    if source == "kitti":
        from dpcr_ros.data.sources.kitti import KittiPairs

        if "poses" not in options:
            raise DatasetError(f"{spec}: a KITTI sequence needs ?poses=FILE (and usually &calib=FILE)")
        return KittiPairs(path, options["poses"], options.get("calib"), options.get("pairs"))
    if source == "predator":
        from dpcr_ros.data.sources.predator import PredatorSplit

        if "split" not in options:
            raise DatasetError(f"{spec}: PREDATOR's pairs need ?split=FILE (3DMatch.pkl / 3DLoMatch.pkl)")
        return PredatorSplit(options["split"], path, trust_pickle=trust_pickle)
    if source == "eth":
        from dpcr_ros.data.sources.eth import ETHScene

        folders = [path] if (path / "gt.log").is_file() else sorted(f for f in path.iterdir()
                                                                     if (f / "gt.log").is_file())
        return ConcatenatedPairs([ETHScene(folder) for folder in folders])
    if path.name == "manifest.json" and path.is_file():
        path = path.parent
    if not path.is_dir():
        raise DatasetError(f"registration pairs {spec}: no such folder (or manifest.json)")
    if source in ("", "shared") and (path / "manifest.json").is_file():
        from dpcr_ros.data.sources.shared import SharedSamples

        return SharedSamples(path, min_overlap=min_overlap, group_viewpoints=group_viewpoints)
    if source in ("", "3dmatch") and ((path / "gt.log").is_file()
                                      or any((folder / "gt.log").is_file() for folder in path.iterdir())):
        from dpcr_ros.data.sources.threedmatch import three_d_match_scenes

        scenes = three_d_match_scenes(path, min_overlap=min_overlap, trust_pickle=trust_pickle)
        return scenes[0] if (path / "gt.log").is_file() else ConcatenatedPairs(scenes)
    raise DatasetError(f"registration pairs {spec}: not a shared-samples folder (manifest.json), a 3DMatch scene "
                       f"folder (gt.log) or a benchmark root with 3DMatch scene subfolders")


def _pool_recipe(options: dict[str, str]):
    """The PoolRecipe of a pool spec's options (every field but ``split``, JSON values; ``kind`` as text)."""
    import json

    from dpcr_ros.data.sources.real_pool import PoolRecipe

    unknown = set(options) - set(PoolRecipe.__dataclass_fields__) - {"split", "trust_pickle"}
    if unknown:
        raise DatasetError(f"pool: unknown recipe settings {sorted(unknown)}")
    try:
        values = {key: value if key == "kind" else json.loads(value) for key, value in options.items()
                  if key not in ("split", "trust_pickle")}
    except json.JSONDecodeError as error:
        raise DatasetError(f"pool: a recipe setting is not JSON: {error}") from error
    return PoolRecipe(**{key: tuple(value) if isinstance(value, list) else value for key, value in values.items()})


def _recipe(source: str, where: str, options: dict[str, str]) -> list[RegistrationPair]:
    """The pairs of one of the recipes, made in memory."""
    if source == "pool":
        from dpcr_ros.data.sources.real_pool import build_pool_pairs

        split = options.get("split", "held_out")
        made = build_pool_pairs(where, _pool_recipe(options), progress=False)
        if split not in made:
            raise DatasetError(f"pool split must be one of {sorted(made)}, got {split!r}")
        return made[split]
    if source == "real-validation":
        from dpcr_ros.data.sources.real_validation import RecipeConfig, build_real_validation

        return build_real_validation(where, RecipeConfig(seed=int(options.get("seed", 0))), progress=False)
    if source == "real-lidar-validation":
        from dpcr_ros.data.sources.real_lidar_validation import LidarRecipe, build_lidar_validation

        return build_lidar_validation(where, LidarRecipe(seed=int(options.get("seed", 0))))
    from dpcr_ros.data.sources.samples import sample_pairs

    return list(sample_pairs(where or "indoor"))


# the overlap key a written set records its pairs' overlap under (sources.shared.manifest_overlap)
_OVERLAP_KEYS = {"real-validation": "5cm", "real-lidar-validation": "45cm"}


def write_spec(spec: str, out: str | os.PathLike) -> list[tuple[Path, list[RegistrationPair]]]:
    """Write the pairs of ``spec`` as a pair folder ``out`` (sources.shared.write_pairs), recording the spec; a
    pool spec without ``split`` writes its three splits into ``out``/SPLIT from one build. Returns (manifest path,
    pairs) per folder written."""
    import dataclasses

    from dpcr_ros import files
    from dpcr_ros.data.sources.shared import write_pairs

    source, where, options = parse_spec(spec)
    recorded = {"spec": spec if not Path(where).is_absolute() else spec.replace(where, files.data_name(where)),
                "warning": "clouds derived from third-party scans: do not ship them"}
    out = Path(out)
    if source == "pool":
        from dpcr_ros.data.sources.real_pool import build_pool_pairs

        recipe = _pool_recipe(options)
        recorded["recipe"] = json_safe(dataclasses.asdict(recipe))
        made = build_pool_pairs(where, recipe, progress=True)
        wanted = [options["split"]] if "split" in options else list(made)
        return [(write_pairs(out if "split" in options else out / split, {**recorded, "split": split}, made[split],
                             recipe.overlap_key), made[split]) for split in wanted]
    chosen = list(pairs(spec))
    key = _OVERLAP_KEYS.get(source, "45cm" if "outdoor" in where else "5cm")
    return [(write_pairs(out, recorded, chosen, key), chosen)]


def json_safe(values):
    """Tuples as lists, for a manifest."""
    import json

    return json.loads(json.dumps(values))
