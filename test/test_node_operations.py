"""verifier_node as SLAM stacks run it, against live node processes: it stops promptly on SIGINT / SIGTERM in the
middle of a long verification, the lifecycle variant's transitions, warnings throttled with counts, the stamped
verdict (PoseWithCovarianceStamped) and the loop-closure client example."""

from __future__ import annotations

import importlib.util
import os
import random
import re
import signal
import sys
import time

if "ROS_DOMAIN_ID" not in os.environ:  # scripts/test.sh sets one; a bare pytest run gets its own too
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from dpcr_ros.geometry import perturb_transform, transform_errors  # noqa: E402
from dpcr_ros.ros.conversions import format_stamp, transform_from_pose  # noqa: E402
from dpcr_ros.ros.verifier_node import WarningThrottle  # noqa: E402
from ros_support import (Probe, room_pair, spin_until, start_node_process, stop_process, values,  # noqa: E402
                         wait_for_subscribers)

ROOT = Path(__file__).resolve().parents[1]
SECOND = 1_000_000_000
CHAMFER = {"scorer": "chamfer", "accept_threshold": -0.02}  # chamfer is -(mean truncated distance) in metres
LIFECYCLE = [sys.executable, "-m", "dpcr_ros.ros.verifier_lifecycle_node"]


@pytest.fixture(scope="module")
def pair():
    return room_pair(seed=3)


class _Remote:
    """A node process and a probe beside it, in one namespace."""

    def __init__(self, context, namespace: str, parameters: dict, executable=None):
        self.namespace = namespace
        self.process = start_node_process(parameters, extra_args=["-r", f"__ns:=/{namespace}"],
                                          executable=executable)
        self.probe = Probe(namespace=namespace, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.probe)
        self.output = ""

    def discovered(self, timeout_s: float = 180.0) -> bool:
        # generous: loading and warming the decision model takes 2 s on an idle machine, a minute on a loaded one
        return wait_for_subscribers(self.executor, [self.probe.pub_source, self.probe.pub_target,
                                                    self.probe.pub_hypotheses], timeout_s)

    def close(self) -> str:
        self.executor.shutdown()
        self.probe.destroy_node()
        self.output = stop_process(self.process)
        return self.output


# -- prompt shutdown -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_a_long_verification_stops_the_node_at_once_with_exit_code_0(context, pair, signal_number):
    # 1500 hypotheses, none able to stop Algorithm 1 early (threshold 1.0): about a minute of decision-model scoring.
    rng = np.random.default_rng(1)
    hypotheses = np.stack([perturb_transform(pair.transform_gt, rng.uniform(30, 60), rng.uniform(0.5, 1.0), rng)
                           for _ in range(1500)])
    remote = _Remote(context, f"stop_{signal_number.name.lower()}",
                     {"max_kept": 1500, "score_threshold": 1.0, "diagnostics_period": 0.2})
    try:
        assert remote.discovered(), "node process not discovered"
        stamp = 40 * SECOND
        remote.probe.publish_pair(pair, stamp, hypotheses=hypotheses)
        verifying = lambda: any(values(s).get("verifying_stamp") == format_stamp(stamp)  # noqa: E731
                                for s in remote.probe.periodic_statuses())
        assert spin_until(remote.executor, verifying, 30.0), "the verification did not start"
        started = time.monotonic()
        remote.process.send_signal(signal_number)
        remote.process.wait(timeout=20)
        waited_s = time.monotonic() - started
    finally:
        output = remote.close()
    assert remote.process.returncode == 0, output[-3000:]
    assert "terminate called" not in output and "Traceback" not in output, output[-3000:]
    # The verification had most of its minute left; the node did not wait for it (bench_shutdown.py times this).
    assert waited_s < 10.0, output[-3000:]
    assert not remote.probe.out.transforms


def test_signal_to_an_idle_node_exits_with_code_0(context):
    remote = _Remote(context, "stop_idle", CHAMFER)
    try:
        assert remote.discovered(), "node process not discovered"
        remote.process.send_signal(signal.SIGTERM)
        remote.process.wait(timeout=20)
    finally:
        output = remote.close()
    assert remote.process.returncode == 0, output[-3000:]


