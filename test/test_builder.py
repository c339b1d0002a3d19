"""The Decision PCR dataset builder: labels, kinds, manifest, resumability and sharding."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json

import numpy as np
import pytest

from dpcr_ros.clouds import SOURCE_TAG, voxel_downsample
from dpcr_ros.data import builder, shards, simulator
from dpcr_ros.data.registration import PairList
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import make_transform, project_to_rotation, transform_errors


@pytest.fixture(scope="module")
def pairs():
    """Three small simulated pairs (3DMatch-like, 3DLoMatch-like) and one non-overlapping pair."""
    small = simulator.FragmentConfig(frames=4, camera=simulator.PinholeCamera(stride=8, max_range_m=2.6),
                                     resolution_m=0.025)  # 1 - 3k points per cloud at 5 cm
    return PairList(simulator.make_sample_pairs(seed=3, overlaps=(0.6, 0.3, 0.15, 0.0), config=small))


def _config(**overrides):
    return builder.BuilderConfig(**{"max_per_pair": 12, "seed": 5, **overrides})


def _read_all(root):
    return {path.name: shards.read_shard(path) for path in sorted(root.glob("shard_*.npz"))}


def _recover_transform(moved: np.ndarray, original: np.ndarray) -> np.ndarray:
    """The rigid transform that moved ``original`` onto ``moved`` (points in the same order): Kabsch."""
    moved_mean, original_mean = moved.mean(0), original.mean(0)
    rotation = project_to_rotation((moved - moved_mean).T @ (original - original_mean))
    return make_transform(rotation, moved_mean - rotation @ original_mean)


def test_kinds_follow_the_documented_thresholds():
    config = _config()
    re_deg = np.array([3.0, 14.9, 20.0, 20.0, 100.0, 100.0, 5.0])
    te_m = np.array([0.05, 0.29, 0.1, 0.1, 2.0, 2.0, 0.5])
    overlaps = np.array([0.5, 0.4, 0.3, 0.05, 0.3, 0.05, 0.1])
    kinds = builder.classify(re_deg, te_m, overlaps, gt_overlap=0.4, config=config)
    # large overlap: >= max(0.5 x 0.4, 0.05) = 0.2; small error: RE <= 30 deg and TE <= 0.6 m
    assert kinds.tolist() == [builder.CORRECT, builder.CORRECT, builder.WRONG_LARGE_OVERLAP_SMALL_ERROR,
                              builder.WRONG_SMALL_OVERLAP_SMALL_ERROR, builder.WRONG_LARGE_OVERLAP_LARGE_ERROR,
                              builder.WRONG_SMALL_OVERLAP_LARGE_ERROR, builder.WRONG_SMALL_OVERLAP_SMALL_ERROR]


@pytest.fixture(scope="module")
def built(pairs, tmp_path_factory):
    """One build of the sample pairs (3 overlapping + 1 false loop closure): (folder, manifest)."""
    root = tmp_path_factory.mktemp("built")
    return root, builder.build_dataset(pairs, root, _config(non_overlap_share=0.25), progress=False)


def test_labels_agree_with_re_te_of_the_stored_merged_clouds(pairs, built):
    root, _ = built
    checked = 0
    for name, shard in _read_all(root).items():
        summary = json.loads((root / name.replace(".npz", ".json")).read_text())
        pair = pairs[[e.name for e in pairs.entries].index(summary["name"])]
        source = voxel_downsample(pair.source, 0.05)
        for s in range(len(shard["labels"])):
            cloud = shard["points"][shard["offsets"][s]:shard["offsets"][s + 1]].astype(np.float64)
            tags = shard["tags"][shard["offsets"][s]:shard["offsets"][s + 1]]
            transform = _recover_transform(cloud[tags == SOURCE_TAG], source)
            re_deg, te_m = transform_errors(transform, pair.transform_gt)
            assert re_deg == pytest.approx(shard["re_deg"][s], abs=0.05)
            assert te_m == pytest.approx(shard["te_m"][s], abs=2e-3)
            assert shard["labels"][s] == int(re_deg < 15.0 and te_m < 0.30)
            assert (shard["kinds"][s] == builder.CORRECT) == bool(shard["labels"][s])
            checked += 1
    assert checked >= 40


def test_all_four_kinds_are_present_in_the_proportions_the_manifest_reports(built):
    root, manifest = built
    kinds = np.concatenate([shard["kinds"] for shard in _read_all(root).values()])
    reported = manifest["counts"]
    for k, name in enumerate(shards.KIND_NAMES):
        assert reported[name] == int(np.sum(kinds == k))
        assert reported[name] > 0, f"no sample of kind {name}"
    assert manifest["correct"] == int(np.sum(kinds == 0)) and manifest["wrong"] == int(np.sum(kinds > 0))
    # 3 overlapping pairs x 12 with a quarter correct, plus the false loop's wrong ones
    assert manifest["correct"] == 9
    table = builder.summary_table(manifest)
    assert f"{reported['correct']:>10,}" in table and "small overlap, small error" in table
    assert len(shards.MergedCloudDataset(root)) == sum(reported.values())


def test_false_loop_pairs_contribute_only_wrong_samples(built):
    root, manifest = built
    false_ids = [p["pair_id"] for p in manifest["pairs"] if p["false_loop"]]
    assert len(false_ids) == 1
    shard = shards.read_shard(root / f"shard_{false_ids[0]:06d}.npz")
    assert len(shard["labels"]) > 0 and not shard["labels"].any()
    assert manifest["origins"]["false_loop_sc2"] == len(shard["labels"])


def test_interrupted_sharded_parallel_build_equals_an_uninterrupted_one(pairs, built, tmp_path):
    root, manifest = built
    config = _config(non_overlap_share=0.25)
    builder.build_dataset(pairs, tmp_path, config, shard=(0, 2), progress=False, stop_after=1)  # interrupted
    assert len(list(tmp_path.glob("shard_*.npz"))) == 1
    (tmp_path / ".shard_000002.npz.tmp").write_bytes(b"partial")  # a write cut short must not matter
    builder.build_dataset(pairs, tmp_path, config, shard=(0, 2), progress=False, workers=2)  # restarted
    resumed_manifest = builder.build_dataset(pairs, tmp_path, config, shard=(1, 2), progress=False)
    straight, resumed = _read_all(root), _read_all(tmp_path)
    assert straight.keys() == resumed.keys()
    for name in straight:
        for array in straight[name]:
            np.testing.assert_array_equal(straight[name][array], resumed[name][array])
    assert resumed_manifest["counts"] == manifest["counts"]
    assert resumed_manifest["pairs_done"] == resumed_manifest["pairs_total"] == 4


def test_samples_per_pair_are_capped_and_pairs_below_min_overlap_skipped(pairs, tmp_path):
    config = _config(max_per_pair=5, min_overlap=0.25)
    selection = builder.select_pairs(pairs.entries, config)
    assert sorted(k for k, _ in selection) == [k for k, e in enumerate(pairs.entries) if e.overlap >= 0.25]
    builder.build_dataset(pairs, tmp_path, config, progress=False, stop_after=1)
    (shard,) = _read_all(tmp_path).values()
    assert len(shard["labels"]) == 5


def test_high_overlap_pairs_are_thinned_to_the_requested_ratio():
    from dpcr_ros.data.registration import PairEntry

    overlaps = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.25, 0.15, 0.05, 0.0]
    entries = [PairEntry(f"p{k}", "a", "b", np.eye(4), o) for k, o in enumerate(overlaps)]
    selection = builder.select_pairs(entries, _config(high_overlap_ratio=1.0, non_overlap_share=0.2))
    chosen = [overlaps[k] for k, false_loop in selection if not false_loop]
    assert sorted(o for o in chosen if o < 0.3) == [0.15, 0.25] and sum(o >= 0.3 for o in chosen) == 2
    assert [overlaps[k] for k, false_loop in selection if false_loop] == [0.0]  # round(0.2 / 0.8 * 4) = 1
    assert len(builder.select_pairs(entries, _config())) == 8  # default: every pair >= 0.1, as the paper


def test_bad_builder_settings_are_refused(pairs, tmp_path):
    with pytest.raises(DpcrError):
        builder.BuilderConfig(max_per_pair=0)
    with pytest.raises(DpcrError, match="shard"):
        builder.build_dataset(pairs, tmp_path, _config(), shard=(2, 2), progress=False)


@pytest.mark.parametrize("correct", [True, False])
def test_boundary_transforms_land_in_the_bands_around_the_label_boundary(correct):
    config = _config()
    rng = np.random.default_rng(1)
    transform_gt = make_transform(project_to_rotation(rng.normal(size=(3, 3))), rng.normal(size=3))
    errors = np.array([transform_errors(builder.boundary_transform(transform_gt, correct, rng, config), transform_gt)
                       for _ in range(300)])
    re_deg, te_m = errors[:, 0], errors[:, 1]
    re_band = (re_deg >= 5.0) & (re_deg < 15.0) if correct else (re_deg > 15.0) & (re_deg <= 30.0)
    te_band = (te_m >= 0.15) & (te_m < 0.30) if correct else (te_m > 0.30) & (te_m <= 0.60)
    if correct:
        assert np.all((re_deg < 15.0) & (te_m < 0.30))
    else:
        assert np.all((re_deg >= 15.0) | (te_m >= 0.30)) and np.all((re_deg <= 30.0) & (te_m <= 0.60))
    assert np.all(re_band | te_band)  # every one is next to the boundary on at least one error
    # each error alone and both together, about a third of the time each
    for share in (np.mean(re_band & ~te_band), np.mean(te_band & ~re_band), np.mean(re_band & te_band)):
        assert 0.2 < share < 0.47


def test_boundary_share_adds_samples_on_both_sides_and_leaves_the_rest_of_the_build_alone(pairs, built, tmp_path):
    root, _ = built
    config = _config(non_overlap_share=0.25, boundary_share=0.5, max_per_pair=24)  # 12 + 12 boundary
    manifest = builder.build_dataset(pairs, tmp_path, config, progress=False)
    assert manifest["origins"]["boundary"] == 3 * 12
    boundary = [d for p in range(manifest["pairs_total"])
                for d in json.loads((tmp_path / f"shard_{p:06d}.json").read_text())["samples"]
                if d["origin"] == "boundary"]
    correct = [d for d in boundary if d["kind"] == builder.CORRECT]
    assert len(correct) == len(boundary) // 2
    assert all(d["re_deg"] <= 30.0 and d["te_m"] <= 0.6 for d in boundary)
    assert all(d["kind"] in (builder.WRONG_LARGE_OVERLAP_SMALL_ERROR, builder.WRONG_SMALL_OVERLAP_SMALL_ERROR)
               for d in boundary if d["kind"] != builder.CORRECT)
    # the samples of overlapping pairs that are not boundary ones are those of a build without them
    overlapping = {f"shard_{p['pair_id']:06d}.npz" for p in manifest["pairs"] if not p["false_loop"]}
    assert len(overlapping) == 3
    for name in overlapping:
        shard, with_boundary = shards.read_shard(root / name), shards.read_shard(tmp_path / name)
        keep = len(shard["labels"])
        np.testing.assert_array_equal(with_boundary["re_deg"][:keep], shard["re_deg"])


def test_non_overlap_share_one_uses_every_non_overlapping_pair_and_no_other():
    from dpcr_ros.data.registration import PairEntry

    overlaps = [0.9, 0.25, 0.0, 0.01, 0.0]
    entries = [PairEntry(f"p{k}", "a", "b", np.eye(4), o) for k, o in enumerate(overlaps)]
    selection = builder.select_pairs(entries, _config(non_overlap_share=1.0))
    assert sorted(selection) == [(2, True), (3, True), (4, True)]
