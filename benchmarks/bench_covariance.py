"""The stamped verdict's covariance on data: how its standard deviations compare with the published transform's
actual error (covariance.verdict_covariance, the mapping in docs/ROS_INTERFACE.md).

    python benchmarks/bench_covariance.py [--shared ../shared/data] [--hypotheses 20] [--no-refine]

Pairs: the bundled sample bag's (simulated, with their SC2 hypotheses) and, when ../shared/data is there, its real
indoor pairs (redkitchen fragments and frames) with hypotheses made by perturbing the ground truth (2-30 deg,
2-60 cm). Per pair, the shipped decision model's verdict (SVC off, the node's defaults) and: score, accepted, the
covariance's translation / rotation standard deviation, the actual TE / RE, and TE / sigma_t. Not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _pairs(shared: Path | None, count: int):
    from dpcr_ros.ros.bag_tools import read_pairs
    from dpcr_ros.ros.conversions import hypotheses_from_pose_array
    from dpcr_ros.ros.demo import default_sample_bag
    from dpcr_ros.ros.pointcloud2 import cloud_from_msg

    for k, pair in enumerate(read_pairs(default_sample_bag())):
        yield (f"sample {k} (sim)", cloud_from_msg(pair.source), cloud_from_msg(pair.target),
               hypotheses_from_pose_array(pair.hypotheses).hypotheses, pair.transform_gt)
    if shared is None or not (shared / "manifest.json").is_file():
        return
    from dpcr_ros.geometry import perturb_transform

    manifest = json.loads((shared / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    for entry in manifest["pairs"]:
        if not entry["name"].startswith("redkitchen"):
            continue
        clouds = [np.load(shared / manifest["clouds"][entry[side]]["file"]) for side in ("src", "tgt")]
        transform_gt = np.asarray(entry["T_src_to_tgt"], dtype=np.float64)
        hypotheses = np.stack([perturb_transform(transform_gt, rng.uniform(2, 30), rng.uniform(0.02, 0.6), rng)
                               for _ in range(count)])
        yield f"{entry['name']} (real)", clouds[0], clouds[1], hypotheses, transform_gt


def main(argv: list[str] | None = None) -> int:

    from dpcr_ros import presets
    from dpcr_ros.covariance import verdict_covariance
    from dpcr_ros.geometry import transform_errors
    from dpcr_ros.scoring import load_decision_model
    from dpcr_ros.pipeline import Verifier

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--hypotheses", type=int, default=20, help="perturbed hypotheses per real pair")
    parser.add_argument("--no-refine", action="store_true")
    args = parser.parse_args(argv)
    config = presets.verifier_config("indoor", refinement={"enabled": not args.no_refine})
    verifier = Verifier(config, load_decision_model())
    voxel = config.features.voxel_m
    print("| pair | score | accepted | refined | sigma_t cm | sigma_r deg | TE cm | RE deg | TE / sigma_t |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, source, target, hypotheses, transform_gt in _pairs(args.shared, args.hypotheses):
        verdict = verifier.verify(source, target, hypotheses)
        if verdict.transform is None:
            print(f"| {name} | - | False | - | - | - | - | - | - |")
            continue
        covariance, _ = verdict_covariance(verdict, source, target, voxel)
        sigma_t, sigma_r = np.sqrt(covariance[0, 0]), np.degrees(np.sqrt(covariance[3, 3]))
        re_deg, te_m = transform_errors(verdict.transform, transform_gt)
        refined = verdict.refinement is not None and verdict.refinement.published
        print(f"| {name} | {verdict.score:.3f} | {verdict.accepted} | {refined} | {100 * sigma_t:.1f} | "
              f"{sigma_r:.2f} | {100 * te_m:.1f} | {re_deg:.2f} | {te_m / sigma_t:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
