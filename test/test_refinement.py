"""Refinement of the selected hypothesis (refinement.py) and the verifier's refinement stage (pipeline.py)."""

import dataclasses

import numpy as np
import pytest

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data import simulator
from dpcr_ros.errors import DpcrError
from dpcr_ros.features import FeatureConfig
from dpcr_ros.geometry import perturb_transform, transform_errors
from dpcr_ros.pipeline import STAGES, Verifier, VerifierConfig
from dpcr_ros.refinement import RefinementConfig, refine, refine_and_check
from dpcr_ros.scorers.baselines import ChamferScorer, ICPFitnessScorer
from dpcr_ros.selection import select_hypothesis


@pytest.fixture(scope="module")
def pair():
    # a 3DMatch-like simulated pair: two fused RGB-D fragments of one room, about 60 % overlap, with viewpoints
    return simulator.make_sample_pairs(0, overlaps=(0.6,))[0]


@pytest.fixture(scope="module")
def clouds(pair):
    return voxel_downsample(pair.source, 0.05), voxel_downsample(pair.target, 0.05)


def _config(**refinement) -> VerifierConfig:
    """Refinement on; these pairs have no viewpoints, so SVC does not run and require_svc is off unless asked."""
    config = VerifierConfig.indoor()
    config.features = FeatureConfig(max_correspondences=1500)
    config.score_threshold = np.inf  # uncalibrated baseline: score all m, take the best
    config.refinement = dataclasses.replace(config.refinement, **{"enabled": True, "require_svc": False,
                                                                   **refinement})
    return config


class _PreferScorer:
    """Scores hypotheses by closeness to one fixed transform (1 there, falling with the distance)."""

    name = "prefer"

    def __init__(self, preferred: np.ndarray):
        self.preferred = preferred

    def for_pair(self, source, target, correspondences=None):
        return self

    def score(self, hypotheses):
        re_deg, te_m = transform_errors(np.asarray(hypotheses), self.preferred)
        return 1.0 / (1.0 + np.asarray(re_deg) + 10.0 * np.asarray(te_m))


def test_refine_brings_a_hypothesis_a_few_degrees_off_back_to_the_ground_truth(pair, clouds):
    source, target = clouds
    off = perturb_transform(pair.transform_gt, 6.0, 0.12, np.random.default_rng(0))
    pair_scorer = ChamferScorer(0.10).for_pair(source, target)
    refinement = refine(source, target, off, RefinementConfig.indoor(), pair_scorer)
    re_deg, te_m = transform_errors(refinement.transform, pair.transform_gt)
    assert re_deg < 1.5 and te_m < 0.04
    assert refinement.score > pair_scorer.score(off[None])[0]
    assert 0.3 < refinement.fitness <= 1.0 and 0.0 < refinement.inlier_rmse_m < 0.075
    assert abs(refinement.correction_deg - transform_errors(refinement.transform, off)[0]) < 1e-9
    assert refinement.correction_m > 0.05 and refinement.seconds > 0
    assert not refinement.published  # only the verifier decides that


def test_refine_without_a_scorer_gives_no_score(pair, clouds):
    refinement = refine(*clouds, pair.transform_gt, RefinementConfig.indoor())
    assert np.isnan(refinement.score) and refinement.correction_deg < 1.5


def test_verdict_publishes_the_refinement_and_keeps_the_unrefined_selection(pair):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    verdict = Verifier(_config(), ChamferScorer(0.10)).verify(pair.source, pair.target, off[None])
    np.testing.assert_array_equal(verdict.selection.transform, off)
    assert verdict.refinement is not None and verdict.refinement.published
    np.testing.assert_array_equal(verdict.transform, verdict.refinement.transform)
    assert verdict.score == verdict.refinement.score > verdict.selection.score
    assert transform_errors(verdict.transform, pair.transform_gt)[0] < 1.5
    assert set(verdict.timings_s) == set(STAGES) and verdict.timings_s["refine"] > 0
    assert verdict.timings_s["total"] >= verdict.timings_s["refine"] + verdict.timings_s["scoring"]


def test_a_refined_score_alone_accepts_only_with_lifts_accept(pair):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    # ICP fitness: the unrefined hypothesis' score is its few-step ICP fitness; set the bar between the two
    verifier = Verifier(_config(), ICPFitnessScorer(0.10, iterations=1))
    verdict = verifier.verify(pair.source, pair.target, off[None])
    assert verdict.refinement.published and verdict.refinement.score > verdict.selection.score
    verifier.config.accept_threshold = (verdict.refinement.score + verdict.selection.score) / 2
    refused = verifier.verify(pair.source, pair.target, off[None])
    assert refused.score >= verifier.config.accept_threshold and not refused.accepted  # lifts_accept off (default)
    verifier.config.refinement.lifts_accept = True
    assert verifier.verify(pair.source, pair.target, off[None]).accepted
    verifier.config.refinement.enabled = False
    assert not verifier.verify(pair.source, pair.target, off[None]).accepted


