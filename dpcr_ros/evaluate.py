"""`evaluate`: the decision model on labelled merged clouds (paper Table 1) and on registration pairs (Algorithm 1).

    evaluate --checkpoint RUN/best.pt --data DATASET_DIR [--split validation|all] --out REPORT_DIR
    evaluate --checkpoint RUN/best.pt --pairs ../shared/data/manifest.json --out REPORT_DIR

Labelled merged clouds: Table 1 (correct / wrong / average accuracy at 0.5), the confusion matrix at 0.5, a score
histogram per class and a precision-recall curve; written as report.md, report.json, scores_histogram.png,
precision_recall.png. Registration pairs: one SC2 hypothesis list per pair (dpcr_ros.pipeline.Verifier), then every
scorer (decision model, inlier count, ICP fitness, Chamfer) selects from the same list; RR, mean RE / TE of the
successful pairs, Top-m RR, time per pair and the pooled decision figures of dpcr_ros.metrics (ROC-AUC, share of
correct hypotheses accepted at 1 % false accepts), in one table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dpcr_ros.errors import CheckpointError, DatasetError, DpcrError
from dpcr_ros.model import DecisionScorer, load_checkpoint

THRESHOLD = 0.5  # the paper's decision threshold for Table 1 and the confusion matrix (Sec. 4.6)
ACCEPT_THRESHOLDS = (0.5, 0.8, 0.9, 0.95, 0.98)  # rows of the accept-threshold table of a dataset report
# bands of a pair's ground-truth overlap: false loop closures, 3DLoMatch-like, 3DMatch-like
OVERLAP_BANDS = {"< 0.1": (-np.inf, 0.1), "0.1 - 0.3": (0.1, 0.3), ">= 0.3": (0.3, np.inf)}


# ---------------------------------------------------------------------------------------------------------------
# Labelled merged clouds


def precision_recall(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Precision and recall of "correct" for every threshold (descending scores) and the average precision."""
    order = np.argsort(-scores, kind="mergesort")
    positives = labels[order] == 1
    true_positives = np.cumsum(positives)
    precision = true_positives / np.arange(1, len(scores) + 1)
    recall = true_positives / max(1, positives.sum())
    average_precision = float(np.sum(precision[positives]) / max(1, positives.sum()))
    return precision, recall, average_precision


def confusion_matrix(scores: np.ndarray, labels: np.ndarray, threshold: float = THRESHOLD) -> list[list[int]]:
    """[[correct judged correct, correct judged wrong], [wrong judged correct, wrong judged wrong]] at threshold."""
    predicted = scores > threshold
    correct = labels == 1
    return [[int((predicted & correct).sum()), int((~predicted & correct).sum())],
            [int((predicted & ~correct).sum()), int((~predicted & ~correct).sum())]]


