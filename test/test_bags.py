"""Bags written with rosbags (MCAP and sqlite3) replayed into a running verifier_node with /clock; its outputs
recorded to a bag and checked against the ground truth stored in the input bag."""

from __future__ import annotations

import os
import random

if "ROS_DOMAIN_ID" not in os.environ:
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from dpcr_ros.geometry import transform_errors  # noqa: E402
from dpcr_ros.ros import bag_tools  # noqa: E402
from dpcr_ros.ros.conversions import hypotheses_from_pose_array, stamp_to_ns, transform_from_msg  # noqa: E402
from dpcr_ros.ros.pointcloud2 import cloud_from_msg  # noqa: E402
from dpcr_ros.ros.verifier_node import VerifierNode  # noqa: E402
from ros_support import room_pair, start_node_process, stop_process  # noqa: E402

CHAMFER = {"scorer": "chamfer", "accept_threshold": -0.03, "sync.queue_size": 10, "pending_queue_size": 10}
START_NS = 5_000_000_000


@pytest.fixture(scope="module")
def pairs():
    return [room_pair(seed=seed) for seed in (3, 4)]


def _write(tmp_path, pairs, storage):
    return bag_tools.write_sample_bag(tmp_path / f"input_{storage}", pairs, storage=storage, voxel_m=0.05,
                                      hypotheses=[p.hypotheses for p in pairs], start_ns=START_NS, period_s=0.5,
                                      source_frame="lidar", target_frame="map")


def _check_recorded(recorded: Path, input_bag: Path, expected: int) -> None:
    gt = bag_tools.ground_truth(input_bag)
    assert len(gt) == expected
    messages = bag_tools.read_messages(recorded)
    transforms = [(t, m) for topic, t, m in messages if topic.endswith("/selected_transform")]
    assert len(transforms) == expected
    for bag_time_ns, msg in transforms:
        stamp = stamp_to_ns(msg.header.stamp)
        re_deg, te_m = transform_errors(transform_from_msg(msg), gt[stamp])
        assert re_deg < 0.5 and te_m < 0.005
        assert msg.header.frame_id == "map" and msg.child_frame_id == "lidar"
        # The recorder's clock is the bag's /clock: receipt times sit just after the pair's own stamp.
        assert stamp <= bag_time_ns < stamp + 5_000_000_000
    assert sum(topic.endswith("/accepted") for topic, _, _ in messages) == expected
    assert any(topic == "/diagnostics" for topic, _, _ in messages)


def test_sample_bag_holds_clouds_hypotheses_and_ground_truth(tmp_path, pairs):
    bag = _write(tmp_path, pairs, "mcap")
    read = bag_tools.read_pairs(bag)
    assert [p.stamp_ns for p in read] == [START_NS, START_NS + 500_000_000]
    for pair, back in zip(pairs, read):
        np.testing.assert_allclose(back.transform_gt, pair.transform_gt, atol=1e-6)
        hypotheses = hypotheses_from_pose_array(back.hypotheses).hypotheses
        np.testing.assert_allclose(hypotheses, pair.hypotheses, atol=1e-6)
        assert len(cloud_from_msg(back.source)) <= len(pair.source)  # voxelised
    info = bag_tools.read_info(bag)
    assert [p["stamp_ns"] for p in info["pairs"]] == [START_NS, START_NS + 500_000_000]


def test_sample_bag_hypotheses_come_from_sc2_when_not_given(tmp_path):
    pair = room_pair(seed=5)
    bag = bag_tools.write_sample_bag(tmp_path / "sc2", [pair], storage="sqlite3", voxel_m=0.1, max_hypotheses=50)
    hypotheses = hypotheses_from_pose_array(bag_tools.read_pairs(bag)[0].hypotheses).hypotheses
    assert 1 <= len(hypotheses) <= 50
    re_deg, te_m = transform_errors(hypotheses, pair.transform_gt)
    assert ((re_deg < 5) & (te_m < 0.1)).any()


