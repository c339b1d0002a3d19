"""The bundled LiDAR loop-closure sample (dpcr_ros/samples/sample_outdoor) played by ``demo --outdoor`` through a
live verifier_node with the outdoor preset, judged by KITTI's criterion (5 deg / 60 cm)."""

from __future__ import annotations

import os
import random

if "ROS_DOMAIN_ID" not in os.environ:
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import argparse  # noqa: E402
import json  # noqa: E402

import pytest  # noqa: E402

from dpcr_ros.ros import bag_tools, demo  # noqa: E402

OUTDOOR_BAG = demo.default_sample_bag("outdoor")
KITTI = "RE < 5 deg, TE < 60 cm"
PAIRS = ["loop_same_direction", "loop_other_direction", "plane_cut", "false_loop_twin_street"]


@pytest.fixture(scope="module")
def shipped_play(tmp_path_factory):
    """One replay of the outdoor sample through the node with the shipped outdoor model, shared by the tests below
    (each replay starts a node and warms a model up: ~30 s)."""
    import contextlib
    import io

    rows_file = tmp_path_factory.mktemp("outdoor_demo") / "rows.json"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = demo.main(["--outdoor", "--rate", "0", "--timeout", "300", "--json", str(rows_file)])
    return code, json.loads(rows_file.read_text()) if rows_file.is_file() else [], printed.getvalue()


def test_outdoor_sample_is_bundled_with_four_lidar_loop_candidates_under_the_outdoor_preset():
    assert OUTDOOR_BAG is not None and OUTDOOR_BAG.name == "sample_outdoor"
    info = bag_tools.read_info(OUTDOOR_BAG)
    assert info["preset"] == "outdoor" and info["voxel_m"] == pytest.approx(0.30)
    assert info["criterion"] == {"max_re_deg": 5.0, "max_te_m": 0.60}
    assert [pair["name"] for pair in info["pairs"]] == PAIRS
    overlaps = {pair["name"]: pair["overlap"] for pair in info["pairs"]}
    assert overlaps["loop_same_direction"] > 0.5 and overlaps["loop_other_direction"] > 0.25
    assert 0.10 <= overlaps["plane_cut"] <= 0.30 and overlaps["false_loop_twin_street"] == 0.0
    assert all(1 <= pair["hypotheses"] <= 100 for pair in info["pairs"])
    assert all(pair[f"{side}_viewpoint"]["model"] == "spherical" for pair in info["pairs"]
               for side in ("source", "target"))
    assert sum(f.stat().st_size for f in OUTDOOR_BAG.iterdir()) < 6 * 2**20


def test_plain_demo_still_plays_the_indoor_sample_and_a_bag_brings_its_own_preset():
    assert demo.default_sample_bag().name == "sample_indoor"
    options = argparse.Namespace(scorer="decision", model_path=None, fallback_scorer="", accept_threshold=0.0,
                                 no_svc=False, outdoor=False)
    outdoor = demo._node_parameters(options, bag_tools.read_info(OUTDOOR_BAG), 4)
    indoor = demo._node_parameters(options, bag_tools.read_info(demo.default_sample_bag()), 4)
    assert (outdoor["preset"], outdoor["voxel_size"]) == ("outdoor", pytest.approx(0.30))
    assert outdoor["svc.source.model"] == "spherical" and indoor["preset"] == "indoor"


def test_outdoor_demo_answers_every_pair_and_judges_it_by_the_kitti_criterion(shipped_play):
    code, rows, printed = shipped_play
    assert code == 0, printed
    assert [row["name"] for row in rows] == PAIRS
    assert all(row["re_deg"] is not None and row["decision"] for row in rows), rows
    assert {row["criterion"] for row in rows} == {KITTI}
    assert f"Correct = {KITTI}" in printed and "| pair | overlap | hypotheses (correct) |" in printed
    assert "4 of 4 pairs answered" in printed and "(preset outdoor)" in printed
    # no transform can be right for a false loop: its ground truth is 300 m away
    false_loop = rows[PAIRS.index("false_loop_twin_street")]
    assert not false_loop["correct"] and false_loop["correct_in_list"] == 0


def test_shipped_outdoor_model_accepts_the_true_loops_with_correct_transforms(shipped_play):
    code, rows, printed = shipped_play
    assert code == 0, printed
    for name in ("loop_same_direction", "loop_other_direction"):  # overlap 0.72 and 0.46
        row = rows[PAIRS.index(name)]
        assert row["correct"] and row["accepted"] == "True" and row["decision"] == "true accept", (name, printed)
    # the plane cut (overlap 0.21, under the 25 % the accept goal is set for) is not accepted: outdoor v3's cascade
    # prunes its 4 right hypotheses (their evidence-only score is under the cascade's cut; MODEL_CARD.md), so a wrong
    # one is selected, and refused
    plane_cut = rows[PAIRS.index("plane_cut")]
    assert plane_cut["accepted"] == "False" and plane_cut["decision"] in ("true reject", "false reject"), printed


def test_shipped_outdoor_model_does_not_accept_the_false_loop(shipped_play):
    code, rows, printed = shipped_play
    assert code == 0, printed
    false_loop = rows[PAIRS.index("false_loop_twin_street")]
    assert false_loop["accepted"] == "False" and false_loop["decision"] == "true reject"
