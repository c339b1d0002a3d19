"""Real-pool recipes: training, calibration and held-out pairs from scans with poses (a synthetic pool here, built
from rendered LiDAR scans in the pool's layout; the shared real pool when it is beside the checkout)."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.sources.shared import SharedSamples
from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.data.sources.real_pool import PoolRecipe, build_pool_pairs, split_of_scans, load_pool
from dpcr_ros.data.sources.shared import write_pairs
from dpcr_ros.data.simulator.box_views import outdoor_scan_pair

SMALL = dict(posed_per_stride=0, cuts_per_band=2, one_scan_per_band=1, false_loops_one_scan=2,
             false_loops_two_scans=1, held_out_scale=1.0, calibration_scale=1.0, calibration_min_scans=4,
             calibration_share=0.25, min_points=400, max_attempts=400)


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """Two sequences in the pool's layout: 'balm_realworld' (4 scans along one street, 3 declared pairs) and
    'scancontext_kitti00' (2 scans of another street, 1 declared pair)."""
    root = tmp_path_factory.mktemp("pool")
    scans, pairs, sequences = {}, [], {}
    for source, seed, count in (("balm_realworld", 3, 4), ("scancontext_kitti00", 4, 2)):
        sequence = f"{source}/seq"
        sequences[sequence] = {"world_frame": "first scan"}
        (root / "lidar" / source).mkdir(parents=True)
        # one street per seed (outdoor_scan_pair draws the scene and the target pose first): scan 0 is the target
        # pose, scan k the source pose 2k m along the street
        street = outdoor_scan_pair(seed, distance_m=2.0)
        clouds, world = [street.target], [np.eye(4)]
        for k in range(1, count):
            rendered = outdoor_scan_pair(seed, distance_m=2.0 * k)
            clouds.append(rendered.source)
            world.append(rendered.transform_gt)
        for k, cloud in enumerate(clouds):
            key = f"lidar/{source}/{k:06d}"
            np.save(root / f"{key}.npy", cloud.astype(np.float32))
            scans[key] = {"path": f"{key}.npy", "sequence": sequence, "T_world_scan": world[k].tolist()}
        for k in range(1, count):
            transform = np.linalg.inv(world[k - 1]) @ world[k]
            pairs.append({"src": f"lidar/{source}/{k:06d}", "tgt": f"lidar/{source}/{k - 1:06d}",
                          "T_src_to_tgt": transform.tolist(), "quality": "verified",
                          "recommended_pose": "T_src_to_tgt"})
    (root / "manifest.json").write_text(json.dumps({"scans": scans, "sequences": sequences, "pairs": pairs}))
    return root


def test_splits_keep_every_scan_in_one_split_and_the_held_out_source_out_of_training(pool):
    recipe = PoolRecipe(kind="outdoor", **SMALL)
    scans, _ = load_pool(pool, "outdoor")
    split_of = split_of_scans(scans, recipe)
    assert {split_of[k] for k in scans if "scancontext" in k} == {"held_out"}
    assert [split_of[f"lidar/balm_realworld/{k:06d}"] for k in range(4)] == ["train"] * 3 + ["calibration"]
    splits = build_pool_pairs(pool, recipe, progress=False)
    for split, pairs in splits.items():
        for pair in pairs:
            assert split_of[pair.details["source"]["scan"]] == split_of[pair.details["target"]["scan"]] == split
    assert not any("scancontext" in p.details["source"]["scan"] for p in splits["train"])


def test_pairs_carry_their_ground_truth_and_false_loops_do_not_overlap(pool):
    splits = build_pool_pairs(pool, PoolRecipe(kind="outdoor", **SMALL), progress=False)
    kinds = {pair.kind for pair in splits["train"]}
    assert {"posed", "posed_cut", "one_scan", "false_loop_one_scan", "false_loop_two_scans"} <= kinds
    for pair in splits["train"]:
        source, target = voxel_downsample(pair.source, 0.3), voxel_downsample(pair.target, 0.3)
        measured = overlap_ratio(source, target, pair.transform_gt, 0.45)
        assert abs(measured - pair.overlap) < 0.05, pair.name  # resampling moves the figure a little
        if pair.false_loop:
            assert measured < 0.02
        elif pair.kind != "posed":
            assert pair.overlap >= 0.1


def test_one_scan_pairs_share_no_point_and_are_offset(pool):
    splits = build_pool_pairs(pool, PoolRecipe(kind="outdoor", **SMALL), progress=False)
    one_scan = [pair for pair in splits["train"] if pair.kind == "one_scan"]
    assert one_scan
    for pair in one_scan:
        moved = pair.source @ pair.transform_gt[:3, :3].T + pair.transform_gt[:3, 3]
        distances, _ = cKDTree(pair.target).query(moved, k=1)
        assert np.mean(distances < 1e-6) < 0.01  # resampled apart: (almost) no point of one side in the other
        assert np.linalg.norm(pair.transform_gt[:3, 3]) > 0.5 or not np.allclose(pair.transform_gt[:3, :3], np.eye(3))


def test_written_pairs_load_with_their_viewpoints_and_false_loop_flags(pool, tmp_path):
    recipe = PoolRecipe(kind="outdoor", **SMALL)
    pairs = build_pool_pairs(pool, recipe, progress=False)["held_out"]
    write_pairs(tmp_path / "held_out", {"test": True}, pairs, recipe.overlap_key)
    loaded = SharedSamples(tmp_path / "held_out")
    assert len(loaded) == len(pairs)
    for k, pair in enumerate(pairs):
        read = loaded[k]
        assert read.false_loop == pair.false_loop
        assert read.source_viewpoint.model == "spherical"
        np.testing.assert_allclose(read.source_viewpoint.pose, pair.source_viewpoint.pose, atol=1e-9)
        np.testing.assert_allclose(read.transform_gt, pair.transform_gt, atol=1e-6)
        assert read.overlap == pytest.approx(pair.overlap, abs=1e-4)


def test_the_shared_pool_holds_out_a_source_of_each_kind(real_pool):
    root = real_pool
    for kind, held in (("indoor", "nvblox_3dmatch"), ("outdoor", "scancontext_kitti00")):
        scans, _ = load_pool(root, kind, (held,))  # a source's split depends on its own scans only
        split_of = split_of_scans(scans, PoolRecipe(kind=kind))
        assert {split_of[k] for k, scan in scans.items() if scan.source == held} == {"held_out"}
        assert {split_of[k] for k, scan in scans.items() if scan.source != held} <= {"train", "calibration"}


def test_the_catalogue_makes_the_recipe_s_pairs_and_a_written_folder_reads_back_the_same_pairs(pool, tmp_path):
    """One pair type: the recipe's pairs, the catalogue's spec of them and the folder they are written to."""
    from dpcr_ros.data import pairs as catalogue

    recipe = PoolRecipe(kind="outdoor", **SMALL)
    made = build_pool_pairs(pool, recipe, progress=False)["train"]
    query = "&".join(f"{key}={json.dumps(value)}" for key, value in SMALL.items())
    listed = list(catalogue(f"pool:{pool}?kind=outdoor&split=train&{query}"))
    write_pairs(tmp_path / "train", {"test": True}, made, recipe.overlap_key)
    read = list(catalogue(tmp_path / "train"))
    assert [p.name for p in listed] == [p.name for p in read] == [p.name for p in made]
    for one, two, three in zip(made, listed, read):
        assert one.kind == two.kind == three.kind and one.group == three.group and one.quality == three.quality
        assert one.details == three.details and one.false_loop == three.false_loop
        np.testing.assert_array_equal(one.source, two.source)
        np.testing.assert_allclose(one.transform_gt, three.transform_gt, atol=1e-6)
