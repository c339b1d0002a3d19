"""How often the sight-view constraint rejects ground truth, correct and wrong hypotheses (svc.py's figures).

    python benchmarks/bench_svc.py                      # real scans + simulated + ray-cast pairs, with SC2
    python benchmarks/bench_svc.py --no-sc2 --sim-seeds 1 # quick: perturbations of the ground truth only

Pairs: the real scans of ../shared/data (3DMatch single Kinect frames with exact pinhole viewpoints, 3DMatch fused
fragments 1 -> 0 with a pinhole at the origin, a KITTI-format LiDAR pair with a spherical viewpoint; the bunny has
no usable sensor model and is skipped), fragment pairs of dpcr_ros.data.simulator (indoor RGB-D fragments fused
from a moving camera, outdoor LiDAR scans; overlaps 0.6 / 0.3 / 0.1) and single ray-cast depth frames of
dpcr_ros/data/simulator/box_views.py. Hypotheses per pair: the ground truth; "small" perturbations that are still correct by the
criterion (indoor RE 0-5 deg / TE 0-10 cm, outdoor RE 0-2 deg / TE 0-30 cm); "gross" wrong perturbations (RE 20-90
deg, TE 0.5-2 m); and SC2's own hypotheses (FPFH + SC2-PCR presets), labelled correct / wrong by the criterion
(indoor 15 deg / 30 cm, outdoor 5 deg / 60 cm). SC2 hypotheses are cached under --cache (atomic writes), so a rerun
only recomputes the SVC figures.

"top-100 lost" counts the pairs that had a correct hypothesis among SC2's first 100 but none among the first 100 SVC
keeps (Algorithm 1's ceiling, ALGORITHMS.md section 6, lowered by SVC).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

from dpcr_ros import presets  # noqa: E402
from dpcr_ros.clouds import voxel_downsample  # noqa: E402
from dpcr_ros.geometry import perturb_transform  # noqa: E402
from dpcr_ros.metrics import RegistrationCriterion  # noqa: E402
from dpcr_ros.svc import SightViewConstraint, SVCConfig, Viewpoint  # noqa: E402

# "Precise" correct hypotheses: what SC2's refined hypotheses near the ground truth typically are.
PRECISE = {"indoor": RegistrationCriterion(3.0, 0.10), "outdoor": RegistrationCriterion(1.0, 0.30)}
SHARED = Path(os.environ.get("DPCR_SHARED_DATA", ROOT.parent / "shared" / "data"))


@dataclass
class Pair:
    group: str
    name: str
    kind: str  # indoor / outdoor
    source: np.ndarray  # voxelised
    target: np.ndarray
    source_viewpoint: Viewpoint
    target_viewpoint: Viewpoint
    transform_gt: np.ndarray


def voxel_of(kind: str) -> float:
    return 0.05 if kind == "indoor" else 0.30


def real_pairs() -> list[Pair]:
    if not (SHARED / "manifest.json").is_file():
        print(f"(no real scans at {SHARED})")
        return []
    manifest = json.loads((SHARED / "manifest.json").read_text())
    pairs = []
    for entry in manifest["pairs"]:
        if entry["name"].startswith("bunny"):
            continue
        kind = "outdoor" if entry["name"].startswith("kitti") else "indoor"
        source, target = (voxel_downsample(np.load(SHARED / manifest["clouds"][entry[key]]["file"]), voxel_of(kind))
                          for key in ("src", "tgt"))
        viewpoint = Viewpoint.spherical() if kind == "outdoor" else Viewpoint.pinhole()
        group = {"redkitchen_1_to_0": "real 3DMatch fragments"}.get(entry["name"], "real " + kind +
                                                                    (" frames" if kind == "indoor" else " scans"))
        pairs.append(Pair(group, entry["name"], kind, source, target, viewpoint, viewpoint,
                          np.array(entry["T_src_to_tgt"], dtype=np.float64)))
    return pairs


def simulated_pairs(seeds: int) -> list[Pair]:
    from dpcr_ros.data.simulator import make_sample_pairs

    pairs = []
    for kind in ("indoor", "outdoor"):
        for seed in range(seeds):
            for sample in make_sample_pairs(seed, overlaps=(0.6, 0.3, 0.1), kind=kind):
                pairs.append(Pair(f"sim {kind} " + ("fragments" if kind == "indoor" else "scans"),
                                  f"{sample.name} (ov {sample.overlap:.2f})", kind,
                                  voxel_downsample(sample.source, voxel_of(kind)),
                                  voxel_downsample(sample.target, voxel_of(kind)),
                                  sample.source_viewpoint, sample.target_viewpoint, sample.transform_gt))
    return pairs


def rendered_pairs(count: int) -> list[Pair]:
    from dpcr_ros.data.simulator.box_views import indoor_frame_pair

    pairs = []
    for seed in range(count):
        rendered = indoor_frame_pair(seed=100 + seed)
        pairs.append(Pair("ray-cast indoor frames", f"frames_{seed}", "indoor", voxel_downsample(rendered.source, 0.05),
                          voxel_downsample(rendered.target, 0.05), Viewpoint.pinhole(), Viewpoint.pinhole(),
                          rendered.transform_gt))
    return pairs


def sc2_hypotheses(pair: Pair, cache: Path) -> np.ndarray:
    """SC2's hypotheses (K, 4, 4) for the pair, in SC2's order; cached as npz."""
    from dpcr_ros.features import FeatureConfig, find_correspondences
    from dpcr_ros.sc2 import SC2Config, generate_hypotheses

    # The key hashes the clouds and the ground truth: a changed simulator must not reuse stale hypotheses.
    digest = hashlib.sha1(b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes()
                                   for a in (pair.source, pair.target, pair.transform_gt))).hexdigest()[:16]
    path = cache / f"{pair.name.split(' ')[0]}_{digest}.npz"
    if path.is_file():
        with np.load(path) as stored:
            return stored["hypotheses"]
    features = FeatureConfig.indoor() if pair.kind == "indoor" else FeatureConfig.outdoor()
    sc2 = SC2Config.indoor() if pair.kind == "indoor" else SC2Config.outdoor()
    correspondences = find_correspondences(pair.source, pair.target, features,
                                           source_viewpoint_origin=pair.source_viewpoint.pose[:3, 3],
                                           target_viewpoint_origin=pair.target_viewpoint.pose[:3, 3])
    hypotheses = generate_hypotheses(correspondences, sc2).hypotheses
    cache.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp.npz")
    np.savez(temporary, hypotheses=hypotheses)
    os.replace(temporary, path)
    return hypotheses


def perturbations(transform_gt: np.ndarray, kind: str, rng: np.random.Generator, count: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(small correct perturbations, gross wrong perturbations), ``count`` each."""
    small_re, small_te = (5.0, 0.10) if kind == "indoor" else (2.0, 0.30)
    small = [perturb_transform(transform_gt, rng.uniform(0, small_re), rng.uniform(0, small_te), rng)
             for _ in range(count)]
    gross = [perturb_transform(transform_gt, rng.uniform(20, 90), rng.uniform(0.5, 2.0), rng) for _ in range(count)]
    return np.stack(small), np.stack(gross)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sim-seeds", type=int, default=3, help="simulated scenes per kind (3 pairs each)")
    parser.add_argument("--rendered", type=int, default=6, help="ray-cast single-frame pairs")
    parser.add_argument("--perturbations", type=int, default=50, help="perturbed hypotheses of each sort per pair")
    parser.add_argument("--no-sc2", action="store_true", help="skip SC2's hypotheses (fast)")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/dpcr_bench_svc"), help="SC2 hypothesis cache")
    parser.add_argument("--margins-indoor", type=float, nargs="+", default=[0.05, 0.10, 0.20])
    parser.add_argument("--margins-outdoor", type=float, nargs="+", default=[0.30, 0.60, 1.00])
    parser.add_argument("--per-range-indoor", type=float, nargs="+", default=[None],
                        help="margin_per_range values to sweep (default: the preset's)")
    parser.add_argument("--per-range-outdoor", type=float, nargs="+", default=[None])
    parser.add_argument("--rhos", type=float, nargs="+", default=[0.05, 0.10, 0.20])
    parser.add_argument("--summary", action="store_true", help="print only the 'all <kind>' rows")
    args = parser.parse_args()

    pairs = real_pairs() + simulated_pairs(args.sim_seeds) + rendered_pairs(args.rendered)
    rng = np.random.default_rng(0)
    sets = []  # per pair: dict of hypothesis stacks
    for pair in tqdm(pairs, desc="hypotheses", unit="pair"):
        small, gross = perturbations(pair.transform_gt, pair.kind, rng, args.perturbations)
        entry = {"gt": pair.transform_gt[None], "small": small, "gross": gross}
        if not args.no_sc2:
            hypotheses = sc2_hypotheses(pair, args.cache)
            criterion = presets.criterion(pair.kind)
            entry["sc2"] = hypotheses
            entry["sc2_correct"] = criterion.labels(hypotheses, pair.transform_gt)
            entry["sc2_precise"] = PRECISE[pair.kind].labels(hypotheses, pair.transform_gt)
        sets.append(entry)

    for kind in ("indoor", "outdoor"):
        chosen = [i for i, pair in enumerate(pairs) if pair.kind == kind]
        if not chosen:
            continue
        default = SVCConfig.indoor() if kind == "indoor" else SVCConfig.outdoor()
        margins = args.margins_indoor if kind == "indoor" else args.margins_outdoor
        per_ranges = args.per_range_indoor if kind == "indoor" else args.per_range_outdoor
        criterion = presets.criterion(kind)
        print(f"\n## {kind}: rejection rates of SVC (mirror on, {default.pinhole_bin_px} px pinhole bins, "
              f"{Viewpoint.spherical().azimuth_resolution_deg:g} deg spherical bins, neighbourhood "
              f"{default.neighbourhood_bins}); correct: {criterion.describe()}; precise: "
              f"{PRECISE[kind].describe()}")
        print("\n| margin m | per range | rho | group | pairs | GT rejected | max GT ratio | small correct | "
              "gross wrong | SC2 correct | SC2 precise | SC2 wrong | top-100 lost | SVC s/pair |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        grid = [(margin, default.margin_per_range if per_range is None else per_range)
                for margin in margins for per_range in per_ranges]
        for margin, per_range in grid:
            config = replace(default, margin_m=margin, margin_per_range=per_range)
            ratios, seconds = [], []
            for i in chosen:
                pair = pairs[i]
                started = time.perf_counter()
                svc = SightViewConstraint(pair.source, pair.target, pair.source_viewpoint, pair.target_viewpoint,
                                          config)
                ratios.append({key: svc.violation_ratios(value) for key, value in sets[i].items()
                               if key in ("gt", "small", "gross", "sc2")})
                seconds.append(time.perf_counter() - started)
            for rho in args.rhos:
                groups = [] if args.summary else sorted({pairs[i].group for i in chosen})
                for group in groups + ["all " + kind]:
                    members = [j for j, i in enumerate(chosen) if group.startswith("all") or pairs[i].group == group]
                    is_default = (margin, per_range, rho) == (default.margin_m, default.margin_per_range,
                                                              default.max_violation_ratio)
                    print(_row(margin, per_range, rho, group, members, [ratios[j] for j in members],
                               [sets[chosen[j]] for j in members], [seconds[j] for j in members], is_default))
    print("\n(*) = the SVCConfig preset. Rates are rejected / total over all hypotheses of that sort in the group.")


