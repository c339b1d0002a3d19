"""FPFH features and matching (dpcr_ros.features): known answers on generated clouds, and bad input."""

import numpy as np
import pytest

from dpcr_ros.data.simulator.analytic import room_corner_pair
from dpcr_ros.errors import DegenerateCorrespondencesError, InvalidCloudError
from dpcr_ros.features import (Correspondences, FeatureConfig, compute_fpfh, find_correspondences,
                               match_features)
from dpcr_ros.geometry import make_transform, random_rotation, transform_points


@pytest.fixture(scope="module")
def pair():
    return room_corner_pair(0, voxel_m=0.08)


def _config() -> FeatureConfig:
    return FeatureConfig.for_voxel(0.08)


def test_presets_scale_radii_with_the_voxel():
    indoor = FeatureConfig.indoor()
    assert (indoor.voxel_m, indoor.normal_radius_m, indoor.fpfh_radius_m) == (0.05, 0.10, 0.25)
    assert (indoor.normal_max_neighbours, indoor.fpfh_max_neighbours, indoor.max_correspondences) == (30, 100, 8000)
    outdoor = FeatureConfig.outdoor()
    assert outdoor.voxel_m == 0.30
    assert np.isclose(outdoor.normal_radius_m, 0.60) and np.isclose(outdoor.fpfh_radius_m, 1.50)


def test_invalid_config_is_refused():
    with pytest.raises(ValueError, match="voxel_m"):
        FeatureConfig(voxel_m=0.0)
    with pytest.raises(ValueError, match="max_correspondences"):
        FeatureConfig(max_correspondences=0)


def test_fpfh_rows_are_33_dimensional_and_unit_length(pair):
    features = compute_fpfh(pair.target, _config())
    assert features.shape == (len(pair.target), 33) and features.dtype == np.float32
    norms = np.linalg.norm(features, axis=1)
    assert np.allclose(norms[norms > 0], 1.0, atol=1e-5)
    assert np.mean(norms > 0) > 0.99


def test_fpfh_is_invariant_to_a_rigid_motion_when_the_viewpoint_moves_along(pair):
    rng = np.random.default_rng(5)
    transform = make_transform(random_rotation(rng), rng.normal(size=3))
    viewpoint = np.array([1.5, 1.5, 1.0])
    features = compute_fpfh(pair.target, _config(), viewpoint=viewpoint)
    moved = compute_fpfh(transform_points(transform, pair.target), _config(),
                         viewpoint=transform_points(transform, viewpoint[None])[0])
    assert np.median(np.linalg.norm(features - moved, axis=1)) < 1e-3


def test_match_features_finds_the_nearest_target_feature():
    rng = np.random.default_rng(1)
    target_features = rng.random((300, 33)).astype(np.float32)
    permutation = rng.permutation(300)
    source_features = target_features[permutation] + rng.normal(scale=1e-4, size=(300, 33)).astype(np.float32)
    pairs = match_features(source_features, target_features, 8000, rng)
    assert pairs.shape == (300, 2) and pairs.dtype == np.int64
    assert np.array_equal(pairs[:, 0], np.arange(300))
    assert np.array_equal(pairs[:, 1], permutation)


def test_match_features_caps_with_a_reproducible_random_subset():
    rng = np.random.default_rng(2)
    source_features, target_features = rng.random((500, 33)), rng.random((400, 33))
    first = match_features(source_features, target_features, 120, np.random.default_rng(7))
    again = match_features(source_features, target_features, 120, np.random.default_rng(7))
    assert first.shape == (120, 2) and np.array_equal(first, again)
    assert len(np.unique(first[:, 0])) == 120


def test_match_features_rejects_mismatched_dimensions():
    with pytest.raises(InvalidCloudError, match="dimensions differ"):
        match_features(np.zeros((5, 33)), np.zeros((5, 32)), 10)


def test_find_correspondences_on_two_partial_views_has_true_matches(pair):
    correspondences = find_correspondences(pair.source, pair.target, _config(), np.random.default_rng(0))
    assert len(correspondences) == len(pair.source)
    assert np.array_equal(correspondences.source_points, pair.source[correspondences.source_indices])
    assert np.array_equal(correspondences.target_points, pair.target[correspondences.target_indices])
    residuals = np.linalg.norm(transform_points(pair.transform_gt, correspondences.source_points)
                               - correspondences.target_points, axis=1)
    # Weak FPFH matches on a box world, but far more than chance (chance: ~0.1 %).
    assert np.mean(residuals < 0.16) > 0.01


def test_find_correspondences_respects_the_cap(pair):
    config = FeatureConfig(voxel_m=0.08, normal_radius_m=0.16, fpfh_radius_m=0.40, max_correspondences=500)
    correspondences = find_correspondences(pair.source, pair.target, config, np.random.default_rng(0))
    assert len(correspondences) == 500 and isinstance(correspondences, Correspondences)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.full((10, 3), np.nan), np.zeros((10, 2))])
def test_invalid_source_cloud_raises(bad, pair):
    with pytest.raises(InvalidCloudError):
        find_correspondences(bad, pair.target, _config())


def test_cloud_with_some_nan_points_raises_instead_of_shifting_indices(pair):
    broken = pair.target.copy()
    broken[4] = [np.inf, 0.0, 0.0]
    with pytest.raises(InvalidCloudError, match="NaN or Inf"):
        find_correspondences(pair.source, broken, _config())


def test_cloud_of_two_points_raises(pair):
    with pytest.raises(DegenerateCorrespondencesError, match="at least 3"):
        find_correspondences(pair.source, pair.target[:2], _config())
