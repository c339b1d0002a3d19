"""verifier_node with real rclpy and DDS: in-process (Single- and MultiThreadedExecutor) and as a separate process on
loopback; every kind of bad input sent to a live node, which then still answers a good pair; diagnostics content.

Baseline scorers (chamfer) stand in for the decision model where the test is about the node; the decision-model
tests use a freshly initialised checkpoint (the node's model path works end to end) and the shipped one (skipped
when the weights file is absent)."""

from __future__ import annotations

import itertools
import os
import random

if "ROS_DOMAIN_ID" not in os.environ:  # scripts/test.sh sets one; a bare pytest run gets its own too
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402

from dpcr_ros.geometry import transform_errors  # noqa: E402
from dpcr_ros.ros.conversions import pose_array_from_hypotheses, transform_from_msg  # noqa: E402
from dpcr_ros.ros.pointcloud2 import cloud_to_msg, read_fields  # noqa: E402
from dpcr_ros.ros.verifier_node import VerifierNode  # noqa: E402
from ros_support import (Probe, first_answer, room_pair, spin_until, start_node_process, stop_process,  # noqa: E402
                         values, wait_for_subscribers)

SECOND = 1_000_000_000
CHAMFER = {"scorer": "chamfer", "accept_threshold": -0.02}  # chamfer is -(mean truncated distance) in metres
_stamps = itertools.count(10)


def _next_stamp() -> int:
    return next(_stamps) * SECOND


@pytest.fixture(scope="module")
def pair():
    return room_pair(seed=0)


