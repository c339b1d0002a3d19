"""The demo's sample pairs (what scripts/demo.sh replays through the node): four pairs of one simulated scene with
their sensors' viewpoints, and SC2's hypotheses for them from the pipeline's own front end. ros/bag_tools.py writes
them into the bundled sample bags."""

from __future__ import annotations

import numpy as np

SAMPLE_KINDS = ("indoor", "outdoor")  # = the node's presets
# per kind: the bundled sample's seed, the voxel (m) its clouds are stored and its front end runs at, and the SC2
# hypotheses kept per pair
SAMPLE_DEFAULTS = {"indoor": (0, 0.05, 200), "outdoor": (101, 0.30, 100)}


def sample_pairs(kind: str = "indoor", seed: int | None = None) -> list:
    """The four pairs of the ``kind``'s sample (seed None: the bundled sample's): indoor
    data.simulator.make_sample_pairs (a 3DMatch-like, two 3DLoMatch-like and one non-overlapping pair of RGB-D
    fragments), outdoor :func:`outdoor_sample_pairs` (LiDAR loop closures)."""
    if kind not in SAMPLE_KINDS:
        raise ValueError(f"kind must be one of {SAMPLE_KINDS}, got {kind!r}")
    seed = SAMPLE_DEFAULTS[kind][0] if seed is None else seed
    if kind == "indoor":
        from dpcr_ros.data.simulator import make_sample_pairs

        return make_sample_pairs(seed)
    return outdoor_sample_pairs(seed)


def outdoor_sample_pairs(seed: int = 101, lidar: str = "hdl32", style: str = "street") -> list:
    """Four LiDAR loop-closure candidates (data.registration.RegistrationPair) of one simulated drive through
    ``make_outdoor_scene(seed, style)``, scanned by LIDAR_MODELS[``lidar``]:

    * ``loop_same_direction``: the place revisited driving the same way (high overlap, ~0.7 asked);
    * ``loop_other_direction``: revisited driving the other way, one lane over (~0.5 asked);
    * ``plane_cut``: two nearby scans cut apart by a vertical plane (low overlap, ~0.2 asked);
    * ``false_loop_twin_street``: a scan of a look-alike parallel street; the ground truth puts it 300 m away
      (overlap 0), so any transform a verifier accepts is a false loop closure.

    Training scenes come from SeedSequence-drawn seeds, so a small seed passed straight to the scene is not one of
    them. Overlaps are measured (source points within the outdoor overlap distance of the target)."""
    from dpcr_ros.data.registration import RegistrationPair
    from dpcr_ros.data.simulator import (LIDAR_MODELS, FragmentConfig, make_outdoor_scene, make_pair_with_overlap,
                                         make_plane_cut_pair, make_self_similar_pair)

    scene = make_outdoor_scene(seed, style)
    config = FragmentConfig(lidar=LIDAR_MODELS[lidar])
    rng = np.random.default_rng([seed, 3])
    simulated = [("loop_same_direction", make_pair_with_overlap(scene, 0.7, rng, config)),
                 ("loop_other_direction", make_pair_with_overlap(scene, 0.5, rng, config, reverse=True)),
                 ("plane_cut", make_plane_cut_pair(scene, 0.2, rng, config)),
                 ("false_loop_twin_street", make_self_similar_pair(scene, "twin_street", rng, config))]
    return [RegistrationPair(name=name, source=pair.source.points, target=pair.target.points,
                             transform_gt=pair.transform_gt, overlap=pair.overlap,
                             source_viewpoint=pair.source.viewpoint(), target_viewpoint=pair.target.viewpoint(),
                             false_loop=name.startswith("false_loop"))
            for name, pair in simulated]


def sc2_hypotheses(source: np.ndarray, target: np.ndarray, voxel_m: float, max_hypotheses: int,
                    preset: str = "indoor", source_origin: np.ndarray | None = None,
                    target_origin: np.ndarray | None = None) -> np.ndarray:
    """SC2's best ``max_hypotheses`` for two voxelised clouds: the pipeline's own front end of ``preset`` at
    ``voxel_m`` (outdoor: the outdoor correspondence count and SC2 thresholds), normals oriented to the sensors."""
    from dpcr_ros.features import FeatureConfig
    from dpcr_ros.pipeline import fpfh_sc2_hypotheses
    from dpcr_ros.sc2 import SC2Config

    if preset == "outdoor":
        features = FeatureConfig.for_voxel(voxel_m, FeatureConfig.outdoor().max_correspondences)
        sc2 = SC2Config.outdoor()
    else:
        features, sc2 = FeatureConfig.for_voxel(voxel_m), SC2Config.indoor()
    _, generated = fpfh_sc2_hypotheses(source, target, features, sc2, source_origin=source_origin,
                                       target_origin=target_origin)
    return generated.hypotheses[:max_hypotheses]
