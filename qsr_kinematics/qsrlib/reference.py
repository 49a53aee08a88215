"""Scalar reference: the same rules, one Python loop iteration per (frame, pair), on plain floats.

Not for use: the benchmark's baseline (benchmarks/qsrlib_speed.py) and the tests' second opinion on the
vectorised code. Python floats round like float64 numpy, so the two agree exactly.
"""

from __future__ import annotations

import math

from .trace import Trace, pair_indices

_RCC8 = ("dc", "ec", "po", "eq", "tpp", "ntpp", "tppi", "ntppi")


def rcc8_box(lo1, hi1, lo2, hi2, q: float) -> str:
    """RCC-8 label of one box pair; lo/hi: sequences of D floats."""
    axes = range(len(lo1))
    if all(lo1[i] == lo2[i] and hi1[i] == hi2[i] for i in axes):
        return "eq"
    if any(lo1[i] - q > hi2[i] + q or hi1[i] + q < lo2[i] - q for i in axes):
        return "dc"
    b_in_a = all(lo1[i] <= lo2[i] and hi1[i] >= hi2[i] for i in axes)
    a_in_b = all(lo1[i] >= lo2[i] and hi1[i] <= hi2[i] for i in axes)
    # An axis on which both boxes are flat at the same coordinate (z only) cannot make them touch.
    live = [i for i in axes if not (i == 2 and lo1[i] == hi1[i] and lo2[i] == hi2[i] and lo1[i] == lo2[i])]
    same = any(abs(u - v) <= q for i in live for u in (lo1[i], hi1[i]) for v in (lo2[i], hi2[i]))
    if a_in_b:
        return "tpp" if same else "ntpp"
    if b_in_a:
        return "tppi" if same else "ntppi"
    if any((lo2[i] - q <= hi1[i] + q and lo2[i] - q >= hi1[i]) or (hi2[i] + q >= lo1[i] - q and hi2[i] + q <= lo1[i])
           for i in live):
        return "ec"
    return "po"


def _sym(test: float, sq: float, q: float) -> int:
    # x / 0 is inf (far) for x != 0 and NaN (not far) for x == 0 in numpy; Python would raise instead.
    far = (test != 0) if sq == 0 else abs(test) / math.sqrt(sq) > q
    return (-1 if test > 0 else 1 if test < 0 else 0) if far else 0


def _cross(x0, y0, x1, y1, x2, y2):
    return (x0 - x1) * (y2 - y1) - (x2 - x1) * (y0 - y1), (x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1)


def qtc_step(kp, kn, lp, ln, q: float) -> tuple[int, int, int, int]:
    """QTC_C 4-tuple (k_dist, l_dist, k_side, l_side) of one pair between two frames (D = 2 or 3)."""
    dx, dy = lp[0] - kp[0], lp[1] - kp[1]
    r1x, r1y = kp[0] + (-dy), kp[1] + dx
    hx, hy = (kp[0] - r1x) / 2, (kp[1] - r1y) / 2
    p1x, p1y, p2x, p2y = kp[0] + hx, kp[1] + hy, r1x + hx, r1y + hy
    tk, nk = _cross(kn[0], kn[1], p1x, p1y, p2x, p2y)
    tl, nl = _cross(ln[0], ln[1], p2x + dx, p2y + dy, p1x + dx, p1y + dy)
    if len(kp) == 3:
        dz = lp[2] - kp[2]
        tk, nk = tk + (kn[2] - kp[2]) * dz, nk + dz * dz
        tl, nl = tl + (ln[2] - lp[2]) * (-dz), nl + dz * dz
    e0x, e0y = kp[0] + (kp[0] - lp[0]) / 2, kp[1] + (kp[1] - lp[1]) / 2
    e1x, e1y = lp[0] + (lp[0] - kp[0]) / 2, lp[1] + (lp[1] - kp[1]) / 2
    sk, nsk = _cross(kn[0], kn[1], e0x, e0y, e1x, e1y)
    sl, nsl = _cross(ln[0], ln[1], e1x, e1y, e0x, e0y)
    return _sym(tk, nk, q), _sym(tl, nl, q), -_sym(sk, nsk, q), -_sym(sl, nsl, q)


