"""Algorithm 1 (select_hypothesis) and the rule-based scorers (scorers.baselines)."""

import threading

import numpy as np
import pytest

from dpcr_ros.errors import (DegenerateCorrespondencesError, DpcrError, InvalidTransformError, NoHypothesesError,
                             VerificationCancelled)
from dpcr_ros.features import Correspondences
from dpcr_ros.geometry import make_transform, perturb_transform, random_rotation, transform_points
from dpcr_ros.scorers.baselines import ChamferScorer, ICPFitnessScorer, InlierCountScorer
from dpcr_ros.selection import PairScorer, Scorer, select_hypothesis


def _translations(count: int) -> np.ndarray:
    """Hypotheses told apart by their x translation: hypothesis i moves by (i, 0, 0)."""
    return np.stack([make_transform(np.eye(3), [float(i), 0.0, 0.0]) for i in range(count)])


class _TableScorer:
    """Scores hypothesis i (identified by its x translation) with table[i]; records what it was asked."""

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.float64)
        self.batches: list[list[int]] = []

    def score(self, hypotheses):
        indices = np.rint(hypotheses[:, 0, 3]).astype(int)
        self.batches.append(indices.tolist())
        return self.table[indices]


class _PassEven:
    """An SVC stand-in passing even-numbered hypotheses; records how many it checked."""

    def __init__(self):
        self.checked = 0

    def check(self, hypotheses):
        indices = np.rint(hypotheses[:, 0, 3]).astype(int)
        self.checked += len(indices)
        ratios = (indices % 2).astype(float)
        return ratios, ratios == 0


def test_stops_at_first_score_above_threshold():
    scorer = _TableScorer([0.1, 0.3, 0.7, 0.9, 0.95, 0.2])
    selection = select_hypothesis(_translations(6), scorer, score_threshold=0.6, batch_size=1)
    assert selection.index == 2 and selection.score == 0.7 and selection.early_stopped
    assert scorer.batches == [[0], [1], [2]]  # nothing after the early stop is scored
    assert selection.drop_reasons == ["", "", "", "not_reached", "not_reached", "not_reached"]
    assert np.isnan(selection.scores[3:]).all()
    np.testing.assert_array_equal(selection.transform, _translations(6)[2])


def test_falls_back_to_the_best_score_when_none_exceeds_threshold():
    scorer = _TableScorer([0.1, 0.5, 0.3, 0.55, 0.2])
    selection = select_hypothesis(_translations(5), scorer, score_threshold=0.6, batch_size=2)
    assert selection.index == 3 and selection.score == 0.55 and not selection.early_stopped
    assert scorer.batches == [[0, 1], [2, 3], [4]]
    np.testing.assert_array_equal(selection.scores, [0.1, 0.5, 0.3, 0.55, 0.2])


def test_infinite_threshold_scores_all_kept_and_takes_the_best():
    selection = select_hypothesis(_translations(4), _TableScorer([5.0, 90.0, 7.0, 3.0]), score_threshold=np.inf)
    assert selection.index == 1 and not selection.early_stopped


def test_svc_drops_and_keeps_at_most_m():
    svc = _PassEven()
    scorer = _TableScorer(np.arange(20) / 100.0)
    selection = select_hypothesis(_translations(20), scorer, svc=svc, max_kept=3, score_threshold=np.inf)
    # Kept: 0, 2, 4 (the first three SVC passes); 1, 3 rejected; 5.. never looked at.
    assert selection.kept_indices.tolist() == [0, 2, 4]
    assert selection.drop_reasons[:6] == ["", "svc", "", "svc", "", "not_reached"]
    assert set(selection.drop_reasons[5:]) == {"not_reached"}
    assert svc.checked == 5  # SVC looks only at as many hypotheses as Algorithm 1 needs
    assert np.isnan(selection.violation_ratios[5:]).all() and selection.violation_ratios[1] == 1.0
    assert selection.index == 4


def test_nan_and_non_rigid_hypotheses_are_marked_invalid_not_fatal():
    hypotheses = _translations(4)
    hypotheses[0, 1, 1] = np.nan
    hypotheses[1, :3, :3] *= 2.0  # a scaling, not a rotation
    hypotheses[2, :3, :3] = np.diag([1.0, 1.0, -1.0])  # a reflection
    scorer = _TableScorer([1.0, 1.0, 1.0, 0.3])
    selection = select_hypothesis(hypotheses, scorer, score_threshold=np.inf)
    assert selection.drop_reasons == ["invalid", "invalid", "invalid", ""]
    assert selection.index == 3 and scorer.batches == [[3]]


