"""``simulate``: write a simulated registration benchmark to disk in the 3DMatch layout.

    simulate --scenes 20 --fragments-per-scene 16 --kind indoor --seed 0 --out sim_3dmatch
    simulate --scenes 20 --fragments-per-scene 0 --self-similar-loops 4 --seed 0 --out sim_false_loops

Each scene becomes a folder ``scene_NNNN`` with ``cloud_bin_k.npy`` (or .ply), ``gt.log`` (every fragment pair
i < j: the matrix maps fragment j into fragment i), ``gt_overlap.log``, ``viewpoints.json`` (sensor pose in the
fragment frame + camera model) and ``scene.json`` (scene parameters, fragment poses in the scene frame). Files are
written atomically and ``scene.json`` last, so an interrupted run resumes at the first unfinished scene.
The same loaders read it as real 3DMatch data (``dpcr_ros.data.sources.threedmatch.ThreeDMatchScene``, through ``dpcr_ros.data.pairs``).

``--self-similar-loops K`` adds K false loop closures per scene that look like true ones
(simulator.make_self_similar_pair, alternating twin_room / room_halves indoors, twin_street / other_street
outdoors; ``--twin-changes``: how much a twin differs): two more fragments each, listed in gt.log
only against each other (overlap 0 under the ground truth); scene.json's ``self_similar_loops`` names them with
their place and the look-alike transform. With ``--fragments-per-scene 0`` a benchmark holds only such pairs
(``build_dataset --non-overlap-share 1`` turns every one into false-loop samples). The ordinary fragments do not
depend on K: the false loops draw from their own generator.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before open3d: its TSDF integration crawls with contending threads


def write_scene(out: Path, index: int, kind: str, fragments_per_scene: int, seed: int, fmt: str = "npy",
                config=None, min_overlap: float = 0.0, self_similar_loops: int = 0,
                twin_changes: float = 0.3, mixed_lidar: bool = False, style: str | None = None,
                plane_cuts: int = 0) -> Path:
    """Simulate scene ``index`` of a benchmark with base ``seed`` and write it under ``out``; returns its folder.

    ``config`` is a simulator.FragmentConfig (default: its defaults); ``self_similar_loops`` false loop pairs that
    look alike are added after the ordinary fragments (module docstring). Outdoor, ``mixed_lidar`` gives each scene
    one of simulator.LIDAR_MODELS (drawn from the scene's seed), ``style`` fixes the place (None: drawn) and
    ``plane_cuts`` low-overlap pairs (simulator.make_plane_cut_pair, overlap 0.08 - 0.4) are added per scene."""
    import numpy as np

    from dpcr_ros.clouds import save_cloud
    from dpcr_ros.data import simulator
    from dpcr_ros.data.sources.threedmatch import write_overlap_log, write_redwood_log

    folder = out / f"scene_{index:04d}"
    folder.mkdir(parents=True, exist_ok=True)
    scene_seed = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
    scene = simulator.make_outdoor_scene(scene_seed, style) if kind == "outdoor" else simulator.make_scene(kind,
                                                                                                          scene_seed)
    config = simulator.FragmentConfig() if config is None else config
    if kind == "outdoor" and mixed_lidar:
        models = sorted(simulator.LIDAR_MODELS)
        config = replace(config, lidar=simulator.LIDAR_MODELS[models[scene_seed % len(models)]])
    fragments = simulator.scene_fragments(scene, fragments_per_scene, np.random.default_rng([scene_seed, 7]),
                                          config) if fragments_per_scene else []
    loop_rng = np.random.default_rng([scene_seed, 11])
    loops = []
    cut_rng = np.random.default_rng([scene_seed, 13])
    for k in range(plane_cuts):  # low-overlap pairs, listed only against each other like the false loops
        pair = simulator.make_plane_cut_pair(scene, float(cut_rng.uniform(0.08, 0.4)), cut_rng, config)
        pair.target.name, pair.source.name = f"cloud_bin_{len(fragments)}", f"cloud_bin_{len(fragments) + 1}"
        loops.append({"target": pair.target.name, "source": pair.source.name, "place": pair.place,
                      "target_index": len(fragments), "source_index": len(fragments) + 1,
                      "look_alike_transform": pair.transform_gt.tolist()})
        fragments += [pair.target, pair.source]
    for k in range(self_similar_loops):
        places = simulator.self_similar_places(kind)
        place = places[(index + k) % len(places)]
        pair = simulator.make_self_similar_pair(scene, place, loop_rng, config, twin_changes=twin_changes)
        pair.target.name, pair.source.name = f"cloud_bin_{len(fragments)}", f"cloud_bin_{len(fragments) + 1}"
        loops.append({"target": pair.target.name, "source": pair.source.name, "place": place,
                      "target_index": len(fragments), "source_index": len(fragments) + 1,
                      "look_alike_transform": pair.look_alike_transform.tolist()})
        fragments += [pair.target, pair.source]
    ordinary = len(fragments) - 2 * len(loops)
    for fragment in fragments:
        save_cloud(folder / f"{fragment.name}.{fmt}", fragment.points)
    distance = simulator.overlap_distance_m(kind)
    log, overlaps = [], {}
    for i in range(ordinary):
        for j in range(i + 1, ordinary):
            overlap = simulator.fragment_overlap(fragments[j], fragments[i], distance)  # source j, target i
            if overlap < min_overlap:
                continue
            log.append((i, j, len(fragments), simulator.relative_transform(fragments[j], fragments[i])))
            overlaps[(i, j)] = overlap
    for loop in loops:  # only against each other: a false loop that looks like a true one, or a plane cut
        i, j = loop["target_index"], loop["source_index"]
        log.append((i, j, len(fragments), simulator.relative_transform(fragments[j], fragments[i])))
        overlaps[(i, j)] = simulator.fragment_overlap(fragments[j], fragments[i], distance)
    write_redwood_log(folder / "gt.log", log)
    write_overlap_log(folder / "gt_overlap.log", overlaps)
    viewpoints = {f.name: f.viewpoint_dict() for f in fragments}
    _write_json(folder / "viewpoints.json", viewpoints)
    _write_json(folder / "scene.json", {
        "kind": kind, "seed": scene_seed, "benchmark_seed": seed, "index": index, "params": _plain(scene.params),
        "overlap_distance_m": distance, "lidar": config.lidar.as_dict() if kind == "outdoor" else None,
        "fragments": {f.name: {"pose": f.pose.tolist(), "points": len(f.points),
                                                                "sensor_trajectory": f.sensor_trajectory.tolist()}
                                                       for f in fragments},
        "self_similar_loops": loops})
    return folder


def _plain(value):
    """JSON-friendly copy of numpy-laden scene parameters."""
    import numpy as np

    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _write_json(path: Path, value) -> None:
    from dpcr_ros import files

    files.write_text(path, json.dumps(value, indent=1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="simulate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--fragments-per-scene", type=int, default=16,
                        help="fragments per scene (default 16; 0 with --self-similar-loops: only those pairs)")
    parser.add_argument("--kind", choices=("indoor", "outdoor"), default="indoor")
    parser.add_argument("--seed", type=int, default=0, help="benchmark seed: same seed, same benchmark")
    parser.add_argument("--out", type=Path, required=True, help="output folder (created)")
    parser.add_argument("--format", choices=("npy", "ply"), default="npy", help="fragment file format")
    parser.add_argument("--resolution", type=float, default=0.01,
                        help="indoor TSDF voxel in metres (default 0.01; 3DMatch uses ~0.006)")
    parser.add_argument("--frames", type=int, default=16, help="depth frames fused per indoor fragment (default 16)")
    parser.add_argument("--stride", type=int, default=4,
                        help="indoor: one ray per STRIDE pixels of the 640 x 480 camera (default 4)")
    parser.add_argument("--fusion", choices=("tsdf", "points"), default="tsdf",
                        help="indoor: tsdf fuses the frames like a 3DMatch fragment (default); points keeps every "
                             "depth pixel, raw per-frame noise and disparity steps (with --frames 1: single frames, "
                             "like the shared real Kinect frames)")
    parser.add_argument("--self-similar-loops", type=int, default=0,
                        help="false loop closures that look alike (indoor: twin rooms, halves of a room placed "
                             "apart; outdoor: a parallel twin street, another street of the same style) added per "
                             "scene, two fragments each (default 0)")
    parser.add_argument("--plane-cuts", type=int, default=0,
                        help="outdoor: low-overlap pairs (0.08 - 0.4) cut from nearby scans by a vertical plane, "
                             "added per scene, two fragments each (default 0)")
    parser.add_argument("--twin-changes", type=float, default=0.3,
                        help="twin rooms: share of the room's parts (furniture, clutter, wall pieces) left out of "
                             "the copy (default 0.3; 0: an exact copy, which no merged cloud tells from a revisit)")
    parser.add_argument("--lidar", default="hdl64", choices=("vlp16", "hdl32", "hdl64", "os128", "mixed"),
                        help="outdoor LiDAR (simulator.LIDAR_MODELS; default hdl64, KITTI's); mixed: each scene "
                             "draws one")
    parser.add_argument("--style", default="mixed", choices=("street", "suburb", "campus", "parking", "mixed"),
                        help="outdoor place (simulator.OUTDOOR_STYLES); mixed (default): each scene draws one")
    parser.add_argument("--min-overlap", type=float, default=0.0,
                        help="list only pairs with at least this overlap in gt.log (default 0: all pairs, so that "
                             "non-overlapping pairs are available as false loop closures)")
    parser.add_argument("--workers", type=int, default=1,
                        help="worker processes, one scene each at a time (default 1); the output does not depend on it")
    args = parser.parse_args(argv)
    if args.plane_cuts and args.kind != "outdoor":
        parser.error("--plane-cuts is for outdoor scenes")
    if args.scenes < 1 or args.self_similar_loops < 0 or args.plane_cuts < 0:
        parser.error("need at least 1 scene and --self-similar-loops >= 0")
    if args.fragments_per_scene < 2 and not (args.fragments_per_scene == 0
                                             and args.self_similar_loops + args.plane_cuts > 0):
        parser.error("need at least 2 fragments per scene (or 0 with --self-similar-loops)")
    if not 0.0 <= args.twin_changes <= 1.0:
        parser.error("--twin-changes must be in [0, 1]")
    if args.workers < 1:
        parser.error("--workers must be at least 1")
    from tqdm import tqdm

    from dpcr_ros.data import simulator

    config = simulator.FragmentConfig(frames=args.frames, camera=simulator.PinholeCamera(stride=args.stride),
                                      resolution_m=args.resolution, fusion=args.fusion,
                                      lidar=simulator.LIDAR_MODELS.get(args.lidar, simulator.SpinningLidar()))

    args.out.mkdir(parents=True, exist_ok=True)
    # resumable: a scene is finished once its scene.json exists (written last)
    todo = [i for i in range(args.scenes) if not (args.out / f"scene_{i:04d}" / "scene.json").is_file()]
    done = args.scenes - len(todo)
    task = (args.kind, args.fragments_per_scene, args.seed, args.format, config, args.min_overlap,
            args.self_similar_loops, args.twin_changes, args.lidar == "mixed",
            None if args.style == "mixed" else args.style, args.plane_cuts)
    with tqdm(total=args.scenes, initial=done, desc="scenes", unit="scene") as bar:
        if args.workers == 1:
            for index in todo:
                write_scene(args.out, index, *task)
                bar.update()
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=args.workers) as pool:
                futures = [pool.submit(write_scene, args.out, index, *task) for index in todo]
                for future in as_completed(futures):
                    future.result()  # a failed scene stops the run; finished scenes stay and are skipped next time
                    bar.update()
    print(f"{args.scenes} scenes in {args.out} ({done} already there)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