def test_existing_bag_is_not_overwritten_by_default(tmp_path, pairs):
    bag = _write(tmp_path, pairs[:1], "mcap")
    with pytest.raises(FileExistsError):
        _write(tmp_path, pairs[:1], "mcap")
    assert bag.is_dir()


def test_replay_runs_the_clock_at_the_bags_start_through_its_delay(tmp_path, pairs):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    input_bag = _write(tmp_path, pairs[:1], "mcap")
    context = rclpy.Context()
    rclpy.init(context=context)
    events: list[tuple[str, int, float]] = []
    try:
        listener = rclpy.create_node("listener", context=context)
        listener.create_subscription(Clock, "/clock", lambda m: events.append(
            ("clock", stamp_to_ns(m.clock), time.monotonic())), 100)
        listener.create_subscription(PointCloud2, "/source_cloud", lambda m: events.append(
            ("source", stamp_to_ns(m.header.stamp), time.monotonic())), 10)
        player_node = rclpy.create_node("player", context=context)
        # only /source_cloud has a listener, so the wait for subscribers runs out (3 s) before the bag plays
        player = bag_tools.BagPlayer(player_node, input_bag, rate=0.0, wait_for_subscribers_s=3.0, delay_s=0.5)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        start = time.monotonic()
        assert player.play() == 5
        deadline = time.monotonic() + 10
        while not any(kind == "source" for kind, _, _ in events) and time.monotonic() < deadline:
            time.sleep(0.05)
        player.close()
        executor.shutdown()
    finally:
        rclpy.try_shutdown(context=context)
    first_data = next(i for i, (kind, _, _) in enumerate(events) if kind == "source")
    before = [(ns, t) for kind, ns, t in events[:first_data] if kind == "clock"]
    # the clock stood at the bag's first time (sample_info, just before the pair), for most of the delay, before the
    # first cloud went out
    first_ns = min(bag_ns for _, bag_ns, _ in bag_tools.read_messages(input_bag))
    assert START_NS - 1_000_000_000 < first_ns <= START_NS
    assert before and before[0][0] == first_ns and all(first_ns <= ns <= START_NS for ns, _ in before)
    assert before[-1][1] - before[0][1] > 0.3
    assert events[first_data][2] - start >= 0.5


def test_mcap_bag_replayed_into_a_sim_time_node_and_recorded(tmp_path, pairs):
    input_bag = _write(tmp_path, pairs, "mcap")
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = VerifierNode(context=context, namespace="bagmcap", parameter_overrides=[
            Parameter(k, value=v) for k, v in {**CHAMFER, "use_sim_time": True}.items()])
        recorder_node = rclpy.create_node("recorder", namespace="bagmcap", context=context,
                                          parameter_overrides=[Parameter("use_sim_time", value=True)])
        recorder = bag_tools.BagRecorder(recorder_node, tmp_path / "recorded_mcap", storage="mcap")
        player_node = rclpy.create_node("player", context=context)
        player = bag_tools.BagPlayer(player_node, input_bag, rate=2.0, namespace="bagmcap",
                                     wait_for_subscribers_s=10.0)
        executor = SingleThreadedExecutor(context=context)
        for n in (node, recorder_node, player_node):
            executor.add_node(n)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        assert player.play() == 2 * 4 + 1  # 4 topics per pair + sample_info
        deadline = time.monotonic() + 30
        while recorder.counts["/bagmcap/selected_transform"] < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # the diagnostics of the last pair
        recorder.close()
        player.close()
        assert node.get_clock().now().nanoseconds >= START_NS  # the node follows /clock
        executor.shutdown()
        for n in (node, recorder_node, player_node):
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    _check_recorded(tmp_path / "recorded_mcap", input_bag, expected=2)


