"""Specification of cloud validation, voxel grid, file I/O and the merged cloud."""

import numpy as np
import pytest

from dpcr_ros.clouds import load_cloud, merge_clouds, save_cloud, validate_cloud, voxel_downsample
from dpcr_ros.errors import InvalidCloudError


def test_non_finite_points_are_dropped():
    points = np.array([[0, 0, 0], [np.nan, 1, 1], [1, np.inf, 0], [1, 1, 1.0]])
    assert len(validate_cloud(points)) == 2


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.full((4, 3), np.nan), np.zeros((5, 2)), np.zeros(3)])
def test_unusable_cloud_is_rejected(points):
    with pytest.raises(InvalidCloudError):
        validate_cloud(points, name="source")


def test_voxel_grid_keeps_one_point_per_cell(rng):
    points = rng.uniform(0, 1, size=(5000, 3))
    down = voxel_downsample(points, 0.25)
    assert len(down) == 64
    keys = np.floor(down / 0.25).astype(int)
    assert len(np.unique(keys, axis=0)) == 64


@pytest.mark.parametrize("suffix", [".npy", ".ply", ".pcd"])
def test_cloud_file_round_trip(tmp_path, rng, suffix):
    points = rng.normal(size=(100, 3)).astype(np.float32)
    save_cloud(tmp_path / f"c{suffix}", points)
    np.testing.assert_allclose(load_cloud(tmp_path / f"c{suffix}"), points, atol=1e-5)


def test_corrupt_cloud_file_names_the_file(tmp_path):
    path = tmp_path / "broken.npy"
    path.write_bytes(b"not a numpy file")
    with pytest.raises(InvalidCloudError, match="broken.npy"):
        load_cloud(path)


def test_merged_cloud_tags_source_one_target_zero():
    points, tags = merge_clouds(np.zeros((3, 3)), np.ones((2, 3)))
    assert points.shape == (5, 3) and tags.tolist() == [1, 1, 1, 0, 0]


def test_normals_of_a_plane_are_perpendicular_and_face_the_viewpoint(rng):
    from dpcr_ros.clouds import estimate_normals

    plane = np.c_[rng.uniform(-1, 1, (2000, 2)), np.full(2000, 2.0)]  # z = 2 m, seen from the origin
    normals = estimate_normals(plane, radius_m=0.15, max_neighbours=30)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)
    assert (normals[:, 2] < 0).all()  # towards the sensor at the origin
    assert (estimate_normals(plane, 0.15, 30, viewpoint=np.array([0.0, 0.0, 5.0]))[:, 2] > 0).all()
