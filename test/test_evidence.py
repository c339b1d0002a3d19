"""The front end's evidence inside the model: what the scalars and marks say on data, the matches stored in the
dataset, scoring given matches or finding its own, the evidence-only model, widening a start to take the evidence,
and the rigid inputs that keep a score from jumping under tiny pose changes."""

import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

from dpcr_ros.clouds import merge_clouds, voxel_downsample
from dpcr_ros.data import builder, shards, simulator
from dpcr_ros.data.registration import PairList
from dpcr_ros.errors import DatasetError
from dpcr_ros.evidence import EVIDENCE_NAMES, Evidence, residuals_of
from dpcr_ros.features import FeatureConfig, find_correspondences
from dpcr_ros.fit_features import FitFeatures
from dpcr_ros.geometry import perturb_transform, transform_points
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, collate
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.point_budget import PointBudget
from dpcr_ros.scoring import DecisionScorer
from dpcr_ros.checkpoint import read_checkpoint
from dpcr_ros.train import run

from test_train import TINY_MODEL, tiny_config

torch.set_num_threads(1)

EVIDENCE = Evidence(inlier_m=0.10, voxel_m=0.05, max_matches=8000)
TINY = KPCNNConfig(first_cell_m=0.1, widths=(8, 16, 32), head_width=16, neighbour_caps=(24, 24, 24))


@pytest.fixture(scope="module")
def pair():
    """A simulated RGB-D pair of 60 % overlap at 5 cm, its FPFH matches and its ground truth."""
    small = simulator.FragmentConfig(frames=4, camera=simulator.PinholeCamera(stride=8, max_range_m=2.6),
                                     resolution_m=0.025)
    found = simulator.make_sample_pairs(seed=3, overlaps=(0.6,), config=small)[0]
    source, target = voxel_downsample(found.source, 0.05), voxel_downsample(found.target, 0.05)
    matches = find_correspondences(source, target, FeatureConfig.indoor())
    return source, target, matches, np.asarray(found.transform_gt)


def model_with(evidence=EVIDENCE, geometry=True, rigid=False, budget=PointBudget()) -> DecisionModel:
    torch.manual_seed(0)
    config = DecisionModelConfig.with_fit(TINY, 1.0, budget, FitFeatures(0.075, 0.6), evidence, geometry, rigid)
    return DecisionModel(config).eval()


def test_the_right_pose_has_more_and_tighter_inliers_than_a_near_miss_and_a_wrong_pose(pair):
    source, target, matches, truth = pair
    rng = np.random.default_rng(1)
    poses = np.stack([truth, perturb_transform(truth, 20.0, 0.3, rng), perturb_transform(truth, 90.0, 1.0, rng)])
    residuals = residuals_of(poses, matches.source_points, matches.target_points)
    scalars = EVIDENCE.scalars(residuals, matches.target_points)
    inliers, quarter, ratio, cells = (scalars[:, EVIDENCE_NAMES.index(name)]
                                      for name in ("inliers", "inliers_quarter", "inlier_ratio", "inlier_cells"))
    assert inliers[0] > inliers[1] > inliers[2] and quarter[0] > quarter[1] and cells[0] > cells[2]
    assert ratio[0] == pytest.approx((residuals[0] < 0.1).mean())
    # the marks: exactly the endpoints of the inlier matches, on both sides of the merged cloud
    points, _ = merge_clouds(transform_points(truth, source), target)
    indices = np.stack([matches.source_indices, len(source) + matches.target_indices], axis=1)
    scalars_merged, marks = EVIDENCE.of_merged(points, indices)
    assert np.allclose(scalars_merged, scalars[0], atol=1e-4)
    inlier = residuals[0] < 0.1
    assert set(np.flatnonzero(marks[:, 0])) == set(indices[inlier].reshape(-1))