class Rig:
    """A verifier node and a probe in one executor."""

    def __init__(self, context, namespace: str, parameters: dict, executor_class=SingleThreadedExecutor,
                 cloud_qos=None):
        self.node = VerifierNode(context=context, namespace=namespace,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
        self.probe = Probe(namespace=namespace, context=context, cloud_qos=cloud_qos)
        self.executor = executor_class(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        publishers = [self.probe.pub_source, self.probe.pub_target]
        if not self.node.get_parameter("hypotheses.generate").value:
            publishers.append(self.probe.pub_hypotheses)
        assert wait_for_subscribers(self.executor, publishers), "the node's subscriptions were not discovered"

    def answer(self, pair, timeout_s: float = 20.0, **kwargs):
        """Publish a pair with a fresh stamp; wait for its selected_transform and its verification status."""
        stamp = _next_stamp()
        self.probe.clear()
        self.probe.publish_pair(pair, stamp, **kwargs)
        done = spin_until(self.executor, lambda: self.probe.out.transforms and self.probe.verification_statuses()
                          and self.probe.out.scores, timeout_s)
        return stamp, done

    def refusal(self, publish, timeout_s: float = 10.0):
        """Run ``publish(probe, stamp)``; wait for the verification status it causes."""
        stamp = _next_stamp()
        self.probe.clear()
        publish(self.probe, stamp)
        assert spin_until(self.executor, lambda: self.probe.verification_statuses(), timeout_s), \
            "no diagnostics status for the bad input"
        return self.probe.verification_statuses()[-1]

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture(scope="module")
def rig(context):
    rig = Rig(context, "main", CHAMFER)
    yield rig
    rig.close()


def _assert_correct(rig, pair, stamp):
    out = rig.probe.out
    transform = out.transforms[-1]
    re_deg, te_m = transform_errors(transform_from_msg(transform), pair.transform_gt)
    assert re_deg < 0.5 and te_m < 0.005
    assert transform.header.frame_id == "map" and transform.child_frame_id == "lidar"
    assert transform.header.stamp.sec * SECOND + transform.header.stamp.nanosec == stamp


# -- a good pair ---------------------------------------------------------------------------------------------------

def test_good_pair_is_answered_with_the_correct_hypothesis(rig, pair):
    stamp, done = rig.answer(pair)
    assert done
    _assert_correct(rig, pair, stamp)
    spin_until(rig.executor, lambda: rig.probe.out.accepted and rig.probe.out.confidences, 5.0)
    scores = rig.probe.out.scores[-1]
    assert len(scores) == len(pair.hypotheses) and int(np.argmax(scores)) == pair.correct
    assert rig.probe.out.confidences[-1] == pytest.approx(max(scores), abs=1e-6)
    assert rig.probe.out.accepted[-1] is True


def test_diagnostics_explain_the_decision(rig, pair):
    stamp, done = rig.answer(pair)
    assert done
    status = rig.probe.verification_statuses()[-1]
    kv = values(status)
    assert status.level == b"\x00" and status.message.startswith("accepted hypothesis 2")
    assert kv["count_hypotheses"] == "5" and kv["count_after_svc"] == "5" and kv["count_scored"] == "5"
    assert kv["selected_index"] == "2" and kv["scorer"] == "chamfer"
    assert float(kv["best_score"]) == pytest.approx(max(rig.probe.out.scores[-1]), abs=1e-5)
    assert float(kv["stamp"]) == pytest.approx(stamp / SECOND)
    assert kv["consecutive_rejections"] == "0" and kv["stamp_skew_s"] == "0.000000000"
    for stage in ("downsample", "svc", "scoring", "total", "convert", "queue"):
        assert float(kv[f"latency_{stage}_s"]) >= 0.0
    assert float(kv["latency_total_s"]) > 0.0


def test_rejected_pair_counts_consecutive_rejections(rig, pair):
    wrong_only = np.delete(pair.hypotheses, pair.correct, axis=0)
    levels, counts = [], []
    for _ in range(2):
        stamp, done = rig.answer(pair, hypotheses=wrong_only)
        assert done
        status = rig.probe.verification_statuses()[-1]
        levels.append(status.level)
        counts.append(int(values(status)["consecutive_rejections"]))
        assert "accept_threshold" in values(status)["rejection_reason"]
    assert levels == [b"\x01", b"\x01"] and counts[1] == counts[0] + 1
    spin_until(rig.executor, lambda: rig.probe.out.accepted, 5.0)
    assert rig.probe.out.accepted[-1] is False
    stamp, done = rig.answer(pair)  # an accepted pair resets the counter
    assert done and values(rig.probe.verification_statuses()[-1])["consecutive_rejections"] == "0"


def test_inlier_count_scorer_verifies_given_hypotheses(context, pair):
    # The hypotheses topic brings no correspondences: the node computes FPFH matches for inlier_count itself.
    rig = Rig(context, "inliers", {"scorer": "inlier_count", "accept_threshold": 10.0})
    try:
        stamp, done = rig.answer(pair, timeout_s=30.0)
        assert done
        _assert_correct(rig, pair, stamp)
        status = rig.probe.verification_statuses()[-1]
        kv = values(status)
        assert status.level == b"\x00" and kv["scorer"] == "inlier_count"
        assert float(kv["best_score"]) >= 10.0 and float(kv["latency_features_s"]) > 0.0
    finally:
        rig.close()


# -- bad input: each one refused with a reason, then a good pair is still answered ----------------------------------

def _bad_cloud(kind: str, pair):
    msg = cloud_to_msg(pair.source, "lidar")
    if kind == "truncated":
        msg.data = bytes(msg.data)[:-7]
    elif kind == "empty":
        msg = cloud_to_msg(np.zeros((0, 3)), "lidar")
    elif kind == "all_nan":
        msg = cloud_to_msg(np.full((50, 3), np.nan), "lidar")
    elif kind == "bad_field":
        msg.fields[2].offset = 11
    return msg


@pytest.mark.parametrize("kind, reason", [("truncated", "data holds"), ("empty", "empty"),
                                          ("all_nan", "no finite points"), ("bad_field", "does not fit")])
def test_malformed_source_cloud_is_refused_and_the_node_keeps_serving(rig, pair, kind, reason):
    def publish(probe, stamp):
        probe.publish_pair(pair, stamp, send=("target", "hypotheses"))
        msg = _bad_cloud(kind, pair)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, SECOND)
        probe.pub_source.publish(msg)

    status = rig.refusal(publish)
    assert status.level == b"\x02" and reason in values(status)["rejection_reason"]
    assert "source_cloud" in status.message
    assert rig.answer(pair)[1]


def test_malformed_target_cloud_is_refused(rig, pair):
    def publish(probe, stamp):
        probe.publish_pair(pair, stamp, send=("source", "hypotheses"))
        msg = _bad_cloud("truncated", pair)
        msg.header.frame_id = "map"
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, SECOND)
        probe.pub_target.publish(msg)

    status = rig.refusal(publish)
    assert status.level == b"\x02" and "target_cloud" in status.message
    assert rig.answer(pair)[1]


