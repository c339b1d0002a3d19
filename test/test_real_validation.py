"""The real validation set's recipe (dpcr_ros.data.sources.real_validation) on ../shared/data; skipped without it."""

import numpy as np
import pytest

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.data.sources.real_validation import (Band, RecipeConfig, band_mask, build_real_validation,
                                                   load_real_clouds)
from dpcr_ros.data.sources.shared import write_pairs
from dpcr_ros.geometry import invert_transform, transform_points
from dpcr_ros.svc import SightViewConstraint

SMALL = RecipeConfig(seed=3, overlap_bands=((0.10, 0.25),), pairs_per_band=(1,), false_loops_one_scan=1,
                     false_loops_two_scans=1)


@pytest.fixture(scope="module")
def shared_data():
    """conftest's shared_data (skips, or fails under DPCR_REQUIRE_SHARED_DATA=1), once per module."""
    from conftest import shared_data_root

    return shared_data_root()


@pytest.fixture(scope="module")
def small_set(shared_data):
    return shared_data, build_real_validation(shared_data, SMALL, progress=False)


def test_a_narrowed_view_keeps_exactly_what_its_narrowed_pinhole_sees(shared_data):
    frame = load_real_clouds(shared_data)["3dmatch_rgbd/redkitchen_frames_00"]
    band = Band(0, "columns", 200, 400)
    kept = band_mask(frame.points, frame.camera_poses[0], band)
    viewpoint = band.viewpoint(frame.camera_poses[0])
    _, _, in_view = viewpoint.project(frame.points, 8)
    assert 0.2 < kept.mean() < 0.4 and viewpoint.width == 200 and viewpoint.cx == 120.0
    assert np.array_equal(kept, in_view)


def test_the_trajectory_of_fragment_0_holds_the_single_frames_poses(shared_data):
    clouds = load_real_clouds(shared_data)
    trajectory = clouds["3dmatch_redkitchen/cloud_bin_0"].camera_poses
    np.testing.assert_allclose(trajectory[49], clouds["3dmatch_rgbd/redkitchen_frames_49"].world_from_cloud,
                               atol=1e-3)


def test_recipe_pairs_have_their_overlap_and_sight_view_keeps_the_ground_truth(small_set):
    _, pairs = small_set
    assert [pair.kind for pair in pairs] == ["overlap", "false_loop_one_scan", "false_loop_two_scans"]
    overlapping = pairs[0]
    assert 0.10 <= overlap_ratio(overlapping.source, overlapping.target, overlapping.transform_gt) < 0.25
    svc = SightViewConstraint(voxel_downsample(overlapping.source, 0.05), voxel_downsample(overlapping.target, 0.05),
                              overlapping.source_viewpoint, overlapping.target_viewpoint)
    assert svc.passes(overlapping.transform_gt)[0]


def test_false_loops_do_not_overlap_where_the_source_really_is(small_set):
    _, pairs = small_set
    for pair in pairs[1:]:
        assert pair.false_loop and pair.overlap < SMALL.max_false_loop_overlap
        # the offset moved the source away: under the recorded truth it is back, still without overlap
        assert overlap_ratio(pair.source, pair.target, pair.transform_gt) < SMALL.max_false_loop_overlap
        # its viewpoint moved with it: the moved source is still all inside its narrowed view
        sensor = transform_points(invert_transform(pair.source_viewpoint.pose), pair.source.astype(np.float64))
        assert pair.source_viewpoint.project(sensor, 8)[2].mean() > 0.99  # float32 storage moves edge pixels
        assert np.linalg.norm(np.asarray(pair.details["entry"]["offset"])[:3, 3]) >= SMALL.offset_translation_m[0]


def test_the_recipe_is_deterministic_from_its_seed(small_set):
    shared, pairs = small_set
    again = build_real_validation(shared, SMALL, progress=False)
    assert [p.name for p in again] == [p.name for p in pairs]
    assert all(np.array_equal(a.source, b.source) and np.array_equal(a.transform_gt, b.transform_gt)
               for a, b in zip(again, pairs))


def test_the_written_set_reads_back_through_evaluate_with_viewpoints_and_false_loops(small_set, tmp_path):
    from dpcr_ros.evaluate.pairs import load_pair_list

    shared, pairs = small_set
    write_pairs(tmp_path / "real_val", {"test": True}, pairs, "5cm")
    loaded = load_pair_list(tmp_path / "real_val")
    assert [p.false_loop for p in loaded] == [False, True, True]
    for read, made in zip(loaded, pairs):
        assert read.source_viewpoint == made.source_viewpoint and read.target_viewpoint == made.target_viewpoint
        assert read.kind == made.kind and read.group == made.group and read.details == made.details
        np.testing.assert_array_equal(read.source, made.source)
        assert read.overlap == pytest.approx(made.overlap, abs=1e-4)
