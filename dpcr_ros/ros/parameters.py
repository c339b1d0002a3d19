"""verifier_node's parameters: the one schema (name -> default, description, range, read-only) the node declares, the
config/verifier.yaml documents and the parameter table of docs/ROS_INTERFACE.md is generated from, and the readers
that turn parameter values into library objects (viewpoints, refinement settings).

    python -m dpcr_ros.ros.parameters            # the markdown table of every parameter (docs/ROS_INTERFACE.md)
"""

from __future__ import annotations

import dataclasses
import time
import sys
from typing import Any, Callable

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from dpcr_ros import presets
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import make_transform, quaternion_to_rotation
from dpcr_ros.ros.diagnostics import ERROR, WARN

VIEWPOINT_MODELS = ("none", "pinhole", "spherical")


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]


def _int_range(low: int, high: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=int(low), to_value=int(high), step=1)]


# name -> (default, description, range or None, read_only). Ranges are enforced by rclpy on every set, so an
# out-of-range value in a params file fails at start-up with the parameter's name, and at run time is refused.
PARAMETERS: dict[str, tuple[Any, str, Any, bool]] = {
    "preset": ("indoor", "Base configuration of features / SC2 / SVC: 'indoor' (RGB-D, 5 cm voxel) or 'outdoor' "
               "(LiDAR, 30 cm voxel)", None, True),
    "scorer": ("decision", "Hypothesis scorer: decision (the KPConv decision model) | inlier_count | icp_fitness | "
               "chamfer | lio_sam_fitness | kiss_slam_overlap. inlier_count, and a decision model that takes the "
               "front end's evidence, use the pair's FPFH correspondences; with given hypotheses the node computes "
               "them (FPFH time in latency_features_s / latency_matching_s). lio_sam_fitness and kiss_slam_overlap are LIO-SAM's and "
               "KISS-SLAM's own loop checks (ICP from the hypothesis, then the mean squared nearest-neighbour "
               "distance / the voxel overlap), 0.4-0.7 s a hypothesis on a LiDAR pair", None, True),
    "model_path": ("", "Decision model checkpoint (.pt); empty = the model shipped with the package for the preset "
                   "(indoor: decision_kpcnn.pt, outdoor: decision_kpcnn_outdoor.pt). Loaded and warmed up (one "
                   "batch of a synthetic pair scored) before the node logs ready, so the first pair is not slowed "
                   "by lazy initialisation", None, True),
    "fallback_scorer": ("", "Baseline used when the decision model cannot be loaded (inlier_count | icp_fitness | "
                        "chamfer | lio_sam_fitness | kiss_slam_overlap); empty = report the error on every pair "
                        "instead", None, True),
    "device": ("cpu", "Torch device for SC2 and the decision model: cpu | cuda (cuda falls back to cpu with a "
               "warning when absent)", None, True),
    "max_kept": (0, "Algorithm 1's m: hypotheses kept after SVC and scored; 0 = the preset's (100)",
                 _int_range(0, 10000), False),
    "score_threshold": (0.0, "Algorithm 1's early stop for the decision model (probability), never below the "
                        "accept threshold, so that an early stop is always an accept; 0 = at the accept threshold; "
                        "baselines always score all m", _float_range(0.0, 1.0), False),
    "accept_threshold": (0.0, "A pair is accepted when the selected score >= this: a probability for the decision "
                         "model; the baseline's own units otherwise (inlier count, ICP fitness, -chamfer m, -LIO-SAM "
                         "fitness m^2, KISS-SLAM overlap); 0 = the scorer's own: the model checkpoint's "
                         f"accept_threshold ({presets.UNCALIBRATED_ACCEPT_THRESHOLD} for one without), the stack's "
                         "gate for lio_sam_fitness (-0.3) and kiss_slam_overlap (0.4), "
                         f"{presets.UNCALIBRATED_ACCEPT_THRESHOLD} otherwise. The checkpoint's is written by python "
                         "-m dpcr_ros.calibrate; the value used is in every verdict's diagnostics",
                         _float_range(-1.0e6, 1.0e6), False),
    "voxel_size": (0.0, "Voxel grid edge in metres for features, SVC and scoring; 0 = the preset's (0.05 indoor, "
                   "0.30 outdoor)", _float_range(0.0, 10.0), True),
    "scale": (0.0, "Factor applied to the merged cloud before the decision model scores it; 0 = the checkpoint's "
              "own (the scale it was trained at: leave it, the shipped outdoor model is trained for LiDAR)",
              _float_range(0.0, 100.0), True),
    "refinement.enabled": (True, "Refine the selected hypothesis (coarse-to-fine point-to-plane ICP, open3d), score "
                           "the refined transform with the same scorer and publish it with its own score when it "
                           "scores at least the selection's minus score_margin and SVC checked it (so only with both "
                           "viewpoints); it never accepts a pair the selection's own score did not; the unrefined "
                           "selection stays in the diagnostics", None, True),
    "refinement.score_margin": (0.05, "The refined transform is published when its score is at least the "
                                "selection's minus this (scorer units; the selection is published otherwise)",
                                _float_range(0.0, 1.0e6), True),
    "refinement.require_svc": (True, "Publish a refinement only when SVC checked it (false: also without viewpoints; "
                               "at low overlap ICP then tends to slide the clouds into more overlap than they have)",
                               None, True),
    "refinement.lifts_accept": (False, "Let a published refinement's score alone accept a pair (false: the "
                                "selection's own score must reach accept_threshold too; ICP pulls even false loops "
                                "into agreement)", None, True),
    "svc.enabled": (True, "Run the sight-view constraint (needs both viewpoints; model 'none' switches it off)",
                    None, True),
    "hypotheses.generate": (False, "No hypotheses topic: generate hypotheses with FPFH + SC2 inside the node",
                            None, True),
    "hypotheses.max_count": (2000, "At most this many poses of a PoseArray are used (the best-ranked first)",
                             _int_range(1, 100000), True),
    "sync.slop": (0.0, "Seconds by which the stamps of source, target and hypotheses may differ; 0 = exact",
                  _float_range(0.0, 60.0), True),
    "sync.queue_size": (5, "Messages queued per input while waiting for partners (oldest dropped first)",
                        _int_range(1, 1000), True),
    "target.latched": (False, "Reuse the last target cloud (a map that changes rarely, relocalisation) for every "
                       "source", None, True),
    "frames.source": ("", "Expected frame_id of source clouds; empty = any", None, True),
    "frames.target": ("", "Expected frame_id of target clouds (and of the hypotheses); empty = any", None, True),
    "stale_stamp_limit": (0.0, "Seconds: pairs whose stamp is older than now minus this are refused (use_sim_time "
                          "aware); 0 = off",
                          _float_range(0.0, 86400.0), False),
    "pending_queue_size": (2, "Synchronised pairs waiting for the worker (oldest dropped when full)",
                           _int_range(1, 100), True),
    "publish_merged_cloud": (False, "Publish merged_cloud (selected transform applied, tag 1 source / 0 target)",
                             None, False),
    "diagnostics_period": (1.0, "Seconds between periodic input/model status messages on /diagnostics",
                           _float_range(0.05, 3600.0), True),
    "log.throttle_period": (2.0, "Seconds: a repeated warning (pairs dropped or refused for the same reason, "
                            "synchroniser drops) is logged at most once per period, with the count of those held "
                            "back", _float_range(0.0, 3600.0), True),
}
for _side in ("source", "target"):
    PARAMETERS.update({
        f"svc.{_side}.model": ("none", f"Sensor model of the {_side} cloud: none (unknown: SVC off) | pinhole | "
                               "spherical", None, True),
        f"svc.{_side}.pose": ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], f"Sensor pose in the {_side} cloud's frame: "
                              "[x, y, z, qx, qy, qz, qw] (m); identity = cloud in the sensor frame", None, True),
        f"svc.{_side}.fx": (585.0, "Pinhole focal length x, pixels", _float_range(1e-3, 1e5), True),
        f"svc.{_side}.fy": (585.0, "Pinhole focal length y, pixels", _float_range(1e-3, 1e5), True),
        f"svc.{_side}.cx": (320.0, "Pinhole principal point x, pixels", _float_range(-1e5, 1e5), True),
        f"svc.{_side}.cy": (240.0, "Pinhole principal point y, pixels", _float_range(-1e5, 1e5), True),
        f"svc.{_side}.width": (640, "Pinhole image width, pixels", _int_range(1, 100000), True),
        f"svc.{_side}.height": (480, "Pinhole image height, pixels", _int_range(1, 100000), True),
        f"svc.{_side}.azimuth_resolution_deg": (1.0, "Spherical bin width in azimuth, degrees",
                                                _float_range(0.01, 90.0), True),
        f"svc.{_side}.elevation_resolution_deg": (1.0, "Spherical bin height in elevation, degrees",
                                                  _float_range(0.01, 90.0), True),
    })


