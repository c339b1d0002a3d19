"""Print the model card's calibration table from `evaluate --pairs` reports (report.json), one block per report:
the decision model calibrated and uncalibrated (both rows of one evaluate run of a calibrated checkpoint) beside
SC2's inlier count. "correct accepted" per band of overlap: accepted / correct selections of the band's pairs.

    python benchmarks/calibration_table.py eval_real_svc eval_real_nosvc eval_sim
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _percent(value) -> str:
    return "-" if value is None or value != value else f"{100 * value:.1f}"


def table(report_dir: Path) -> str:
    report = json.loads((report_dir / "report.json").read_text())["registration"]
    real = report["pairs"] - report.get("false_loops", 0)
    lines = [f"### {report_dir.name}: {real} pairs + {report.get('false_loops', 0)} false loops, SVC "
             f"{'on' if report['svc'] else 'off'}, m = {report['max_kept']}; Top-m RR "
             f"{_percent(report['top_m_rr'])} %, SC2's first hypothesis RR {_percent(report.get('sc2_first_rr'))} %",
             "", "| scorer | RR % | pooled ROC-AUC | correct kept at 1 % FA | ECE | accept threshold | correct "
             "accepted >= 25 % | 10-25 % | < 10 % | wrong selections accepted | false loops accepted |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, f in report["scorers"].items():
        if name not in ("decision_kpcnn", "decision_kpcnn (uncalibrated)", "inlier_count"):
            continue
        if "accepted_by_band" in f:
            bands = [f["accepted_by_band"][b] for b in (">= 0.25", "0.10 - 0.25", "< 0.10")]
            accepts = ([f"{b['correct_accepted']} / {b['correct_selected']} of {b['pairs']}" for b in bands]
                       + [f"{f['wrong_selections_accepted']} / {real}",
                          f"{f['false_loops_accepted']} / {report.get('false_loops', 0)}"])
            threshold, ece = f"{f['accept_threshold']:.3f}", f"{f['ece']:.3f}"
        else:
            accepts, threshold, ece = ["-"] * 5, "-", "-"
        lines.append(f"| {name} | {_percent(f['rr'])} | {f['pooled_roc_auc']:.3f} | "
                     f"{_percent(f['accepted_at_1pct_false_accepts'])} % | {ece} | {threshold} | "
                     + " | ".join(accepts) + " |")
    return "\n".join(lines + [""])


if __name__ == "__main__":
    print("\n".join(table(Path(path)) for path in sys.argv[1:]))
