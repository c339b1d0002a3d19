"""SC2-PCR hypothesis generator (dpcr_ros.sc2): known-answer tests on generated and real pairs, and bad input."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.simulator.analytic import room_corner_pair
from dpcr_ros.errors import DegenerateCorrespondencesError, DpcrError
from dpcr_ros.features import Correspondences, FeatureConfig, find_correspondences
from dpcr_ros.geometry import transform_errors, transform_points, validate_transform
from dpcr_ros.sc2 import HypothesisSet, SC2Config, generate_hypotheses


def _outlier_heavy_correspondences(seed: int, inliers: int = 80, outliers: int = 920) -> tuple:
    """Ground-truth correspondences between two partial views of the sampled room corner, drowned in random ones."""
    pair = room_corner_pair(seed, voxel_m=0.08)
    rng = np.random.default_rng(seed)
    distances, nearest = cKDTree(pair.target).query(transform_points(pair.transform_gt, pair.source))
    matched = np.flatnonzero(distances < 0.04)
    chosen = rng.choice(matched, size=inliers, replace=False)
    source_indices = np.concatenate([chosen, rng.integers(0, len(pair.source), outliers)])
    target_indices = np.concatenate([nearest[chosen], rng.integers(0, len(pair.target), outliers)])
    order = rng.permutation(len(source_indices))
    correspondences = Correspondences(pair.source[source_indices[order]], pair.target[target_indices[order]],
                                      source_indices[order], target_indices[order])
    return correspondences, pair.transform_gt


def _outlier_ratio(correspondences: Correspondences, transform_gt: np.ndarray, threshold: float = 0.10) -> float:
    residuals = np.linalg.norm(transform_points(transform_gt, correspondences.source_points)
                               - correspondences.target_points, axis=1)
    return float(np.mean(residuals >= threshold))


@pytest.mark.parametrize("seed", [0, 1])
def test_best_hypothesis_within_2_deg_5_cm_with_over_90_percent_outliers(seed):
    correspondences, transform_gt = _outlier_heavy_correspondences(seed)
    assert _outlier_ratio(correspondences, transform_gt) >= 0.90
    hypotheses = generate_hypotheses(correspondences, SC2Config.indoor())
    re_deg, te_m = transform_errors(hypotheses.hypotheses[0], transform_gt)
    assert re_deg < 2.0 and te_m < 0.05


def test_ground_truth_within_top_10_hypotheses_at_95_percent_outliers():
    correspondences, transform_gt = _outlier_heavy_correspondences(2, inliers=40, outliers=960)
    assert _outlier_ratio(correspondences, transform_gt) >= 0.95
    hypotheses = generate_hypotheses(correspondences, SC2Config.indoor()).top(10)
    re_deg, te_m = transform_errors(hypotheses.hypotheses, transform_gt)
    assert np.any((re_deg < 2.0) & (te_m < 0.05))


def test_returns_every_hypothesis_sorted_by_inlier_count_and_rigid():
    correspondences, _ = _outlier_heavy_correspondences(0)
    config = dataclasses.replace(SC2Config.indoor(), merge_duplicates=False)
    hypotheses = generate_hypotheses(correspondences, config)
    # One hypothesis per seed: seed_ratio of the correspondences, not only the best.
    assert len(hypotheses) == int(len(correspondences) * config.seed_ratio)
    assert hypotheses.hypotheses.shape == (len(hypotheses), 4, 4) and hypotheses.hypotheses.dtype == np.float64
    assert hypotheses.inlier_counts.dtype == np.int64
    assert np.all(np.diff(hypotheses.inlier_counts) <= 0)
    for transform in hypotheses.hypotheses[:: max(1, len(hypotheses) // 20)]:
        validate_transform(transform)


def test_inlier_counts_are_residuals_below_threshold():
    correspondences, _ = _outlier_heavy_correspondences(1)
    config = SC2Config.indoor()
    hypotheses = generate_hypotheses(correspondences, config).top(25)
    for transform, count in zip(hypotheses.hypotheses, hypotheses.inlier_counts):
        residuals = np.linalg.norm(transform_points(transform, correspondences.source_points)
                                   - correspondences.target_points, axis=1)
        # float32 residuals inside SC2: allow a correspondence sitting exactly on the threshold to flip.
        assert abs(int(np.sum(residuals < config.inlier_threshold)) - count) <= 1


def test_merging_removes_near_copies_only():
    correspondences, transform_gt = _outlier_heavy_correspondences(0)
    merged = generate_hypotheses(correspondences, SC2Config.indoor())
    unmerged = generate_hypotheses(correspondences, dataclasses.replace(SC2Config.indoor(), merge_duplicates=False))
    assert len(merged) < len(unmerged)
    flat = merged.hypotheses.reshape(len(merged), 16)
    same_count = merged.inlier_counts[:, None] == merged.inlier_counts[None, :]
    difference = np.abs(flat[:, None] - flat[None]).max(axis=2)
    np.fill_diagonal(difference, np.inf)
    assert not np.any(same_count & (difference <= SC2Config().duplicate_tolerance))
    assert transform_errors(merged.hypotheses[0], transform_gt)[0] < 2.0


def test_refinement_makes_the_best_hypothesis_more_accurate():
    correspondences, transform_gt = _outlier_heavy_correspondences(1, inliers=150, outliers=1350)
    raw = generate_hypotheses(correspondences, dataclasses.replace(SC2Config.indoor(), refine=False))
    refined = generate_hypotheses(correspondences, SC2Config.indoor())
    re_raw, te_raw = transform_errors(raw.hypotheses[0], transform_gt)
    re_refined, te_refined = transform_errors(refined.hypotheses[0], transform_gt)
    assert re_refined <= re_raw + 0.05 and te_refined <= te_raw + 0.005


def test_outdoor_preset_uses_kitti_thresholds():
    config = SC2Config.outdoor()
    assert (config.inlier_threshold, config.d_thr, config.nms_radius, config.power_iterations) == (0.6, 0.6, 0.6, 20)
    indoor = SC2Config.indoor()
    assert (indoor.inlier_threshold, indoor.d_thr, indoor.nms_radius, indoor.power_iterations) == (0.1, 0.1, 0.1, 10)


def test_top_returns_the_first_m():
    hypotheses = HypothesisSet(np.tile(np.eye(4), (5, 1, 1)), np.array([9, 7, 5, 3, 1]))
    assert len(hypotheses.top(3)) == 3 and hypotheses.top(3).inlier_counts.tolist() == [9, 7, 5]
    assert len(hypotheses.top(50)) == 5


def test_fewer_than_three_correspondences_raise():
    points = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    with pytest.raises(DegenerateCorrespondencesError, match="at least 3"):
        generate_hypotheses(Correspondences.from_points(points, points))


def test_collinear_correspondences_raise():
    points = np.outer(np.linspace(0, 2, 50), [1.0, 2.0, 0.5])
    with pytest.raises(DegenerateCorrespondencesError, match="collinear"):
        generate_hypotheses(Correspondences.from_points(points, points + 1.0))


def test_coincident_correspondences_raise():
    points = np.ones((20, 3))
    with pytest.raises(DegenerateCorrespondencesError, match="collinear or coincide"):
        generate_hypotheses(Correspondences.from_points(points, points))


def test_non_finite_correspondences_raise():
    points = np.random.default_rng(0).normal(size=(30, 3))
    broken = points.copy()
    broken[3, 1] = np.nan
    with pytest.raises(DegenerateCorrespondencesError, match="NaN or Inf"):
        generate_hypotheses(Correspondences.from_points(points, broken))


def test_mismatched_shapes_raise():
    with pytest.raises(DegenerateCorrespondencesError, match="equal shape"):
        generate_hypotheses(Correspondences(np.zeros((5, 3)), np.zeros((4, 3)), np.arange(5), np.arange(4)))


def test_matrices_over_the_memory_cap_are_refused_before_allocating():
    points = np.random.default_rng(0).normal(size=(1000, 3))
    config = dataclasses.replace(SC2Config.indoor(), max_matrix_bytes=1_000_000)
    with pytest.raises(DpcrError, match="max_matrix_bytes"):
        generate_hypotheses(Correspondences.from_points(points, points), config)


def test_noise_free_correspondences_give_the_exact_transform():
    rng = np.random.default_rng(3)
    source = rng.uniform(-1, 1, size=(200, 3))
    transform_gt = np.eye(4)
    transform_gt[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    transform_gt[:3, 3] = [0.3, -2.0, 0.7]
    hypotheses = generate_hypotheses(Correspondences.from_points(source, transform_points(transform_gt, source)))
    assert np.allclose(hypotheses.hypotheses[0], transform_gt, atol=1e-6)
    assert hypotheses.inlier_counts[0] == 200


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    correspondences, transform_gt = _outlier_heavy_correspondences(0)
    cpu = generate_hypotheses(correspondences, SC2Config.indoor())
    cuda = generate_hypotheses(correspondences, SC2Config.indoor(), device="cuda")
    assert transform_errors(cuda.hypotheses[0], transform_gt)[0] < 2.0
    assert abs(int(cuda.inlier_counts[0]) - int(cpu.inlier_counts[0])) <= 2


def test_fpfh_and_sc2_register_the_real_redkitchen_pair(shared_data, shared_manifest):
    pair = next(p for p in shared_manifest["pairs"] if p["name"] == "redkitchen_1_to_0")
    files = {name: entry["file"] for name, entry in shared_manifest["clouds"].items()}
    config = FeatureConfig.indoor()
    source = voxel_downsample(np.load(shared_data / files[pair["src"]]), config.voxel_m)
    target = voxel_downsample(np.load(shared_data / files[pair["tgt"]]), config.voxel_m)
    correspondences = find_correspondences(source, target, config, np.random.default_rng(0))
    hypotheses = generate_hypotheses(correspondences, SC2Config.indoor())
    re_deg, te_m = transform_errors(hypotheses.hypotheses[0], np.array(pair["T_src_to_tgt"]))
    assert re_deg < 15.0 and te_m < 0.30


def test_nearly_collinear_correspondences_with_sensor_noise_raise():
    rng = np.random.default_rng(4)
    points = np.outer(np.linspace(0, 10, 200), [1.0, 0.0, 0.0]) + rng.normal(scale=1e-4, size=(200, 3))
    with pytest.raises(DegenerateCorrespondencesError, match="collinear"):
        generate_hypotheses(Correspondences.from_points(points, points))


def test_planar_correspondences_are_not_degenerate():
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(0, 2, 300), rng.uniform(0, 2, 300), np.zeros(300)])
    hypotheses = generate_hypotheses(Correspondences.from_points(points, points + [0.5, 0.0, 0.0]))
    assert np.allclose(hypotheses.hypotheses[0][:3, 3], [0.5, 0.0, 0.0], atol=1e-6)


def test_a_few_mutually_incompatible_correspondences_raise_instead_of_returning_nothing():
    rng = np.random.default_rng(6)  # 10 random pairs: no 3 of them agree on a rigid motion
    with pytest.raises(DegenerateCorrespondencesError, match="no consistent rigid motion"):
        generate_hypotheses(Correspondences.from_points(rng.normal(size=(10, 3)), rng.normal(size=(10, 3))))
