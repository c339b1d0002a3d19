"""dpcr_ros as KISS-SLAM's loop-closure gate (kiss-slam on PyPI; ``pip install dpcr_ros[slam]``).

KISS-SLAM decides whether a loop is real in one place: when a local map is finished, MapClosures proposes its best
match among the earlier local maps (accepted for checking with >= ``inliers_threshold`` BEV feature inliers), and
``LoopCloser.validate_closure(source, target, initial_guess)`` runs point-to-plane ICP between the two local maps
and accepts when their voxel overlap exceeds ``overlap_threshold`` (0.4). An accepted closure enters the pose graph
with an identity information matrix.

``GatedKissSLAM`` is KISS-SLAM with that one decision handed to a gate, and every proposal recorded:

* ``StockGate``: KISS-SLAM's own ``validate_closure``, called as it is (the stock system);
* ``DecisionGate``: dpcr_ros's verdict (the library's Verifier with the decision model) on the two local maps and
  MapClosures' candidate transform; its published transform goes into the pose graph with KISS-SLAM's own
  identity information matrix (``weight="kiss_slam"``: KISS-SLAM weighs every factor, odometry too, with I, so
  the verdict's metric covariance, covariance.py, would not be on the graph's scale), or with p I
  (``weight="confidence"``, p = the calibrated confidence, covariance I / p as covariance.py divides it);
* ``NoClosureGate``: every proposal refused (odometry only, for comparison);
* ``IcpGate``: every proposal accepted with KISS-SLAM's ICP from MapClosures' guess (the drift guard's own
  measurement: the guard alone);
* ``ConsensusGate``: KISS-SLAM's own check first, the decision model's veto after it: only closures the stock
  system would add, with its transform, less those the model vetoes (scores below the score of every look-alike
  that KISS-SLAM's check accepted on the calibration drives).

``DriftGuard`` is a second check that needs no learning: a closure whose correction to the pose graph is larger
than the odometry's drift along the graph between the two maps can explain is refused, whichever gate accepted it.

Everything else (odometry, local maps, the detector, the pose-graph optimiser, the final per-scan optimisation)
is KISS-SLAM's.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from dpcr_ros.checkpoint import default_model_path
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import invert_transform

try:
    from kiss_slam.config import KissSLAMConfig
    from kiss_slam.loop_closer import LoopCloser
    from kiss_slam.slam import KissSLAM
except ImportError as error:  # an optional extra: say how to get it
    raise DpcrError("dpcr_ros.integrations.kiss_slam needs kiss-slam: pip install 'dpcr_ros[slam]' "
                    f"(or pip install kiss-slam) ({error})") from error

MEETING_DISTANCE_M = 1.0  # source-map points this close to the target map count as where the two maps meet
ACCEPT_RULES = ("selection_and_published", "published")
# an accepted closure's weight in the pose graph: "kiss_slam" (the default), KISS-SLAM's own I (the weight its
# odometry factors and its stock check's closures have); "confidence", information p I (p the calibrated
# confidence: a closure accepted at p = 0.03 barely pulls the graph; docs/MODEL_HISTORY.md, local-map v1)
CLOSURE_WEIGHTS = ("kiss_slam", "confidence")
# the transform an accepted decision closure hands the pose graph: "better" (the default), the better (by KISS-SLAM's
# voxel overlap of the two maps) of the verifier's published one and KISS-SLAM's ICP from it; "verdict", the
# published one as it is. On five town drives "better" gave 0.0002-0.031 m lower ATE than "verdict" on each
# (benchmarks/slam_loop_closure.py --handoff; docs/MODEL_HISTORY.md, "The drift guard")
HANDOFFS = ("better", "verdict")
# the simulated drives' runs (benchmarks/slam_*.py, data.local_maps' slam: drives): KISS-SLAM closes a local map
# after 100 m of path; the simulated town drives are about 1.2 km, which gives only 2-3 closure proposals per
# drive at 100 m, so local maps are 50 m there (25 m in a building); proposals are checked from 3 BEV inliers
# (KISS-SLAM's own default is 5, from which it proposed no false closure on these drives), so that MapClosures'
# look-alike proposals reach the gate
LOCAL_MAP_M = {"outdoor": 50.0, "indoor": 25.0}
# the gate's shipped model per drive kind (checkpoint.SHIPPED_MODELS): local-map v1 on street maps, local-map v2
# (trained on KISS-SLAM's own maps too) on corridor maps; each chosen on the held-out drives of
# benchmarks/slam_gate_calibration.py (docs/MODEL_HISTORY.md, "local-map v2")
GATE_MODELS = {"outdoor": "local_map", "indoor": "local_map_indoor"}
MIN_INLIERS = 3


def kiss_slam_config(kind: str = "outdoor", local_map_m: float | None = None,
                     inliers_threshold: int | None = None) -> KissSLAMConfig:
    """KISS-SLAM's defaults for a simulated drive: the scans are instantaneous, so no deskewing; odometry on one
    thread, so that it repeats; ``indoor``
    (a LiDAR carried through corridors) with the ranges, voxels and local-map length a building needs (40 m range,
    25 cm odometry voxels, local maps of 25 m of path) and MapClosures' BEV density at 0.25 m. ``local_map_m``:
    the path length after which a local map is closed (KISS-SLAM's splitting_distance; default 100 m);
    ``inliers_threshold``: the BEV feature inliers from which MapClosures' proposal is checked (default 5; lowered,
    the look-alike proposals reach the gate)."""
    from kiss_slam.config import load_config

    config = load_config(None)
    config.odometry.preprocessing.deskew = False
    # one thread: KISS-ICP's parallel sums make its odometry, and so MapClosures' proposals, differ from run to run
    # (two runs of one drive: 11 and 12 proposals, inlier counts apart); with one they repeat exactly, so runs
    # with different gates see the same odometry and the same proposals
    config.odometry.registration.max_num_threads = 1
    if kind == "indoor":
        config.odometry.preprocessing.max_range = 40.0
        config.odometry.mapping.voxel_size = 0.25
        config.local_mapper.voxel_size = 0.25
        config.local_mapper.splitting_distance = 25.0
        config.loop_closer.detector.density_map_resolution = 0.25
    elif kind != "outdoor":
        raise DpcrError(f"unknown drive kind {kind!r} (use indoor or outdoor)")
    if local_map_m is not None:
        config.local_mapper.splitting_distance = float(local_map_m)
    if inliers_threshold is not None:
        config.loop_closer.detector.inliers_threshold = int(inliers_threshold)
    return config


@dataclass
class ClosureCheck:
    """A gate's decision on one proposed closure: ``transform`` maps the earlier (reference) local map into the
    query local map; ``information`` (6 x 6) is the factor's weight in the pose graph."""

    accepted: bool
    transform: np.ndarray
    information: np.ndarray
    score: float
    seconds: float
    details: dict = field(default_factory=dict)  # the decision gate: its selection's and published scores


