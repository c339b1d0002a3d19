"""The evaluation report in markdown: the dataset report (Table 1, calibration, accept thresholds, kinds) and the
registration table (every scorer side by side)."""

from __future__ import annotations

import numpy as np

from dpcr_ros.evaluate.merged_clouds import THRESHOLD
from dpcr_ros.metrics import CALIBRATION_BINS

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
        *_calibration_lines(report),
        "![score histogram](scores_histogram.png) ![precision-recall](precision_recall.png) "
        "![reliability](reliability.png)", ""])


def _calibration_lines(report: dict) -> list[str]:
    figures = report.get("calibration")
    if figures is None:
        return []
    before = (f" (uncalibrated: {figures['ece_uncalibrated']:.4f})" if "ece_uncalibrated" in figures else "")
    return [f"Expected calibration error (|fraction correct - mean score| weighted over {figures['bins']} "
            f"equal-width score bins): {figures['ece']:.4f}{before}.", ""]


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


def pairs_markdown(report: dict) -> str:
    lines = [f"## Registration ({report['pairs']} pairs, {report['criterion']}, m = {report['max_kept']}, "
             f"SVC {'on' if report['svc'] else 'off'})", "",
             f"Top-{report['max_kept']} RR (ceiling of any selector): {100 * report['top_m_rr']:.1f} %; SC2's first "
             f"hypothesis: RR {100 * report.get('sc2_first_rr', float('nan')):.1f} %; front end "
             f"(FPFH + SC2) {report['front_end_s_per_pair']:.2f} s per pair. Mean RE / TE over successful pairs.",
             f"RR over the {report['pairs'] - report.get('false_loops', 0)} overlapping pairs; the "
             f"{report.get('false_loops', 0)} false loops count only as all-wrong hypotheses in the pooled figures.",
             "The decision model selects by Algorithm 1 (early stop at its accept threshold); baselines take the best of all m; a "
             "\"gate\" row is a SLAM stack's own check as the stack runs it (ICP from SC2's first hypothesis, that "
             "pose published, accepted by the stack's rule).", "",
             "| scorer | RR % | RE deg | TE cm | scoring s / pair | pooled ROC-AUC | accepted at 1 % false accepts |",
             "|---|---|---|---|---|---|---|"]
    for name, f in report["scorers"].items():
        lines.append(f"| {name} | {100 * f['rr']:.1f} | {f['mean_re_deg']:.2f} | {100 * f['mean_te_m']:.1f} | "
                     f"{f['scoring_s_per_pair']:.2f} | {f['pooled_roc_auc']:.3f} | "
                     f"{100 * f['accepted_at_1pct_false_accepts']:.1f} % |")
    if "refinement" in report:
        counts = report["refinement"]
        lines += ["", f"Refinement (coarse-to-fine ICP of the decision model's choice, re-scored by the model; the "
                  f"\"+ refinement\" row is what is published): refined transform published on {counts['published']} "
                  f"pairs; selections turned correct {counts['wrong_to_correct']}, turned wrong "
                  f"{counts['correct_to_wrong']}."]
    accepting = {name: f for name, f in report["scorers"].items() if "accepted_by_band" in f}
    if accepting:
        bands = list(next(iter(accepting.values()))["accepted_by_band"])
        lines += ["", "Decision scores as probabilities: ECE over the pooled scored hypotheses "
                  f"({CALIBRATION_BINS} equal-width bins), and what each model's accept threshold lets through "
                  "(accepted = the selected hypothesis scores at or above it). Correct selections accepted / correct "
                  "selections, by the pair's ground-truth overlap:", "",
                  "| scorer | ECE | accept threshold | " + " | ".join(f"correct accepted, overlap {b}" for b in bands)
                  + " | wrong selections accepted | false loops accepted |",
                  "|---|---|---|" + "---|" * (len(bands) + 2)]
        for name, f in accepting.items():
            cells = [f"{f['accepted_by_band'][b]['correct_accepted']} / {f['accepted_by_band'][b]['correct_selected']}"
                     for b in bands]
            threshold = "its own rule" if np.isnan(f["accept_threshold"]) else f"{f['accept_threshold']:.4f}"
            lines.append(f"| {name} | {f.get('ece', float('nan')):.3f} | {threshold} | "
                         + " | ".join(cells) + f" | {f['wrong_selections_accepted']} / "
                         f"{report['pairs'] - report.get('false_loops', 0)} | {f['false_loops_accepted']} / "
                         f"{report.get('false_loops', 0)} |")
    return "\n".join(lines + [""])
