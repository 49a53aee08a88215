"""The `simulate` command: `qsrk simulate --out DIR --videos N --seed S --object-set A|B --fps F
[--width W --height H] [--duration SEC] [--cameras 1|2] [--depth-noise X] [--workers K] [--no-progress]`.

The main CLI calls register(subparsers); `python -m experiments.simkitchen.cli simulate ...` runs it alone.
"""

from __future__ import annotations

import argparse
import json
import sys

from qsr_kinematics.errors import QSRKError


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `simulate` subparser (its func is run)."""
    p = subparsers.add_parser("simulate", help="generate SimKitchen RGB-D videos with exact ground truth",
                              description="Generate synthetic RGB-D kitchen videos with exact RCC/QTC/QDC "
                                          "ground truth (docs/simkitchen.md).")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--videos", type=int, default=20, help="number of videos (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--object-set", default="A", help="object set A or B (default A)")
    p.add_argument("--fps", type=float, default=4.0, help="frame rate in Hz (default 4)")
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds per video (default 30)")
    p.add_argument("--cameras", type=int, default=1, help="calibrated cameras per video, 1 or 2 (default 1; 2 writes "
                                                          "cam0/ and cam1/ per video)")
    p.add_argument("--depth-noise", type=float, default=1.0, help="factor on the depth sensor's noise sigma "
                                                                  "(default 1)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Generate the data set; prints the summary as JSON. Bad input raises QSRKError."""
    from .dataset import generate_dataset

    summary = generate_dataset(args.out, videos=args.videos, seed=args.seed, object_set=args.object_set,
                               fps=args.fps, width=args.width, height=args.height, duration=args.duration,
                               cameras=args.cameras, depth_noise=args.depth_noise, progress=not args.no_progress, workers=args.workers)
    summary.pop("names", None)
    print(json.dumps(summary))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.simkitchen.cli")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except QSRKError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
