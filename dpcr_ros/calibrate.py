"""`python -m dpcr_ros.calibrate`: fit the decision model's temperature on held-out labelled merged clouds and store
it, with the accept threshold of at most 1 % false accepts there, in a new checkpoint (docs/METHOD.md section 9).

    simulate --scenes 12 --fragments-per-scene 10 --kind indoor --seed 7000 --out sim_calib --workers 2
    build_dataset --format 3dmatch --data sim_calib --out ds_calib --workers 2 --max-per-pair 16 \
        --non-overlap-share 0.1 --high-overlap-ratio 1.0 --seed 7
    python -m dpcr_ros.calibrate --checkpoint dpcr_ros/weights/decision_kpcnn.pt --data ds_calib \
        --out decision_kpcnn_calibrated.pt

    python -m dpcr_ros.calibrate --checkpoint run/best.pt --preset outdoor --method platt \
        --pairs real_outdoor/calibration sim_outdoor_calib_pairs --out decision_kpcnn_outdoor.pt

The data must be scenes the model never saw (neither its training nor its validation split), and not the sets its
figures are reported on. ``--data``: every merged cloud of those datasets. ``--pairs``: the first m hypotheses of
the front end on every pair, pooled, as a verifier meets them (a false loop's all wrong): what a score means at
the node. Temperature scaling (calibration.fit_temperature: one scalar on the logit margin) or Platt scaling
(calibration.fit_platt: slope and intercept, for a prior shift a temperature cannot fix), both by NLL, change no ranking,
so the threshold at 1 % false accepts keeps the same samples either way; what changes is what a score means. The
new checkpoint holds plain values only (torch.load(weights_only=True)): ``calibration`` {method, its parameters,
fitted_on {...}} and ``accept_threshold`` with ``accept_threshold_fitted_on``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from dpcr_ros import files
from dpcr_ros.errors import CheckpointError, DatasetError, DpcrError


def calibration_figures(margins: np.ndarray, labels: np.ndarray, calibration) -> dict:
    """NLL, ECE (metrics.CALIBRATION_BINS equal-width bins) and ROC-AUC of the scores ``calibration`` gives."""
    from dpcr_ros import metrics

    scores = np.clip(calibration.scores(margins), 1e-15, 1.0 - 1e-15)
    correct = labels == 1
    nll = float(-np.mean(np.where(correct, np.log(scores), np.log1p(-scores))))
    return {"nll": nll, "ece": metrics.expected_calibration_error(scores, correct),
            "ece_bins": metrics.CALIBRATION_BINS, "roc_auc": metrics.roc_auc(scores, correct)}


def _uncalibrated(model):
    from dpcr_ros.calibration import TemperatureCalibration
    from dpcr_ros.model import DecisionModel

    raw = DecisionModel(model.config, TemperatureCalibration())  # margins before any calibration
    raw.load_state_dict(model.state_dict())
    return raw.eval()


def pair_margins(model, pairs: list, preset: str, max_kept: int = 100, use_svc: bool = False,
                 device: str = "cpu", cascade=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Logit margins and labels of the first ``max_kept`` front-end hypotheses of every pair, pooled, as a
    verifier meets them (FPFH + SC2 of the preset; SVC only with ``use_svc`` and both viewpoints; every one scored:
    no duplicate sharing), labelled by the preset's criterion (a false loop's are all wrong); also the pair index
    of each, and the margins ``cascade`` (a second model) gives the same hypotheses, or None."""
    import dataclasses

    from tqdm import tqdm

    from dpcr_ros.calibration import TemperatureCalibration
    from dpcr_ros.evaluate.pairs import _Capturing
    from dpcr_ros.scoring import DecisionScorer
    from dpcr_ros.pipeline import Verifier

    from dpcr_ros import presets

    config = dataclasses.replace(presets.verifier_config(preset, max_kept=max_kept, device=device, use_svc=use_svc,
                                                         refinement={"enabled": False}),
                                 score_threshold=np.inf, duplicate_re_deg=0.0, duplicate_te_m=0.0)
    criterion = presets.criterion(preset)
    capture = _Capturing(DecisionScorer(_uncalibrated(model), device))
    verifier = Verifier(config, capture)
    second = None if cascade is None else DecisionScorer(_uncalibrated(cascade), device)
    margins, labels, owners, second_margins = [], [], [], []
    for number, pair in enumerate(tqdm(pairs, desc="pairs", unit="pair")):
        verdict = verifier.verify(pair.source, pair.target, None, pair.source_viewpoint, pair.target_viewpoint)
        scored = np.flatnonzero(np.isfinite(verdict.selection.scores))
        margins.append(TemperatureCalibration().margins(verdict.selection.scores[scored]))
        labels.append(np.zeros(len(scored), bool) if pair.false_loop
                      else criterion.labels(verdict.hypotheses[scored], pair.transform_gt))
        owners.append(np.full(len(scored), number))
        if second is not None:
            scores = second.for_pair(*capture.clouds).score(verdict.hypotheses[scored]) if len(scored) else \
                np.zeros(0)
            second_margins.append(TemperatureCalibration().margins(scores))
    return (np.concatenate(margins), np.concatenate(labels).astype(np.int64), np.concatenate(owners),
            np.concatenate(second_margins) if second is not None else None)


