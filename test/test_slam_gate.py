"""KISS-SLAM with dpcr_ros as its loop-closure gate, on a short simulated drive (the pip extra "slam")."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from dpcr_ros.data.simulator.drives import town_drive
from dpcr_ros.geometry import invert_transform
from dpcr_ros.integrations.kiss_slam import DecisionGate, StockGate, kiss_slam_config
from dpcr_ros.integrations.slam_evaluation import run_drive


@pytest.fixture(scope="module")
def drive():
    # a small block (50 m x 30 m streets, VLP-16): about 480 scans, a minute of KISS-SLAM per gate. Over seeds 0-5
    # of this block the shipped model scored the planted twin 0.04-0.44 and the real revisit 0.69-0.90 (accept
    # threshold 0.722: seed 2's revisit, 0.691, is refused); seed 4 is a middle one (0.33 / 0.82)
    return town_drive(seed=4, width_m=50.0, depth_m=30.0, lidar="vlp16")


@pytest.fixture(scope="module")
def scans(drive):
    return [drive.scan(k) for k in range(len(drive))]


@pytest.fixture(scope="module")
def config():
    return kiss_slam_config("outdoor", local_map_m=40.0)  # local maps of 40 m: a short drive gets closures proposed


@pytest.fixture(scope="module")
def decision_gate():
    return DecisionGate.shipped("outdoor")


def _local_map(drive, scans, indices):
    """A KISS-SLAM local map (its own VoxelMap: 0.5 m voxels, with normals) of ground-truth-posed scans, in the
    frame of the first one."""
    from kiss_slam.voxel_map import VoxelMap

    voxels = VoxelMap(0.5)
    first = drive.poses[indices[0]]
    for index in indices:
        voxels.integrate_frame(np.asarray(scans[index], np.float64), invert_transform(first) @ drive.poses[index])
    return voxels.open3d_pcd_with_normals(), first


def _first_pass(indices):
    """The first contiguous run of scan indices."""
    indices = list(indices)
    end = next((k for k in range(1, len(indices)) if indices[k] != indices[k - 1] + 1), len(indices))
    return indices[:end]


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


def test_the_decision_gate_rejects_the_planted_twin_street_closure_and_accepts_the_real_revisit(drive, scans,
                                                                                                decision_gate):
    look_alike = drive.look_alikes[0]
    original = _first_pass(look_alike["original"])
    twin = _first_pass(look_alike["twin"])
    revisit = _first_pass([k for k in look_alike["original"] if k > original[-1]])
    original_map, original_frame = _local_map(drive, scans, original)
    twin_map, twin_frame = _local_map(drive, scans, twin)
    revisit_map, revisit_frame = _local_map(drive, scans, revisit)
    # the planted false closure: the twin street laid onto its original, where it would be if it were the same
    shift = np.eye(4)
    shift[:2, 3] = drive.scene.params["twin_offset_m"]
    planted = invert_transform(original_frame) @ invert_transform(shift) @ twin_frame
    trajectory = [invert_transform(original_frame) @ drive.poses[k] for k in original]
    false_check = decision_gate.check(twin_map, original_map, planted, trajectory)
    true_check = decision_gate.check(revisit_map, original_map, invert_transform(original_frame) @ revisit_frame,
                                     trajectory)
    assert not false_check.accepted, f"twin street accepted with confidence {false_check.score:.3f}"
    assert true_check.accepted, f"the real revisit refused (confidence {true_check.score:.3f})"
    assert true_check.score > false_check.score
