"""sensor_msgs/PointCloud2 <-> numpy, for any field layout (sensor_msgs_py is not available from PyPI).

Reading builds a structured dtype from the message's PointFields (offsets, datatypes, counts, byte order,
``point_step``) and views ``msg.data`` through it without copying (``np.frombuffer``); ``row_step`` padding of
organised clouds (height > 1) is honoured with explicit strides. Sizes are checked BEFORE anything is viewed, so a
malformed message raises :class:`dpcr_ros.errors.InvalidCloudError` with the offending numbers, never a numpy error.

Writing produces float32 x, y, z (plus an optional uint8 ``tag``, the merged-cloud tag of clouds.merge_clouds) and
assigns ``msg.data = array.tobytes()``: rclpy copies an ndarray element by element (~110 ms for 120k points) but a
bytes object in one go (~3 ms).
"""

from __future__ import annotations

import sys

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from dpcr_ros.clouds import MAX_CLOUD_POINTS, validate_cloud
from dpcr_ros.errors import InvalidCloudError

# PointField.datatype -> numpy type character and size in bytes (sensor_msgs/PointField constants).
_DATATYPES: dict[int, tuple[str, int]] = {
    PointField.INT8: ("i1", 1),
    PointField.UINT8: ("u1", 1),
    PointField.INT16: ("i2", 2),
    PointField.UINT16: ("u2", 2),
    PointField.INT32: ("i4", 4),
    PointField.UINT32: ("u4", 4),
    PointField.FLOAT32: ("f4", 4),
    PointField.FLOAT64: ("f8", 8),
}
_COORDINATES = ("x", "y", "z")
TAG_FIELD = "tag"


def _field_table(msg: PointCloud2, name: str) -> dict[str, tuple[np.dtype, int]]:
    """{field name: (numpy dtype with byte order, offset in bytes)} of the message, each field checked to fit."""
    order = ">" if msg.is_bigendian else "<"
    table: dict[str, tuple[np.dtype, int]] = {}
    for field in msg.fields:
        if field.datatype not in _DATATYPES:
            raise InvalidCloudError(f"{name}: field {field.name!r} has unknown PointField datatype {field.datatype}")
        code, size = _DATATYPES[field.datatype]
        count = max(int(field.count), 1)  # count 0 appears in some drivers' output and means 1
        if field.offset + size * count > msg.point_step:
            raise InvalidCloudError(
                f"{name}: field {field.name!r} (offset {field.offset}, {count} x {size} bytes) does not fit in "
                f"point_step {msg.point_step}")
        dtype = np.dtype(order + code) if count == 1 else np.dtype((order + code, (count,)))
        table[field.name] = (dtype, int(field.offset))
    return table


def _check_sizes(msg: PointCloud2, name: str) -> int:
    """Validate height / width / point_step / row_step against len(data); return the point count."""
    height, width, point_step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    count = height * width
    if count == 0:
        raise InvalidCloudError(f"{name} is empty (height {height} x width {width})")
    if count > MAX_CLOUD_POINTS:
        raise InvalidCloudError(f"{name} has {count} points, more than the limit of {MAX_CLOUD_POINTS}")
    if point_step <= 0:
        raise InvalidCloudError(f"{name}: point_step must be > 0, got {point_step}")
    if row_step < width * point_step:
        raise InvalidCloudError(
            f"{name}: row_step {row_step} is smaller than width {width} x point_step {point_step}")
    size = len(msg.data)
    # The last row may come without its padding; anything shorter, or longer than height rows, is malformed.
    needed = (height - 1) * row_step + width * point_step
    if size < needed or size > height * row_step:
        raise InvalidCloudError(
            f"{name}: data holds {size} bytes but height {height} x row_step {row_step} "
            f"(width {width} x point_step {point_step} per row) needs {height * row_step}")
    return count


