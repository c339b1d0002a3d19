"""The LiDAR SLAM stacks' loop checks (scorers.stack_gates: LioSamFitnessScorer, KissSlamOverlapScorer) on simulated scans."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data import simulator
from dpcr_ros.scorers.stack_gates import KissSlamOverlapScorer, LioSamFitnessScorer

_LIDAR = simulator.LIDAR_MODELS["hdl64"]  # KITTI's: sparser scans fail LIO-SAM's 0.3 m^2 even 1 m apart


@pytest.fixture(scope="module")
def revisit():
    """A true revisit (1 m on along the road: single scans; the stacks check local maps, see the model card) and a false loop (the same street's twin, 300 m away)."""
    scene = simulator.make_outdoor_scene(11, style="street")
    config = simulator.FragmentConfig(lidar=_LIDAR)
    rng = np.random.default_rng(0)
    target = simulator.scan_fragment(scene, 0.4, rng, config)
    source = simulator.scan_fragment(scene, 0.4 + 1.0 / scene.params["length_m"], rng, config)
    false_loop = simulator.make_self_similar_pair(scene, "other_street", rng, config)
    voxelise = lambda points: voxel_downsample(points, 0.3)  # noqa: E731
    return {"true": (voxelise(source.points), voxelise(target.points), simulator.relative_transform(source, target)),
            "false": (voxelise(false_loop.source.points), voxelise(false_loop.target.points),
                      false_loop.look_alike_transform)}


def test_lio_sam_fitness_is_pcl_mean_squared_distance_after_icp(revisit):
    source, target, truth = revisit["true"]
    gate = LioSamFitnessScorer()
    pair = gate.for_pair(source, target)
    refined = pair.refined(truth)
    distances, _ = cKDTree(target).query(source @ refined[:3, :3].T + refined[:3, 3])
    score = pair.score(truth[None])[0]
    assert score == pytest.approx(-np.mean(distances ** 2))
    apart = truth.copy()
    apart[:3, 3] += [0.0, 200.0, 0.0]  # beyond ICP's 30 m reach
    assert pair.score(apart[None])[0] < 100 * score  # mean squared distance of ~200 m vs under a metre
    # the gate: fitness score <= historyKeyframeFitnessScore (0.3 m^2). Scan to scan, a simulated 64-beam revisit
    # 1 m on already scores ~0.4 (LIO-SAM checks a scan against a local map of 50 keyframes, far denser)
    assert gate.accept_threshold == -0.3
    assert gate.accepts(-0.29) and not gate.accepts(-0.31) and not gate.accepts(float("nan"))


def test_kiss_slam_overlap_of_a_true_revisit_and_of_clouds_apart(revisit):
    source, target, truth = revisit["true"]
    gate = KissSlamOverlapScorer()
    pair = gate.for_pair(source, target)
    true_overlap = pair.score(truth[None])[0]
    assert gate.accepts(true_overlap) and 0.4 < true_overlap <= 1.0
    apart = truth.copy()
    apart[:3, 3] += [0.0, 200.0, 0.0]  # far beyond ICP's reach: nothing in common
    assert pair.overlap(apart) == 0.0 and not gate.accepts(pair.score(apart[None])[0])
    same = gate.for_pair(target, target)
    assert same.overlap(np.eye(4)) == pytest.approx(1.0)


def test_the_gates_score_a_look_alike_street_below_the_true_revisit_and_refuse_it(revisit):
    """What the stacks' own rules do with a false loop placed where it looks right (the twin street 300 m away):
    each scores it below the true revisit, and neither accepts it (single scans: LIO-SAM's 0.3 m^2 refuses the
    true revisit too, see test_lio_sam_fitness_is_pcl_mean_squared_distance_after_icp)."""
    for gate in (LioSamFitnessScorer(), KissSlamOverlapScorer()):
        true_score = gate.for_pair(*revisit["true"][:2]).score(revisit["true"][2][None])[0]
        source, target, look_alike = revisit["false"]
        pair = gate.for_pair(source, target)
        score = pair.score(look_alike[None])[0]
        assert score < true_score and not gate.accepts(score), type(gate).__name__
        assert np.isfinite(pair.refined(look_alike)).all()