def prune_threshold(cheap_scores: np.ndarray, labels: np.ndarray, max_correct_share: float,
                    ceiling: float) -> float:
    """The cascade's ``prune_below``: the highest cheap score under which at most ``max_correct_share`` of the
    right hypotheses fall, and never above ``ceiling`` (a pruned hypothesis's cheap score stays far under the
    accept threshold)."""
    correct = np.sort(cheap_scores[labels == 1])
    if len(correct) == 0:
        return 0.0
    allowed = int(np.floor(max_correct_share * len(correct)))  # this many right ones may fall under it
    threshold = float(correct[allowed]) if allowed < len(correct) else float(correct[-1])
    return float(min(threshold, ceiling))


def false_loop_threshold(scores: np.ndarray, owners: np.ndarray, false_loop: np.ndarray,
                         max_false_loop_rate: float) -> float:
    """The lowest threshold (accepted = score >= threshold) at which at most ``max_false_loop_rate`` of the false-loop
    pairs have any hypothesis accepted: just above the best score of the (k + 1)-th highest-scored false loop, k =
    floor(rate x their number). ``owners``: each score's pair index; ``false_loop``: per pair. -inf when no false loop
    has a scored hypothesis (the rule then binds nothing)."""
    if not 0 <= max_false_loop_rate <= 1:
        raise ValueError(f"max_false_loop_rate must be in [0, 1], got {max_false_loop_rate}")
    loops = [pair for pair in np.unique(owners) if false_loop[pair]]
    best = np.sort([scores[owners == pair].max() for pair in loops])[::-1]
    allowed = int(np.floor(max_false_loop_rate * len(best)))  # this many false loops may pass
    if allowed >= len(best):
        return -np.inf
    return float(np.nextafter(best[allowed], np.inf))


