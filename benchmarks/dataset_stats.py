"""How close is the simulation to real 3DMatch? Statistics of simulated and real pairs side by side; not a test.

    python benchmarks/dataset_stats.py [--sim DIR [DIR ...] | --simulate-scenes 4] [--real ../shared/data]
        [--real-pairs real_val/manifest.json] [--max-pairs 40] [--min-overlap 0.1]

For each set of pairs (one column each): points per fragment at 5 cm, the surface noise (median distance of a source
point at 1 cm to the target under the ground truth, over the points within 5 cm of it: the thickness a fused
fragment's surface or a raw frame's depth noise gives), the overlap distribution, the FPFH inlier-ratio distribution
(share of correspondences within 10 cm under the ground truth) and SC2's Top-1 / Top-10 / Top-100 RR (RE < 15 deg,
TE < 30 cm), split into 3DMatch-like pairs (overlap >= 0.3) and 3DLoMatch-like pairs (0.1 - 0.3). Reference
figures: real redkitchen 1 -> 0 has ~5100 points per fragment at 5 cm and an inlier ratio of ~0.22 at 80 %
overlap; the paper's 3DLoMatch FPFH pairs mostly have inlier ratios under 5 %.

``--sim`` reads benchmarks written by ``simulate`` (3DMatch layout; several: a column each); ``--simulate-scenes N``
simulates N indoor scenes into a temporary folder first. The real set is the RGB-D pairs of ../shared/data (only 3
pairs: a sanity anchor, not a distribution), split into fused fragments and single frames; ``--real-pairs`` adds
columns of other real pair manifests (e.g. the low-overlap crops of dpcr_ros.data.sources.real_validation).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpcr_ros.clouds import voxel_downsample  # noqa: E402
from dpcr_ros.data.registration import ConcatenatedPairs, PairList, RegistrationPair  # noqa: E402
from dpcr_ros.data.sources.shared import SharedSamples  # noqa: E402
from dpcr_ros.data.sources.threedmatch import three_d_match_scenes  # noqa: E402
from dpcr_ros.data.overlap import overlap_ratio  # noqa: E402
from dpcr_ros.errors import DegenerateCorrespondencesError  # noqa: E402
from dpcr_ros.features import FeatureConfig, find_correspondences  # noqa: E402
from dpcr_ros.geometry import transform_errors, transform_points  # noqa: E402
from dpcr_ros.sc2 import SC2Config, generate_hypotheses  # noqa: E402

VOXEL_M = 0.05


def pair_statistics(pair: RegistrationPair, rng: np.random.Generator) -> dict:
    """Points at 5 cm, overlap, FPFH inlier ratio and SC2 Top-m success of one pair."""
    import torch

    torch.set_num_threads(1)
    source, target = voxel_downsample(pair.source, VOXEL_M), voxel_downsample(pair.target, VOXEL_M)
    overlap = pair.overlap if np.isfinite(pair.overlap) else overlap_ratio(pair.source, pair.target,
                                                                           pair.transform_gt, 0.05)
    origin = [None if v is None else np.asarray(v.pose)[:3, 3] for v in (pair.source_viewpoint,
                                                                          pair.target_viewpoint)]
    started = time.perf_counter()
    try:
        correspondences = find_correspondences(source, target, FeatureConfig.indoor(), rng, *origin)
        residuals = np.linalg.norm(transform_points(pair.transform_gt, correspondences.source_points)
                                   - correspondences.target_points, axis=1)
        hypotheses = generate_hypotheses(correspondences, SC2Config.indoor()).hypotheses
        inlier_ratio = float(np.mean(residuals < 0.10))
    except DegenerateCorrespondencesError:
        hypotheses, inlier_ratio = np.zeros((0, 4, 4)), 0.0
    if len(hypotheses):
        re_deg, te_m = transform_errors(hypotheses, pair.transform_gt)
        correct = (re_deg < 15.0) & (te_m < 0.30)
    else:
        correct = np.zeros(0, bool)
    return {"name": pair.name, "points": [len(source), len(target)], "overlap": float(overlap),
            "surface_noise_m": _surface_noise(pair),
            "inlier_ratio": inlier_ratio, "top1": bool(correct[:1].any()), "top10": bool(correct[:10].any()),
            "top100": bool(correct[:100].any()), "hypotheses": len(hypotheses), "seconds": time.perf_counter() - started}


def _surface_noise(pair: RegistrationPair) -> float:
    """Median distance (m) of the source's 1 cm points to the target's under the ground truth, over those within
    5 cm (the overlap): how thick a surface seen by both clouds is."""
    from scipy.spatial import cKDTree

    source = transform_points(pair.transform_gt, voxel_downsample(pair.source, 0.01))
    distances, _ = cKDTree(voxel_downsample(pair.target, 0.01)).query(source, distance_upper_bound=0.05)
    near = distances[np.isfinite(distances)]
    return float(np.median(near)) if len(near) else float("nan")


def collect(loader, max_pairs: int, seed: int, label: str, min_overlap: float = 0.1) -> list[dict]:
    """Statistics of up to ``max_pairs`` pairs with overlap >= ``min_overlap``, drawn evenly over the overlap
    range."""
    candidates = [k for k, e in enumerate(loader.entries) if not e.overlap < min_overlap]
    if len(candidates) > max_pairs:  # spread over the overlap range rather than taking the first scenes only
        order = sorted(candidates, key=lambda k: loader.entries[k].overlap)
        candidates = [order[int(i)] for i in np.linspace(0, len(order) - 1, max_pairs)]
    rows = []
    rng = np.random.default_rng(seed)
    for number, k in enumerate(candidates, start=1):
        rows.append(pair_statistics(loader[k], rng))
        print(f"  {label} {number}/{len(candidates)} {rows[-1]['name']}: overlap {rows[-1]['overlap']:.2f} "
              f"inliers {rows[-1]['inlier_ratio']:.3f} ({rows[-1]['seconds']:.1f} s)", file=sys.stderr)
    return rows


def _quantiles(values, digits: int = 3) -> str:
    if len(values) == 0:
        return "-"
    q = np.quantile(values, [0.1, 0.5, 0.9])
    return " / ".join(f"{v:.0f}" if digits == 0 else f"{v:.{digits}f}" for v in q)


def describe(rows: list[dict]) -> dict[str, str]:
    """Table cells of one set of pairs."""
    points = [p for row in rows for p in row["points"]]
    overlaps = np.array([row["overlap"] for row in rows])
    cells = {"pairs": str(len(rows)), "points per fragment at 5 cm (p10 / p50 / p90)": _quantiles(points, 0),
             "surface noise, mm (p10 / p50 / p90)": _quantiles(1000 * np.array([r["surface_noise_m"] for r in rows]),
                                                              1),
             "overlap (p10 / p50 / p90)": _quantiles(overlaps)}
    for low, high in ((0.05, 0.1), (0.1, 0.3), (0.3, 0.5), (0.5, 0.8), (0.8, 1.01)):
        cells[f"  share of pairs with overlap {low:.2f} - {min(high, 1.0):.2f}"] = \
            f"{np.mean((overlaps >= low) & (overlaps < high)):.0%}" if len(rows) else "-"
    for band, short, (low, high) in (("3DMatch-like (overlap >= 0.3)", "3DMatch-like", (0.3, 1.01)),
                                     ("3DLoMatch-like (overlap 0.1 - 0.3)", "3DLoMatch-like", (0.1, 0.3)),
                                     ("very low overlap (0.05 - 0.1)", "0.05 - 0.1", (0.05, 0.1))):
        selected = [row for row in rows if low <= row["overlap"] < high]
        ratios = np.array([row["inlier_ratio"] for row in selected])
        cells[f"{band}: pairs"] = str(len(selected))
        cells[f"  {short} FPFH inlier ratio (p10 / p50 / p90)"] = _quantiles(ratios)
        cells[f"  {short} share with inlier ratio < 5 %"] = f"{np.mean(ratios < 0.05):.0%}" if selected else "-"
        for m in (1, 10, 100):
            cells[f"  {short} SC2 Top-{m} RR"] = \
                f"{np.mean([row[f'top{m}'] for row in selected]):.0%}" if selected else "-"
    return cells


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim", type=Path, nargs="+", help="simulated benchmarks (simulate --out DIR), a column each")
    parser.add_argument("--simulate-scenes", type=int, default=3, help="else simulate this many scenes first")
    parser.add_argument("--fragments-per-scene", type=int, default=16)
    parser.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--real-pairs", type=Path, nargs="*", default=[],
                        help="more real pair manifests (shared/data layout), a column each")
    parser.add_argument("--min-overlap", type=float, default=0.1, help="pairs below this overlap are left out")
    parser.add_argument("--max-pairs", type=int, default=40, help="simulated pairs measured at most")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    sim_roots = args.sim
    if sim_roots is None:
        from dpcr_ros.cli import simulate

        sim_roots = [Path(tempfile.mkdtemp(prefix="dpcr_sim_"))]
        simulate.main(["--scenes", str(args.simulate_scenes), "--fragments-per-scene",
                       str(args.fragments_per_scene), "--seed", str(args.seed), "--out", str(sim_roots[0])])
    columns = {}
    for sim_root in sim_roots:
        simulated = ConcatenatedPairs(three_d_match_scenes(sim_root))
        columns[f"sim {sim_root.name}"] = describe(collect(simulated, args.max_pairs, args.seed, sim_root.name,
                                                           args.min_overlap))
    if (args.real / "manifest.json").is_file():
        for label, group in (("real fragments", "3dmatch_redkitchen"), ("real frames", "3dmatch_rgbd")):
            real = SharedSamples(args.real, groups=(group,))
            columns[label] = describe(collect(real, 10, args.seed, label, args.min_overlap))
    else:
        print(f"no real scans at {args.real}: simulated columns only", file=sys.stderr)
    for manifest in args.real_pairs:
        from dpcr_ros.evaluate.pairs import load_pair_list

        real = PairList([pair for pair in load_pair_list(manifest, args.min_overlap)])
        label = manifest.parent.name
        columns[f"real {label}"] = describe(collect(real, args.max_pairs, args.seed, label, args.min_overlap))
    keys = list(next(iter(columns.values())).keys())
    width = max(len(k) for k in keys) + 2
    print(f"{'':<{width}}" + "".join(f"{name:>24}" for name in columns))
    for key in keys:
        print(f"{key:<{width}}" + "".join(f"{column.get(key, '-'):>24}" for column in columns.values()))
    print(f"(simulated: {', '.join(map(str, sim_roots))}; RR criterion RE < 15 deg, TE < 30 cm; inliers: "
          "residual < 10 cm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
