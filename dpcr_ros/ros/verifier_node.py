"""verifier_node: Decision PCR as a ROS 2 node, a thin adapter over dpcr_ros.pipeline.Verifier.

Inputs (relative, remappable names): ``source_cloud``, ``target_cloud`` (sensor_msgs/PointCloud2, sensor-data QoS,
overridable by ``qos_overrides.*`` parameters) and ``hypotheses`` (geometry_msgs/PoseArray in the target frame; pose i
maps source points into the target frame; rank order of the front end). The three are paired by header stamp
(sync.py); with ``target.latched`` the last target cloud is reused for every source; with ``hypotheses.generate``
there is no hypotheses topic and FPFH + SC2 run inside.

Outputs per verified pair: ``selected_transform`` (TransformStamped, frame = target, child = source, stamp of the
inputs), ``selected_pose`` and, when accepted, ``accepted_pose`` (PoseWithCovarianceStamped with the inputs' stamp,
covariance from the confidence and the fit: covariance.py), ``confidence`` (Float32), ``accepted`` (Bool),
``hypothesis_scores`` (Float32MultiArray, one per input hypothesis, NaN where not scored), optional ``merged_cloud``
(PointCloud2 with a ``tag`` field) and a status on ``/diagnostics`` that says why (counts, best score, latency per
stage, stamp skew, consecutive rejections, reason).

Threading: subscription callbacks only convert stamps and feed the synchroniser; verification runs on a worker
thread that takes pairs from a bounded queue (oldest dropped when full), so the executor keeps serving messages
while a pair is verified. Bad input (malformed clouds, broken poses, frame mismatches, stale or unpaired stamps, a
missing or corrupt model file) costs only the pair it came with: a diagnostics status each, and a log line
throttled per kind of refusal (WarningThrottle). On SIGINT / SIGTERM the running verification is cancelled at its
next batch and the process exits 0 within about a second (run_node). The same server runs as a lifecycle node in
verifier_lifecycle_node.py (_VerifierServer is shared).

Model file policy: if the decision model cannot be loaded at start-up, the node logs an ERROR naming the path, keeps
running, and answers each pair with an ERROR diagnostics status (and no transform); set ``fallback_scorer`` to a
baseline name to verify with that baseline instead (diagnostics then say WARN, naming both).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions, install_signal_handlers
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Bool, Float32, Float32MultiArray, MultiArrayDimension

from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.covariance import verdict_covariance
from dpcr_ros.errors import DpcrError, VerificationCancelled
from dpcr_ros.geometry import make_transform, quaternion_to_rotation, transform_points
from dpcr_ros import presets
from dpcr_ros.presets import BASELINES, SCORERS
from dpcr_ros.ros.conversions import (format_stamp, hypotheses_from_pose_array, ns_to_stamp,
                                      pose_with_covariance_to_msg, stamp_to_ns, transform_to_msg)
from dpcr_ros.ros.pointcloud2 import cloud_from_msg, cloud_to_msg
from dpcr_ros.ros.sync import Drop, Match, StampSynchronizer

NODE_NAME = "verifier_node"
VIEWPOINT_MODELS = ("none", "pinhole", "spherical")
SOURCE, TARGET, HYPOTHESES = "source", "target", "hypotheses"

# Levels as ints (the message constants are 1-byte bytes objects).
_OK, _WARN, _ERROR = (ord(DiagnosticStatus.OK), ord(DiagnosticStatus.WARN), ord(DiagnosticStatus.ERROR))


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]


def _int_range(low: int, high: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=int(low), to_value=int(high), step=1)]


# name -> (default, description, range or None, read_only). Ranges are enforced by rclpy on every set, so an
# out-of-range value in a params file fails at start-up with the parameter's name, and at run time is refused.
_PARAMETERS: dict[str, tuple[Any, str, Any, bool]] = {
    "preset": ("indoor", "Base configuration of features / SC2 / SVC: 'indoor' (RGB-D, 5 cm voxel) or 'outdoor' "
               "(LiDAR, 30 cm voxel)", None, True),
    "scorer": ("decision", "Hypothesis scorer: decision (the KPConv decision model) | inlier_count | icp_fitness | "
               "chamfer | lio_sam_fitness | kiss_slam_overlap (the LIO-SAM / KISS-SLAM loop checks)", None, True),
    "model_path": ("", "Decision model checkpoint (.pt); empty = the model shipped with the package for the preset "
                   "(indoor: decision_kpcnn.pt, outdoor: decision_kpcnn_outdoor.pt)", None, True),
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
                         f"{presets.UNCALIBRATED_ACCEPT_THRESHOLD} otherwise", _float_range(-1.0e6, 1.0e6), False),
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
    "target.latched": (False, "Reuse the last target cloud (a map that changes rarely) for every source", None,
                       True),
    "frames.source": ("", "Expected frame_id of source clouds; empty = any", None, True),
    "frames.target": ("", "Expected frame_id of target clouds (and of the hypotheses); empty = any", None, True),
    "stale_stamp_limit": (0.0, "Seconds: pairs whose stamp is older than now minus this are refused; 0 = off",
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
    _PARAMETERS.update({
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


# Refusals by kind: one throttled log key and one /diagnostics counter each.
BAD_INPUT, STALE_STAMP, WORKER_BUSY, NO_MODEL, INTERNAL_ERROR = (
    "bad_input", "stale_stamp", "worker_busy", "no_model", "internal_error")
REFUSAL_KINDS = (BAD_INPUT, STALE_STAMP, WORKER_BUSY, NO_MODEL, INTERNAL_ERROR)
SYNC_DROPS = "sync_drops"

# Seconds a shutdown waits for the running verification to end at its next batch (VerificationCancelled); a
# verification still inside one long native call after that is left behind and the process exits 0 without it.
SHUTDOWN_GRACE_S = 0.6


@dataclass
class _Pair:
    """A synchronised set waiting for the worker."""

    match: Match
    received_s: float  # time.monotonic() when the set completed


class WarningThrottle:
    """At most one log line per key and ``period_s``; the lines held back are counted and named in the next line
    of that key (or by ``flush`` once the period is over), so a flood of drops is a few lines with counts."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last_logged_s: dict[str, float] = {}
        self._held = collections.Counter()
        self.held_total = 0

    def admit(self, key: str, now_s: float) -> int | None:
        """None when this line is to be held back (it is counted), else the count held back since the last line."""
        last = self._last_logged_s.get(key)
        if last is not None and now_s - last < self.period_s:
            self._held[key] += 1
            self.held_total += 1
            return None
        self._last_logged_s[key] = now_s
        return self._held.pop(key, 0)

    def flush(self, now_s: float) -> list[tuple[str, int]]:
        """(key, count) of the lines held back whose period is over; they count as logged now."""
        due = [(key, count) for key, count in self._held.items() if now_s - self._last_logged_s[key] >= self.period_s]
        for key, _ in due:
            del self._held[key]
            self._last_logged_s[key] = now_s
        return due