def calibrate(checkpoint: str, data: list[str], out: str, max_false_accept_rate: float = 0.01, batch_size: int = 16,
              num_workers: int = 1, device: str = "cpu", pairs: list[str] | None = None, preset: str = "indoor",
              method: str = "temperature", max_kept: int = 100, use_svc: bool = False, cascade: str = "",
              max_pruned_correct: float = 0.005, max_false_loop_rate: float | None = None) -> dict:
    """Fit, measure and write; returns what was stored (and prints nothing). ``data``: dataset directories of
    labelled merged clouds; ``pairs``: pair folders whose front-end hypotheses are scored and pooled (pair_margins);
    both may be given, and are then pooled together. ``cascade``: an evidence-only checkpoint to carry as the
    model's cheap first stage (scoring.Cascade): it is calibrated by the same method on the same hypotheses of
    ``pairs``, and its ``prune_below`` is fitted there (prune_threshold: at most ``max_pruned_correct`` of the
    right hypotheses under it, and at most half the accept threshold). ``max_false_loop_rate`` (with ``pairs``): the
    accept threshold is also raised until at most that share of the false loops of ``pairs`` would be accepted
    (false_loop_threshold); None leaves the threshold to the false-accept rule alone."""
    from dpcr_ros import metrics
    from dpcr_ros.evaluate.merged_clouds import dataset_margins
    from dpcr_ros.evaluate.pairs import load_pair_list
    from dpcr_ros.calibration import TemperatureCalibration, fit_platt, fit_temperature
    from dpcr_ros.checkpoint import load_checkpoint, read_checkpoint, write_payload

    if method not in ("temperature", "platt"):
        raise DpcrError(f"calibration method must be temperature or platt, got {method!r}")
    model, _ = load_checkpoint(checkpoint, device)
    payload = read_checkpoint(checkpoint)
    cheap = None
    if cascade:
        if not pairs:
            raise DpcrError("calibrate --cascade fits the cascade on --pairs")
        cheap, cheap_payload = load_checkpoint(cascade, device)
        if cheap.config.geometry or not cheap.config.evidence.active:
            raise DpcrError(f"the cascade {cascade} is not an evidence-only model")
        if not model.config.evidence.active:
            raise DpcrError(f"{checkpoint} takes no evidence: a cascade needs the evidence of its hypotheses")
    parts_margins, parts_labels, sources = [], [], []
    if data:
        margins, labels, _, _ = dataset_margins(model, payload, data, "all", batch_size, num_workers, device)
        parts_margins.append(margins)
        parts_labels.append(labels)
        sources.append({"data": [files.data_name(d) for d in data], "merged_clouds": int(len(labels))})
    if pairs:
        loaded = [pair for folder in pairs for pair in load_pair_list(folder)]
        margins, labels, owners, cheap_margins = pair_margins(model, loaded, preset, max_kept, use_svc, device,
                                                              cheap)
        false_loop = np.array([pair.false_loop for pair in loaded], bool)
        parts_margins.append(margins)
        parts_labels.append(labels)
        sources.append({"pairs": [files.data_name(p) for p in pairs], "pair_count": len(loaded),
                        "false_loops": int(sum(p.false_loop for p in loaded)), "hypotheses": int(len(labels)),
                        "preset": preset, "max_kept": max_kept, "svc": use_svc})
    if not parts_margins:
        raise DpcrError("calibrate needs --data or --pairs")
    if max_false_loop_rate is not None and not pairs:
        raise DpcrError("calibrate --max-false-loop-rate fits on the false loops of --pairs")
    margins, labels = np.concatenate(parts_margins), np.concatenate(parts_labels)
    calibration = fit_platt(margins, labels) if method == "platt" else fit_temperature(margins, labels)
    before = calibration_figures(margins, labels, TemperatureCalibration())
    after = calibration_figures(margins, labels, calibration)
    scores = calibration.scores(margins)
    correct_accepted, threshold = metrics.accepted_at_false_accept_rate(scores, labels == 1, max_false_accept_rate)
    rule = ("the lowest calibrated score threshold (accepted = score >= threshold) at which at most "
            "max_false_accept_rate of the wrong samples (merged clouds, pooled hypotheses) are accepted")
    false_loop_rule = {}
    if max_false_loop_rate is not None:
        pair_scores = scores[len(labels) - len(owners):]  # the pairs' part comes last
        loop_threshold = false_loop_threshold(pair_scores, owners, false_loop, max_false_loop_rate)
        false_loop_rule = {"max_false_loop_rate": float(max_false_loop_rate), "false_loops": int(false_loop.sum()),
                           "false_accept_rule_threshold": float(threshold), "false_loop_rule_threshold": loop_threshold,
                           "binding": "false_loop" if loop_threshold > threshold else "false_accept"}
        threshold = max(float(threshold), loop_threshold)
        correct_accepted = float((scores[labels == 1] >= threshold).mean()) if (labels == 1).any() else 0.0
        rule += (", raised until at most max_false_loop_rate of the false-loop pairs have a hypothesis accepted")
    wrong = scores[labels != 1]
    fitted_on = {"sources": sources, "samples": int(len(labels)), "correct": int((labels == 1).sum()),
                 "wrong": int((labels != 1).sum()), "uncalibrated": before, "calibrated": after}
    payload["calibration"] = {**calibration.to_dict(), "fitted_on": fitted_on}
    payload["accept_threshold"] = float(threshold)
    payload["accept_threshold_fitted_on"] = {
        "max_false_accept_rate": float(max_false_accept_rate), "false_accept_rate": float((wrong >= threshold).mean()),
        "correct_accepted": float(correct_accepted), "sources": sources, **false_loop_rule, "rule": rule}
    if cheap is not None:
        pair_labels = parts_labels[-1]
        cheap_calibration = (fit_platt(cheap_margins, pair_labels) if method == "platt"
                             else fit_temperature(cheap_margins, pair_labels))
        cheap_scores = cheap_calibration.scores(cheap_margins)
        prune_below = prune_threshold(cheap_scores, pair_labels, max_pruned_correct, 0.5 * float(threshold))
        pruned = cheap_scores < prune_below
        payload["cascade"] = {
            "config": cheap.config.to_dict(), "state_dict": cheap_payload["state_dict"],
            "calibration": {**cheap_calibration.to_dict(), "fitted_on": {
                "sources": sources[-1:], "uncalibrated": calibration_figures(cheap_margins, pair_labels,
                                                                             TemperatureCalibration()),
                "calibrated": calibration_figures(cheap_margins, pair_labels, cheap_calibration)}},
            "prune_below": float(prune_below), "checkpoint": Path(cascade).name,
            "training_data": cheap_payload.get("training_data", {}),
            "prune_fitted_on": {"sources": sources[-1:], "max_pruned_correct": float(max_pruned_correct),
                                "correct_pruned": float(pruned[pair_labels == 1].mean()) if (pair_labels == 1).any()
                                else 0.0,
                                "wrong_pruned": float(pruned[pair_labels != 1].mean()) if (pair_labels != 1).any()
                                else 0.0,
                                "rule": "the highest calibrated cheap score under which at most max_pruned_correct "
                                        "of the right hypotheses fall, at most half the accept threshold"}}
    write_payload(out, payload)
    stored = {"calibration": payload["calibration"], "accept_threshold": payload["accept_threshold"],
              "accept_threshold_fitted_on": payload["accept_threshold_fitted_on"]}
    if cheap is not None:
        stored["cascade"] = {key: payload["cascade"][key] for key in ("prune_below", "prune_fitted_on")}
    return stored



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dpcr_ros.calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="the decision model to calibrate")
    parser.add_argument("--data", nargs="+", default=[],
                        help="dataset directories of labelled merged clouds from scenes the model never saw")
    parser.add_argument("--pairs", nargs="+", default=[],
                        help="pair folders (evaluate --pairs layout) the model never saw: their front-end "
                             "hypotheses are scored and pooled")
    parser.add_argument("--preset", choices=("indoor", "outdoor"), default="indoor",
                        help="front end and criterion of --pairs")
    parser.add_argument("--method", choices=("temperature", "platt"), default="temperature")
    parser.add_argument("--max-kept", type=int, default=100, help="hypotheses scored per pair of --pairs")
    parser.add_argument("--svc", action="store_true", help="SVC on for --pairs (off: as a node without viewpoints)")
    parser.add_argument("--cascade", default="", metavar="CHECKPOINT",
                        help="an evidence-only model to carry as the cheap first stage (calibrated and its pruning "
                             "threshold fitted on --pairs)")
    parser.add_argument("--max-pruned-correct", type=float, default=0.005,
                        help="share of the right hypotheses of --pairs the cascade may prune (default 0.005)")
    parser.add_argument("--out", required=True, help="the calibrated checkpoint to write (may be --checkpoint)")
    parser.add_argument("--max-false-accept-rate", type=float, default=0.01)
    parser.add_argument("--max-false-loop-rate", type=float, default=None,
                        help="also raise the accept threshold until at most this share of the false loops of "
                             "--pairs would be accepted (0: none of them); off by default")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        stored = calibrate(args.checkpoint, args.data, args.out, args.max_false_accept_rate, args.batch_size,
                           args.num_workers, args.device, args.pairs, args.preset, args.method, args.max_kept,
                           args.svc, args.cascade, args.max_pruned_correct, args.max_false_loop_rate)
    except (CheckpointError, DatasetError, DpcrError, ValueError) as error:
        print(f"calibrate: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(stored, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
