"""geometry_msgs <-> numpy for the node's inputs and outputs: PoseArray of hypotheses, TransformStamped,
PoseWithCovarianceStamped, stamps.

Hypothesis convention (docs/ROS_INTERFACE.md): pose i of the ``hypotheses`` PoseArray maps source-frame points into
the target frame, p_target = R_i p_source + t_i, with the array in the front end's rank order; the PoseArray's
frame is the target frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped, Transform, TransformStamped

from dpcr_ros.errors import DpcrError, InvalidTransformError, NoHypothesesError
from dpcr_ros.geometry import make_transform, quaternion_to_rotation, rotation_to_quaternion

# A quaternion whose norm is off by more than this is reported (it is still normalised and used).
_UNIT_TOLERANCE = 1e-3


def stamp_to_ns(stamp: TimeMsg) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> TimeMsg:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nanosec)


def format_stamp(stamp_ns: int) -> str:
    """Nanoseconds as exact decimal seconds, '1718000000.000000123' (a float would lose the last digits)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return f"{sec}.{nanosec:09d}"


def parse_stamp(text: str) -> int:
    """Inverse of :func:`format_stamp` (also accepts fewer decimals)."""
    sec, _, fraction = text.strip().partition(".")
    return int(sec) * 1_000_000_000 + int((fraction + "000000000")[:9])


@dataclass(frozen=True)
class HypothesesFromMsg:
    """Hypotheses read from a PoseArray, with what had to be repaired or refused."""

    hypotheses: np.ndarray  # (K, 4, 4) float64; NaN-filled where the pose was refused
    invalid: list[int]  # indices whose pose has a NaN / Inf component or a zero quaternion
    normalised: list[int]  # indices whose quaternion was not unit (normalised and kept)
    problems: list[str]  # one message per refused pose (first few), for logs and diagnostics
    received: int = 0  # poses in the message (more than used when max_count cut it)

    def notes(self) -> list[str]:
        """What was refused, repaired or left out, one line each (for the diagnostics message)."""
        notes = []
        if self.invalid:
            notes.append(f"{len(self.invalid)} hypotheses refused ({'; '.join(self.problems)})")
        if self.normalised:
            notes.append(f"{len(self.normalised)} non-unit quaternions normalised")
        if self.received > len(self.hypotheses):
            notes.append(f"only the first {len(self.hypotheses)} of {self.received} poses used "
                         "(hypotheses.max_count)")
        return notes


def _pose_to_transform(pose: Pose) -> tuple[np.ndarray, bool]:
    """(4 x 4 transform, quaternion was non-unit) of one Pose; raises InvalidTransformError for NaN / zero."""
    translation = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    quaternion = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w],
                          dtype=np.float64)
    if not np.all(np.isfinite(translation)):
        raise InvalidTransformError(f"position {translation.tolist()} holds NaN or Inf")
    rotation = quaternion_to_rotation(quaternion)  # raises for NaN / Inf / zero norm
    return make_transform(rotation, translation), abs(np.linalg.norm(quaternion) - 1.0) > _UNIT_TOLERANCE


def hypotheses_from_pose_array(msg: PoseArray, max_count: int | None = None) -> HypothesesFromMsg:
    """(K, 4, 4) hypotheses of a PoseArray, in its order (at most ``max_count``: the best-ranked first).

    A pose with a non-unit quaternion is normalised; one with NaN / Inf or a zero quaternion becomes a NaN matrix,
    which selection.check_hypotheses marks invalid, so one broken pose does not cost the whole pair. Raises
    NoHypothesesError for an empty array and InvalidTransformError when no pose at all is usable.
    """
    poses = list(msg.poses)
    if not poses:
        raise NoHypothesesError("the hypotheses PoseArray is empty")
    if max_count is not None:
        poses = poses[:max_count]
    hypotheses = np.full((len(poses), 4, 4), np.nan)
    invalid, normalised, problems = [], [], []
    for index, pose in enumerate(poses):
        try:
            hypotheses[index], non_unit = _pose_to_transform(pose)
        except InvalidTransformError as error:
            invalid.append(index)
            if len(problems) < 5:
                problems.append(f"pose {index}: {error}")
            continue
        if non_unit:
            normalised.append(index)
    if len(invalid) == len(poses):
        raise InvalidTransformError(f"none of the {len(poses)} hypothesis poses is usable ({'; '.join(problems)})")
    return HypothesesFromMsg(hypotheses, invalid, normalised, problems, len(msg.poses))


