"""Smoke tests of the benchmark scripts that judge and size the decision model, on tiny inputs: each runs end to end
and prints (and writes) its figures."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dpcr_ros.data.registration import viewpoint_to_dict
from dpcr_ros.data.shards import MergedCloud, write_manifest, write_shard
from dpcr_ros.data.simulator.box_views import outdoor_scan_pair
from dpcr_ros.kpconv.kpcnn import KPCNNConfig
from dpcr_ros.checkpoint import save_checkpoint
from dpcr_ros.model import DecisionModel, DecisionModelConfig
from dpcr_ros.fit_features import FitFeatures
from dpcr_ros.point_budget import PointBudget
from dpcr_ros.svc import Viewpoint

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def lidar_pairs(tmp_path_factory):
    """Three rendered LiDAR pairs in the layout evaluate --pairs reads: two true revisits and a false loop."""
    root = tmp_path_factory.mktemp("pairs")
    (root / "clouds").mkdir()
    manifest = {"clouds": {}, "pairs": []}
    for k, (seed, false_loop) in enumerate(((0, False), (1, False), (2, True))):
        pair = outdoor_scan_pair(seed, distance_m=3.0)
        target = pair.target if not false_loop else outdoor_scan_pair(seed + 10, distance_m=3.0).target
        for role, points in (("source", pair.source), ("target", target)):
            np.save(root / "clouds" / f"p{k}_{role}.npy", points.astype(np.float32))
            manifest["clouds"][f"p{k}/{role}"] = {"file": f"clouds/p{k}_{role}.npy"}
        manifest["pairs"].append({"name": f"p{k}", "group": "rendered", "src": f"p{k}/source", "tgt": f"p{k}/target",
                                  "T_src_to_tgt": pair.transform_gt.tolist(), "false_loop": false_loop,
                                  "overlap_gt": {"45cm": 0.0 if false_loop else 0.8},
                                  "source_viewpoint": viewpoint_to_dict(Viewpoint.spherical()),
                                  "target_viewpoint": viewpoint_to_dict(Viewpoint.spherical())})
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def tiny_outdoor_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    network = KPCNNConfig(first_cell_m=1.0, widths=(8, 16), head_width=16, blocks_per_level=1,
                          neighbour_caps=(20, 20))
    config = DecisionModelConfig.with_fit(network, 1.0, PointBudget(radius_m=30.0, max_points=800),
                                          FitFeatures(0.45, 1.2))
    torch.manual_seed(0)
    save_checkpoint(path, DecisionModel(config))
    return path


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, lidar_pairs):
    """Merged clouds of the rendered pairs: the ground truth (correct) and a 2 m shift (wrong)."""
    root = tmp_path_factory.mktemp("dataset")
    samples = []
    for k in range(2):
        pair = outdoor_scan_pair(k, distance_m=3.0)
        for label, shift in ((1, 0.0), (0, 2.0)):
            moved = pair.source @ pair.transform_gt[:3, :3].T + pair.transform_gt[:3, 3] + [shift, 0.0, 0.0]
            points = np.concatenate([moved, pair.target]).astype(np.float32)
            tags = np.concatenate([np.ones(len(moved), np.uint8), np.zeros(len(pair.target), np.uint8)])
            samples.append(MergedCloud(points, tags, label, kind=0 if label else 1, pair_id=k))
    write_shard(root / "shard_000000.npz", samples)
    (root / "shard_000000.json").write_text(json.dumps({"false_loop": False, "inlier_ratio": 0.2}))
    write_manifest(root, {"voxel_m": 0.3, "shards": ["shard_000000.npz"],
                          "pairs": [{"pair_id": k, "name": f"p{k}", "group": f"g{k}"} for k in range(2)]})
    return root


def test_decision_sets_scores_models_and_the_inlier_count_on_the_same_hypotheses(lidar_pairs, tiny_outdoor_model,
                                                                                tmp_path, capsys):
    script = _script("decision_sets")
    assert script.main(["--preset", "outdoor", "--sets", f"rendered={lidar_pairs}", "--models",
                        f"tiny={tiny_outdoor_model}", "--max-kept", "10", "--out", str(tmp_path / "out"),
                        "--cache", str(tmp_path / "cache"), "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "| tiny |" in printed and "| inlier count |" in printed
    figures = json.loads((tmp_path / "out" / "decision_sets.json").read_text())["rendered"]
    assert figures["pairs"] == 3 and figures["false_loops"] == 1
    assert figures["tiny"]["hypotheses"] == figures["inlier count"]["hypotheses"] > 0
    loop_scores = figures["tiny"]["false_loop_selection_scores"]  # the one false loop's selection, if it had one
    assert len(loop_scores) <= 1 and figures["tiny"]["false_loops_accepted"][0] == sum(
        score >= figures["tiny"]["accept_threshold"] for score in loop_scores)
    assert (tmp_path / "out" / "reliability_rendered.png").is_file()
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 3  # the front end's hypotheses, kept for reruns


def test_pyramid_stats_compares_sets_level_by_level(tiny_dataset, tmp_path, capsys):
    script = _script("pyramid_stats")
    assert script.main(["--sets", f"a={tiny_dataset}", f"b={tiny_dataset}", "--preset", "outdoor",
                        "--samples", "2", "--out", str(tmp_path / "stats")]) == 0
    table = (tmp_path / "stats" / "pyramid_stats.md").read_text()
    assert "level 3 (8 m): points per cell" in table and "| a | b |" in table
    assert (tmp_path / "stats" / "pyramid_stats.png").is_file()
    assert "FPFH inlier ratio" in capsys.readouterr().out


def test_train_step_benchmark_times_each_network_size(tiny_dataset, capsys):
    script = _script("bench_train_step")
    assert script.main(["--data", str(tiny_dataset), "--set", "batch_size=1", "--set", "num_workers=0",
                        "--set", "threads=1", "--set", "calibration_samples=2", "--set",
                        "model.first_cell_m=1.0", "--widths", "8,16", "16,32", "--steps", "1", "--warm-up",
                        "1"]) == 0
    printed = capsys.readouterr().out
    assert "| 8/16 |" in printed and "| 16/32 |" in printed


def test_odometry_drift_prints_the_drift_table_and_the_pull_of_consecutive_scans(capsys):
    assert _script("odometry_drift").main(["--seed", "20", "--scans", "12", "--pairs", "3"]) == 0
    printed = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in printed.splitlines() if line.startswith("| ")}
    for label in ("as simulated (HDL-32E)", "without the ground's points", "VLP-16 (symmetric fan)", "forward",
                  "backward", "same pose"):
        assert label in rows, printed
    pitch = {mode: float(rows[mode].split("|")[2]) for mode in ("forward", "backward", "same pose")}
    # the simulated scans pull the pitch with the motion (docs/MODEL_HISTORY.md, "Why odometry drifts in height"):
    # forward and backward pairs opposite, two scans from one pose not at all
    assert pitch["forward"] < -0.02 < 0.02 < pitch["backward"]
    assert abs(pitch["same pose"]) < 0.02


def test_the_gates_kind_calibration_is_fitted_on_kiss_slams_own_proposals_unless_they_lack_a_class(monkeypatch):
    pytest.importorskip("kiss_slam")
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its neighbours
    calibration = _script("slam_gate_calibration")
    from dpcr_ros.calibration import TemperatureCalibration

    model = TemperatureCalibration(1.0)  # margin = logit(score)
    rng = np.random.default_rng(0)

    def rows(kind, source, right, centre, n):
        scores = 1.0 / (1.0 + np.exp(-(centre + rng.normal(0.0, 1.0, n))))
        return [{"kind": kind, "source": source, "right": right, "selection": s, "published": s} for s in scores]

    # street proposals: right ones at margin +2, false at -2; planted false closures far below (-6), many of them
    street = rows("outdoor", "proposed", True, 2.0, 60) + rows("outdoor", "proposed", False, -2.0, 20) + \
        rows("outdoor", "planted", False, -6.0, 40)
    corridor = rows("indoor", "proposed", True, 2.0, 20) + rows("indoor", "planted", False, -4.0, 10)
    fitted = calibration.fit_kind_calibrations(street + corridor, model)
    on_all = calibration.fit_kind_calibrations(street + corridor, model, on="all")
    proposals = [r for r in street if r["source"] == "proposed"]
    margins = calibration.kept_margins(proposals, model)
    right = np.array([r["right"] for r in proposals], float)
    # on the proposals, the map fitted on them predicts their share right; the one fitted with the planted
    # look-alikes too is off there (they pull its slope)
    assert abs(fitted["outdoor"].scores(margins).mean() - right.mean()) < 0.02
    assert fitted["outdoor"] != on_all["outdoor"]
    # corridor proposals are all right: that kind falls back to all its closures
    assert fitted["indoor"] == on_all["indoor"]