@dataclass
class ClosureProposal:
    """One closure MapClosures proposed and what the gate said: local-map ids (reference = the earlier map),
    the detector's inlier count and initial guess, and the check (None when below the inlier threshold)."""

    reference_id: int
    query_id: int
    inliers: int
    initial_guess: np.ndarray
    check: ClosureCheck | None


class StockGate:
    """KISS-SLAM's own check, unchanged: ``LoopCloser.validate_closure`` (ICP, then voxel overlap > 0.4)."""

    name = "stock"

    def __init__(self, config: KissSLAMConfig):
        self.closer = LoopCloser(config.loop_closer)

    def check(self, reference, query, initial_guess: np.ndarray, query_trajectory) -> ClosureCheck:
        started = time.perf_counter()
        accepted, transform = self.closer.validate_closure(reference, query, initial_guess)
        return ClosureCheck(bool(accepted), np.asarray(transform, float), np.eye(6), float("nan"),
                            time.perf_counter() - started)


class NoClosureGate:
    """Refuses every closure: KISS-SLAM's odometry and local maps alone."""

    name = "none"

    def check(self, reference, query, initial_guess: np.ndarray, query_trajectory) -> ClosureCheck:
        return ClosureCheck(False, np.asarray(initial_guess, float), np.eye(6), float("nan"), 0.0)