class _VerifierServer:
    """What verifier_node does, for a host that is an rclpy Node (VerifierNode) or a LifecycleNode
    (verifier_lifecycle_node.VerifierLifecycleNode): parameters, configuration, inputs, worker, outputs.

    The host calls ``_init_server`` once, then ``_configure`` (parameters -> configuration, model loaded and warmed),
    ``_create_outputs``, ``_start`` (subscriptions, status timer, worker) and, to undo them, ``_stop``,
    ``_destroy_outputs``."""

    _lifecycle = False  # a lifecycle host: configure-time parameters may be set while unconfigured

    def _init_server(self) -> None:
        self._declare_parameters()
        self._lock = threading.Lock()
        self._wakeup = threading.Condition(self._lock)
        self._cancel = threading.Event()  # set: the running verification stops at its next batch
        self._worker: threading.Thread | None = None
        self._inputs: list = []
        self._outputs: dict[str, Any] = {}
        self._status_timer = None
        self._configured = False
        self._reset_counters()  # the throttle comes with the configuration (_configure)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _reset_counters(self) -> None:
        self._consecutive_rejections = 0
        self._pairs_verified = 0
        self._pairs_cancelled = 0
        self._refusals = dict.fromkeys(REFUSAL_KINDS, 0)
        self._last_sync_drops: list[str] = []
        self._target_cache: tuple[int, np.ndarray] | None = None  # (id of latched msg, points)
        self._pending: collections.deque[_Pair] = collections.deque()
        self._in_progress: tuple[int, float] | None = None  # (stamp ns, time.monotonic() at start) of the pair

    # -- parameters --------------------------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        for name, (default, description, value_range, read_only) in _PARAMETERS.items():
            # A lifecycle node takes configure-time parameters while unconfigured (_on_set_parameters checks it).
            descriptor = ParameterDescriptor(description=description, read_only=read_only and not self._lifecycle)
            if value_range is not None:
                if isinstance(value_range[0], FloatingPointRange):
                    descriptor.floating_point_range = value_range
                else:
                    descriptor.integer_range = value_range
            self.declare_parameter(name, default, descriptor)

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _choice(self, name: str, allowed: tuple[str, ...]) -> str:
        value = str(self._param(name))
        if value not in allowed:
            fallback = allowed[0]
            self._startup_problem(_ERROR, f"parameter {name}={value!r} is not one of {list(allowed)}; using "
                                          f"{fallback!r}")
            return fallback
        return value

    def _startup_problem(self, level: int, message: str) -> None:
        self._startup_problems.append((level, message))
        if level == _ERROR:  # one call site per severity (rclpy)
            self.get_logger().error(message)
        else:
            self.get_logger().warning(message)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        # Ranges (and, on the plain node, read-only flags) are checked by rclpy; run-time ones are read per pair.
        if self._lifecycle and self._configured:
            fixed = [p.name for p in parameters if _PARAMETERS.get(p.name, (None, None, None, False))[3]]
            if fixed:
                return SetParametersResult(successful=False, reason=(
                    f"{', '.join(fixed)} can only be set while the node is unconfigured (cleanup first)"))
        return SetParametersResult(successful=True)

    # -- configuration -----------------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Parameters -> configuration, viewpoints, scorer (the decision model loaded and warmed up), synchroniser.
        Problems land in ``_startup_problems`` (level, message)."""
        self._startup_problems: list[tuple[int, str]] = []
        self._reset_counters()
        self._throttle = WarningThrottle(float(self._param("log.throttle_period")))
        self._preset = self._choice("preset", ("indoor", "outdoor"))
        self._config = self._make_config()
        self._source_viewpoint, self._target_viewpoint = self._viewpoint("source"), self._viewpoint("target")
        refinement = self._config.refinement
        if refinement.enabled and refinement.require_svc and not self._svc_active():
            # its result could never be published without SVC's check: spare the pair its ICP (0.3-4 s)
            self._config = dataclasses.replace(self._config, refinement=dataclasses.replace(refinement, enabled=False))
            self.get_logger().info("refinement off: it needs SVC (both viewpoints) unless refinement.require_svc is "
                                   "false")
        self._scorer, self._scorer_name, self._scorer_error = self._make_scorer()
        self._generate = bool(self._param("hypotheses.generate"))
        self._max_poses = int(self._param("hypotheses.max_count"))
        self._expected_frames = {SOURCE: self._param("frames.source"), TARGET: self._param("frames.target")}
        latched = TARGET if self._param("target.latched") else None
        streams = (SOURCE, TARGET) if self._generate else (SOURCE, TARGET, HYPOTHESES)
        self._sync = StampSynchronizer(streams, slop_ns=int(round(self._param("sync.slop") * 1e9)),
                                       queue_size=int(self._param("sync.queue_size")), latched=latched)
        self._pending_size = int(self._param("pending_queue_size"))
        self._configured = True

    def _summary(self) -> str:
        mode = "generating hypotheses (FPFH + SC2)" if self._generate else "verifying hypotheses from 'hypotheses'"
        return (f"scorer {self._scorer_name}, preset {self._preset}, voxel {self._config.features.voxel_m} m, "
                f"m = {self._config.max_kept}, SVC {'on' if self._svc_active() else 'off'}, "
                f"refinement {'on' if self._config.refinement.enabled else 'off'}, {mode}, "
                f"target {'latched' if self._sync.latched else 'synchronised'}")

    def _make_config(self):
        device = self._choice("device", ("cpu", "cuda"))
        if device == "cuda":
            import torch

            if not torch.cuda.is_available():
                self._startup_problem(_WARN, "device 'cuda' requested but torch sees no CUDA device; using cpu")
                device = "cpu"
        refinement = {key: kind(self._param(f"refinement.{key}")) for key, kind in
                      (("enabled", bool), ("score_margin", float), ("require_svc", bool), ("lifts_accept", bool))}
        return presets.verifier_config(self._preset, float(self._param("voxel_size")), 0, device,
                                       bool(self._param("svc.enabled")), refinement)

    def _viewpoint(self, side: str):
        from dpcr_ros.svc import Viewpoint

        model = self._choice(f"svc.{side}.model", VIEWPOINT_MODELS)
        if model == "none":
            return None
        try:
            pose = np.asarray(self._param(f"svc.{side}.pose"), dtype=np.float64)
            if pose.shape != (7,):
                raise ValueError(f"svc.{side}.pose must be [x, y, z, qx, qy, qz, qw], got {pose.tolist()}")
            pose = make_transform(quaternion_to_rotation(pose[3:]), pose[:3])
            if model == "pinhole":
                fx, fy, cx, cy = (float(self._param(f"svc.{side}.{key}")) for key in ("fx", "fy", "cx", "cy"))
                return Viewpoint.pinhole(pose, fx, fy, cx, cy, int(self._param(f"svc.{side}.width")),
                                         int(self._param(f"svc.{side}.height")))
            return Viewpoint.spherical(pose, float(self._param(f"svc.{side}.azimuth_resolution_deg")),
                                       float(self._param(f"svc.{side}.elevation_resolution_deg")))
        except (ValueError, DpcrError) as error:
            self._startup_problem(_ERROR, f"{side} viewpoint unusable ({error}); SVC is off")
            return None

    def _svc_active(self) -> bool:
        return self._config.use_svc and self._source_viewpoint is not None and self._target_viewpoint is not None

    def _make_scorer(self):
        """(scorer or None, its name, the start-up error that applies to every pair or None)."""
        name = self._choice("scorer", SCORERS)
        if name != "decision":
            return presets.make_scorer(name, self._config, self._preset), name, None
        path = str(self._param("model_path")) or None
        try:
            scorer = presets.make_scorer(name, self._config, self._preset, path, self._config.device,
                                         float(self._param("scale")))
            path = scorer.metadata["path"]
            # before "ready", so the first pair is answered as fast as the rest
            self.get_logger().info(f"decision model {path} loaded and warmed up in {scorer.warm_up():.2f} s")
            return scorer, "decision", None
        except Exception as error:  # noqa: BLE001 - a broken model file must not kill the node
            from dpcr_ros.model import default_model_path

            path = path or str(default_model_path(self._preset))
            message = f"cannot load the decision model from {path}: {type(error).__name__}: {error}"
            fallback = str(self._param("fallback_scorer"))
            if fallback in BASELINES:
                self._startup_problem(_WARN, f"{message}; verifying with the fallback scorer {fallback}")
                return presets.make_scorer(fallback, self._config, self._preset), f"{fallback} (fallback)", None
            if fallback:
                message += f" (fallback_scorer {fallback!r} is not one of {list(BASELINES)})"
            self._startup_problem(_ERROR, message + "; every pair will be refused until the node is restarted "
                                  "(or cleaned up and configured again) with a valid model_path or a fallback_scorer")
            return None, "decision", message

    def _accept_threshold(self) -> float:
        """The accept_threshold parameter, or with 0 the scorer's own (presets.own_accept_threshold)."""
        value = float(self._param("accept_threshold"))
        return value if value != 0.0 else presets.own_accept_threshold(self._scorer)

    # -- start / stop ------------------------------------------------------------------------------------------

    def _create_outputs(self, create_publisher) -> None:
        """Publishers, made with ``create_publisher`` (the node's, or a lifecycle node's create_lifecycle_publisher)."""
        reliable = QoSProfile(depth=10)
        for name, msg_type, topic in (
                ("transform", TransformStamped, "selected_transform"),
                ("selected_pose", PoseWithCovarianceStamped, "selected_pose"),
                ("accepted_pose", PoseWithCovarianceStamped, "accepted_pose"),
                ("confidence", Float32, "confidence"), ("accepted", Bool, "accepted"),
                ("scores", Float32MultiArray, "hypothesis_scores"), ("merged", PointCloud2, "merged_cloud"),
                ("diagnostics", DiagnosticArray, "/diagnostics")):
            self._outputs[name] = create_publisher(msg_type, topic, reliable)

    def _destroy_outputs(self, destroy_publisher) -> None:
        for publisher in self._outputs.values():
            destroy_publisher(publisher)
        self._outputs = {}

    def _start(self) -> None:
        """Subscriptions, the periodic status and the worker: from here on pairs are verified."""
        overrides = QoSOverridingOptions.with_default_policies()
        streams = [(SOURCE, PointCloud2, "source_cloud"), (TARGET, PointCloud2, "target_cloud")]
        if not self._generate:
            streams.append((HYPOTHESES, PoseArray, "hypotheses"))
        self._inputs = [self.create_subscription(msg_type, topic, functools.partial(self._on_input, stream),
                                                 qos_profile_sensor_data, qos_overriding_options=overrides)
                        for stream, msg_type, topic in streams]
        self._status_timer = self.create_timer(float(self._param("diagnostics_period")), self._publish_status)
        with self._lock:
            self._pending.clear()
        self._worker = threading.Thread(target=self._work, args=(self._cancel,), name="verifier_worker",
                                        daemon=True)
        self._worker.start()

    def _stop(self, timeout_s: float = SHUTDOWN_GRACE_S) -> bool:
        """Undo ``_start``: no new input, pending pairs dropped, the running verification cancelled at its next
        batch. Returns False when the worker was still inside one long call after ``timeout_s`` (it ends by itself
        once that call returns, and publishes nothing more)."""
        for subscription in self._inputs:
            self.destroy_subscription(subscription)
        self._inputs = []
        if self._status_timer is not None:
            self.destroy_timer(self._status_timer)
            self._status_timer = None
        worker = self._worker
        with self._wakeup:
            self._pending.clear()
            self._cancel.set()
            self._wakeup.notify_all()
        self._cancel = threading.Event()  # the next _start's worker gets a fresh one; the old worker keeps its own
        self._worker = None
        if worker is None:
            return True
        worker.join(timeout=timeout_s)
        return not worker.is_alive()

    # -- inputs ------------------------------------------------------------------------------------------------

    def _on_input(self, stream: str, msg) -> None:
        """Executor thread: only stamps and the synchroniser, so subscriptions stay responsive."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        dropped: list[_Pair] = []
        with self._lock:
            matches, drops = self._sync.add(stream, stamp_ns, msg)
            for match in matches:
                if len(self._pending) >= self._pending_size:
                    dropped.append(self._pending.popleft())
                self._pending.append(_Pair(match, time.monotonic()))
                self._wakeup.notify()
        for old in dropped:
            self._refuse(old.match, "worker busy: pair dropped from the pending queue "
                         f"(pending_queue_size {self._pending_size})", WORKER_BUSY, level=_WARN)
        if drops:
            self._report_drops(drops)

    def _report_drops(self, drops: list[Drop]) -> None:
        summary = collections.Counter((d.stream, d.reason) for d in drops)
        text = ", ".join(f"{count} {stream} ({reason})" for (stream, reason), count in summary.items())
        self._last_sync_drops = [text] + self._last_sync_drops[:4]
        self._warn(SYNC_DROPS, f"synchroniser dropped {text}; stamps within sync.slop={self._sync.slop_ns / 1e9} s "
                               f"are needed (latest dropped stamp {format_stamp(drops[-1].stamp_ns)} s)")

    def _warn(self, key: str, message: str, level: int = _WARN) -> None:
        """A log line through the throttle: the first of its kind at once, then at most one per period, each with
        the count of those held back."""
        held = self._throttle.admit(key, time.monotonic())
        if held is None:
            return
        if held:
            message += f" [{held} more like this in the last {self._throttle.period_s:g} s, not logged]"
        # one call site per severity: rclpy refuses a call site whose severity changes between calls
        if level == _ERROR:
            self.get_logger().error(message)
        else:
            self.get_logger().warning(message)

    # -- worker ------------------------------------------------------------------------------------------------

    def _work(self, cancel: threading.Event) -> None:
        while True:
            with self._wakeup:
                while not self._pending and not cancel.is_set():
                    self._wakeup.wait(timeout=0.5)
                if cancel.is_set():
                    return
                pair = self._pending.popleft()
            try:
                self._in_progress = (pair.match.stamp_ns, time.monotonic())
                self._verify(pair, cancel)
            except VerificationCancelled:
                with self._lock:
                    self._pairs_cancelled += 1
                self.get_logger().info(f"pair {format_stamp(pair.match.stamp_ns)} s: verification cancelled "
                                       "(the node is stopping)")
                return
            except Exception as error:  # noqa: BLE001 - the node outlives any one pair
                if cancel.is_set() or not self.context.ok():
                    return  # stopping (Ctrl-C while a pair was verified): publishers are gone
                try:
                    self._refuse(pair.match, f"internal error: {type(error).__name__}: {error}", INTERNAL_ERROR,
                                 log_detail=traceback.format_exc())
                except Exception:  # noqa: BLE001
                    if cancel.is_set() or not self.context.ok():
                        return
                    raise
            finally:
                self._in_progress = None

    def _cloud(self, match: Match, stream: str) -> np.ndarray:
        msg = match.items[stream]
        if stream == TARGET and self._sync.latched == TARGET:
            cached = self._target_cache
            if cached is not None and cached[0] == id(msg):
                return cached[1]
            points = cloud_from_msg(msg, name="target_cloud")
            self._target_cache = (id(msg), points)
            return points
        return cloud_from_msg(msg, name=f"{stream}_cloud")

    def _check_frames(self, match: Match) -> None:
        source_frame = match.items[SOURCE].header.frame_id
        target_frame = match.items[TARGET].header.frame_id
        for stream, frame in ((SOURCE, source_frame), (TARGET, target_frame)):
            expected = self._expected_frames[stream]
            if expected and frame != expected:
                raise DpcrError(f"{stream}_cloud frame_id {frame!r} is not the expected frames.{stream} "
                                f"{expected!r}")
        if HYPOTHESES in match.items:
            frame = match.items[HYPOTHESES].header.frame_id
            if frame and target_frame and frame != target_frame:
                raise DpcrError(f"hypotheses are in frame {frame!r} but the target cloud is in {target_frame!r}; "
                                "poses must map source points into the target frame")

    def _verify(self, pair: _Pair, cancel: threading.Event) -> None:
        from dpcr_ros.pipeline import Verifier

        match = pair.match
        started = time.perf_counter()
        queued_s = time.monotonic() - pair.received_s
        if self._scorer is None:
            self._refuse(match, self._scorer_error, NO_MODEL)
            return
        limit = float(self._param("stale_stamp_limit"))
        age_s = (self.get_clock().now().nanoseconds - match.stamp_ns) / 1e9
        if limit > 0 and age_s > limit:
            self._refuse(match, f"stale stamp: the pair is {age_s:.3f} s old, more than stale_stamp_limit "
                                f"{limit} s", STALE_STAMP, level=_WARN)
            return
        notes: list[str] = []
        try:
            self._check_frames(match)
            source = self._cloud(match, SOURCE)
            target = self._cloud(match, TARGET)
            hypotheses = None
            if HYPOTHESES in match.items:
                read = hypotheses_from_pose_array(match.items[HYPOTHESES], self._max_poses)
                hypotheses = read.hypotheses
                if read.invalid:
                    notes.append(f"{len(read.invalid)} hypotheses refused ({'; '.join(read.problems)})")
                    self._warn(BAD_INPUT, f"pair {format_stamp(match.stamp_ns)} s: {notes[-1]}")
                if read.normalised:
                    notes.append(f"{len(read.normalised)} non-unit quaternions normalised")
                if len(match.items[HYPOTHESES].poses) > self._max_poses:
                    notes.append(f"only the first {self._max_poses} of {len(match.items[HYPOTHESES].poses)} "
                                 "poses used (hypotheses.max_count)")
            convert_s = time.perf_counter() - started
            max_kept = int(self._param("max_kept")) or self._config.max_kept
            # baseline scores are not probabilities: Algorithm 1's early stop is off for them (presets.py)
            config = presets.with_thresholds(dataclasses.replace(self._config, max_kept=max_kept), self._scorer,
                                             self._accept_threshold(), float(self._param("score_threshold")))
            verdict = Verifier(config, self._scorer).verify(source, target, hypotheses, self._source_viewpoint,
                                                           self._target_viewpoint, cancel=cancel)
        except DpcrError as error:
            self._refuse(match, str(error), BAD_INPUT)
            return
        if cancel.is_set():
            raise VerificationCancelled("the node stopped while the pair was verified")
        self._publish_verdict(match, verdict, source, target, notes,
                              dict(verdict.timings_s, convert=convert_s, queue=queued_s), started)

    # -- outputs -----------------------------------------------------------------------------------------------

    def _publish_verdict(self, match, verdict, source, target, notes, timings_s, started) -> None:
        selection = verdict.selection
        out = self._outputs
        stamp = ns_to_stamp(match.stamp_ns)
        source_frame = match.items[SOURCE].header.frame_id
        target_frame = match.items[TARGET].header.frame_id
        scores = Float32MultiArray()
        scores.layout.dim = [MultiArrayDimension(label="hypotheses", size=len(selection.scores),
                                                 stride=len(selection.scores))]
        scores.data = np.asarray(selection.scores, dtype=np.float32).tolist()
        out["scores"].publish(scores)
        out["confidence"].publish(Float32(data=float(verdict.score)))
        out["accepted"].publish(Bool(data=bool(verdict.accepted)))
        fit = None
        if verdict.transform is not None:
            if self._param("publish_merged_cloud"):
                voxel = self._config.features.voxel_m
                points, tags = merge_clouds(transform_points(verdict.transform, voxel_downsample(source, voxel)),
                                            voxel_downsample(target, voxel))
                out["merged"].publish(cloud_to_msg(points, target_frame, stamp, tags))
            covariance, fit = verdict_covariance(verdict, source, target, self._config.features.voxel_m,
                                                 score_is_probability=self._scorer_name == "decision")
            pose = pose_with_covariance_to_msg(verdict.transform, covariance, target_frame, stamp)
            out["selected_pose"].publish(pose)
            if verdict.accepted:
                out["accepted_pose"].publish(pose)
            out["transform"].publish(transform_to_msg(verdict.transform, target_frame, source_frame, stamp))
        with self._lock:
            self._pairs_verified += 1
            self._consecutive_rejections = 0 if verdict.accepted else self._consecutive_rejections + 1
            rejections = self._consecutive_rejections
        total_s = time.perf_counter() - started
        if verdict.accepted:
            level, message = _OK, f"accepted hypothesis {selection.index} with score {verdict.score:.4g}"
        elif selection.index is None:
            level, message = _WARN, ("rejected: no hypothesis left to score "
                                     f"({verdict.counts.get('svc_rejected', 0)} removed by SVC, "
                                     f"{verdict.counts.get('invalid', 0)} invalid)")
        elif verdict.score >= self._accept_threshold():
            # a published refinement never wins an accept its selection did not reach (RefinementConfig.lifts_accept)
            level, message = _WARN, (f"rejected: refined score {verdict.score:.4g} but the selection's own score "
                                     f"{selection.score:.4g} < accept_threshold {self._accept_threshold():.4g}")
        else:
            level, message = _WARN, (f"rejected: best score {verdict.score:.4g} < accept_threshold "
                                     f"{self._accept_threshold():.4g}")
        if self._scorer_name.endswith("(fallback)"):
            level = max(level, _WARN)
            message += f" [scorer {self._scorer_name}: the decision model did not load]"
        if notes:
            message += "; " + "; ".join(notes)
        values = {
            "stamp": format_stamp(match.stamp_ns), "source_frame": source_frame, "target_frame": target_frame,
            "scorer": self._scorer_name, "accepted": str(bool(verdict.accepted)),
            "selected_index": str(selection.index), "best_score": f"{verdict.score:.6g}",
            "selection_score": f"{selection.score:.6g}",
            "accept_threshold": str(self._accept_threshold()), "early_stopped": str(selection.early_stopped),
            "source_points": str(len(source)), "target_points": str(len(target)),
            "stamp_skew_s": f"{match.skew_ns / 1e9:.9f}", "consecutive_rejections": str(rejections),
            "rejection_reason": "" if verdict.accepted else message,
        }
        if fit is not None:
            values.update({"fit_fitness": f"{fit.fitness:.4f}", "fit_rmse_m": f"{fit.rmse_m:.6f}"})
        values.update(self._refinement_values(verdict))
        values.update({f"count_{key}": str(value) for key, value in verdict.counts.items()})
        values.update({f"latency_{stage}_s": f"{seconds:.6f}" for stage, seconds in timings_s.items()})
        values["latency_node_s"] = f"{total_s:.6f}"
        self._publish_diagnostic(level, message, values)
        self.get_logger().info(f"pair {format_stamp(match.stamp_ns)} s: {message} "
                               f"({verdict.counts.get('hypotheses', 0)} in, {verdict.counts.get('after_svc', 0)} "
                               f"after SVC, {verdict.counts.get('scored', 0)} scored, {total_s:.3f} s)")

    @staticmethod
    def _refinement_values(verdict) -> dict[str, str]:
        """Diagnostics of the refinement stage, when it ran: the unrefined selection stays visible beside it."""
        refinement = verdict.refinement
        if refinement is None:
            return {}
        return {"refined": str(bool(refinement.published)), "refined_score": f"{refinement.score:.6g}",
                "refinement_correction_deg": f"{refinement.correction_deg:.4f}",
                "refinement_correction_m": f"{refinement.correction_m:.5f}",
                "refinement_fitness": f"{refinement.fitness:.4f}"}

    def _refuse(self, match: Match, reason: str, kind: str, level: int = _ERROR, log_detail: str = "") -> None:
        """A pair that could not be verified: a diagnostics status (always) and a log line (throttled per kind);
        nothing else is published."""
        with self._lock:
            self._refusals[kind] += 1
            self._consecutive_rejections += 1
            rejections = self._consecutive_rejections
        frames = {stream: getattr(getattr(item, "header", None), "frame_id", "") for stream, item in
                  match.items.items()}
        values = {"stamp": format_stamp(match.stamp_ns), "accepted": "False", "rejection_reason": reason,
                  "refusal_kind": kind, "consecutive_rejections": str(rejections),
                  "stamp_skew_s": f"{match.skew_ns / 1e9:.9f}", "scorer": self._scorer_name}
        values.update({f"{stream}_frame": frame for stream, frame in frames.items()})
        self._publish_diagnostic(level, f"pair refused: {reason}", values)
        self._warn(kind, f"pair {format_stamp(match.stamp_ns)} s refused: {reason}" +
                   (f"\n{log_detail}" if log_detail else ""), level=level)

    def _publish_diagnostic(self, level: int, message: str, values: dict[str, str], name: str = "verification"):
        status = DiagnosticStatus(level=bytes([level]), name=f"{self.get_name()}: {name}", message=message,
                                  hardware_id=self.get_fully_qualified_name())
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self._outputs["diagnostics"].publish(array)

    def _publish_status(self) -> None:
        """Periodic status of the inputs (synchroniser drops, queue), the refusals and the scorer (start-up
        problems); also logs the counts of warnings the throttle held back."""
        for key, count in self._throttle.flush(time.monotonic()):
            self.get_logger().warning(f"{count} more {key.replace('_', ' ')} warnings in the last "
                                      f"{self._throttle.period_s:g} s, not logged")
        with self._lock:
            drops = dict(self._sync.drops)
            pending = self._sync.pending()
            values = {"pairs_verified": str(self._pairs_verified),
                      "pairs_refused": str(sum(self._refusals.values())),
                      "pairs_cancelled": str(self._pairs_cancelled),
                      "pending_pairs": str(len(self._pending)),
                      "pending_dropped": str(self._refusals[WORKER_BUSY]),
                      "consecutive_rejections": str(self._consecutive_rejections),
                      "warnings_not_logged": str(self._throttle.held_total)}
            values.update({f"refused_{kind}": str(count) for kind, count in self._refusals.items()})
            in_progress = self._in_progress
        if in_progress is not None:
            values["verifying_stamp"] = format_stamp(in_progress[0])
            values["verifying_for_s"] = f"{time.monotonic() - in_progress[1]:.3f}"
        values.update({f"sync_dropped_{reason}": str(count) for reason, count in drops.items()})
        values.update({f"sync_queued_{stream}": str(count) for stream, count in pending.items()})
        values["scorer"] = self._scorer_name
        level, message = _OK, "inputs pairing"
        if drops:
            level, message = _WARN, f"synchroniser dropped {sum(drops.values())} messages: " + (
                self._last_sync_drops[0] if self._last_sync_drops else "")
        if self._startup_problems:
            level = max(level, max(lvl for lvl, _ in self._startup_problems))
            message = "; ".join(text for _, text in self._startup_problems) + "; " + message
        self._publish_diagnostic(level, message, values, name="status")


class VerifierNode(_VerifierServer, Node):
    """The verifier node; see the module docstring. ``kwargs`` go to rclpy's Node (parameter_overrides, ...)."""

    def __init__(self, **kwargs) -> None:
        Node.__init__(self, NODE_NAME, **kwargs)
        self._init_server()
        self._configure()
        self._create_outputs(self.create_publisher)
        self._start()
        self.get_logger().info(f"ready: {self._summary()}")

    def stop(self, timeout_s: float = SHUTDOWN_GRACE_S) -> bool:
        """Stop verifying (idempotent): see ``_stop``. True when no verification was left running."""
        return self._stop(timeout_s)

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()