def test_shards_keep_each_sample_s_matches_and_refuse_matches_outside_the_cloud(tmp_path):
    points = np.zeros((10, 3), np.float32)
    tags = np.array([1] * 4 + [0] * 6, np.uint8)
    samples = [shards.MergedCloud(points, tags, 1, matches=np.array([[0, 4], [3, 9]])),
               shards.MergedCloud(points[:6], tags[:6], 0, matches=np.array([[1, 5]]))]
    shards.write_shard(tmp_path / "shard_0.npz", samples)
    dataset = shards.MergedCloudDataset(tmp_path)
    assert dataset.has_matches
    assert dataset[0].matches.tolist() == [[0, 4], [3, 9]] and dataset[1].matches.tolist() == [[1, 5]]
    with pytest.raises(DatasetError, match="outside"):
        shards.write_shard(tmp_path / "bad.npz", [shards.MergedCloud(points, tags, 1, matches=np.array([[0, 10]]))])
    old = tmp_path / "old"
    old.mkdir()
    shards.write_shard(old / "shard_0.npz", [shards.MergedCloud(points, tags, 1)])
    assert not shards.MergedCloudDataset(old).has_matches and shards.MergedCloudDataset(old)[0].matches is None


def test_the_builder_stores_the_front_end_s_matches_of_every_merged_cloud(tmp_path):
    small = simulator.FragmentConfig(frames=4, camera=simulator.PinholeCamera(stride=8, max_range_m=2.6),
                                     resolution_m=0.025)
    pairs = PairList(simulator.make_sample_pairs(seed=3, overlaps=(0.6,), config=small))
    builder.build_dataset(pairs, tmp_path, builder.BuilderConfig(max_per_pair=6, seed=5), progress=False)
    dataset = shards.MergedCloudDataset(tmp_path)
    assert dataset.has_matches
    for index in range(len(dataset)):
        sample = dataset[index]
        source_side, target_side = sample.tags[sample.matches[:, 0]], sample.tags[sample.matches[:, 1]]
        assert len(sample.matches) > 100 and source_side.all() and not target_side.any()
        scalars, _ = EVIDENCE.of_merged(sample.points, sample.matches)
        if sample.label == 1:  # a right pose: a fair share of the FPFH matches agree with it
            assert scalars[EVIDENCE_NAMES.index("inlier_ratio")] > 0.05


def test_a_scorer_given_the_pair_s_matches_scores_as_one_that_finds_its_own(pair):
    source, target, matches, truth = pair
    rng = np.random.default_rng(2)
    hypotheses = np.stack([truth, perturb_transform(truth, 10.0, 0.1, rng), perturb_transform(truth, 45.0, 0.8, rng)])
    scorer = DecisionScorer(model_with(), batch_size=2)
    assert scorer.needs_correspondences
    given = scorer.for_pair(source, target, matches).score(hypotheses)
    own = scorer.for_pair(source, target).score(hypotheses)
    assert np.allclose(given, own, atol=1e-6)
    geometry_only = DecisionScorer(model_with(evidence=Evidence()))
    assert not geometry_only.needs_correspondences


def test_scoring_gives_the_network_what_training_prepares_from_the_stored_cloud(pair):
    """The scorer's per-hypothesis inputs (fit features, marks, evidence) are those of the stored merged cloud."""
    source, target, matches, truth = pair
    model = model_with()
    scorer = DecisionScorer(model).for_pair(source, target, matches)
    batch = scorer.prepare_batch(truth[None])
    points, tags = merge_clouds(transform_points(truth, source), target)
    indices = np.stack([matches.source_indices, len(source) + matches.target_indices], axis=1)
    stored = collate([model.config.prepare(points, tags, indices)])
    assert torch.allclose(batch.evidence, stored.evidence, atol=1e-4)
    assert batch.features.shape[1] == stored.features.shape[1] == 5
    assert torch.allclose(batch.features.mean(0), stored.features.mean(0), atol=1e-3)
    assert model.scores(batch).item() == pytest.approx(model.scores(stored).item(), abs=1e-3)


def test_rigid_inputs_keep_the_score_still_under_a_millimetre_of_pose_change(pair):
    """Regridding the moved source makes the same network's score step under a change of the pose far below its
    cells; with the source's grid in its own frame the cells move with it."""
    source, target, matches, truth = pair
    rng = np.random.default_rng(3)
    jittered = np.stack([perturb_transform(truth, 0.02, 0.001, rng) for _ in range(8)])
    spreads = {}
    for rigid in (False, True):
        scores = DecisionScorer(model_with(rigid=rigid)).for_pair(source, target, matches).score(jittered)
        spreads[rigid] = float(np.ptp(scores))
    assert spreads[True] < 1e-3 and spreads[True] < spreads[False]


