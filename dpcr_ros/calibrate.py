"""`python -m dpcr_ros.calibrate`: fit the decision model's temperature on held-out labelled merged clouds and store
it, with the accept threshold of at most 1 % false accepts there, in a new checkpoint (ALGORITHMS.md section 9).

    simulate --scenes 12 --fragments-per-scene 10 --kind indoor --seed 7000 --out sim_calib --workers 2
    build_dataset --format 3dmatch --data sim_calib --out ds_calib --workers 2 --max-per-pair 16 \
        --non-overlap-share 0.1 --high-overlap-ratio 1.0 --seed 7
    python -m dpcr_ros.calibrate --checkpoint dpcr_ros/weights/decision_kpcnn.pt --data ds_calib \
        --out decision_kpcnn_calibrated.pt

The data must be scenes the model never saw (neither its training nor its validation split): every merged cloud of
--data is used. Temperature scaling (model.fit_temperature: one scalar on the logit margin, by NLL) changes no
ranking, so the threshold at 1 % false accepts keeps the same merged clouds as the uncalibrated one would; what
changes is what a score means. The new checkpoint holds plain values only (torch.load(weights_only=True)):
``calibration`` {method, temperature, fitted_on {...}} and ``accept_threshold`` with ``accept_threshold_fitted_on``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from dpcr_ros.errors import CheckpointError, DatasetError, DpcrError


def calibration_figures(margins: np.ndarray, labels: np.ndarray, calibration) -> dict:
    """NLL, ECE (metrics.CALIBRATION_BINS equal-width bins) and ROC-AUC of the scores ``calibration`` gives."""
    from dpcr_ros import metrics
    from dpcr_ros.model import temperature_nll

    scores = calibration.scores(margins)
    correct = labels == 1
    return {"nll": temperature_nll(margins, correct, calibration.temperature),
            "ece": metrics.expected_calibration_error(scores, correct),
            "ece_bins": metrics.CALIBRATION_BINS, "roc_auc": metrics.roc_auc(scores, correct)}


def calibrate(checkpoint: str, data: list[str], out: str, max_false_accept_rate: float = 0.01, batch_size: int = 16,
              num_workers: int = 1, device: str = "cpu") -> dict:
    """Fit, measure and write; returns what was stored (and prints nothing)."""
    from dpcr_ros import metrics
    from dpcr_ros.evaluate import dataset_margins
    from dpcr_ros.model import TemperatureCalibration, fit_temperature, load_checkpoint, read_checkpoint, write_payload

    model, _ = load_checkpoint(checkpoint, device)
    payload = read_checkpoint(checkpoint)
    margins, labels, _, _ = dataset_margins(model, payload, data, "all", batch_size, num_workers, device)
    calibration = fit_temperature(margins, labels)
    before = calibration_figures(margins, labels, TemperatureCalibration())
    after = calibration_figures(margins, labels, calibration)
    scores = calibration.scores(margins)
    correct_accepted, threshold = metrics.accepted_at_false_accept_rate(scores, labels == 1, max_false_accept_rate)
    wrong = scores[labels != 1]
    fitted_on = {"data": [str(Path(d).resolve()) for d in data], "split": "all", "merged_clouds": int(len(labels)),
                 "correct": int((labels == 1).sum()), "wrong": int((labels != 1).sum()),
                 "uncalibrated": before, "calibrated": after}
    payload["calibration"] = {**calibration.to_dict(), "fitted_on": fitted_on}
    payload["accept_threshold"] = float(threshold)
    payload["accept_threshold_fitted_on"] = {
        "max_false_accept_rate": float(max_false_accept_rate), "false_accept_rate": float((wrong >= threshold).mean()),
        "correct_accepted": float(correct_accepted), "data": fitted_on["data"],
        "rule": "the lowest calibrated score threshold (accepted = score >= threshold) at which at most "
                "max_false_accept_rate of the wrong merged clouds of data are accepted"}
    write_payload(out, payload)
    return {"calibration": payload["calibration"], "accept_threshold": payload["accept_threshold"],
            "accept_threshold_fitted_on": payload["accept_threshold_fitted_on"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dpcr_ros.calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="the decision model to calibrate")
    parser.add_argument("--data", nargs="+", required=True,
                        help="dataset directories of labelled merged clouds from scenes the model never saw")
    parser.add_argument("--out", required=True, help="the calibrated checkpoint to write (may be --checkpoint)")
    parser.add_argument("--max-false-accept-rate", type=float, default=0.01)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        stored = calibrate(args.checkpoint, args.data, args.out, args.max_false_accept_rate, args.batch_size,
                           args.num_workers, args.device)
    except (CheckpointError, DatasetError, DpcrError, ValueError) as error:
        print(f"calibrate: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(stored, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