def declare(node, lifecycle: bool = False) -> None:
    """Declare every parameter on ``node`` with its description and range. A lifecycle node takes configure-time
    parameters while unconfigured, so none is read-only there (its on-set callback refuses them once configured)."""
    for name, (default, description, value_range, read_only) in PARAMETERS.items():
        descriptor = ParameterDescriptor(description=description, read_only=read_only and not lifecycle)
        if value_range is not None:
            if isinstance(value_range[0], FloatingPointRange):
                descriptor.floating_point_range = value_range
            else:
                descriptor.integer_range = value_range
        node.declare_parameter(name, default, descriptor)


def is_configure_time(name: str) -> bool:
    """Whether ``name`` is read only at start-up (configure), not per pair."""
    return PARAMETERS.get(name, (None, None, None, False))[3]


def refinement_settings(get: Callable[[str], Any]) -> dict:
    """The refinement.* parameters as RefinementConfig fields."""
    return {key: kind(get(f"refinement.{key}")) for key, kind in
            (("enabled", bool), ("score_margin", float), ("require_svc", bool), ("lifts_accept", bool))}


def viewpoint(get: Callable[[str], Any], side: str, model: str):
    """The svc.Viewpoint the svc.<side>.* parameters describe (``model`` pinhole or spherical; none: None).
    Raises ValueError / DpcrError for an unusable pose or intrinsics."""
    from dpcr_ros.svc import Viewpoint

    if model == "none":
        return None
    pose = np.asarray(get(f"svc.{side}.pose"), dtype=np.float64)
    if pose.shape != (7,):
        raise ValueError(f"svc.{side}.pose must be [x, y, z, qx, qy, qz, qw], got {pose.tolist()}")
    pose = make_transform(quaternion_to_rotation(pose[3:]), pose[:3])
    if model == "pinhole":
        fx, fy, cx, cy = (float(get(f"svc.{side}.{key}")) for key in ("fx", "fy", "cx", "cy"))
        return Viewpoint.pinhole(pose, fx, fy, cx, cy, int(get(f"svc.{side}.width")), int(get(f"svc.{side}.height")))
    return Viewpoint.spherical(pose, float(get(f"svc.{side}.azimuth_resolution_deg")),
                               float(get(f"svc.{side}.elevation_resolution_deg")))