def test_an_evidence_only_model_learns_from_the_matches_alone(tmp_path, rng):
    data = write_matched_dataset(tmp_path / "data", rng)
    model = json.dumps({**TINY_MODEL, "geometry": False, "evidence": EVIDENCE.to_dict()})
    run(tiny_config(data, tmp_path / "evidence", model=model, epochs=20, batch_size=8, learning_rate=0.01),
        progress=False)
    best = read_checkpoint(tmp_path / "evidence" / "best.pt")
    assert best["config"]["geometry"] is False and best["config"]["evidence"] == EVIDENCE.to_dict()
    assert best["validation_metrics"]["roc_auc"] >= 0.9


def test_a_start_widened_to_take_the_evidence_scores_as_it_did(tmp_path, rng):
    data = write_matched_dataset(tmp_path / "data", rng)
    run(tiny_config(data, tmp_path / "first"), progress=False)
    model = json.dumps({**TINY_MODEL, "evidence": EVIDENCE.to_dict(), "rigid_inputs": False})
    run(tiny_config(data, tmp_path / "tuned", epochs=1, learning_rate=0.0, weight_decay=0.0, model=model,
                    init_from=tmp_path / "first" / "last.pt"), progress=False)
    first, tuned = (read_checkpoint(tmp_path / name / "last.pt") for name in ("first", "tuned"))
    assert tuned["input_features"] == ["one", "tag", "inlier_endpoint"]
    head = tuned["state_dict"]["network.head.0.linear.weight"]
    assert head.shape[1] == first["state_dict"]["network.head.0.linear.weight"].shape[1] + 32
    assert not head[:, -32:].any()  # the evidence enters with zero weight: the first scores are the start's


def test_the_evidence_head_adds_an_evidence_only_models_logits_to_the_networks_and_starts_from_it(tmp_path, rng):
    from dpcr_ros.checkpoint import load_checkpoint
    from dpcr_ros.train import MergedCloudDataset

    data = write_matched_dataset(tmp_path / "data", rng)
    run(tiny_config(data, tmp_path / "geometry"), progress=False)
    evidence_only = json.dumps({**TINY_MODEL, "geometry": False, "evidence": EVIDENCE.to_dict()})
    run(tiny_config(data, tmp_path / "evidence", model=evidence_only, epochs=2, batch_size=8, learning_rate=0.01),
        progress=False)
    both = json.dumps({**TINY_MODEL, "evidence": EVIDENCE.to_dict(), "evidence_head": True})
    run(tiny_config(data, tmp_path / "both", epochs=1, learning_rate=0.0, weight_decay=0.0, model=both,
                    init_from=tmp_path / "geometry" / "last.pt",
                    init_evidence_from=tmp_path / "evidence" / "best.pt"), progress=False)
    tuned = read_checkpoint(tmp_path / "both" / "last.pt")
    assert tuned["config"]["evidence_head"] is True
    assert tuned["training_data"]["train_config"]["init_evidence_from"] == "best.pt"  # named, not a path
    start = read_checkpoint(tmp_path / "evidence" / "best.pt")["state_dict"]
    for key, value in start.items():  # the evidence encoder and its head are the evidence-only model's
        assert torch.equal(tuned["state_dict"][key], value), key
    # on data: the logits are the network's (which sees the evidence only through zero weights so far) plus the
    # evidence-only model's
    model, _ = load_checkpoint(tmp_path / "both" / "last.pt")
    cheap, _ = load_checkpoint(tmp_path / "evidence" / "best.pt")
    samples = MergedCloudDataset(data)
    batch = collate([model.config.prepare(s.points, s.tags, s.matches, s.label)
                     for s in (samples[i] for i in range(len(samples)))])
    with torch.no_grad():
        context = model.evidence(batch.evidence)
        np.testing.assert_allclose(model(batch).numpy(), (model.network(batch, context) + cheap(batch)).numpy(),
                                   atol=1e-5)
    wrong = json.dumps({**TINY_MODEL, "evidence": EVIDENCE.to_dict()})
    with pytest.raises(Exception, match="evidence_head"):
        run(tiny_config(data, tmp_path / "bad", epochs=1, model=wrong, init_from=tmp_path / "geometry" / "last.pt",
                        init_evidence_from=tmp_path / "evidence" / "best.pt"), progress=False)


