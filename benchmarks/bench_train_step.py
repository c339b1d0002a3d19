"""Seconds per training step of the decision model for several network sizes, on one dataset, in one run: the
measured step budget the network's size is chosen by.

Each size trains ``--steps`` steps (after ``--warm-up`` steps not timed) exactly as ``train`` does: the training
split's merged clouds prepared in one DataLoader worker (subsampling, neighbours, point budget, fit features),
batch ``--batch-size``, AdamW, on ``--threads`` torch threads. It prints a table: parameters, seconds per step,
merged clouds per second, and how many epochs of the dataset fit in ``--hours``.

    python benchmarks/bench_train_step.py --data ds_real_outdoor ds_sim_outdoor --config config/train_outdoor.yaml \
        --widths 32,64,128,256 48,96,192,384 64,128,256,512 --steps 40 --hours 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from dpcr_ros.data.shards import MergedCloudDataset
from dpcr_ros.kpconv.kpcnn import collate, count_parameters
from dpcr_ros.model import DecisionModel, class_targets
from dpcr_ros.train import PreparedDataset, load_config, model_config_of, split_indices, worker_context


def time_size(dataset, train_indices, config, widths: list[int], steps: int, warm_up: int) -> dict:
    model_settings = {**config.model, "widths": widths, "head_width": widths[-1]}
    model_config = model_config_of(model_settings, dataset, train_indices, config)
    torch.manual_seed(0)
    model = DecisionModel(model_config)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    prepared = PreparedDataset(dataset, model_config, config, training=True)
    rng = np.random.default_rng(0)
    order = rng.permutation(train_indices)[:(steps + warm_up) * config.batch_size]
    batches = [order[s:s + config.batch_size].tolist() for s in range(0, len(order), config.batch_size)]
    loader = torch.utils.data.DataLoader(prepared, batch_sampler=batches, collate_fn=collate,
                                         num_workers=config.num_workers,
                                         multiprocessing_context=worker_context(config.num_workers))
    model.train()
    started = None
    for step, batch in enumerate(loader):
        if step == warm_up:
            started = time.perf_counter()
        logits = model(batch)
        loss = torch.nn.functional.cross_entropy(logits, class_targets(batch.labels))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    seconds = (time.perf_counter() - started) / steps
    return {"widths": widths, "parameters": count_parameters(model), "caps": list(model_config.network.neighbour_caps), "s_per_step": seconds,
            "clouds_per_s": config.batch_size / seconds}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--config", default=None, help="training config (default: config/train_default.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--widths", nargs="+", default=["32,64,128,256", "48,96,192,384", "64,128,256,512"])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--warm-up", type=int, default=5)
    parser.add_argument("--hours", type=float, default=3.0, help="the training budget the table is read against")
    args = parser.parse_args(argv)
    from dpcr_ros.train import DEFAULT_CONFIG

    config = load_config(args.config or DEFAULT_CONFIG, [f"data={args.data}"] + list(args.set))
    torch.set_num_threads(config.threads)
    dataset = MergedCloudDataset([str(d) for d in args.data])
    train_indices, _ = split_indices(dataset, config.validation_fraction, config.seed)
    rows = [time_size(dataset, train_indices, config, [int(w) for w in widths.split(",")], args.steps, args.warm_up)
            for widths in args.widths]
    print(f"{len(train_indices):,} training merged clouds, batch {config.batch_size}, {config.threads} threads, "
          f"{config.num_workers} data worker(s); {args.steps} timed steps per size")
    print("| widths | parameters | s / step | merged clouds / s | epochs in {:g} h |".format(args.hours))
    print("|---|---|---|---|---|")
    for row in rows:
        epochs = args.hours * 3600 * row["clouds_per_s"] / len(train_indices)
        print(f"| {'/'.join(map(str, row['widths']))} | {row['parameters']:,} | {row['s_per_step']:.2f} | "
              f"{row['clouds_per_s']:.1f} | {epochs:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
