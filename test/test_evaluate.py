"""evaluate --pairs on a 3DMatch-layout scene folder (dpcr_ros.data.pairs), end to end."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json

import numpy as np
import pytest
import torch

from dpcr_ros.cli import simulate
from dpcr_ros.data import simulator
from dpcr_ros.evaluate.pairs import load_pair_list
from dpcr_ros.evaluate import main as evaluate_main
from dpcr_ros.kpconv.kpcnn import KPCNNConfig
from dpcr_ros.checkpoint import save_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    config = simulator.FragmentConfig(frames=3, camera=simulator.PinholeCamera(stride=8), resolution_m=0.02)
    return simulate.write_scene(tmp_path_factory.mktemp("bench"), 0, "indoor", 2, seed=3, config=config)


def test_evaluate_reads_a_three_d_match_scene_folder_end_to_end(scene, tmp_path):
    network = KPCNNConfig(first_cell_m=0.15, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "model.pt", DecisionModel(DecisionModelConfig(network=network)))
    pairs = load_pair_list(scene)
    assert len(pairs) == 1 and pairs[0].source_viewpoint.model == "pinhole"
    assert load_pair_list(scene, min_overlap=min(1.0, pairs[0].overlap + 0.01)) == []
    out = tmp_path / "report"
    code = evaluate_main(["--checkpoint", str(tmp_path / "model.pt"), "--pairs", str(scene), "--out", str(out),
                          "--threads", "1", "--max-kept", "5"])
    assert code == 0
    registration = json.loads((out / "report.json").read_text())["registration"]
    assert registration["pairs"] == 1 and registration["max_kept"] == 5 and registration["svc"] is True
    assert set(registration["scorers"]) == {"decision_kpcnn", "inlier_count", "icp_fitness", "chamfer"}
    assert 0.0 <= registration["top_m_rr"] <= 1.0
    assert "| inlier_count |" in (out / "report.md").read_text()


def test_evaluate_reports_an_unknown_pairs_layout(tmp_path, capsys):
    save_checkpoint(tmp_path / "model.pt", DecisionModel())
    (tmp_path / "nothing").mkdir()
    code = evaluate_main(["--checkpoint", str(tmp_path / "model.pt"), "--pairs", str(tmp_path / "nothing"),
                          "--out", str(tmp_path / "report")])
    assert code == 2 and "not a shared-samples folder" in capsys.readouterr().err


def test_dataset_report_gives_the_one_threshold_at_one_percent_false_accepts():
    from dpcr_ros.evaluate.merged_clouds import dataset_report

    labels = np.array([1] * 20 + [0] * 200)
    scores = np.concatenate([np.linspace(0.7, 1.0, 20), np.linspace(0.0, 0.8, 200)])
    figures = dataset_report(scores, labels)["accepted_at_1pct_false_accepts"]
    # at most 2 of the 200 wrong ones may score >= the threshold: those above ~0.792
    assert 0.78 < figures["threshold"] <= 0.8
    assert figures["correct_accepted"] == pytest.approx(np.mean(np.linspace(0.7, 1.0, 20) >= figures["threshold"]))


def test_dataset_report_tabulates_what_each_accept_threshold_lets_through():
    from dpcr_ros.evaluate.report import dataset_markdown
    from dpcr_ros.evaluate.merged_clouds import dataset_report

    labels = np.array([1] * 4 + [0] * 10)
    scores = np.array([0.99, 0.96, 0.85, 0.4] + [0.97] + [0.1] * 9)
    report = dataset_report(scores, labels)
    rows = {row["threshold"]: row for row in report["accepted_at_thresholds"]}
    assert rows[0.5]["correct_accepted"] == 0.75 and rows[0.5]["wrong_accepted"] == pytest.approx(0.1)
    assert rows[0.95]["correct_accepted"] == 0.5 and rows[0.95]["wrong_accepted"] == pytest.approx(0.1)
    assert rows[0.98]["correct_accepted"] == 0.25 and rows[0.98]["wrong_accepted"] == 0.0
    assert "| 0.9 | 50.0 % | 10.0 % |" in dataset_markdown(report, "toy")


def test_dataset_report_breaks_results_down_by_kind_and_pair_overlap():
    from dpcr_ros.evaluate.report import dataset_markdown
    from dpcr_ros.evaluate.merged_clouds import dataset_report

    # correct clouds of a 3DMatch-like pair (two right), of a 3DLoMatch-like pair (one of two right); two wrong
    # large-overlap / large-error clouds of a false loop closure, one scored high enough to be accepted
    labels = np.array([1, 1, 1, 1, 0, 0])
    kinds = np.array([0, 0, 0, 0, 1, 1], np.uint8)
    overlaps = np.array([0.6, 0.5, 0.2, 0.15, 0.0, 0.0], np.float32)
    scores = np.array([0.97, 0.7, 0.96, 0.3, 0.99, 0.1])  # accepted: 0.96 and above (the model's own 0.958)
    rows = dataset_report(scores, labels, kinds, overlaps, accept_threshold=0.958)["by_kind"]
    table = {(row["kind"], row["pair_overlap"]): row for row in rows}
    assert set(table) == {("correct", ">= 0.3"), ("correct", "0.1 - 0.3"), ("wrong_large_overlap_large_error", "< 0.1")}
    assert table["correct", ">= 0.3"]["judged_right"] == 1.0 and table["correct", ">= 0.3"]["accepted"] == 0.5
    assert table["correct", "0.1 - 0.3"]["judged_right"] == 0.5
    false_loop = table["wrong_large_overlap_large_error", "< 0.1"]
    assert false_loop["samples"] == 2 and false_loop["judged_right"] == 0.5 and false_loop["accepted"] == 0.5
    markdown = dataset_markdown(dataset_report(scores, labels, kinds, overlaps, accept_threshold=0.958), "toy")
    assert "| correct | 0.1 - 0.3 | 2 | 50.0 % | 50.0 % |" in markdown


def test_evaluate_pairs_with_refine_reports_the_refined_row_beside_the_unrefined(scene, tmp_path):
    network = KPCNNConfig(first_cell_m=0.15, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "model.pt", DecisionModel(DecisionModelConfig(network=network)))
    out = tmp_path / "report"
    assert evaluate_main(["--checkpoint", str(tmp_path / "model.pt"), "--pairs", str(scene), "--out", str(out),
                          "--threads", "1", "--max-kept", "5", "--refine"]) == 0
    registration = json.loads((out / "report.json").read_text())["registration"]
    unrefined, refined = registration["scorers"]["decision_kpcnn"], registration["scorers"]["decision_kpcnn + refinement"]
    for figures in (unrefined, refined):
        assert 0.0 <= figures["rr"] <= 1.0 and "wrong_selections_accepted" in figures
    counts = registration["refinement"]
    assert 0 <= counts["published"] <= 1 and counts["wrong_to_correct"] + counts["correct_to_wrong"] <= 1
    assert refined["scoring_s_per_pair"] > unrefined["scoring_s_per_pair"]  # the refinement's time is counted
    text = (out / "report.md").read_text()
    assert "| decision_kpcnn + refinement |" in text and "Refinement (coarse-to-fine ICP" in text


def test_evaluate_outdoor_reports_the_slam_stacks_gates_beside_the_model(tmp_path):
    """--preset outdoor: the outdoor front end, KITTI's criterion, and LIO-SAM's / KISS-SLAM's own checks as rows;
    a false loop (a look-alike street 300 m away) counts against whatever accepts it."""
    config = simulator.FragmentConfig(lidar=simulator.SpinningLidar(beams=32, azimuth_steps=900))
    out = tmp_path / "lidar"
    simulate.write_scene(out, 0, "outdoor", 2, seed=5, config=config, self_similar_loops=1)
    network = KPCNNConfig(first_cell_m=1.0, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "model.pt", DecisionModel(DecisionModelConfig(network=network)))
    pairs = load_pair_list(out / "scene_0000")
    assert sorted(pair.false_loop for pair in pairs) == [False, True]
    report = tmp_path / "report"
    code = evaluate_main(["--checkpoint", str(tmp_path / "model.pt"), "--pairs", str(out / "scene_0000"),
                          "--out", str(report), "--threads", "1", "--max-kept", "5", "--preset", "outdoor"])
    assert code == 0
    registration = json.loads((report / "report.json").read_text())["registration"]
    assert registration["criterion"] == "RE < 5 deg, TE < 60 cm"
    assert set(registration["scorers"]) == {"decision_kpcnn", "inlier_count", "lio_sam_fitness", "kiss_slam_overlap",
                                            "lio_sam_fitness gate", "kiss_slam_overlap gate"}
    for name in ("lio_sam_fitness gate", "kiss_slam_overlap gate"):
        gate = registration["scorers"][name]
        assert gate["false_loops_accepted"] in (0, 1) and gate["pairs_for_accepts"] == 2
        assert np.isnan(gate["accept_threshold"])  # the stack's own rule, not a threshold on a probability
    assert "its own rule" in (report / "report.md").read_text()