def write_matched_dataset(root, rng, pairs=12):
    """Tiny merged clouds with matches: a correct cloud's matches agree (residual 1-5 cm), a wrong one's do not."""
    root.mkdir(parents=True, exist_ok=True)
    samples = []
    for pair_id in range(pairs):
        for label in (1, 0):
            count = 60
            source = rng.uniform(0.0, 1.0, size=(count, 3))
            target = source + rng.normal(0.0, 0.02 if label else 0.5, size=source.shape)
            points = np.concatenate([source, target]).astype(np.float32)
            tags = np.concatenate([np.ones(count, np.uint8), np.zeros(count, np.uint8)])
            matches = np.stack([np.arange(count), count + np.arange(count)], axis=1)
            samples.append(shards.MergedCloud(points, tags, label, kind=0 if label else 1, pair_id=pair_id,
                                              matches=matches))
    shards.write_shard(root / "shard_00000.npz", samples)
    shards.write_manifest(root, {"voxel_m": 0.05, "shards": ["shard_00000.npz"],
                                 "pairs": [{"name": f"p_{i}"} for i in range(pairs)]})
    return root


def test_the_cascade_scores_hypotheses_under_its_prune_threshold_without_the_network(pair):
    from dpcr_ros.scoring import Cascade

    source, target, matches, truth = pair
    rng = np.random.default_rng(4)
    hypotheses = np.stack([truth] + [perturb_transform(truth, 60.0, 1.5, rng) for _ in range(7)])
    cheap = model_with(geometry=False)
    scorer = DecisionScorer(model_with(), batch_size=4, cascade=Cascade(cheap, prune_below=0.5))
    cheap_scores = DecisionScorer(cheap).for_pair(source, target, matches).score(hypotheses)
    full = DecisionScorer(model_with()).for_pair(source, target, matches).score(hypotheses)
    pair_scorer = scorer.for_pair(source, target, matches)
    scores = pair_scorer.score(hypotheses)
    pruned = cheap_scores < 0.5
    assert pair_scorer.pruned == int(pruned.sum())
    np.testing.assert_allclose(scores[pruned], cheap_scores[pruned], atol=1e-6)
    np.testing.assert_allclose(scores[~pruned], full[~pruned], atol=1e-5)


def test_calibrate_carries_an_evidence_only_cascade_fitted_on_the_calibration_pairs(pair, tmp_path):
    from dpcr_ros.calibrate import calibrate
    from dpcr_ros.checkpoint import save_checkpoint
    from dpcr_ros.data.registration import RegistrationPair
    from dpcr_ros.data.sources.shared import write_pairs
    from dpcr_ros.scoring import load_decision_model

    source, target, _, truth = pair
    write_pairs(tmp_path / "calibration", {"test": True},
                [RegistrationPair("right", source, target, truth, 0.6),
                 RegistrationPair("loop", source, target, truth, 0.0, false_loop=True)], "5cm")  # all wrong
    save_checkpoint(tmp_path / "model.pt", model_with())
    save_checkpoint(tmp_path / "cheap.pt", model_with(geometry=False))
    stored = calibrate(str(tmp_path / "model.pt"), [], str(tmp_path / "calibrated.pt"),
                       pairs=[str(tmp_path / "calibration")], method="platt", max_kept=20,
                       cascade=str(tmp_path / "cheap.pt"), max_pruned_correct=0.1, max_false_loop_rate=0.0)
    fitted = stored["accept_threshold_fitted_on"]
    assert fitted["false_loops"] == 1 and np.isfinite(fitted["false_loop_rule_threshold"])
    assert stored["accept_threshold"] == max(fitted["false_accept_rule_threshold"], fitted["false_loop_rule_threshold"])
    # the false loop is the right pair's own clouds, so refusing it leaves none of the right pair's hypotheses
    assert fitted["correct_accepted"] == 0.0
    assert 0.0 <= stored["cascade"]["prune_below"] <= 0.5 * stored["accept_threshold"] + 1e-9
    assert stored["cascade"]["prune_fitted_on"]["correct_pruned"] <= 0.1 + 1e-9
    scorer = load_decision_model(tmp_path / "calibrated.pt")
    assert scorer.cascade is not None and scorer.cascade.prune_below == stored["cascade"]["prune_below"]
    assert not scorer.cascade.model.calibration.is_identity  # calibrated on the same hypotheses
