"""Realism where the network looks: simulated and real merged clouds compared level by level of the KPConv pyramid,
side by side (a table and a figure); not a test.

    python benchmarks/pyramid_stats.py --sets sim=ds_sim_outdoor real=ds_real_outdoor --preset outdoor \
        --samples 150 --out pyramid_outdoor

For each dataset directory (``build_dataset`` output) it draws ``--samples`` CORRECT merged clouds (the scans as
they truly lie: what "real" should look like to the network) and measures, on the parts subsampled as the model
subsamples them (first cell 10 cm indoors, 1 m outdoors, doubling per level; the outdoor point budget applied):

* points per cell: stored points per first-level cell, then points of level l - 1 per cell of level l;
* local shape at each level (PCA of each point's neighbours within the convolution radius, 2.5 cells):
  planarity (l2 - l3) / l1, scattering l3 / l1, and the normal's angle to the vertical;
* density against range: first-level cells per metre of range from the target's sensor (LiDAR) or per 0.5 m of
  depth (RGB-D), by range bin;
* share of the source's first-level cells with a target cell within one cell (the overlap the network sees);
* the fit features' mean (fit_features.py) of the source part;
* the FPFH inlier ratio of the pairs (from the builder's per-pair records).

Each figure is printed as median (p10-p90) per set; ``--out`` gets ``pyramid_stats.md`` and ``pyramid_stats.png``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from scipy.spatial import cKDTree

from dpcr_ros.data.shards import MergedCloudDataset
from dpcr_ros.fit_features import FitFeatures
from dpcr_ros.kpconv import ops
from dpcr_ros.point_budget import PointBudget, apply_budget

PRESETS = {"indoor": {"first_cell_m": 0.10, "levels": 4, "range_bin_m": 0.5, "budget": PointBudget(),
                      "fit": FitFeatures(0.075, 0.30)},
           "outdoor": {"first_cell_m": 1.0, "levels": 4, "range_bin_m": 5.0,
                       "budget": PointBudget(radius_m=35.0, meeting_cell_m=2.0, max_points=2000),
                       "fit": FitFeatures(0.45, 1.2)}}


def _shape(points: np.ndarray, radius: float) -> dict[str, np.ndarray]:
    """Planarity, scattering and normal-to-vertical angle (deg) of each point's neighbourhood (>= 4 points)."""
    tree = cKDTree(points)
    planarity, scattering, tilt = [], [], []
    for neighbours in tree.query_ball_point(points, radius):
        if len(neighbours) < 4:
            continue
        local = points[neighbours] - points[neighbours].mean(axis=0)
        values, vectors = np.linalg.eigh(local.T @ local / len(neighbours))
        l3, l2, l1 = np.maximum(values, 1e-12)
        planarity.append((l2 - l3) / l1)
        scattering.append(l3 / l1)
        tilt.append(np.degrees(np.arccos(min(1.0, abs(vectors[2, 0])))))
    return {"planarity": np.array(planarity), "scattering": np.array(scattering), "tilt_deg": np.array(tilt)}


def merged_cloud_figures(points: np.ndarray, tags: np.ndarray, preset: dict) -> dict:
    """The figures of one merged cloud (model units = metres, target frame)."""
    source, target = points[tags == 1].astype(np.float64), points[tags == 0].astype(np.float64)
    cell = preset["first_cell_m"]
    figures: dict = {}
    fit = preset["fit"].of_parts(source, target)[0]
    figures["fit_near"] = float(fit[:, 0].mean()) if len(fit) else np.nan
    figures["fit_far"] = float(fit[:, 1].mean()) if len(fit) else np.nan
    levels = []
    parts = []
    for part in (source, target):
        level0, inverse = ops.grid_subsample(part, cell)
        figures.setdefault("points_per_cell_0", []).append(np.bincount(inverse))
        parts.append(level0)
    if preset["budget"].active:
        parts = list(apply_budget(parts[0], parts[1], preset["budget"], np.random.default_rng(0)))
    source0, target0 = parts
    figures["points_per_cell_0"] = np.concatenate(figures["points_per_cell_0"])
    if len(source0) and len(target0):
        distances, _ = cKDTree(target0).query(source0, distance_upper_bound=cell)
        figures["overlap_cells"] = float(np.mean(np.isfinite(distances)))
    merged = np.concatenate([source0, target0])
    levels.append(merged)
    for level in range(1, preset["levels"]):
        current_cell = cell * 2 ** level
        subsampled, inverse = ops.grid_subsample(levels[-1], current_cell)
        figures[f"points_per_cell_{level}"] = np.bincount(inverse)
        levels.append(subsampled)
    for level, level_points in enumerate(levels):
        for key, values in _shape(level_points, 2.5 * cell * 2 ** level).items():
            figures[f"{key}_{level}"] = values
    ranges = (np.linalg.norm(target0[:, :2], axis=1) if preset["range_bin_m"] >= 1.0
              else target0[:, 2])  # LiDAR: horizontal range; RGB-D: depth along the camera axis
    bins = np.arange(0.0, ranges.max() + preset["range_bin_m"], preset["range_bin_m"]) if len(ranges) else [0, 1]
    figures["cells_by_range"] = np.histogram(ranges, bins=bins)[0] / preset["range_bin_m"]
    figures["range_bins"] = bins
    return figures


