"""The decision model on registration pairs: one front-end hypothesis list per pair (pipeline.Verifier), every
scorer selecting from the same list (the decision model by Algorithm 1, the baselines, the SLAM stacks' gates as
the stacks run them), and the figures of each: RR, RE / TE, Top-m RR, pooled ROC-AUC and kept at 1 % false
accepts, calibration, and what each accept threshold lets through."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from dpcr_ros.calibration import TemperatureCalibration
from dpcr_ros.errors import DpcrError
from dpcr_ros.scoring import DecisionScorer
from dpcr_ros.selection import choose



def load_pair_list(path: str | os.PathLike, min_overlap: float = 0.0) -> list:
    """The pairs ``evaluate --pairs`` judges: any spec data.pairs reads (a folder, a recipe), as a list, with viewpoints
    only where a pair has its own (SVC runs on exact views, never on guesses). ``min_overlap``: keep pairs with at
    least this overlap (unknown overlap only at 0)."""
    from dpcr_ros.data import pairs

    return list(pairs(path, min_overlap=min_overlap, group_viewpoints=False))


class _Capturing:
    """A scorer that remembers the (voxelised source, target, correspondences) it was given, then delegates."""

    def __init__(self, inner):
        self.inner, self.name, self.clouds = inner, inner.name, None
        self.needs_correspondences = getattr(inner, "needs_correspondences", False)

    def for_pair(self, source, target, correspondences=None):
        self.clouds = (source, target, correspondences)
        self.pair_scorer = self.inner.for_pair(source, target, correspondences)
        return self.pair_scorer


# a stack's gate checks one candidate, the front end's first hypothesis; as scorers, the stacks' checks
# (ICP first: ~0.4-0.7 s a hypothesis on a LiDAR pair) rank only the first GATE_RANKED kept hypotheses
GATE_RANKED = 10


def evaluate_pairs(decision: DecisionScorer, pairs: list, max_kept: int, use_svc: bool, device: str,
                   refinement=None, preset: str = "indoor") -> dict:
    """Every scorer selects from the same SC2 hypotheses of each pair; returns per-scorer figures. With
    ``refinement`` (a refinement.RefinementConfig), the decision model's Algorithm 1 choice is also refined and
    re-scored by the same pair scorer, as pipeline.Verifier does, and reported as its own row
    ("<model> + refinement": the published transform and score) beside the unrefined one.

    ``preset`` outdoor: the outdoor front end (30 cm voxel), KITTI's criterion (5 deg / 60 cm), and as baselines
    the LiDAR SLAM stacks' own checks (scorers.stack_gates), twice each: as
    scorers ranking the m hypotheses, and as the stacks run them ("... gate" rows): ICP from the front end's first
    hypothesis, the refined pose published, accepted by the stack's own rule. As scorers they rank only the first
    GATE_RANKED hypotheses SVC keeps (their ICP makes them slow)."""
    from dpcr_ros import metrics, presets
    from dpcr_ros.pipeline import Verifier
    from dpcr_ros.selection import select_hypothesis
    from dpcr_ros.svc import SightViewConstraint

    config = dataclasses.replace(presets.verifier_config(preset, max_kept=max_kept, device=device, use_svc=use_svc,
                                                         refinement={"enabled": False}),
                                 score_threshold=float("inf"))  # score all m; Algorithm 1 replayed below
    refined_name = f"{decision.name} + refinement" if refinement is not None else None
    baselines = ("inlier_count", "lio_sam_fitness", "kiss_slam_overlap") if preset == "outdoor" else \
        ("inlier_count", "icp_fitness", "chamfer")
    scorers = [decision] + [presets.make_scorer(name, config, preset) for name in baselines]
    gates = [scorer for scorer in scorers if getattr(scorer, "accept_threshold", None) is not None]
    criterion = presets.criterion(preset)
    gate_names = {f"{gate.name} gate": gate for gate in gates}
    # a calibrated model is also reported as it was before calibration, from the same scores (no second scoring)
    calibrated = not decision.model.calibration.is_identity
    uncalibrated = f"{decision.name} (uncalibrated)" if calibrated else None
    decision_names = {decision.name, uncalibrated} - {None}
    names = ([scorer.name for scorer in scorers] + ([uncalibrated] if calibrated else [])
             + ([refined_name] if refined_name else []) + list(gate_names))
    results = {name: {"transforms": [], "seconds": [], "scores": [], "labels": [], "selected": []} for name in names}
    accept_thresholds = {decision.name: presets.own_accept_threshold(decision)}
    accept_thresholds.update({name: float("nan") for name in gate_names})  # the gates decide themselves
    if calibrated:
        accept_thresholds[uncalibrated] = presets.UNCALIBRATED_ACCEPT_THRESHOLD
    if refined_name is not None:
        accept_thresholds[refined_name] = accept_thresholds[decision.name]
    hypotheses_per_pair, front_end_s = [], []
    from tqdm import tqdm

    for pair in tqdm(pairs, desc="pairs", unit="pair"):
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
            kept = min(max_kept, GATE_RANKED) if scorer in gates else max_kept
            selection = select_hypothesis(hypotheses, scorer.for_pair(*capture.clouds), svc, kept, float("inf"))
            selections[scorer.name] = (selection, time.perf_counter() - began)
        if uncalibrated is not None:  # the same model's scores before its calibration (monotone: same ranking)
            selection = verdict.selection
            scores = np.full(len(selection.scores), np.nan)
            scored = np.isfinite(selection.scores)
            margins = decision.model.calibration.margins(selection.scores[scored])
            scores[scored] = TemperatureCalibration().scores(margins)
            selections[uncalibrated] = (dataclasses.replace(selection, scores=scores), selections[decision.name][1])
        if refined_name is not None:
            _refine_choice(results[refined_name], verdict, capture, hypotheses, pair, refinement, criterion,
                           selections[decision.name][1], config.use_svc, config.svc, accept_thresholds[decision.name])
        for name, gate in gate_names.items():
            _stack_gate(results[name], gate, capture, hypotheses, pair, criterion)
        for name, (selection, seconds) in selections.items():
            # the decision model's Algorithm 1 replayed, its early stop at its accept threshold (pipeline.py)
            chosen = (choose(selection.scores, selection.kept_indices, accept_thresholds[name])
                      if name in decision_names else selection.index)
            entry = results[name]
            entry["transforms"].append(None if chosen is None else hypotheses[chosen])
            entry["seconds"].append(seconds)
            scored = np.isfinite(selection.scores)
            entry["scores"].append(selection.scores[scored])
            # a false loop has no correct hypothesis: whatever is accepted of it is a false accept
            labels = (np.zeros(int(scored.sum()), bool) if getattr(pair, "false_loop", False)
                      else criterion.labels(hypotheses[scored], pair.transform_gt))
            entry["labels"].append(labels)
            entry["selected"].append({"score": float("nan") if chosen is None else float(selection.scores[chosen]),
                                      "correct": chosen is not None and not getattr(pair, "false_loop", False)
                                      and bool(criterion.labels(hypotheses[chosen][None], pair.transform_gt)[0])})
    # RR and Top-m RR over the pairs that overlap; false loops are counted by what is accepted of them
    real = [k for k, pair in enumerate(pairs) if not getattr(pair, "false_loop", False)]
    transforms_gt = [pairs[k].transform_gt for k in real]
    overlaps = np.array([pairs[k].overlap for k in real])
    report = {"pairs": len(pairs), "false_loops": len(pairs) - len(real), "criterion": criterion.describe(),
              "max_kept": max_kept, "svc": use_svc,
              "top_m_rr": metrics.top_m_recall([hypotheses_per_pair[k] for k in real], transforms_gt, max_kept,
                                               criterion) if real else float("nan"),
              # SC2's first hypothesis (the front end's own choice, before SVC)
              "sc2_first_rr": float(np.mean([len(hypotheses_per_pair[k]) > 0 and bool(criterion.labels(
                  hypotheses_per_pair[k][:1], pairs[k].transform_gt)[0]) for k in real])) if real else float("nan"),
              "front_end_s_per_pair": float(np.mean(front_end_s)), "scorers": {}}
    if refined_name is not None:
        report["refinement"] = _refinement_counts(results[decision.name], results[refined_name], refinement)
    for name, entry in results.items():
        if name in accept_thresholds:
            report["scorers"].setdefault(name, {}).update(_accept_figures(
                entry, real, overlaps, accept_thresholds[name], len(pairs)))
        entry["transforms"] = [entry["transforms"][k] for k in real]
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
        if name in decision_names and len(scores):  # probabilities: how well calibrated, pooled
            figures["ece"] = metrics.expected_calibration_error(scores, labels)
            figures["reliability"] = {key: value.tolist() for key, value in
                                      metrics.reliability_bins(scores, labels).items()}
            figures["pooled"] = {"scores": scores, "labels": labels}  # for the diagram; dropped before writing
        report["scorers"][name] = {**report["scorers"].get(name, {}), **figures}
    return report


def _refine_choice(entry: dict, verdict, capture: _Capturing, hypotheses: np.ndarray, pair, refinement, criterion,
                   scoring_s: float, use_svc: bool, svc_config, accept_threshold: float) -> None:
    """The decision model's Algorithm 1 choice, refined and re-scored by its own pair scorer and published or not
    by the Verifier's policy (refinement.refine_and_check, SVC included when it runs), appended to ``entry``."""
    from dpcr_ros.refinement import refine_and_check
    from dpcr_ros.svc import SightViewConstraint

    began = time.perf_counter()
    chosen = choose(verdict.selection.scores, verdict.selection.kept_indices, accept_threshold)
    transform, score, published = None, float("nan"), False
    if chosen is not None:
        source, target = capture.clouds[:2]
        unrefined_score = float(verdict.selection.scores[chosen])
        svc = (SightViewConstraint(source, target, pair.source_viewpoint, pair.target_viewpoint, svc_config)
               if use_svc and pair.source_viewpoint is not None and pair.target_viewpoint is not None else None)
        result = refine_and_check(source, target, hypotheses[chosen], unrefined_score, refinement,
                                  capture.pair_scorer, svc)
        published = result.published
        transform, score = (result.transform, result.score) if published else (hypotheses[chosen], unrefined_score)
        if published and not refinement.lifts_accept:  # the score the Verifier's accept is decided on
            score = min(score, unrefined_score)
    false_loop = getattr(pair, "false_loop", False)
    entry["transforms"].append(transform)
    entry["seconds"].append(scoring_s + time.perf_counter() - began)
    scored = np.isfinite(verdict.selection.scores)  # the pooled figures are the same hypotheses' as the model's
    entry["scores"].append(verdict.selection.scores[scored])
    entry["labels"].append(np.zeros(int(scored.sum()), bool) if false_loop
                           else criterion.labels(hypotheses[scored], pair.transform_gt))
    entry["selected"].append({"score": score, "published": published, "correct": transform is not None
                              and not false_loop and bool(criterion.labels(transform[None], pair.transform_gt)[0])})