# -- lifecycle -------------------------------------------------------------------------------------------------------

class _LifecycleClient:
    def __init__(self, remote: _Remote):
        prefix = f"/{remote.namespace}/verifier_node"
        self.remote = remote
        self.change = remote.probe.create_client(ChangeState, f"{prefix}/change_state")
        self.get = remote.probe.create_client(GetState, f"{prefix}/get_state")
        self.set_parameters = remote.probe.create_client(SetParameters, f"{prefix}/set_parameters")

    def _call(self, client, request, timeout_s: float = 60.0, attempts: int = 1):
        """The service's answer; a request that may be repeated (``attempts`` > 1: a query, a parameter set to the
        same value) is sent again when unanswered: with the service just discovered, DDS can drop a response whose
        reader the server has not matched yet (a full CI run lost the first get_state once, rerun alone it passes)."""
        assert spin_until(self.remote.executor, client.service_is_ready, 30.0), f"{client.srv_name} not available"
        for _ in range(attempts):
            future = client.call_async(request)
            if spin_until(self.remote.executor, future.done, timeout_s / attempts):
                return future.result()
            client.remove_pending_request(future)
        raise AssertionError(f"{client.srv_name} did not answer in {timeout_s:g} s ({attempts} requests)")

    def state(self) -> int:
        return self._call(self.get, GetState.Request(), attempts=4).current_state.id

    def transition(self, transition_id: int) -> bool:
        return self._call(self.change, ChangeState.Request(transition=Transition(id=transition_id))).success

    def set_string(self, name: str, value: str) -> bool:
        parameter = ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                  string_value=value))
        return self._call(self.set_parameters, SetParameters.Request(parameters=[parameter]),
                          attempts=4).results[0].successful


def _subscribed(remote: _Remote) -> bool:
    return remote.probe.pub_source.get_subscription_count() > 0


def test_lifecycle_node_verifies_only_while_active_and_refuses_a_bad_model_at_configure(context, pair, tmp_path):
    remote = _Remote(context, "lifecycle", CHAMFER, executable=LIFECYCLE)
    lifecycle = _LifecycleClient(remote)
    try:
        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert lifecycle.transition(Transition.TRANSITION_CONFIGURE)
        assert lifecycle.state() == State.PRIMARY_STATE_INACTIVE
        assert not spin_until(remote.executor, lambda: _subscribed(remote), 1.0), "inactive node subscribed"

        assert lifecycle.transition(Transition.TRANSITION_ACTIVATE)
        assert lifecycle.state() == State.PRIMARY_STATE_ACTIVE
        assert remote.discovered(30.0)
        stamp = 50 * SECOND
        remote.probe.publish_pair(pair, stamp)
        assert spin_until(remote.executor, lambda: remote.probe.out.selected_poses, 30.0)
        pose = remote.probe.out.selected_poses[-1]
        assert pose.header.stamp.sec == 50 and pose.header.frame_id == "map"
        re_deg, te_m = transform_errors(transform_from_pose(pose.pose.pose), pair.transform_gt)
        assert re_deg < 0.5 and te_m < 0.005

        assert lifecycle.transition(Transition.TRANSITION_DEACTIVATE)
        assert spin_until(remote.executor, lambda: not _subscribed(remote), 10.0), "inactive node still subscribed"
        remote.probe.clear()
        remote.probe.publish_pair(pair, 51 * SECOND)
        assert not spin_until(remote.executor, lambda: remote.probe.out.transforms, 2.0)

        assert lifecycle.transition(Transition.TRANSITION_CLEANUP)
        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        # Unconfigured, the start-up parameters may change; a model that does not load fails configure.
        bad_model = tmp_path / "garbage.pt"
        bad_model.write_bytes(b"not a checkpoint")
        assert lifecycle.set_string("scorer", "decision") and lifecycle.set_string("model_path", str(bad_model))
        assert not lifecycle.transition(Transition.TRANSITION_CONFIGURE)
        assert lifecycle.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert lifecycle.set_string("scorer", "chamfer")
        assert lifecycle.transition(Transition.TRANSITION_CONFIGURE)
        assert not lifecycle.set_string("scorer", "icp_fitness"), "a start-up parameter changed while configured"

        assert lifecycle.transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
        assert lifecycle.state() == State.PRIMARY_STATE_FINALIZED
    finally:
        output = remote.close()
    assert remote.process.returncode == 0, output[-3000:]
    assert "configure failed: cannot load the decision model" in output


