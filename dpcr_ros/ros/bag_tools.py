"""rosbag2 bags without rosbag2 (not on PyPI): replay into the live graph, record the node's outputs, and write the
sample bag. Bags are read and written with the pure-Python ``rosbags`` package, sqlite3 or MCAP storage, Jazzy types.

* ``bag_replay BAG [--rate R] [--namespace NS]``: publishes every message's raw CDR bytes as they are stored (no
  decode / re-encode) with the bag's relative timing, and /clock (rosgraph_msgs/Clock) so that nodes with
  ``use_sim_time`` follow the bag. Waits for subscribers first, so the first pair is not lost to discovery.
* ``bag_record BAG [--storage mcap|sqlite3] [--topics ...]``: subscribes the node's outputs raw and writes them.
* :func:`write_sample_bag`: a small bag of simulated pairs (source / target clouds, SC2 hypotheses as a PoseArray,
  ground truth as a TransformStamped on ``ground_truth``, a JSON ``sample_info`` with the sensor models, the preset
  and its correctness criterion); :func:`make_sample_bag` writes the demo's indoor (RGB-D) or outdoor (LiDAR) one
  (its pairs and their SC2 hypotheses: data.sample_pairs).

Topics in a sample bag (absolute, stamps equal per pair): /source_cloud, /target_cloud, /hypotheses, /ground_truth,
/sample_info.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from dpcr_ros.data.sources.samples import SAMPLE_DEFAULTS, SAMPLE_KINDS, sample_pairs, sc2_hypotheses

SOURCE_TOPIC, TARGET_TOPIC, HYPOTHESES_TOPIC = "/source_cloud", "/target_cloud", "/hypotheses"
GROUND_TRUTH_TOPIC, INFO_TOPIC = "/ground_truth", "/sample_info"
OUTPUT_TOPICS = ("selected_transform", "confidence", "accepted", "hypothesis_scores", "/diagnostics")
_OUTPUT_TYPES = {"selected_transform": "geometry_msgs/msg/TransformStamped", "confidence": "std_msgs/msg/Float32",
                 "accepted": "std_msgs/msg/Bool", "hypothesis_scores": "std_msgs/msg/Float32MultiArray",
                 "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray", "merged_cloud": "sensor_msgs/msg/PointCloud2"}
STORAGES = ("mcap", "sqlite3")


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _storage_plugin(storage: str):
    from rosbags.rosbag2 import StoragePlugin

    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


def _message_class(msgtype: str):
    """rclpy message class of a 'pkg/msg/Name' type name."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _rclpy_to_cdr(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


# -- the sample bag -------------------------------------------------------------------------------------------------

@dataclass
class BagPair:
    """What one pair of a bag holds (read back by :func:`read_pairs`)."""

    stamp_ns: int
    source: object  # sensor_msgs/PointCloud2 (rclpy)
    target: object
    hypotheses: object | None  # geometry_msgs/PoseArray
    transform_gt: np.ndarray | None


