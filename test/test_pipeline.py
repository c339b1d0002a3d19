"""Verifier: the whole verification of one pair (voxelise, FPFH + SC2, SVC, Algorithm 1)."""

import numpy as np
import pytest

from dpcr_ros.data import simulator
from dpcr_ros.errors import DpcrError, InvalidCloudError, NoHypothesesError
from dpcr_ros.features import FeatureConfig
from dpcr_ros.geometry import make_transform, perturb_transform, transform_errors
from dpcr_ros.pipeline import STAGES, Verifier, VerifierConfig
from dpcr_ros.refinement import RefinementConfig
from dpcr_ros.scorers.baselines import ChamferScorer, ICPFitnessScorer, InlierCountScorer
from dpcr_ros.svc import Viewpoint


@pytest.fixture(scope="module")
def pair():
    # a 3DMatch-like simulated pair: two fused RGB-D fragments of one room, about 60 % overlap, with viewpoints
    return simulator.make_sample_pairs(0, overlaps=(0.6,))[0]


def _config(**overrides) -> VerifierConfig:
    # Fewer correspondences than the 8000 default keep SC2 to about a second on two cores.
    config = VerifierConfig.indoor()
    config.features = FeatureConfig(max_correspondences=1500)
    config.score_threshold = np.inf  # uncalibrated baseline: score all m, take the best
    for name, value in overrides.items():
        setattr(config, name, value)
    return config


def test_end_to_end_recovers_the_ground_truth_with_inlier_count(pair):
    verdict = Verifier(_config(accept_threshold=20.0), InlierCountScorer(0.10)).verify(
        pair.source, pair.target, source_viewpoint=pair.source_viewpoint, target_viewpoint=pair.target_viewpoint)
    re_deg, te_m = transform_errors(verdict.transform, pair.transform_gt)
    assert re_deg < 5.0 and te_m < 0.10
    assert verdict.accepted and verdict.score >= 20.0
    assert verdict.inlier_counts is not None and len(verdict.inlier_counts) == len(verdict.hypotheses)
    assert set(verdict.timings_s) == set(STAGES)
    assert verdict.timings_s["total"] >= sum(t for stage, t in verdict.timings_s.items() if stage != "total")
    counts = verdict.counts
    assert counts["hypotheses"] == len(verdict.hypotheses)
    assert counts["scored"] == counts["after_svc"] == min(100, counts["hypotheses"] - counts["svc_rejected"]
                                                          - counts["invalid"])
    assert np.isfinite(verdict.selection.violation_ratios[verdict.selection.kept_indices]).all()


def test_given_hypotheses_nan_is_invalid_and_svc_drops_the_impossible_one(pair):
    pushed = make_transform(np.eye(3), [0.0, 0.0, -0.5]) @ pair.transform_gt  # through the target's free space
    broken = np.full((4, 4), np.nan)
    near_gt = perturb_transform(pair.transform_gt, 1.0, 0.02, np.random.default_rng(0))
    hypotheses = np.stack([pushed, broken, near_gt])
    verifier = Verifier(_config(), ChamferScorer(0.10))
    verdict = verifier.verify(pair.source, pair.target, hypotheses, pair.source_viewpoint,
                              pair.target_viewpoint)
    assert verdict.selection.drop_reasons == ["svc", "invalid", ""]
    assert verdict.selection.index == 2 and verdict.inlier_counts is None
    # Without a target viewpoint SVC is off (never guessed): the impossible pose is scored, not dropped.
    blind = verifier.verify(pair.source, pair.target, hypotheses, pair.source_viewpoint, None)
    assert blind.selection.drop_reasons == ["", "invalid", ""]
    assert np.isnan(blind.selection.violation_ratios).all()


def test_given_hypotheses_get_fpfh_correspondences_for_the_inlier_count_scorer(pair):
    rng = np.random.default_rng(1)
    wrong = [perturb_transform(pair.transform_gt, 40.0, 0.5, rng) for _ in range(3)]
    near_gt = perturb_transform(pair.transform_gt, 1.0, 0.02, rng)
    hypotheses = np.stack(wrong[:2] + [near_gt] + wrong[2:])
    verdict = Verifier(_config(), InlierCountScorer(0.10)).verify(pair.source, pair.target, hypotheses)
    assert verdict.selection.index == 2 and verdict.inlier_counts is None
    assert verdict.score > max(verdict.selection.scores[[0, 1, 3]])
    # The matches were computed (and timed) for the scorer; SC2 did not run.
    assert verdict.timings_s["features"] > 0 and verdict.timings_s["matching"] > 0 and verdict.timings_s["sc2"] == 0
    # A scorer that does not need them does not pay for FPFH.
    chamfer = Verifier(_config(), ChamferScorer(0.10)).verify(pair.source, pair.target, hypotheses)
    assert chamfer.timings_s["features"] == 0 and chamfer.selection.index == 2


