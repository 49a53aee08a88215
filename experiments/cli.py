"""The `experiment` command: the paper's Tables II-IV (experiments/tables.py).

qsrk experiment table2|table3|table4|observations|cameras|framerate|noise [--videos N] [--folds K] [--seed S] [--out DIR] [--jobs J]
    [--scheduler local|ADDRESS] [--cache DIR] [--data DIR] [--estimators NAME ...] [--duration SEC] [--fps HZ] [--width W] [--height H] [--cameras 1|2] [--depth-noise X] [--no-progress]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TABLE_NAMES = ("table2", "table3", "table4", "observations", "cameras", "framerate", "noise")  # tables.TABLES
# (not imported here: pandas)


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `experiment` subparser (its func is run)."""
    p = subparsers.add_parser("experiment", help="the paper's Tables II-IV on SimKitchen (render, perceive, "
                                                 "k-fold, every estimator)",
                              description="Render the SimKitchen sets, perceive them (cached), fit and run every "
                                          "estimator over k folds and write the paper's table with the "
                                          "seen / unseen split (experiments/tables.py).")
    p.add_argument("table", choices=TABLE_NAMES, help="table2 (set A), table3 (train A, test B), table4 "
                                                      "(QSRNet vs the comparison model), observations (QSRNet's "
                                                      "observation models); beyond the paper, sweeps over the "
                                                      "rendering: cameras (1 vs 2), framerate (2/4/8/15 Hz), "
                                                      "noise (0.5x-4x depth noise)")
    p.add_argument("--videos", type=int, default=20, help="videos per object set (default 20)")
    p.add_argument("--folds", type=int, default=5, help="folds over videos (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the videos and of the folds (default 0; the "
                                                       "shipped segmenter trains on seeds 100 and 200)")
    p.add_argument("--out", default=None, help="output folder (default out/experiments/<table>)")
    p.add_argument("--jobs", type=int, default=1, help="processes for rendering and perception (default 1)")
    p.add_argument("--scheduler", help="perceive the videos on Dask: 'local' (a LocalCluster of --jobs workers) or "
                                       "a scheduler address tcp://HOST:PORT (the dask extra; docs/distributed.md)")
    p.add_argument("--cache", default=None, help="perception cache (default <out>/../cache)")
    p.add_argument("--data", default=None, help="rendered videos (default <out>/../videos)")
    p.add_argument("--estimators", nargs="+", default=None, metavar="NAME",
                   help="table rows, each one argument (names hold commas: quote them, e.g. \"QSRNet, true "
                        "masks\"); default: the table's rows that are registered")
    p.add_argument("--duration", type=float, default=30.0, help="seconds per video (default 30)")
    p.add_argument("--fps", type=float, default=4.0, help="frame rate in Hz (default 4, the paper's)")
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--cameras", type=int, default=1, help="calibrated cameras per video, 1 or 2 (default 1; the "
                                                          "cameras table sweeps it)")
    p.add_argument("--depth-noise", type=float, default=1.0, help="factor on the depth sensor's noise sigma "
                                                                  "(default 1; the noise table sweeps it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (on stderr)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run the table; prints table.md and the stage timings. Bad input raises QSRKError."""
    from .tables import run_table

    rows = None if args.estimators is None else [r.strip() for r in args.estimators]
    out = Path(args.out) if args.out else Path("out/experiments") / args.table
    result = run_table(args.table, out, videos=args.videos, folds=args.folds, seed=args.seed, jobs=args.jobs,
                       scheduler=args.scheduler, cache=args.cache, data=args.data, rows=rows,
                       duration=args.duration, fps=args.fps, width=args.width, height=args.height,
                       cameras=args.cameras, depth_noise=args.depth_noise, progress=not args.no_progress)
    print(result["text"])
    print("wall seconds per stage: " + json.dumps(result["timings"]))
    print(f"-> {result['out']}")
    return 0