def write_sample_bag(path: str | os.PathLike, pairs: Sequence, storage: str = "mcap", voxel_m: float = 0.05,
                     hypotheses: Sequence[np.ndarray] | None = None, max_hypotheses: int = 200,
                     start_ns: int = 1_000_000_000, period_s: float = 1.0, source_frame: str = "camera",
                     target_frame: str = "map", overwrite: bool = False, preset: str = "indoor") -> Path:
    """Write simulated pairs (objects with ``source``, ``target``, ``transform_gt`` and optionally ``name``,
    ``overlap``, ``source_viewpoint``, ``target_viewpoint``: data.registration.RegistrationPair) as a bag.

    Clouds are voxelised at ``voxel_m`` (keeps the bag small). Hypotheses: ``hypotheses[k]`` (K, 4, 4) when given,
    else FPFH + SC2 on the voxelised clouds with the ``preset``'s front end (indoor or outdoor, at ``voxel_m``), the
    first ``max_hypotheses`` in SC2's rank order. ``sample_info`` records the preset and its correctness criterion
    (indoor 15 deg / 30 cm, outdoor KITTI's 5 deg / 60 cm), so a player can configure the node and judge answers.
    Pair k is stamped ``start_ns + k * period_s``; all its messages carry that stamp (and that bag time).
    Written to a temporary folder and renamed, so a crash leaves no half bag.
    """
    from rosbags.rosbag2 import Writer

    from dpcr_ros.clouds import voxel_downsample
    from dpcr_ros.ros.conversions import ns_to_stamp, pose_array_from_hypotheses, transform_to_msg
    from dpcr_ros.ros.pointcloud2 import cloud_to_msg
    from std_msgs.msg import String

    from dpcr_ros import presets

    if preset not in SAMPLE_KINDS:
        raise ValueError(f"preset must be one of {SAMPLE_KINDS}, got {preset!r}")
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
        shutil.rmtree(path)
    # rosbags names the storage file after the bag folder, so the temporary bag gets the final name, one level down.
    staging = path.with_name(f".{path.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    temporary = staging / path.name
    typestore = _typestore()
    criterion = presets.criterion(preset)
    info = {"pairs": [], "voxel_m": voxel_m, "source_frame": source_frame, "target_frame": target_frame,
            "preset": preset, "criterion": {"max_re_deg": criterion.max_re_deg, "max_te_m": criterion.max_te_m}}
    with Writer(temporary, version=9, storage_plugin=_storage_plugin(storage)) as writer:
        connections = {topic: writer.add_connection(topic, msgtype, typestore=typestore) for topic, msgtype in (
            (INFO_TOPIC, "std_msgs/msg/String"), (TARGET_TOPIC, "sensor_msgs/msg/PointCloud2"),
            (SOURCE_TOPIC, "sensor_msgs/msg/PointCloud2"), (HYPOTHESES_TOPIC, "geometry_msgs/msg/PoseArray"),
            (GROUND_TRUTH_TOPIC, "geometry_msgs/msg/TransformStamped"))}
        records = []
        for k, pair in enumerate(pairs):
            stamp_ns = int(start_ns + round(k * period_s * 1e9))
            source, target = voxel_downsample(pair.source, voxel_m), voxel_downsample(pair.target, voxel_m)
            stack = np.asarray(hypotheses[k]) if hypotheses is not None else sc2_hypotheses(
                source, target, voxel_m, max_hypotheses, preset, _origin(getattr(pair, "source_viewpoint", None)),
                _origin(getattr(pair, "target_viewpoint", None)))
            stamp = ns_to_stamp(stamp_ns)
            records.append((stamp_ns, [
                (TARGET_TOPIC, cloud_to_msg(target, target_frame, stamp)),
                (HYPOTHESES_TOPIC, pose_array_from_hypotheses(stack, target_frame, stamp)),
                (GROUND_TRUTH_TOPIC, transform_to_msg(pair.transform_gt, target_frame, source_frame, stamp)),
                (SOURCE_TOPIC, cloud_to_msg(source, source_frame, stamp))]))
            info["pairs"].append({
                "stamp_ns": stamp_ns, "name": getattr(pair, "name", f"pair_{k}"),
                "overlap": float(getattr(pair, "overlap", float("nan"))), "hypotheses": int(len(stack)),
                "source_points": int(len(source)), "target_points": int(len(target)),
                "source_viewpoint": _viewpoint_dict(getattr(pair, "source_viewpoint", None)),
                "target_viewpoint": _viewpoint_dict(getattr(pair, "target_viewpoint", None))})
        writer.write(connections[INFO_TOPIC], int(start_ns) - 1, _rclpy_to_cdr(String(data=json.dumps(info))))
        for stamp_ns, messages in records:
            for topic, msg in messages:
                writer.write(connections[topic], stamp_ns, _rclpy_to_cdr(msg))
    os.replace(temporary, path)
    staging.rmdir()
    return path


def make_sample_bag(path: str | os.PathLike, seed: int | None = None, kind: str = "indoor", storage: str = "mcap",
                    voxel_m: float | None = None, max_hypotheses: int | None = None,
                    overwrite: bool = False) -> Path:
    """The demo's sample bag of four pairs of one simulated scene, with SC2's hypotheses and the sensors' viewpoints.

    ``kind`` indoor: data.simulator.make_sample_pairs(seed) (a 3DMatch-like, two 3DLoMatch-like and one
    non-overlapping pair of RGB-D fragments, pinhole viewpoints), at 5 cm, at most 200 hypotheses each.
    ``kind`` outdoor: data.sample_pairs.outdoor_sample_pairs (LiDAR loop closures: a revisit the same way, one
    the other way, a low-overlap plane cut and a false loop in a look-alike street, spherical viewpoints), at 30 cm
    with the outdoor front end, at most 100 hypotheses each. ``seed`` / ``voxel_m`` / ``max_hypotheses`` None = the kind's
    (the bundled samples: indoor seed 0, outdoor seed 101).
    A few minutes on 2 CPU cores (SC2 dominates)."""
    if kind not in SAMPLE_KINDS:
        raise ValueError(f"kind must be one of {SAMPLE_KINDS}, got {kind!r}")
    default_seed, default_voxel_m, default_max = SAMPLE_DEFAULTS[kind]
    pairs = sample_pairs(kind, seed)
    return write_sample_bag(path, pairs, storage=storage, voxel_m=default_voxel_m if voxel_m is None else voxel_m,
                            max_hypotheses=default_max if max_hypotheses is None else max_hypotheses,
                            overwrite=overwrite, preset=kind, source_frame="lidar" if kind == "outdoor" else "camera")


def _origin(viewpoint) -> np.ndarray | None:
    """A viewpoint's sensor position in its cloud's frame (orients the normals as the node's pipeline does)."""
    return None if viewpoint is None else np.asarray(viewpoint.pose)[:3, 3]


def _viewpoint_dict(viewpoint) -> dict | None:
    """A Viewpoint as verifier_node parameters (svc.<side>.*), or None when unknown."""
    if viewpoint is None:
        return None
    from dpcr_ros.geometry import rotation_to_quaternion

    pose = np.asarray(viewpoint.pose)
    values = {"model": viewpoint.model,
              "pose": [*map(float, pose[:3, 3]), *map(float, rotation_to_quaternion(pose[:3, :3]))]}
    if viewpoint.model == "pinhole":
        values.update(fx=float(viewpoint.fx), fy=float(viewpoint.fy), cx=float(viewpoint.cx), cy=float(viewpoint.cy),
                      width=int(viewpoint.width), height=int(viewpoint.height))
    else:
        values.update(azimuth_resolution_deg=float(viewpoint.azimuth_resolution_deg),
                      elevation_resolution_deg=float(viewpoint.elevation_resolution_deg))
    return values


def read_info(path: str | os.PathLike) -> dict | None:
    """The JSON ``sample_info`` of a sample bag, or None when the bag has none."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    with Reader(Path(path)) as reader:
        connections = [c for c in reader.connections if c.topic == INFO_TOPIC]
        for _, _, raw in reader.messages(connections=connections):
            return json.loads(deserialize_message(bytes(raw), String).data)
    return None


def read_messages(path: str | os.PathLike, topics: Iterable[str] | None = None) -> list[tuple[str, int, object]]:
    """(topic, bag time ns, rclpy message) of every message of ``topics`` (all when None), in bag order."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    wanted = None if topics is None else set(topics)
    out = []
    with Reader(Path(path)) as reader:
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        classes = {c.id: _message_class(c.msgtype) for c in connections}
        for connection, timestamp, raw in reader.messages(connections=connections):
            out.append((connection.topic, int(timestamp), deserialize_message(bytes(raw), classes[connection.id])))
    return out


def read_pairs(path: str | os.PathLike) -> list[BagPair]:
    """The pairs of a sample bag, grouped by header stamp, in stamp order (pairs lacking a cloud are skipped)."""
    from dpcr_ros.ros.conversions import stamp_to_ns, transform_from_msg

    grouped: dict[int, dict[str, object]] = {}
    for topic, _, msg in read_messages(path, [SOURCE_TOPIC, TARGET_TOPIC, HYPOTHESES_TOPIC, GROUND_TRUTH_TOPIC]):
        grouped.setdefault(stamp_to_ns(msg.header.stamp), {})[topic] = msg
    pairs = []
    for stamp_ns in sorted(grouped):
        group = grouped[stamp_ns]
        if SOURCE_TOPIC in group and TARGET_TOPIC in group:
            gt = group.get(GROUND_TRUTH_TOPIC)
            pairs.append(BagPair(stamp_ns, group[SOURCE_TOPIC], group[TARGET_TOPIC], group.get(HYPOTHESES_TOPIC),
                                 None if gt is None else transform_from_msg(gt)))
    return pairs


def ground_truth(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """{stamp ns: 4 x 4 transform_gt} of a bag's ``ground_truth`` topic."""
    from dpcr_ros.ros.conversions import stamp_to_ns, transform_from_msg

    return {stamp_to_ns(msg.header.stamp): transform_from_msg(msg)
            for _, _, msg in read_messages(path, [GROUND_TRUTH_TOPIC])}


# -- replay ---------------------------------------------------------------------------------------------------------

def _rename(topic: str, namespace: str | None, remaps: dict[str, str]) -> str:
    if topic in remaps:
        return remaps[topic]
    if namespace:
        return "/" + namespace.strip("/") + "/" + topic.lstrip("/")
    return topic


class BagPlayer:
    """Plays a bag into the graph through an rclpy node (raw CDR pass-through) with /clock.

    ``rate`` scales the bag's timing (2 = twice as fast; 0 = as fast as possible). ``namespace`` is put in front of
    every topic but /clock; ``remaps`` maps bag topics to other names. ``wait_for_subscribers_s`` waits until each
    data topic has a subscriber (or the time is up) before the first message, and ``delay_s`` waits that much longer
    (``ros2 bag play --delay``). /clock runs at the bag's first time through both waits, so that every sim-time node
    (a recorder as much as the node under test) has a clock before the first message, however late it matched.
    """

    def __init__(self, node, path: str | os.PathLike, rate: float = 1.0, namespace: str | None = None,
                 remaps: dict[str, str] | None = None, topics: Iterable[str] | None = None, clock: bool = True,
                 clock_period_s: float = 0.01, wait_for_subscribers_s: float = 5.0, delay_s: float = 0.0):
        from rclpy.qos import QoSProfile
        from rosbags.rosbag2 import Reader
        from rosgraph_msgs.msg import Clock

        if rate < 0:
            raise ValueError(f"rate must be >= 0, got {rate}")
        if delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        self.node, self.path, self.rate = node, Path(path), float(rate)
        self.clock_period_s, self.wait_for_subscribers_s = clock_period_s, wait_for_subscribers_s
        self.delay_s = float(delay_s)
        self._reader = Reader(self.path)
        self._reader.open()
        wanted = None if topics is None else set(topics)
        self._connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        qos = QoSProfile(depth=100)  # reliable: accepted by reliable and best-effort subscribers alike
        self._publishers = {}
        for connection in self._connections:
            if connection.topic not in self._publishers:
                self._publishers[connection.topic] = node.create_publisher(
                    _message_class(connection.msgtype), _rename(connection.topic, namespace, remaps or {}), qos)
        self._clock = node.create_publisher(Clock, "/clock", QoSProfile(depth=10)) if clock else None
        self.published = 0

    def _publish_clock(self, bag_ns: int) -> None:
        if self._clock is not None:
            from rosgraph_msgs.msg import Clock

            from dpcr_ros.ros.conversions import ns_to_stamp

            self._clock.publish(Clock(clock=ns_to_stamp(bag_ns)))

    def wait_for_subscribers(self, clock_ns: int | None = None) -> bool:
        """Wait until the input topics of verifier_node (or, in other bags, every topic) have a subscriber, with
        /clock held at ``clock_ns`` meanwhile (when given)."""
        deadline = time.monotonic() + self.wait_for_subscribers_s
        inputs = [t for t in (SOURCE_TOPIC, TARGET_TOPIC, HYPOTHESES_TOPIC) if t in self._publishers]
        data = [self._publishers[t] for t in (inputs or self._publishers)]
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in data):
                return True
            self._hold_clock(clock_ns, 0.05)
        return False

    def _hold_clock(self, clock_ns: int | None, duration_s: float) -> None:
        """Sleep ``duration_s`` while publishing /clock at ``clock_ns`` every clock period."""
        end = time.monotonic() + duration_s
        while (remaining := end - time.monotonic()) > 0:
            if clock_ns is not None:
                self._publish_clock(clock_ns)
            time.sleep(min(remaining, self.clock_period_s))

    def play(self, stop: threading.Event | None = None) -> int:
        """Publish every message (blocking; the node must be spun elsewhere for discovery). Returns the count."""
        messages = self._reader.messages(connections=self._connections)
        first = next(messages, None)
        if first is None:
            return 0
        first_bag_ns = first[1]
        self.wait_for_subscribers(first_bag_ns)
        self._hold_clock(first_bag_ns, self.delay_s)
        start_wall = time.monotonic()
        for connection, bag_ns, raw in itertools.chain([first], messages):
            if stop is not None and stop.is_set():
                break
            if self.rate > 0:
                due = start_wall + (bag_ns - first_bag_ns) / 1e9 / self.rate
                # Keep /clock moving while waiting, as `ros2 bag play --clock` does.
                while (remaining := due - time.monotonic()) > 0:
                    time.sleep(min(remaining, self.clock_period_s))
                    elapsed_bag_ns = int((time.monotonic() - start_wall) * self.rate * 1e9)
                    self._publish_clock(min(first_bag_ns + elapsed_bag_ns, bag_ns))
            self._publish_clock(bag_ns)
            self._publishers[connection.topic].publish(bytes(raw))  # raw CDR, as stored
            self.published += 1
        return self.published

    def close(self) -> None:
        self._reader.close()


def replay_main(argv: list[str] | None = None) -> int:
    """Console script ``bag_replay``."""
    import rclpy

    parser = argparse.ArgumentParser(prog="bag_replay", description="Play a rosbag2 bag (sqlite3 or MCAP) into the "
                                     "ROS graph with /clock; messages go out as stored (raw CDR).")
    parser.add_argument("bag", type=Path)
    parser.add_argument("--rate", type=float, default=1.0, help="time scale (2 = twice as fast, 0 = no pacing)")
    parser.add_argument("--namespace", default=None, help="put every topic (but /clock) under this namespace")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="rename a bag topic")
    parser.add_argument("--topics", nargs="+", default=None, help="play only these bag topics")
    parser.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    parser.add_argument("--wait", type=float, default=5.0, help="seconds to wait for subscribers first")
    parser.add_argument("--delay", type=float, default=0.0,
                        help="seconds to wait after that, /clock running at the bag's start (ros2 bag play --delay)")
    args, ros_args = parser.parse_known_args(argv)
    for name in ("rate", "wait", "delay"):
        if getattr(args, name) < 0:
            parser.error(f"--{name} must be >= 0, got {getattr(args, name)}")
    remaps = dict(item.split(":=", 1) for item in args.remap)
    if not args.bag.exists():
        print(f"bag_replay: {args.bag} does not exist", file=sys.stderr)
        return 2
    rclpy.init(args=ros_args)
    # Publishing and discovery need no spinning (DDS threads do the matching), so there is no executor to stop.
    node = rclpy.create_node("bag_replay")
    player = BagPlayer(node, args.bag, args.rate, args.namespace, remaps, args.topics, not args.no_clock,
                       wait_for_subscribers_s=args.wait, delay_s=args.delay)
    try:
        count = player.play()
        node.get_logger().info(f"played {count} messages from {args.bag}")
        time.sleep(0.5)  # let reliable publishers hand the last messages over
    except KeyboardInterrupt:
        pass
    finally:
        player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# -- record ---------------------------------------------------------------------------------------------------------

