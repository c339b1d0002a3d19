"""The one way from options to a verifier: a VerifierConfig, a scorer and the accept threshold, for the node, the
``register`` CLI, ``evaluate``, the demo and the KISS-SLAM gate alike.

    config = presets.verifier_config("outdoor", voxel_m=0.0, max_kept=0, use_svc=True)
    scorer = presets.make_scorer("decision", config, "outdoor")               # the preset's shipped model
    config = presets.with_thresholds(config, scorer, accept_threshold=0.0, score_threshold=0.0)

Options mean the same everywhere: 0 for ``voxel_m`` / ``max_kept`` is the preset's; ``accept_threshold`` 0 is the
scorer's own (a decision checkpoint's stored threshold, the SLAM stack's gate for its check); ``score_threshold``
is Algorithm 1's early stop for the decision model, never below the accept threshold (pipeline.VerifierConfig);
rule-based scores are not probabilities, so a baseline scores all m and takes the best. Every shipped threshold
lives in its checkpoint (written by ``python -m dpcr_ros.calibrate``); ``UNCALIBRATED_ACCEPT_THRESHOLD`` is only
for a decision checkpoint that stores none.
"""

from __future__ import annotations

import dataclasses
import math

from dpcr_ros.errors import DpcrError

PRESETS = ("indoor", "outdoor")
# the accept threshold of a decision checkpoint that stores none (one trained but never calibrated): its softmax's
# argmax, the paper's decision rule; every shipped checkpoint stores its own, fitted by python -m dpcr_ros.calibrate
UNCALIBRATED_ACCEPT_THRESHOLD = 0.5
# the scorers Algorithm 1 can select with; the rule-based ones and the SLAM stacks' loop checks are the baselines
SCORERS = ("decision", "inlier_count", "icp_fitness", "chamfer", "lio_sam_fitness", "kiss_slam_overlap")
BASELINES = SCORERS[1:]


def verifier_config(preset: str = "indoor", voxel_m: float = 0.0, max_kept: int = 0, device: str = "cpu",
                    use_svc: bool = True, refinement: dict | None = None):
    """The preset's VerifierConfig with the options applied: ``voxel_m`` > 0 scales FPFH and the refinement's ICP
    to that voxel; ``max_kept`` > 0 sets m; ``refinement``: RefinementConfig fields to change (e.g. enabled)."""
    from dpcr_ros.features import FeatureConfig
    from dpcr_ros.pipeline import VerifierConfig
    from dpcr_ros.refinement import RefinementConfig

    if preset not in PRESETS:
        raise DpcrError(f"unknown preset {preset!r} (use one of {PRESETS})")
    config = VerifierConfig.outdoor() if preset == "outdoor" else VerifierConfig.indoor()
    changes: dict = {"device": device, "use_svc": bool(use_svc)}
    refined = config.refinement
    if voxel_m:
        if not (math.isfinite(voxel_m) and voxel_m > 0):
            raise DpcrError(f"the voxel must be a distance > 0 m, got {voxel_m}")
        changes["features"] = FeatureConfig.for_voxel(voxel_m, config.features.max_correspondences)
        refined = RefinementConfig.for_voxel(voxel_m)
    if max_kept:
        changes["max_kept"] = int(max_kept)
    changes["refinement"] = dataclasses.replace(refined, **(refinement or {}))
    return dataclasses.replace(config, **changes)


def criterion(preset: str = "indoor"):
    """The preset's registration criterion: KITTI's 5 deg / 60 cm outdoors, 3DMatch's 15 deg / 30 cm indoors."""
    from dpcr_ros import metrics

    return metrics.RegistrationCriterion.kitti() if preset == "outdoor" else metrics.RegistrationCriterion()


