"""KISS-SLAM with dpcr_ros as its loop-closure gate, on a short simulated drive (the pip extra "slam")."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from dpcr_ros.data.simulator.drives import town_drive
from dpcr_ros.errors import DpcrError
from dpcr_ros.integrations.kiss_slam import (DecisionGate, DriftGuard, GatedKissSLAM, NoClosureGate, StockGate,
                                            kiss_slam_config, local_map_threshold)
from dpcr_ros.integrations.slam_evaluation import look_alike_scans, planted_closures, run_drive

# the drives: a small block (50 m x 30 m streets, VLP-16; about 480 scans, a minute of KISS-SLAM per gate) of the
# first seeds, none of them chosen by its result (the gate's thresholds were fitted on other drives: seeds 10-16
# of the full-size town, benchmarks/slam_gate_calibration.py)
SEEDS = (0, 1, 2)


def small_block(seed: int):
    return town_drive(seed=seed, width_m=50.0, depth_m=30.0, lidar="vlp16")


@pytest.fixture(scope="module")
def drive():
    return small_block(SEEDS[0])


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
    return DecisionGate.shipped()  # the gate's own model, trained on local maps


def test_kiss_slam_runs_with_the_stock_and_the_guarded_decision_gate_and_gives_finite_errors(drive, scans, config,
                                                                                              decision_gate):
    for gate, guard in ((StockGate(config), None), (decision_gate, DriftGuard())):
        run = run_drive(drive, gate, config, scans, guard=guard)
        figures = run.figures(drive.poses)
        assert len(run.poses) == len(drive)
        assert np.isfinite(figures["ate_m"]) and np.isfinite(figures["rpe_m"])
        assert figures["ate_m"] < 0.02 * drive.length_m  # odometry tracks the drive (no lost track)
        assert figures["checked"] >= 1  # the detector proposed closures that the gate had to decide
        assert all(np.isfinite(p["seconds"]) for p in run.proposals)
        # every checked proposal carries the correction it asks of the graph; a right one's is drift, inside the
        # default guard's budget (fitted on other drives); with the guard, an accept is within it
        for proposal in (p for p in run.proposals if p["checked"]):
            drift = proposal["details"]["drift"]
            assert np.isfinite(drift["correction_m"]) and drift["path_m"] >= 0
            if proposal["correct"]:
                assert drift["within"], drift
            if guard is not None and proposal["accepted"]:
                assert drift["within"]
        assert run.gate == ("stock" if guard is None else "dpcr+guard")


def test_the_decision_gate_refuses_every_planted_twin_street_and_accepts_most_real_revisits(decision_gate):
    # on each drive: its twin street laid onto every pass through the original (false: 60 m off) and the two later
    # passes laid onto the first (right); each judged by the transform the gate returns
    false_scores, right_scores, right_accepted = [], [], 0
    for seed in SEEDS:
        drive = small_block(seed)
        planted = planted_closures(drive, look_alike_scans(drive), twin_onto_every_pass=True)
        assert [p.right for p in planted] == [False, False, False, True, True]
        for closure in planted:
            check = decision_gate.check(closure.reference, closure.query, closure.transform,
                                        closure.query_trajectory)
            judged = closure.judge(check.transform)
            if closure.right:
                right_scores.append(check.score)
                right_accepted += bool(check.accepted and judged["correct"])
            else:
                assert not judged["correct"]  # no ICP makes a twin 60 m away right
                assert not check.accepted, f"seed {seed}: {closure.name} accepted ({check.score:.3f})"
                false_scores.append(check.score)
    # at its threshold the gate accepts 78 of the 81 right town closures of the calibration drives (the model card)
    assert right_accepted >= 3, f"{right_accepted} of 6 revisits accepted (scores {np.round(right_scores, 3)})"
    assert np.median(right_scores) > max(false_scores)


def test_the_gate_takes_the_checkpoints_local_map_threshold_for_the_drive_kind(decision_gate):
    from types import SimpleNamespace

    from dpcr_ros.checkpoint import default_model_path, read_checkpoint

    stored = read_checkpoint(default_model_path("local_map"))["local_map_accept_threshold"]
    assert set(stored) == {"outdoor"}  # the street model was calibrated on street drives only
    # thresholds are in the gate's units (its kind's calibration of the model's margin, where it has one)
    assert decision_gate.confidence(decision_gate.verifier.config.accept_threshold) == pytest.approx(stored["outdoor"])
    assert 0.3 <= stored["outdoor"] <= 0.9  # a confidence that reads as a probability (issue 29)
    # a kind the checkpoint has no threshold for is refused by name, not given the street one
    with pytest.raises(DpcrError, match="no local-map threshold for 'indoor'"):
        DecisionGate.from_scorer(decision_gate.verifier.scorer, "indoor")
    # corridor maps get the indoor gate model (kiss_slam.GATE_MODELS), at its own checkpoint's indoor threshold
    indoor_stored = read_checkpoint(default_model_path("local_map_indoor"))["local_map_accept_threshold"]
    corridors = DecisionGate.shipped(drive_kind="indoor")
    assert corridors.confidence(corridors.verifier.config.accept_threshold) == pytest.approx(indoor_stored["indoor"])
    assert corridors.verifier.scorer is not decision_gate.verifier.scorer
    with pytest.raises(DpcrError, match="unknown drive kind 'parking'"):
        DecisionGate.shipped(drive_kind="parking")
    # the outdoor preset's model (single scans) stores no local-map threshold: a gate on it takes its own accept
    # threshold
    outdoor_model = read_checkpoint(default_model_path("outdoor"))
    assert "local_map_accept_threshold" not in outdoor_model
    assert local_map_threshold(SimpleNamespace(metadata=outdoor_model), "indoor") is None
    with pytest.raises(DpcrError, match="no local-map threshold for 'parking'"):
        local_map_threshold(decision_gate.verifier.scorer, "parking")
    # an older checkpoint's single threshold serves every kind; none at all leaves the single-scan one
    assert local_map_threshold(SimpleNamespace(metadata={"local_map_accept_threshold": 0.64}), "indoor") == 0.64
    assert local_map_threshold(SimpleNamespace(metadata={}), "outdoor") is None
    # behind the drift guard, a kind's guarded threshold where the checkpoint has one, else the unguarded one
    both = SimpleNamespace(metadata={"local_map_accept_threshold": {"outdoor": 0.7, "indoor": 0.4},
                                     "local_map_accept_threshold_guarded": {"outdoor": 0.5}})
    assert local_map_threshold(both, "outdoor", guarded=True) == 0.5
    assert local_map_threshold(both, "outdoor") == 0.7
    assert local_map_threshold(both, "indoor", guarded=True) == 0.4


def test_local_map_pairs_are_the_gates_clouds_with_their_ground_truth(tmp_path):
    from dpcr_ros.data import pairs as load_pairs
    from dpcr_ros.integrations.local_maps import local_map_pairs
    from dpcr_ros.data.sources.shared import write_pair_folder
    from dpcr_ros.geometry import transform_errors

    drive = small_block(SEEDS[0])
    rows = local_map_pairs(drive, look_alike_scans(drive), voxel_m=0.5)
    assert [entry["false_loop"] for entry, *_ in rows] == [True, True, True, False, False]
    for entry, source, target, _, _ in rows:
        overlap = next(iter(entry["overlap_gt"].values()))
        truth, proposed = np.asarray(entry["T_src_to_tgt"]), np.asarray(entry["proposed_transform"])
        _, te = transform_errors(proposed, truth)
        if entry["false_loop"]:  # the twin lies a street away: little overlap at the truth, 60 m off as proposed
            assert overlap < 0.15 and te > 50.0
        else:  # a revisit: proposed at its ground truth, and the maps overlap there
            assert overlap > 0.3 and te < 1e-6
    pairs = load_pairs(write_pair_folder(tmp_path / "pairs", {"test": True}, rows).parent)
    assert len(pairs) == 5


def test_kiss_slams_own_local_maps_give_right_pairs_at_their_truth_and_look_alikes_far_off(drive, scans):
    from dpcr_ros.integrations.local_maps import slam_pairs
    from dpcr_ros.data.overlap import overlap_ratio
    from dpcr_ros.geometry import transform_errors

    rows = slam_pairs(drive, "outdoor", scans, local_map_m=40.0)
    kinds = [entry["name"].rsplit("_", 1)[1] for entry, *_ in rows]
    # (the small block's 40 m maps of its twin street also hold streets the original's maps see: no twin pair)
    assert "proposed" in kinds and "revisit" in kinds
    for entry, source, target, _, _ in rows:
        truth, proposed = np.asarray(entry["T_src_to_tgt"]), np.asarray(entry["proposed_transform"])
        overlap = overlap_ratio(source, target, truth, 0.45)
        if entry["false_loop"]:  # the twin street laid onto its original: little overlap where it really is
            assert overlap < 0.05
            assert transform_errors(proposed, truth)[1] > 50.0
            continue
        # the truth where the maps meet aligns KISS-SLAM's drifted maps: a metre off along x, they meet less
        moved = truth.copy()
        moved[0, 3] += 1.0
        assert overlap > 0.2 and overlap > overlap_ratio(source, target, moved, 0.45)


def test_a_real_sequences_revisits_are_right_local_map_pairs_of_its_training_scans(real_pool):
    from dpcr_ros.integrations.local_maps import pool_pairs
    from dpcr_ros.data.sources.real_pool import load_sequence

    root = real_pool
    training = len(load_sequence(root, "balm_realworld", split="train"))
    assert training < len(load_sequence(root, "balm_realworld"))  # its calibration scans are left out
    rows = pool_pairs(root, "balm_realworld", stretches=(10,))
    assert len(rows) >= 3
    for entry, source, target, _, _ in rows:
        assert not entry["false_loop"]
        # the pseudo ground truth puts the two stretches onto each other: most of the reference map meets the query
        assert next(iter(entry["overlap_gt"].values())) > 0.5
        np.testing.assert_allclose(entry["proposed_transform"], entry["T_src_to_tgt"], atol=1e-9)
        last_scan = int(entry["name"].rsplit("-", 1)[1])
        assert last_scan < training
        assert len(source) > 1000 and len(target) > 1000


def test_an_accepted_closure_enters_the_graph_weighted_by_confidence_or_as_kiss_slam_weighs_its_own(decision_gate):
    drive = small_block(SEEDS[0])
    revisit = [p for p in planted_closures(drive, look_alike_scans(drive)) if p.right][0]
    for weight in ("confidence", "kiss_slam"):
        gate = DecisionGate.from_scorer(decision_gate.verifier.scorer, "outdoor", weight=weight)
        check = gate.check(revisit.reference, revisit.query, revisit.transform, revisit.query_trajectory)
        assert 0.0 < check.score <= 1.0  # a right revisit: the model is not sure it is wrong
        expected = check.score if weight == "confidence" else 1.0
        np.testing.assert_allclose(check.information, expected * np.eye(6))
    with pytest.raises(DpcrError, match="unknown closure weight"):
        DecisionGate.from_scorer(decision_gate.verifier.scorer, "outdoor", weight="huge")


def _straight_graph(maps: int = 5, length_m: float = 100.0) -> GatedKissSLAM:
    """A KISS-SLAM whose graph holds ``maps`` local maps of a straight drive along x, each ``length_m`` long."""
    from kiss_slam.local_map_graph import LocalMap

    from dpcr_ros.geometry import make_transform

    slam = GatedKissSLAM(kiss_slam_config("outdoor"), NoClosureGate())
    for k in range(maps):
        node = LocalMap(k, make_transform(np.eye(3), [k * length_m, 0.0, 0.0]))
        node.local_trajectory = [make_transform(np.eye(3), [x, 0.0, 0.0]) for x in np.linspace(0.0, length_m, 11)]
        slam.local_map_graph.graph[k] = node
    return slam


def test_the_drift_guard_measures_the_correction_over_the_graph_path_and_refuses_what_drift_cannot_explain():
    from dpcr_ros.geometry import invert_transform, make_transform, perturb_transform

    slam = _straight_graph()
    assert slam.graph_path_m(0, 4) == pytest.approx(400.0)
    slam.closures.append((1, 3))  # an accepted closure: drift starts again from there
    assert slam.graph_path_m(0, 4) == pytest.approx(200.0)
    assert slam.graph_path_m(4, 0) == pytest.approx(200.0)
    guard = DriftGuard()
    graph = slam.local_map_graph
    predicted = invert_transform(graph[4].keypose) @ graph[0].keypose
    rng = np.random.default_rng(0)
    # a right closure: the graph's pose corrected by a drift-sized error
    judged = guard.judge(slam, 0, 4, perturb_transform(predicted, 1.0, 2.0, rng))
    assert judged["path_m"] == pytest.approx(200.0)
    assert judged["correction_m"] == pytest.approx(2.0, abs=1e-6) and judged["within"]
    # a look-alike 40 m away: more than 200 m of odometry can drift
    far = make_transform(np.eye(3), [40.0, 0.0, 0.0]) @ predicted
    judged = guard.judge(slam, 0, 4, far)
    assert judged["correction_m"] == pytest.approx(40.0) and not judged["within"]
    assert judged["budget_m"] == pytest.approx(guard.translation_m + guard.translation_per_m * 200.0)
    # 40 m off after 1.9 km with no closure is within the budget: the guard bounds drift, it does not see places
    long = _straight_graph(maps=20)
    far = make_transform(np.eye(3), [40.0, 0.0, 0.0]) @ invert_transform(long.local_map_graph[19].keypose)
    judged = guard.judge(long, 0, 19, far)
    assert judged["correction_m"] == pytest.approx(40.0) and judged["within"] == (40.0 <= guard.budget(1900.0)[0])


def test_a_kinds_local_map_calibration_maps_the_models_margin_and_keeps_the_gates_decisions(decision_gate):
    import copy

    from dpcr_ros.calibration import PlattCalibration

    scorer = copy.copy(decision_gate.verifier.scorer)
    calibration = PlattCalibration(slope=0.5, intercept=1.0)
    scorer.metadata = {**scorer.metadata, "local_map_calibration": {"outdoor": calibration.to_dict()},
                       "local_map_accept_threshold": {"outdoor": 0.6, "indoor": 0.3}}
    outdoor = DecisionGate.from_scorer(scorer, "outdoor")
    indoor = DecisionGate.from_scorer(scorer, "indoor")
    assert outdoor.calibration == calibration and indoor.calibration is None  # a kind without one: the score
    model = scorer.model.calibration
    # the verifier accepts in the model's units at the score whose gate confidence is the stored threshold
    accept = outdoor.verifier.config.accept_threshold
    assert outdoor.confidence(accept) == pytest.approx(0.6)
    assert accept == pytest.approx(model.scores(calibration.margins(0.6)))
    assert indoor.verifier.config.accept_threshold == pytest.approx(0.3)
    scores = np.linspace(0.01, 0.99, 25)
    confidences = np.array([outdoor.confidence(s) for s in scores])
    assert np.all(np.diff(confidences) > 0)  # monotone: the same order, the same decisions at the mapped threshold
    np.testing.assert_allclose([outdoor.model_score(c) for c in confidences], scores, rtol=1e-9)
    assert ((confidences >= 0.6) == (scores >= accept)).all()
    # a gate at its threshold behind the guard is refused a KISS-SLAM without one
    guarded = DecisionGate.from_scorer(scorer, "outdoor", guarded=True)
    with pytest.raises(DpcrError, match="give GatedKissSLAM a guard"):
        GatedKissSLAM(kiss_slam_config("outdoor"), guarded)
    assert GatedKissSLAM(kiss_slam_config("outdoor"), guarded, DriftGuard()).guard == DriftGuard()


def test_the_consensus_gate_adds_only_stock_closures_with_stocks_transform_and_vetoes_the_twins_stock_takes(
        decision_gate, config):
    from dpcr_ros.checkpoint import default_model_path, read_checkpoint
    from dpcr_ros.integrations.kiss_slam import ConsensusGate

    stock = StockGate(config)
    consensus = ConsensusGate(stock, decision_gate)
    # the street model stores its veto (fitted on other drives' look-alikes that KISS-SLAM's check accepted)
    stored = read_checkpoint(default_model_path("local_map"))["local_map_veto_threshold"]["outdoor"]
    assert consensus.veto_below == pytest.approx(stored)
    # a kind without one vetoes under the gate's accept threshold
    bare = DecisionGate(decision_gate.verifier.scorer, accept_threshold=0.3)
    assert ConsensusGate(stock, bare).veto_below == pytest.approx(0.3)
    twins_stock_took = 0
    for seed in SEEDS:
        drive = small_block(seed)
        for closure in planted_closures(drive, look_alike_scans(drive), twin_onto_every_pass=True):
            own = stock.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
            check = consensus.check(closure.reference, closure.query, closure.transform, closure.query_trajectory)
            if not own.accepted:  # what KISS-SLAM refuses is refused, unscored
                assert not check.accepted and check.details == {"stock": False, "handed": "stock"}
                continue
            np.testing.assert_array_equal(check.transform, own.transform)  # the stock system's transform
            if closure.right:
                assert check.accepted, f"seed {seed}: {closure.name} vetoed ({check.score:.3f})"
            else:
                twins_stock_took += 1
                assert not check.accepted, f"seed {seed}: {closure.name} not vetoed ({check.score:.3f})"
    assert twins_stock_took >= 3  # KISS-SLAM's overlap test takes twin streets laid onto the original
    with pytest.raises(DpcrError, match="unknown handoff"):
        ConsensusGate(stock, decision_gate, handoff="verdict")