def score_dataset(model, config_payload: dict, data: list[str], split: str, batch_size: int, num_workers: int,
                  device: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scores, labels, kinds and pair overlaps of a dataset's merged clouds (all, or the checkpoint's own
    validation split)."""
    from dpcr_ros.data.shards import MergedCloudDataset
    from dpcr_ros.kpconv.kpcnn import collate
    from dpcr_ros.train import PreparedDataset, TrainConfig, split_indices, worker_context

    dataset = MergedCloudDataset(data)
    indices = np.arange(len(dataset))
    if split == "validation":
        train_config = config_payload.get("training_data", {}).get("train_config", {})
        _, indices = split_indices(dataset, float(train_config.get("validation_fraction", 0.2)),
                                   int(train_config.get("seed", 0)))
    prepared = PreparedDataset(dataset, model.config.network, model.config.scale, TrainConfig(), training=False)
    batches = [indices[s:s + batch_size].tolist() for s in range(0, len(indices), batch_size)]
    loader = torch.utils.data.DataLoader(prepared, batch_sampler=batches, collate_fn=collate,
                                         num_workers=num_workers, multiprocessing_context=worker_context(num_workers))
    scores, labels = [], []
    for batch in loader:
        scores.append(model.scores(batch.to(device)).cpu().numpy())
        labels.append(batch.labels.numpy())
    return np.concatenate(scores), np.concatenate(labels), dataset.kinds[indices], dataset.overlaps[indices]


def plot_dataset(scores: np.ndarray, labels: np.ndarray, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    bins = np.linspace(0.0, 1.0, 41)
    axis.hist(scores[labels == 1], bins=bins, alpha=0.6, label=f"correct ({(labels == 1).sum()})", color="tab:green")
    axis.hist(scores[labels == 0], bins=bins, alpha=0.6, label=f"wrong ({(labels == 0).sum()})", color="tab:red")
    axis.axvline(THRESHOLD, color="k", linestyle="--", linewidth=1)
    axis.set_xlabel("score = softmax(v)_t")
    axis.set_ylabel("merged clouds")
    axis.set_yscale("log")
    axis.legend()
    figure.tight_layout()
    _save_figure(figure, out / "scores_histogram.png")
    precision, recall, average_precision = precision_recall(scores, labels)
    figure, axis = plt.subplots(figsize=(5, 5))
    axis.plot(recall, precision)
    axis.set_xlabel("recall (correct)")
    axis.set_ylabel("precision (correct)")
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1.02)
    axis.set_title(f"average precision {average_precision:.3f}")
    figure.tight_layout()
    _save_figure(figure, out / "precision_recall.png")
    plt.close("all")


def _save_figure(figure, path: Path) -> None:
    temporary = path.with_name(f".{path.stem}.tmp.png")
    figure.savefig(temporary, dpi=110)
    os.replace(temporary, path)


def _kind_rows(scores: np.ndarray, labels: np.ndarray, kinds: np.ndarray, overlaps: np.ndarray) -> list[dict]:
    """Per kind of sample and band of its pair's overlap: how many, the share judged right at 0.5, and the share the
    node's default accept_threshold would accept."""
    from dpcr_ros.data.shards import KIND_NAMES
    from dpcr_ros.pipeline import VerifierConfig

    accept = VerifierConfig().accept_threshold
    rows = []
    for kind, name in enumerate(KIND_NAMES):
        for band, (low, high) in OVERLAP_BANDS.items():
            chosen = (kinds == kind) & (overlaps >= low) & (overlaps < high)
            if not chosen.any():
                continue
            judged_correct = scores[chosen] > THRESHOLD
            rows.append({"kind": name, "pair_overlap": band, "samples": int(chosen.sum()),
                         "judged_right": float((judged_correct == (labels[chosen] == 1)).mean()),
                         "accept_threshold": accept, "accepted": float((scores[chosen] >= accept).mean())})
    return rows


def dataset_report(scores: np.ndarray, labels: np.ndarray, kinds: np.ndarray | None = None,
                   overlaps: np.ndarray | None = None) -> dict:
    from dpcr_ros.metrics import accepted_at_false_accept_rate, roc_auc
    from dpcr_ros.train import table1_metrics

    report = {"table1": table1_metrics(scores, labels, THRESHOLD), "confusion_matrix_at_0.5": {
        "rows": ["true correct", "true wrong"], "columns": ["judged correct", "judged wrong"],
        "counts": confusion_matrix(scores, labels)}, "average_precision": precision_recall(scores, labels)[2]}
    if (labels == 1).any() and (labels == 0).any():
        report["roc_auc"] = roc_auc(scores, labels == 1)
        # the decision version (ALGORITHMS.md section 1): ONE accept threshold; what it keeps at 1 % false accepts
        rate, threshold = accepted_at_false_accept_rate(scores, labels == 1, 0.01)
        report["accepted_at_1pct_false_accepts"] = {"correct_accepted": rate, "threshold": threshold}
    # what the node's accept_threshold would let through: shares of correct / wrong clouds scoring at or above it
    report["accepted_at_thresholds"] = [
        {"threshold": t, "correct_accepted": float((scores[labels == 1] >= t).mean()) if (labels == 1).any() else None,
         "wrong_accepted": float((scores[labels == 0] >= t).mean()) if (labels == 0).any() else None}
        for t in ACCEPT_THRESHOLDS]
    if kinds is not None and overlaps is not None:
        report["by_kind"] = _kind_rows(scores, labels, kinds, overlaps)
    return report


