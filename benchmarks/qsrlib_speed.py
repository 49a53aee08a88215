"""Speed of the vectorised QSRlib-compatible calculi against a per-(frame, pair) Python loop, in one run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/qsrlib_speed.py [--frames 10000] [--objects 3]

Both sides compute the same rows (stamp, subject, object, relation), checked equal; "ratio" compares that
computation, "strings_ratio" the same plus formatting QSRlib's output strings. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from qsr_kinematics.qsrlib import Trace, compute, to_qsrlib_strings
from qsr_kinematics.qsrlib.reference import reference_relations, reference_strings

CALCULI = ("rcc8", "rcc5", "qtcbs", "qtccs", "argd")
ARGD = {"touch": 0.3, "close": 1.0, "near": 3.0, "far": 10.0}


def make_trace(frames: int, objects: int, dim: int, seed: int = 0) -> Trace:
    """Random-walk centres (metres, 30 Hz-like steps) and slowly varying box sizes."""
    rng = np.random.default_rng(seed)
    centres = np.cumsum(rng.normal(0.0, 0.05, (frames, objects, dim)), axis=0) + rng.uniform(-2, 2, (1, objects, dim))
    sizes = np.abs(0.5 + 0.05 * np.cumsum(rng.normal(0, 0.02, (frames, objects, dim)), axis=0))
    return Trace(np.arange(frames) / 30.0, tuple(f"o{i}" for i in range(objects)), centres, sizes)


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--dim", type=int, choices=(2, 3), default=3)
    ap.add_argument("--repeat", type=int, default=5, help="best of N runs for each side")
    args = ap.parse_args()
    trace = make_trace(args.frames, args.objects, args.dim)
    kw = {"quantisation_factor": 0.01, "validate": True, "no_collapse": False, "argd": ARGD}
    for calc in CALCULI:  # warm-up: first-call costs (imports, caches, the CND table) are not the subject
        to_qsrlib_strings(compute(make_trace(50, args.objects, args.dim), calc, **kw))
    results = {}
    tot = {"vec": 0.0, "loop": 0.0, "vec_str": 0.0, "loop_str": 0.0}
    for calc in CALCULI:
        # Relations: the rows (stamp, subject, object, relation) each side computes.
        t_vec, res = _best(lambda c=calc: compute(trace, c, **kw), args.repeat)
        t_loop, ref = _best(lambda c=calc: reference_relations(trace, c, **kw), args.repeat)
        if list(zip(res.stamp, res.subject, res.object, res.relation, strict=True)) != ref:
            raise SystemExit(f"{calc}: vectorised and loop relations differ")
        # End to end: the same plus formatting QSRlib's output strings (a Python string per row either way).
        t_vec_s, vec_s = _best(lambda c=calc: to_qsrlib_strings(compute(trace, c, **kw)), args.repeat)
        t_loop_s, ref_s = _best(lambda c=calc: reference_strings(trace, c, **kw), args.repeat)
        if vec_s != ref_s:
            raise SystemExit(f"{calc}: vectorised and loop strings differ")
        for k, v in zip(tot, (t_vec, t_loop, t_vec_s, t_loop_s), strict=True):
            tot[k] += v
        results[calc] = {"rows": len(res), "vectorised_s": round(t_vec, 4), "loop_s": round(t_loop, 4),
                         "ratio": round(t_loop / t_vec, 1), "strings_ratio": round(t_loop_s / t_vec_s, 1)}
        print(f"{calc:6s} relations: vectorised {t_vec * 1e3:7.1f} ms  loop {t_loop * 1e3:7.1f} ms  "
              f"ratio {t_loop / t_vec:5.1f}x | with strings: {t_vec_s * 1e3:7.1f} ms vs {t_loop_s * 1e3:7.1f} ms  "
              f"ratio {t_loop_s / t_vec_s:5.1f}x  ({len(res)} rows, identical)")
    ratio, sratio = tot["loop"] / tot["vec"], tot["loop_str"] / tot["vec_str"]
    print(f"all    relations: vectorised {tot['vec'] * 1e3:7.1f} ms  loop {tot['loop'] * 1e3:7.1f} ms  "
          f"ratio {ratio:5.1f}x | with strings: ratio {sratio:5.1f}x")
    print(json.dumps({"benchmark": "qsrlib_speed", "frames": args.frames, "objects": args.objects,
                      "pairs": args.objects * (args.objects - 1), "dim": args.dim, "calculi": results,
                      "vectorised_s": round(tot["vec"], 4), "loop_s": round(tot["loop"], 4),
                      "ratio": round(ratio, 1), "min_ratio": min(r["ratio"] for r in results.values()),
                      "strings_ratio": round(sratio, 1)}))


if __name__ == "__main__":
    main()
