"""KISS-SLAM local maps of simulated drives as registration pairs: the clouds the SLAM gate judges
(integrations/kiss_slam.py), for training and judging a decision model on them rather than on single scans
(docs/MODEL_HISTORY.md, "The KISS-SLAM gate with outdoor v2").

Per drive, its planted closures (integrations.slam_evaluation.planted_closures): the twin laid onto every pass
through the original (false loops: the twin lies 60-100 m away) and the later passes laid onto the first (right
closures). Each pair is put in the frame the gate puts it in (kiss_slam.meeting_frame: the query map's scan nearest
to where the maps meet under the proposed transform): source = the reference map, target = the query map in that
frame, ``T_src_to_tgt`` its ground truth. Written in the shared-samples layout, which ``build_dataset --format
shared`` and ``evaluate --pairs`` read. Needs the pip extra ``slam`` (kiss-slam's VoxelMap).

    python -m dpcr_ros.integrations.local_maps --out local_maps --drives town:20 town:21 corridors:20 \
        slam:corridors:20 pool:balm_realworld --pool ../shared/data/real_pool

A ``pool:SOURCE`` spec takes a real sequence of the pool (data.real_pool) instead: its revisits
(slam_evaluation.planted_revisits: stretches of its scans that pass the same place, laid at their pseudo
ground-truth pose), right closures only, from the scans of its training split (data.real_pool.split_of_scans:
the sequence's first 85 %). It has no look-alike: its wrong hypotheses are the ones build_dataset
draws for every pair.

A ``slam:DRIVE`` spec (``slam:town:SEED``, ``slam:corridors:SEED``) takes KISS-SLAM's own local maps of the drive
instead (slam_pairs): the maps its odometry builds, with the drift inside them that maps built from the ground
truth lack, and on them every closure MapClosures proposes, the revisits it does not propose and the look-alike's
passes laid onto the original's.

Each drive is written under ``--out``/drives/ as it finishes and skipped when run again; the pairs of all the
drives asked for are then gathered into ``--out``/pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dpcr_ros.data.registration import viewpoint_to_dict
from dpcr_ros.data.sources.shared import write_pair_folder
from dpcr_ros.data.overlap import overlap_ratio
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import invert_transform, transform_errors
from dpcr_ros.svc import Viewpoint

OVERLAP_M = 0.45  # the LiDAR overlap distance of the derived sets (datasets.shared.manifest_overlap)
VOXEL_M = {"outdoor": 0.5, "indoor": 0.25}  # KISS-SLAM's local-map voxels (kiss_slam_config)
# a real sequence (pool:SOURCE): the indoor configuration's voxels, as benchmarks/slam_real_sequence.py runs the
# small real place; five stretch lengths (3-8 s of scans at 2 Hz)
POOL_VOXEL_M = VOXEL_M["indoor"]
POOL_STRETCH_SCANS = (6, 8, 10, 12, 16)
POOL_MAX_PAIRS = 16


def drive_from_spec(spec: str):
    """(drive, kind) of ``town:SEED`` (a town block, outdoor) or ``corridors:SEED`` (a building, indoor)."""
    kind, _, seed = spec.partition(":")
    if kind == "town":
        from dpcr_ros.data.simulator.drives import town_drive

        return town_drive(int(seed or 0)), "outdoor"
    if kind == "corridors":
        from dpcr_ros.data.simulator.building import corridor_drive

        return corridor_drive(int(seed or 0)), "indoor"
    raise DpcrError(f"unknown drive {spec!r} (use town:SEED or corridors:SEED)")


def local_map_pairs(drive, scans, voxel_m: float) -> list:
    """The drive's planted closures as (entry, source, target, source info, target info) rows of
    datasets.shared.write_pair_folder. ``scans``: the drive's scans, or a dict holding those of its look-alikes."""
    from dpcr_ros.integrations.slam_evaluation import planted_closures

    return closure_rows(drive.name, planted_closures(drive, scans, voxel_m, twin_onto_every_pass=True), voxel_m)


