"""Fit features: per point, how close the other part comes; computed alike in training and scoring."""

import numpy as np
import pytest
import torch

from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.data.simulator.box_views import outdoor_scan_pair
from dpcr_ros.errors import DpcrError
from dpcr_ros.fit_features import FitFeatures, cell_means
from dpcr_ros.geometry import make_transform, perturb_transform, transform_points
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, collate, prepare_tagged
from dpcr_ros.checkpoint import save_checkpoint, load_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.scoring import MergedPairScorer
from dpcr_ros.point_budget import PointBudget
from dpcr_ros.train import widened_state

FIT = FitFeatures(near_m=0.45, far_m=1.2)


@pytest.fixture(scope="module")
def lidar_pair():
    pair = outdoor_scan_pair(0, distance_m=4.0)
    return voxel_downsample(pair.source, 0.3), voxel_downsample(pair.target, 0.3), pair.transform_gt


def _model(fit: FitFeatures, budget: PointBudget = PointBudget()) -> DecisionModel:
    config = DecisionModelConfig.with_fit(KPCNNConfig(first_cell_m=1.0, neighbour_caps=(20, 20, 20, 20)), 1.0, budget,
                                          fit)
    torch.manual_seed(0)
    return DecisionModel(config).eval()


def test_features_are_one_where_the_other_part_touches_and_zero_beyond_far():
    values = FIT.values(np.array([0.0, 0.45, 0.9, 1.2, np.inf]))
    np.testing.assert_allclose(values[:, 0], [1.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(values[:, 1], [1.0, 0.625, 0.25, 0.0, 0.0])
    with pytest.raises(DpcrError):
        FitFeatures(near_m=1.0, far_m=0.5)


def test_a_correct_hypothesis_fits_better_than_a_near_miss_on_a_rendered_lidar_pair(lidar_pair):
    source, target, transform_gt = lidar_pair
    rng = np.random.default_rng(0)
    fits = []
    for transform in (transform_gt, perturb_transform(transform_gt, 0.0, 1.0, rng),
                      perturb_transform(transform_gt, 6.0, 0.0, rng)):
        points, tags = merge_clouds(transform_points(transform, source), target)
        fits.append(FIT.of_merged(points, tags).mean(axis=0))
    assert fits[0][0] > fits[1][0] + 0.1 and fits[0][0] > fits[2][0] + 0.1
    assert fits[0][1] > fits[1][1] and fits[0][1] > fits[2][1]


@pytest.mark.parametrize("budget", [PointBudget(), PointBudget(radius_m=25.0, meeting_cell_m=2.0, max_points=900,
                                                               min_points=100)])
def test_the_scorer_gives_the_network_what_training_gives_it(lidar_pair, budget):
    source, target, transform_gt = lidar_pair
    model = _model(FIT, budget)
    rng = np.random.default_rng(1)
    hypotheses = np.stack([perturb_transform(transform_gt, rng.uniform(0, 8), rng.uniform(0, 1.5), rng)
                           for _ in range(3)])
    scored = MergedPairScorer(model, source, target).score(hypotheses)
    for transform, score in zip(hypotheses, scored):
        points, tags = merge_clouds(transform_points(transform, source), target)  # as a dataset shard stores it
        points = np.asarray(points, np.float64)
        prepared = prepare_tagged(points, tags, model.config.network, budget=budget if budget.active else None,
                                  values=FIT.of_merged(points, tags))
        assert float(model.scores(collate([prepared]))[0]) == pytest.approx(score, abs=1e-5)


def test_a_widened_start_scores_as_the_model_it_started_from(lidar_pair, tmp_path):
    source, target, transform_gt = lidar_pair
    start = _model(FitFeatures())
    widened = _model(FIT)
    widened.load_state_dict(widened_state(start.state_dict(), widened.state_dict()))
    hypotheses = np.stack([transform_gt, make_transform(np.eye(3), [2.0, 0.0, 0.0]) @ transform_gt])
    np.testing.assert_allclose(MergedPairScorer(widened, source, target).score(hypotheses),
                               MergedPairScorer(start, source, target).score(hypotheses), atol=1e-6)
    save_checkpoint(tmp_path / "fit.pt", widened)
    loaded, payload = load_checkpoint(tmp_path / "fit.pt")
    assert payload["input_features"] == ["one", "tag", "fit_near", "fit_far"]
    assert loaded.config.fit == FIT and loaded.config.network.in_features == 4


def test_cell_means_average_the_values_of_each_cell():
    inverse = np.array([0, 0, 1, 2, 2, 2])
    values = np.array([[1.0], [0.0], [0.5], [1.0], [1.0], [0.0]])
    np.testing.assert_allclose(cell_means(inverse, 3, values)[:, 0], [0.5, 0.5, 2 / 3], rtol=1e-6)
