"""Calibration of the decision score: ECE / reliability bins, temperature scaling, the calibrated checkpoint and the
calibrate command, on synthetic data a fresh clone has."""

import json

import numpy as np
import pytest
import torch

from dpcr_ros.kpconv.kpcnn import KPCNNConfig
from dpcr_ros.metrics import expected_calibration_error, reliability_bins
from dpcr_ros.calibration import TemperatureCalibration, fit_temperature
from dpcr_ros.checkpoint import load_checkpoint, save_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.scoring import load_decision_model

torch.set_num_threads(1)


def tiny_model() -> DecisionModel:
    torch.manual_seed(0)
    network = KPCNNConfig(first_cell_m=0.15, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    return DecisionModel(DecisionModelConfig(network=network))


def test_ece_is_the_bin_weighted_gap_between_fraction_correct_and_mean_score():
    # 100 scores of 0.8 of which 80 correct: calibrated; 100 of 0.9 of which 50 correct: a gap of 0.4
    scores = np.array([0.8] * 100 + [0.9] * 100)
    labels = np.array([1] * 80 + [0] * 20 + [1] * 50 + [0] * 50, bool)
    assert expected_calibration_error(scores[:100], labels[:100]) == pytest.approx(0.0)
    assert expected_calibration_error(scores, labels) == pytest.approx(0.5 * 0.0 + 0.5 * 0.4)


def test_reliability_bins_count_every_score_once_and_put_a_score_of_one_in_the_last_bin():
    bins = reliability_bins(np.array([0.0, 0.5, 1.0, 1.0]), np.array([0, 1, 1, 0], bool), bins=10)
    assert bins["counts"].sum() == 4 and bins["counts"][-1] == 2 and bins["counts"][0] == 1
    assert bins["fraction_correct"][-1] == pytest.approx(0.5) and np.isnan(bins["mean_score"][1])


def test_fit_temperature_recovers_the_temperature_that_made_the_labels(rng):
    margins = rng.normal(0.0, 8.0, 20000)
    labels = rng.random(margins.size) < 1.0 / (1.0 + np.exp(-margins / 2.5))
    calibration = fit_temperature(margins, labels.astype(int))
    assert calibration.temperature == pytest.approx(2.5, rel=0.05)
    overconfident = TemperatureCalibration().scores(margins)
    assert expected_calibration_error(calibration.scores(margins), labels) < 0.02 < \
        expected_calibration_error(overconfident, labels)


def test_temperature_changes_no_ranking_and_inverts_exactly():
    calibration = TemperatureCalibration(1.8)
    margins = np.linspace(-20.0, 20.0, 41)
    scores = calibration.scores(margins)
    assert np.all(np.diff(scores) > 0)
    np.testing.assert_allclose(calibration.margins(scores), margins, atol=1e-6)
    with pytest.raises(ValueError):
        TemperatureCalibration(0.0)


def test_a_calibrated_checkpoint_loads_weights_only_and_its_scores_are_the_calibrated_ones(tmp_path):
    from test_model import room_views

    model = tiny_model()
    model.calibration = TemperatureCalibration(3.0)
    save_checkpoint(tmp_path / "calibrated.pt", model)
    payload = torch.load(tmp_path / "calibrated.pt", weights_only=True)
    assert payload["calibration"] == {"method": "temperature", "temperature": 3.0}
    loaded, _ = load_checkpoint(tmp_path / "calibrated.pt")
    assert loaded.calibration.temperature == 3.0
    source, target, _ = room_views(np.random.default_rng(1), 400)
    hypotheses = np.repeat(np.eye(4)[None], 3, axis=0)
    hypotheses[:, 0, 3] = [0.0, 0.3, 1.0]
    calibrated = load_decision_model(tmp_path / "calibrated.pt").for_pair(source, target).score(hypotheses)
    save_checkpoint(tmp_path / "plain.pt", tiny_model())
    plain = load_decision_model(tmp_path / "plain.pt").for_pair(source, target).score(hypotheses)
    margins = TemperatureCalibration().margins(plain)
    np.testing.assert_allclose(calibrated, TemperatureCalibration(3.0).scores(margins), atol=1e-6)


def test_an_invalid_calibration_is_refused_at_load(tmp_path):
    from dpcr_ros.errors import CheckpointError
    from dpcr_ros.checkpoint import read_checkpoint, write_payload

    save_checkpoint(tmp_path / "model.pt", tiny_model())
    payload = read_checkpoint(tmp_path / "model.pt")
    payload["calibration"] = {"method": "temperature", "temperature": -1.0}
    write_payload(tmp_path / "bad.pt", payload)
    with pytest.raises(CheckpointError, match="calibration"):
        load_checkpoint(tmp_path / "bad.pt")


def test_calibrate_stores_the_temperature_and_the_threshold_of_one_percent_false_accepts(tmp_path, rng):
    from test_train import write_tiny_dataset

    from dpcr_ros.calibrate import main as calibrate_main
    from dpcr_ros.evaluate.merged_clouds import dataset_margins
    from dpcr_ros.metrics import accepted_at_false_accept_rate

    data = write_tiny_dataset(tmp_path / "data", rng, pairs=6, per_pair=4)
    save_checkpoint(tmp_path / "model.pt", tiny_model())
    assert calibrate_main(["--checkpoint", str(tmp_path / "model.pt"), "--data", str(data), "--out",
                           str(tmp_path / "calibrated.pt"), "--threads", "1"]) == 0
    payload = torch.load(tmp_path / "calibrated.pt", weights_only=True)
    model, _ = load_checkpoint(tmp_path / "calibrated.pt")
    assert model.calibration.temperature == payload["calibration"]["temperature"] > 0
    margins, labels, _, _ = dataset_margins(model, payload, [str(data)], "all", 16, 0, "cpu")
    assert model.calibration.temperature == pytest.approx(fit_temperature(margins, labels).temperature)
    _, threshold = accepted_at_false_accept_rate(model.calibration.scores(margins), labels == 1, 0.01)
    assert payload["accept_threshold"] == pytest.approx(threshold)
    assert payload["accept_threshold_fitted_on"]["false_accept_rate"] <= 0.01
    assert json.dumps(payload["calibration"]["fitted_on"])  # plain values only


def test_the_false_loop_rule_puts_the_threshold_just_above_the_false_loops_it_may_not_let_through():
    from dpcr_ros.calibrate import false_loop_threshold

    # four pairs: 0 and 2 are false loops whose best scores are 0.7 and 0.9; 1 and 3 overlap (scores up to 0.95)
    scores = np.array([0.2, 0.7, 0.5, 0.95, 0.9, 0.1, 0.8, 0.6])
    owners = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    false_loop = np.array([True, False, True, False])
    none_pass = false_loop_threshold(scores, owners, false_loop, 0.0)
    assert 0.9 < none_pass < 0.9 + 1e-9  # the best false loop is refused, and nothing above it is lost
    assert not (scores[false_loop[owners]] >= none_pass).any()
    one_passes = false_loop_threshold(scores, owners, false_loop, 0.5)
    assert 0.7 < one_passes < 0.7 + 1e-9  # one of the two may pass: the 0.9 loop does, the 0.7 loop does not
    assert false_loop_threshold(scores, owners, false_loop, 1.0) == -np.inf
    assert false_loop_threshold(scores, owners, np.zeros(4, bool), 0.0) == -np.inf  # no false loop: binds nothing
    with pytest.raises(ValueError, match="max_false_loop_rate"):
        false_loop_threshold(scores, owners, false_loop, 1.5)


def test_the_dataset_report_gives_the_ece_of_the_scores_and_of_the_uncalibrated_ones(rng):
    from dpcr_ros.evaluate.merged_clouds import dataset_report

    margins = rng.normal(0.0, 6.0, 2000)
    labels = (rng.random(margins.size) < 1.0 / (1.0 + np.exp(-margins / 2.0))).astype(int)
    calibrated, raw = TemperatureCalibration(2.0).scores(margins), TemperatureCalibration().scores(margins)
    figures = dataset_report(calibrated, labels, uncalibrated_scores=raw)["calibration"]
    assert figures["bins"] == 15 and sum(figures["reliability"]["counts"]) == 2000
    assert figures["ece"] == pytest.approx(expected_calibration_error(calibrated, labels == 1))
    assert figures["ece"] < figures["ece_uncalibrated"]