def test_empty_pose_array_is_refused(rig, pair):
    status = rig.refusal(lambda probe, stamp: probe.publish_pair(pair, stamp, hypotheses=np.zeros((0, 4, 4))))
    assert status.level == b"\x02" and "PoseArray is empty" in status.message
    assert rig.answer(pair)[1]


def _pose_array_with(pair, stamp, edit):
    msg = pose_array_from_hypotheses(pair.hypotheses, "map")
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, SECOND)
    edit(msg.poses)
    return msg


def test_nan_quaternion_costs_only_that_hypothesis(rig, pair):
    def publish(probe, stamp):
        probe.publish_pair(pair, stamp, send=("source", "target"))
        probe.pub_hypotheses.publish(_pose_array_with(pair, stamp, lambda poses: setattr(
            poses[0].orientation, "x", float("nan"))))

    status = rig.refusal(publish, timeout_s=20.0)
    assert status.level == b"\x00" and "1 hypotheses refused" in status.message and "pose 0" in status.message
    assert values(status)["count_invalid"] == "1"
    spin_until(rig.executor, lambda: rig.probe.out.scores and rig.probe.out.transforms, 5.0)
    assert np.isnan(rig.probe.out.scores[-1][0]) and np.isfinite(rig.probe.out.scores[-1][1:]).all()


def test_zero_quaternions_everywhere_are_refused(rig, pair):
    def zero(poses):
        for pose in poses:
            pose.orientation.x = pose.orientation.y = pose.orientation.z = pose.orientation.w = 0.0

    def publish(probe, stamp):
        probe.publish_pair(pair, stamp, send=("source", "target"))
        probe.pub_hypotheses.publish(_pose_array_with(pair, stamp, zero))

    status = rig.refusal(publish)
    assert status.level == b"\x02" and "none of the 5 hypothesis poses is usable" in status.message
    assert rig.answer(pair)[1]


def test_non_unit_quaternions_are_normalised_and_used(rig, pair):
    def scale(poses):
        for pose in poses:
            q = pose.orientation
            q.x, q.y, q.z, q.w = 3 * q.x, 3 * q.y, 3 * q.z, 3 * q.w

    def publish(probe, stamp):
        probe.publish_pair(pair, stamp, send=("source", "target"))
        probe.pub_hypotheses.publish(_pose_array_with(pair, stamp, scale))

    status = rig.refusal(publish, timeout_s=20.0)
    assert status.level == b"\x00" and "5 non-unit quaternions normalised" in status.message
    spin_until(rig.executor, lambda: rig.probe.out.transforms, 5.0)
    re_deg, te_m = transform_errors(transform_from_msg(rig.probe.out.transforms[-1]), pair.transform_gt)
    assert re_deg < 0.5 and te_m < 0.005


def test_hypotheses_in_another_frame_than_the_target_are_refused(rig, pair):
    status = rig.refusal(lambda probe, stamp: probe.publish_pair(pair, stamp, hypotheses_frame="odom"))
    assert status.level == b"\x02" and "'odom'" in status.message and "'map'" in status.message
    assert rig.answer(pair)[1]


