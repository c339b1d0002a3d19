"""What refinement (dpcr_ros.refinement) does to the verdict: selections turned correct or broken, RE / TE, scores
and accepts before / after, seconds per pair.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/bench_refinement.py --out runs/refine/real.json
    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/bench_refinement.py --sim runs/refine/sim \\
        --out runs/refine/sim.json
    python benchmarks/bench_refinement.py --report runs/refine/real.json   # tables again, no recomputation

Pairs. Real (default): the redkitchen Kinect frames 00 / 10 / 49 and fused fragments 0 / 1 of ../shared/data, all
combinations with a known relative pose, each whole and with its overlap reduced by NARROWING THE VIEW: only a band
of image columns of each cloud's (first) camera is kept (fx = fy = 585, cx = 320, cy = 240, 640 x 480), source and
target bands shifted apart, so that what is left is still what a narrower sensor would have seen (SVC's premise
holds; a plane crop would leave a hole the sensor saw). Narrowed pairs are kept when their overlap at 5 cm is
5-40 %. Simulated (--sim DIR): every fragment pair of the 3DMatch-layout scenes that ``simulate`` wrote to DIR,
with overlap >= 5 %.

Two studies per pair, both with the shipped decision model (or --model) as the scorer:
- "sc2": the whole Verifier (FPFH + SC2 + SVC + Algorithm 1 + refinement) with refinement always computed
  (score_margin inf), so the unrefined selection and its refinement are both known;
- "near": --near hypotheses per pair, the ground truth turned by 1-30 deg and moved by 0.02-0.6 m at random (both
  sides of the 15 deg / 30 cm boundary: the near misses that get accepted on real scans), each scored, refined
  and re-scored as the Verifier would.
Each record holds the scores before / after, RE / TE before / after, whether the refined transform passes SVC,
and the seconds; the tables apply the publishing policies (always publish the refined; publish when its score is
at least the unrefined one's minus a margin) to the same records.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dpcr_ros import presets  # noqa: E402
from dpcr_ros.clouds import voxel_downsample  # noqa: E402
from dpcr_ros.data.overlap import overlap_ratio  # noqa: E402
from dpcr_ros.geometry import invert_transform, perturb_transform, transform_errors  # noqa: E402
from dpcr_ros.metrics import RegistrationCriterion  # noqa: E402
from dpcr_ros.pipeline import Verifier, VerifierConfig  # noqa: E402
from dpcr_ros.refinement import RefinementConfig, refine  # noqa: E402
from dpcr_ros.svc import SightViewConstraint, Viewpoint  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
FX = FY = 585.0
CX, CY, WIDTH = 320.0, 240.0, 640
# (source columns, target columns) kept: the first band pair keeps half of each view, the last ~a fifth
BANDS = [((0, 320), (320, 640)), ((0, 400), (240, 640)), ((0, 240), (200, 640)), ((0, 640), (480, 640)),
         ((320, 640), (0, 360)), ((0, 200), (0, 640)), ((440, 640), (0, 640)), ((0, 640), (560, 640)),
         ((0, 480), (400, 640))]
MARGINS = (0.0, 0.05, 0.1, 0.2)
ACCEPT = 0.9


def _columns(points: np.ndarray, band: tuple[int, int]) -> np.ndarray:
    """The points whose pinhole projection (camera at the origin, +z forward) falls in the column band."""
    z = points[:, 2]
    u = np.full(len(points), -1.0)
    front = z > 0.05
    u[front] = FX * points[front, 0] / z[front] + CX
    return points[front & (u >= band[0]) & (u < band[1])]


def real_pairs() -> list[dict]:
    manifest = json.loads((SHARED / "manifest.json").read_text())
    load = lambda key: np.load(SHARED / manifest["clouds"][key]["file"]).astype(np.float64)  # noqa: E731
    pose = {p["src"]: np.array(p["T_src_to_tgt"]) for p in manifest["pairs"]
            if p["tgt"] == "3dmatch_rgbd/redkitchen_frames_00"}
    fragment_1_to_0 = np.array(next(p for p in manifest["pairs"] if p["name"] == "redkitchen_1_to_0")["T_src_to_tgt"])
    # Every cloud's pose in the frame of frame 00, which is also the frame of fragment 0 (its first depth frame).
    in_00 = {"frames_00": np.eye(4), "frames_10": pose["3dmatch_rgbd/redkitchen_frames_10"],
             "frames_49": pose["3dmatch_rgbd/redkitchen_frames_49"], "fragment_0": np.eye(4),
             "fragment_1": fragment_1_to_0}
    keys = {"frames_00": "3dmatch_rgbd/redkitchen_frames_00", "frames_10": "3dmatch_rgbd/redkitchen_frames_10",
            "frames_49": "3dmatch_rgbd/redkitchen_frames_49", "fragment_0": "3dmatch_redkitchen/cloud_bin_0",
            "fragment_1": "3dmatch_redkitchen/cloud_bin_1"}
    clouds = {name: voxel_downsample(load(key), 0.01) for name, key in keys.items()}  # 1 cm: ICP sees 5 cm anyway
    # (a frame is never paired with fragment 0: it was fused into it, they share measurements)
    combos = [("frames_10", "frames_00"), ("frames_49", "frames_00"), ("frames_49", "frames_10"),
              ("fragment_1", "fragment_0"), ("fragment_1", "frames_00")]
    pairs = []
    for source_name, target_name in combos:
        transform_gt = invert_transform(in_00[target_name]) @ in_00[source_name]
        source, target = clouds[source_name], clouds[target_name]
        pairs.append(dict(name=f"{source_name}->{target_name}", source=source, target=target,
                          transform_gt=transform_gt, overlap=overlap_ratio(source, target, transform_gt, 0.05)))
        for source_band, target_band in BANDS:
            narrow_source, narrow_target = _columns(source, source_band), _columns(target, target_band)
            if min(len(narrow_source), len(narrow_target)) < 500:
                continue
            overlap = overlap_ratio(narrow_source, narrow_target, transform_gt, 0.05)
            if 0.05 <= overlap <= 0.40:
                pairs.append(dict(name=f"{source_name}{list(source_band)}->{target_name}{list(target_band)}",
                                  source=narrow_source, target=narrow_target, transform_gt=transform_gt,
                                  overlap=overlap))
    for pair in pairs:
        pair["source_viewpoint"] = pair["target_viewpoint"] = Viewpoint.pinhole()
    return sorted(pairs, key=lambda pair: pair["overlap"])  # low overlap first: where a verifier earns its keep


def listed_pairs(folder: Path, max_overlap: float) -> list[dict]:
    """The pairs of a folder evaluate --pairs reads (simulate's scenes, real_validation's manifest) of overlap 5 %
    up to ``max_overlap``, and its false loop closures (no correct hypothesis), false loops first."""
    from dpcr_ros.evaluate.pairs import load_pair_list

    pairs = [dict(name=p.name, source=p.source, target=p.target, transform_gt=p.transform_gt, overlap=p.overlap,
                  source_viewpoint=p.source_viewpoint, target_viewpoint=p.target_viewpoint,
                  false_loop=getattr(p, "false_loop", False))
             for p in load_pair_list(folder) if getattr(p, "false_loop", False) or 0.05 <= p.overlap <= max_overlap]
    return sorted(pairs, key=lambda pair: (not pair["false_loop"], pair["overlap"]))


def _errors(transform, transform_gt) -> tuple[float, float]:
    re_deg, te_m = transform_errors(transform, transform_gt)
    return float(re_deg), float(te_m)


def study_pair(pair: dict, scorer, config: VerifierConfig, near: int, rng: np.random.Generator,
               with_sc2: bool) -> list[dict]:
    records = []
    false_loop = bool(pair.get("false_loop", False))
    base = dict(pair=pair["name"], overlap=float(pair["overlap"]), false_loop=false_loop)
    if with_sc2:
        began = time.perf_counter()
        verdict = Verifier(config, scorer).verify(pair["source"], pair["target"], None, pair["source_viewpoint"],
                                                  pair["target_viewpoint"])
        seconds = time.perf_counter() - began
        if verdict.refinement is not None:
            r = verdict.refinement
            records.append(dict(base, study="sc2", score_before=verdict.selection.score, score_after=r.score,
                                errors_before=_errors(verdict.selection.transform, pair["transform_gt"]),
                                errors_after=_errors(r.transform, pair["transform_gt"]), passes_svc=r.published,
                                refine_s=verdict.timings_s["refine"], pair_s=seconds, fitness=r.fitness))
    if near and not false_loop:  # a false loop has no ground truth to perturb
        source = voxel_downsample(pair["source"], config.features.voxel_m)
        target = voxel_downsample(pair["target"], config.features.voxel_m)
        pair_scorer = scorer.for_pair(source, target)
        svc = SightViewConstraint(source, target, pair["source_viewpoint"], pair["target_viewpoint"], config.svc)
        hypotheses = np.stack([perturb_transform(pair["transform_gt"], rng.uniform(1.0, 30.0),
                                                 rng.uniform(0.02, 0.6), rng) for _ in range(near)])
        before = pair_scorer.score(hypotheses)
        for hypothesis, score_before in zip(hypotheses, before):
            cpu_began = time.process_time()
            refinement = refine(source, target, hypothesis, config.refinement, pair_scorer)
            cpu_s = time.process_time() - cpu_began
            passes = bool(np.asarray(svc.check(refinement.transform[None])[1])[0])
            records.append(dict(base, study="near", score_before=float(score_before), score_after=refinement.score,
                                errors_before=_errors(hypothesis, pair["transform_gt"]),
                                errors_after=_errors(refinement.transform, pair["transform_gt"]),
                                passes_svc=passes, refine_s=refinement.seconds, refine_cpu_s=cpu_s,
                                fitness=refinement.fitness))
    return records


def _published(record: dict, margin: float) -> bool:
    return record["passes_svc"] and record["score_after"] >= record["score_before"] - margin


def summary(records: list[dict]) -> str:
    # records of a first version of this script, which paired frame 49 with fragment 0 (it is fused into it)
    records = [r for r in records if not (r["pair"].startswith("frames_49") and "->fragment_0" in r["pair"])]
    criterion = RegistrationCriterion()
    ok = lambda errors: errors[0] < criterion.max_re_deg and errors[1] < criterion.max_te_m  # noqa: E731
    for record in records:  # a false loop has no correct transform
        if record.get("false_loop"):
            record["errors_before"] = record["errors_after"] = (float("inf"), float("inf"))
    lines = []
    for study in ("sc2", "near"):
        chosen = [r for r in records if r["study"] == study]
        if not chosen:
            continue
        pairs = len({r["pair"] for r in chosen})
        correct_before = np.array([ok(r["errors_before"]) for r in chosen])
        correct_refined = np.array([ok(r["errors_after"]) for r in chosen])
        score_before = np.array([r["score_before"] for r in chosen])
        score_refined = np.array([r["score_after"] for r in chosen])
        lines += [f"### {study}: {len(chosen)} {'selections' if study == 'sc2' else 'hypotheses'} on {pairs} pairs "
                  f"(correct: RE < {criterion.max_re_deg:g} deg and TE < {100 * criterion.max_te_m:g} cm; accepted: "
                  f"score >= {ACCEPT})", "",
                  f"before refinement: {correct_before.sum()} correct, {(~correct_before).sum()} wrong; mean score "
                  f"{_mean(score_before[correct_before])} (correct) / {_mean(score_before[~correct_before])} (wrong); "
                  f"refined transforms: mean score {_mean(score_refined[correct_refined])} (correct) / "
                  f"{_mean(score_refined[~correct_refined])} (wrong); refine {np.mean([r['refine_s'] for r in chosen]):.3f}"
                  f" s per pair (ICP + one scoring)", "",
                  "| published | correct | wrong -> correct | correct -> wrong | RE deg (correct) | TE cm (correct) | "
                  "correct accepted | wrong accepted |", "|---|---|---|---|---|---|---|---|"]
        policies = [("unrefined", lambda r: False), ("refined, always", lambda r: True),
                    ("refined if it passes SVC", lambda r: r["passes_svc"])]
        policies += [(f"refined if score >= before - {m:g} (SVC not asked)",
                      lambda r, m=m: r["score_after"] >= r["score_before"] - m) for m in MARGINS]
        policies += [(f"refined if SVC and score >= before - {m:g}", lambda r, m=m: _published(r, m)) for m in MARGINS]
        default = RefinementConfig()
        policies.append(("**default**: SVC, margin 0.05, accepted only if the unrefined score is too",
                         lambda r: _published(r, default.score_margin)))
        for label, policy in policies:
            published = np.array([policy(r) for r in chosen])
            errors = np.array([r["errors_after"] if p else r["errors_before"] for r, p in zip(chosen, published)])
            scores = np.where(published, score_refined, score_before)
            if label.startswith("**default**"):  # lifts_accept False: a published refinement needs both scores
                scores = np.where(published, np.minimum(score_refined, score_before), score_before)
            correct = (errors[:, 0] < criterion.max_re_deg) & (errors[:, 1] < criterion.max_te_m)
            accepted = scores >= ACCEPT
            lines.append(f"| {label} | {correct.sum()} | {(correct & ~correct_before).sum()} | "
                         f"{(~correct & correct_before).sum()} | {_mean(errors[correct, 0], 2)} | "
                         f"{_mean(100 * errors[correct, 1], 1)} | {(accepted & correct).sum()} / {correct.sum()} | "
                         f"{(accepted & ~correct).sum()} / {(~correct).sum()} |")
        loops = [r for r in chosen if r.get("false_loop")]
        margin = RefinementConfig().score_margin
        if loops:
            lines.append(f"\nfalse loops: {len(loops)}; selection accepted before refinement "
                         f"{sum(r['score_before'] >= ACCEPT for r in loops)}, refined accepted (SVC and margin "
                         f"{margin:g}, the default) "
                         f"{sum(r['score_after' if _published(r, margin) else 'score_before'] >= ACCEPT for r in loops)}"
                         f" (with the default's accept on both scores: "
                         f"{sum(r['score_before'] >= ACCEPT and (not _published(r, margin) or r['score_after'] >= ACCEPT) for r in loops)})"
                         f", refined accepted (always published) {sum(r['score_after'] >= ACCEPT for r in loops)}; "
                         f"max score before {max(r['score_before'] for r in loops):.3f}, after "
                         f"{max(r['score_after'] for r in loops):.3f}")
        lines.append("")
    return "\n".join(lines)


def _mean(values: np.ndarray, digits: int = 3) -> str:
    return "-" if len(values) == 0 else f"{np.mean(values):.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim", type=Path, default=None, help="pairs that evaluate --pairs reads instead of the real "
                        "pairs built here: simulated scenes (simulate --out DIR), a real_validation manifest")
    parser.add_argument("--model", default=None, help="decision model checkpoint (default: the shipped one)")
    parser.add_argument("--near", type=int, default=12, help="perturbed ground truths per pair")
    parser.add_argument("--no-sc2", action="store_true", help="skip the whole-Verifier study")
    parser.add_argument("--max-pairs", type=int, default=0, help="at most this many pairs (0: all)")
    parser.add_argument("--max-overlap", type=float, default=1.0, help="with --sim: pairs of overlap 5 %% up to this")
    parser.add_argument("--max-false-loops", type=int, default=-1, help="with --sim: at most this many false loops "
                        "(-1: all)")
    parser.add_argument("--schedule", choices=("default", "wide", "point_to_point"), default="default",
                        help="default: RefinementConfig.indoor(); wide: correspondences within 10, 4, 1.5 voxels; "
                             "point_to_point: the default distances, point-to-point")
    parser.add_argument("--out", type=Path, default=None, help="records (JSON) written here")
    parser.add_argument("--report", type=Path, default=None, help="print the tables of earlier records and exit")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (on a loaded 2-core machine, 2 threads spin-wait: 0.3 s per scoring call "
                             "with 1, 5-7 s with 2, measured here)")
    parser.add_argument("--resume", action="store_true", help="keep the records already in --out, skip their pairs")
    args = parser.parse_args()
    if args.report is not None:
        print(summary(json.loads(args.report.read_text())["records"]))
        return 0
    import torch

    from dpcr_ros.scoring import load_decision_model

    torch.set_num_threads(args.threads)
    scorer = load_decision_model(args.model)
    scorer.warm_up()
    refinement = {"default": RefinementConfig.indoor(),
                  "wide": RefinementConfig.for_voxel(0.05, max_correspondence_distances_m=(0.5, 0.2, 0.075)),
                  "point_to_point": RefinementConfig.for_voxel(0.05, point_to_plane=False)}[args.schedule]
    config = dataclasses.replace(presets.verifier_config("indoor"), refinement=dataclasses.replace(
        refinement, enabled=True, score_margin=float("inf"), require_svc=False))  # policies applied afterwards
    pairs = listed_pairs(args.sim, args.max_overlap) if args.sim is not None else real_pairs()
    if args.max_false_loops >= 0:
        loops = [pair for pair in pairs if pair.get("false_loop")]
        pairs = loops[:args.max_false_loops] + [pair for pair in pairs if not pair.get("false_loop")]
    if args.max_pairs:
        pairs = pairs[:args.max_pairs]
    overlaps = ", ".join(f"{pair['overlap']:.2f}" for pair in pairs)
    print(f"{len(pairs)} pairs, overlaps {overlaps}", flush=True)
    records = []
    if args.resume and args.out is not None and args.out.is_file():
        records = json.loads(args.out.read_text())["records"]
    done = {record["pair"] for record in records}
    for index, pair in enumerate(pairs):
        if pair["name"] in done:
            continue
        began = time.perf_counter()
        rng = np.random.default_rng([0, index])  # the same hypotheses for a pair whether resumed or not
        records += study_pair(pair, scorer, config, args.near, rng, not args.no_sc2)
        print(f"[{index + 1}/{len(pairs)}] {pair['name']} overlap {pair['overlap']:.2f} "
              f"({time.perf_counter() - began:.1f} s)", flush=True)
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            temporary = args.out.with_name(f".{args.out.name}.tmp")
            temporary.write_text(json.dumps({"schedule": args.schedule, "records": records}, default=float))
            os.replace(temporary, args.out)
    print(summary(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
