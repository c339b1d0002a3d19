"""Procedural scenes scanned by simulated sensors: training scans with exact poses and viewpoints.

3DMatch cannot be downloaded here, so the Decision PCR dataset (paper Sec. 3.2, docs/METHOD.md section 5) is built
from scans of procedural scenes instead:

* indoor scenes: rooms of varied size (walls with doors and windows, floor, ceiling, wall fixtures) furnished with
  cabinets, tables, desks, shelves, chairs, sofas, beds, cylinders, organic "blobs" (plants, cushions, bags) and
  clutter; scanned by a hand-held RGB-D camera (Kinect-like pinhole, fx = 585 at 640 x 480) moving along a smooth
  trajectory. A stretch of frames is fused into one fragment expressed in the frame of its FIRST camera, like a
  3DMatch fragment (docs/METHOD.md section 3: its viewpoint is the origin looking along +z).
* outdoor scenes: a road through ground with relief, building facades with fixtures, trees, bushes, poles, parked
  cars; scanned by a spinning LiDAR (HDL-64E-like by default) driven along the road; one fragment is one scan in the
  sensor frame (x forward, y left, z up), like a KITTI scan.

Sensor effects: Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, disparity quantisation (1/8
pixel, i.e. a depth step of 2.85e-3 z^2 m), random dropout, grazing-angle dropout, per-object dropout (dark or
shiny materials, foliage), range limits; LiDAR range noise and 2 mm range quantisation.

Everything is deterministic for a seed: scenes, trajectories and sensor noise draw from numpy Generators only.
Ray casting is open3d's RaycastingScene, single-threaded (``nthreads=1``) so that worker processes do not fight
over the cores.

One file per concept (each imports only the ones above it):

* scene.py: Scene (triangle-mesh parts and the sensor path) and the mesh builder the scenes are made with;
* sensors.py: PinholeCamera, SpinningLidar (LIDAR_MODELS), SensorEffects; scan_rgbd, scan_lidar -> Fragment;
* indoor.py: make_indoor_scene and the indoor camera loop;
* outdoor.py: make_outdoor_scene (OUTDOOR_STYLES) and the LiDAR's pose along the road;
* fragments.py: FragmentConfig, make_scene, scan_fragment, scene_fragments, relative_transform, fragment_overlap;
* pairs.py: SimulatedPair, make_pair_with_overlap, make_sample_pairs, make_plane_cut_pair;
* false_loops.py: self-similar false loop closures (make_self_similar_pair, twin_room_placement);
* drives.py: Drive (a LiDAR scan sequence with a ground-truth pose per scan), path_poses, town_drive (a town block
  lapped both ways and a twin of its first street), for running a SLAM system (benchmarks/slam_loop_closure.py);
* building.py: corridor_drive (a LiDAR carried through a building's corridor ring and a twin wing);
* box_views.py: ray-cast views of a fixed box room and a box street (single frames, short fused fragments,
  LiDAR scans), for SVC tests and benchmarks that check thresholds on known geometry;
* analytic.py: a point-sampled room corner (surfaces sampled uniformly, no sensor), for feature and SC2 tests.
"""

from dpcr_ros.data.simulator.false_loops import (OUTDOOR_SELF_SIMILAR_PLACES, OUTDOOR_TWIN_OFFSET_M,
                                                 SELF_SIMILAR_PLACES, make_self_similar_pair, self_similar_places,
                                                 twin_room_placement)
from dpcr_ros.data.simulator.fragments import (SCENE_KINDS, FragmentConfig, fragment_overlap, make_scene,
                                               overlap_distance_m, relative_transform, scan_fragment,
                                               scene_fragments)
from dpcr_ros.data.simulator.indoor import make_indoor_scene
from dpcr_ros.data.simulator.outdoor import OUTDOOR_LANE_OFFSET_M, OUTDOOR_STYLES, make_outdoor_scene
from dpcr_ros.data.simulator.pairs import (SimulatedPair, make_pair_with_overlap, make_plane_cut_pair,
                                           make_sample_pairs)
from dpcr_ros.data.simulator.scene import Scene
from dpcr_ros.data.simulator.sensors import (LIDAR_MODELS, Fragment, PinholeCamera, SensorEffects, SpinningLidar,
                                             scan_lidar, scan_rgbd)

__all__ = [
    "FragmentConfig", "Fragment", "LIDAR_MODELS", "OUTDOOR_LANE_OFFSET_M", "OUTDOOR_SELF_SIMILAR_PLACES",
    "OUTDOOR_STYLES", "OUTDOOR_TWIN_OFFSET_M", "PinholeCamera", "SCENE_KINDS", "SELF_SIMILAR_PLACES", "Scene",
    "SensorEffects", "SimulatedPair", "SpinningLidar", "fragment_overlap", "make_indoor_scene",
    "make_outdoor_scene", "make_pair_with_overlap", "make_plane_cut_pair", "make_sample_pairs", "make_scene",
    "make_self_similar_pair", "overlap_distance_m", "relative_transform", "scan_fragment", "scan_lidar",
    "scan_rgbd", "scene_fragments", "self_similar_places", "twin_room_placement",
]