class BagRecorder:
    """Subscribes ``topics`` raw and writes every message to a new bag (bag time = the node's clock at receipt,
    sim time when ``use_sim_time`` is set; a message that arrives before the first /clock is written with the
    clock's first time). Call :meth:`close` to finish the bag."""

    def __init__(self, node, path: str | os.PathLike, topics: dict[str, str] | None = None, storage: str = "mcap"):
        from rclpy.qos import QoSProfile
        from rosbags.rosbag2 import Writer

        self.node, self.path = node, Path(path)
        self._lock = threading.Lock()
        self._writer = Writer(self.path, version=9, storage_plugin=_storage_plugin(storage))
        self._writer.open()
        typestore = _typestore()
        self.counts: dict[str, int] = {}
        topics = dict(topics or {t: _OUTPUT_TYPES[t] for t in OUTPUT_TOPICS})
        for topic, msgtype in topics.items():
            resolved = node.resolve_topic_name(topic)
            connection = self._writer.add_connection(resolved, msgtype, typestore=typestore)
            self.counts[resolved] = 0
            node.create_subscription(_message_class(msgtype), topic,
                                     lambda raw, c=connection: self._write(c, raw), QoSProfile(depth=100), raw=True)
        self._sim_time = bool(node.get_parameter("use_sim_time").value)
        self._held: list = []
        self._closed = False

    def _write(self, connection, raw: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            now = self.node.get_clock().now().nanoseconds
            if now == 0 and self._sim_time:
                # sim time before the first /clock message: hold the message, stamp it once the clock runs
                self._held.append((connection, raw))
                return
            for held_connection, held_raw in self._held:
                self._writer.write(held_connection, now, held_raw)
                self.counts[held_connection.topic] += 1
            self._held.clear()
            self._writer.write(connection, now, raw)
            self.counts[connection.topic] += 1

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                for connection, raw in self._held:  # the clock never ran: keep them, at time 0
                    self._writer.write(connection, 0, raw)
                    self.counts[connection.topic] += 1
                self._closed = True
                self._writer.close()


def record_main(argv: list[str] | None = None) -> int:
    """Console script ``bag_record``: records the verifier's outputs until Ctrl-C or ``--duration``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    parser = argparse.ArgumentParser(prog="bag_record", description="Record verifier_node's outputs to a rosbag2 "
                                     "bag (raw CDR, written with rosbags).")
    parser.add_argument("bag", type=Path, help="output bag folder (must not exist)")
    parser.add_argument("--storage", choices=STORAGES, default="mcap")
    parser.add_argument("--topics", nargs="+", default=None, metavar="TOPIC[=pkg/msg/Type]",
                        help=f"topics to record (default: {' '.join(OUTPUT_TOPICS)}); a type is needed for "
                             "topics other than the node's outputs")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = Ctrl-C)")
    args, ros_args = parser.parse_known_args(argv)
    topics = None
    if args.topics:
        topics = {}
        for item in args.topics:
            topic, _, msgtype = item.partition("=")
            msgtype = msgtype or _OUTPUT_TYPES.get(topic) or _OUTPUT_TYPES.get(topic.lstrip("/"))
            if msgtype is None:
                parser.error(f"topic {topic!r} needs a type: {topic}=pkg/msg/Type")
            topics[topic] = msgtype
    if args.bag.exists():
        parser.error(f"{args.bag} exists")
    rclpy.init(args=ros_args)
    node = rclpy.create_node("bag_record")
    recorder = BagRecorder(node, args.bag, topics, args.storage)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    # scripts (and the tests) start a replay only after this line, so no output is published before we listen
    print(f"bag_record: recording {', '.join(recorder.counts)} to {args.bag}", flush=True)
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while rclpy.ok() and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        recorder.close()
        print(f"bag_record: wrote {args.bag}: " + ", ".join(f"{t} {n}" for t, n in recorder.counts.items()))
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