def test_sqlite3_bag_through_the_console_scripts_and_a_node_process(tmp_path, pairs):
    input_bag = _write(tmp_path, pairs, "sqlite3")
    bin_dir = Path(sys.executable).parent
    replay, record = shutil.which("bag_replay", path=str(bin_dir)), shutil.which("bag_record", path=str(bin_dir))
    assert replay and record, "console scripts not installed (scripts/bootstrap.sh installs the package)"
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(100, 199)))
    node = start_node_process({**CHAMFER, "use_sim_time": True}, extra_args=["-r", "__ns:=/bagsql"], env=env)
    recorded = tmp_path / "recorded_sqlite3"
    recorder = subprocess.Popen([record, str(recorded), "--storage", "sqlite3", "--duration", "40", "--ros-args",
                                 "-r", "__ns:=/bagsql", "-p", "use_sim_time:=true"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # replay only once the recorder listens: it once started after the node had answered (0 messages recorded)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "bag_record: recording" not in _peek(recorder):
            assert recorder.poll() is None, _peek(recorder)[-2000:]
            time.sleep(0.2)
        assert "bag_record: recording" in _peek(recorder), "bag_record did not start"
        time.sleep(1.0)  # discovery between the recorder's subscriptions and the node's publishers
        # --delay: /clock runs for 2 s before the first message, so the recorder has a clock even when it matches
        # the replay later than the node does (it once had none, and wrote the node's answers at bag time 0)
        played = subprocess.run([replay, str(input_bag), "--rate", "2", "--namespace", "bagsql", "--wait", "20",
                                 "--delay", "2"],
                                env=env, capture_output=True, text=True, timeout=60)
        assert played.returncode == 0, played.stderr[-2000:]
        assert "played 9 messages" in played.stderr + played.stdout
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and "pair 5.500000000 s" not in _peek(node):
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        recorder_output = _peek(recorder) + (stop_process(recorder) or "")  # what was peeked at, then the rest
        node_output = _peek(node) + (stop_process(node) or "")
    assert "bagsql/selected_transform 2" in recorder_output, recorder_output[-2000:] + node_output[-2000:]
    _check_recorded(recorded, input_bag, expected=2)


_seen: dict[int, str] = {}


def _peek(process: subprocess.Popen) -> str:
    """Output of a running process so far (non-blocking)."""
    import fcntl

    stream = process.stdout
    flags = fcntl.fcntl(stream, fcntl.F_GETFL)
    fcntl.fcntl(stream, fcntl.F_SETFL, flags | os.O_NONBLOCK)
    try:
        chunk = stream.read()
    except (BlockingIOError, TypeError):
        chunk = None
    _seen[process.pid] = _seen.get(process.pid, "") + (chunk or "")
    return _seen[process.pid]


def test_demo_prints_the_table_with_errors_against_the_bag_ground_truth(tmp_path, pairs, capsys):
    from dpcr_ros.ros import demo

    bag = _write(tmp_path, pairs, "mcap")
    rows_file = tmp_path / "rows.json"
    assert demo.main(["--bag", str(bag), "--scorer", "chamfer", "--accept-threshold", "-0.03", "--rate", "0",
                      "--timeout", "60", "--json", str(rows_file)]) == 0
    printed = capsys.readouterr().out
    assert "| pair | overlap | hypotheses (correct) |" in printed and "2 of 2 pairs answered; 2 accepted" in printed
    assert "2 of 2 accept / reject decisions right" in printed
    import json

    rows = json.loads(rows_file.read_text())
    assert [row["selected"] for row in rows] == ["2", "2"]
    assert all(row["correct"] and row["re_deg"] < 0.5 and row["te_m"] < 0.005 for row in rows)
    assert [row["correct_in_list"] for row in rows] == [1, 1] and {row["decision"] for row in rows} == {"true accept"}


def test_demo_reports_a_missing_model_and_fails(tmp_path, pairs, capsys):
    from dpcr_ros.ros import demo

    bag = _write(tmp_path, pairs[:1], "mcap")
    missing = tmp_path / "missing.pt"
    assert demo.main(["--bag", str(bag), "--model-path", str(missing), "--rate", "0", "--timeout", "20"]) == 1
    assert str(missing) in capsys.readouterr().err
