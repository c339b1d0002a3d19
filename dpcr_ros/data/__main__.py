"""``python -m dpcr_ros.data SPEC --out FOLDER``: write the pairs of any data.pairs spec as a pair folder (the
shared-samples layout that every entry point reads), with a table of its pairs by kind and overlap.

    python -m dpcr_ros.data "pool:../shared/data/real_pool?kind=outdoor" --out real_outdoor   # train/, calibration/, held_out/
    python -m dpcr_ros.data "pool:../shared/data/real_pool?kind=indoor&held_out_scale=0.2" --out real_indoor
    python -m dpcr_ros.data real-validation:../shared/data --out real_val
    python -m dpcr_ros.data real-lidar-validation:../shared/data --out real_lidar_val

A pool spec without ``split`` writes its three splits under ``--out`` from one build of the recipe. The clouds
are derived from third-party scans: write them outside the package.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dpcr_ros.data.catalogue import write_spec
from dpcr_ros.errors import DatasetError

BANDS = ((0.0, 0.10), (0.10, 0.25), (0.25, 0.50), (0.50, 1.01))


def summary(pairs: list) -> str:
    """Pairs per kind and overlap band, as a table."""
    kinds = sorted({pair.kind or ("false_loop" if pair.false_loop else "pair") for pair in pairs})
    lines = ["| kind | pairs | " + " | ".join(f"overlap {a:.2f}-{min(b, 1):.2f}" for a, b in BANDS) + " |",
             "|---|---|" + "---|" * len(BANDS)]
    for kind in kinds:
        chosen = [pair.overlap for pair in pairs if (pair.kind or ("false_loop" if pair.false_loop else "pair")) == kind]
        lines.append(f"| {kind} | {len(chosen)} | " + " | ".join(str(sum(a <= o < b for o in chosen))
                                                              for a, b in BANDS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dpcr_ros.data", description=__doc__.split("\n\n")[0])
    parser.add_argument("spec", help="a data.pairs spec (dpcr_ros/data/catalogue.py)")
    parser.add_argument("--out", type=Path, required=True, help="pair folder to write (outside the package)")
    args = parser.parse_args(argv)
    try:
        written = write_spec(args.spec, args.out)
    except DatasetError as error:
        print(f"python -m dpcr_ros.data: error: {error}", file=sys.stderr)
        return 2
    for path, pairs in written:
        print(f"{path.parent}: {len(pairs)} pairs\n{summary(pairs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
