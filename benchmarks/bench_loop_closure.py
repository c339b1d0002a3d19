"""The LiDAR loop-closure budget: seconds per candidate pair for the outdoor decision model, 100
hypotheses in, against the LiDAR SLAM stacks' own checks in the same run.

Per pair, SC2's hypotheses (outdoor front end, computed before timing: the front end is not the verifier's cost)
topped up to 100 with perturbations of the ground truth, then, timed:

* ``algorithm 1``: pipeline.Verifier with the given hypotheses, SVC on (spherical viewpoints) and Algorithm 1's
  early stop (score > 0.6), refinement off: what verifier_node spends per candidate pair;
* ``all 100 scored``: the same with the early stop off (score_threshold inf): every hypothesis SVC keeps is scored;
* ``lio_sam gate`` / ``kiss_slam gate``: one ICP + the stack's check from the first hypothesis (what each stack
  spends per candidate);
* ``indoor model``, optionally (``--indoor-model``): the shipped indoor model, all 100 scored, for the ratio.

Pairs: ``--pairs`` (a pairs folder evaluate reads, e.g. real_lidar_validation's, whose false loops count too) or,
by default, ``--simulated`` N simulated HDL-64E pairs of an unseen outdoor scene at overlaps 0.2-0.8.

    python benchmarks/bench_loop_closure.py [--checkpoint dpcr_ros/weights/decision_kpcnn_outdoor.pt]
        [--pairs real_lidar_val] [--simulated 6] [--threads 2] [--indoor-model]

Prints a table of p50 / p95 / max seconds per pair for each path and the ratios to the stacks' gates.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np
import torch

from dpcr_ros import presets
from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.geometry import perturb_transform
from dpcr_ros.checkpoint import default_model_path
from dpcr_ros.scoring import load_decision_model
from dpcr_ros.pipeline import Verifier, VerifierConfig, fpfh_sc2_hypotheses
from dpcr_ros.scorers.stack_gates import KissSlamOverlapScorer, LioSamFitnessScorer

HYPOTHESES = 100


def simulated_pairs(count: int, seed: int) -> list:
    from dpcr_ros.data import simulator
    from dpcr_ros.data.registration import RegistrationPair

    scene = simulator.make_outdoor_scene(seed)
    rng = np.random.default_rng([seed, 1])
    pairs = []
    for k, overlap in enumerate(np.linspace(0.2, 0.8, count)):
        pair = simulator.make_pair_with_overlap(scene, float(overlap), rng, reverse=bool(k % 2))
        pairs.append(RegistrationPair(f"sim_outdoor_{seed}_{k}", pair.source.points, pair.target.points,
                                      pair.transform_gt, pair.overlap, pair.source.viewpoint(),
                                      pair.target.viewpoint()))
    return pairs


def candidate_hypotheses(pair, config: VerifierConfig, rng: np.random.Generator) -> np.ndarray:
    """SC2's hypotheses of the pair (first 100), topped up with perturbed ground truth (5-40 deg / 0.5-10 m)."""
    source = voxel_downsample(pair.source, config.features.voxel_m)
    target = voxel_downsample(pair.target, config.features.voxel_m)
    _, generated = fpfh_sc2_hypotheses(source, target, config.features, config.sc2)
    hypotheses = list(generated.hypotheses[:HYPOTHESES])
    while len(hypotheses) < HYPOTHESES:
        hypotheses.append(perturb_transform(pair.transform_gt, rng.uniform(5, 40), rng.uniform(0.5, 10), rng))
    return np.stack(hypotheses)


def _time(call) -> float:
    began = time.perf_counter()
    call()
    return time.perf_counter() - began


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=None, help="default: the shipped outdoor model")
    parser.add_argument("--pairs", default=None, help="pairs folder (evaluate.pairs.load_pair_list); default: simulated")
    parser.add_argument("--simulated", type=int, default=6, help="simulated pairs without --pairs (default 6)")
    parser.add_argument("--seed", type=int, default=4242, help="scene seed of the simulated pairs")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--indoor-model", action="store_true", help="also time the shipped indoor model")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from dpcr_ros.evaluate.pairs import load_pair_list

    pairs = load_pair_list(args.pairs) if args.pairs else simulated_pairs(args.simulated, args.seed)
    config = presets.verifier_config("outdoor", refinement={"enabled": False})
    checkpoint = args.checkpoint or str(default_model_path("outdoor"))
    scorer = load_decision_model(checkpoint)
    scorer.warm_up()
    indoor = load_decision_model(default_model_path("indoor")) if args.indoor_model else None
    if indoor is not None:
        indoor.warm_up()
    rng = np.random.default_rng(0)
    rows = {name: [] for name in ("algorithm 1", "all 100 scored", "lio_sam gate", "kiss_slam gate")
            + (("indoor model, all 100 scored",) if indoor else ())}
    scored_counts = []
    print(f"{len(pairs)} pairs, {HYPOTHESES} hypotheses each, model {checkpoint}, {args.threads} threads",
          file=sys.stderr)
    for pair in pairs:
        hypotheses = candidate_hypotheses(pair, config, rng)
        views = (pair.source_viewpoint, pair.target_viewpoint)
        verdict = None

        def algorithm1():
            nonlocal verdict
            verdict = Verifier(config, scorer).verify(pair.source, pair.target, hypotheses, *views)

        rows["algorithm 1"].append(_time(algorithm1))
        scored_counts.append(verdict.counts["scored"])
        every = dataclasses.replace(config, score_threshold=float("inf"))
        rows["all 100 scored"].append(_time(lambda: Verifier(every, scorer).verify(pair.source, pair.target,
                                                                                   hypotheses, *views)))
        source = voxel_downsample(pair.source, config.features.voxel_m)
        target = voxel_downsample(pair.target, config.features.voxel_m)
        for name, gate in (("lio_sam gate", LioSamFitnessScorer()), ("kiss_slam gate", KissSlamOverlapScorer())):
            rows[name].append(_time(lambda gate=gate: gate.for_pair(source, target).score(hypotheses[:1])))
        if indoor is not None:
            rows["indoor model, all 100 scored"].append(_time(lambda: Verifier(every, indoor).verify(
                pair.source, pair.target, hypotheses, *views)))
    print(f"\n| path ({len(pairs)} pairs) | p50 s | p95 s | max s | p50 / lio_sam gate | p50 / kiss_slam gate |")
    print("|---|---|---|---|---|---|")
    lio, kiss = np.median(rows["lio_sam gate"]), np.median(rows["kiss_slam gate"])
    for name, seconds in rows.items():
        seconds = np.asarray(seconds)
        p50 = np.median(seconds)
        print(f"| {name} | {p50:.2f} | {np.percentile(seconds, 95):.2f} | {seconds.max():.2f} | {p50 / lio:.1f}x | "
              f"{p50 / kiss:.1f}x |")
    print(f"\nAlgorithm 1 scored {np.median(scored_counts):.0f} hypotheses per pair (median; "
          f"{min(scored_counts)}-{max(scored_counts)}) before stopping or running out.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