def dataset_markdown(report: dict, title: str) -> str:
    table, counts = report["table1"], report["confusion_matrix_at_0.5"]["counts"]
    return "\n".join([
        f"## {title}", "",
        f"{table['samples']} merged clouds ({table['correct_samples']} correct, {table['wrong_samples']} wrong); "
        f"threshold {THRESHOLD}. \"Average\" is the accuracy over all samples, as in the paper's Table 1.", "",
        "| correct acc % | wrong acc % | average % | balanced % | ROC-AUC | average precision |",
        "|---|---|---|---|---|---|",
        f"| {100 * table['correct_accuracy']:.1f} | {100 * table['wrong_accuracy']:.1f} | "
        f"{100 * table['average_accuracy']:.1f} | {100 * table['balanced_accuracy']:.1f} | "
        f"{report.get('roc_auc', float('nan')):.4f} | {report['average_precision']:.4f} |", "",
        _false_accept_line(report),
        *_threshold_table(report),
        "Confusion matrix at 0.5:", "",
        "| | judged correct | judged wrong |", "|---|---|---|",
        f"| true correct | {counts[0][0]} | {counts[0][1]} |",
        f"| true wrong | {counts[1][0]} | {counts[1][1]} |", "",
        *_kind_table(report),
        "![score histogram](scores_histogram.png) ![precision-recall](precision_recall.png)", ""])


def _threshold_table(report: dict) -> list[str]:
    rows = report.get("accepted_at_thresholds", [])
    percent = lambda value: "-" if value is None else f"{100 * value:.1f} %"  # noqa: E731
    return (["Accepted at each threshold (the node's `accept_threshold`: a score at or above it is accepted):", "",
             "| threshold | correct accepted | wrong accepted |", "|---|---|---|"]
            + [f"| {row['threshold']} | {percent(row['correct_accepted'])} | {percent(row['wrong_accepted'])} |"
               for row in rows] + [""]) if rows else []


def _kind_table(report: dict) -> list[str]:
    rows = report.get("by_kind", [])
    if not rows:
        return []
    return ([f"By kind and pair overlap (the builder's kinds; accepted = scored at or above the node's default "
             f"accept_threshold {rows[0]['accept_threshold']}):", "",
             "| kind | pair overlap | samples | judged right at 0.5 | accepted |", "|---|---|---|---|---|"]
            + [f"| {row['kind']} | {row['pair_overlap']} | {row['samples']} | {100 * row['judged_right']:.1f} % | "
               f"{100 * row['accepted']:.1f} % |" for row in rows] + [""])


def _false_accept_line(report: dict) -> str:
    figures = report.get("accepted_at_1pct_false_accepts")
    if figures is None:
        return ""
    return (f"At 1 % false accepts (one threshold for all samples): {100 * figures['correct_accepted']:.1f} % of the "
            f"correct merged clouds accepted, threshold {figures['threshold']:.4f}.\n")


# ---------------------------------------------------------------------------------------------------------------
# Registration pairs


def load_pairs(path: str | os.PathLike, min_overlap: float = 0.0) -> list:
    """Registration pairs from a manifest.json in the layout of ../shared/data (clouds as .npy, pairs with src,
    tgt, T_src_to_tgt), or any other layout dpcr_ros.data.benchmarks.load_pairs reads (a 3DMatch scene folder, a
    root of such scenes). ``min_overlap``: keep pairs with at least this overlap (unknown overlap only at 0)."""
    from dpcr_ros.data import benchmarks

    path = Path(path)
    manifest_path = path / "manifest.json" if path.is_dir() else path
    if manifest_path.name == "manifest.json" and manifest_path.is_file():
        manifest = json.loads(manifest_path.read_text())
        if "pairs" in manifest and "clouds" in manifest:
            root = manifest_path.parent
            pairs = []
            for entry in manifest["pairs"]:
                overlap = float(entry.get("overlap_gt", {}).get("5cm", np.nan))
                if (np.isnan(overlap) and min_overlap > 0) or overlap < min_overlap:
                    continue
                try:
                    source = np.load(root / manifest["clouds"][entry["src"]]["file"], allow_pickle=False)
                    target = np.load(root / manifest["clouds"][entry["tgt"]]["file"], allow_pickle=False)
                except (KeyError, OSError, ValueError) as error:
                    raise DatasetError(f"pair {entry.get('name')} of {manifest_path}: {error}") from error
                viewpoints = [benchmarks.viewpoint_from_dict(entry[key]) if key in entry else None
                              for key in ("source_viewpoint", "target_viewpoint")]
                pairs.append(benchmarks.RegistrationPair(entry["name"], source, target,
                                                         np.array(entry["T_src_to_tgt"], dtype=np.float64),
                                                         overlap, *viewpoints))
            return pairs
    return list(benchmarks.load_pairs(path, min_overlap=min_overlap))


