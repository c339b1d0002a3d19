"""KISS-SLAM on a simulated drive with a given loop-closure gate, judged against the drive's ground truth: ATE and
RPE (the ``evo`` package), and every proposed closure marked right or false (benchmarks/slam_loop_closure.py).

A closure between two local maps is RIGHT when the transform the gate put into the pose graph is within
CLOSURE_TE_M / CLOSURE_RE_DEG of the ground truth where the maps meet (judge_proposal), and FALSE otherwise: a
look-alike laid onto its original is off by the distance between them. Whether the maps' scans pass within
CLOSURE_PLACE_M of each other (``true_place``) is recorded too; maps that see the same buildings from a street
apart can give a right closure without it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dpcr_ros.geometry import invert_transform, transform_errors
from dpcr_ros.integrations.kiss_slam import GatedKissSLAM

CLOSURE_TE_M = 2.0     # KITTI's registration-recall criterion
CLOSURE_RE_DEG = 5.0
CLOSURE_PLACE_M = 10.0  # two local maps share a place when some of their scans were taken this close
RPE_DELTA_M = 20.0      # RPE over 20 m of path


@dataclass
class DriveRun:
    """One KISS-SLAM run on a drive: per-scan poses (first scan's frame), the proposals with their truth, and the
    seconds spent in odometry and in closure checks."""

    drive: str
    gate: str
    poses: np.ndarray
    proposals: list = field(default_factory=list)  # dicts: ids, inliers, accepted, true_place, correct, score, s
    odometry_s: float = 0.0

    def figures(self, ground_truth: np.ndarray, rpe_delta_m: float = RPE_DELTA_M) -> dict:
        """ATE / RPE over ``rpe_delta_m`` of path (m, RMSE; evo, SE(3) Umeyama alignment) and the closure
        counts."""
        ate, rpe = trajectory_errors(self.poses, ground_truth, rpe_delta_m)
        checked = [p for p in self.proposals if p["checked"]]
        accepted = [p for p in checked if p["accepted"]]
        for proposal in self.proposals:  # saved runs are judged again by today's rule
            proposal["correct"] = is_right(proposal["te_m"], proposal["re_deg"])
        return {"drive": self.drive, "gate": self.gate, "ate_m": ate, "rpe_m": rpe,
                "proposed": len(self.proposals), "checked": len(checked),
                "right_proposals": sum(p["correct"] for p in checked),
                "accepted": len(accepted), "accepted_right": sum(p["correct"] for p in accepted),
                "accepted_false": sum(not p["correct"] for p in accepted),
                "seconds_per_check": float(np.mean([p["seconds"] for p in checked])) if checked else float("nan"),
                "odometry_s": self.odometry_s}


def run_drive(drive, gate, config, scans=None, progress: bool = False, guard=None) -> DriveRun:
    """KISS-SLAM (``config``, a KissSLAMConfig) over every scan of ``drive`` with ``gate`` deciding the closures
    (and ``guard``, a kiss_slam.DriftGuard, refusing those odometry cannot explain; None: no guard).
    ``scans``: the drive's scans already made (a list, reused across gates), else they are made here."""
    import time

    from tqdm import tqdm

    slam = GatedKissSLAM(config, gate, guard)
    started = time.perf_counter()
    indices = range(len(drive))
    for index in tqdm(indices, desc=f"{drive.name} / {gate.name}", unit="scan", disable=not progress):
        scan = scans[index] if scans is not None else drive.scan(index)
        slam.process_scan(np.asarray(scan, np.float64), np.empty((0,)))
    poses = slam.finish()
    elapsed = time.perf_counter() - started
    proposals = [judge_proposal(proposal, slam, drive.poses) for proposal in slam.proposals]
    check_seconds = sum(p["seconds"] for p in proposals if p["checked"])
    name = gate.name if guard is None else f"{gate.name}+guard"
    return DriveRun(drive.name, name, poses, proposals, odometry_s=elapsed - check_seconds)


def judge_proposal(proposal, slam: GatedKissSLAM, ground_truth: np.ndarray) -> dict:
    """A proposal as plain values, with its truth from the drive's ground-truth poses (scene frame, per scan).

    The closure's transform is judged where the two maps meet: at the closest pair of scans (reference scan i,
    query scan j), the relative pose it implies, inv(query pose of j) x transform x (reference pose of i) with the
    poses in their local maps, against the ground truth inv(G_j) G_i. (Judged at the maps' frames instead, the
    odometry drift inside 100 m local maps would fail right closures.)"""
    reference_scans = _map_scans(slam, proposal.reference_id, len(ground_truth))
    query_scans = _map_scans(slam, proposal.query_id, len(ground_truth))
    i, j, gap = _nearest_scans(ground_truth[reference_scans], ground_truth[query_scans])
    true_place = bool(gap <= CLOSURE_PLACE_M)
    check = proposal.check
    transform = proposal.initial_guess if check is None else check.transform
    reference_pose = slam.local_map_graph[proposal.reference_id].local_trajectory[i]
    query_pose = slam.local_map_graph[proposal.query_id].local_trajectory[j]
    implied = invert_transform(query_pose) @ transform @ reference_pose
    truth = invert_transform(ground_truth[query_scans[j]]) @ ground_truth[reference_scans[i]]
    re, te = (float(error) for error in transform_errors(implied, truth))
    return {"reference_id": proposal.reference_id, "query_id": proposal.query_id, "inliers": proposal.inliers,
            "checked": check is not None, "accepted": bool(check is not None and check.accepted),
            "score": float("nan") if check is None else float(check.score),
            "seconds": 0.0 if check is None else float(check.seconds), "true_place": true_place, "te_m": te,
            "re_deg": re, "correct": is_right(te, re),
            "details": {} if check is None else dict(check.details)}


def local_map_truth(slam: GatedKissSLAM, reference_id: int, query_id: int, ground_truth: np.ndarray,
                    place: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(transform, gap): the reference -> query transform of two of ``slam``'s local maps that is right where they
    meet (their closest pair of scans, reference i and query j: it maps i's pose in its map onto the pose the ground
    truth gives it relative to j; the maps' own drift elsewhere is theirs), and the distance (m) between those two
    scans. ``place`` (4 x 4, scene frame): where the reference's scans would be if they were the query's place (a
    look-alike's shift onto its original); default: where they are."""
    place = np.eye(4) if place is None else np.asarray(place, float)
    reference_scans = _map_scans(slam, reference_id, len(ground_truth))
    query_scans = _map_scans(slam, query_id, len(ground_truth))
    i, j, gap = _nearest_scans(place @ ground_truth[reference_scans], ground_truth[query_scans])
    reference_pose = slam.local_map_graph[reference_id].local_trajectory[i]
    query_pose = slam.local_map_graph[query_id].local_trajectory[j]
    truth = invert_transform(ground_truth[query_scans[j]]) @ place @ ground_truth[reference_scans[i]]
    return query_pose @ truth @ invert_transform(reference_pose), gap


def _nearest_scans(reference_poses: np.ndarray, query_poses: np.ndarray) -> tuple[int, int, float]:
    """(i, j, distance) of the closest pair of positions, reference i and query j."""
    gaps = np.linalg.norm(reference_poses[:, None, :3, 3] - query_poses[None, :, :3, 3], axis=2)
    i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
    return int(i), int(j), float(gaps[i, j])


def is_right(te_m: float, re_deg: float) -> bool:
    """A closure's transform is right within CLOSURE_TE_M / CLOSURE_RE_DEG where the maps meet."""
    return bool(te_m <= CLOSURE_TE_M and re_deg <= CLOSURE_RE_DEG)


def _map_scans(slam: GatedKissSLAM, map_id: int, scan_count: int) -> list:
    """Scan indices a local map holds: from its first scan up to the next map's first scan."""
    first = slam.first_scans[map_id]
    following = [scan for other, scan in slam.first_scans.items() if other > map_id]
    last = min(following) if following else scan_count - 1
    return list(range(first, last + 1))


def trajectory_errors(poses: np.ndarray, ground_truth: np.ndarray,
                      rpe_delta_m: float = RPE_DELTA_M) -> tuple[float, float]:
    """(ATE, RPE) RMSE in metres with evo: poses aligned to the ground truth by SE(3) Umeyama; RPE over
    ``rpe_delta_m`` of path."""
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    reference = PosePath3D(poses_se3=[np.asarray(p, float) for p in invert_transform(ground_truth[0]) @ ground_truth])
    estimate = PosePath3D(poses_se3=[np.asarray(p, float) for p in poses])
    estimate.align(reference, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimate))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=rpe_delta_m, delta_unit=metrics.Unit.meters,
                      all_pairs=False)
    rpe.process_data((reference, estimate))
    return float(ape.get_statistic(metrics.StatisticsType.rmse)), float(rpe.get_statistic(metrics.StatisticsType.rmse))


@dataclass
class PlantedClosure:
    """A closure check set up from a drive's ground truth: ``reference`` and ``query`` local maps (KISS-SLAM's own
    VoxelMap of ground-truth-posed scans, in the frame of their first scan), the ``transform`` proposed
    (reference -> query), the query map's scan poses in its frame, the ground-truth ``truth`` (reference -> query)
    and whether the proposed transform is right (``right``; a gate's own transform is judged by ``judge``)."""

    name: str
    reference: object
    query: object
    transform: np.ndarray
    query_trajectory: list
    truth: np.ndarray
    right: bool

    def judge(self, transform: np.ndarray) -> dict:
        """The errors of a transform a gate would put into the pose graph for this closure, against ``truth``,
        and whether it is right (is_right): a gate's ICP can move a proposal onto the right pose or off it."""
        re, te = (float(error) for error in transform_errors(np.asarray(transform, float), self.truth))
        return {"te_m": te, "re_deg": re, "correct": is_right(te, re)}


def ground_truth_local_map(drive, scans, indices, voxel_m: float = 0.5):
    """(local map, its frame): the scans ``indices`` of ``drive`` posed by the ground truth and integrated into a
    KISS-SLAM VoxelMap of ``voxel_m`` (with normals), in the frame of the first of them."""
    from kiss_slam.voxel_map import VoxelMap

    voxels = VoxelMap(voxel_m)
    frame = drive.poses[indices[0]]
    for index in indices:
        voxels.integrate_frame(np.asarray(scans[index], np.float64), invert_transform(frame) @ drive.poses[index])
    return voxels.open3d_pcd_with_normals(), frame


def passes(indices) -> list:
    """Contiguous runs of scan indices (each pass of a drive through a place)."""
    runs, current = [], []
    for index in indices:
        if current and index != current[-1] + 1:
            runs.append(current)
            current = []
        current.append(int(index))
    return runs + ([current] if current else [])


def look_alike_scans(drive) -> dict:
    """{scan index: scan} of the scans planted_closures needs: those of the drive's look-alikes and originals."""
    needed = {k for look_alike in drive.look_alikes for k in look_alike["original"] + look_alike["twin"]}
    return {k: drive.scan(k) for k in sorted(needed)}


def twin_shift(drive) -> np.ndarray:
    """The scene-frame move (4 x 4) that takes a look-alike's original onto its twin (the scene's twin offset)."""
    shift = np.eye(4)
    shift[:2, 3] = drive.scene.params["twin_offset_m"][:2]
    return shift


def planted_closures(drive, scans, voxel_m: float = 0.5, twin_onto_every_pass: bool = False) -> list:
    """For each look-alike of ``drive``: the twin laid onto the first pass through its original (or onto every
    pass, ``twin_onto_every_pass``), where it would lie if it were the same place (false closures), and every
    later pass onto the first with its ground truth (right closures). ``scans``: the drive's scans, or a dict
    holding at least those of the look-alikes."""
    planted = []
    for look_alike in drive.look_alikes:
        original = passes(look_alike["original"])
        twin = passes(look_alike["twin"])[0]
        maps = [ground_truth_local_map(drive, scans, stretch, voxel_m) for stretch in original]
        shift = twin_shift(drive)
        twin_map, twin_frame = ground_truth_local_map(drive, scans, twin, voxel_m)
        for number, (query, query_frame) in enumerate(maps if twin_onto_every_pass else maps[:1], start=1):
            trajectory = [invert_transform(query_frame) @ drive.poses[k] for k in original[number - 1]]
            planted.append(PlantedClosure(f"{look_alike['name']} onto pass {number}", twin_map, query,
                                          invert_transform(query_frame) @ invert_transform(shift) @ twin_frame,
                                          trajectory, invert_transform(query_frame) @ twin_frame, right=False))
        query, query_frame = maps[0]
        trajectory = [invert_transform(query_frame) @ drive.poses[k] for k in original[0]]
        for number, (revisit, revisit_frame) in enumerate(maps[1:], start=2):
            truth = invert_transform(query_frame) @ revisit_frame
            planted.append(PlantedClosure(f"pass {number} onto pass 1", revisit, query, truth, trajectory, truth,
                                          right=True))
    return planted


REVISIT_M = 3.0  # two stretches of a sequence revisit a place when some of their scans were taken this close
WRONG_POSES = (("yaw 90 deg", 90.0, 0.0), ("yaw 180 deg", 180.0, 0.0), ("5 m ahead", 0.0, 5.0))


def planted_revisits(drive, scans, stretch_scans: int, voxel_m: float = 0.5, max_pairs: int = 8) -> list:
    """Closures planted from a sequence's own scans, for a sequence without a look-alike (a real one): the drive
    cut into stretches of ``stretch_scans`` scans, and up to ``max_pairs`` pairs of stretches that are not
    neighbours and pass within REVISIT_M of each other (evenly spread over all such pairs), each laid at its
    ground-truth pose (right) and at WRONG_POSES of the same place (false: about the query map's scan nearest to
    the reference's path, turned by a yaw or moved ahead along its heading; a gate's ICP may bring one back, which
    ``PlantedClosure.judge`` credits)."""
    starts = list(range(0, len(drive) - stretch_scans + 1, stretch_scans))
    stretches = [list(range(start, start + stretch_scans)) for start in starts]
    positions = drive.poses[:, :3, 3]
    candidates = []
    for a in range(len(stretches)):
        for b in range(a + 2, len(stretches)):
            gaps = np.linalg.norm(positions[stretches[a]][:, None] - positions[stretches[b]][None], axis=2)
            if gaps.min() <= REVISIT_M:
                candidates.append((a, b, int(np.unravel_index(int(np.argmin(gaps)), gaps.shape)[1])))
    chosen = [candidates[int(k)] for k in np.unique(np.linspace(0, len(candidates) - 1, max_pairs).round())] \
        if candidates else []
    planted = []
    for a, b, nearest in chosen:
        reference, reference_frame = ground_truth_local_map(drive, scans, stretches[a], voxel_m)
        query, query_frame = ground_truth_local_map(drive, scans, stretches[b], voxel_m)
        trajectory = [invert_transform(query_frame) @ drive.poses[k] for k in stretches[b]]
        truth = invert_transform(query_frame) @ reference_frame
        name = f"scans {stretches[a][0]}-{stretches[a][-1]} onto {stretches[b][0]}-{stretches[b][-1]}"
        planted.append(PlantedClosure(name, reference, query, truth, trajectory, truth, right=True))
        meeting = trajectory[nearest]
        for label, yaw_deg, ahead_m in WRONG_POSES:
            turn = np.eye(4)
            c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
            turn[:2, :2] = [[c, -s], [s, c]]
            turn[0, 3] = ahead_m  # along the scan's heading (its x axis)
            wrong = meeting @ turn @ invert_transform(meeting) @ truth
            planted.append(PlantedClosure(f"{name}, {label}", reference, query, wrong, trajectory, truth,
                                          right=False))
    return planted
