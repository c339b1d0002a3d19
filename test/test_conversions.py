"""geometry_msgs <-> numpy: hypotheses PoseArray (repairs and refusals), TransformStamped, exact stamp text."""

import numpy as np
import pytest

from dpcr_ros.errors import InvalidTransformError, NoHypothesesError
from dpcr_ros.geometry import make_transform, random_rotation
from dpcr_ros.ros.conversions import (format_stamp, hypotheses_from_pose_array, ns_to_stamp, parse_stamp,
                                      pose_array_from_hypotheses, stamp_to_ns, transform_from_msg, transform_to_msg)


def _hypotheses(rng, count=4):
    return np.stack([make_transform(random_rotation(rng), rng.normal(size=3)) for _ in range(count)])


def test_pose_array_round_trip_keeps_order_and_values(rng):
    hypotheses = _hypotheses(rng)
    read = hypotheses_from_pose_array(pose_array_from_hypotheses(hypotheses, "map"))
    np.testing.assert_allclose(read.hypotheses, hypotheses, atol=1e-9)
    assert read.invalid == [] and read.normalised == []


def test_nan_and_zero_quaternions_are_refused_per_pose_and_non_unit_ones_normalised(rng):
    hypotheses = _hypotheses(rng)
    msg = pose_array_from_hypotheses(hypotheses, "map")
    msg.poses[0].orientation.w = float("nan")
    q = msg.poses[1].orientation
    q.x = q.y = q.z = q.w = 0.0
    msg.poses[2].orientation.w *= 2.0
    read = hypotheses_from_pose_array(msg)
    assert read.invalid == [0, 1] and read.normalised == [2]
    assert np.isnan(read.hypotheses[:2]).all()
    rotation = read.hypotheses[2, :3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(read.hypotheses[3], hypotheses[3], atol=1e-9)


def test_pose_array_without_usable_pose_or_empty_is_refused(rng):
    msg = pose_array_from_hypotheses(_hypotheses(rng, 2), "map")
    for pose in msg.poses:
        pose.position.x = float("inf")
    with pytest.raises(InvalidTransformError, match="none of the 2"):
        hypotheses_from_pose_array(msg)
    msg.poses = []
    with pytest.raises(NoHypothesesError):
        hypotheses_from_pose_array(msg)


def test_max_count_keeps_the_best_ranked_poses(rng):
    hypotheses = _hypotheses(rng, 5)
    read = hypotheses_from_pose_array(pose_array_from_hypotheses(hypotheses, "map"), max_count=2)
    np.testing.assert_allclose(read.hypotheses, hypotheses[:2], atol=1e-9)


def test_transform_stamped_names_target_and_source_frames(rng):
    transform = _hypotheses(rng, 1)[0]
    msg = transform_to_msg(transform, "map", "lidar", ns_to_stamp(12_000_000_345))
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "lidar")
    assert stamp_to_ns(msg.header.stamp) == 12_000_000_345
    np.testing.assert_allclose(transform_from_msg(msg), transform, atol=1e-9)


def test_stamp_text_is_exact_for_wall_clock_stamps():
    stamp_ns = 1_797_289_217_087_855_447
    assert format_stamp(stamp_ns) == "1797289217.087855447"
    assert parse_stamp(format_stamp(stamp_ns)) == stamp_ns
    assert parse_stamp("5.5") == 5_500_000_000