def make_scorer(name: str, config, preset: str = "indoor", model_path=None, device: str = "cpu",
                scale: float = 0.0):
    """The scorer called ``name`` (SCORERS) for pairs verified with ``config``: a baseline with its distances set
    by the config's voxel, or the decision model of ``model_path`` (None / empty: the preset's shipped model;
    ``scale`` > 0 overrides the checkpoint's merged-cloud scale, for experiments). Loading a model may raise
    errors.CheckpointError."""
    from dpcr_ros.scorers import baselines, stack_gates

    if name not in SCORERS:
        raise DpcrError(f"unknown scorer {name!r} (use one of {SCORERS})")
    voxel_m = config.features.voxel_m
    if name == "lio_sam_fitness":
        return stack_gates.LioSamFitnessScorer()
    if name == "kiss_slam_overlap":
        return stack_gates.KissSlamOverlapScorer()
    if name == "inlier_count":
        return baselines.InlierCountScorer(inlier_threshold_m=config.sc2.inlier_threshold)
    if name == "icp_fitness":
        return baselines.ICPFitnessScorer(max_correspondence_m=2.0 * voxel_m)
    if name == "chamfer":
        return baselines.ChamferScorer(truncation_m=2.0 * voxel_m)
    from dpcr_ros.checkpoint import default_model_path
    from dpcr_ros.scoring import load_decision_model  # only when asked: it loads torch's model

    scorer = load_decision_model(model_path or default_model_path(preset), device)
    if scale > 0:
        # the checkpoint records the scale it was trained at; overriding it is for experiments
        scorer.model.config = dataclasses.replace(scorer.model.config, scale=float(scale))
    return scorer


@dataclasses.dataclass
class LoadedScorer:
    """What ``load_scorer`` gives: the scorer (None: none could be made), its name ("<baseline> (fallback)" when the
    model did not load), the error every pair is refused with when there is no scorer, and start-up problems as
    (severity "warning" / "error", message)."""

    scorer: object | None
    name: str
    error: str | None = None
    problems: list = dataclasses.field(default_factory=list)


def load_scorer(name: str, config, preset: str = "indoor", model_path=None, device: str = "cpu", scale: float = 0.0,
                fallback: str = "") -> LoadedScorer:
    """make_scorer with the node's model-file policy: a decision model that cannot be loaded (missing, truncated,
    corrupt, not a checkpoint) is replaced by the ``fallback`` baseline (a warning), or, without one, leaves no
    scorer and an error naming the path (every pair is then refused with it); nothing raises."""
    if name != "decision":
        return LoadedScorer(make_scorer(name, config, preset), name)
    try:
        return LoadedScorer(make_scorer(name, config, preset, model_path, device, scale), name)
    except Exception as error:  # noqa: BLE001 - a broken model file must not stop its host
        from dpcr_ros.checkpoint import default_model_path

        path = model_path or str(default_model_path(preset))
        message = f"cannot load the decision model from {path}: {type(error).__name__}: {error}"
        if fallback in BASELINES:
            return LoadedScorer(make_scorer(fallback, config, preset), f"{fallback} (fallback)", None,
                                [("warning", f"{message}; verifying with the fallback scorer {fallback}")])
        if fallback:
            message += f" (fallback_scorer {fallback!r} is not one of {list(BASELINES)})"
        return LoadedScorer(None, name, message, [("error", message + "; every pair will be refused until the node "
                                                    "is restarted (or cleaned up and configured again) with a valid "
                                                    "model_path or a fallback_scorer")])


def own_accept_threshold(scorer) -> float:
    """The scorer's own accept threshold: a SLAM stack's gate (its ``accept_threshold``), a decision checkpoint's
    stored one; else UNCALIBRATED_ACCEPT_THRESHOLD (for a rule-based baseline, in its own units: set one that
    means something, e.g. an inlier count)."""
    own = getattr(scorer, "accept_threshold", None)
    if own is None:
        own = getattr(scorer, "metadata", {}).get("accept_threshold")
    return float(own) if own is not None else UNCALIBRATED_ACCEPT_THRESHOLD


def has_own_threshold(scorer) -> bool:
    """Whether an accept decision of ``scorer`` means something without a threshold given: the decision model's
    (a probability) or a SLAM stack's own gate."""
    return is_decision_model(scorer) or getattr(scorer, "accept_threshold", None) is not None


def is_decision_model(scorer) -> bool:
    """Whether ``scorer`` gives the decision model's calibrated probabilities (scoring.DecisionScorer)."""
    from dpcr_ros.scoring import DecisionScorer

    return getattr(scorer, "name", None) == DecisionScorer.name


def with_thresholds(config, scorer, accept_threshold: float = 0.0, score_threshold: float = 0.0):
    """``config`` with the accept threshold (``accept_threshold``, 0: the scorer's own) and Algorithm 1's early stop
    (the decision model: ``score_threshold``, raised to the accept threshold by the config; a baseline: none)."""
    accept = float(accept_threshold) if accept_threshold else own_accept_threshold(scorer)
    stop = float(score_threshold) if is_decision_model(scorer) else math.inf
    return dataclasses.replace(config, accept_threshold=accept, score_threshold=stop)