# -- throttled warnings ----------------------------------------------------------------------------------------------

def test_warning_throttle_logs_once_per_period_and_counts_the_rest():
    throttle = WarningThrottle(period_s=2.0)
    admitted = [throttle.admit("stale_stamp", now_s) for now_s in (0.0, 0.5, 1.0, 1.9, 2.1, 2.2)]
    assert admitted == [0, None, None, None, 3, None]  # the line at 2.1 s names the 3 held back
    assert throttle.admit("worker_busy", 2.2) == 0  # each kind has its own period
    assert throttle.flush(3.0) == []  # stale_stamp's period since 2.1 s is not over yet
    assert throttle.flush(4.2) == [("stale_stamp", 1)]
    assert throttle.held_total == 4


def test_a_flood_of_refused_pairs_is_a_few_log_lines_with_counts_and_every_one_is_counted(context, pair):
    period = 2.0  # the log throttle's period (s)
    remote = _Remote(context, "flood", {**CHAMFER, "stale_stamp_limit": 1.0, "log.throttle_period": period,
                                        "diagnostics_period": 0.2, "sync.queue_size": 50})
    flood = 40
    try:
        assert remote.discovered(), "node process not discovered"
        old_ns = time.time_ns() - 1000 * SECOND  # every pair is 1000 s old: refused as stale
        started = time.monotonic()
        sent = 0
        while len(remote.probe.verification_statuses()) < flood and sent < 2 * flood:
            # one pair at a time (the node's sensor-data subscriptions keep 5 messages, a burst would lose some);
            # a pair lost on the way (best effort) is not answered: the next one, with a new stamp, takes its place
            answered = len(remote.probe.verification_statuses())
            remote.probe.publish_pair(pair, old_ns + sent * SECOND)
            sent += 1
            spin_until(remote.executor, lambda: len(remote.probe.verification_statuses()) > answered, 10.0)
        assert len(remote.probe.verification_statuses()) == flood, f"{sent} pairs sent"
        flood_s = time.monotonic() - started
        # Once the throttle's period is over, the periodic status logs what it held back.
        counted = lambda: any(values(s).get("refused_stale_stamp") == str(flood)  # noqa: E731
                              for s in remote.probe.periodic_statuses())
        assert spin_until(remote.executor, counted, 10.0), values(remote.probe.periodic_statuses()[-1])
        spin_until(remote.executor, lambda: False, period + 1.0)
        status = values(remote.probe.periodic_statuses()[-1])
    finally:
        output = remote.close()
    assert all(values(s)["refusal_kind"] == "stale_stamp" for s in remote.probe.verification_statuses())
    # a line that names what it held back ends "[N more like this in the last 2 s, not logged]"
    logged = re.findall(r"refused: stale stamp.*?(?:\[(\d+) more like this[^\]]*\])?$", output, flags=re.M)
    summarised = [int(n) for n in re.findall(r"(\d+) more stale stamp warnings in the last", output)]
    assert 1 <= len(logged) <= 2 + flood_s / period, output[-3000:]  # one line per throttle period at most
    # every refusal is either a log line or counted in one
    assert len(logged) + sum(int(n) for n in logged if n) + sum(summarised) == flood, output[-3000:]
    unpaired = sum(int(v) for key, v in status.items() if key.startswith("sync_dropped_"))
    if not unpaired:  # a lost message's partners are dropped by the synchroniser, with warnings of their own
        assert int(status["warnings_not_logged"]) == flood - len(logged)


# -- the stamped verdict and the loop-closure client -----------------------------------------------------------------