def test_stamps_that_never_pair_are_reported_by_the_synchroniser(rig, pair):
    stamp = _next_stamp()
    rig.probe.clear()
    rig.probe.publish_pair(pair, stamp, send=("source", "hypotheses"))
    rig.probe.publish_pair(pair, stamp + SECOND // 2, send=("target",))  # half a second off, slop is 0
    assert spin_until(rig.executor, lambda: any(int(values(s).get("sync_dropped_no_partner_within_slop", 0)) > 0
                                                for s in rig.probe.periodic_statuses()), 5.0)
    status = rig.probe.periodic_statuses()[-1]
    assert status.level == b"\x01" and "synchroniser dropped" in status.message
    assert not rig.probe.out.transforms
    assert rig.answer(pair)[1]


def test_stale_stamp_is_refused_when_a_limit_is_set(rig, pair):
    assert rig.node.set_parameters([Parameter("stale_stamp_limit", value=60.0)])[0].successful
    try:
        status = rig.refusal(lambda probe, stamp: probe.publish_pair(pair, stamp))  # stamps near 1970
        assert status.level == b"\x01" and "stale stamp" in status.message
        now_ns = rig.node.get_clock().now().nanoseconds
        rig.probe.clear()
        rig.probe.publish_pair(pair, now_ns)
        assert spin_until(rig.executor, lambda: rig.probe.out.transforms, 20.0)
    finally:
        rig.node.set_parameters([Parameter("stale_stamp_limit", value=0.0)])
    # The synchroniser saw a stamp from now; later test stamps (near 1970) go backwards and clear its queues once.
    rig.answer(pair)


# -- parameters -----------------------------------------------------------------------------------------------------

def test_parameters_have_descriptors_and_ranges(rig):
    descriptor = rig.node.describe_parameter("max_kept")
    assert "Algorithm 1" in descriptor.description and descriptor.integer_range[0].to_value == 10000
    assert not rig.node.set_parameters([Parameter("max_kept", value=-1)])[0].successful
    assert not rig.node.set_parameters([Parameter("accept_threshold", value=float("inf"))])[0].successful
    assert not rig.node.set_parameters([Parameter("scorer", value="icp_fitness")])[0].successful  # read-only
    assert rig.node.set_parameters([Parameter("max_kept", value=3)])[0].successful
    rig.node.set_parameters([Parameter("max_kept", value=0)])


def test_yaml_declares_every_parameter_the_node_declares(rig):
    import yaml

    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "verifier.yaml").read_text())
    declared = set(config["/**"]["ros__parameters"])

    def flatten(prefix, tree):
        for key, value in tree.items():
            if isinstance(value, dict):
                yield from flatten(f"{prefix}{key}.", value)
            else:
                yield prefix + key

    declared = set(flatten("", config["/**"]["ros__parameters"]))
    rclpy_own = {"use_sim_time", "start_type_description_service"}
    node_parameters = {name for name in rig.node.list_parameters([], 0).names if name not in rclpy_own
                       and not name.startswith("qos_overrides.")}
    assert declared == node_parameters


def test_max_kept_limits_the_hypotheses_scored(context, pair):
    rig = Rig(context, "kept", {**CHAMFER, "max_kept": 2})
    try:
        stamp, done = rig.answer(pair)
        assert done
        kv = values(rig.probe.verification_statuses()[-1])
        assert kv["count_scored"] == "2" and kv["selected_index"] in ("0", "1")  # the correct one (2) not reached
        assert np.isnan(rig.probe.out.scores[-1][2:]).all()
    finally:
        rig.close()


# -- modes ----------------------------------------------------------------------------------------------------------

def test_latched_target_is_reused_for_sources_with_other_stamps(context, pair):
    rig = Rig(context, "latched", {**CHAMFER, "target.latched": True})
    try:
        rig.probe.publish_pair(pair, 1 * SECOND, send=("target",))
        for _ in range(2):
            stamp, done = rig.answer(pair, send=("source", "hypotheses"))
            assert done
            _assert_correct(rig, pair, stamp)
    finally:
        rig.close()