def check_frames(source_frame: str, target_frame: str, hypotheses_frame: str | None, expected: dict) -> None:
    """Raise DpcrError when a cloud's frame_id is not the expected one (``expected``: "source" / "target" -> frame,
    empty = any), or the hypotheses are not in the target cloud's frame."""
    for stream, frame in (("source", source_frame), ("target", target_frame)):
        if expected.get(stream) and frame != expected[stream]:
            raise DpcrError(f"{stream}_cloud frame_id {frame!r} is not the expected frames.{stream} "
                            f"{expected[stream]!r}")
    if hypotheses_frame and target_frame and hypotheses_frame != target_frame:
        raise DpcrError(f"hypotheses are in frame {hypotheses_frame!r} but the target cloud is in {target_frame!r}; "
                        "poses must map source points into the target frame")


def scores_to_msg(scores: np.ndarray):
    """One Float32 per hypothesis (NaN where not scored) as a Float32MultiArray with a "hypotheses" dimension."""
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="hypotheses", size=len(scores), stride=len(scores))]
    msg.data = np.asarray(scores, dtype=np.float32).tolist()
    return msg


def _transform_to_pose(transform: np.ndarray) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in transform[:3, 3])
    q = rotation_to_quaternion(transform[:3, :3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
    return pose


def pose_array_from_hypotheses(hypotheses: np.ndarray, frame_id: str, stamp: TimeMsg | None = None) -> PoseArray:
    """A PoseArray (frame = target frame) of a (K, 4, 4) hypothesis stack, in its order."""
    msg = PoseArray()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.poses = [_transform_to_pose(t) for t in np.asarray(hypotheses, dtype=np.float64).reshape(-1, 4, 4)]
    return msg


def pose_with_covariance_to_msg(transform: np.ndarray, covariance: np.ndarray, frame_id: str,
                                stamp: TimeMsg | None = None) -> PoseWithCovarianceStamped:
    """PoseWithCovarianceStamped of a 4 x 4 source -> target transform (frame = target) and its 6 x 6 covariance
    (x, y, z, rot x, rot y, rot z; row-major, as geometry_msgs/PoseWithCovariance has it)."""
    covariance = np.asarray(covariance, dtype=np.float64)
    if covariance.shape != (6, 6):
        raise ValueError(f"a pose covariance is 6 x 6, got shape {covariance.shape}")
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.pose = _transform_to_pose(np.asarray(transform, dtype=np.float64))
    msg.pose.covariance = covariance.reshape(-1).tolist()
    return msg


def transform_from_pose(pose: Pose) -> np.ndarray:
    """4 x 4 transform of a geometry_msgs Pose; raises InvalidTransformError on NaN or a zero quaternion."""
    transform, _ = _pose_to_transform(pose)
    return transform


def transform_to_msg(transform: np.ndarray, frame_id: str, child_frame_id: str,
                     stamp: TimeMsg | None = None) -> TransformStamped:
    """TransformStamped of a 4 x 4 source -> target transform: header.frame_id = target, child_frame_id = source."""
    msg = TransformStamped()
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    transform = np.asarray(transform, dtype=np.float64)
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        float(v) for v in transform[:3, 3])
    q = rotation_to_quaternion(transform[:3, :3])
    (msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z,
     msg.transform.rotation.w) = (float(v) for v in q)
    return msg


def transform_from_msg(msg: Transform | TransformStamped) -> np.ndarray:
    """4 x 4 transform of a geometry_msgs Transform (or TransformStamped); raises InvalidTransformError."""
    transform = msg.transform if isinstance(msg, TransformStamped) else msg
    t, q = transform.translation, transform.rotation
    translation = np.array([t.x, t.y, t.z], dtype=np.float64)
    if not np.all(np.isfinite(translation)):
        raise InvalidTransformError(f"translation {translation.tolist()} holds NaN or Inf")
    return make_transform(quaternion_to_rotation(np.array([q.x, q.y, q.z, q.w])), translation)
