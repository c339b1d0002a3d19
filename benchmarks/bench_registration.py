"""Registration benchmark: FPFH + SC2-PCR (dpcr_ros) against open3d's RANSAC on the same features / correspondences.

    python benchmarks/bench_registration.py                  # real pairs of ../shared/data + simulated pairs
    python benchmarks/bench_registration.py --pairs real     # only the real scans
    python benchmarks/bench_registration.py --markdown out.md

Per pair and in total, as markdown tables: seconds per stage (voxel grid, FPFH, matching, SC2), SC2's hypothesis
count and how many are correct, RE / TE of SC2's first hypothesis, then open3d's
``registration_ransac_based_on_feature_matching`` on the same FPFH features and
``registration_ransac_based_on_correspondence`` on the same correspondences, and RR for all three. Correct: RE < 15
deg and TE < 30 cm indoors; RE < 5 deg and TE < 60 cm on LiDAR pairs (ALGORITHMS.md section 1).

SC2 runs twice: as configured (the preset: refinement of the best 100, near-duplicates merged) and "raw" (no
refinement, no merging), which is the list the public SC2-PCR implementation ranks; the raw counts are the ones to
compare with the reference table of ../shared/data/README.md, which this script prints beside ours.
Timings depend on the machine's load: run it on an otherwise idle machine for numbers worth quoting; SC2's process
CPU seconds (all threads) are printed beside its wall time because they depend less on other processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.features import Correspondences, FeatureConfig, compute_fpfh, match_features
from dpcr_ros.geometry import transform_errors, transform_points
from dpcr_ros.sc2 import SC2Config, generate_hypotheses

SHARED_DATA = Path(os.environ.get("DPCR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
CRITERIA = {"indoor": (15.0, 0.30), "outdoor": (5.0, 0.60)}  # (RE deg, TE m)


@dataclass
class BenchPair:
    name: str
    kind: str  # "indoor" or "outdoor": presets and criterion
    source: np.ndarray
    target: np.ndarray
    transform_gt: np.ndarray
    overlap: float | None = None


@dataclass
class MethodResult:
    re_deg: float
    te_m: float
    seconds: float
    correct: bool


@dataclass
class PairResult:
    pair: BenchPair
    points: tuple[int, int]
    correspondences: int
    inlier_ratio: float
    seconds: dict[str, float]  # wall clock per stage
    cpu_seconds: dict[str, float]  # process CPU time per stage (all threads): less sensitive to other load
    hypotheses: int
    correct_hypotheses: int
    first_correct_rank: int | None
    raw_hypotheses: int | None
    raw_correct: int | None
    raw_seconds: float | None
    sc2: MethodResult
    ransac_features: MethodResult
    ransac_correspondences: MethodResult
    extra: dict = field(default_factory=dict)


def real_pairs(data: Path) -> list[BenchPair]:
    """The manifest pairs of ../shared/data with a 3DMatch or KITTI-like scale (the bunny is millimetre-scale)."""
    manifest = json.loads((data / "manifest.json").read_text())
    files = {name: entry["file"] for name, entry in manifest["clouds"].items()}
    pairs = []
    for entry in manifest["pairs"]:
        if "bunny" in entry["name"]:
            continue
        kind = "outdoor" if "kitti" in entry["name"] else "indoor"
        pairs.append(BenchPair(entry["name"], kind, np.load(data / files[entry["src"]]).astype(np.float64),
                               np.load(data / files[entry["tgt"]]).astype(np.float64),
                               np.asarray(entry["T_src_to_tgt"], dtype=np.float64),
                               (entry.get("overlap_gt") or {}).get("5cm" if kind == "indoor" else "30cm")))
    return pairs


def generated_pairs(seed: int) -> list[BenchPair]:
    """Simulated RGB-D fragment pairs (3DMatch-like and 3DLoMatch-like overlaps) and LiDAR scan pairs."""
    from dpcr_ros.data.simulator import make_sample_pairs

    pairs = []
    for kind, overlaps in (("indoor", (0.7, 0.35, 0.15)), ("outdoor", (0.7, 0.4))):
        for pair in make_sample_pairs(seed, overlaps=overlaps, kind=kind):
            pairs.append(BenchPair(pair.name, kind, pair.source, pair.target, pair.transform_gt, pair.overlap))
    return pairs


def _judge(transform: np.ndarray, pair: BenchPair) -> tuple[float, float, bool]:
    re_deg, te_m = transform_errors(transform, pair.transform_gt)
    max_re, max_te = CRITERIA[pair.kind]
    return float(re_deg), float(te_m), bool(re_deg < max_re and te_m < max_te)


def _open3d_cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _ransac(source, target, source_features, target_features, pairs, threshold_m, iterations, confidence):
    """open3d RANSAC on the same features, then on the same correspondences: (transform, seconds) each."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    source_cloud, target_cloud = _open3d_cloud(source), _open3d_cloud(target)
    checkers = [registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                registration.CorrespondenceCheckerBasedOnDistance(threshold_m)]
    criteria = registration.RANSACConvergenceCriteria(iterations, confidence)
    estimation = registration.TransformationEstimationPointToPoint(False)

    def feature(values):
        wrapped = registration.Feature()
        wrapped.data = np.ascontiguousarray(values.T, dtype=np.float64)
        return wrapped

    o3d.utility.random.seed(0)
    started = time.perf_counter()
    by_features = registration.registration_ransac_based_on_feature_matching(
        source_cloud, target_cloud, feature(source_features), feature(target_features), False, threshold_m,
        estimation, 3, checkers, criteria)
    features_s = time.perf_counter() - started
    o3d.utility.random.seed(0)
    started = time.perf_counter()
    by_correspondences = registration.registration_ransac_based_on_correspondence(
        source_cloud, target_cloud, o3d.utility.Vector2iVector(pairs.astype(np.int32)), threshold_m, estimation, 3,
        checkers, criteria)
    correspondences_s = time.perf_counter() - started
    return ((np.asarray(by_features.transformation), features_s),
            (np.asarray(by_correspondences.transformation), correspondences_s))