@dataclasses.dataclass
class Configuration:
    """What the configure-time parameters make: the VerifierConfig, the viewpoints, the scorer (the decision model
    loaded and warmed up) and the input settings, with the problems met on the way as (level, message)."""

    preset: str
    config: Any
    source_viewpoint: Any
    target_viewpoint: Any
    scorer: Any
    scorer_name: str
    scorer_error: str | None
    generate: bool
    max_poses: int
    expected_frames: dict
    latched: bool
    sync_slop_s: float
    sync_queue_size: int
    pending_size: int
    problems: list

    @property
    def svc_active(self) -> bool:
        return self.config.use_svc and self.source_viewpoint is not None and self.target_viewpoint is not None

    def summary(self) -> str:
        mode = "generating hypotheses (FPFH + SC2)" if self.generate else "verifying hypotheses from 'hypotheses'"
        return (f"scorer {self.scorer_name}, preset {self.preset}, voxel {self.config.features.voxel_m} m, "
                f"m = {self.config.max_kept}, SVC {'on' if self.svc_active else 'off'}, "
                f"refinement {'on' if self.config.refinement.enabled else 'off'}, {mode}, "
                f"target {'latched' if self.latched else 'synchronised'}")


def configure(get: Callable[[str], Any], logger) -> Configuration:
    """The configuration the parameters (``get(name)``) describe. Nothing raises: an unusable value is replaced (a
    choice by its first option, a viewpoint by none) and reported in ``problems``, each also logged."""
    problems: list[tuple[int, str]] = []

    def problem(level: int, message: str) -> None:
        problems.append((level, message))
        if level == ERROR:  # one call site per severity (rclpy)
            logger.error(message)
        else:
            logger.warning(message)

    def choice(name: str, allowed: tuple[str, ...]) -> str:
        value = str(get(name))
        if value not in allowed:
            problem(ERROR, f"parameter {name}={value!r} is not one of {list(allowed)}; using {allowed[0]!r}")
            return allowed[0]
        return value

    preset = choice("preset", presets.PRESETS)
    device = choice("device", ("cpu", "cuda"))
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            problem(WARN, "device 'cuda' requested but torch sees no CUDA device; using cpu")
            device = "cpu"
    config = presets.verifier_config(preset, float(get("voxel_size")), 0, device, bool(get("svc.enabled")),
                                     refinement_settings(get))
    views = []
    for side in ("source", "target"):
        try:
            views.append(viewpoint(get, side, choice(f"svc.{side}.model", VIEWPOINT_MODELS)))
        except (ValueError, DpcrError) as error:
            problem(ERROR, f"{side} viewpoint unusable ({error}); SVC is off")
            views.append(None)
    refinement = config.refinement
    if refinement.enabled and refinement.require_svc and not (config.use_svc and None not in views):
        # its result could never be published without SVC's check: spare the pair its ICP (0.3-4 s)
        config = dataclasses.replace(config, refinement=dataclasses.replace(refinement, enabled=False))
        logger.info("refinement off: it needs SVC (both viewpoints) unless refinement.require_svc is false")
    began = time.perf_counter()
    loaded = presets.load_scorer(choice("scorer", presets.SCORERS), config, preset, str(get("model_path")) or None,
                                 config.device, float(get("scale")), str(get("fallback_scorer")))
    load_s = time.perf_counter() - began
    for severity, message in loaded.problems:
        problem(ERROR if severity == "error" else WARN, message)
    if presets.is_decision_model(loaded.scorer):  # warmed up before "ready": the first pair is as fast as the rest
        cascade = loaded.scorer.cascade
        logger.info(f"decision model {loaded.scorer.metadata['path']} loaded in {load_s:.2f} s and warmed up in "
                    f"{loaded.scorer.warm_up():.2f} s"
                    + ("" if cascade is None else f"; its cascade scores without the network every hypothesis "
                       f"whose evidence-only score is under {cascade.prune_below:.3g}"))
    return Configuration(
        preset=preset, config=config, source_viewpoint=views[0], target_viewpoint=views[1], scorer=loaded.scorer,
        scorer_name=loaded.name, scorer_error=loaded.error, generate=bool(get("hypotheses.generate")),
        max_poses=int(get("hypotheses.max_count")),
        expected_frames={"source": get("frames.source"), "target": get("frames.target")},
        latched=bool(get("target.latched")), sync_slop_s=float(get("sync.slop")),
        sync_queue_size=int(get("sync.queue_size")), pending_size=int(get("pending_queue_size")), problems=problems)


def _range_text(value_range) -> str:
    if value_range is None:
        return ""
    bound = value_range[0]
    return f"{bound.from_value:g}-{bound.to_value:g}"


def markdown_table() -> str:
    """Every parameter as a markdown table: name ((rt): can be changed while the node runs), default, range,
    meaning; docs/ROS_INTERFACE.md holds it (test_parameters checks that it is this table)."""
    lines = ["| parameter | default | range | meaning |", "|---|---|---|---|"]
    for name, (default, description, value_range, read_only) in PARAMETERS.items():
        shown = '""' if default == "" else str(default).lower() if isinstance(default, bool) else str(default)
        text = description.replace("|", "\\|")  # a markdown cell
        lines.append(f"| `{name}`{'' if read_only else ' (rt)'} | {shown} | {_range_text(value_range)} | {text} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())
    sys.exit(0)
