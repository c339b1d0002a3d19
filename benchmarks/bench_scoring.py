"""Time to score 100 hypotheses of one 3DMatch-sized pair with the decision model, today's model beside the new one
with and without each speed lever, in the same run.

The pair is redkitchen_1_to_0 of ../shared/data (3DMatch fragments 1 -> 0) voxelised to 5 cm; hypotheses are the
ground truth perturbed (a third small: correct, the rest 5-60 deg / 0.1-1.5 m), seeded. Rows, each scoring every
hypothesis (no early stop) of a pair scorer made afresh (``for_pair``: per-pair work included, and for a model with
the front end's evidence the pair's own FPFH matches, as the node finds them when a caller sends only poses):

* ``--baseline`` (today's shipped model, when given): its own path;
* the model (default: the preset's shipped one) as the node runs it: its cascade (scoring.Cascade) and duplicate
  sharing (selection.SharedScores at the preset's radius);
* the same without the cascade, without duplicate sharing, and with neither (the network on every hypothesis).

Per row: total seconds, per hypothesis, seconds in the neighbour search / in the network / in the evidence, CPU
seconds, hypotheses scored by the network, the ratio to the first row, and the largest score difference to the
network-on-every-hypothesis row (what the levers change).

    python benchmarks/bench_scoring.py [--checkpoint PATH] [--baseline TODAY.pt] [--hypotheses 100]
                                       [--batch-size 16] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import presets
from dpcr_ros.checkpoint import default_model_path
from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.geometry import perturb_transform
from dpcr_ros.kpconv.kpcnn import count_parameters
from dpcr_ros.scoring import load_decision_model
from dpcr_ros.selection import SharedScores

SHARED = Path(os.environ.get("DPCR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def load_pair(name: str = "redkitchen_1_to_0", voxel_m: float = 0.05):
    manifest = json.loads((SHARED / "manifest.json").read_text())
    pair = next(p for p in manifest["pairs"] if p["name"] == name)
    source = voxel_downsample(np.load(SHARED / f"{pair['src']}.npy"), voxel_m)
    target = voxel_downsample(np.load(SHARED / f"{pair['tgt']}.npy"), voxel_m)
    return source, target, np.array(pair["T_src_to_tgt"])


def make_hypotheses(transform_gt: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hypotheses = []
    for k in range(count):
        if k % 3 == 0:
            hypotheses.append(perturb_transform(transform_gt, rng.uniform(0, 5), rng.uniform(0, 0.1), rng))
        else:
            hypotheses.append(perturb_transform(transform_gt, rng.uniform(5, 60), rng.uniform(0.1, 1.5), rng))
    return np.stack(hypotheses)


def timed(scorer, source, target, hypotheses, shared: tuple[float, float] | None) -> dict:
    """One pair scorer made and run on every hypothesis; seconds per stage and what the levers spared."""
    scorer.for_pair(source, target).score(hypotheses[:3 * scorer.batch_size])  # warm-up (allocator, threads)
    cpu_began, began = time.process_time(), time.perf_counter()
    raw = scorer.for_pair(source, target)
    pair_scorer = raw if shared is None else SharedScores(raw, *shared)
    scores = pair_scorer.score(hypotheses)
    total = time.perf_counter() - began
    timings = raw.timings
    spared = getattr(pair_scorer, "duplicates", 0) + getattr(raw, "pruned", 0)
    return {"total_s": total, "neighbours_s": timings["neighbours_s"], "network_s": timings["network_s"],
            "evidence_s": timings.get("evidence_s", 0.0), "cpu_s": time.process_time() - cpu_began,
            "network_scored": len(hypotheses) - spared, "scores": scores}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="the model (default: the indoor preset's shipped one)")
    parser.add_argument("--baseline", help="today's model, timed first: the ratios are to it")
    parser.add_argument("--hypotheses", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    if not (SHARED / "manifest.json").is_file():
        print(f"shared data not found at {SHARED}", file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    load_before = f"{os.getloadavg()[0]:.1f}"
    source, target, transform_gt = load_pair()
    hypotheses = make_hypotheses(transform_gt, args.hypotheses)
    path = args.checkpoint or str(default_model_path("indoor"))
    config = presets.verifier_config("indoor")
    radius = (config.duplicate_re_deg, config.duplicate_te_m)

    def model(with_cascade: bool = True):
        scorer = load_decision_model(path, args.device, args.batch_size)
        if not with_cascade:
            scorer.cascade = None
        return scorer

    network = model().model.config.network
    print(f"pair redkitchen_1_to_0 at 5 cm: source {len(source)} / target {len(target)} points; "
          f"{args.hypotheses} hypotheses, batch {args.batch_size}, {args.threads} torch threads, device {args.device}")
    print(f"model: {path}; first cell {network.first_cell_m} m, widths {list(network.widths)}, "
          f"{count_parameters(model().model) / 1e6:.2f} M params; cascade: "
          f"{'yes' if model().cascade is not None else 'none'}; duplicate radius {radius[0]} deg / {radius[1]} m")
    rows = {}
    if args.baseline:
        rows[f"today ({Path(args.baseline).name})"] = timed(load_decision_model(args.baseline, args.device,
                                                                                args.batch_size),
                                                            source, target, hypotheses, None)
    rows["as the node runs it: cascade + duplicates shared"] = timed(model(), source, target, hypotheses, radius)
    rows["without the cascade"] = timed(model(False), source, target, hypotheses, radius)
    rows["without duplicate sharing"] = timed(model(), source, target, hypotheses, None)
    rows["network on every hypothesis"] = timed(model(False), source, target, hypotheses, None)
    reference = rows["network on every hypothesis"]["scores"]
    first = next(iter(rows.values()))["total_s"]
    print(f"\nload average before / after: {load_before} / {os.getloadavg()[0]:.1f}\n")
    print("| path | total s | per hypothesis ms | neighbours s | network s | evidence s | CPU s | scored by the "
          "network | ratio to the first row | largest score change |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, row in rows.items():
        change = float("nan") if name.startswith("today") else float(np.max(np.abs(row["scores"] - reference)))
        print(f"| {name} | {row['total_s']:.2f} | {1000 * row['total_s'] / len(hypotheses):.1f} | "
              f"{row['neighbours_s']:.2f} | {row['network_s']:.2f} | {row['evidence_s']:.2f} | {row['cpu_s']:.2f} | "
              f"{row['network_scored']} | {row['total_s'] / first:.2f} | {change:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