def pool_pairs(pool_root: str | Path, source: str, voxel_m: float = POOL_VOXEL_M,
               stretches: tuple = POOL_STRETCH_SCANS) -> list:
    """A real sequence's revisits (right closures) as rows of write_pair_folder: stretches of ``stretches`` scans
    of its training split that pass the same place, at most POOL_MAX_PAIRS pairs per stretch length."""
    from dpcr_ros.data.sources.real_pool import load_sequence
    from dpcr_ros.integrations.slam_evaluation import planted_revisits

    training = load_sequence(pool_root, source, split="train")
    closures = [closure for stretch in stretches
                for closure in planted_revisits(training, training.scans, stretch, voxel_m, POOL_MAX_PAIRS)
                if closure.right]
    return closure_rows(training.name, closures, voxel_m)


SLAM_REVISIT_M = 3.0  # two of KISS-SLAM's local maps revisit a place when some of their scans were this close
SLAM_MAX_REVISITS = 12  # per drive, besides the proposals (evenly spread over all revisiting pairs)
TWIN_MAX_OVERLAP = 0.05  # a look-alike's maps overlap less than this under their truth (else they meet for real)
TRUTH_ICP_TE_M = 1.0  # the gate's ICP from a revisit's truth is kept when it stays this close
TRUTH_ICP_RE_DEG = 3.0