def set_figures(root: str, samples: int, preset: dict, seed: int) -> dict:
    dataset = MergedCloudDataset(root)
    correct = np.flatnonzero(dataset.labels == 1)
    chosen = np.random.default_rng(seed).choice(correct, size=min(samples, len(correct)), replace=False)
    pooled: dict = {}
    for index in chosen:
        sample = dataset[int(index)]
        for key, value in merged_cloud_figures(np.asarray(sample.points), np.asarray(sample.tags), preset).items():
            pooled.setdefault(key, []).append(value)
    inlier_ratios = []
    for sidecar in Path(root).glob("shard_*.json"):
        summary = json.loads(sidecar.read_text())
        if not summary.get("false_loop"):
            inlier_ratios.append(summary.get("inlier_ratio", np.nan))
    pooled["fpfh_inlier_ratio"] = inlier_ratios
    pooled["merged_clouds"] = len(chosen)
    return pooled


def _flat(values) -> np.ndarray:
    arrays = [np.atleast_1d(np.asarray(v, np.float64)) for v in values]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def _cell(values) -> str:
    values = _flat(values)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return "-"
    p10, p50, p90 = np.quantile(values, [0.1, 0.5, 0.9])
    return f"{p50:.3g} ({p10:.3g}-{p90:.3g})"


def _density_profile(values: dict, bins_m: float, upto: int = 12) -> np.ndarray:
    """Mean first-level cells per metre of range, by bin, over a set's clouds (missing bins count as 0)."""
    profile = np.zeros(upto)
    for counts in values["cells_by_range"]:
        counts = np.asarray(counts)[:upto]
        profile[:len(counts)] += counts
    return profile / max(1, len(values["cells_by_range"]))


def report(sets: dict[str, dict], preset: dict) -> str:
    names = list(sets)
    rows = [("merged clouds (correct)", [str(sets[n]["merged_clouds"]) for n in names]),
            ("FPFH inlier ratio of the pairs", [_cell(sets[n]["fpfh_inlier_ratio"]) for n in names]),
            ("fit_near of the source", [_cell(sets[n]["fit_near"]) for n in names]),
            ("fit_far of the source", [_cell(sets[n]["fit_far"]) for n in names]),
            ("source cells with a target cell within one cell", [_cell(sets[n]["overlap_cells"]) for n in names])]
    for level in range(preset["levels"]):
        cell = preset["first_cell_m"] * 2 ** level
        rows.append((f"level {level} ({cell:g} m): points per cell",
                     [_cell(sets[n][f"points_per_cell_{level}"]) for n in names]))
        for key, label in (("planarity", "planarity"), ("scattering", "scattering"),
                           ("tilt_deg", "normal to vertical, deg")):
            rows.append((f"level {level}: {label}", [_cell(sets[n].get(f"{key}_{level}", [])) for n in names]))
    for k in range(8):
        low = k * preset["range_bin_m"]
        rows.append((f"cells per m of range, {low:g}-{low + preset['range_bin_m']:g} m",
                     [f"{_density_profile(sets[n], preset['range_bin_m'])[k]:.1f}" for n in names]))
    lines = ["| figure (median, p10-p90) | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in rows]
    return "\n".join(lines)


def plot(sets: dict[str, dict], preset: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = preset["levels"]
    figure, axes = plt.subplots(2, 3, figsize=(15, 8))
    panels = [("points_per_cell", "points per cell"), ("planarity", "planarity"), ("scattering", "scattering"),
              ("tilt_deg", "normal to vertical (deg)")]
    for axis, (key, label) in zip(axes.flat[:4], panels):
        for offset, (name, values) in enumerate(sets.items()):
            medians = [np.nanmedian(_flat(values.get(f"{key}_{level}", [np.nan]))) for level in range(levels)]
            axis.plot(range(levels), medians, marker="o", label=name)
        axis.set_xlabel("pyramid level")
        axis.set_title(f"{label} (median)")
        axis.legend()
    axis = axes.flat[4]
    for name, values in sets.items():
        profile = _density_profile(values, preset["range_bin_m"])
        axis.plot(np.arange(len(profile)) * preset["range_bin_m"], profile, marker="o", label=name)
    axis.set_xlabel("range from the target's sensor (m)")
    axis.set_title("first-level cells per m of range")
    axis.legend()
    axis = axes.flat[5]
    axis.boxplot([_flat(values["fpfh_inlier_ratio"]) for values in sets.values()], tick_labels=list(sets))
    axis.set_title("FPFH inlier ratio of the pairs")
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", required=True, metavar="NAME=DIR", help="dataset directories by name")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="indoor")
    parser.add_argument("--samples", type=int, default=150, help="correct merged clouds drawn per set")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="folder for pyramid_stats.md and pyramid_stats.png")
    args = parser.parse_args(argv)
    preset = PRESETS[args.preset]
    sets = {}
    for item in args.sets:
        name, _, root = item.partition("=")
        sets[name] = set_figures(root, args.samples, preset, args.seed)
    table = report(sets, preset)
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        temporary = args.out / ".pyramid_stats.md.tmp"
        temporary.write_text(table + "\n")
        os.replace(temporary, args.out / "pyramid_stats.md")
        plot(sets, preset, args.out / "pyramid_stats.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
