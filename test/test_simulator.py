"""The scan simulator: fragments agree with their scene and poses, overlaps are as requested, sensors behave."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # open3d's TSDF integration crawls when OpenMP threads contend

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcr_ros.data import simulator
from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import perturb_transform, transform_points

# small, fast scans: one ray per 8 pixels, few frames
_FAST = simulator.FragmentConfig(frames=4, camera=simulator.PinholeCamera(stride=8), resolution_m=0.015)


@pytest.fixture(scope="module")
def indoor_scene():
    return simulator.make_indoor_scene(7)


def _distance_to_mesh(scene, points_scene):
    import open3d as o3d

    raycaster = o3d.t.geometry.RaycastingScene()
    for vertices, triangles, _ in scene.parts:
        raycaster.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
    return raycaster.compute_distance(o3d.core.Tensor(points_scene.astype(np.float32))).numpy()


def _plane_scene(depth_m: float) -> simulator.Scene:
    """A 20 m x 20 m wall facing the camera (camera at the origin looking along +y in the scene)."""
    vertices = np.array([[-10, depth_m, -10], [10, depth_m, -10], [10, depth_m, 10], [-10, depth_m, 10]], np.float32)
    return simulator.Scene(kind="indoor", parts=[(vertices, np.array([[0, 1, 2], [0, 2, 3]], np.uint32), 0.0)],
                           path_samples=np.zeros((1, 3)), seed=0)


def _camera_looking_along_y() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # optical axes: x right, y down, z forward
    return pose


def test_rgbd_fragment_points_lie_on_the_scene_surfaces_under_their_pose(indoor_scene):
    fragment = simulator.scan_fragment(indoor_scene, 0.2, np.random.default_rng(0), _FAST)
    distances = _distance_to_mesh(indoor_scene, transform_points(fragment.pose, fragment.points))
    # noise sigma at 3.5 m is 1.2 + 1.9 * 3.1^2 = 19.5 mm, disparity steps ~3.5 cm there; most points are nearer
    assert np.median(distances) < 0.01
    assert np.quantile(distances, 0.95) < 0.04
    wrong = perturb_transform(fragment.pose, 10.0, 0.2, np.random.default_rng(1))
    wrong_distances = _distance_to_mesh(indoor_scene, transform_points(wrong, fragment.points))
    assert np.median(wrong_distances) > max(0.02, 3 * np.median(distances))


def test_overlapping_fragments_coincide_under_ground_truth_within_noise(indoor_scene):
    rng = np.random.default_rng(2)
    pair = simulator.make_pair_with_overlap(indoor_scene, 0.5, rng, _FAST)
    moved = transform_points(pair.transform_gt, pair.source.points)
    distances, _ = cKDTree(pair.target.points).query(moved, distance_upper_bound=0.05)
    close = distances[np.isfinite(distances)]
    assert len(close) > 0.3 * len(moved)
    assert np.median(close) < 0.012  # two noisy 1 cm samplings of the same surfaces
    wrong = perturb_transform(pair.transform_gt, 10.0, 0.2, rng)
    assert overlap_ratio(pair.source.points, pair.target.points, wrong) < 0.5 * pair.overlap


def test_fragment_is_expressed_in_its_first_camera_frame(indoor_scene):
    fragment = simulator.scan_fragment(indoor_scene, 0.6, np.random.default_rng(3), _FAST)
    np.testing.assert_allclose(fragment.sensor_pose, np.eye(4))
    np.testing.assert_allclose(fragment.sensor_trajectory[0], np.eye(4), atol=1e-12)
    assert np.median(fragment.points[:, 2]) > 0.4  # in front of the first camera (+z)
    assert len(fragment.sensor_trajectory) == _FAST.frames


@pytest.mark.parametrize("requested", [0.6, 0.2])
def test_pair_overlap_matches_the_requested_overlap(indoor_scene, requested):
    pair = simulator.make_pair_with_overlap(indoor_scene, requested, np.random.default_rng(4), _FAST,
                                            tolerance=0.04, max_scans=12)
    assert abs(pair.overlap - requested) <= 0.06
    recomputed = overlap_ratio(pair.source.points, pair.target.points, pair.transform_gt, 0.05)
    assert recomputed == pytest.approx(pair.overlap)


def test_zero_overlap_pair_does_not_overlap(indoor_scene):
    pair = simulator.make_pair_with_overlap(indoor_scene, 0.0, np.random.default_rng(5), _FAST)
    assert pair.overlap < 0.02


def test_simulation_is_deterministic_for_a_seed():
    first = simulator.scene_fragments(simulator.make_indoor_scene(11), 2, np.random.default_rng(1), _FAST)
    again = simulator.scene_fragments(simulator.make_indoor_scene(11), 2, np.random.default_rng(1), _FAST)
    other = simulator.scene_fragments(simulator.make_indoor_scene(12), 2, np.random.default_rng(1), _FAST)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.pose, b.pose)
    assert not np.array_equal(first[0].pose, other[0].pose)


def test_depth_noise_grows_with_depth_like_a_kinect():
    spreads = {}
    for depth in (1.0, 3.0):
        scene = _plane_scene(depth)
        fragment = simulator.scan_rgbd(scene, _camera_looking_along_y()[None], np.random.default_rng(0),
                                       simulator.PinholeCamera(stride=4),
                                       simulator.SensorEffects(disparity_step=0.0), resolution_m=None,
                                       fusion="points")
        spreads[depth] = np.std(fragment.points[:, 2] - depth)
    for depth, spread in spreads.items():
        expected = 0.0012 + 0.0019 * (depth - 0.4) ** 2
        assert spread == pytest.approx(expected, rel=0.15)


def test_disparity_quantisation_puts_depths_on_discrete_levels():
    fragment = simulator.scan_rgbd(_plane_scene(2.5), _camera_looking_along_y()[None], np.random.default_rng(0),
                                   simulator.PinholeCamera(stride=8), resolution_m=None, fusion="points")
    levels = np.unique(np.round(fragment.points[:, 2], 6))
    assert len(levels) < 15  # sigma ~1 cm over steps of 2.85e-3 * 2.5^2 = 1.8 cm
    assert np.min(np.diff(levels)) > 0.01


def test_range_limits_and_random_dropout_remove_returns():
    camera = simulator.PinholeCamera(stride=8, max_range_m=2.0)
    effects = simulator.SensorEffects(dropout=0.3, disparity_step=0.0)
    far = simulator.scan_rgbd(_plane_scene(2.0), _camera_looking_along_y()[None], np.random.default_rng(0),
                              simulator.PinholeCamera(stride=8), effects, resolution_m=None, fusion="points")
    rays = (640 // 8) * (480 // 8)
    assert len(far.points) == pytest.approx(0.7 * rays, rel=0.05)
    with pytest.raises(DpcrError, match="saw nothing"):
        simulator.scan_rgbd(_plane_scene(2.5), _camera_looking_along_y()[None], np.random.default_rng(0), camera)


def test_lidar_scan_is_in_the_sensor_frame_and_matches_the_scene():
    scene = simulator.make_outdoor_scene(3)
    lidar = simulator.SpinningLidar(beams=16, azimuth_steps=360)
    config = simulator.FragmentConfig(lidar=lidar)
    fragment = simulator.scan_fragment(scene, 0.5, np.random.default_rng(0), config)
    ranges = np.linalg.norm(fragment.points, axis=1)
    assert ranges.min() >= lidar.min_range_m - 0.1 and ranges.max() <= lidar.max_range_m + 0.1
    assert fragment.sensor.as_dict()["model"] == "spherical"
    distances = _distance_to_mesh(scene, transform_points(fragment.pose, fragment.points))
    assert np.median(distances) < 0.03  # 2 cm range noise


def test_tsdf_fusion_thins_the_noise_of_many_frames():
    camera = simulator.PinholeCamera(stride=8)
    poses = np.repeat(_camera_looking_along_y()[None], 10, axis=0)
    poses[:, 0, 3] = np.linspace(0.0, 0.2, 10)  # a short sideways sweep
    raw = simulator.scan_rgbd(_plane_scene(2.5), poses, np.random.default_rng(0), camera, fusion="points",
                              resolution_m=None)
    fused = simulator.scan_rgbd(_plane_scene(2.5), poses, np.random.default_rng(0), camera, fusion="tsdf",
                                resolution_m=0.015)
    # the plane is z = 2.5 in the first camera frame
    assert np.std(fused.points[:, 2] - 2.5) < 0.5 * np.std(raw.points[:, 2] - 2.5)


def test_sample_pairs_carry_viewpoints_and_span_overlaps():
    pairs = simulator.make_sample_pairs(seed=1, overlaps=(0.6, 0.0))
    assert pairs[0].overlap > 0.45 and pairs[1].overlap < 0.05
    for pair in pairs:
        assert pair.source_viewpoint.model == "pinhole"
        np.testing.assert_allclose(pair.source_viewpoint.pose, np.eye(4))
        assert pair.source.shape[1] == 3 and len(pair.target) > 500


def test_unknown_scene_kind_is_refused():
    with pytest.raises(DpcrError, match="unknown scene kind"):
        simulator.make_scene("underwater", 0)


@pytest.fixture(scope="module")
def twin_room_loop(indoor_scene):
    return simulator.make_self_similar_pair(indoor_scene, "twin_room", np.random.default_rng(4), _FAST)


def test_twin_room_false_loop_has_no_overlap_under_ground_truth_but_looks_like_a_true_pair(twin_room_loop):
    loop = twin_room_loop
    assert loop.overlap == 0.0
    assert overlap_ratio(loop.source.points, loop.target.points, loop.transform_gt, 0.075) == 0.0
    # overlaid as the clouds suggest, they coincide like a high-overlap pair
    assert overlap_ratio(loop.source.points, loop.target.points, loop.look_alike_transform, 0.075) > 0.3
    # and the look-alike transform is far from the truth: a verifier that accepts it closes a false loop
    from dpcr_ros.geometry import transform_errors

    _, te_m = transform_errors(loop.look_alike_transform, loop.transform_gt)
    assert te_m > 3.0


def test_twin_room_copy_is_apart_from_the_room(indoor_scene):
    rng = np.random.default_rng(0)
    corners = np.array([[x, y, 1.0] for x in (0, indoor_scene.params["width_m"])
                        for y in (0, indoor_scene.params["depth_m"])])
    for _ in range(8):
        moved = transform_points(simulator.twin_room_placement(indoor_scene, rng), corners)
        # the copy's footprint is a rotated rectangle: its corners and centre lie outside the original room
        inside = ((moved[:, 0] > -0.1) & (moved[:, 0] < indoor_scene.params["width_m"] + 0.1)
                  & (moved[:, 1] > -0.1) & (moved[:, 1] < indoor_scene.params["depth_m"] + 0.1))
        assert not inside.any() and not np.allclose(moved, corners)


def test_room_halves_are_disjoint_parts_of_one_scan_placed_apart(indoor_scene):
    loop = simulator.make_self_similar_pair(indoor_scene, "room_halves", np.random.default_rng(5), _FAST)
    assert loop.overlap == 0.0
    # where they really were, the two parts are side by side but share no point (the dropped wedge)
    tree = cKDTree(loop.target.points)
    gap, _ = tree.query(transform_points(loop.look_alike_transform, loop.source.points))
    assert gap.min() > 0.075
    assert min(len(loop.source.points), len(loop.target.points)) > 0.3 * max(len(loop.source.points),
                                                                              len(loop.target.points))


def test_simulate_writes_self_similar_loops_only_against_each_other(tmp_path):
    from dpcr_ros.cli import simulate
    from dpcr_ros.data.sources.threedmatch import ThreeDMatchScene

    folder = simulate.write_scene(tmp_path, 0, "indoor", 0, seed=2, config=_FAST, self_similar_loops=2)
    scene = ThreeDMatchScene(folder)
    assert [(e.source, e.target) for e in scene.entries] == [("cloud_bin_1", "cloud_bin_0"),
                                                             ("cloud_bin_3", "cloud_bin_2")]
    assert all(e.overlap == 0.0 for e in scene.entries)
    import json

    loops = json.loads((folder / "scene.json").read_text())["self_similar_loops"]
    assert [loop["place"] for loop in loops] == ["twin_room", "room_halves"]


def test_twin_room_copy_leaves_out_parts_of_the_room(indoor_scene):
    # with every part but floor and ceiling left out, the copy's scan sees only those two planes
    loop = simulator.make_self_similar_pair(indoor_scene, "twin_room", np.random.default_rng(4), _FAST,
                                            twin_changes=1.0)
    in_original_room = transform_points(loop.target.pose @ loop.look_alike_transform, loop.source.points)
    height = indoor_scene.params["height_m"]
    on_planes = (np.abs(in_original_room[:, 2]) < 0.05) | (np.abs(in_original_room[:, 2] - height) < 0.05)
    assert on_planes.mean() > 0.99