def slam_pairs(drive, kind: str, scans=None, local_map_m: float | None = None) -> list:
    """KISS-SLAM's own local maps of ``drive`` (``kind``: kiss_slam_config's) as rows of write_pair_folder.

    KISS-SLAM runs as the benchmarks run it (local maps of kiss_slam.LOCAL_MAP_M, unless ``local_map_m``;
    proposals from MIN_INLIERS BEV inliers) with
    every closure refused, so that its maps are those of its odometry alone (a refused closure changes no local
    map). Pairs of its maps (reference = the earlier one), each with the transform that is right where they meet
    (slam_evaluation.local_map_truth), refined by the gate's ICP when that stays within TRUTH_ICP_TE_M / TRUTH_ICP_RE_DEG
    (a drifted map fits best a little off the one pair of scans the truth is taken at):

    * every closure MapClosures proposed, at its guess: right when the maps' scans pass within CLOSURE_PLACE_M
      or overlap by TWIN_MAX_OVERLAP under the truth (a right pair: build_dataset draws its hypotheses around
      the truth), else false (a false loop);
    * up to SLAM_MAX_REVISITS other pairs whose scans pass within SLAM_REVISIT_M, at their truth (right);
    * for each look-alike, the maps holding most of each pass through the twin and through its original laid onto
      each other where the twin would lie if it were the same place (false), when they overlap by less than
      TWIN_MAX_OVERLAP under the truth."""
    from dpcr_ros.integrations.kiss_slam import (LOCAL_MAP_M, MIN_INLIERS, GatedKissSLAM, NoClosureGate, _positions,
                                                 kiss_slam_config)
    from dpcr_ros.integrations.slam_evaluation import (CLOSURE_PLACE_M, PlantedClosure, _map_scans, local_map_truth,
                                                       passes, twin_shift)
    from dpcr_ros.scorers.stack_gates import KissSlamOverlapScorer

    config = kiss_slam_config(kind, local_map_m or LOCAL_MAP_M[kind], inliers_threshold=MIN_INLIERS)
    voxel_m = config.loop_closer.detector.density_map_resolution
    slam = GatedKissSLAM(config, NoClosureGate())
    for index in range(len(drive)):
        slam.process_scan(np.asarray(scans[index] if scans is not None else drive.scan(index), np.float64),
                          np.empty((0,)))
    slam.finish()
    graph = slam.local_map_graph
    ids = [local_map.id for local_map in graph.local_maps() if local_map.pcd is not None]
    held = {map_id: set(_map_scans(slam, map_id, len(drive))) for map_id in ids}
    icp = KissSlamOverlapScorer(voxel_m=voxel_m)

    def closure(name, reference_id, query_id, place=None, proposed=None):
        reference_id, query_id = min(reference_id, query_id), max(reference_id, query_id)
        truth, gap = local_map_truth(slam, reference_id, query_id, drive.poses)
        reference, query = graph[reference_id].pcd, graph[query_id].pcd
        # right: the maps meet (their scans pass close, or they overlap under the truth: a 25 m corridor map sees
        # down the corridor it is not in)
        right = place is None and (gap <= CLOSURE_PLACE_M or overlap_ratio(
            _positions(reference), _positions(query), truth, OVERLAP_M) >= TWIN_MAX_OVERLAP)
        if right:
            refined = icp.for_pair(_positions(reference), _positions(query)).refined(truth)
            re_deg, te_m = transform_errors(refined, truth)
            truth = refined if te_m <= TRUTH_ICP_TE_M and re_deg <= TRUTH_ICP_RE_DEG else truth
        if proposed is None:
            proposed = truth if place is None else local_map_truth(slam, reference_id, query_id, drive.poses,
                                                                   place)[0]
        return PlantedClosure(f"maps {reference_id}-{query_id} {name}", reference, query, proposed,
                              graph[query_id].local_trajectory, truth, right)

    closures, paired = [], set()
    for proposal in slam.proposals:
        if proposal.check is not None and proposal.reference_id in held and proposal.query_id in held:
            closures.append(closure("proposed", proposal.reference_id, proposal.query_id,
                                    proposed=proposal.initial_guess))
            paired.add((proposal.reference_id, proposal.query_id))
    revisits = [(a, b) for a in ids for b in ids if b >= a + 2 and (a, b) not in paired
                and local_map_truth(slam, a, b, drive.poses)[1] <= SLAM_REVISIT_M]
    for k in np.unique(np.linspace(0, len(revisits) - 1, SLAM_MAX_REVISITS).round()) if revisits else []:
        closures.append(closure("revisit", *revisits[int(k)]))
    def holder(stretch):  # the map holding most of a pass
        return max(ids, key=lambda map_id: len(held[map_id].intersection(stretch)))

    for look_alike in drive.look_alikes:
        shift = twin_shift(drive)
        twins = {holder(stretch) for stretch in passes(look_alike["twin"])}
        originals = {holder(stretch) for stretch in passes(look_alike["original"])} - twins
        for twin in sorted(twins):
            for original in sorted(originals):
                # the twin's scans are where the original's would be moved by the shift: laid onto the original
                place = invert_transform(shift) if twin < original else shift
                laid = closure("twin", twin, original, place=place)
                # a map holding a twin pass and some of the original place too is a revisit, not a look-alike
                if overlap_ratio(_positions(laid.reference), _positions(laid.query), laid.truth,
                                 OVERLAP_M) < TWIN_MAX_OVERLAP:
                    closures.append(laid)
    return closure_rows(f"{drive.name}_slam", closures, voxel_m)


def closure_rows(drive_name: str, closures, voxel_m: float) -> list:
    """PlantedClosures (slam_evaluation) as rows of write_pair_folder, each put in the gate's frame."""
    from dpcr_ros.integrations.kiss_slam import _positions, meeting_frame

    rows = []
    for closure in closures:
        reference, query = _positions(closure.reference), _positions(closure.query)
        frame = meeting_frame(reference, query, closure.transform, closure.query_trajectory)
        to_frame = invert_transform(frame)
        target = query @ to_frame[:3, :3].T + to_frame[:3, 3]
        truth = to_frame @ closure.truth
        name = f"{drive_name}/{closure.name.replace(' ', '_')}"
        entry = {"name": name, "group": f"local_maps/{drive_name}", "kind": "revisit" if closure.right else "twin",
                 "false_loop": not closure.right, "T_src_to_tgt": truth.tolist(),
                 "proposed_transform": (to_frame @ closure.transform).tolist(),
                 "overlap_gt": {f"{round(OVERLAP_M * 100)}cm": round(overlap_ratio(reference, target, truth,
                                                                                   OVERLAP_M), 4)},
                 # a local map is seen from a stretch of path: its viewpoint is only where the gate frames it
                 "source_viewpoint": viewpoint_to_dict(Viewpoint.spherical()),
                 "target_viewpoint": viewpoint_to_dict(Viewpoint.spherical())}
        info = {"dataset": "dpcr_ros.integrations.local_maps", "drive": drive_name, "voxel_m": voxel_m}
        rows.append((entry, reference, target, {**info, "map": "reference"}, {**info, "map": "query"}))
    return rows


