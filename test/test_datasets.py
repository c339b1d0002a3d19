"""Pair sources (data/sources/): 3DMatch layout, PREDATOR split, ETH, KITTI, shared samples, and the simulate entry point."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json
import pickle

import numpy as np
import pytest

from dpcr_ros.clouds import save_cloud, voxel_downsample
from dpcr_ros.data import pairs as load_pairs
from dpcr_ros.data.registration import ConcatenatedPairs
from dpcr_ros.data.sources.eth import ETHScene
from dpcr_ros.data.sources.kitti import KittiPairs, read_velodyne_bin
from dpcr_ros.data.sources.predator import PredatorSplit
from dpcr_ros.data.sources.shared import SharedSamples
from dpcr_ros.data.sources.threedmatch import (ThreeDMatchScene, load_trusted_pickle, read_redwood_log, three_d_match_scenes, write_overlap_log, write_redwood_log)
from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.errors import DatasetError
from dpcr_ros.geometry import invert_transform, make_transform, random_rotation, transform_points


def _random_transform(rng, angle=30.0, shift=1.0):
    return make_transform(random_rotation(rng, angle), rng.uniform(-shift, shift, 3))


def _world(rng, count=600):
    return rng.uniform(-2, 2, size=(count, 3))


def test_gt_log_maps_fragment_j_into_fragment_i_on_the_real_redkitchen_pair(shared_data, shared_manifest, tmp_path):
    pair = next(p for p in shared_manifest["pairs"] if p["name"] == "redkitchen_1_to_0")
    for k in (0, 1):
        os.symlink(shared_data / "3dmatch_redkitchen" / f"cloud_bin_{k}.npy", tmp_path / f"cloud_bin_{k}.npy")
    # the official gt.log entry of this pair is "0 1 60" followed by this matrix
    write_redwood_log(tmp_path / "gt.log", [(0, 1, 60, np.array(pair["T_src_to_tgt"]))])
    scene = ThreeDMatchScene(tmp_path)
    loaded = scene[0]
    assert scene.entries[0].source == "cloud_bin_1" and scene.entries[0].target == "cloud_bin_0"
    source, target = voxel_downsample(loaded.source, 0.025), voxel_downsample(loaded.target, 0.025)
    forward = overlap_ratio(source, target, loaded.transform_gt, 0.05)
    backward = overlap_ratio(source, target, invert_transform(loaded.transform_gt), 0.05)
    assert forward > 0.75 and forward > backward + 0.2
    assert loaded.source_viewpoint.model == "pinhole"  # default: a fragment is in its first camera's frame


def test_redwood_log_round_trips_and_projects_rotations(tmp_path):
    rng = np.random.default_rng(0)
    transforms = [_random_transform(rng) for _ in range(3)]
    slightly_off = transforms[0].copy()
    slightly_off[:3, :3] *= 1.0002  # 3DMatch logs are orthonormal to ~2e-4 only
    write_redwood_log(tmp_path / "gt.log", [(0, 1, 3, slightly_off), (0, 2, 3, transforms[1]),
                                                       (1, 2, 3, transforms[2])])
    entries = read_redwood_log(tmp_path / "gt.log")
    assert [(i, j) for i, j, _, _ in entries] == [(0, 1), (0, 2), (1, 2)]
    rotation = entries[0][3][:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(entries[1][3], transforms[1], atol=1e-8)


def test_malformed_gt_log_is_a_dataset_error(tmp_path):
    (tmp_path / "gt.log").write_text("0 1 2\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(DatasetError, match="5 per entry"):
        read_redwood_log(tmp_path / "gt.log")
    (tmp_path / "gt.log").write_text("0 1 2\n1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n")
    with pytest.raises(DatasetError, match="finite"):
        read_redwood_log(tmp_path / "gt.log")


def _write_scene(folder, rng, overlaps=(0.5, 0.05)):
    folder.mkdir()
    world = _world(rng)
    poses = [_random_transform(rng) for _ in range(3)]
    for k, pose in enumerate(poses):  # fragment k holds the world in its own frame
        save_cloud(folder / f"cloud_bin_{k}.{'ply' if k == 0 else 'npy'}", transform_points(invert_transform(pose),
                                                                                           world))
    log = [(0, 1, 3, invert_transform(poses[0]) @ poses[1]), (0, 2, 3, invert_transform(poses[0]) @ poses[2])]
    write_redwood_log(folder / "gt.log", log)
    write_overlap_log(folder / "gt_overlap.log", {(0, 1): overlaps[0], (0, 2): overlaps[1]})
    return world, poses


def test_three_d_match_scene_loads_pairs_filters_by_overlap_and_reads_viewpoints(tmp_path):
    rng = np.random.default_rng(1)
    _write_scene(tmp_path / "scene", rng)
    pose = _random_transform(rng)
    (tmp_path / "scene" / "viewpoints.json").write_text(json.dumps(
        {"cloud_bin_1": {"model": "spherical", "pose": pose.tolist()}}))
    everything = ThreeDMatchScene(tmp_path / "scene")
    assert len(everything) == 2
    selected = ThreeDMatchScene(tmp_path / "scene", min_overlap=0.1)
    assert len(selected) == 1 and selected.entries[0].overlap == pytest.approx(0.5)
    pair = selected[0]
    np.testing.assert_allclose(transform_points(pair.transform_gt, pair.source), pair.target, atol=1e-5)
    assert pair.source_viewpoint.model == "spherical"
    np.testing.assert_allclose(pair.source_viewpoint.pose, pose, atol=1e-9)
    assert pair.target_viewpoint.model == "pinhole"


def test_scene_folders_under_a_root_are_found_and_concatenated(tmp_path):
    rng = np.random.default_rng(2)
    _write_scene(tmp_path / "a", rng)
    _write_scene(tmp_path / "b", rng)
    scenes = three_d_match_scenes(tmp_path)
    combined = ConcatenatedPairs(scenes)
    assert len(combined) == 4 and combined[3].name.startswith("b/")
    with pytest.raises(DatasetError, match="no scene folder"):
        three_d_match_scenes(tmp_path / "a" / "missing")


def test_load_pairs_recognises_scene_benchmark_root_and_shared_samples_layouts(tmp_path):
    rng = np.random.default_rng(4)
    (tmp_path / "root").mkdir()
    _write_scene(tmp_path / "root" / "a", rng)
    _write_scene(tmp_path / "root" / "b", rng, overlaps=(0.2, 0.6))
    scene = load_pairs(tmp_path / "root" / "a", min_overlap=0.1)
    assert isinstance(scene, ThreeDMatchScene) and [e.overlap for e in scene.entries] == [0.5]
    root = load_pairs(tmp_path / "root")
    assert isinstance(root, ConcatenatedPairs) and len(root) == 4 and root[3].name.startswith("b/")
    assert [e.overlap for e in load_pairs(tmp_path / "root", min_overlap=0.3).entries] == [0.5, 0.6]
    # a shared-samples folder: manifest.json with clouds (.npy) and pairs (T_src_to_tgt)
    samples = tmp_path / "samples"
    samples.mkdir()
    transform = _random_transform(rng)
    world = _world(rng, 100)
    np.save(samples / "s.npy", transform_points(invert_transform(transform), world))
    np.save(samples / "t.npy", world)
    pairs = [{"name": name, "group": "3dmatch_x", "src": "s", "tgt": "t", "T_src_to_tgt": transform.tolist(),
              "overlap_gt": {"5cm": overlap}} for name, overlap in (("high", 0.8), ("low", 0.2))]
    (samples / "manifest.json").write_text(json.dumps({"clouds": {"s": {"file": "s.npy"}, "t": {"file": "t.npy"}},
                                                       "pairs": pairs}))
    loaded = load_pairs(samples / "manifest.json", min_overlap=0.5)
    assert isinstance(loaded, SharedSamples) and [e.name for e in loaded.entries] == ["high"]
    np.testing.assert_allclose(transform_points(loaded[0].transform_gt, loaded[0].source), loaded[0].target,
                               atol=1e-6)
    assert len(load_pairs(samples)) == 2
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing"):
        with pytest.raises(DatasetError, match="registration pairs"):
            load_pairs(bad)
    with pytest.raises(DatasetError, match="min_overlap"):
        load_pairs(samples, min_overlap=1.5)


def _write_predator(tmp_path, rng):
    world = _world(rng)
    pose_source, pose_target = _random_transform(rng), _random_transform(rng)
    np.save(tmp_path / "src.npy", transform_points(invert_transform(pose_source), world))
    np.save(tmp_path / "tgt.npy", transform_points(invert_transform(pose_target), world))
    transform = invert_transform(pose_target) @ pose_source
    split = {"src": ["src.npy"], "tgt": ["tgt.npy"], "rot": transform[None, :3, :3],
             "trans": transform[None, :3, 3:], "overlap": np.array([0.42])}
    with open(tmp_path / "3DMatch.pkl", "wb") as handle:
        pickle.dump(split, handle)
    return transform


def test_predator_split_is_refused_unless_pickle_is_trusted_explicitly(tmp_path):
    _write_predator(tmp_path, np.random.default_rng(3))
    with pytest.raises(DatasetError, match="arbitrary code"):
        PredatorSplit(tmp_path / "3DMatch.pkl", tmp_path)


def test_predator_split_loads_pairs_with_source_to_target_ground_truth(tmp_path):
    transform = _write_predator(tmp_path, np.random.default_rng(4))
    split = PredatorSplit(tmp_path / "3DMatch.pkl", tmp_path, trust_pickle=True)
    pair = split[0]
    np.testing.assert_allclose(pair.transform_gt, transform, atol=1e-9)
    np.testing.assert_allclose(transform_points(pair.transform_gt, pair.source), pair.target, atol=1e-9)
    assert pair.overlap == pytest.approx(0.42)


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_trusted_pickle_still_refuses_anything_but_arrays(tmp_path):
    with open(tmp_path / "evil.pkl", "wb") as handle:
        pickle.dump({"src": [_Exploit()]}, handle)
    with pytest.raises(DatasetError, match="refused"):
        load_trusted_pickle(tmp_path / "evil.pkl", trust_pickle=True)


def test_predator_pth_fragment_needs_trust_and_loads_as_array(tmp_path):
    import torch

    rng = np.random.default_rng(5)
    points = rng.normal(size=(50, 3)).astype(np.float32)
    torch.save(points, tmp_path / "cloud_bin_0.pth")
    torch.save(points + 1, tmp_path / "cloud_bin_1.pth")
    write_redwood_log(tmp_path / "gt.log", [(0, 1, 2, np.eye(4))])
    with pytest.raises(DatasetError, match="arbitrary code"):
        ThreeDMatchScene(tmp_path)[0]
    pair = ThreeDMatchScene(tmp_path, trust_pickle=True)[0]
    np.testing.assert_allclose(pair.target, points, atol=1e-6)


def test_eth_scene_reads_hokuyo_scans_gt_and_overlap_matrix(tmp_path):
    rng = np.random.default_rng(6)
    world = _world(rng)
    poses = [_random_transform(rng) for _ in range(2)]
    for k, pose in enumerate(poses):
        save_cloud(tmp_path / f"Hokuyo_{k}.ply", transform_points(invert_transform(pose), world))
    write_redwood_log(tmp_path / "gt.log", [(0, 1, 2, invert_transform(poses[0]) @ poses[1])])
    (tmp_path / "overlapMatrix.csv").write_text("1.0,0.63\n0.61,1.0\n")
    scene = ETHScene(tmp_path)
    pair = scene[0]
    assert pair.overlap == pytest.approx(0.63) and pair.source_viewpoint is None
    np.testing.assert_allclose(transform_points(pair.transform_gt, pair.source), pair.target, atol=1e-5)
    assert len(ETHScene(tmp_path, min_overlap=0.7)) == 0


def _write_kitti(tmp_path, rng, frames=4, step_m=6.0):
    (tmp_path / "velodyne").mkdir()
    world = _world(rng, 400) * 10
    velo_to_camera = _random_transform(rng, 90.0, 0.5)
    camera_poses = []
    for k in range(frames):
        camera_pose = make_transform(random_rotation(rng, 10.0), [0.0, 0.0, step_m * k])
        camera_poses.append(camera_pose)
        velo_pose = camera_pose @ velo_to_camera
        scan = transform_points(invert_transform(velo_pose), world).astype(np.float32)
        np.concatenate([scan, np.zeros((len(scan), 1), np.float32)], 1).tofile(tmp_path / "velodyne" / f"{k:06d}.bin")
    (tmp_path / "poses.txt").write_text("".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n"
                                                for p in camera_poses))
    (tmp_path / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: "
                                        + " ".join(f"{v:.12e}" for v in velo_to_camera[:3].ravel()) + "\n")


def test_kitti_pairs_follow_poses_and_calibration(tmp_path):
    _write_kitti(tmp_path, np.random.default_rng(7))
    pairs = KittiPairs(tmp_path, tmp_path / "poses.txt", tmp_path / "calib.txt", min_distance_m=10.0)
    assert [(e.source, e.target) for e in pairs.entries] == [("000000", "000002")]  # 12 m: first >= 10 m
    pair = pairs[0]
    np.testing.assert_allclose(transform_points(pair.transform_gt, pair.source), pair.target, atol=1e-3)
    assert pair.source_viewpoint.model == "spherical"
    listed = KittiPairs(tmp_path, tmp_path / "poses.txt", tmp_path / "calib.txt", pairs=[(3, 1)])
    np.testing.assert_allclose(transform_points(listed[0].transform_gt, listed[0].source), listed[0].target,
                               atol=1e-3)


def test_velodyne_bin_of_wrong_size_is_refused_before_reading(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"\0" * 30)
    with pytest.raises(DatasetError, match="multiple of 16"):
        read_velodyne_bin(tmp_path / "bad.bin")


def test_shared_samples_match_their_manifest(shared_data):
    samples = SharedSamples(shared_data)
    names = [e.name for e in samples.entries]
    assert "redkitchen_1_to_0" in names and "kitti_like_1_to_0" in names
    kitti = samples[names.index("kitti_like_1_to_0")]
    assert kitti.source_viewpoint.model == "spherical" and kitti.source.shape[1] == 3
    assert kitti.overlap == pytest.approx(0.945)  # the 30 cm figure of the manifest for LiDAR
    source, target = voxel_downsample(kitti.source, 0.3), voxel_downsample(kitti.target, 0.3)
    assert overlap_ratio(source, target, kitti.transform_gt, 0.3) > 0.8
    frames = SharedSamples(shared_data, groups=("3dmatch_rgbd",))
    assert len(frames) == 2 and all(e.name.startswith("redkitchen_frames") for e in frames.entries)


def test_simulated_benchmark_reads_back_with_its_overlaps_and_viewpoints(tmp_path):
    from dpcr_ros.cli import simulate
    from dpcr_ros.data import simulator

    config = simulator.FragmentConfig(frames=3, camera=simulator.PinholeCamera(stride=8), resolution_m=0.02)
    folder = simulate.write_scene(tmp_path, 0, "indoor", 4, seed=3, config=config)
    scene = ThreeDMatchScene(folder)
    assert len(scene) == 6  # every pair i < j
    for entry in scene.entries[:3]:
        pair = scene[scene.entries.index(entry)]
        assert overlap_ratio(pair.source, pair.target, pair.transform_gt, 0.05) == pytest.approx(entry.overlap,
                                                                                                abs=1e-5)
        assert pair.source_viewpoint.model == "pinhole"
    assert simulate.main(["--scenes", "1", "--fragments-per-scene", "2", "--out", str(tmp_path)]) == 0  # resumes


def test_simulate_with_worker_processes_writes_the_same_benchmark(tmp_path):
    from dpcr_ros.cli import simulate

    coarse = ["--scenes", "2", "--fragments-per-scene", "2", "--frames", "2", "--stride", "8",
              "--resolution", "0.02", "--seed", "4"]
    assert simulate.main(coarse + ["--out", str(tmp_path / "one")]) == 0
    assert simulate.main(coarse + ["--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) == 2 * 6  # per scene: 2 fragments, gt.log, gt_overlap.log, viewpoints.json, scene.json
    for name in files:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
