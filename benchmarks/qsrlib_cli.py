"""`qsrk qsrlib` end to end (start-up, reading the trace, computing, printing QSRlib's strings), one fresh process
per run, on a 10,000-frame trace written as QSRlib's JSON trace and as a QSRlib data1-style CSV.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/qsrlib_cli.py [--frames 10000] [--objects 3] [--repeat 7]
                                                                     [--tree DIR]

QSRlib's own end-to-end times on 10,000 frames, 0.54-0.66 s for rcc5, rcc8 and argd, are the figures quoted
in issue #15 (QSRlib is not installed here); each median is compared with the fastest, 0.54 s. The output
of every run goes to a file (as `qsrk qsrlib ... > out.json` would), and the JSON and CSV runs are checked to
print the same relations (their stamps differ: a CSV row's stamp is its frame number). --tree DIR times another
checkout of the project (see benchmarks/startup.py). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from qsrlib_speed import ARGD, make_trace  # noqa: E402  (the same random-walk trace as the in-process benchmark)

from qsr_kinematics.qsrlib import Trace, to_records  # noqa: E402

CALCULI = ("rcc5", "rcc8", "qtcbs", "qtccs", "argd")
QSRLIB_ISSUE_S = (0.54, 0.66)  # QSRlib end to end, rcc5 / rcc8 / argd, 10,000 frames (issue #15)


def write_qsrlib_csv(trace: Trace, path: Path) -> None:
    """QSRlib's data1.csv layout: o<i>,x<i>,y<i>,w<i>,l<i> per object (2-D boxes), one row per frame."""
    lines = [",".join(f"o{i},x{i},y{i},w{i},l{i}" for i in range(1, len(trace.names) + 1))]
    for c, s in zip(trace.centres.tolist(), trace.sizes.tolist(), strict=True):
        lines.append(",".join(f"{n},{p[0]!r},{p[1]!r},{w[0]!r},{w[1]!r}"
                              for n, p, w in zip(trace.names, c, s, strict=True)))
    path.write_text("\n".join(lines) + "\n")


def qsrk_command() -> list[str]:
    """The installed `qsrk` script next to this interpreter (what a user runs), else `python -m`."""
    script = Path(sys.executable).with_name("qsrk")
    return [str(script)] if script.exists() else [sys.executable, "-m", "qsr_kinematics.cli"]


def tree_env(tree: str | None) -> dict:
    """The environment for the timed runs: this checkout, or `tree` first on PYTHONPATH."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if tree:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(tree).resolve()), env.get("PYTHONPATH", "")])
    return env


def time_runs(argv: list[str], out: Path, repeat: int, env: dict | None = None) -> list[float]:
    """Wall times of `repeat` fresh runs of argv, stdout to the file `out`, in out's folder (so that `python -c`
    does not find the package in the current folder ahead of PYTHONPATH)."""
    times = []
    for _ in range(repeat):
        with open(out, "w") as f:
            t0 = time.perf_counter()
            subprocess.run(argv, stdout=f, check=True, env=env, cwd=out.parent)
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=7, help="runs per (calculus, format); the median is reported")
    ap.add_argument("--tree", default=None, help="checkout to run instead of the installed package")
    args = ap.parse_args()
    env = tree_env(args.tree)
    trace = make_trace(args.frames, args.objects, dim=2)  # 2-D: QSRlib's RCC is 2-D only
    qsrk = qsrk_command()
    argd = ",".join(f"{k}={v}" for k, v in ARGD.items())
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        traces = {"json": tmp / "trace.json", "csv": tmp / "trace.csv"}
        traces["json"].write_text(json.dumps(to_records(trace)))
        write_qsrlib_csv(trace, traces["csv"])
        print(f"qsrk qsrlib end to end, {args.frames} frames, {args.objects} objects, median of {args.repeat} "
              f"(load average {os.getloadavg()[0]:.2f}); QSRlib: {QSRLIB_ISSUE_S[0]}-{QSRLIB_ISSUE_S[1]} s "
              f"(issue #15)")
        for calc in CALCULI:
            extra = ["--argd", argd] if calc == "argd" else []
            row, printed = {}, {}
            for fmt, path in traces.items():
                out = tmp / f"{calc}.{fmt}.out"
                times = time_runs([*qsrk, "qsrlib", str(path), "--calculus", calc, *extra], out, args.repeat, env)
                row[f"{fmt}_s"] = round(statistics.median(times), 3)
                printed[fmt] = json.loads(out.read_text())
            # the CSV's stamps are frame numbers (1.0, 2.0, ...), the JSON's the trace's times: compare the rest
            if [r.split(",", 1)[1] for r in printed["json"]] != [r.split(",", 1)[1] for r in printed["csv"]]:
                raise SystemExit(f"{calc}: the JSON and CSV traces gave different relations")
            row["rows"] = len(printed["json"])
            row["vs_qsrlib"] = round(QSRLIB_ISSUE_S[0] / max(row["json_s"], row["csv_s"]), 2)
            results[calc] = row
            print(f"{calc:6s} json {row['json_s']:6.3f} s  csv {row['csv_s']:6.3f} s  ({row['rows']} rows)  "
                  f"{row['vs_qsrlib']:4.2f}x faster than QSRlib's {QSRLIB_ISSUE_S[0]} s")
    slowest = max(max(r["json_s"], r["csv_s"]) for r in results.values())
    print(json.dumps({"benchmark": "qsrlib_cli", "tree": args.tree, "frames": args.frames, "objects": args.objects,
                      "load_average": round(os.getloadavg()[0], 2), "calculi": results, "slowest_s": slowest,
                      "qsrlib_issue_s": list(QSRLIB_ISSUE_S), "faster_than_qsrlib": slowest < QSRLIB_ISSUE_S[0]}))


if __name__ == "__main__":
    main()