class DecisionGate:
    """dpcr_ros's verdict as the closure check.

    The hypotheses are MapClosures' guess and the pose KISS-SLAM's own check would judge: point-to-plane ICP from
    the guess on ``icp_voxel_m`` voxels (scorers.stack_gates.KissSlamOverlapScorer's ICP, which is validate_closure's).
    MapClosures' guess is a bird's-eye-view alignment, often a few decimetres off, which the model rightly scores
    lower. The decision model was trained on single scans in their sensor frame, so the pair is put in such a
    frame: the pose of the query map's scan nearest to where the two maps meet (reference points within
    MEETING_DISTANCE_M of the query map under the guess). Algorithm 1 picks the better hypothesis; the verifier's
    refinement (ICP from it, re-scored) may replace the published transform, never win an accept
    (RefinementConfig.lifts_accept). SVC is not run: a local map is seen from a whole stretch of trajectory, not
    from the one viewpoint SVC assumes."""

    name = "dpcr"

    def __init__(self, scorer, verifier_config=None, icp_voxel_m: float = 0.5, accept_threshold: float | None = None,
                 accept_on: str = "selection_and_published", weight: str = "kiss_slam", handoff: str = "better",
                 calibration=None, guarded: bool = False, veto_threshold: float | None = None):
        from dpcr_ros import presets
        from dpcr_ros.pipeline import Verifier
        from dpcr_ros.scorers.stack_gates import KissSlamOverlapScorer

        self.icp = KissSlamOverlapScorer(voxel_m=icp_voxel_m)
        # the gate's confidence: the model's margin through ``calibration`` (a calibration of the drive kind's
        # closures, local_map_calibration), else the model's own score; accept_threshold is in the gate's units
        self.calibration = calibration
        self.guarded = bool(guarded)  # accepting at a threshold fitted behind a DriftGuard: GatedKissSLAM needs one
        # ConsensusGate's veto (gate units) of the kind's closures KISS-SLAM's own check accepted; None: none fitted
        self.veto_threshold = None if veto_threshold is None else float(veto_threshold)
        self._model_calibration = getattr(getattr(scorer, "model", None), "calibration", None)
        if calibration is not None and self._model_calibration is None:
            raise DpcrError("a gate calibration needs a decision model scorer (its margins)")
        config = verifier_config or presets.verifier_config("outdoor")
        if accept_threshold is not None:
            config = dataclasses.replace(config, accept_threshold=self.model_score(float(accept_threshold)))
        elif verifier_config is None and getattr(scorer, "metadata", {}).get("accept_threshold") is not None:
            config = dataclasses.replace(config, accept_threshold=presets.own_accept_threshold(scorer))
        if accept_on not in ACCEPT_RULES:
            raise DpcrError(f"unknown accept rule {accept_on!r} (use one of {ACCEPT_RULES})")
        if weight not in CLOSURE_WEIGHTS:
            raise DpcrError(f"unknown closure weight {weight!r} (use one of {CLOSURE_WEIGHTS})")
        if handoff not in HANDOFFS:
            raise DpcrError(f"unknown handoff {handoff!r} (use one of {HANDOFFS})")
        self.accept_on = accept_on
        self.weight, self.handoff = weight, handoff
        config = dataclasses.replace(config, refinement=dataclasses.replace(
            config.refinement, require_svc=False, lifts_accept=accept_on == "published"))
        self.verifier = Verifier(config, scorer)

    @classmethod
    def from_scorer(cls, scorer, drive_kind: str = "outdoor", icp_voxel_m: float = 0.5,
                    accept_threshold: float | None = None,
                    accept_on: str = "selection_and_published", weight: str = "kiss_slam",
                    handoff: str = "better", guarded: bool = False) -> "DecisionGate":
        """The gate with a decision scorer (scoring.load_decision_model), with the checkpoint's calibration for
        ``drive_kind``'s local maps (local_map_calibration; none stored: the model's own score) and its veto for a
        ConsensusGate (local_map_veto_threshold), accepting at
        ``accept_threshold`` (default: local_map_threshold(scorer, drive_kind), the checkpoint's threshold on
        KISS-SLAM's local maps; ``guarded``: its threshold for a gate behind a DriftGuard)."""
        if accept_threshold is None:
            accept_threshold = local_map_threshold(scorer, drive_kind, guarded)
        return cls(scorer, icp_voxel_m=icp_voxel_m, accept_threshold=accept_threshold, accept_on=accept_on,
                   weight=weight, handoff=handoff, calibration=local_map_calibration(scorer, drive_kind),
                   guarded=guarded, veto_threshold=local_map_veto_threshold(scorer, drive_kind))

    @classmethod
    def shipped(cls, preset: str | None = None, icp_voxel_m: float = 0.5, accept_threshold: float | None = None,
                accept_on: str = "selection_and_published", drive_kind: str = "outdoor",
                weight: str = "kiss_slam", handoff: str = "better", guarded: bool = False) -> "DecisionGate":
        """The gate with a shipped decision model (from_scorer): by default the gate's own for ``drive_kind``'s local
        maps (kiss_slam_config's kind: outdoor, indoor; GATE_MODELS), trained on local maps, at the checkpoint's
        threshold for them (``guarded``: for a gate behind a DriftGuard); ``preset``: another shipped model
        (checkpoint.SHIPPED_MODELS)."""
        from dpcr_ros.scoring import load_decision_model

        path = gate_model_path(drive_kind) if preset is None else default_model_path(preset)
        return cls.from_scorer(load_decision_model(path), drive_kind, icp_voxel_m, accept_threshold, accept_on, weight,
                               handoff, guarded)

    def check(self, reference, query, initial_guess: np.ndarray, query_trajectory) -> ClosureCheck:
        started = time.perf_counter()
        reference_points = _positions(reference)
        query_points = _positions(query)
        frame = meeting_frame(reference_points, query_points, initial_guess, query_trajectory)
        to_frame = invert_transform(frame)
        query_in_frame = query_points @ to_frame[:3, :3].T + to_frame[:3, 3]
        icp = self.icp.for_pair(reference_points, query_points)
        aligned = icp.refined(initial_guess)
        hypotheses = np.stack([to_frame @ aligned, to_frame @ initial_guess])
        verdict = self.verifier.verify(reference_points, query_in_frame, hypotheses)
        transform = initial_guess if verdict.transform is None else frame @ verdict.transform
        handed = "verdict"
        if self.handoff == "better" and verdict.accepted:
            # KISS-SLAM's own ICP from the verdict's pose, kept where it makes the maps overlap more
            refined = icp.refined(transform)
            if icp.overlap(refined) > icp.overlap(transform):
                transform, handed = refined, "icp"
        # the score the accept compares, so accepted == (score >= accept_threshold): "selection_and_published",
        # the selection's and the published one's (Verifier.verify: refinement never wins an accept); "published",
        # the published one's alone (RefinementConfig.lifts_accept)
        score = verdict.score if self.accept_on == "published" else min(verdict.score, verdict.selection.score)
        confidence = float(np.clip(np.nan_to_num(self.confidence(score), nan=0.0), 0.0, 1.0))
        information = confidence * np.eye(6) if self.weight == "confidence" else np.eye(6)
        return ClosureCheck(bool(verdict.accepted), np.asarray(transform, float), information,
                            confidence, time.perf_counter() - started,
                            {"selection": float(verdict.selection.score), "published": float(verdict.score),
                             "handed": handed})


    @property
    def accept_threshold(self) -> float:
        """The gate's accept threshold, in its units (the confidence ``check`` reports)."""
        return self.confidence(self.verifier.config.accept_threshold)

    def confidence(self, score: float) -> float:
        """The gate's confidence of a model score (the kind's calibration of its margin; none: the score)."""
        if self.calibration is None or not np.isfinite(score):
            return float(score)
        return float(self.calibration.scores(self._model_calibration.margins(score)))

    def model_score(self, confidence: float) -> float:
        """The model score at which the gate's confidence is ``confidence`` (the inverse of ``confidence``): the
        verifier accepts in the model's units, and both maps are monotone, so its decisions are the gate's."""
        if self.calibration is None or not np.isfinite(confidence):
            return float(confidence)
        return float(self._model_calibration.scores(self.calibration.margins(confidence)))


