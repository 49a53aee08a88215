"""`qsrk qsrlib TRACE --calculus ...`: QSRlib's JSON list of strings for a JSON or CSV trace.

The main CLI (qsr_kinematics/cli.py) calls `register(subparsers)`; `run(args)` does the work. Registering
imports nothing heavy (every `qsrk` command builds this parser); `run` loads numpy and the calculi only.
"""

from __future__ import annotations

import argparse
import sys

from ..errors import QSRKError
from .names import CALCULI


def parse_pairs(spec: str) -> list[tuple[str, str]]:
    """"a:b,c:d" -> [("a", "b"), ("c", "d")] (the CLI's --pairs)."""
    out = []
    for part in str(spec).split(","):
        a, sep, b = part.strip().partition(":")
        if not sep or not a.strip() or not b.strip() or ":" in b:
            raise QSRKError(f"--pairs: expected subject:object[,subject:object...], got {part!r} in {spec!r}")
        out.append((a.strip(), b.strip()))
    return out


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `qsrlib` subcommand to an argparse subparsers object; its default func is `run`."""
    p = subparsers.add_parser(
        "qsrlib", help="QSRlib-compatible RCC / QTC / argd relations of a trace, in QSRlib's output format",
        description="Compute QSRlib's relations (strands_qsr_lib semantics) for a trace and print QSRlib's "
                    "JSON list of strings \"t,a,b,{'calc': 'relation'}\". See docs/qsrlib.md.")
    p.add_argument("trace", help="QSRlib-style JSON trace (timestamp -> object -> x, y, z, xsize, ysize, zsize), "
                                 "a CSV laid out like QSRlib's data1.csv, or a track CSV (frame/t, object, x, y, ...)")
    p.add_argument("--calculus", required=True, metavar="|".join(CALCULI), help="the QSRlib calculus")
    p.add_argument("--quantisation-factor", type=float, default=0.0, metavar="Q",
                   help="QSRlib's quantisation_factor for RCC and QTC (default 0.0)")
    p.add_argument("--no-validate", action="store_true", help="QTC: do not insert CND intermediate states")
    p.add_argument("--no-collapse", action="store_true", help="QTC: keep repeated consecutive states")
    p.add_argument("--pairs", default=None, metavar="a:b,c:d", help="ordered pairs (default: all ordered pairs)")
    p.add_argument("--argd", default=None, metavar="close=10,near=20,...", help="argd labels and thresholds")
    p.add_argument("--format", choices=("qsrlib", "csv"), default="qsrlib",
                   help="qsrlib: QSRlib's JSON list of strings (default); csv: label columns")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; prints the result on stdout, or one error line on stderr and returns 2."""
    from .argd import parse_argd
    from .relations import compute
    from .trace import load_trace

    try:
        calculus = args.calculus
        if calculus not in CALCULI:
            raise QSRKError(f"--calculus: expected one of {'|'.join(CALCULI)}, got {calculus!r}")
        pairs = parse_pairs(args.pairs) if args.pairs is not None else None
        argd = parse_argd(args.argd) if args.argd is not None else None
        if calculus == "argd" and argd is None:
            raise QSRKError("--argd: expected label=threshold[,label=threshold...] for --calculus argd, got none")
        result = compute(load_trace(args.trace), calculus, quantisation_factor=args.quantisation_factor,
                         validate=not args.no_validate, no_collapse=args.no_collapse, pairs=pairs, argd=argd)
    except QSRKError as exc:
        print(f"qsrk qsrlib: error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "format", "qsrlib") == "csv":
        from .output import to_frame

        sys.stdout.write(to_frame(result).to_csv(index=False))
    else:
        from .output import to_qsrlib_json

        print(to_qsrlib_json(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (`python -m qsr_kinematics.qsrlib.cli qsrlib TRACE ...`), same as `qsrk qsrlib`."""
    parser = argparse.ArgumentParser(prog="qsrk")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