def _read_folder(folder: Path) -> list:
    """The rows of a pairs folder written by write_pair_folder, to write them again elsewhere."""
    manifest = json.loads((folder / "manifest.json").read_text())
    rows = []
    for pair in manifest["pairs"]:
        clouds = [manifest["clouds"][pair[role]] for role in ("src", "tgt")]
        points = [np.load(folder / cloud["file"], allow_pickle=False) for cloud in clouds]
        infos = [{k: v for k, v in cloud.items() if k not in ("file", "n_points")} for cloud in clouds]
        entry = {k: v for k, v in pair.items() if k not in ("src", "tgt")}
        rows.append((entry, points[0], points[1], infos[0], infos[1]))
    return rows


def build(specs: list, out: str | Path, progress: bool = True, pool_root: str | Path | None = None) -> Path:
    """Every drive of ``specs`` written under ``out``/drives (skipped when there), then all their pairs gathered
    into ``out``/pairs; returns that manifest's path. ``pool_root``: the real pool that ``pool:SOURCE`` specs read."""
    from tqdm import tqdm

    out = Path(out)
    (out / "drives").mkdir(parents=True, exist_ok=True)
    folders = []
    for spec in tqdm(specs, desc="local maps", unit="drive", disable=not progress):
        folder = out / "drives" / spec.replace(":", "_")
        if not (folder / "manifest.json").is_file():
            write_pair_folder(folder, {"module": "dpcr_ros.integrations.local_maps", "drive": spec},
                              _rows_of(spec, pool_root))
        folders.append(folder)
    rows = [row for folder in folders for row in _read_folder(folder)]
    return write_pair_folder(out / "pairs", {"module": "dpcr_ros.integrations.local_maps", "drives": list(specs)}, rows)


def _rows_of(spec: str, pool_root) -> list:
    if spec.startswith("pool:"):
        if pool_root is None:
            raise DpcrError(f"{spec} needs --pool (a real_pool folder, docs/REAL_DATA.md)")
        return pool_pairs(pool_root, spec.partition(":")[2])
    from dpcr_ros.integrations.slam_evaluation import look_alike_scans

    if spec.startswith("slam:"):
        drive, kind = drive_from_spec(spec.partition(":")[2])
        return slam_pairs(drive, kind)
    drive, kind = drive_from_spec(spec)
    return local_map_pairs(drive, look_alike_scans(drive), VOXEL_M[kind])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dpcr_ros.integrations.local_maps", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for drives/ (one per drive) and pairs/ (all of them)")
    parser.add_argument("--drives", nargs="+", required=True, help="town:SEED / corridors:SEED / slam:town:SEED / slam:corridors:SEED / "
                                                                 "pool:SOURCE")
    parser.add_argument("--pool", default=None, help="the real_pool folder that pool:SOURCE drives read")
    args = parser.parse_args(argv)
    path = build(args.drives, args.out, pool_root=args.pool)
    pairs = json.loads(Path(path).read_text())["pairs"]
    print(f"wrote {path}: {len(pairs)} pairs, {sum(p['false_loop'] for p in pairs)} of them twins (false loops)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
