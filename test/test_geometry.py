"""Specification of the SE(3) helpers and the paper's RE / TE."""

import numpy as np
import pytest

from dpcr_ros.errors import InvalidTransformError
from dpcr_ros.geometry import (invert_transform, make_transform, perturb_transform, quaternion_to_rotation,
                               random_rotation, rotation_to_quaternion, transform_errors, transform_points,
                               validate_transform)


def test_quaternion_round_trip_is_exact(rng):
    rotation = random_rotation(rng)
    np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(rotation)), rotation, atol=1e-12)


def test_non_unit_quaternion_is_normalised():
    np.testing.assert_allclose(quaternion_to_rotation([0, 0, 0, 5.0]), np.eye(3))


@pytest.mark.parametrize("quaternion", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [0, np.inf, 0, 1], [1, 2, 3]])
def test_malformed_quaternion_is_rejected(quaternion):
    with pytest.raises(InvalidTransformError):
        quaternion_to_rotation(quaternion)


def test_errors_of_a_known_perturbation(rng):
    transform_gt = make_transform(random_rotation(rng), rng.normal(size=3))
    re_deg, te_m = transform_errors(perturb_transform(transform_gt, 7.0, 0.2, rng), transform_gt)
    assert re_deg == pytest.approx(7.0, abs=1e-6)
    assert te_m == pytest.approx(0.2, abs=1e-9)


def test_inverse_undoes_transform(rng):
    transform = make_transform(random_rotation(rng), rng.normal(size=3))
    points = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert_transform(transform), transform_points(transform, points)),
                               points, atol=1e-12)


def test_validate_rejects_nan_and_non_rotation():
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(InvalidTransformError, match="NaN"):
        validate_transform(bad)
    with pytest.raises(InvalidTransformError, match="rotation"):
        validate_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
