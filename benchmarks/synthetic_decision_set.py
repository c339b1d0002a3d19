"""Write a small synthetic Decision PCR dataset (shards of dpcr_ros.data.shards) for sanity-training the model.

Scenes are procedural rooms: floor, walls and a few boxes, sampled as two partial noisy views. Correct merged clouds
use the ground truth perturbed by < 3 deg / 5 cm; wrong ones 15-60 deg and / or 0.3-2 m, as the issue asks.
Not the shipped training data (that is data/builder.py's job): a quick check that `train` learns.

    python benchmarks/synthetic_decision_set.py OUT_DIR [--pairs 60] [--per-pair 8] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.shards import MergedCloud, write_manifest, write_shard
from dpcr_ros.geometry import make_transform, perturb_transform, random_rotation, transform_errors


def room(rng: np.random.Generator, density: int = 400) -> np.ndarray:
    """Points on a random box room (floor + 3 walls) with 2-4 boxes on the floor; metres."""
    size = rng.uniform([3.0, 3.0, 2.2], [5.0, 5.0, 2.8])
    surfaces = []

    def plane(origin, u, v, count):
        a, b = rng.uniform(0, 1, (2, count))
        surfaces.append(origin + a[:, None] * u + b[:, None] * v)

    area = lambda u, v: np.linalg.norm(np.cross(u, v))  # noqa: E731
    x, y, z = np.diag(size)
    for origin, u, v in ((np.zeros(3), x, y), (np.zeros(3), x, z), (np.zeros(3), y, z), (y, x, z)):
        plane(origin, u, v, int(density * area(u, v)))
    for _ in range(rng.integers(2, 5)):
        corner = rng.uniform([0.3, 0.3, 0.0], [size[0] - 1.0, size[1] - 1.0, 0.0])
        extent = rng.uniform([0.3, 0.3, 0.3], [0.9, 0.9, 1.2])
        ex, ey, ez = np.diag(extent)
        for origin, u, v in ((corner + ez, ex, ey), (corner, ex, ez), (corner + ey, ex, ez), (corner, ey, ez),
                             (corner + ex, ey, ez)):
            plane(origin, u, v, int(density * area(u, v)))
    return np.concatenate(surfaces)


def partial_view(points: np.ndarray, rng: np.random.Generator, view_radius_m=(1.1, 1.5)) -> np.ndarray:
    """Points within a random vertical cylinder of the room (radius in ``view_radius_m``), plus noise: a partial scan."""
    centre = points[rng.integers(len(points))]
    keep = np.linalg.norm(points[:, :2] - centre[:2], axis=1) < rng.uniform(view_radius_m[0], view_radius_m[1])
    return points[keep] + rng.normal(0.0, 0.004, size=(keep.sum(), 3))


def make_dataset(out: Path, pairs: int, per_pair: int, seed: int, voxel_m: float = 0.05) -> None:
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    samples, shards = [], []
    for pair_id in range(pairs):
        scene = room(rng)
        target = voxel_downsample(partial_view(scene, rng), voxel_m)
        source_in_target = voxel_downsample(partial_view(scene, rng), voxel_m)
        transform_gt = make_transform(random_rotation(rng), rng.normal(0, 1.0, 3))
        source = (source_in_target - transform_gt[:3, 3]) @ transform_gt[:3, :3]
        for k in range(per_pair):
            if k < per_pair // 3:
                hypothesis = perturb_transform(transform_gt, rng.uniform(0, 3), rng.uniform(0, 0.05), rng)
            else:
                hypothesis = perturb_transform(transform_gt, rng.uniform(15, 60) * rng.integers(0, 2),
                                               rng.uniform(0.3, 2.0), rng)
            re_deg, te_m = transform_errors(hypothesis, transform_gt)
            label = int(re_deg < 15 and te_m < 0.3)
            moved = source @ hypothesis[:3, :3].T + hypothesis[:3, 3]
            points = np.concatenate([moved, target]).astype(np.float32)
            tags = np.concatenate([np.ones(len(moved), np.uint8), np.zeros(len(target), np.uint8)])
            samples.append(MergedCloud(points, tags, label, kind=0 if label else 1, re_deg=float(re_deg),
                                       te_m=float(te_m), pair_id=pair_id))
        if len(samples) >= 64 or pair_id == pairs - 1:
            name = f"shard_{len(shards):05d}.npz"
            write_shard(out / name, samples)
            shards.append(name)
            samples = []
    write_manifest(out, {"voxel_m": voxel_m, "shards": shards, "source": "benchmarks/synthetic_decision_set.py",
                         "seed": seed, "pairs": [{"name": f"synthetic_room_{i}"} for i in range(pairs)]})


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--pairs", type=int, default=60)
    parser.add_argument("--per-pair", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    make_dataset(args.out, args.pairs, args.per_pair, args.seed)