def local_map_calibration(scorer, drive_kind: str = "outdoor"):
    """The checkpoint's calibration of the model's margin on KISS-SLAM's local maps of ``drive_kind``
    (``local_map_calibration``, per kind, written by benchmarks/slam_gate_calibration.py --write), or None."""
    from dpcr_ros.calibration import calibration_from_dict

    stored = (getattr(scorer, "metadata", {}) or {}).get("local_map_calibration")
    if not stored or drive_kind not in stored:
        return None
    return calibration_from_dict(stored[drive_kind])


def local_map_veto_threshold(scorer, drive_kind: str = "outdoor") -> float | None:
    """The checkpoint's veto threshold for ConsensusGate on ``drive_kind``'s local maps (``local_map_veto_threshold``,
    in the gate's units, written by benchmarks/slam_gate_calibration.py --write: above every closure of the
    calibration drives that KISS-SLAM's own check accepted and that was false), or None."""
    stored = (getattr(scorer, "metadata", {}) or {}).get("local_map_veto_threshold")
    if isinstance(stored, dict) and drive_kind in stored:
        return float(stored[drive_kind])
    return None


def gate_model_path(drive_kind: str = "outdoor"):
    """The shipped gate model for ``drive_kind``'s local maps (GATE_MODELS)."""
    if drive_kind not in GATE_MODELS:
        raise DpcrError(f"unknown drive kind {drive_kind!r} (use one of {tuple(GATE_MODELS)})")
    return default_model_path(GATE_MODELS[drive_kind])


