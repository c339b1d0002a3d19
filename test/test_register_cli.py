"""The ``register`` console script end to end on two small cloud files written by the test."""

import json

import numpy as np
import pytest

from dpcr_ros.clouds import save_cloud
from dpcr_ros.cli.register import main
from dpcr_ros.data import simulator
from dpcr_ros.geometry import transform_errors


@pytest.fixture(scope="module")
def cloud_files(tmp_path_factory):
    pair = simulator.make_sample_pairs(0, overlaps=(0.6,))[0]  # two simulated RGB-D fragments, ~60 % overlap
    folder = tmp_path_factory.mktemp("clouds")
    save_cloud(folder / "source.ply", pair.source)
    np.save(folder / "target.npy", pair.target)
    np.save(folder / "transform_gt.npy", pair.transform_gt)
    return folder, pair.transform_gt


def test_register_recovers_the_pose_and_writes_json(cloud_files, capsys):
    folder, transform_gt = cloud_files
    out = folder / "verdict.json"
    status = main([str(folder / "source.ply"), str(folder / "target.npy"), "--voxel", "0.08",
                   "--scorer", "inlier_count", "--transform-gt", str(folder / "transform_gt.npy"), "--json", str(out)])
    assert status == 0
    printed = capsys.readouterr().out
    assert "transform (source -> target)" in printed and "seconds per stage" in printed and "sc2" in printed
    report = json.loads(out.read_text())
    re_deg, te_m = transform_errors(np.array(report["transform"]), transform_gt)
    assert re_deg < 2.0 and te_m < 0.05
    assert np.isclose(report["re_deg"], re_deg)
    assert report["scorer"] == "inlier_count" and report["accepted"] is None and report["svc"] is False
    assert set(report["timings_s"]) >= {"load", "features", "matching", "sc2", "scoring", "total"}
    assert report["counts"]["hypotheses"] > 10


def test_register_with_chamfer_scorer_and_svc_runs(cloud_files, capsys):
    folder, _ = cloud_files
    status = main([str(folder / "source.ply"), str(folder / "target.npy"), "--voxel", "0.08",
                   "--scorer", "chamfer", "--max-kept", "20", "--svc"])
    printed = capsys.readouterr().out
    assert status in (0, 1)  # SVC with assumed viewpoints may reject everything on a non-sensor-frame scene
    assert "scorer chamfer, SVC on" in printed


def test_missing_file_is_a_clear_error(tmp_path, capsys):
    status = main([str(tmp_path / "absent.ply"), str(tmp_path / "absent.npy")])
    assert status == 2
    assert "does not exist" in capsys.readouterr().err


def test_bad_voxel_is_a_clear_error(cloud_files, capsys):
    folder, _ = cloud_files
    status = main([str(folder / "source.ply"), str(folder / "target.npy"), "--voxel", "-1"])
    assert status == 2
    assert "--voxel" in capsys.readouterr().err


def test_unknown_scorer_is_refused_by_the_parser(cloud_files):
    folder, _ = cloud_files
    with pytest.raises(SystemExit):
        main([str(folder / "source.ply"), str(folder / "target.npy"), "--scorer", "magic"])


def test_register_prints_the_refined_result_beside_the_unrefined_one(cloud_files, capsys):
    folder, transform_gt = cloud_files
    out = folder / "refined.json"
    status = main([str(folder / "source.ply"), str(folder / "target.npy"), "--voxel", "0.08",
                   "--scorer", "inlier_count", "--refine", "--transform-gt", str(folder / "transform_gt.npy"), "--json", str(out)])
    assert status == 0
    printed = capsys.readouterr().out
    assert "unrefined score" in printed and "refined (ICP): score" in printed and "published:" in printed
    report = json.loads(out.read_text())
    refinement, selection = report["refinement"], report["selection"]
    assert refinement["correction_deg"] >= 0 and 0 < refinement["fitness"] <= 1
    assert "re_deg" in refinement and "re_deg" in selection
    assert report["timings_s"]["refine"] > 0
    published = refinement if refinement["published"] else selection
    np.testing.assert_allclose(report["transform"], published["transform"])
    assert report["score"] == published["score"]
    assert transform_errors(np.array(report["transform"]), transform_gt)[0] < 2.0


def test_register_no_refine_reports_the_selection_only(cloud_files, capsys):
    folder, _ = cloud_files
    out = folder / "unrefined.json"
    assert main([str(folder / "source.ply"), str(folder / "target.npy"), "--voxel", "0.08",
                 "--scorer", "inlier_count", "--no-refine", "--json", str(out)]) == 0
    assert "refinement: off" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["refinement"] is None and report["transform"] == report["selection"]["transform"]
    assert report["timings_s"]["refine"] == 0.0


def test_register_and_the_node_reach_the_same_verdict_by_default(shared_data, shared_manifest, tmp_path, capsys,
                                                                 context):
    """Both build their verifier through presets: same scorer, thresholds and (no) viewpoints on a real pair."""
    from dpcr_ros.pipeline import Verifier
    from dpcr_ros.ros.verifier_node import VerifierNode

    pair = next(p for p in shared_manifest["pairs"] if p["name"] == "redkitchen_frames_10_to_0")
    source, target = np.load(shared_data / f"{pair['src']}.npy"), np.load(shared_data / f"{pair['tgt']}.npy")
    np.save(tmp_path / "source.npy", source)
    np.save(tmp_path / "target.npy", target)
    assert main([str(tmp_path / "source.npy"), str(tmp_path / "target.npy"), "--json", str(tmp_path / "v.json")]) == 0
    report = json.loads((tmp_path / "v.json").read_text())
    node = VerifierNode(context=context, namespace="register_twin")
    try:
        verdict = Verifier(node._config, node._scorer).verify(  # noqa: SLF001 - the node's own verifier
            source, target, None, node._source_viewpoint, node._target_viewpoint)  # noqa: SLF001
    finally:
        node.destroy_node()
    assert report["scorer"] == "decision_kpcnn" and report["svc"] is False
    assert report["selected_index"] == verdict.selection.index
    assert report["score"] == pytest.approx(verdict.score, abs=1e-6)
    assert report["accepted"] == verdict.accepted
