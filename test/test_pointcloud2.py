"""PointCloud2 <-> numpy: every field layout a driver may send, and malformed messages rejected with clear errors."""

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from dpcr_ros.clouds import SOURCE_TAG, TARGET_TAG, merge_clouds
from dpcr_ros.errors import InvalidCloudError
from dpcr_ros.ros.pointcloud2 import cloud_from_msg, cloud_to_msg, read_fields

_NUMPY_TO_DATATYPE = {"i1": PointField.INT8, "u1": PointField.UINT8, "i2": PointField.INT16,
                      "u2": PointField.UINT16, "i4": PointField.INT32, "u4": PointField.UINT32,
                      "f4": PointField.FLOAT32, "f8": PointField.FLOAT64}


def _message(records: np.ndarray, row_padding: int = 0, is_dense: bool = True) -> PointCloud2:
    """A PointCloud2 holding a (height, width) structured array as a driver would lay it out, byte order included."""
    dtype = records.dtype
    height, width = records.shape
    big = any(dtype.fields[name][0].byteorder == ">" for name in dtype.names)
    msg = PointCloud2()
    msg.header.frame_id = "sensor"
    msg.height, msg.width = height, width
    msg.point_step = dtype.itemsize
    msg.row_step = dtype.itemsize * width + row_padding
    msg.is_bigendian = big
    msg.is_dense = is_dense
    msg.fields = [PointField(name=name, offset=dtype.fields[name][1],
                             datatype=_NUMPY_TO_DATATYPE[dtype.fields[name][0].str[1:]], count=1)
                  for name in dtype.names]
    rows = [records[row].tobytes() + b"\xab" * row_padding for row in range(height)]
    msg.data = b"".join(rows)
    return msg


def _xyz(rng, count):
    return rng.uniform(-5, 5, size=(count, 3))


def test_round_trip_keeps_float32_points(rng):
    points = _xyz(rng, 500)
    back = cloud_from_msg(cloud_to_msg(points, "map"))
    assert back.dtype == np.float64 and back.shape == (500, 3)
    np.testing.assert_allclose(back, points.astype(np.float32), rtol=0, atol=0)


def test_round_trip_survives_cdr_serialisation(rng):
    points = _xyz(rng, 300)
    wire = deserialize_message(serialize_message(cloud_to_msg(points, "map")), PointCloud2)
    np.testing.assert_allclose(cloud_from_msg(wire), points, atol=1e-5)
    assert wire.header.frame_id == "map"


def test_tag_field_carries_merged_cloud_tags(rng):
    points, tags = merge_clouds(_xyz(rng, 40), _xyz(rng, 60))
    msg = cloud_to_msg(points, "map", tags=tags)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "tag"] and msg.point_step == 16
    fields = read_fields(msg, ("tag",))
    np.testing.assert_array_equal(fields["tag"].reshape(-1), tags)
    assert (fields["tag"] == SOURCE_TAG).sum() == 40 and (fields["tag"] == TARGET_TAG).sum() == 60
    np.testing.assert_allclose(cloud_from_msg(msg), points)


def test_float64_xyz_with_padding_and_extra_fields(rng):
    points = _xyz(rng, 200)
    dtype = np.dtype({"names": ["intensity", "x", "y", "z", "ring"], "formats": ["<f4", "<f8", "<f8", "<f8", "<u2"],
                      "offsets": [0, 8, 16, 24, 36], "itemsize": 48})
    records = np.zeros((1, 200), dtype=dtype)
    records["x"], records["y"], records["z"] = points[:, 0], points[:, 1], points[:, 2]
    records["intensity"], records["ring"] = 7.5, 3
    msg = _message(records)
    np.testing.assert_array_equal(cloud_from_msg(msg), points)  # float64 read exactly
    assert (read_fields(msg, ("ring",))["ring"] == 3).all()