def local_map_threshold(scorer, drive_kind: str = "outdoor", guarded: bool = False) -> float | None:
    """The checkpoint's accept threshold for KISS-SLAM's local maps of ``drive_kind``: its
    ``local_map_accept_threshold`` (a threshold per drive kind, written by benchmarks/slam_gate_calibration.py
    --write from held-out drives; an older checkpoint's single number serves every kind), else None (the gate then
    takes the checkpoint's accept threshold, which was set on single scans, where right closures score higher).
    ``guarded``: the threshold for a gate behind a DriftGuard (``local_map_accept_threshold_guarded``, fitted on
    the closures the guard lets through; the unguarded one where the checkpoint has none for the kind)."""
    metadata = getattr(scorer, "metadata", {}) or {}
    guarded_stored = metadata.get("local_map_accept_threshold_guarded") if guarded else None
    if isinstance(guarded_stored, dict) and drive_kind in guarded_stored:
        return float(guarded_stored[drive_kind])
    stored = metadata.get("local_map_accept_threshold")
    if isinstance(stored, dict):
        if drive_kind not in stored:
            raise DpcrError(f"the checkpoint has no local-map threshold for {drive_kind!r} drives "
                            f"(it has {sorted(stored)})")
        return float(stored[drive_kind])
    return None if stored is None else float(stored)