def _algorithm1(selection, threshold: float) -> int | None:
    """Algorithm 1's choice from the scores of all kept hypotheses: the first kept one above ``threshold``, else the
    best scored (paper Alg. 1; scoring all m and replaying the early stop gives the same choice)."""
    kept = [int(i) for i in selection.kept_indices if np.isfinite(selection.scores[i])]
    if not kept:
        return None
    for index in kept:
        if selection.scores[index] > threshold:
            return index
    return max(kept, key=lambda i: selection.scores[i])


class _Capturing:
    """A scorer that remembers the (voxelised source, target, correspondences) it was given, then delegates."""

    def __init__(self, inner):
        self.inner, self.name, self.clouds = inner, inner.name, None
        self.needs_correspondences = getattr(inner, "needs_correspondences", False)

    def for_pair(self, source, target, correspondences=None):
        self.clouds = (source, target, correspondences)
        return self.inner.for_pair(source, target, correspondences)


def evaluate_pairs(decision: DecisionScorer, pairs: list, max_kept: int, use_svc: bool, device: str) -> dict:
    """Every scorer selects from the same SC2 hypotheses of each pair; returns per-scorer figures."""
    from dpcr_ros import metrics
    from dpcr_ros.pipeline import Verifier, VerifierConfig
    from dpcr_ros.selection import ChamferScorer, ICPFitnessScorer, InlierCountScorer, select_hypothesis
    from dpcr_ros.svc import SightViewConstraint

    config = dataclasses.replace(VerifierConfig.indoor(), max_kept=max_kept, use_svc=use_svc, device=device,
                                 score_threshold=float("inf"))  # score all m; Algorithm 1 replayed below
    scorers = [decision, InlierCountScorer(), ICPFitnessScorer(), ChamferScorer()]
    criterion = metrics.RegistrationCriterion()
    results = {scorer.name: {"transforms": [], "seconds": [], "scores": [], "labels": []} for scorer in scorers}
    hypotheses_per_pair, front_end_s = [], []
    for pair in pairs:
        # the decision model's run makes the pair's hypotheses (FPFH + SC2) and keeps what for_pair was given
        capture = _Capturing(decision)
        verdict = Verifier(config, capture).verify(pair.source, pair.target, None, pair.source_viewpoint,
                                                   pair.target_viewpoint)
        hypotheses = verdict.hypotheses
        hypotheses_per_pair.append(hypotheses)
        front_end_s.append(sum(verdict.timings_s[s] for s in ("downsample", "features", "matching", "sc2")))
        selections = {decision.name: (verdict.selection, verdict.timings_s["scoring"] + verdict.timings_s["svc"])}
        for scorer in scorers[1:]:
            # the baselines select from the same hypotheses, with the same voxelised clouds and correspondences
            began = time.perf_counter()
            svc = (SightViewConstraint(*capture.clouds[:2], pair.source_viewpoint, pair.target_viewpoint,
                                       config.svc) if config.use_svc and pair.source_viewpoint is not None
                   and pair.target_viewpoint is not None else None)
            selection = select_hypothesis(hypotheses, scorer.for_pair(*capture.clouds), svc, max_kept,
                                          float("inf"))
            selections[scorer.name] = (selection, time.perf_counter() - began)
        for name, (selection, seconds) in selections.items():
            chosen = (_algorithm1(selection, VerifierConfig.indoor().score_threshold) if name == decision.name
                      else selection.index)
            entry = results[name]
            entry["transforms"].append(None if chosen is None else hypotheses[chosen])
            entry["seconds"].append(seconds)
            scored = np.isfinite(selection.scores)
            entry["scores"].append(selection.scores[scored])
            entry["labels"].append(criterion.labels(hypotheses[scored], pair.transform_gt))
    transforms_gt = [pair.transform_gt for pair in pairs]
    report = {"pairs": len(pairs), "criterion": criterion.describe(), "max_kept": max_kept, "svc": use_svc,
              "top_m_rr": metrics.top_m_recall(hypotheses_per_pair, transforms_gt, max_kept, criterion),
              "front_end_s_per_pair": float(np.mean(front_end_s)), "scorers": {}}
    for name, entry in results.items():
        re_deg, te_m = metrics.registration_errors(entry["transforms"], transforms_gt)
        mean_re, mean_te = metrics.mean_errors_of_successes(re_deg, te_m, criterion)
        figures = {"rr": metrics.registration_recall(re_deg, te_m, criterion), "mean_re_deg": mean_re,
                   "mean_te_m": mean_te, "scoring_s_per_pair": float(np.mean(entry["seconds"]))}
        scores, labels = np.concatenate(entry["scores"]), np.concatenate(entry["labels"])
        try:
            figures["pooled_roc_auc"] = metrics.roc_auc(scores, labels)
            figures["accepted_at_1pct_false_accepts"] = metrics.accepted_at_false_accept_rate(scores, labels)[0]
        except DpcrError:  # pooled hypotheses all correct or all wrong: no ROC figures
            figures["pooled_roc_auc"] = figures["accepted_at_1pct_false_accepts"] = float("nan")
        report["scorers"][name] = figures
    return report