def _row(margin, per_range, rho, group, members, ratios, sets, seconds, is_default) -> str:
    def rate(key, select=None):
        rejected = total = 0
        for ratio, entry in zip(ratios, sets):
            if key not in ratio:
                return "-"
            chosen = ratio[key] if select is None else ratio[key][select(entry)]
            rejected += int((chosen > rho).sum())
            total += chosen.size
        return f"{rejected}/{total}" if key == "gt" else (f"{100.0 * rejected / total:.1f} %" if total else "-")

    lost, had = 0, 0
    for ratio, entry in zip(ratios, sets):
        if "sc2" not in ratio:
            break
        correct = entry["sc2_correct"]
        if correct[:100].any():
            had += 1
            kept = np.flatnonzero(ratio["sc2"] <= rho)[:100]
            lost += int(not correct[kept].any())
    top = f"{lost}/{had}" if "sc2" in ratios[0] else "-"
    mark = " (*)" if is_default else ""
    worst_gt = max(float(ratio["gt"][0]) for ratio in ratios)
    return (f"| {margin:g}{mark} | {per_range:g} | {rho:g} | {group} | {len(members)} | {rate('gt')} | "
            f"{worst_gt:.3f} | {rate('small')} | {rate('gross')} | {rate('sc2', lambda e: e['sc2_correct'])} | "
            f"{rate('sc2', lambda e: e['sc2_precise'])} | {rate('sc2', lambda e: ~e['sc2_correct'])} | {top} | "
            f"{np.mean(seconds):.3f} |")


if __name__ == "__main__":
    main()