def meeting_frame(reference_points: np.ndarray, query_points: np.ndarray, initial_guess: np.ndarray,
                  query_trajectory) -> np.ndarray:
    """The pose (in the query map's frame) of the query map's scan nearest to the centroid of where the two maps
    meet under ``initial_guess`` (the reference map's centroid when they do not meet)."""
    from scipy.spatial import cKDTree

    trajectory = np.asarray(query_trajectory, float).reshape(-1, 4, 4)
    if len(trajectory) == 0:
        return np.eye(4)
    moved = reference_points @ initial_guess[:3, :3].T + initial_guess[:3, 3]
    distances, _ = cKDTree(query_points).query(moved, distance_upper_bound=MEETING_DISTANCE_M)
    meeting = moved[np.isfinite(distances)]
    centre = (meeting if len(meeting) else moved).mean(axis=0)
    nearest = int(np.argmin(np.linalg.norm(trajectory[:, :3, 3] - centre, axis=1)))
    return trajectory[nearest]


def _positions(cloud) -> np.ndarray:
    if hasattr(cloud, "point"):  # open3d.t.geometry.PointCloud (KISS-SLAM's local maps)
        return cloud.point.positions.numpy().astype(np.float64)
    return np.asarray(cloud, np.float64)


CONSENSUS_HANDOFFS = ("stock", "better")


class ConsensusGate:
    """KISS-SLAM's stock check, then the decision model's veto: a closure is accepted when ``validate_closure``
    accepts it and the decision gate's confidence in KISS-SLAM's transform (scored as DecisionGate scores
    MapClosures' guess) is at least ``veto_below``. Every closure it accepts is one the stock system adds, so on a
    drive where the model vetoes nothing the trajectory is the stock system's; what it adds is the refusal of
    look-alikes that fit (KISS-SLAM's overlap test accepts a twin street laid onto the original).

    ``veto_below``: by default the decision gate's veto threshold for the drive kind (local_map_veto_threshold:
    above every false closure that KISS-SLAM's check accepted on the calibration drives, the planted look-alikes),
    else its accept threshold for the kind. ``handoff``:
    "stock" (default) hands the graph KISS-SLAM's transform, "better" the better (by KISS-SLAM's voxel overlap)
    of it and the verdict's. Only stock-accepted proposals are scored, so it costs a model check per closure
    KISS-SLAM accepts, not per proposal."""

    name = "consensus"

    def __init__(self, stock: StockGate, decision: "DecisionGate", veto_below: float | None = None,
                 handoff: str = "stock"):
        if handoff not in CONSENSUS_HANDOFFS:
            raise DpcrError(f"unknown handoff {handoff!r} (use one of {CONSENSUS_HANDOFFS})")
        if veto_below is None:
            veto_below = decision.veto_threshold if decision.veto_threshold is not None else decision.accept_threshold
        self.stock, self.decision = stock, decision
        self.veto_below, self.handoff = float(veto_below), handoff
        self.guarded = decision.guarded

    def check(self, reference, query, initial_guess: np.ndarray, query_trajectory) -> ClosureCheck:
        started = time.perf_counter()
        stock = self.stock.check(reference, query, initial_guess, query_trajectory)
        if not stock.accepted:
            return dataclasses.replace(stock, seconds=time.perf_counter() - started,
                                       details={"stock": False, "handed": "stock"})
        verdict = self.decision.check(reference, query, stock.transform, query_trajectory)
        transform, handed = stock.transform, "stock"
        if self.handoff == "better":
            icp = self.decision.icp.for_pair(_positions(reference), _positions(query))
            if icp.overlap(verdict.transform) > icp.overlap(stock.transform):
                transform, handed = verdict.transform, "verdict"
        accepted = bool(verdict.score >= self.veto_below)
        return ClosureCheck(accepted, np.asarray(transform, float), verdict.information, verdict.score,
                            time.perf_counter() - started,
                            {**verdict.details, "stock": True, "handed": handed, "veto_below": self.veto_below})