def pairs_markdown(report: dict) -> str:
    lines = [f"## Registration ({report['pairs']} pairs, {report['criterion']}, m = {report['max_kept']}, "
             f"SVC {'on' if report['svc'] else 'off'})", "",
             f"Top-{report['max_kept']} RR (ceiling of any selector): {100 * report['top_m_rr']:.1f} %; front end "
             f"(FPFH + SC2) {report['front_end_s_per_pair']:.2f} s per pair. Mean RE / TE over successful pairs.",
             "The decision model selects by Algorithm 1 (threshold 0.6); baselines take the best of all m.", "",
             "| scorer | RR % | RE deg | TE cm | scoring s / pair | pooled ROC-AUC | accepted at 1 % false accepts |",
             "|---|---|---|---|---|---|---|"]
    for name, f in report["scorers"].items():
        lines.append(f"| {name} | {100 * f['rr']:.1f} | {f['mean_re_deg']:.2f} | {100 * f['mean_te_m']:.1f} | "
                     f"{f['scoring_s_per_pair']:.2f} | {f['pooled_roc_auc']:.3f} | "
                     f"{100 * f['accepted_at_1pct_false_accepts']:.1f} % |")
    return "\n".join(lines + [""])


# ---------------------------------------------------------------------------------------------------------------


def _write_atomic(path: Path, text: str) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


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
    parser.add_argument("--out", default="evaluation", help="report directory")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--max-kept", type=int, default=100, help="Algorithm 1's m")
    parser.add_argument("--no-svc", action="store_true")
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
        report: dict = {"checkpoint": str(Path(args.checkpoint).resolve()), "package_version":
                        payload.get("package_version"), "model": payload.get("config")}
        markdown = [f"# Decision model evaluation\n\ncheckpoint `{args.checkpoint}` (dpcr_ros "
                    f"{payload.get('package_version')}), first cell {payload.get('first_cell_m')} m, scale "
                    f"{payload.get('scale')}\n"]
        if args.data:
            began = time.perf_counter()
            scores, labels, kinds, overlaps = score_dataset(model, payload, args.data, args.split, args.batch_size,
                                                            args.num_workers, args.device)
            paths = [str(Path(d).resolve()) for d in args.data]
            report["dataset"] = {"path": paths[0] if len(paths) == 1 else paths, "split": args.split, **dataset_report(
                scores, labels, kinds, overlaps), "seconds": time.perf_counter() - began}
            plot_dataset(scores, labels, out)
            markdown.append(dataset_markdown(report["dataset"], f"Labelled merged clouds ({args.split} of "
                                                                f"{' + '.join(args.data)})"))
        if args.pairs:
            scorer = DecisionScorer(model, args.device, args.batch_size)
            scorer.warm_up()  # so the first pair's time per pair is not the process's lazy initialisation
            report["registration"] = evaluate_pairs(scorer, load_pairs(args.pairs, args.min_overlap), args.max_kept,
                                                    not args.no_svc, args.device)
            markdown.append(pairs_markdown(report["registration"]))
    except (CheckpointError, DatasetError, DpcrError) as error:
        print(f"evaluate: error: {error}", file=sys.stderr)
        return 2
    text = "\n".join(markdown)
    _write_atomic(out / "report.md", text)
    _write_atomic(out / "report.json", json.dumps(report, indent=1, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