def test_accepted_needs_the_published_score(pair):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    verifier = Verifier(_config(), _PreferScorer(off))  # the refinement scores lower; with an infinite margin,
    verifier.config.refinement.score_margin = np.inf     # it is published anyway
    verdict = verifier.verify(pair.source, pair.target, off[None])
    assert verdict.refinement.published and verdict.refinement.score < verdict.selection.score
    verifier.config.accept_threshold = (verdict.refinement.score + verdict.selection.score) / 2
    assert not verifier.verify(pair.source, pair.target, off[None]).accepted


def test_with_viewpoints_a_refinement_that_passes_svc_is_published(pair):
    off = perturb_transform(pair.transform_gt, 1.5, 0.03, np.random.default_rng(2))  # SVC passes it
    verdict = Verifier(_config(require_svc=True), ChamferScorer(0.10)).verify(
        pair.source, pair.target, off[None], pair.source_viewpoint, pair.target_viewpoint)
    assert verdict.selection.drop_reasons == [""] and verdict.refinement.published
    assert transform_errors(verdict.transform, pair.transform_gt)[0] < 1.5


def test_disabled_refinement_gives_the_selection_itself(pair):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    verdict = Verifier(_config(enabled=False), ChamferScorer(0.10)).verify(pair.source, pair.target, off[None])
    assert verdict.refinement is None and verdict.timings_s["refine"] == 0.0
    np.testing.assert_array_equal(verdict.transform, off)
    assert verdict.score == verdict.selection.score


def test_a_refinement_that_scores_lower_than_the_margin_allows_is_not_published(pair):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    scorer = _PreferScorer(off)  # the hypothesis itself scores 1; anything ICP moves to scores less
    verdict = Verifier(_config(score_margin=0.0), scorer).verify(pair.source, pair.target, off[None])
    assert verdict.refinement is not None and not verdict.refinement.published
    assert verdict.refinement.score < verdict.selection.score
    np.testing.assert_array_equal(verdict.transform, off)
    assert verdict.score == verdict.selection.score
    always = Verifier(_config(score_margin=np.inf), scorer).verify(pair.source, pair.target, off[None])
    assert always.refinement.published and always.score == always.refinement.score


def test_a_refinement_that_fails_svc_is_not_published(pair, clouds):
    off = perturb_transform(pair.transform_gt, 5.0, 0.10, np.random.default_rng(1))
    pair_scorer = ChamferScorer(0.10).for_pair(*clouds)
    selection = select_hypothesis(off[None], pair_scorer, score_threshold=np.inf)

    class _RejectAll:
        def check(self, hypotheses):
            return np.ones(len(hypotheses)), np.zeros(len(hypotheses), dtype=bool)

    class _PassAll(_RejectAll):
        def check(self, hypotheses):
            return np.zeros(len(hypotheses)), np.ones(len(hypotheses), dtype=bool)

    def refined(svc, config):
        return refine_and_check(*clouds, selection.transform, selection.score, config, pair_scorer, svc)

    config = RefinementConfig.indoor()
    assert config.require_svc
    assert refined(_PassAll(), config).published
    assert not refined(_RejectAll(), config).published
    # without SVC (no viewpoints) the refinement is computed but published only when require_svc is off
    assert not refined(None, config).published
    assert refined(None, dataclasses.replace(config, require_svc=False)).published


def test_refinement_defaults_refine_check_svc_and_never_lift_an_accept():
    for config in (VerifierConfig.indoor().refinement, VerifierConfig.outdoor().refinement):
        assert config.enabled and config.require_svc and not config.lifts_accept and config.score_margin == 0.05


def test_presets_follow_the_feature_voxel_and_bad_schedules_raise():
    assert VerifierConfig.indoor().refinement == RefinementConfig.for_voxel(FeatureConfig.indoor().voxel_m)
    outdoor = VerifierConfig.outdoor().refinement
    assert outdoor == RefinementConfig.for_voxel(FeatureConfig.outdoor().voxel_m)
    assert outdoor.max_correspondence_distances_m[-1] == pytest.approx(1.5 * 0.30)
    assert list(RefinementConfig.indoor().max_correspondence_distances_m) == sorted(
        RefinementConfig.indoor().max_correspondence_distances_m, reverse=True)  # coarse to fine
    with pytest.raises(DpcrError, match="one entry per level"):
        RefinementConfig(voxel_sizes_m=(0.1,), max_correspondence_distances_m=(0.3, 0.1), iterations=(10, 10))
    with pytest.raises(DpcrError, match="max_correspondence_distances_m"):
        RefinementConfig(voxel_sizes_m=(0.0,), max_correspondence_distances_m=(0.0,), iterations=(10,))