def _client_module():
    spec = importlib.util.spec_from_file_location("loop_closure_client", ROOT / "examples" / "loop_closure_client.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_loop_closure_client_gets_the_verdict_of_its_stamp_accepted_rejected_or_timed_out(context, pair):
    from dpcr_ros.ros.conversions import pose_array_from_hypotheses
    from dpcr_ros.ros.pointcloud2 import cloud_to_msg

    example = _client_module()
    process = start_node_process(CHAMFER, extra_args=["-r", "__ns:=/client"])
    client = example.LoopClosureClient(namespace="client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client)
    rng = np.random.default_rng(2)
    far_off = np.stack([perturb_transform(pair.transform_gt, rng.uniform(90, 150), rng.uniform(1.5, 3.0), rng)
                        for _ in range(4)])

    def request(hypotheses, stamp_ns):
        client.request(cloud_to_msg(pair.source, "lidar"), cloud_to_msg(pair.target, "map"),
                       pose_array_from_hypotheses(hypotheses, "map"), stamp_ns)
    try:
        assert client.wait_for_verifier(executor, 180.0), "node process not discovered"
        # a first candidate until answered: the inputs are best-effort, and samples sent right after discovery can
        # be lost before the node's side has matched the client's publishers (as a SLAM stream loses a scan)
        for first in (50 * SECOND, 51 * SECOND, 52 * SECOND):
            request(pair.hypotheses, first)
            if client.wait_for_verdict(executor, first, 20.0) is not None:
                break
        else:
            raise AssertionError("no verdict for any of 3 first candidates")
        request(pair.hypotheses, 60 * SECOND)
        accepted = client.wait_for_verdict(executor, 60 * SECOND, 30.0)
        request(far_off, 61 * SECOND)
        rejected = client.wait_for_verdict(executor, 61 * SECOND, 30.0)
        client.pub_source.publish(cloud_to_msg(pair.source, "lidar"))  # a candidate whose other inputs never come
        missing = client.wait_for_verdict(executor, 0, 2.0)
    finally:
        executor.shutdown()
        client.destroy_node()
        output = stop_process(process)
    assert accepted is not None and accepted.accepted, output[-3000:]
    re_deg, te_m = transform_errors(accepted.transform, pair.transform_gt)
    assert re_deg < 0.5 and te_m < 0.005
    assert np.all(np.linalg.eigvalsh(accepted.covariance) > 0)
    assert rejected is not None and not rejected.accepted and "accept_threshold" in rejected.reason
    assert missing is None


def test_selected_pose_covariance_is_wider_for_a_worse_fit(context, pair):
    """The same pair, answered once with the right hypothesis and once with one 3 deg / 5 cm off it (both accepted
    by a loose threshold): the off one fits worse, so its published covariance is wider."""
    rng = np.random.default_rng(4)
    slightly_off = perturb_transform(pair.transform_gt, 3.0, 0.05, rng)[None]
    remote = _Remote(context, "covariance", {"scorer": "chamfer", "accept_threshold": -1.0,
                                              "refinement.enabled": False})
    try:
        assert remote.discovered(), "node process not discovered"
        answered = lambda stamp: any(p.header.stamp.sec == stamp for p in remote.probe.out.accepted_poses)  # noqa
        for stamp, hypotheses in ((70, pair.transform_gt[None]), (71, slightly_off)):
            # one pair at a time (the node's sensor-data subscriptions keep 5 messages), sent again if the first
            # send raced the node's side of discovery
            for _ in range(3):
                remote.probe.publish_pair(pair, stamp * SECOND, hypotheses=hypotheses)
                if spin_until(remote.executor, lambda: answered(stamp), 15.0):
                    break
    finally:
        output = remote.close()
    assert answered(70) and answered(71), output[-3000:]
    by_stamp = {pose.header.stamp.sec: np.asarray(pose.pose.covariance).reshape(6, 6)
                for pose in remote.probe.out.accepted_poses}
    assert np.all(np.diag(by_stamp[71]) > np.diag(by_stamp[70]))
