"""``build_dataset``: build the Decision PCR dataset (labelled merged clouds) from registration pairs on disk.

    simulate --scenes 60 --out sim_3dmatch                          # or real 3DMatch scene folders
    build_dataset --format 3dmatch --data sim_3dmatch --out dpcr_dataset --workers 2
    build_dataset --format kitti --data dataset/sequences/00 --poses dataset/poses/00.txt \\
        --calib dataset/sequences/00/calib.txt --out dpcr_kitti           # outdoor preset (5 deg / 60 cm)
    build_dataset ... --shard 3/16                                   # one of 16 array jobs over the same --out
    build_dataset --data sim --out ds --min-overlap 0.05 --boundary-share 0.375   # + 5-15 % pairs, label boundary
    build_dataset --data sim_false_loops --out ds_loops --non-overlap-share 1     # self-similar false loops only

Resumable: rerun the same command and finished pairs are skipped. Definitions of the kinds and thresholds are in
dpcr_ros/data/builder.py and in the manifest.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch / open3d: one thread per worker process


def _spec(args) -> str:
    """The data.pairs spec of the command line: --format and --data, with the options a format takes."""
    options = {"kitti": {"poses": args.poses, "calib": args.calib, "pairs": args.pairs},
               "predator": {"split": args.split}}.get(args.format, {})
    if args.format == "kitti" and args.poses is None:
        raise SystemExit("--format kitti needs --poses (and usually --calib)")
    if args.format == "predator" and args.split is None:
        raise SystemExit("--format predator needs --split (3DMatch.pkl / 3DLoMatch.pkl)")
    query = "&".join(f"{key}={value}" for key, value in options.items() if value is not None)
    from dpcr_ros.data.catalogue import parse_spec

    if parse_spec(args.data)[0]:  # a spec of its own
        return args.data
    return f"{args.format}:{args.data}" + (f"?{query}" if query else "")


def _loader(args):
    """Every pair of the spec, overlapping or not (min_overlap 0): the builder selects, and may use the
    non-overlapping ones as false loops."""
    from dpcr_ros.data import pairs

    return pairs(_spec(args), trust_pickle=args.trust_pickle)


def _shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard takes k/n (e.g. 0/4), got {text!r}") from None
    if not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"--shard k/n needs 0 <= k < n, got {text!r}")
    return index, count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="build_dataset", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--format", choices=("3dmatch", "predator", "eth", "kitti", "shared"), default="3dmatch")
    parser.add_argument("--data", required=True,
                        help="scene folder / benchmark root / sequence folder, or any data.pairs spec (e.g. "
                             "pool:POOL?kind=outdoor&split=train), which then overrides --format")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder (created; resumed if present)")
    parser.add_argument("--split", type=Path, help="PREDATOR split file (a pickle: needs --trust-pickle)")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="allow pickle files (PREDATOR .pkl / .pth): ONLY for files from a source you trust")
    parser.add_argument("--poses", type=Path, help="KITTI pose file of the sequence")
    parser.add_argument("--calib", type=Path, help="KITTI calib.txt (velodyne -> camera Tr)")
    parser.add_argument("--pairs", type=Path, help="KITTI pairs file: lines 'source_frame target_frame'")
    parser.add_argument("--preset", choices=("indoor", "outdoor"),
                        help="thresholds / voxel preset (default: outdoor for kitti, else indoor)")
    parser.add_argument("--voxel", type=float, help="voxel in metres (default 0.05 indoor, 0.30 outdoor)")
    parser.add_argument("--min-overlap", type=float, default=0.10, help="pairs below are skipped (default 0.10)")
    parser.add_argument("--max-per-pair", type=int, default=12, help="merged clouds per pair at most (default 12)")
    parser.add_argument("--correct-fraction", type=float, default=0.25,
                        help="share of each pair's samples that are correct (default 0.25)")
    parser.add_argument("--non-overlap-share", type=float, default=0.0,
                        help="share of pairs drawn from non-overlapping pairs, false loop closures (default 0; "
                             "1: every non-overlapping pair and no overlapping one)")
    parser.add_argument("--max-false-overlap", type=float, default=0.02,
                        help="pairs below this overlap are the non-overlapping ones (false loops) that "
                             "--non-overlap-share draws (default 0.02)")
    parser.add_argument("--boundary-share", type=float, default=0.0,
                        help="share of each overlapping pair's samples that are ground-truth perturbations around "
                             "the label boundary, half just inside (5-15 deg / 15-30 cm indoor), half just outside "
                             "(15-30 deg / 30-60 cm) (default 0)")
    parser.add_argument("--boundary-outside-factor", type=float, default=0.0,
                        help="the outside band of --boundary-share reaches this many times the thresholds "
                             "(default 0: 2, the near-miss factor; 3 gives 15-45 deg / 30-90 cm indoor)")
    parser.add_argument("--high-overlap-ratio", type=float, default=1.0,
                        help="keep at most R pairs of overlap >= 0.3 per pair of 0.1 - 0.3, drawn at random "
                             "(default 1.0, as 3DMatch / 3DLoMatch; a negative value keeps all pairs, as the paper)")
    parser.add_argument("--no-near-miss-fill", action="store_true",
                        help="do not top up the small-error kinds with near-miss perturbations of the ground truth")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--shard", type=_shard, default=(0, 1), help="k/n: build only pairs k, k+n, k+2n, ...")
    parser.add_argument("--max-pairs", type=int, help="use only the first N selected pairs")
    parser.add_argument("--manifest-only", action="store_true",
                        help="only (re)assemble manifest.json from the finished pairs (after array jobs)")
    args = parser.parse_args(argv)

    from dpcr_ros.data import builder
    from dpcr_ros.errors import DpcrError

    preset = args.preset or ("outdoor" if args.format == "kitti" else "indoor")
    overrides = dict(min_overlap=args.min_overlap, max_per_pair=args.max_per_pair,
                     correct_fraction=args.correct_fraction, non_overlap_share=args.non_overlap_share,
                     max_false_overlap=args.max_false_overlap,
                     boundary_share=args.boundary_share, boundary_outside_factor=args.boundary_outside_factor,
                     near_miss_fill=not args.no_near_miss_fill, seed=args.seed,
                     high_overlap_ratio=None if args.high_overlap_ratio < 0 else args.high_overlap_ratio)
    if args.voxel is not None:
        overrides.update(voxel_m=args.voxel, overlap_distance_m=1.5 * args.voxel)
    try:
        config = builder.BuilderConfig.outdoor(**overrides) if preset == "outdoor" else \
            builder.BuilderConfig.indoor(**overrides)
        loader = _loader(args)
        description = _spec(args)
        if args.manifest_only:
            selection = builder.select_pairs(loader.entries, config)
            if args.max_pairs is not None:
                selection = selection[:args.max_pairs]
            manifest = builder.write_dataset_manifest(args.out, loader, selection, config, description)
        else:
            manifest = builder.build_dataset(loader, args.out, config, workers=args.workers, shard=args.shard,
                                             max_pairs=args.max_pairs, source_description=description)
    except DpcrError as error:
        print(f"build_dataset: {error}", file=sys.stderr)
        return 2
    print(builder.summary_table(manifest))
    return 0


if __name__ == "__main__":
    sys.exit(main())
