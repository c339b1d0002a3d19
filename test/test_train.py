"""The `train` entry point: config and overrides, split by pair, Table 1 metrics, exact resume, DDP, CLI files."""

import json
import os
import socket

import numpy as np
import pytest
import torch

from dpcr_ros.data.shards import MergedCloud, MergedCloudDataset, write_manifest, write_shard
from dpcr_ros.checkpoint import load_checkpoint, read_checkpoint
from dpcr_ros.metrics import table1_metrics
from dpcr_ros.train import DEFAULT_CONFIG, load_config, main, run, split_indices

torch.set_num_threads(1)

TINY_MODEL = {"first_cell_m": 0.15, "widths": [8, 16], "head_width": 16, "blocks_per_level": 1, "scale": 1.0}


def corner(rng, count=120, size_m=1.2):
    planes = []
    for axis in range(3):
        plane = rng.uniform(0.0, size_m, size=(count, 3))
        plane[:, axis] = rng.normal(0.0, 0.003, count)
        planes.append(plane)
    return np.concatenate(planes)


def write_tiny_dataset(root, rng, pairs=8, per_pair=2):
    """pairs x per_pair merged clouds: correct = aligned views of a corner, wrong = source shifted 0.6-1.2 m."""
    root.mkdir(parents=True, exist_ok=True)
    samples = []
    for pair_id in range(pairs):
        for k in range(per_pair):
            label = int(k % 2 == 0)
            source = corner(rng) + (0.0 if label else rng.uniform(0.6, 1.2)) * np.array([1.0, 0.0, 0.0])
            target = corner(rng)
            points = np.concatenate([source, target]).astype(np.float32)
            tags = np.concatenate([np.ones(len(source), np.uint8), np.zeros(len(target), np.uint8)])
            samples.append(MergedCloud(points, tags, label, kind=0 if label else 1, pair_id=pair_id))
    write_shard(root / "shard_00000.npz", samples[: len(samples) // 2])
    write_shard(root / "shard_00001.npz", samples[len(samples) // 2:])
    write_manifest(root, {"voxel_m": 0.05, "shards": ["shard_00000.npz", "shard_00001.npz"],
                          "pairs": [{"name": f"corner_{i}"} for i in range(pairs)]})
    return root


def test_the_dataset_reads_shards_on_demand_and_keeps_only_a_few_in_memory(tmp_path, rng):
    from dpcr_ros.data.shards import read_shard
    from dpcr_ros.errors import DatasetError

    root = write_tiny_dataset(tmp_path / "data", rng, pairs=6)
    dataset = MergedCloudDataset(root, cached_shards=1)
    whole = [read_shard(root / name) for name in ("shard_00000.npz", "shard_00001.npz")]
    assert np.array_equal(dataset.labels, np.concatenate([shard["labels"] for shard in whole]))
    assert np.array_equal(dataset.pair_ids, np.concatenate([shard["pair_ids"] for shard in whole]))
    for index in (0, 7, 1, 11, 6):  # back and forth between the two shards
        shard, row = whole[index // 6], index % 6
        sample = dataset[index]
        assert np.array_equal(sample.points, shard["points"][shard["offsets"][row]:shard["offsets"][row + 1]])
        assert sample.label == shard["labels"][row] and sample.pair_id == shard["pair_ids"][row]
        assert len(dataset._cache) == 1
    # a damaged shard is found when the dataset is opened, not in the middle of an epoch
    data = (root / "shard_00001.npz").read_bytes()
    (root / "shard_00001.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="shard_00001.npz"):
        MergedCloudDataset(root)


def tiny_config(data, out, **changes):
    settings = [f"data={data}", f"out={out}", "epochs=2", "batch_size=4", "checkpoint_every=2", "num_workers=0",
                "threads=1", "calibration_samples=6", "device=cpu", f"model={json.dumps(TINY_MODEL)}"]
    settings += [f"{key}={value}" for key, value in changes.items()]
    return load_config(None, settings)


def test_default_yaml_config_loads_and_overrides_apply():
    config = load_config(DEFAULT_CONFIG, ["epochs=7", "model.widths=[16,32]", "rotation=so3"])
    assert config.epochs == 7 and config.rotation == "so3"
    assert config.model["widths"] == [16, 32] and config.model["first_cell_m"] == 0.10
    with pytest.raises(ValueError, match="unknown training settings"):
        load_config(None, ["learning_rat=0.1"])
    with pytest.raises(ValueError, match="balance"):
        load_config(None, ["balance=oversample"])


def test_split_keeps_every_validation_pair_unseen_in_training(tmp_path, rng):
    dataset = MergedCloudDataset(write_tiny_dataset(tmp_path / "data", rng, pairs=10))
    train, validation = split_indices(dataset, 0.2, seed=3)
    train_pairs = {dataset[i].pair_id for i in train}
    validation_pairs = {dataset[i].pair_id for i in validation}
    assert not train_pairs & validation_pairs
    assert len(validation_pairs) == 2 and len(train) + len(validation) == len(dataset)
    again, _ = split_indices(dataset, 0.2, seed=3)
    assert np.array_equal(train, again)


def test_split_keeps_every_validation_scene_unseen_when_the_manifest_names_scene_groups(tmp_path, rng):
    root = write_tiny_dataset(tmp_path / "data", rng, pairs=10)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["pairs"] = [{"pair_id": i, "name": f"scene_{i // 2}/pair_{i}", "group": f"scene_{i // 2}"}
                         for i in range(10)]
    (root / "manifest.json").write_text(json.dumps(manifest))
    dataset = MergedCloudDataset(root)
    train, validation = split_indices(dataset, 0.2, seed=1)
    scene = lambda i: dataset[i].pair_id // 2  # noqa: E731
    assert not {scene(i) for i in train} & {scene(i) for i in validation}
    assert len({scene(i) for i in validation}) == 1  # 20 % of 5 scenes


def test_several_dataset_directories_read_as_one_with_distinct_pairs_and_scenes(tmp_path, rng, capsys):
    roots = []
    for name in ("simulated", "own"):  # the same pair ids and scene names in both directories
        root = write_tiny_dataset(tmp_path / name, rng, pairs=10)
        manifest = json.loads((root / "manifest.json").read_text())
        manifest["pairs"] = [{"pair_id": i, "name": f"scene_{i // 2}/pair_{i}", "group": f"scene_{i // 2}"}
                             for i in range(10)]
        (root / "manifest.json").write_text(json.dumps(manifest))
        roots.append(root)
    dataset = MergedCloudDataset(roots)
    parts = [MergedCloudDataset(root) for root in roots]
    assert len(dataset) == sum(len(part) for part in parts) == 40
    assert np.array_equal(dataset.labels, np.concatenate([part.labels for part in parts]))
    assert set(dataset.pair_ids[:20]) == set(range(10)) and set(dataset.pair_ids[20:]) == set(range(10, 20))
    assert dataset[25].pair_id == dataset.pair_ids[25] and np.array_equal(dataset[25].points, parts[1][5].points)
    assert [entry["group"] for entry in dataset.manifest["pairs"]][9:11] == ["0/scene_4", "1/scene_0"]
    assert [m["path"] for m in dataset.manifest["datasets"]] == [root.name for root in roots]  # no machine path
    train, validation = split_indices(dataset, 0.2, seed=1)
    scene = lambda i: (i >= 20, dataset[i].pair_id % 10 // 2)  # noqa: E731  (directory, scene)
    assert not {scene(i) for i in train} & {scene(i) for i in validation}
    assert len({scene(i) for i in validation}) == 2  # 20 % of 10 scenes
    # the joint split is each directory's own split: fine-tuning on A + B never trains on A's validation scenes
    assert np.array_equal(dataset.parts, np.repeat([0, 1], 20))
    own = [split_indices(part, 0.2, seed=1)[1] for part in parts]
    assert np.array_equal(validation, np.concatenate([own[0], own[1] + len(parts[0])]))
    # and train reads them as one
    code = main(["--data", str(roots[0]), str(roots[1]), "--out", str(tmp_path / "run"), "--no-progress",
                 "--epochs", "1", "--batch-size", "4", "--num-workers", "0", "--set", "threads=1",
                 "--set", "calibration_samples=6", "--set", f"model={json.dumps(TINY_MODEL)}"])
    assert code == 0
    training_data = read_checkpoint(tmp_path / "run" / "last.pt")["training_data"]
    assert training_data["dataset"] == [root.name for root in roots]  # no machine path
    assert training_data["train_samples"] + training_data["validation_samples"] == 40


def test_table1_metrics_are_class_accuracies_and_overall_accuracy():
    scores = np.array([0.9, 0.8, 0.4, 0.1, 0.2, 0.7, 0.3, 0.05, 0.45, 0.6])
    labels = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    metrics = table1_metrics(scores, labels)
    assert metrics["correct_accuracy"] == pytest.approx(2 / 3)
    assert metrics["wrong_accuracy"] == pytest.approx(5 / 7)
    assert metrics["average_accuracy"] == pytest.approx(7 / 10)  # the paper's "average" (96.8 at 91.7 / 98.2)


def test_training_resumes_after_a_kill_to_the_same_final_state(tmp_path, rng):
    data = write_tiny_dataset(tmp_path / "data", rng)
    run(tiny_config(data, tmp_path / "whole"), progress=False)
    interrupted = tiny_config(data, tmp_path / "resumed")
    assert run(interrupted, stop_after_iterations=3, progress=False) == {"stopped_at_iteration": 3}
    assert read_checkpoint(tmp_path / "resumed" / "last.pt")["extra"]["iteration"] == 2  # last periodic save
    run(interrupted, progress=False)
    whole = read_checkpoint(tmp_path / "whole" / "last.pt")
    resumed = read_checkpoint(tmp_path / "resumed" / "last.pt")
    assert whole["extra"]["iteration"] == resumed["extra"]["iteration"] > 3
    for key, value in whole["state_dict"].items():
        assert torch.equal(value, resumed["state_dict"][key]), key
    assert whole["extra"]["history"] == resumed["extra"]["history"]


def test_fine_tuning_starts_from_the_given_checkpoint_and_records_it(tmp_path, rng):
    data = write_tiny_dataset(tmp_path / "data", rng)
    run(tiny_config(data, tmp_path / "first"), progress=False)
    first = read_checkpoint(tmp_path / "first" / "last.pt")
    # learning rate 0: the weights stay those of the start; the config's (other) model settings are not used
    other_model = json.dumps({**TINY_MODEL, "widths": [4, 8], "head_width": 8})
    run(tiny_config(data, tmp_path / "tuned", epochs=1, learning_rate=0.0, weight_decay=0.0, model=other_model,
                    init_from=tmp_path / "first" / "last.pt"), progress=False)
    tuned = read_checkpoint(tmp_path / "tuned" / "last.pt")
    assert tuned["config"] == first["config"]
    for key, value in first["state_dict"].items():
        if "running_" not in key and "num_batches" not in key:  # batch-norm statistics still follow the data
            assert torch.equal(value, tuned["state_dict"][key]), key
    origin = tuned["training_data"]["init_from"]
    assert origin["checkpoint"] == "last.pt"  # named, never by a machine's absolute path
    assert origin["validation_metrics"] == first["validation_metrics"]
    assert 2 * tuned["extra"]["iteration"] == first["extra"]["iteration"]  # 1 epoch against 2: a fresh schedule


def test_fine_tuning_from_a_corrupt_checkpoint_names_the_file(tmp_path, rng, capsys):
    data = write_tiny_dataset(tmp_path / "data", rng)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    assert main(["--data", str(data), "--out", str(tmp_path / "run"), "--no-progress",
                 "--init-from", str(broken)]) == 2
    assert f"checkpoint {broken} is truncated or corrupt" in capsys.readouterr().err


def test_train_cli_writes_checkpoints_and_table1_metrics(tmp_path, rng, capsys):
    data = write_tiny_dataset(tmp_path / "data", rng)
    out = tmp_path / "run"
    code = main(["--data", str(data), "--out", str(out), "--no-progress", "--epochs", "2", "--batch-size", "4",
                 "--num-workers", "1", "--set", "threads=1", "--set", "calibration_samples=6",
                 "--set", f"model={json.dumps(TINY_MODEL)}"])
    assert code == 0
    history = json.loads((out / "metrics.json").read_text())
    assert len(history) == 2
    assert {"correct_accuracy", "wrong_accuracy", "average_accuracy", "roc_auc"} <= set(history[0])
    best_epoch = max(history, key=lambda row: row["roc_auc"])  # the default best_metric
    assert (out / "metrics.csv").read_text().startswith("epoch,iteration,train_loss")
    model, payload = load_checkpoint(out / "best.pt")
    assert payload["training_data"]["train_samples"] + payload["training_data"]["validation_samples"] == 16
    assert payload["validation_metrics"]["samples"] == payload["training_data"]["validation_samples"]
    assert payload["validation_metrics"]["roc_auc"] == best_epoch["roc_auc"]
    assert len(payload["neighbour_caps"]) == 2 and all(cap >= 8 for cap in payload["neighbour_caps"])
    assert "| epoch | iteration |" in capsys.readouterr().out


def test_train_cli_reports_a_missing_dataset_clearly(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert "nothing" in capsys.readouterr().err


def _ddp_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank)})
    torch.set_num_threads(1)
    try:
        run(tiny_config(data, out, epochs=1, batch_size=2), progress=False)
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def test_distributed_training_with_gloo_on_two_processes(tmp_path, rng):
    data = write_tiny_dataset(tmp_path / "data", rng)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, str(data), str(tmp_path / "ddp")), nprocs=2)
    payload = read_checkpoint(tmp_path / "ddp" / "last.pt")
    # 12-13 training samples, 2 processes x batch 2 per step -> 3 steps; validation gathered from both ranks
    assert payload["extra"]["iteration"] == 3
    assert payload["validation_metrics"]["samples"] == payload["training_data"]["validation_samples"]


def test_evaluate_writes_table1_report_plots_and_registration_table(tmp_path, rng):
    from dpcr_ros.evaluate import main as evaluate_main
    from dpcr_ros.kpconv.kpcnn import KPCNNConfig
    from dpcr_ros.checkpoint import save_checkpoint
    from dpcr_ros.model import DecisionModel, DecisionModelConfig

    data = write_tiny_dataset(tmp_path / "data", rng)
    network = KPCNNConfig(first_cell_m=0.15, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "model.pt", DecisionModel(DecisionModelConfig(network=network)))
    # two registration pairs in the layout of ../shared/data: clouds as .npy, pairs with src / tgt / T_src_to_tgt
    pairs_dir = tmp_path / "pairs"
    pairs_dir.mkdir()
    clouds, pairs = {}, []
    for k in range(2):
        scene = corner(rng, count=250, size_m=1.5)
        angle = np.radians(10.0 + 5 * k)
        transform = np.eye(4)
        transform[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        transform[:3, 3] = [0.2, -0.1, 0.05]
        source = (scene - transform[:3, 3]) @ transform[:3, :3]
        np.save(pairs_dir / f"s{k}.npy", source.astype(np.float32))
        np.save(pairs_dir / f"t{k}.npy", (scene + rng.normal(0, 0.002, scene.shape)).astype(np.float32))
        clouds[f"s{k}"], clouds[f"t{k}"] = {"file": f"s{k}.npy"}, {"file": f"t{k}.npy"}
        pairs.append({"name": f"corner_{k}", "src": f"s{k}", "tgt": f"t{k}", "T_src_to_tgt": transform.tolist()})
    (pairs_dir / "manifest.json").write_text(json.dumps({"clouds": clouds, "pairs": pairs}))
    out = tmp_path / "report"
    code = evaluate_main(["--checkpoint", str(tmp_path / "model.pt"), "--data", str(data), "--pairs",
                          str(pairs_dir / "manifest.json"), "--out", str(out), "--num-workers", "0",
                          "--threads", "1", "--max-kept", "10"])
    assert code == 0
    for name in ("report.md", "report.json", "scores_histogram.png", "precision_recall.png"):
        assert (out / name).stat().st_size > 0, name
    report = json.loads((out / "report.json").read_text())
    table = report["dataset"]["table1"]
    counts = report["dataset"]["confusion_matrix_at_0.5"]["counts"]
    assert table["samples"] == 16 and sum(map(sum, counts)) == 16
    assert table["correct_accuracy"] == pytest.approx(counts[0][0] / (counts[0][0] + counts[0][1]))
    registration = report["registration"]
    assert registration["pairs"] == 2
    assert set(registration["scorers"]) == {"decision_kpcnn", "inlier_count", "icp_fitness", "chamfer"}
    assert 0.0 <= registration["top_m_rr"] <= 1.0
    assert "| decision_kpcnn |" in (out / "report.md").read_text()


def test_a_model_with_fit_features_trains_resumes_and_describes_its_inputs(tmp_path, rng):
    data = write_tiny_dataset(tmp_path / "data", rng, pairs=10)
    model = json.dumps({**TINY_MODEL, "fit_features": {"near_m": 0.02, "far_m": 0.3}})
    config = tiny_config(data, tmp_path / "fit", model=model, epochs=3)
    run(config, progress=False)
    best = read_checkpoint(tmp_path / "fit" / "best.pt")
    assert best["input_features"] == ["one", "tag", "fit_near", "fit_far"]
    assert best["config"]["fit_features"] == {"near_m": 0.02, "far_m": 0.3}
    # the wrong clouds are views shifted 0.6-1.2 m: beyond far_m, nothing of the other part is near them
    assert best["validation_metrics"]["roc_auc"] == 1.0


def test_fine_tuning_with_fit_features_widens_the_start_with_zero_weights_for_the_new_inputs(tmp_path, rng):
    data = write_tiny_dataset(tmp_path / "data", rng)
    run(tiny_config(data, tmp_path / "first"), progress=False)
    model = json.dumps({**TINY_MODEL, "fit_features": {"near_m": 0.02, "far_m": 0.3}})
    run(tiny_config(data, tmp_path / "tuned", epochs=1, learning_rate=0.0, weight_decay=0.0, model=model,
                    init_from=tmp_path / "first" / "last.pt"), progress=False)
    first = read_checkpoint(tmp_path / "first" / "last.pt")["state_dict"]
    tuned = read_checkpoint(tmp_path / "tuned" / "last.pt")
    assert tuned["input_features"] == ["one", "tag", "fit_near", "fit_far"]
    for key, value in first.items():
        if "running_" in key or "num_batches" in key:  # batch-norm statistics still follow the data
            continue
        widened = tuned["state_dict"][key]
        if widened.shape == value.shape:
            assert torch.equal(widened, value), key
        else:  # the first convolution (kernel points, inputs, outputs): the start's rows, then zeros
            assert key == "network.simple.conv.weights" and widened.shape[1] == 4 and value.shape[1] == 2
            assert torch.equal(widened[:, :2], value) and not widened[:, 2:].any()