def test_nothing_surviving_gives_no_selection():
    hypotheses = np.full((2, 4, 4), np.nan)
    selection = select_hypothesis(hypotheses, _TableScorer([1.0]))
    assert selection.index is None and selection.transform is None and np.isnan(selection.score)


def test_empty_or_malformed_hypothesis_list_raises():
    with pytest.raises(NoHypothesesError):
        select_hypothesis(np.zeros((0, 4, 4)), _TableScorer([]))
    with pytest.raises(InvalidTransformError, match="shape"):
        select_hypothesis(np.zeros((3, 3, 3)), _TableScorer([]))


def test_cancel_set_during_scoring_stops_before_the_next_batch():
    cancel = threading.Event()

    class _CancelsAfterFirstBatch(_TableScorer):
        def score(self, hypotheses):
            cancel.set()  # e.g. the node was told to shut down while this batch was scored
            return super().score(hypotheses)

    scorer = _CancelsAfterFirstBatch(np.zeros(64))
    with pytest.raises(VerificationCancelled):
        select_hypothesis(_translations(64), scorer, max_kept=64, score_threshold=0.6, batch_size=16, cancel=cancel)
    assert scorer.batches == [list(range(16))]  # one batch scored, the other three never started


def test_scorer_returning_wrong_count_is_an_error():
    class Broken:
        def score(self, hypotheses):
            return np.zeros(len(hypotheses) + 1)

    with pytest.raises(DpcrError, match="scores for"):
        select_hypothesis(_translations(2), Broken())


def _pair(rng):
    """A random surface-like cloud, a known transform and 30 % correct correspondences."""
    source = np.concatenate([np.c_[rng.uniform(0, 2, (600, 2)), np.zeros(600)],
                             np.c_[np.zeros(400), rng.uniform(0, 2, (400, 2))],
                             np.c_[rng.uniform(0, 2, 300), np.full(300, 2.0), rng.uniform(0, 2, 300)]])
    transform_gt = make_transform(random_rotation(rng, 40.0), rng.uniform(-0.5, 0.5, 3))
    target = transform_points(transform_gt, source) + rng.normal(0, 0.003, source.shape)
    matched = rng.choice(len(source), 300, replace=False)
    partner = matched.copy()
    outliers = rng.random(300) > 0.3
    partner[outliers] = rng.choice(len(source), outliers.sum())
    return source, target, transform_gt, Correspondences.from_points(source[matched], target[partner])


@pytest.mark.parametrize("scorer", [InlierCountScorer(0.05), ChamferScorer(0.05), ICPFitnessScorer(0.05)],
                         ids=lambda scorer: scorer.name)
def test_baseline_scorers_rank_ground_truth_above_wrong_hypotheses(scorer, rng):
    source, target, transform_gt, correspondences = _pair(rng)
    assert isinstance(scorer, Scorer)
    pair_scorer = scorer.for_pair(source, target, correspondences)
    assert isinstance(pair_scorer, PairScorer)
    wrong = [perturb_transform(transform_gt, angle, shift, rng) for angle, shift in [(20, 0.3), (90, 1.0), (5, 0.5)]]
    scores = pair_scorer.score(np.stack([wrong[0], transform_gt, *wrong[1:]]))
    assert scores.shape == (4,) and np.argmax(scores) == 1
    selection = select_hypothesis(np.stack([wrong[0], transform_gt, *wrong[1:]]), pair_scorer,
                                  score_threshold=np.inf)
    assert selection.index == 1


def test_icp_scorer_selects_the_hypothesis_itself_not_its_icp_result(rng):
    source, target, transform_gt, _ = _pair(rng)
    pair_scorer = ICPFitnessScorer(0.10, iterations=10).for_pair(source, target)
    nudged = perturb_transform(transform_gt, 1.0, 0.03, rng)
    far = perturb_transform(transform_gt, 60.0, 1.0, rng)
    selection = select_hypothesis(np.stack([far, nudged]), pair_scorer, score_threshold=np.inf)
    assert selection.index == 1
    np.testing.assert_array_equal(selection.transform, nudged)  # refining it is the verifier's refinement stage


def test_inlier_count_scorer_needs_correspondences():
    with pytest.raises(DegenerateCorrespondencesError):
        InlierCountScorer(0.1).for_pair(np.zeros((5, 3)), np.zeros((5, 3)), None)


def test_nan_scores_are_skipped_when_picking_the_best():
    selection = select_hypothesis(_translations(3), _TableScorer([np.nan, 0.2, 0.1]), score_threshold=np.inf)
    assert selection.index == 1
    nothing = select_hypothesis(_translations(2), _TableScorer([np.nan, np.nan]), score_threshold=np.inf)
    assert nothing.index is None and np.isnan(nothing.score)