class IcpGate:
    """Accepts every proposal, with KISS-SLAM's ICP (validate_closure's, without its overlap test) from
    MapClosures' guess: with a DriftGuard, the guard alone decides."""

    name = "icp"

    def __init__(self, icp_voxel_m: float = 0.5):
        from dpcr_ros.scorers.stack_gates import KissSlamOverlapScorer

        self.icp = KissSlamOverlapScorer(voxel_m=icp_voxel_m)

    def check(self, reference, query, initial_guess: np.ndarray, query_trajectory) -> ClosureCheck:
        started = time.perf_counter()
        transform = self.icp.for_pair(_positions(reference), _positions(query)).refined(initial_guess)
        return ClosureCheck(True, np.asarray(transform, float), np.eye(6), 1.0, time.perf_counter() - started)


@dataclass(frozen=True)
class DriftGuard:
    """Refuses a closure that odometry's drift cannot explain. The pose graph already holds where the two local
    maps are; a closure corrects that by ``inv(predicted) @ closure`` (predicted = the graph's reference -> query
    transform). Odometry drifts with the path it integrates, so the correction a right closure makes is bounded by
    the path between the two maps in the graph (odometry edges weigh their map's path length, accepted closures
    nothing: drift is reset where a closure was accepted): at most ``translation_m + translation_per_m * path``
    metres and ``rotation_deg + rotation_deg_per_m * path`` degrees. A look-alike laid onto its original asks for a
    correction of the distance between them (37-159 m on the benchmark drives), far beyond any plausible drift.
    The rates were fitted on the 29 right closures KISS-SLAM's stock gate checked on six calibration drives (town
    and corridors, seeds 10-12; benchmarks/slam_loop_closure.py --fit-guard; docs/MODEL_HISTORY.md, "The drift
    guard"), none of them a benchmark drive."""

    translation_m: float = 3.0
    translation_per_m: float = 0.008  # fitted: 3 m + 0.0052 m/m takes every right closure, times 1.5
    rotation_deg: float = 5.0
    rotation_deg_per_m: float = 0.0045  # fitted: 5 deg + 0.0028 deg/m, times 1.5

    def budget(self, path_m: float) -> tuple[float, float]:
        """(metres, degrees) a right closure may correct after ``path_m`` of odometry."""
        return (self.translation_m + self.translation_per_m * path_m,
                self.rotation_deg + self.rotation_deg_per_m * path_m)

    def judge(self, slam: "GatedKissSLAM", reference_id: int, query_id: int, transform: np.ndarray) -> dict:
        """The correction ``transform`` (reference -> query) asks of ``slam``'s graph, the path it is measured
        over, the budget, and whether it is ``within`` it."""
        from dpcr_ros.geometry import transform_errors

        graph = slam.local_map_graph
        predicted = invert_transform(graph[query_id].keypose) @ graph[reference_id].keypose
        rotation_deg, translation_m = (float(v) for v in transform_errors(np.asarray(transform, float), predicted))
        path_m = slam.graph_path_m(reference_id, query_id)
        budget_m, budget_deg = self.budget(path_m)
        return {"correction_m": translation_m, "correction_deg": rotation_deg, "path_m": path_m,
                "budget_m": budget_m, "budget_deg": budget_deg,
                "within": bool(translation_m <= budget_m and rotation_deg <= budget_deg)}