@pytest.mark.parametrize("code", [">f4", ">f8"])
def test_big_endian_cloud_is_read_in_the_right_byte_order(rng, code):
    points = _xyz(rng, 100)
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": [code] * 3,
                      "offsets": [0, np.dtype(code).itemsize, 2 * np.dtype(code).itemsize]})
    records = np.zeros((1, 100), dtype=dtype)
    records["x"], records["y"], records["z"] = points[:, 0], points[:, 1], points[:, 2]
    msg = _message(records)
    assert msg.is_bigendian
    np.testing.assert_allclose(cloud_from_msg(msg), points, atol=1e-5)


def test_organised_cloud_with_row_padding_is_flattened_row_major(rng):
    height, width = 4, 6
    grid = _xyz(rng, height * width).reshape(height, width, 3)
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16})
    records = np.zeros((height, width), dtype=dtype)
    records["x"], records["y"], records["z"] = grid[..., 0], grid[..., 1], grid[..., 2]
    msg = _message(records, row_padding=8)
    assert msg.row_step == 6 * 16 + 8
    np.testing.assert_allclose(cloud_from_msg(msg), grid.reshape(-1, 3), atol=1e-6)


def test_last_row_without_its_padding_is_accepted(rng):
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8]})
    records = np.zeros((3, 5), dtype=dtype)
    records["x"] = np.arange(15).reshape(3, 5)
    msg = _message(records, row_padding=4)
    msg.data = bytes(msg.data)[:-4]
    np.testing.assert_array_equal(cloud_from_msg(msg)[:, 0], np.arange(15))


def test_nan_points_of_a_non_dense_cloud_are_dropped(rng):
    points = _xyz(rng, 50)
    points[[3, 10, 11]] = np.nan
    points[20, 1] = np.inf
    msg = cloud_to_msg(points, "map")
    assert not msg.is_dense
    back = cloud_from_msg(msg)
    assert back.shape == (46, 3) and np.isfinite(back).all()


def test_cloud_of_only_nan_points_is_rejected():
    with pytest.raises(InvalidCloudError, match="no finite points"):
        cloud_from_msg(cloud_to_msg(np.full((10, 3), np.nan), "map"))


def test_empty_cloud_is_rejected():
    with pytest.raises(InvalidCloudError, match="empty"):
        cloud_from_msg(cloud_to_msg(np.zeros((0, 3)), "map"))
    with pytest.raises(InvalidCloudError, match="empty"):
        cloud_from_msg(PointCloud2())


def test_data_shorter_than_declared_is_rejected_before_viewing(rng):
    msg = cloud_to_msg(_xyz(rng, 100), "map")
    msg.data = bytes(msg.data)[:-5]
    with pytest.raises(InvalidCloudError, match=r"data holds 1195 bytes .* needs 1200"):
        cloud_from_msg(msg, name="source_cloud")


def test_data_longer_than_declared_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.width = 5
    msg.row_step = 60
    with pytest.raises(InvalidCloudError, match="data holds 120 bytes"):
        cloud_from_msg(msg)


def test_row_step_smaller_than_a_row_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.row_step = 100
    with pytest.raises(InvalidCloudError, match="row_step 100 is smaller"):
        cloud_from_msg(msg)


def test_field_beyond_point_step_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.fields[2].offset = 10
    with pytest.raises(InvalidCloudError, match="'z'.*does not fit in point_step 12"):
        cloud_from_msg(msg)


def test_missing_coordinate_field_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.fields = msg.fields[:2]
    with pytest.raises(InvalidCloudError, match=r"no field\(s\) \['z'\]"):
        cloud_from_msg(msg)


def test_unknown_datatype_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.fields[0].datatype = 42
    with pytest.raises(InvalidCloudError, match="unknown PointField datatype 42"):
        cloud_from_msg(msg)


def test_zero_point_step_is_rejected(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map")
    msg.point_step = 0
    with pytest.raises(InvalidCloudError, match="point_step"):
        cloud_from_msg(msg)


def test_reading_does_not_copy_the_message_buffer(rng):
    msg = cloud_to_msg(_xyz(rng, 10), "map", tags=np.arange(10, dtype=np.uint8))
    view = read_fields(msg, ("tag",))["tag"]
    assert not view.flags.owndata and view.base is not None