def read_fields(msg: PointCloud2, names: tuple[str, ...] | list[str], name: str = "cloud") -> dict[str, np.ndarray]:
    """Zero-copy views (height, width[, count]) of the named fields of a PointCloud2, in native byte order on access.

    Raises InvalidCloudError when the message is malformed or a field is missing.
    """
    _check_sizes(msg, name)
    table = _field_table(msg, name)
    missing = [field for field in names if field not in table]
    if missing:
        raise InvalidCloudError(f"{name} has no field(s) {missing}; it has {sorted(table)}")
    record = np.dtype({"names": list(names), "formats": [table[f][0] for f in names],
                       "offsets": [table[f][1] for f in names], "itemsize": int(msg.point_step)})
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    # Explicit strides skip the row_step padding of organised clouds without copying.
    records = np.ndarray(shape=(int(msg.height), int(msg.width)), dtype=record, buffer=buffer,
                         strides=(int(msg.row_step), int(msg.point_step)))
    return {field: records[field] for field in names}


def cloud_from_msg(msg: PointCloud2, name: str = "cloud") -> np.ndarray:
    """The finite points of a PointCloud2 as a float64 N x 3 array (metres), organised clouds flattened row-major.

    x, y, z may be float32 or float64 (any integer type is accepted too) at any offsets, with any other fields and
    padding around them, in either byte order. NaN / Inf points (``is_dense`` false, or a driver that lies about it)
    are dropped. Raises InvalidCloudError for a malformed message or one without a finite point.
    """
    fields = read_fields(msg, _COORDINATES, name)
    for axis in _COORDINATES:
        if fields[axis].ndim != 2:
            raise InvalidCloudError(f"{name}: field {axis!r} must have count 1, got {fields[axis].shape[2]}")
    points = np.empty((int(msg.height) * int(msg.width), 3), dtype=np.float64)
    for column, axis in enumerate(_COORDINATES):
        points[:, column] = fields[axis].reshape(-1)
    return validate_cloud(points, name=name, drop_non_finite=True)


def cloud_to_msg(points: np.ndarray, frame_id: str, stamp=None, tags: np.ndarray | None = None) -> PointCloud2:
    """An unorganised PointCloud2 (height 1) of float32 x, y, z, plus a uint8 ``tag`` field when ``tags`` is given.

    ``stamp`` is a builtin_interfaces/Time (or None for zero). Non-finite points are kept and flag ``is_dense`` false.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidCloudError(f"points must be N x 3, got shape {points.shape}")
    formats = ["f4", "f4", "f4"]
    names = list(_COORDINATES)
    if tags is not None:
        tags = np.asarray(tags)
        if tags.shape != (points.shape[0],):
            raise InvalidCloudError(f"tags must have one entry per point ({points.shape[0]}), got shape {tags.shape}")
        names.append(TAG_FIELD)
        formats.append("u1")
    # 16-byte points keep x, y, z 4-byte aligned when a tag byte follows (and match RViz's usual layout).
    point_step = 16 if tags is not None else 12
    record = np.dtype({"names": names, "formats": formats, "offsets": [0, 4, 8, 12][: len(names)],
                       "itemsize": point_step})
    array = np.zeros(points.shape[0], dtype=record)
    for column, axis in enumerate(_COORDINATES):
        array[axis] = points[:, column]
    if tags is not None:
        array[TAG_FIELD] = tags
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height = 1
    msg.width = int(points.shape[0])
    msg.fields = [PointField(name=axis, offset=offset, datatype=PointField.FLOAT32, count=1)
                  for axis, offset in zip(_COORDINATES, (0, 4, 8))]
    if tags is not None:
        msg.fields.append(PointField(name=TAG_FIELD, offset=12, datatype=PointField.UINT8, count=1))
    msg.is_bigendian = sys.byteorder == "big"
    msg.point_step = point_step
    msg.row_step = point_step * msg.width
    msg.is_dense = bool(np.all(np.isfinite(points)))
    msg.data = array.tobytes()
    return msg