def _stack_gate(entry: dict, gate, capture: _Capturing, hypotheses: np.ndarray, pair, criterion) -> None:
    """A LiDAR SLAM stack's loop check on the pair, as the stack runs it: ICP from the front end's first
    hypothesis (the stack's candidate), that refined pose published, accepted by the stack's own rule; appended to
    ``entry``. Pooled figures: the gate's score of the refined pose of each of the first m hypotheses is not
    computed here (that is the scorer row); this row pools its one candidate."""
    began = time.perf_counter()
    false_loop = getattr(pair, "false_loop", False)
    transform, score, accepted = None, float("nan"), False
    if len(hypotheses):
        pair_scorer = gate.for_pair(*capture.clouds[:2])
        transform, score = pair_scorer.check(hypotheses[0])  # one ICP: its pose and the stack's score of it
        score = float(score)
        accepted = gate.accepts(score)
    correct = transform is not None and not false_loop and bool(criterion.labels(transform[None],
                                                                                  pair.transform_gt)[0])
    entry["transforms"].append(transform)
    entry["seconds"].append(time.perf_counter() - began)
    entry["scores"].append(np.array([score]) if transform is not None else np.zeros(0))
    entry["labels"].append(np.array([correct]) if transform is not None else np.zeros(0, bool))
    entry["selected"].append({"score": score, "accepted": accepted, "correct": correct})