def test_empty_hypothesis_list_and_empty_cloud_raise(pair):
    verifier = Verifier(_config(), ChamferScorer(0.10))
    with pytest.raises(NoHypothesesError):
        verifier.verify(pair.source, pair.target, np.zeros((0, 4, 4)))
    with pytest.raises(InvalidCloudError, match="source"):
        verifier.verify(np.full((10, 3), np.nan), pair.target, np.eye(4)[None])


def test_bad_viewpoint_and_config_raise(pair):
    verifier = Verifier(_config(), ChamferScorer(0.10))
    with pytest.raises(DpcrError, match="Viewpoint"):
        verifier.verify(pair.source, pair.target, np.eye(4)[None], {"model": "pinhole"}, Viewpoint.pinhole())
    with pytest.raises(DpcrError, match="max_kept"):
        VerifierConfig(max_kept=0)


def test_icp_scorer_verdict_keeps_hypothesis_as_selection_and_publishes_refinement(pair):
    near_gt = perturb_transform(pair.transform_gt, 2.0, 0.04, np.random.default_rng(1))
    refinement = RefinementConfig.indoor(enabled=True, require_svc=False)  # no viewpoints here: SVC does not run
    verdict = Verifier(_config(refinement=refinement), ICPFitnessScorer(0.10, iterations=10)).verify(
        pair.source, pair.target, near_gt[None])
    np.testing.assert_array_equal(verdict.selection.transform, near_gt)
    assert verdict.refinement is not None and verdict.refinement.published
    np.testing.assert_array_equal(verdict.transform, verdict.refinement.transform)
    assert transform_errors(verdict.transform, pair.transform_gt)[0] < transform_errors(
        near_gt, pair.transform_gt)[0]


class _Table:
    """A scorer that scores hypothesis i (told apart by its x translation, 100 m steps) with table[i]."""

    name = "table"

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.float64)

    def for_pair(self, source, target, correspondences=None):
        return self

    def score(self, hypotheses):
        return self.table[np.rint(hypotheses[:, 0, 3] / 100.0).astype(int)]


def test_the_early_stop_never_returns_a_score_the_accept_threshold_then_rejects(pair):
    # SC2's order: a near miss scoring between the paper's 0.6 stop and the accept threshold comes first
    hypotheses = np.stack([make_transform(np.eye(3), [100.0 * k, 0.0, 0.0]) for k in range(3)])
    config = _config(score_threshold=0.6, accept_threshold=0.8, use_svc=False,
                     refinement=RefinementConfig(enabled=False))
    assert config.stop_threshold == 0.8  # a stop below the accept threshold is raised to it
    verdict = Verifier(config, _Table([0.7, 0.9, 0.95])).verify(pair.source, pair.target, hypotheses)
    assert verdict.selection.index == 1 and verdict.selection.early_stopped and verdict.accepted
    verdict = Verifier(config, _Table([0.7, 0.75, 0.6])).verify(pair.source, pair.target, hypotheses)
    assert verdict.selection.index == 1 and not verdict.selection.early_stopped and not verdict.accepted


def test_on_data_an_early_stop_is_an_accept_and_a_rejection_means_no_kept_score_reached_it(pair):
    """The shipped model on a simulated pair: the ground truth perturbed around the label boundary, in a fixed
    shuffled order, walked with the default stop (at the accept threshold) and with every hypothesis scored."""
    from dpcr_ros.scoring import load_decision_model

    scorer = load_decision_model()
    rng = np.random.default_rng(3)
    hypotheses = np.stack([perturb_transform(pair.transform_gt, rng.uniform(0, 30), rng.uniform(0, 0.6), rng)
                           for _ in range(16)])
    off = RefinementConfig(enabled=False)
    every = Verifier(_config(score_threshold=np.inf, use_svc=False, max_kept=16, refinement=off), scorer).verify(
        pair.source, pair.target, hypotheses).selection
    low, high = np.nanmin(every.scores), np.nanmax(every.scores)
    assert high - low > 0.2  # the walk has something to decide
    # thresholds inside the scores' range (a kept score reaches them) and one above them all
    for accept in (0.5 * (low + high), 0.25 * low + 0.75 * high, high + 0.01):
        config = _config(score_threshold=0.0, accept_threshold=accept, use_svc=False, max_kept=16, refinement=off)
        verdict = Verifier(config, scorer).verify(pair.source, pair.target, hypotheses)
        assert verdict.accepted == bool(np.nanmax(every.scores) >= accept)
        if verdict.selection.early_stopped:
            assert verdict.accepted
        else:  # nothing above the stop: the walk scored all m and returned the best
            assert verdict.selection.index == every.index
