"""`evaluate`: the decision model on labelled merged clouds (paper Table 1) and on registration pairs (Algorithm 1).

    evaluate --checkpoint RUN/best.pt --data DATASET_DIR [--split validation|all] --out REPORT_DIR
    evaluate --checkpoint RUN/best.pt --pairs ../shared/data/manifest.json --out REPORT_DIR

Labelled merged clouds: Table 1 (correct / wrong / average accuracy at 0.5), the confusion matrix at 0.5, a score
histogram per class and a precision-recall curve; written as report.md, report.json, scores_histogram.png,
precision_recall.png. Registration pairs: one SC2 hypothesis list per pair (dpcr_ros.pipeline.Verifier), then every
scorer (decision model, inlier count, ICP fitness, Chamfer) selects from the same list; RR, mean RE / TE of the
successful pairs, Top-m RR, time per pair and the pooled decision figures of dpcr_ros.metrics (ROC-AUC, share of
correct hypotheses accepted at 1 % false accepts), in one table. With ``--refine``, the decision model's choice is
also refined (dpcr_ros.refinement) and re-scored, and its row "<model> + refinement" (RR, RE / TE, accepts) stands
beside the unrefined one.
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

from dpcr_ros import files
from dpcr_ros.calibration import TemperatureCalibration
from dpcr_ros.checkpoint import load_checkpoint
from dpcr_ros.errors import CheckpointError, DatasetError, DpcrError
from dpcr_ros.evaluate.merged_clouds import dataset_margins, dataset_report, plot_dataset, plot_reliability
from dpcr_ros.evaluate.pairs import evaluate_pairs, load_pair_list
from dpcr_ros.evaluate.report import dataset_markdown, pairs_markdown
from dpcr_ros.scoring import DecisionScorer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="evaluate", description="Evaluate the Decision PCR decision model.")
    parser.add_argument("--checkpoint", required=True, help="checkpoint (e.g. RUN/best.pt or the shipped model)")
    parser.add_argument("--data", nargs="+", help="dataset directory of labelled merged clouds (several: read as "
                        "one, as train reads them)")
    parser.add_argument("--split", choices=("all", "validation"), default="all",
                        help="validation: only the checkpoint's own validation split of --data")
    parser.add_argument("--pairs", help="registration pairs: a manifest.json like ../shared/data's, a 3DMatch-layout "
                        "scene folder (gt.log), or a root of such scene folders")
    parser.add_argument("--min-overlap", type=float, default=0.0,
                        help="with --pairs: only pairs with at least this overlap (e.g. 0.3 for 3DMatch)")
    parser.add_argument("--max-pairs", type=int, default=0,
                        help="with --pairs: at most this many pairs, evenly spaced over the list (0: all)")
    parser.add_argument("--out", default="evaluation", help="report directory")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--max-kept", type=int, default=100, help="Algorithm 1's m")
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor",
                        help="front end, criterion and baselines of --pairs: indoor (5 cm, 15 deg / 30 cm; inlier "
                             "count, ICP fitness, chamfer) or outdoor (30 cm, 5 deg / 60 cm; inlier count and the "
                             "LIO-SAM / KISS-SLAM loop checks)")
    parser.add_argument("--no-svc", action="store_true")
    parser.add_argument("--refine", action="store_true",
                        help="with --pairs: also refine the decision model's choice (RefinementConfig.indoor(), "
                             "enabled) and report it beside the unrefined one")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if not args.data and not args.pairs:
        parser.error("give --data and / or --pairs")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    try:
        model, payload = load_checkpoint(args.checkpoint, args.device)
        out.mkdir(parents=True, exist_ok=True)
        report: dict = {"checkpoint": files.data_name(args.checkpoint), "package_version":
                        payload.get("package_version"), "model": payload.get("config")}
        markdown = [f"# Decision model evaluation\n\ncheckpoint `{args.checkpoint}` (dpcr_ros "
                    f"{payload.get('package_version')}), first cell {payload.get('first_cell_m')} m, scale "
                    f"{payload.get('scale')}\n"]
        if args.data:
            began = time.perf_counter()
            margins, labels, kinds, overlaps = dataset_margins(model, payload, args.data, args.split, args.batch_size,
                                                               args.num_workers, args.device)
            scores = model.calibration.scores(margins)
            uncalibrated = None if model.calibration.is_identity else TemperatureCalibration().scores(margins)
            paths = [files.data_name(d) for d in args.data]
            report["dataset"] = {"path": paths[0] if len(paths) == 1 else paths, "split": args.split, **dataset_report(
                scores, labels, kinds, overlaps, uncalibrated, payload.get("accept_threshold")), "seconds": time.perf_counter() - began}
            plot_dataset(scores, labels, out)
            curves = {"this model": (scores, labels == 1)}
            if uncalibrated is not None:
                curves["uncalibrated"] = (uncalibrated, labels == 1)
            plot_reliability(curves, out / "reliability.png", f"merged clouds of {' + '.join(args.data)}")
            markdown.append(dataset_markdown(report["dataset"], f"Labelled merged clouds ({args.split} of "
                                                                f"{' + '.join(args.data)})"))
        if args.pairs:
            scorer = DecisionScorer(model, args.device, args.batch_size,
                                    metadata={"accept_threshold": payload.get("accept_threshold")})
            scorer.warm_up()  # so the first pair's time per pair is not the process's lazy initialisation
            from dpcr_ros.refinement import RefinementConfig

            refinement = dataclasses.replace(RefinementConfig.outdoor() if args.preset == "outdoor" else
                                             RefinementConfig.indoor(), enabled=True) if args.refine else None
            pairs = load_pair_list(args.pairs, args.min_overlap)
            if 0 < args.max_pairs < len(pairs):
                pairs = [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, args.max_pairs).round()]
            report["registration"] = evaluate_pairs(scorer, pairs, args.max_kept, not args.no_svc, args.device,
                                                    refinement, args.preset)
            curves = {}
            for name, figures in report["registration"]["scorers"].items():
                pooled = figures.pop("pooled", None)  # arrays: drawn, not written to report.json
                if pooled is not None:
                    curves[name] = (pooled["scores"], pooled["labels"])
            if curves:
                plot_reliability(curves, out / "pairs_reliability.png", f"pooled hypotheses of {args.pairs}")
            markdown.append(pairs_markdown(report["registration"]))
    except (CheckpointError, DatasetError, DpcrError) as error:
        print(f"evaluate: error: {error}", file=sys.stderr)
        return 2
    text = "\n".join(markdown)
    files.write_text(out / "report.md", text)
    files.write_text(out / "report.json", json.dumps(report, indent=1, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