def _intermediate(prev, cur):
    ins = [0 if abs(p - c) > 1 else c for p, c in zip(prev, cur, strict=True)]
    n = len(ins)
    for j1 in range(n - 1):
        for j2 in range(j1 + 1, n):
            pa, pb, ia, ib = prev[j1], prev[j2], ins[j1], ins[j2]
            if abs(pa) + abs(pb) == 1 and abs(ia) + abs(ib) == 1 and max(abs(pa - ia), abs(pb - ib)) > 0 \
                    and (pa - ia) + (pb - ib) != 1:
                ins[j1] = ins[j2] = 0
    return tuple(ins)


def chain(states: list[tuple[int, ...]], validate: bool, no_collapse: bool) -> list[tuple[int, ...]]:
    """QSRlib's collapse-then-validate of one pair's state list."""
    if not no_collapse:
        states = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    if not validate:
        return list(states)
    out = states[:1]
    for prev, cur in zip(states, states[1:], strict=False):
        ins = _intermediate(prev, cur)
        if ins != cur:
            out.append(ins)
        out.append(cur)
    return out


def _fmt(state) -> str:
    return ",".join("-0+"[s + 1] for s in state)


def reference_relations(trace: Trace, calculus: str, quantisation_factor: float = 0.0, validate: bool = True,
                        no_collapse: bool = False, pairs=None, argd=None) -> list[tuple[str, str, str, str]]:
    """QSRlib's rows (stamp, subject, object, relation), computed with one loop iteration per (frame, pair)."""
    q = float(quantisation_factor)
    idx = [tuple(p) for p in pair_indices(trace.names, pairs).tolist()]
    names, times = trace.names, trace.times.tolist()
    c, s = trace.centres.tolist(), trace.sizes.tolist()
    out = []
    if calculus.startswith("rcc"):
        from .rcc import RCC_FROM_RCC8  # the label maps are data, not logic
        to_calc = dict(zip(_RCC8, RCC_FROM_RCC8[calculus], strict=True))
        for f, t in enumerate(times):
            stamp = repr(t)
            for i, j in idx:
                lo1 = [x - w / 2 for x, w in zip(c[f][i], s[f][i], strict=True)]
                hi1 = [x + w / 2 for x, w in zip(c[f][i], s[f][i], strict=True)]
                lo2 = [x - w / 2 for x, w in zip(c[f][j], s[f][j], strict=True)]
                hi2 = [x + w / 2 for x, w in zip(c[f][j], s[f][j], strict=True)]
                out.append((stamp, names[i], names[j], to_calc[rcc8_box(lo1, hi1, lo2, hi2, q)]))
        return out
    if calculus == "argd":
        items = sorted(argd.items(), key=lambda kv: kv[1])
        for f, t in enumerate(times):
            stamp = repr(t)
            for i, j in idx:
                d = math.sqrt(sum((u - v) ** 2 for u, v in zip(c[f][i], c[f][j], strict=True)))
                out.append((stamp, names[i], names[j], next((k for k, v in items if d <= v), items[-1][0])))
        return out
    ncol = 2 if calculus == "qtcbs" else 4
    per_pair = {}
    for i, j in idx:
        states = [qtc_step(c[f][i], c[f + 1][i], c[f][j], c[f + 1][j], q)[:ncol] for f in range(len(times) - 1)]
        per_pair[(i, j)] = chain(states, validate, no_collapse)
    longest = max((len(v) for v in per_pair.values()), default=0)
    for k in range(longest):
        stamp = repr(times[k + 1]) if (no_collapse and not validate) else str(k + 1)
        for i, j in idx:
            ch = per_pair[(i, j)]
            if k < len(ch):
                out.append((stamp, names[i], names[j], _fmt(ch[k])))
    return out


def reference_strings(trace: Trace, calculus: str, **kw) -> list[str]:
    """QSRlib's lines "t,a,b,{'calc': 'relation'}" of `reference_relations`."""
    return [f"{t},{a},{b},{{'{calculus}': '{r}'}}" for t, a, b, r in reference_relations(trace, calculus, **kw)]