class GatedKissSLAM(KissSLAM):
    """KISS-SLAM whose loop-closure decision is ``gate.check`` (StockGate reproduces the stock system), recording
    every proposal (``proposals``) and the first scan of every local map (``first_scans``, for ground truth)."""

    def __init__(self, config: KissSLAMConfig, gate, guard: DriftGuard | None = None):
        if getattr(gate, "guarded", False) and guard is None:
            raise DpcrError("the gate accepts at its threshold for closures behind a drift guard "
                            "(DecisionGate.shipped(guarded=True)): give GatedKissSLAM a guard=DriftGuard()")
        super().__init__(config)
        self.gate, self.guard = gate, guard
        self.proposals: list[ClosureProposal] = []
        self.first_scans = {0: 0}  # local map id -> index of the scan whose pose is the map's frame
        self._scans_seen = 0

    def process_scan(self, frame, timestamps):
        self._scans_seen += 1
        super().process_scan(frame, timestamps)

    def generate_new_node(self):
        # the new local map's frame is the pose of the last scan processed (KissSLAM.generate_new_node)
        self.first_scans[self.local_map_graph.last_id + 1] = self._scans_seen - 1
        super().generate_new_node()

    def compute_closures(self, query_id, query):
        # KissSLAM.compute_closures with LoopCloser.compute's detector step, the gate's check and its information
        detector = self.closer.detector
        closure = detector.get_best_closure(query_id, query)
        inliers = int(closure.number_of_inliers)
        reference_id = int(closure.source_id)
        guess = np.asarray(closure.pose, float)
        if inliers < self.config.loop_closer.detector.inliers_threshold:
            if inliers > 0 and reference_id >= 0:  # proposed, but too few BEV inliers to be checked
                self.proposals.append(ClosureProposal(reference_id, int(query_id), inliers, guess, None))
            return
        check = self.gate.check(self.local_map_graph[reference_id].pcd, self.local_map_graph[query_id].pcd, guess,
                                self.local_map_graph[query_id].local_trajectory)
        # the correction the closure asks of the graph, recorded for every gate (what a guard is fitted on)
        judged = (self.guard or DriftGuard()).judge(self, reference_id, int(query_id), check.transform)
        check = dataclasses.replace(check, details={**check.details, "drift": judged})
        if self.guard is not None:
            check = dataclasses.replace(check, accepted=check.accepted and judged["within"])
        self.proposals.append(ClosureProposal(reference_id, int(query_id), inliers, guess, check))
        if check.accepted:
            self.closures.append((reference_id, query_id))
            self.optimizer.add_factor(reference_id, query_id, check.transform, check.information)
            self.optimize_pose_graph()

    def graph_path_m(self, first_id: int, second_id: int) -> float:
        """The shortest path (m) between two local maps in the pose graph: an odometry edge between consecutive
        maps weighs the path the earlier one's scans travelled, an accepted closure nothing (DriftGuard)."""
        import heapq

        lengths = {}
        for node in self.local_map_graph.local_maps():
            positions = np.asarray([pose[:3, 3] for pose in node.local_trajectory]).reshape(-1, 3)
            lengths[int(node.id)] = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
        edges: dict[int, list[tuple[int, float]]] = {node: [] for node in lengths}
        for node in lengths:
            if node + 1 in lengths:
                edges[node].append((node + 1, lengths[node]))
                edges[node + 1].append((node, lengths[node]))
        for a, b in self.closures:
            edges.setdefault(int(a), []).append((int(b), 0.0))
            edges.setdefault(int(b), []).append((int(a), 0.0))
        best, frontier = {int(first_id): 0.0}, [(0.0, int(first_id))]
        while frontier:
            distance, node = heapq.heappop(frontier)
            if node == int(second_id):
                return distance
            if distance > best.get(node, np.inf):
                continue
            for other, weight in edges.get(node, []):
                if distance + weight < best.get(other, np.inf):
                    best[other] = distance + weight
                    heapq.heappush(frontier, (distance + weight, other))
        return float("inf")

    def finish(self) -> np.ndarray:
        """Close the last local map and run KISS-SLAM's final per-scan optimisation (as its SlamPipeline does);
        returns the per-scan poses (N, 4, 4) in the first scan's frame."""
        self.generate_new_node()
        self.local_map_graph.erase_last_local_map()
        poses, _ = self.fine_grained_optimization()
        return np.asarray(poses)