@contextlib.contextmanager
def _signals_interrupt():
    """SIGINT / SIGTERM raise KeyboardInterrupt in the main thread (between two torch calls, so at once) while the
    node starts up: loading and warming the model is in the main thread, outside any executor."""
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}

    def interrupt(number, frame):
        raise KeyboardInterrupt(signal.Signals(number).name)

    for number in previous:
        signal.signal(number, interrupt)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler if handler is not None else signal.SIG_DFL)


def run_node(make_node, args: list[str] | None = None) -> None:
    """Console-script body: start a node made by ``make_node()``, spin it until SIGINT / SIGTERM or an external
    shutdown, shut down in order, and end the process with exit code 0.

    Order: the running verification is cancelled (it ends at its next batch, ``node.stop``), then the executor, the
    node and rclpy. A signal during start-up (model load and warm-up) ends it there. The process then exits at once
    (os._exit after flushing): tearing down the interpreter's torch and open3d modules takes seconds, and an
    interpreter torn down under a torch call still running in another thread aborts ("terminate called without an
    active exception"), which a verification or lifecycle transition inside one long native call would cause."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        with _signals_interrupt():
            node = make_node()
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        _exit_now()
    # From here rclpy's handlers: they wake the executor, which a Python handler could not do.
    install_signal_handlers(SignalHandlerOptions.ALL)
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stopped = node.stop()
        stopped = executor.shutdown(timeout_sec=SHUTDOWN_GRACE_S) and stopped
        if stopped:
            node.destroy_node()
        else:
            node.get_logger().warning("still busy at shutdown (a verification or transition inside one long call); "
                                      "exiting without waiting for it")
        rclpy.try_shutdown()
        _exit_now()


def _exit_now() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def main(args: list[str] | None = None) -> None:
    """Console script ``verifier_node`` (ros2 run dpcr_ros verifier_node --ros-args --params-file ...)."""
    run_node(VerifierNode, args)


if __name__ == "__main__":
    main()
