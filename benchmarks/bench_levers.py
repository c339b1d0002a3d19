"""Where a verdict's time goes and what each speed lever takes off it: per pair, the node's library path
(pipeline.Verifier on given hypotheses, no viewpoints: Algorithm 1 with its early stop at the model's accept
threshold, the FPFH matches found for a model that takes the evidence) under each configuration, in one run.

    python benchmarks/bench_levers.py --preset outdoor --pairs real_outdoor/held_out --cache cache/outdoor_real_held_out \
        --old dpcr_ros/weights/decision_kpcnn_outdoor.pt --new runs/outdoor_v3/calibrated.pt --max-pairs 40

Configurations (rows): ``today`` (the old model, every hypothesis scored by its network), the new model plain
(no lever), with duplicate sharing (selection.SharedScores, radius a tenth of the criterion), with its cascade
(scoring.Cascade), with both (the node's default), and the default at other thread counts and batch sizes. Per
row: median and 95th percentile of the seconds per pair, each as a ratio to ``today``'s in the same run,
hypotheses scored by the network per pair, and the pairs whose decision (accepted or not, and the selection right
or wrong by the preset's criterion) differs from the plain new model's (a near-duplicate of the same pose selected
instead is the same decision). The hypotheses are SC2's first ``--max-kept`` of each pair, from decision_sets.py's
cache when given (else made here). Prints markdown; writes ``bench_levers.json`` with ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decision_sets import front_end  # noqa: E402

from dpcr_ros import files, presets  # noqa: E402
from dpcr_ros.evaluate.pairs import load_pair_list  # noqa: E402
from dpcr_ros.pipeline import Verifier, VerifierConfig  # noqa: E402
from dpcr_ros.scoring import load_decision_model  # noqa: E402


def configurations(old, new, base: VerifierConfig) -> list[tuple[str, object, VerifierConfig, int, int]]:
    """(name, scorer, config, threads, batch size) of every row."""
    plain = dataclasses.replace(base, duplicate_re_deg=0.0, duplicate_te_m=0.0)
    without_cascade = load_decision_model(new.metadata["path"])
    without_cascade.cascade = None
    rows = [("today (old model)", old, presets.with_thresholds(plain, old), 2, 16),
            ("new, no lever", without_cascade, presets.with_thresholds(plain, new), 2, 16),
            ("new + duplicates shared", without_cascade, presets.with_thresholds(base, new), 2, 16)]
    if new.cascade is not None:
        rows += [("new + cascade", new, presets.with_thresholds(plain, new), 2, 16),
                 ("new + both (default)", new, presets.with_thresholds(base, new), 2, 16),
                 ("new + both, 1 thread", new, presets.with_thresholds(base, new), 1, 16),
                 ("new + both, batch 8", new, presets.with_thresholds(base, new), 2, 8),
                 ("new + both, batch 32", new, presets.with_thresholds(base, new), 2, 32)]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="outdoor")
    parser.add_argument("--pairs", required=True, help="a data.pairs spec")
    parser.add_argument("--cache", type=Path, help="decision_sets.py's front-end cache of these pairs")
    parser.add_argument("--old", required=True, help="today's model")
    parser.add_argument("--new", required=True, help="the new model (with its cascade)")
    parser.add_argument("--max-pairs", type=int, default=40)
    parser.add_argument("--max-kept", type=int, default=100)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    from tqdm import tqdm

    base = presets.verifier_config(args.preset, max_kept=args.max_kept, use_svc=False, refinement={"enabled": False})
    old, new = load_decision_model(args.old), load_decision_model(args.new)
    rows = configurations(old, new, base)
    criterion = presets.criterion(args.preset)
    pairs = load_pair_list(args.pairs)
    pairs = pairs[:: max(1, len(pairs) // args.max_pairs)][:args.max_pairs]
    inputs = []
    for pair in pairs:
        data = front_end(pair, base, args.cache)
        if len(data["hypotheses"]):
            inputs.append((pair, data["hypotheses"][:args.max_kept]))
    for _, scorer, _, _, batch in rows:  # warm-up: first-call costs are not a pair's
        scorer.batch_size = batch
        scorer.warm_up()
    seconds = {name: [] for name, *_ in rows}
    scored = {name: [] for name, *_ in rows}
    decisions = {name: [] for name, *_ in rows}
    for pair, hypotheses in tqdm(inputs, desc="pairs", unit="pair"):
        labels = (np.zeros(len(hypotheses), bool) if pair.false_loop
                  else criterion.labels(hypotheses, pair.transform_gt))  # once per pair, for every row
        for name, scorer, config, threads, batch in rows:  # alternating rows pair by pair: load hits all alike
            torch.set_num_threads(threads)
            scorer.batch_size = batch
            began = time.perf_counter()
            verdict = Verifier(config, scorer).verify(pair.source, pair.target, hypotheses)
            seconds[name].append(time.perf_counter() - began)
            counts = verdict.counts
            scored[name].append(counts["scored"] - counts["duplicates"] - counts["pruned"])
            index = verdict.selection.index
            decisions[name].append((bool(verdict.accepted), index is not None and bool(labels[index])))
    reference = "new, no lever"
    today = np.array(seconds[rows[0][0]])
    lines = [f"{len(inputs)} pairs of {args.pairs} (preset {args.preset}), SC2's first {args.max_kept} hypotheses "
             f"each, no viewpoints; seconds per pair of the node's library path (voxel grid, the FPFH matches the "
             f"evidence needs, Algorithm 1 with its early stop), 2 threads and batches of 16 unless the row "
             f"says; ratios to today's in the same run.", "",
             "| configuration | median s | p95 s | median ratio | p95 ratio | scored by the network per pair | "
             "decisions unlike the plain new model's (accept, selection right) |", "|---|---|---|---|---|---|---|"]
    report = {"pairs": len(inputs), "rows": []}
    for name, *_ in rows:
        values = np.array(seconds[name])
        changed = sum(a != b for a, b in zip(decisions[name], decisions[reference]))
        row = {"configuration": name, "median_s": float(np.median(values)), "p95_s": float(np.percentile(values, 95)),
               "median_ratio": float(np.median(values) / np.median(today)),
               "p95_ratio": float(np.percentile(values, 95) / np.percentile(today, 95)),
               "scored_per_pair": float(np.mean(scored[name])), "decisions_changed": int(changed)}
        report["rows"].append(row)
        lines.append(f"| {name} | {row['median_s']:.2f} | {row['p95_s']:.2f} | {row['median_ratio']:.2f} | "
                     f"{row['p95_ratio']:.2f} | {row['scored_per_pair']:.1f} | "
                     f"{'-' if name.startswith('today') else changed} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        files.write_text(args.out / "bench_levers.md", text)
        files.write_text(args.out / "bench_levers.json", json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
