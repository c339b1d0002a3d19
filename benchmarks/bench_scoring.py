"""Time to score 100 hypotheses of one 3DMatch-sized pair with the decision model: the node's path, the per-pair
reuse path and the naive path, in the same run.

The pair is redkitchen_1_to_0 of ../shared/data (3DMatch fragments 1 -> 0) voxelised to 5 cm; hypotheses are the
ground truth perturbed (a third small: correct, the rest 5-60 deg / 0.1-1.5 m), seeded. Paths:

* default (scoring.MergedPairScorer, what the node and `register` use): the merged cloud of each hypothesis prepared as
  training prepares it (each part subsampled on its own grid in the target frame); the target's pyramid once per
  pair, a batch's neighbours searched at once (kpcnn.collate_merged);
* reuse   (scoring.DecisionPairScorer): each cloud's subsampling, own neighbour lists and indices once per pair; per
  hypothesis only the moved source and the cross-cloud neighbours; the source grid lies in the source frame;
* naive: per hypothesis merge the moved source with the target, subsample both parts and search all neighbours
  (kpcnn.prepare_tagged), then collate, as a training sample is prepared.

All three feed the same network in batches. Default and naive give the same inputs (their scores agree to float
rounding); the reuse path's source grid differs, so its scores differ slightly (reported as the mean |difference|).

    python benchmarks/bench_scoring.py [--checkpoint PATH] [--hypotheses 100] [--batch-size 16] [--threads 2]
                                       [--paper] [--device cpu] [--skip-naive]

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
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, cloud_pyramid, collate, collate_merged, count_parameters, \
    prepare_tagged
from dpcr_ros.checkpoint import default_model_path, load_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.scoring import DecisionScorer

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

    def timed(reuse_per_pair: bool):
        scorer = DecisionScorer(model, device=args.device, batch_size=args.batch_size, reuse_per_pair=reuse_per_pair)
        # warm-up (allocator, thread pool): the first two or three batches of a process run measurably slower
        scorer.for_pair(source, target).score(hypotheses[:3 * args.batch_size])
        cpu_began, began = time.process_time(), time.perf_counter()
        pair_scorer = scorer.for_pair(source, target)
        per_pair_s = time.perf_counter() - began
        began = time.perf_counter()
        scores = pair_scorer.score(hypotheses)
        total_s = per_pair_s + time.perf_counter() - began
        timings = pair_scorer.timings
        return (per_pair_s + timings["neighbours_s"], timings["network_s"], total_s,
                time.process_time() - cpu_began, per_pair_s), scores

    rows, all_scores = {}, {}
    rows["default (node: training-path inputs, batched search)"], all_scores["default"] = timed(False)
    rows["reuse (per-pair own lists, cross lists per hypothesis)"], all_scores["reuse"] = timed(True)
    sizes = [len(level) for level in collate_merged([[cloud_pyramid(
        (source @ transform_gt[:3, :3].T + transform_gt[:3, 3]) * model.config.scale, network),
        cloud_pyramid(target * model.config.scale, network)]], [1, 0], network).points]
    if not args.skip_naive:
        cpu_began = time.process_time()
        naive_prepare_s = naive_network_s = 0.0
        naive_scores = []
        for start in range(0, len(hypotheses), args.batch_size):
            began = time.perf_counter()
            prepared = []
            for transform in hypotheses[start:start + args.batch_size]:
                points, tags = merge_clouds(source @ transform[:3, :3].T + transform[:3, 3], target)
                prepared.append(prepare_tagged(np.asarray(points, np.float64) * model.config.scale, tags, network))
            batch = collate(prepared).to(args.device)
            searched = time.perf_counter()
            naive_scores.append(model.scores(batch).cpu().numpy())
            naive_prepare_s += searched - began
            naive_network_s += time.perf_counter() - searched
        all_scores["naive"] = np.concatenate(naive_scores)
        rows["naive (merge, subsample, search per hypothesis)"] = (
            naive_prepare_s, naive_network_s, naive_prepare_s + naive_network_s, time.process_time() - cpu_began, 0.0)

    count = len(hypotheses)
    print(f"\nmerged-cloud points per level (ground truth): {sizes}\n")
    print(f"load average before / after: {load_before} / {os.getloadavg()[0]:.1f} (the machine is shared: wall "
          "times grow with it; CPU seconds much less)\n")
    print("| path | total s | per hypothesis ms | neighbour search + subsampling s (share) | network s (share) | "
          "CPU s (all threads) |")
    print("|---|---|---|---|---|---|")
    for name, (search, net, total, cpu_s, _) in rows.items():
        print(f"| {name} | {total:.2f} | {1000 * total / count:.1f} | {search:.2f} ({100 * search / total:.0f} %) "
              f"| {net:.2f} ({100 * net / total:.0f} %) | {cpu_s:.2f} |")
    (default_name, default), *others = rows.items()
    print()
    for name, other in others:
        print(f"{name.split(' ')[0]} / default: total {other[2] / default[2]:.2f}x, neighbour search "
              f"{other[0] / default[0]:.2f}x, network {other[1] / default[1]:.2f}x")
    for name in ("reuse", "naive"):
        if name in all_scores:
            difference = np.abs(all_scores[name] - all_scores["default"]).mean()
            print(f"mean |score {name} - score default| = {difference:.4f}")
    print(f"per-pair precomputation: default {1000 * default[4]:.0f} ms, reuse "
          f"{1000 * rows['reuse (per-pair own lists, cross lists per hypothesis)'][4]:.0f} ms (included in the totals)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