def _refinement_counts(unrefined: dict, refined: dict, refinement) -> dict:
    """Pairs whose selection refinement turned correct / wrong, and how often the refined transform was published."""
    before = np.array([s["correct"] for s in unrefined["selected"]], bool)
    after = np.array([s["correct"] for s in refined["selected"]], bool)
    return {"config": dataclasses.asdict(refinement), "published": int(sum(s["published"] for s in refined["selected"])),
            "wrong_to_correct": int((~before & after).sum()), "correct_to_wrong": int((before & ~after).sum())}


# bands of a pair's overlap for the accept figures (3DMatch-like, 3DLoMatch-like, below)
ACCEPT_BANDS = {">= 0.25": (0.25, np.inf), "0.10 - 0.25": (0.10, 0.25), "< 0.10": (-np.inf, 0.10)}


def _accept_figures(entry: dict, real: list[int], overlaps: np.ndarray, threshold: float, pairs: int) -> dict:
    """What one accept threshold lets through, per pair's selected hypothesis: correct selections accepted by band
    of overlap, wrong selections accepted (share of all pairs), false loops accepted."""
    selected = entry["selected"]
    # NaN (nothing selected) is never accepted; a stack's gate says itself ("accepted")
    accepted = np.array([s["accepted"] if "accepted" in s else s["score"] >= threshold for s in selected])
    correct = np.array([s["correct"] for s in selected])
    is_real = np.zeros(len(selected), bool)
    is_real[real] = True
    bands = {}
    for band, (low, high) in ACCEPT_BANDS.items():
        chosen = np.zeros(len(selected), bool)
        chosen[real] = (overlaps >= low) & (overlaps < high)
        bands[band] = {"pairs": int(chosen.sum()), "correct_selected": int((chosen & correct).sum()),
                       "correct_accepted": int((chosen & correct & accepted).sum())}
    return {"accept_threshold": threshold, "accepted_by_band": bands,
            "wrong_selections_accepted": int((is_real & ~correct & accepted).sum()),
            "false_loops_accepted": int((~is_real & accepted).sum()), "pairs_for_accepts": pairs}