def test_generate_mode_finds_the_transform_without_a_hypotheses_topic(context, pair):
    rig = Rig(context, "generate", {**CHAMFER, "hypotheses.generate": True, "voxel_size": 0.1})
    try:
        stamp, done = rig.answer(pair, send=("source", "target"), timeout_s=60.0)
        assert done
        re_deg, te_m = transform_errors(transform_from_msg(rig.probe.out.transforms[-1]), pair.transform_gt)
        assert re_deg < 3.0 and te_m < 0.1
        assert int(values(rig.probe.verification_statuses()[-1])["count_hypotheses"]) > 1
    finally:
        rig.close()


def test_best_effort_publisher_reaches_the_node(context, pair):
    rig = Rig(context, "besteffort", CHAMFER, cloud_qos=qos_profile_sensor_data)
    try:
        assert rig.answer(pair)[1]
    finally:
        rig.close()


def test_merged_cloud_carries_tags_for_rviz(context, pair):
    rig = Rig(context, "merged", {**CHAMFER, "publish_merged_cloud": True})
    try:
        assert rig.answer(pair)[1]
        assert spin_until(rig.executor, lambda: rig.probe.out.merged, 5.0)
        merged = rig.probe.out.merged[-1]
        tags = read_fields(merged, ("tag",))["tag"].reshape(-1)
        assert merged.header.frame_id == "map" and set(np.unique(tags)) == {0, 1}
    finally:
        rig.close()


def test_multithreaded_executor_keeps_serving_while_a_pair_is_verified(context, pair):
    rig = Rig(context, "multi", {**CHAMFER, "sync.queue_size": 10, "pending_queue_size": 10},
              executor_class=MultiThreadedExecutor)
    try:
        stamps = [_next_stamp() for _ in range(3)]
        for stamp in stamps:  # three pairs back to back: all queued while the first is verified
            rig.probe.publish_pair(pair, stamp)
        assert spin_until(rig.executor, lambda: len(rig.probe.out.transforms) == 3, 30.0)
        got = [t.header.stamp.sec * SECOND + t.header.stamp.nanosec for t in rig.probe.out.transforms]
        assert got == stamps
    finally:
        rig.close()


# -- the model file -------------------------------------------------------------------------------------------------

def test_missing_model_file_is_reported_at_start_up_and_per_pair(context, pair, tmp_path):
    missing = tmp_path / "no_such_model.pt"
    rig = Rig(context, "nomodel", {"scorer": "decision", "model_path": str(missing)})
    try:
        assert spin_until(rig.executor, lambda: rig.probe.periodic_statuses(), 5.0)
        status = rig.probe.periodic_statuses()[-1]
        assert status.level == b"\x02" and str(missing) in status.message
        status = rig.refusal(lambda probe, stamp: probe.publish_pair(pair, stamp))
        assert status.level == b"\x02" and str(missing) in status.message
    finally:
        rig.close()


@pytest.mark.parametrize("damage", ["garbage bytes", "NaN weights"])
def test_corrupt_model_file_falls_back_to_the_named_baseline(context, pair, tmp_path, damage):
    corrupt = tmp_path / "corrupt.pt"
    if damage == "garbage bytes":
        corrupt.write_bytes(b"PK\x03\x04 this is not a checkpoint" * 10)
    else:  # a diverged training run: a well-formed checkpoint whose every score would be NaN
        import torch

        from dpcr_ros.checkpoint import save_checkpoint
        from dpcr_ros.model import DecisionModel

        model = DecisionModel()
        with torch.no_grad():
            model.network.head[1].bias.fill_(float("nan"))
        save_checkpoint(corrupt, model)
    rig = Rig(context, "fallback", {**CHAMFER, "scorer": "decision", "model_path": str(corrupt),
                                    "fallback_scorer": "chamfer"})
    try:
        stamp, done = rig.answer(pair)
        assert done
        _assert_correct(rig, pair, stamp)
        status = rig.probe.verification_statuses()[-1]
        assert status.level == b"\x01" and "fallback" in status.message
        assert spin_until(rig.executor, lambda: any(str(corrupt) in s.message for s in rig.probe.periodic_statuses()),
                          5.0)
    finally:
        rig.close()


