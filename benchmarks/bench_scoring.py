"""Time to score 100 hypotheses of one 3DMatch-sized pair with the decision model: fast per-pair path vs naive path.

The pair is redkitchen_1_to_0 of ../shared/data (3DMatch fragments 1 -> 0) voxelised to 5 cm; hypotheses are the
ground truth perturbed (a third small: correct, the rest 5-60 deg / 0.1-1.5 m), seeded. Paths, in the same run:

* fast  (model.DecisionPairScorer): each cloud's subsampling, own neighbour lists and KD-trees once per pair; per
  hypothesis only the moved source and the cross-cloud neighbours;
* naive: per hypothesis merge the moved source with the target, subsample (each part on its own grid, in the target
  frame) and search all neighbours on the merged cloud (kpcnn.prepare_tagged), as training does.

Both feed the same network in batches. The fast path's inputs are identical to building each merged cloud with the
source subsampled in its own frame (test_model.py checks it); the naive path subsamples the moved source on the
target's grid, so its scores differ slightly (reported as the mean |difference|).

    python benchmarks/bench_scoring.py [--checkpoint PATH] [--hypotheses 100] [--batch-size 16] [--threads 2]
                                       [--paper] [--device cpu]

Without a checkpoint (or when the shipped model is absent) it times a randomly initialised model of the default
training config (config/train_default.yaml), neighbour caps calibrated on the ground-truth merged cloud.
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

from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.geometry import perturb_transform
from dpcr_ros.kpconv import ops
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, collate, count_parameters, prepare_tagged
from dpcr_ros.model import DecisionModel, DecisionModelConfig, DecisionScorer, default_model_path, load_checkpoint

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


def build_model(args, source, target, transform_gt) -> tuple[DecisionModel, str]:
    path = Path(args.checkpoint) if args.checkpoint else default_model_path()
    if path.is_file():
        model, _ = load_checkpoint(path, args.device)
        return model, f"checkpoint {path}"
    if args.paper:
        network = KPCNNConfig.paper()
    else:
        from dpcr_ros.train import DEFAULT_CONFIG, load_config

        settings = load_config(DEFAULT_CONFIG, []).model
        network = KPCNNConfig.from_dict({k: v for k, v in settings.items() if k != "scale"}
                                        | {"neighbour_caps": [40] * len(settings["widths"])})
    # calibrate the caps on the ground-truth merged cloud, as train.py does on training samples (90th percentile)
    generous = KPCNNConfig.from_dict({**network.to_dict(), "neighbour_caps": [256] * network.num_levels})
    points, tags = merge_clouds(source @ transform_gt[:3, :3].T + transform_gt[:3, 3], target)
    prepared = prepare_tagged(points, tags, generous)
    caps = [ops.calibrate_cap((lists != ops.MISSING).sum(1), 90.0) for lists in prepared.neighbours]
    network = KPCNNConfig.from_dict({**network.to_dict(), "neighbour_caps": caps})
    torch.manual_seed(0)
    return DecisionModel(DecisionModelConfig(network=network)).to(args.device).eval(), \
        "randomly initialised (no shipped model yet)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint")
    parser.add_argument("--hypotheses", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--paper", action="store_true", help="time the paper's network (5 cm, 64 -> 1024)")
    parser.add_argument("--skip-naive", action="store_true")
    args = parser.parse_args()
    if not (SHARED / "manifest.json").is_file():
        print(f"shared data not found at {SHARED}", file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    load_before = f"{os.getloadavg()[0]:.1f}"
    source, target, transform_gt = load_pair()
    hypotheses = make_hypotheses(transform_gt, args.hypotheses)
    model, origin = build_model(args, source, target, transform_gt)
    network = model.config.network
    print(f"pair redkitchen_1_to_0 at 5 cm: source {len(source)} / target {len(target)} points; "
          f"{args.hypotheses} hypotheses, batch {args.batch_size}, {args.threads} torch threads, device {args.device}")
    print(f"model: {origin}; first cell {network.first_cell_m} m, widths {list(network.widths)}, head "
          f"{network.head_width}, caps {list(network.neighbour_caps)}, {count_parameters(model) / 1e6:.2f} M params")
    scorer = DecisionScorer(model, device=args.device, batch_size=args.batch_size,
                           reuse_per_pair=True)  # the "fast" row times the per-pair reuse path

    # warm-up (allocator, thread pool)
    scorer.for_pair(source, target).score(hypotheses[:2])

    cpu_began = time.process_time()
    began = time.perf_counter()
    pair_scorer = scorer.for_pair(source, target)
    per_pair_s = time.perf_counter() - began
    began = time.perf_counter()
    fast_scores = pair_scorer.score(hypotheses)
    fast_total_s = per_pair_s + time.perf_counter() - began
    cpu = [time.process_time() - cpu_began]
    timings = pair_scorer.timings
    sizes = pair_scorer.prepare(transform_gt).sizes

    rows = [("fast (per-pair reuse)", fast_total_s, per_pair_s + timings["neighbours_s"], timings["network_s"])]
    if not args.skip_naive:
        cpu_began = time.process_time()
        naive_prepare_s = naive_network_s = 0.0
        naive_scores = []
        for start in range(0, len(hypotheses), args.batch_size):
            began = time.perf_counter()
            prepared = []
            for transform in hypotheses[start:start + args.batch_size]:
                moved = source * model.config.scale @ transform[:3, :3].T + transform[:3, 3] * model.config.scale
                points, tags = merge_clouds(moved, target * model.config.scale)
                prepared.append(prepare_tagged(points, tags, network))
            batch = collate(prepared).to(args.device)
            searched = time.perf_counter()
            naive_scores.append(model.scores(batch).cpu().numpy())
            naive_prepare_s += searched - began
            naive_network_s += time.perf_counter() - searched
        naive_scores = np.concatenate(naive_scores)
        cpu.append(time.process_time() - cpu_began)
        rows.append(("naive (merge, subsample, search)", naive_prepare_s + naive_network_s, naive_prepare_s,
                     naive_network_s))

    count = len(hypotheses)
    print(f"\nmerged-cloud points per level (ground truth): {sizes}\n")
    print(f"load average before / after: {load_before} / {os.getloadavg()[0]:.1f} (the machine is shared: wall "
          "times grow with it; CPU seconds much less)\n")
    print("| path | total s | per hypothesis ms | neighbour search + subsampling s (share) | network s (share) | "
          "CPU s (all threads) |")
    print("|---|---|---|---|---|---|")
    for (name, total, search, net), cpu_s in zip(rows, cpu):
        print(f"| {name} | {total:.2f} | {1000 * total / count:.1f} | {search:.2f} ({100 * search / total:.0f} %) "
              f"| {net:.2f} ({100 * net / total:.0f} %) | {cpu_s:.2f} |")
    if len(rows) == 2:
        print(f"\nnaive / fast: total {rows[1][1] / rows[0][1]:.2f}x, neighbour search {rows[1][2] / rows[0][2]:.2f}x")
        print(f"mean |score fast - score naive| = {np.abs(fast_scores - naive_scores).mean():.4f} (the naive path "
              "subsamples the moved source on the target's grid; the fast path on its own)")
    print(f"per-pair precomputation {per_pair_s * 1000:.0f} ms (included in the fast total)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
