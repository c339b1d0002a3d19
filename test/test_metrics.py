"""Metrics on hand-computed cases."""

import numpy as np
import pytest

from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import make_transform, perturb_transform
from dpcr_ros.metrics import (RegistrationCriterion, accepted_at_false_accept_rate, mean_errors_of_successes,
                              registration_errors, registration_recall, roc_auc, top_m_recall)


def test_criterion_is_strict_and_kitti_preset_is_5_deg_60_cm():
    criterion = RegistrationCriterion()
    assert criterion.is_correct([14.9, 15.0, 1.0], [0.1, 0.1, 0.30]).tolist() == [True, False, False]
    assert RegistrationCriterion.kitti() == RegistrationCriterion(5.0, 0.60)
    assert RegistrationCriterion.kitti().is_correct(6.0, 0.1) == np.False_


def test_recall_and_mean_errors_use_successful_pairs_only(rng):
    gt = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    transforms = [perturb_transform(gt, 2.0, 0.10, rng), perturb_transform(gt, 4.0, 0.20, rng),
                  perturb_transform(gt, 40.0, 0.10, rng), None]
    re_deg, te_m = registration_errors(transforms, [gt] * 4)
    np.testing.assert_allclose(re_deg[:3], [2.0, 4.0, 40.0], atol=1e-6)
    np.testing.assert_allclose(te_m[:3], [0.10, 0.20, 0.10], atol=1e-9)
    assert np.isnan(re_deg[3]) and np.isnan(te_m[3])
    assert registration_recall(re_deg, te_m) == 0.5
    mean_re, mean_te = mean_errors_of_successes(re_deg, te_m)
    assert mean_re == pytest.approx(3.0, abs=1e-6) and mean_te == pytest.approx(0.15)
    assert np.isnan(mean_errors_of_successes([50.0], [1.0])[0])


def test_top_m_recall_counts_a_correct_hypothesis_within_the_first_m(rng):
    gt = np.eye(4)
    wrong = perturb_transform(gt, 60.0, 1.0, rng)
    right = perturb_transform(gt, 1.0, 0.01, rng)
    pairs = [np.stack([wrong, right]), np.stack([right, wrong]), np.stack([wrong, wrong]), np.zeros((0, 4, 4))]
    assert top_m_recall(pairs, [gt] * 4, m=1) == 0.25
    assert top_m_recall(pairs, [gt] * 4, m=2) == 0.5


def test_roc_auc_matches_hand_count_with_ties():
    # Correct: 0.9, 0.5; wrong: 0.5, 0.1. Pairs (c, w): (0.9,0.5)=1, (0.9,0.1)=1, (0.5,0.5)=0.5, (0.5,0.1)=1.
    assert roc_auc([0.9, 0.5, 0.5, 0.1], [True, True, False, False]) == pytest.approx(3.5 / 4)
    assert roc_auc([0.1, 0.2, 0.8, 0.9], [False, False, True, True]) == 1.0
    assert roc_auc([0.1, 0.2, 0.8, 0.9], [True, True, False, False]) == 0.0


def test_accept_rate_at_one_percent_false_accepts():
    # 200 wrong scores 0..199 (so 1 % = 2 wrong may pass), 10 correct: 5 above every wrong one, 2 between the top
    # wrong ones, 3 far below.
    wrong = np.arange(200.0)
    correct = np.array([300, 301, 302, 303, 304, 198.5, 198.2, 100, 50, 10])
    scores = np.concatenate([wrong, correct])
    labels = np.concatenate([np.zeros(200, bool), np.ones(10, bool)])
    rate, threshold = accepted_at_false_accept_rate(scores, labels, 0.01)
    # Any threshold in (198, 198.2] accepts 7 correct and 1-2 wrong (<= 1 %); lower ones accept a third wrong one.
    # The strictest threshold reaching the best rate is returned.
    assert threshold == 198.2 and rate == pytest.approx(0.7)
    rate, threshold = accepted_at_false_accept_rate(scores, labels, 0.0)
    assert threshold == 300.0 and rate == pytest.approx(0.5)


def test_pooled_figures_reject_unusable_input():
    with pytest.raises(DpcrError, match="both correct and wrong"):
        roc_auc([0.1, 0.2], [True, True])
    with pytest.raises(DpcrError, match="NaN"):
        roc_auc([np.nan, 0.2], [True, False])
    with pytest.raises(DpcrError, match="2 scores for 3 labels"):
        accepted_at_false_accept_rate([0.1, 0.2], [True, False, True])
