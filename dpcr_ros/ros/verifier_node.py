"""verifier_node: Decision PCR as a ROS 2 node, a thin adapter over dpcr_ros.pipeline.Verifier: subscribe ->
worker -> publish. Topics, parameters and diagnostics keys: docs/ROS_INTERFACE.md.

Inputs ``source_cloud``, ``target_cloud`` (PointCloud2) and ``hypotheses`` (PoseArray in the target frame, rank
order) are paired by header stamp (sync.py; ``target.latched`` reuses the last target, ``hypotheses.generate`` runs
FPFH + SC2 inside). Per verified pair: ``selected_transform``, ``selected_pose`` and, when accepted,
``accepted_pose`` (covariance from the confidence and the fit), ``confidence``, ``accepted``,
``hypothesis_scores``, optional ``merged_cloud``, and a /diagnostics status that says why (diagnostics.py).

Subscription callbacks only feed the synchroniser; a worker thread verifies pairs from a bounded queue (oldest
dropped), so the executor keeps serving. Bad input costs only its pair: a status and a throttled log line. The
parameters and what they configure are parameters.py; the model file policy (fallback_scorer) is presets.py's;
SIGINT / SIGTERM end the process within about a second (process.py). The lifecycle variant shares _VerifierServer.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Bool, Float32, Float32MultiArray
from diagnostic_msgs.msg import DiagnosticArray

from dpcr_ros import presets
from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.covariance import verdict_covariance
from dpcr_ros.errors import DpcrError, VerificationCancelled
from dpcr_ros.geometry import transform_points
from dpcr_ros.ros import parameters
from dpcr_ros.ros.conversions import (check_frames, format_stamp, hypotheses_from_pose_array, ns_to_stamp,
                                      pose_with_covariance_to_msg, scores_to_msg, stamp_to_ns, transform_to_msg)
from dpcr_ros.ros.diagnostics import (BAD_INPUT, ERROR, INTERNAL_ERROR, NO_MODEL, STALE_STAMP, SYNC_DROPS, WARN,
                                      WORKER_BUSY, Counters, Reporter, WarningThrottle, periodic_status,
                                      verdict_status, verdict_values)
from dpcr_ros.ros.pointcloud2 import cloud_from_msg, cloud_to_msg
from dpcr_ros.ros.process import SHUTDOWN_GRACE_S, run_node
from dpcr_ros.ros.sync import Drop, Match, StampSynchronizer

__all__ = ["VerifierNode", "WarningThrottle", "run_node", "NODE_NAME", "SHUTDOWN_GRACE_S"]

NODE_NAME = "verifier_node"
SOURCE, TARGET, HYPOTHESES = "source", "target", "hypotheses"

@dataclass
class _Pair:
    """A synchronised set waiting for the worker."""

    match: Match
    received_s: float  # time.monotonic() when the set completed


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
        self._reporter = Reporter(self, float(self._param("log.throttle_period")))  # publishes once outputs exist
        self._reset_counters()
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _reset_counters(self) -> None:
        self._counters = Counters()
        self._target_cache: tuple[int, np.ndarray] | None = None  # (id of latched msg, points)
        self._pending: collections.deque[_Pair] = collections.deque()
        self._in_progress: tuple[int, float] | None = None  # (stamp ns, time.monotonic() at start) of the pair

    # -- parameters --------------------------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        parameters.declare(self, self._lifecycle)

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _on_set_parameters(self, changed) -> SetParametersResult:
        # Ranges (and, on the plain node, read-only flags) are checked by rclpy; run-time ones are read per pair.
        if self._lifecycle and self._configured:
            fixed = [p.name for p in changed if parameters.is_configure_time(p.name)]
            if fixed:
                return SetParametersResult(successful=False, reason=(
                    f"{', '.join(fixed)} can only be set while the node is unconfigured (cleanup first)"))
        return SetParametersResult(successful=True)

    # -- configuration -----------------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Parameters -> configuration (parameters.configure: the decision model loaded and warmed up),
        synchroniser. Problems land in ``_startup_problems`` (level, message)."""
        self._reset_counters()
        self._reporter.throttle = WarningThrottle(float(self._param("log.throttle_period")))
        setup = parameters.configure(self._param, self.get_logger())
        self._setup, self._startup_problems = setup, setup.problems
        self._preset, self._config, self._scorer = setup.preset, setup.config, setup.scorer
        self._source_viewpoint, self._target_viewpoint = setup.source_viewpoint, setup.target_viewpoint
        self._scorer_name, self._scorer_error = setup.scorer_name, setup.scorer_error
        self._generate, self._max_poses, self._expected_frames = setup.generate, setup.max_poses, setup.expected_frames
        streams = (SOURCE, TARGET) if self._generate else (SOURCE, TARGET, HYPOTHESES)
        self._sync = StampSynchronizer(streams, slop_ns=int(round(setup.sync_slop_s * 1e9)),
                                       queue_size=setup.sync_queue_size, latched=TARGET if setup.latched else None)
        self._pending_size = setup.pending_size
        self._configured = True

    def _summary(self) -> str:
        return self._setup.summary()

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
        self._reporter.publisher = self._outputs["diagnostics"]

    def _destroy_outputs(self, destroy_publisher) -> None:
        for publisher in self._outputs.values():
            destroy_publisher(publisher)
        self._outputs = {}
        self._reporter.publisher = None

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
                         f"(pending_queue_size {self._pending_size})", WORKER_BUSY, level=WARN)
        if drops:
            self._report_drops(drops)

    def _report_drops(self, drops: list[Drop]) -> None:
        summary = collections.Counter((d.stream, d.reason) for d in drops)
        text = ", ".join(f"{count} {stream} ({reason})" for (stream, reason), count in summary.items())
        self._counters.last_sync_drops = [text] + self._counters.last_sync_drops[:4]
        self._reporter.warn(SYNC_DROPS, f"synchroniser dropped {text}; stamps within sync.slop={self._sync.slop_ns / 1e9} s "
                               f"are needed (latest dropped stamp {format_stamp(drops[-1].stamp_ns)} s)")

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
                    self._counters.pairs_cancelled += 1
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
                                f"{limit} s", STALE_STAMP, level=WARN)
            return
        notes: list[str] = []
        try:
            given = match.items.get(HYPOTHESES)
            check_frames(match.items[SOURCE].header.frame_id, match.items[TARGET].header.frame_id,
                         None if given is None else given.header.frame_id, self._expected_frames)
            source = self._cloud(match, SOURCE)
            target = self._cloud(match, TARGET)
            hypotheses = None
            if given is not None:
                read = hypotheses_from_pose_array(given, self._max_poses)
                hypotheses, notes = read.hypotheses, read.notes()
                if read.invalid:
                    self._reporter.warn(BAD_INPUT, f"pair {format_stamp(match.stamp_ns)} s: {notes[0]}")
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
        out = self._outputs
        stamp = ns_to_stamp(match.stamp_ns)
        source_frame = match.items[SOURCE].header.frame_id
        target_frame = match.items[TARGET].header.frame_id
        out["scores"].publish(scores_to_msg(verdict.selection.scores))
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
            rejections = self._counters.verdict(verdict.accepted)
        total_s = time.perf_counter() - started
        accept_threshold = self._accept_threshold()
        level, message = verdict_status(verdict, accept_threshold, self._scorer_name, notes)
        values = {"stamp": format_stamp(match.stamp_ns), "source_frame": source_frame, "target_frame": target_frame,
                  "scorer": self._scorer_name, "source_points": str(len(source)), "target_points": str(len(target)),
                  "stamp_skew_s": f"{match.skew_ns / 1e9:.9f}", "consecutive_rejections": str(rejections),
                  "rejection_reason": "" if verdict.accepted else message,
                  **verdict_values(verdict, accept_threshold, fit, timings_s), "latency_node_s": f"{total_s:.6f}"}
        self._reporter.publish(level, message, values)
        self.get_logger().info(f"pair {format_stamp(match.stamp_ns)} s: {message} "
                               f"({verdict.counts.get('hypotheses', 0)} in, {verdict.counts.get('after_svc', 0)} "
                               f"after SVC, {verdict.counts.get('scored', 0)} scored: "
                               f"{verdict.counts.get('duplicates', 0)} as duplicates, "
                               f"{verdict.counts.get('pruned', 0)} by the cascade; {total_s:.3f} s)")

    def _refuse(self, match: Match, reason: str, kind: str, level: int = ERROR, log_detail: str = "") -> None:
        """A pair that could not be verified: a diagnostics status (always) and a log line (throttled per kind);
        nothing else is published."""
        with self._lock:
            rejections = self._counters.refusal(kind)
        frames = {stream: getattr(getattr(item, "header", None), "frame_id", "") for stream, item in
                  match.items.items()}
        values = {"stamp": format_stamp(match.stamp_ns), "accepted": "False", "rejection_reason": reason,
                  "refusal_kind": kind, "consecutive_rejections": str(rejections),
                  "stamp_skew_s": f"{match.skew_ns / 1e9:.9f}", "scorer": self._scorer_name}
        values.update({f"{stream}_frame": frame for stream, frame in frames.items()})
        self._reporter.publish(level, f"pair refused: {reason}", values)
        self._reporter.warn(kind, f"pair {format_stamp(match.stamp_ns)} s refused: {reason}" +
                   (f"\n{log_detail}" if log_detail else ""), level=level)

    def _publish_status(self) -> None:
        """Periodic status (diagnostics.periodic_status); also logs the counts of warnings the throttle held back."""
        self._reporter.flush()
        with self._lock:
            level, message, values = periodic_status(
                self._counters, len(self._pending), self._in_progress, dict(self._sync.drops), self._sync.pending(),
                self._startup_problems, self._scorer_name, self._reporter.throttle.held_total)
        self._reporter.publish(level, message, values, name="status")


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


def main(args: list[str] | None = None) -> None:
    """Console script ``verifier_node`` (ros2 run dpcr_ros verifier_node --ros-args --params-file ...)."""
    run_node(VerifierNode, args)


if __name__ == "__main__":
    main()
