"""The decision model: pair scoring prepares merged clouds as training does, checkpoints round-trip and fail clearly."""

import numpy as np
import pytest
import torch

import dpcr_ros
from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.errors import CheckpointError, InvalidTransformError
from dpcr_ros.geometry import make_transform, perturb_transform
from dpcr_ros.kpconv.kpcnn import KPCNNConfig, collate
from dpcr_ros.checkpoint import default_model_path, load_checkpoint, save_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.scoring import DecisionScorer, load_decision_model
from dpcr_ros.selection import Scorer

torch.set_num_threads(1)

TINY = KPCNNConfig(first_cell_m=0.1, widths=(8, 16, 32), head_width=16, neighbour_caps=(24, 24, 24))


def room_views(rng: np.random.Generator, points: int = 1500):
    """Two partial noisy views of a corner room (floor + two walls + a box), and the transform source -> target."""
    def surface():
        parts = []
        for axis in range(3):
            plane = rng.uniform(0.0, 2.0, size=(points // 4, 3))
            plane[:, axis] = 0.0
            parts.append(plane)
        box = rng.uniform(0.5, 0.9, size=(points // 4, 3))
        box[np.arange(len(box)), rng.integers(0, 3, len(box))] = 0.9
        return np.concatenate(parts + [box]) + rng.normal(0.0, 0.003, size=(points // 4 * 4, 3))
    target = surface()
    target = target[target[:, 0] < 1.6]
    transform = make_transform(perturb_transform(np.eye(4), 20.0, 0.0, rng)[:3, :3], [0.3, -0.2, 0.1])
    source_in_target = surface()
    source_in_target = source_in_target[source_in_target[:, 1] < 1.5]
    source = (source_in_target - transform[:3, 3]) @ transform[:3, :3]  # inverse motion: source frame
    return source, target, transform


def tiny_model(scale: float = 1.0) -> DecisionModel:
    torch.manual_seed(0)
    return DecisionModel(DecisionModelConfig(network=TINY, scale=scale)).eval()


def test_default_pair_scoring_prepares_merged_clouds_as_training_does(rng):
    from dpcr_ros.clouds import merge_clouds
    from dpcr_ros.kpconv.kpcnn import prepare_tagged

    source, target, transform = room_views(rng)
    model = tiny_model(scale=0.8)
    hypotheses = np.stack([transform] + [perturb_transform(transform, angle, shift, rng)
                                         for angle, shift in ((30, 0.5), (3, 0.05), (170, 2.0), (60, 1.0))])
    # batches of 3 and 2: the batch's neighbours are searched at once, each cloud's must stay its own
    scores = DecisionScorer(model, batch_size=3).for_pair(source, target).score(hypotheses)
    assert np.ptp(scores) > 0
    for hypothesis, score in zip(hypotheses, scores):
        points, tags = merge_clouds(source @ hypothesis[:3, :3].T + hypothesis[:3, 3], target)
        prepared = prepare_tagged(np.asarray(points, np.float64) * 0.8, tags, model.config.network)
        assert score == pytest.approx(model.scores(collate([prepared])).item(), abs=1e-6)


def test_scoring_views_average_the_margins_of_the_pair_turned_and_regridded_above_confirm_from(rng):
    from dpcr_ros.scoring import ScoringViews

    source, target, transform = room_views(rng)
    model = tiny_model(scale=0.8)
    hypotheses = np.stack([transform] + [perturb_transform(transform, angle, shift, rng)
                                         for angle, shift in ((30, 0.5), (3, 0.05), (170, 2.0), (60, 1.0))])
    single = DecisionScorer(model).for_pair(source, target).score(hypotheses)
    views = ScoringViews(count=3, confirm_from=float(np.median(single)))
    scorer = DecisionScorer(model, views=views).for_pair(source, target)
    viewed = scorer.score(hypotheses)
    below = single < views.confirm_from
    assert scorer.confirmed == int((~below).sum()) == 3
    np.testing.assert_allclose(viewed[below], single[below])  # under confirm_from: one view, as before
    # above it: the mean margin of the pair as given and turned by each further view's frame, scored afresh
    margins = [model.calibration.margins(single[~below])]
    for frame in views.frames(model.config.network.cell_m(0) / model.config.scale)[1:]:
        turned = DecisionScorer(model).for_pair(source, target @ frame[:3, :3].T + frame[:3, 3])
        margins.append(model.calibration.margins(turned.score(frame[None] @ hypotheses[~below])))
    np.testing.assert_allclose(viewed[~below], model.calibration.scores(np.mean(margins, axis=0)), atol=1e-6)
    assert not np.allclose(margins[0], margins[1], atol=1e-4)  # a view is another grid: its margins differ
    with pytest.raises(Exception, match="count must be >= 1"):
        ScoringViews(count=0)


def test_the_decision_scorer_is_a_selection_scorer():
    assert isinstance(DecisionScorer(tiny_model()), Scorer)


def test_scoring_rejects_malformed_hypotheses(rng):
    source, target, _ = room_views(rng, 400)
    pair = DecisionScorer(tiny_model()).for_pair(source, target)
    with pytest.raises(InvalidTransformError):
        pair.score(np.zeros((3, 3, 3)))
    with pytest.raises(InvalidTransformError):
        pair.score(np.full((1, 4, 4), np.nan))


def test_checkpoint_round_trips_weights_config_and_description(tmp_path, rng):
    model = tiny_model(scale=0.4)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, training_data={"dataset": "synthetic", "samples": 8},
                    validation_metrics={"average_accuracy": 0.9})
    loaded, payload = load_checkpoint(path)
    assert loaded.config == model.config
    assert payload["package_version"] == dpcr_ros.__version__
    assert payload["scale"] == 0.4 and payload["first_cell_m"] == TINY.first_cell_m
    assert payload["input_features"] == ["one", "tag"]
    assert payload["neighbour_caps"] == list(TINY.neighbour_caps)
    assert payload["training_data"]["dataset"] == "synthetic"
    assert payload["validation_metrics"]["average_accuracy"] == 0.9
    source, target, transform = room_views(rng, 600)
    before = DecisionScorer(model).for_pair(source, target).score(transform[None])
    after = load_decision_model(path).for_pair(source, target).score(transform[None])
    assert np.allclose(before, after)
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary behind


def test_missing_checkpoint_raises_checkpoint_error_naming_the_file(tmp_path):
    path = tmp_path / "absent.pt"
    with pytest.raises(CheckpointError, match="absent.pt.*does not exist"):
        load_decision_model(path)


def test_truncated_checkpoint_raises_checkpoint_error_naming_the_file(tmp_path):
    path = tmp_path / "model.pt"
    save_checkpoint(path, tiny_model())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="model.pt.*truncated or corrupt"):
        load_checkpoint(path)


def test_corrupt_checkpoint_raises_checkpoint_error_naming_the_file(tmp_path):
    path = tmp_path / "garbage.pt"
    path.write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_checkpoint(path)


def test_mismatched_checkpoint_raises_checkpoint_error_naming_the_file(tmp_path):
    path = tmp_path / "mismatch.pt"
    model = tiny_model()
    save_checkpoint(path, model)
    payload = torch.load(path, weights_only=True)
    payload["config"]["network"]["widths"] = [8, 16, 64]  # weights no longer fit the described network
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="mismatch.pt.*does not match"):
        load_checkpoint(path)
    torch.save({"format": "something-else"}, path)
    with pytest.raises(CheckpointError, match="mismatch.pt.*not a dpcr-decision-model"):
        load_checkpoint(path)


def test_checkpoint_with_non_finite_weights_raises_checkpoint_error_naming_the_file(tmp_path):
    path = tmp_path / "diverged.pt"
    model = tiny_model()
    with torch.no_grad():
        model.network.head[1].weight[0, 0] = float("inf")
    save_checkpoint(path, model)
    with pytest.raises(CheckpointError, match="diverged.pt.*NaN or Inf in 1 tensors.*head.1.weight"):
        load_checkpoint(path)


def test_warm_up_scores_a_synthetic_pair_and_rejects_a_model_that_gives_no_probabilities():
    scorer = DecisionScorer(tiny_model(), batch_size=4)
    assert scorer.warm_up() > 0
    broken = tiny_model()
    with torch.no_grad():
        broken.network.head[1].bias.fill_(float("nan"))
    with pytest.raises(RuntimeError, match="outside \\[0, 1\\]"):
        DecisionScorer(broken, batch_size=4).warm_up()


def test_default_model_path_is_inside_the_package():
    path = default_model_path()
    assert path.name == "decision_kpcnn.pt"
    assert path.parent.parent == __import__("pathlib").Path(dpcr_ros.__file__).resolve().parent


def test_shipped_model_ranks_the_aligned_merged_cloud_above_a_misaligned_one(shared_data, shared_manifest):
    pair = next(p for p in shared_manifest["pairs"] if p["name"] == "redkitchen_1_to_0")
    source = voxel_downsample(np.load(shared_data / f"{pair['src']}.npy"), 0.05)
    target = voxel_downsample(np.load(shared_data / f"{pair['tgt']}.npy"), 0.05)
    transform_gt = np.array(pair["T_src_to_tgt"])
    wrong = perturb_transform(transform_gt, 30.0, 1.0, np.random.default_rng(0))
    scores = load_decision_model().for_pair(source, target).score(np.stack([transform_gt, wrong]))
    assert scores[0] > 0.5 > scores[1]


def test_each_preset_has_its_shipped_model_file():
    from dpcr_ros.errors import DpcrError
    from dpcr_ros.checkpoint import SHIPPED_MODELS, default_model_path

    assert default_model_path().name == SHIPPED_MODELS["indoor"] == default_model_path("indoor").name
    assert default_model_path("outdoor").name == "decision_kpcnn_outdoor.pt"
    assert default_model_path("outdoor").parent == default_model_path().parent
    assert default_model_path("local_map").name == "decision_kpcnn_local_map.pt"  # the SLAM gate's
    for preset in SHIPPED_MODELS:
        assert default_model_path(preset).is_file(), preset
    with pytest.raises(DpcrError):
        default_model_path("underwater")