def test_decision_model_checkpoint_is_loaded_and_scores_in_unit_interval(context, pair, tmp_path):
    from dpcr_ros.checkpoint import save_checkpoint
    from dpcr_ros.model import DecisionModel

    path = tmp_path / "untrained.pt"
    save_checkpoint(path, DecisionModel())
    rig = Rig(context, "decision", {"scorer": "decision", "model_path": str(path), "max_kept": 3,
                                    "voxel_size": 0.1})
    try:
        stamp, done = rig.answer(pair, timeout_s=60.0)
        assert done
        scores = np.asarray(rig.probe.out.scores[-1])
        scored = scores[np.isfinite(scores)]
        assert scored.size >= 1 and ((scored >= 0) & (scored <= 1)).all()
        assert values(rig.probe.verification_statuses()[-1])["scorer"] == "decision"
    finally:
        rig.close()


def test_shipped_decision_model_selects_the_correct_hypothesis(context, pair):
    # every hypothesis walked (no early stop): on this toy room of 1,300 points the FPFH matches say nothing, and
    # indoor v5 scores its wrong poses (30-60 deg off) up to 0.95, over its 0.912 accept threshold, so a stop at
    # the threshold takes the first of them (the model card's known limits); walked to the end, the right pose is
    # the best-scored one and is selected
    rig = Rig(context, "shipped", {"scorer": "decision", "score_threshold": 1.0})
    try:
        stamp, done = rig.answer(pair, timeout_s=90.0)
        assert done
        _assert_correct(rig, pair, stamp)
        scores = np.asarray(rig.probe.out.scores[-1])
        assert np.nanargmax(scores) == pair.correct and np.isfinite(scores).all()
    finally:
        rig.close()


# -- a separate process on loopback ---------------------------------------------------------------------------------

def _process_rig(context, namespace, parameters, env=None, executable=None):
    process = start_node_process({**parameters}, extra_args=["-r", f"__ns:=/{namespace}"], env=env,
                                 executable=executable)
    probe = Probe(namespace=namespace, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    return process, probe, executor


def test_node_in_a_separate_process_answers_a_good_pair(context, pair):
    process, probe, executor = _process_rig(context, "proc", CHAMFER)
    try:
        assert wait_for_subscribers(executor, [probe.pub_source, probe.pub_target, probe.pub_hypotheses], 30.0), \
            "node process not discovered"
        assert first_answer(executor, probe, pair, _next_stamp()) is not None
        re_deg, te_m = transform_errors(transform_from_msg(probe.out.transforms[-1]), pair.transform_gt)
        assert re_deg < 0.5 and te_m < 0.005
        assert process.poll() is None
    finally:
        executor.shutdown()
        probe.destroy_node()
        output = stop_process(process)
    assert "ready: scorer chamfer" in output


def test_large_best_effort_clouds_reach_a_node_process_with_the_shipped_profile():
    """>1 MB best-effort clouds between two processes: Fast DDS's default transports lose most of them
    (benchmarks/bench_dds_large_clouds.py), config/fastdds_large_clouds.xml gets every one through."""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {"FASTRTPS_DEFAULT_PROFILES_FILE": str(root / "config" / "fastdds_large_clouds.xml")}
    process = start_node_process(CHAMFER, extra_args=["-r", "__ns:=/large"], env=env)
    try:
        probe = subprocess.run([sys.executable, str(root / "test" / "probe_process.py"), "--namespace", "large",
                                "--points-per-face", "26000", "--pairs", "3", "--best-effort", "--timeout", "60"],
                               env={**os.environ, **env}, capture_output=True, text=True, timeout=240)
    finally:
        output = stop_process(process)
    assert probe.returncode == 0, probe.stderr[-2000:]
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert result["discovered"], output[-2000:]
    assert result["source_bytes"] > 1_000_000 and result["target_bytes"] > 1_000_000
    assert result["answered"] == 3, output[-2000:]
    assert all(re_deg < 0.5 and te_m < 0.005 for re_deg, te_m in result["errors"])
