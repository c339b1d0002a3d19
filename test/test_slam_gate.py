"""KISS-SLAM with dpcr_ros as its loop-closure gate, on a short simulated drive (the pip extra "slam")."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from dpcr_ros.data.simulator.drives import town_drive
from dpcr_ros.integrations.kiss_slam import DecisionGate, StockGate, kiss_slam_config
from dpcr_ros.integrations.slam_evaluation import planted_closures, run_drive


@pytest.fixture(scope="module")
def drive():
    # a small block (50 m x 30 m streets, VLP-16): about 480 scans, a minute of KISS-SLAM per gate. Over seeds 0-5
    # of this block the gate scored the planted twin 0.04-0.44 and the same-way revisit 0.69-0.90; seed 4 is a
    # middle one (twin 0.33, same-way revisit 0.82, other-way revisit 0.71; the gate accepts from 0.64)
    return town_drive(seed=4, width_m=50.0, depth_m=30.0, lidar="vlp16")


@pytest.fixture(scope="module")
def scans(drive):
    return [drive.scan(k) for k in range(len(drive))]


@pytest.fixture(scope="module")
def config():
    # local maps of 40 m, and checks from 3 BEV inliers (KISS-SLAM's default: 5): a short drive gets closures that
    # the gate must decide (with MapClosures 2.2.0, two proposals of 3 inliers, one at a revisited place)
    config = kiss_slam_config("outdoor", local_map_m=40.0)
    config.loop_closer.detector.inliers_threshold = 3
    return config


@pytest.fixture(scope="module")
def decision_gate():
    return DecisionGate.shipped("outdoor")


def test_kiss_slam_runs_with_the_stock_and_the_decision_gate_and_gives_finite_errors(drive, scans, config,
                                                                                      decision_gate):
    for gate in (StockGate(config), decision_gate):
        run = run_drive(drive, gate, config, scans)
        figures = run.figures(drive.poses)
        assert len(run.poses) == len(drive)
        assert np.isfinite(figures["ate_m"]) and np.isfinite(figures["rpe_m"])
        assert figures["ate_m"] < 0.02 * drive.length_m  # odometry tracks the drive (no lost track)
        assert figures["checked"] >= 1  # the detector proposed closures that the gate had to decide
        assert all(np.isfinite(p["seconds"]) for p in run.proposals)


def test_the_decision_gate_rejects_the_planted_twin_street_closure_and_accepts_the_real_revisits(drive, scans,
                                                                                                 decision_gate):
    planted = planted_closures(drive, scans)
    false = [p for p in planted if not p.right]
    right = [p for p in planted if p.right]
    assert len(false) == 1 and len(right) == 2  # the twin; the same-way and the other-way revisit
    false_check = decision_gate.check(false[0].reference, false[0].query, false[0].transform,
                                      false[0].query_trajectory)
    assert not false_check.accepted, f"twin street accepted with confidence {false_check.score:.3f}"
    for closure in right:
        check = decision_gate.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
        assert check.accepted, f"{closure.name} refused (confidence {check.score:.3f})"
        assert check.score > false_check.score
