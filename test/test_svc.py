"""Sight-view constraint: keeps ground truth, rejects poses that put one cloud in the other's observed free space."""

import json

import numpy as np
import pytest

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.simulator.box_views import indoor_fragment_pair, indoor_frame_pair, outdoor_scan_pair
from dpcr_ros.errors import DpcrError, InvalidTransformError
from dpcr_ros.geometry import make_transform, perturb_transform, random_rotation, transform_points
from dpcr_ros.svc import SightViewConstraint, SVCConfig, Viewpoint


def _shift_in_target_frame(transform: np.ndarray, offset_m) -> np.ndarray:
    """``transform`` followed by a translation in the target (sensor) frame."""
    return make_transform(np.eye(3), offset_m) @ transform


@pytest.fixture(scope="module")
def frame_pair():
    pair = indoor_frame_pair(seed=1)
    return voxel_downsample(pair.source, 0.05), voxel_downsample(pair.target, 0.05), pair.transform_gt


def test_ground_truth_passes_on_rendered_depth_frames(frame_pair):
    source, target, transform_gt = frame_pair
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(), SVCConfig.indoor())
    assert svc.passes(transform_gt[None]).tolist() == [True]
    assert svc.violation_ratios(transform_gt)[0] < 0.02


def test_source_pushed_towards_target_camera_through_free_space_is_rejected(frame_pair):
    source, target, transform_gt = frame_pair
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(), SVCConfig.indoor())
    # 40 cm towards the target camera along its optical axis: the source surfaces float in front of the target's.
    pushed = _shift_in_target_frame(transform_gt, [0.0, 0.0, -0.4])
    assert svc.violation_ratios(pushed[None])[0] > 0.3
    assert not svc.passes(pushed[None])[0]


def test_mirror_test_catches_source_pushed_behind_the_target_surfaces(frame_pair):
    source, target, transform_gt = frame_pair
    behind = _shift_in_target_frame(transform_gt, [0.0, 0.0, 0.4])
    one_way = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(),
                                  SVCConfig(mirror=False))
    both_ways = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(), SVCConfig())
    # Seen from the target the pushed-away source is merely occluded; seen from the source, the target now floats
    # in the source camera's free space.
    assert one_way.passes(behind[None])[0]
    assert not both_ways.passes(behind[None])[0]


def test_hypothesis_moving_the_source_out_of_sight_is_not_rejected(frame_pair):
    source, target, transform_gt = frame_pair
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(), SVCConfig())
    away = _shift_in_target_frame(transform_gt, [50.0, 0.0, 0.0])  # no evidence either way: SVC only rejects
    assert svc.violation_ratios(away[None])[0] == 0.0


def test_ground_truth_passes_on_fused_fragments_and_large_errors_are_rejected(rng):
    pair = indoor_fragment_pair(seed=3)
    source, target = voxel_downsample(pair.source, 0.05), voxel_downsample(pair.target, 0.05)
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole(), SVCConfig.indoor())
    wrong = np.stack([perturb_transform(pair.transform_gt, 30.0, 0.5, rng) for _ in range(20)])
    passes = svc.passes(np.concatenate([pair.transform_gt[None], wrong]))
    assert passes[0]
    assert passes[1:].mean() < 0.3


def test_lidar_ground_truth_passes_and_a_yawed_scan_is_rejected():
    pair = outdoor_scan_pair(seed=0)
    source, target = voxel_downsample(pair.source, 0.3), voxel_downsample(pair.target, 0.3)
    svc = SightViewConstraint(source, target, Viewpoint.spherical(), Viewpoint.spherical(), SVCConfig.outdoor())
    yawed = make_transform(random_rotation(np.random.default_rng(5), None), np.zeros(3)) @ pair.transform_gt
    turned = make_transform(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), np.zeros(3)) @ pair.transform_gt
    assert svc.passes(np.stack([pair.transform_gt, yawed, turned])).tolist() == [True, False, False]


def test_vectorised_ratios_equal_one_by_one_and_viewpoint_pose_is_honoured(frame_pair, rng):
    source, target, transform_gt = frame_pair
    hypotheses = np.stack([transform_gt] + [perturb_transform(transform_gt, 10.0, 0.2, rng) for _ in range(5)])
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole())
    together = svc.violation_ratios(hypotheses)
    np.testing.assert_allclose(together, [svc.violation_ratios(h[None])[0] for h in hypotheses])
    # Same geometry with the target expressed in a "map" frame where its camera sits at map_from_sensor.
    map_from_sensor = make_transform(random_rotation(rng), rng.uniform(-3, 3, 3))
    moved = SightViewConstraint(source, transform_points(map_from_sensor, target), Viewpoint.pinhole(),
                                Viewpoint.pinhole(pose=map_from_sensor))
    np.testing.assert_allclose(moved.violation_ratios(map_from_sensor @ hypotheses), together, atol=1e-3)


def test_bad_viewpoint_config_and_hypotheses_are_rejected(frame_pair):
    source, target, _ = frame_pair
    with pytest.raises(DpcrError, match="model"):
        Viewpoint(model="fisheye")
    with pytest.raises(InvalidTransformError):
        Viewpoint.pinhole(pose=np.full((4, 4), np.nan))
    with pytest.raises(DpcrError, match="max_violation_ratio"):
        SVCConfig(max_violation_ratio=1.5)
    svc = SightViewConstraint(source, target, Viewpoint.pinhole(), Viewpoint.pinhole())
    with pytest.raises(InvalidTransformError):
        svc.violation_ratios(np.full((1, 4, 4), np.nan))


@pytest.mark.parametrize("name", ["redkitchen_frames_10_to_0", "redkitchen_frames_49_to_0", "redkitchen_1_to_0",
                                  "kitti_like_1_to_0"])
def test_real_scans_keep_ground_truth_and_reject_gross_errors(shared_data, name):
    manifest = json.loads((shared_data / "manifest.json").read_text())
    pair = next(p for p in manifest["pairs"] if p["name"] == name)
    lidar = name.startswith("kitti")
    voxel_m = 0.30 if lidar else 0.05
    source, target = (voxel_downsample(np.load(shared_data / manifest["clouds"][pair[key]]["file"]), voxel_m)
                      for key in ("src", "tgt"))
    viewpoint = Viewpoint.spherical() if lidar else Viewpoint.pinhole()
    svc = SightViewConstraint(source, target, viewpoint, viewpoint, SVCConfig.outdoor() if lidar else SVCConfig())
    transform_gt = np.array(pair["T_src_to_tgt"])
    rng = np.random.default_rng(0)
    wrong = np.stack([perturb_transform(transform_gt, 30.0, 0.5, rng) for _ in range(20)])
    passes = svc.passes(np.concatenate([transform_gt[None], wrong]))
    assert passes[0], f"ground truth of {name} rejected (ratio {svc.violation_ratios(transform_gt)[0]:.3f})"
    assert passes[1:].mean() <= 0.1


def test_viewpoints_compare_by_value_including_pose():
    shifted = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    assert Viewpoint.pinhole() == Viewpoint.pinhole()
    assert Viewpoint.pinhole() != Viewpoint.pinhole(pose=shifted)
    assert Viewpoint.pinhole() != Viewpoint.spherical()
    assert len({Viewpoint.spherical(), Viewpoint.spherical()}) == 1
    with pytest.raises(ValueError):
        Viewpoint.pinhole().pose[0, 3] = 5.0  # read-only