@contextmanager
def _timed(stage: str, seconds: dict, cpu_seconds: dict):
    wall, cpu = time.perf_counter(), time.process_time()
    yield
    seconds[stage] = time.perf_counter() - wall
    cpu_seconds[stage] = time.process_time() - cpu


def run_pair(pair: BenchPair, args: argparse.Namespace) -> PairResult:
    features_config = FeatureConfig.outdoor() if pair.kind == "outdoor" else FeatureConfig.indoor()
    sc2_config = SC2Config.outdoor() if pair.kind == "outdoor" else SC2Config.indoor()
    seconds, cpu_seconds = {}, {}
    with _timed("voxel", seconds, cpu_seconds):
        source = voxel_downsample(pair.source, features_config.voxel_m)
        target = voxel_downsample(pair.target, features_config.voxel_m)
    with _timed("fpfh", seconds, cpu_seconds):
        source_features = compute_fpfh(source, features_config)
        target_features = compute_fpfh(target, features_config)
    with _timed("matching", seconds, cpu_seconds):
        pairs = match_features(source_features, target_features, features_config.max_correspondences,
                               np.random.default_rng(args.seed))
    correspondences = Correspondences(source[pairs[:, 0]], target[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
    residuals = np.linalg.norm(transform_points(pair.transform_gt, correspondences.source_points)
                               - correspondences.target_points, axis=1)
    inlier_ratio = float(np.mean(residuals < sc2_config.inlier_threshold))

    with _timed("sc2", seconds, cpu_seconds):
        hypotheses = generate_hypotheses(correspondences, sc2_config, args.device)
    re_all, te_all = transform_errors(hypotheses.hypotheses, pair.transform_gt)
    max_re, max_te = CRITERIA[pair.kind]
    correct = (re_all < max_re) & (te_all < max_te)
    raw_count = raw_correct = raw_seconds = None
    if not args.skip_raw:
        raw_config = dataclasses.replace(sc2_config, refine=False, merge_duplicates=False)
        started = time.perf_counter()
        raw = generate_hypotheses(correspondences, raw_config, args.device)
        raw_seconds = time.perf_counter() - started
        re_raw, te_raw = transform_errors(raw.hypotheses, pair.transform_gt)
        raw_count, raw_correct = len(raw), int(np.sum((re_raw < max_re) & (te_raw < max_te)))

    (features_transform, features_s), (correspondence_transform, correspondence_s) = _ransac(
        source, target, source_features, target_features, pairs, sc2_config.inlier_threshold,
        args.ransac_iterations, args.ransac_confidence)
    return PairResult(
        pair=pair, points=(len(source), len(target)), correspondences=len(correspondences),
        inlier_ratio=inlier_ratio, seconds=seconds, cpu_seconds=cpu_seconds, hypotheses=len(hypotheses),
        correct_hypotheses=int(correct.sum()),
        first_correct_rank=int(np.argmax(correct)) if correct.any() else None,
        raw_hypotheses=raw_count, raw_correct=raw_correct, raw_seconds=raw_seconds,
        sc2=MethodResult(*_judge(hypotheses.hypotheses[0], pair)[:2], seconds["sc2"],
                         _judge(hypotheses.hypotheses[0], pair)[2]),
        ransac_features=MethodResult(*_judge(features_transform, pair)[:2], features_s,
                                     _judge(features_transform, pair)[2]),
        ransac_correspondences=MethodResult(*_judge(correspondence_transform, pair)[:2], correspondence_s,
                                            _judge(correspondence_transform, pair)[2]),
    )


def _method(result: MethodResult) -> str:
    return f"{result.re_deg:.2f} / {result.te_m * 100:.1f} / {result.seconds:.2f} {'ok' if result.correct else 'FAIL'}"


def pair_table(results: list[PairResult]) -> str:
    lines = [
        "| pair | kind | overlap | pts src / tgt | corr | inlier ratio | voxel s | FPFH s | match s | SC2 s (cpu s) | "
        "SC2 hyps (correct) | raw SC2 hyps (correct) / s | first correct rank | SC2 RE / TE cm / s | "
        "RANSAC-feat RE / TE cm / s | RANSAC-corr RE / TE cm / s |",
        "|" + "---|" * 16,
    ]
    for r in results:
        raw = "-" if r.raw_hypotheses is None else f"{r.raw_hypotheses} ({r.raw_correct}) / {r.raw_seconds:.2f}"
        overlap = "-" if r.pair.overlap is None else f"{r.pair.overlap:.2f}"
        lines.append(
            f"| {r.pair.name} | {r.pair.kind} | {overlap} | {r.points[0]} / {r.points[1]} | {r.correspondences} | "
            f"{r.inlier_ratio:.3f} | {r.seconds['voxel']:.2f} | {r.seconds['fpfh']:.2f} | "
            f"{r.seconds['matching']:.2f} | {r.seconds['sc2']:.2f} ({r.cpu_seconds['sc2']:.2f}) | "
            f"{r.hypotheses} ({r.correct_hypotheses}) | "
            f"{raw} | {'-' if r.first_correct_rank is None else r.first_correct_rank} | {_method(r.sc2)} | "
            f"{_method(r.ransac_features)} | {_method(r.ransac_correspondences)} |")
    return "\n".join(lines)


def total_table(results: list[PairResult]) -> str:
    lines = ["| group | pairs | RR SC2 | RR RANSAC-feat | RR RANSAC-corr | mean s: FPFH / match / SC2 (SC2 cpu s) | "
             "mean s: RANSAC-feat / RANSAC-corr | mean RE / TE cm of successes (SC2) |", "|" + "---|" * 8]
    groups = {"real": [r for r in results if not r.pair.name.startswith("sim_")],
              "generated": [r for r in results if r.pair.name.startswith("sim_")], "all": results}
    for group, members in groups.items():
        if not members:
            continue
        rr = {key: np.mean([getattr(r, key).correct for r in members]) * 100
              for key in ("sc2", "ransac_features", "ransac_correspondences")}
        successes = [r.sc2 for r in members if r.sc2.correct]
        mean_errors = (f"{np.mean([s.re_deg for s in successes]):.2f} / "
                       f"{np.mean([s.te_m for s in successes]) * 100:.1f}") if successes else "-"
        lines.append(
            f"| {group} | {len(members)} | {rr['sc2']:.1f} % | {rr['ransac_features']:.1f} % | "
            f"{rr['ransac_correspondences']:.1f} % | "
            f"{np.mean([r.seconds['fpfh'] for r in members]):.2f} / "
            f"{np.mean([r.seconds['matching'] for r in members]):.2f} / "
            f"{np.mean([r.seconds['sc2'] for r in members]):.2f} "
            f"({np.mean([r.cpu_seconds['sc2'] for r in members]):.2f}) | "
            f"{np.mean([r.ransac_features.seconds for r in members]):.2f} / "
            f"{np.mean([r.ransac_correspondences.seconds for r in members]):.2f} | {mean_errors} |")
    return "\n".join(lines)


def reference_rows(readme: Path) -> dict[str, list[str]]:
    """The reference table of ../shared/data/README.md, row cells by pair name (empty when absent)."""
    if not readme.is_file():
        return {}
    rows = {}
    for line in readme.read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) >= 8 and re.fullmatch(r"[a-z_0-9]+", cells[0]) and re.match(r"\d+ \(\d+\)", cells[4]):
            rows[cells[0]] = cells
    return rows


def reference_table(results: list[PairResult], readme: Path) -> str:
    reference = reference_rows(readme)
    if not reference:
        return "(no reference table found in ../shared/data/README.md)"
    lines = ["| pair | pts (ref / ours) | corr (ref / ours) | inlier ratio (ref / ours) | "
             "SC2 hyps (correct): ref / ours raw / ours | SC2 RE / TE cm / s: ref / ours |", "|" + "---|" * 6]
    for r in results:
        if r.pair.name not in reference:
            continue
        ref = reference[r.pair.name]
        raw = "-" if r.raw_hypotheses is None else f"{r.raw_hypotheses} ({r.raw_correct})"
        lines.append(
            f"| {r.pair.name} | {ref[1]} / {r.points[0]} / {r.points[1]} | {ref[2]} / {r.correspondences} | "
            f"{ref[3]} / {r.inlier_ratio:.3f} | {ref[4]} / {raw} / {r.hypotheses} ({r.correct_hypotheses}) | "
            f"{ref[5]} / {r.sc2.re_deg:.2f} / {r.sc2.te_m * 100:.1f} / {r.sc2.seconds:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", choices=("all", "real", "generated"), default="all")
    parser.add_argument("--data", type=Path, default=SHARED_DATA, help="folder with manifest.json")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed and correspondence-cap draw")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-raw", action="store_true", help="do not run the raw (unrefined, unmerged) SC2")
    parser.add_argument("--ransac-iterations", type=int, default=1_000_000)
    parser.add_argument("--ransac-confidence", type=float, default=0.999)
    parser.add_argument("--markdown", type=Path, default=None, help="also write the tables to this file")
    args = parser.parse_args(argv)

    from tqdm import tqdm

    pairs: list[BenchPair] = []
    if args.pairs in ("all", "real"):
        if (args.data / "manifest.json").is_file():
            pairs += real_pairs(args.data)
        else:
            print(f"no real scans at {args.data}: skipping them", file=sys.stderr)
    if args.pairs in ("all", "generated"):
        pairs += generated_pairs(args.seed)
    results = [run_pair(pair, args) for pair in tqdm(pairs, desc="pairs", file=sys.stderr)]

    import torch

    header = (f"Registration benchmark ({len(results)} pairs; torch {torch.__version__}, {torch.get_num_threads()} "
              f"threads, device {args.device}). Correct: RE < 15 deg, TE < 30 cm indoors; RE < 5 deg, TE < 60 cm "
              f"LiDAR. Cells 'RE / TE cm / s'. RANSAC: open3d, {args.ransac_iterations} iterations, confidence "
              f"{args.ransac_confidence}, distance = SC2 inlier threshold.")
    text = "\n\n".join([header, "### Per pair", pair_table(results), "### Totals", total_table(results),
                        "### Against the reference table of ../shared/data/README.md",
                        reference_table(results, args.data / "README.md")])
    print(text)
    if args.markdown is not None:
        temporary = args.markdown.with_name(f".{args.markdown.name}.tmp")
        temporary.write_text(text + "\n")
        os.replace(temporary, args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
