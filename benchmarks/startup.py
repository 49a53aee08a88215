"""Start-up: wall time of light `qsrk` commands and of `import qsr_kinematics`, one fresh process per run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/startup.py [--repeat 7] [--tree DIR]

--tree DIR runs another checkout of the project with this interpreter (DIR goes first on PYTHONPATH), e.g.
the code before the lazy imports: `git archive da451b2 | tar -x -C /tmp/before` and `--tree /tmp/before`.
`qsrk filter` is timed twice in a row on a fresh compilation cache folder: the second run loads the compiled
programs from the cache (a tree without the cache compiles both times). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from qsrlib_cli import qsrk_command, time_runs, tree_env, write_qsrlib_csv  # noqa: E402
from qsrlib_speed import make_trace  # noqa: E402

from qsr_kinematics.qsrlib import to_records  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="runs per command; the median is reported")
    ap.add_argument("--tree", default=None, help="checkout to run instead of the installed package")
    args = ap.parse_args()
    env = tree_env(args.tree)
    qsrk = qsrk_command()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env["QSRK_COMPILATION_CACHE"] = str(tmp / "cache")  # the user's cache folder is left alone
        small, model, pred = tmp / "small.csv", tmp / "m.npz", tmp / "pred.csv"
        for argv in (["sample", "--spec", "qsrnet", "--sequences", "5", "--steps", "20", "--out", str(small)],
                     ["fit", "--spec", "qsrnet", "--tracks", str(small), "--out", str(model)],
                     ["filter", "--model", str(model), "--tracks", str(small), "--out", str(pred)]):
            subprocess.run([*qsrk, *argv], check=True, env=env, stdout=subprocess.DEVNULL)
        trace = make_trace(10_000, 3, dim=2)
        (tmp / "trace.json").write_text(json.dumps(to_records(trace)))
        write_qsrlib_csv(trace, tmp / "trace.csv")
        commands = {
            "python -c 'import qsr_kinematics'": [sys.executable, "-c", "import qsr_kinematics"],
            "qsrk --help": [*qsrk, "--help"],
            "qsrk evaluate (5 x 20 rows)": [*qsrk, "evaluate", "--pred", str(pred), "--truth", str(small)],
            "qsrk qsrlib trace.json --calculus rcc8 (10,000 frames)": [*qsrk, "qsrlib", str(tmp / "trace.json"),
                                                                        "--calculus", "rcc8"],
            "qsrk qsrlib trace.csv --calculus qtccs (10,000 frames)": [*qsrk, "qsrlib", str(tmp / "trace.csv"),
                                                                        "--calculus", "qtccs"],
        }
        for name, argv in commands.items():
            results[name] = statistics.median(time_runs(argv, tmp / "out", args.repeat, env))
        # filter: a fresh cache folder per pair of runs; first = compiles, second = from the cache
        filter_argv = [*qsrk, "filter", "--model", str(model), "--tracks", str(small), "--out", str(pred)]
        first, second = [], []
        for k in range(args.repeat):
            cache_env = dict(env, QSRK_COMPILATION_CACHE=str(tmp / f"cache{k}"))
            first += time_runs(filter_argv, tmp / "out", 1, cache_env)
            second += time_runs(filter_argv, tmp / "out", 1, cache_env)
        results["qsrk filter (5 x 20 rows), first run"] = statistics.median(first)
        results["qsrk filter, second run (compilation cache)"] = statistics.median(second)
    load = os.getloadavg()[0]
    print(f"median of {args.repeat} fresh processes, load average {load:.2f}"
          + (f", tree {args.tree}" if args.tree else ""))
    for name, seconds in results.items():
        print(f"{seconds:7.3f} s  {name}")
    print(json.dumps({"benchmark": "startup", "tree": args.tree, "load_average": round(load, 2),
                      "seconds": {k: round(v, 3) for k, v in results.items()}}))


if __name__ == "__main__":
    main()
