"""The verdict's pose covariance (covariance.py): fit of a transform between two clouds, and the mapping from
confidence and fit to a 6 x 6 covariance."""

import numpy as np
import pytest

from dpcr_ros.covariance import Fit, fit_of, pose_covariance
from dpcr_ros.geometry import make_transform, perturb_transform
from ros_support import room_pair


@pytest.fixture(scope="module")
def pair():
    return room_pair(seed=5)


def test_the_right_transform_fits_tighter_than_one_a_few_degrees_off(pair):
    right = fit_of(pair.source, pair.target, pair.transform_gt, max_distance_m=0.1)
    off = fit_of(pair.source, pair.target, perturb_transform(pair.transform_gt, 3.0, 0.05,
                                                            np.random.default_rng(0)), max_distance_m=0.1)
    assert right.fitness > 0.95 and right.rmse_m < 0.02
    assert off.rmse_m > 2 * right.rmse_m
    assert 0.5 < right.lever_arm_m < 3.0  # the room is a few metres across


def test_a_transform_with_no_overlap_has_zero_fitness(pair):
    fit = fit_of(pair.source, pair.target, make_transform(np.eye(3), [50.0, 0.0, 0.0]), max_distance_m=0.1)
    assert fit.fitness == 0.0 and np.isinf(fit.rmse_m)
    assert np.all(np.isfinite(pose_covariance(0.9, fit, floor_m=0.025)))


def test_covariance_grows_as_confidence_falls_and_as_the_fit_worsens():
    fit = Fit(fitness=0.9, rmse_m=0.03, lever_arm_m=1.5)
    sure, unsure = pose_covariance(1.0, fit, 0.025), pose_covariance(0.5, fit, 0.025)
    assert np.allclose(unsure, 2.0 * sure)
    assert np.allclose(np.diag(sure), [0.03 ** 2] * 3 + [(0.03 / 1.5) ** 2] * 3)
    worse = pose_covariance(1.0, Fit(0.9, 0.06, 1.5), 0.025)
    assert np.all(np.diag(worse) > np.diag(sure))
    floored = pose_covariance(1.0, Fit(0.9, 0.001, 1.5), 0.025)
    assert np.isclose(floored[0, 0], 0.025 ** 2)  # never tighter than the grid the fit ran on
    assert np.all(np.isfinite(pose_covariance(float("nan"), fit, 0.025)))
