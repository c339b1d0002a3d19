"""The point budget (dpcr_ros/point_budget.py): what it keeps and drops, and that scoring applies it as training does."""

import numpy as np
import pytest
import torch

from dpcr_ros.errors import DpcrError
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, collate, prepare_tagged
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.scoring import MergedPairScorer
from dpcr_ros.point_budget import PointBudget, apply_budget


def _ground(x0: float, x1: float, y0: float = -10.0, y1: float = 10.0, step: float = 1.0) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(x0, x1, step) + step / 2, np.arange(y0, y1, step) + step / 2, indexing="ij")
    return np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])


def test_an_inactive_budget_keeps_everything():
    source, target = _ground(0, 10), _ground(5, 15)
    kept_source, kept_target = apply_budget(source, target, PointBudget())
    assert kept_source is source and kept_target is target
    assert not PointBudget().active


def test_the_radius_is_measured_from_the_target_origin():
    source, target = _ground(-50, 50), _ground(-50, 50)
    kept_source, kept_target = apply_budget(source, target, PointBudget(radius_m=20.0))
    for kept in (kept_source, kept_target):
        assert np.hypot(kept[:, 0], kept[:, 1]).max() <= 20.0
    inside = np.hypot(source[:, 0], source[:, 1]) <= 20.0
    assert len(kept_source) == inside.sum()


def test_the_meeting_region_keeps_where_both_scans_are_plus_a_column():
    cell = 2.0
    source, target = _ground(0, 40), _ground(20, 60)  # they meet on 20 <= x < 40
    kept_source, kept_target = apply_budget(source, target, PointBudget(meeting_cell_m=cell, min_points=10))
    # every source point over the target is kept, none more than two columns away from it
    assert set(map(tuple, source[source[:, 0] >= 20])) <= set(map(tuple, kept_source))
    assert kept_source[:, 0].min() >= 20 - 2 * cell
    assert kept_target[:, 0].max() <= 40 + 2 * cell
    assert len(kept_source) < len(source) and len(kept_target) < len(target)


def test_scans_that_meet_nowhere_are_kept_side_by_side():
    source, target = _ground(0, 10), _ground(100, 110)
    kept_source, kept_target = apply_budget(source, target, PointBudget(meeting_cell_m=2.0, min_points=50))
    assert len(kept_source) == len(source) and len(kept_target) == len(target)


def test_the_cap_keeps_shares_and_is_repeatable():
    source, target = _ground(-30, 30, step=0.5), _ground(-30, 10, step=0.5)
    budget = PointBudget(max_points=2000)
    first, second = apply_budget(source, target, budget), apply_budget(source, target, budget)
    assert len(first[0]) + len(first[1]) == 2000
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    share = len(source) / (len(source) + len(target))
    assert abs(len(first[0]) / 2000 - share) < 0.05
    other = apply_budget(source, target, budget, np.random.default_rng(7))
    assert not np.array_equal(other[0], first[0])  # training draws its own subsets


def test_bad_budgets_are_refused_and_old_checkpoints_have_none():
    with pytest.raises(DpcrError):
        PointBudget(radius_m=-1.0)
    with pytest.raises(DpcrError):
        PointBudget(max_points=100, min_points=200)
    with pytest.raises(DpcrError):
        PointBudget.from_dict({"radius": 3.0})
    config = DecisionModelConfig(budget=PointBudget(radius_m=35.0, meeting_cell_m=2.0, max_points=2000))
    assert DecisionModelConfig.from_dict(config.to_dict()) == config
    legacy = config.to_dict()
    del legacy["point_budget"]
    assert not DecisionModelConfig.from_dict(legacy).budget.active


def test_scoring_applies_the_budget_as_training_prepares_a_sample():
    """The node's scorer and a training sample of the same merged cloud give the network the same inputs."""
    rng = np.random.default_rng(0)
    source = _ground(-40, 40, step=0.7) + rng.normal(0, 0.05, (1, 3))
    source[:, 2] = rng.normal(0, 0.05, len(source)) + np.sin(source[:, 0] / 5)  # some relief
    target = source[source[:, 0] > -10] + [0.3, 0.0, 0.0]
    network = KPCNNConfig.from_dict({"first_cell_m": 1.0, "widths": [8, 16], "head_width": 16, "blocks_per_level": 1,
                                     "neighbour_caps": [24, 24]})
    budget = PointBudget(radius_m=30.0, meeting_cell_m=2.0, max_points=600, min_points=50)
    torch.manual_seed(0)
    model = DecisionModel(DecisionModelConfig(network=network, budget=budget)).eval()
    transform = np.eye(4)
    transform[:3, 3] = [0.3, 0.0, 0.0]
    with torch.no_grad():
        scored = MergedPairScorer(model, source, target).score(transform[None])[0]
        moved = (source @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32).astype(np.float64)
        stored = np.concatenate([moved, target.astype(np.float32).astype(np.float64)])
        tags = np.concatenate([np.ones(len(source), np.uint8), np.zeros(len(target), np.uint8)])
        prepared = prepare_tagged(stored, tags, network, budget=budget)
        trained = model.scores(collate([prepared]))[0].item()
    assert sum(len(p) for p in prepared.points[:1]) <= 600
    assert scored == pytest.approx(trained, abs=1e-5)
