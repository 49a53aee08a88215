"""QTC_B and QTC_C "simplified" (QSRlib's qtcbs / qtccs): symbols from two consecutive frames, then
QSRlib's collapse of repeated states and validation against the conceptual neighbourhood (CND).

Symbols are ints -1, 0, +1 (printed -, 0, +), columns [k_dist, l_dist, k_side, l_side] for the ordered
pair (k, l) = (subject, object), as in QSRlib's 4-tuple (q1, q2, q4, q5):
  k_dist: "-" when k moved towards l's previous position, "+" away; "0" when its distance to the plane
          through k's previous position orthogonal to the k-l line is <= q (the quantisation factor);
  k_side: "-" / "+" when k moved to the left / right of the directed line k -> l ("0" within q of it);
  l_dist, l_side: the same for l relative to k (the line directed l -> k).
2-D reproduces QSRlib's double-cross construction with its own float expressions (so stationary objects at
q = 0 get the same rounding-noise symbols QSRlib gives). 3-D: the distance symbols use the full 3-D
connecting line (orthogonal plane instead of orthogonal line); the side symbols are left/right of the
vertical plane through both previous centres, seen from above (+z up), i.e. computed on x, y only.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import numpy as np

from ..errors import QSRKError

SYMBOLS = np.array(["-", "0", "+"], dtype=object)  # index = symbol + 1
N_COLUMNS = {"qtcbs": 2, "qtccs": 4}


def _line_test(x0, y0, x1, y1, x2, y2):
    """QSRlib's side test of point (x0, y0) against the line (x1, y1) -> (x2, y2): the cross product and the
    squared length of the line's direction (both [...])."""
    return (x0 - x1) * (y2 - y1) - (x2 - x1) * (y0 - y1), (x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1)


def _symbol(test, sq_norm, q):
    """-1 where test > 0, +1 where test < 0, 0 where the point is within q of the line (|test|/|line| <= q)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        # Coincident previous positions give a degenerate line: 0/0 = NaN, which is not > q, so "0" as QSRlib.
        far = np.abs(test) / np.sqrt(sq_norm) > q
    return np.where(far & (test > 0), -1, np.where(far & (test < 0), 1, 0)).astype(np.int8)


def qtc_symbols(k_prev, k_now, l_prev, l_now, quantisation_factor: float = 0.0, columns: int = 4) -> np.ndarray:
    """QTC_C 4-tuples [..., 4] int8 (k_dist, l_dist, k_side, l_side) of the pairs' motion between two frames.

    k_prev, k_now, l_prev, l_now: [..., D] centres (D = 2 or 3), e.g. [steps, pairs, D].
    columns: 4 (QTC_C) or 2 (QTC_B: the distance symbols only, [..., 2]).
    """
    q = float(quantisation_factor)
    if not q >= 0:
        raise QSRKError(f"quantisation_factor: expected a number >= 0, got {quantisation_factor!r}")
    kp, kn, lp, ln = (np.asarray(a, dtype=float) for a in (k_prev, k_now, l_prev, l_now))
    kpx, kpy, lpx, lpy = kp[..., 0], kp[..., 1], lp[..., 0], lp[..., 1]
    # QSRlib's double cross, term by term (same operations, same rounding):
    dx, dy = lpx - kpx, lpy - kpy                       # the k-l connecting vector
    r1x, r1y = kpx + (-dy), kpy + dx                    # k's previous position plus the vector turned by 90 deg
    hx, hy = (kpx - r1x) / 2, (kpy - r1y) / 2
    p1x, p1y, p2x, p2y = kpx + hx, kpy + hy, r1x + hx, r1y + hy  # orthogonal line through k
    qax, qay, qbx, qby = p1x + dx, p1y + dy, p2x + dx, p2y + dy  # ... translated to l
    e0x, e0y = kpx + (kpx - lpx) / 2, kpy + (kpy - lpy) / 2      # connecting line, extended past both ends
    e1x, e1y = lpx + (lpx - kpx) / 2, lpy + (lpy - kpy) / 2

    tk, nk = _line_test(kn[..., 0], kn[..., 1], p1x, p1y, p2x, p2y)
    tl, nl = _line_test(ln[..., 0], ln[..., 1], qbx, qby, qax, qay)
    if kp.shape[-1] == 3:
        # The orthogonal line becomes the orthogonal plane: its normal is the 2-D normal plus dz, so with
        # all z equal the extra terms are exact zeros and the 2-D result is reproduced bit for bit.
        dz = lp[..., 2] - kp[..., 2]
        tk = tk + (kn[..., 2] - kp[..., 2]) * dz
        tl = tl + (ln[..., 2] - lp[..., 2]) * (-dz)
        nk = nk + dz * dz
        nl = nl + dz * dz
    elif kp.shape[-1] != 2:
        raise QSRKError(f"centres: expected 2 or 3 coordinates, got {kp.shape[-1]}")
    if columns == 2:
        return np.stack([_symbol(tk, nk, q), _symbol(tl, nl, q)], axis=-1)
    if columns != 4:
        raise QSRKError(f"columns: expected 2 (QTC_B) or 4 (QTC_C), got {columns!r}")
    sk, nsk = _line_test(kn[..., 0], kn[..., 1], e0x, e0y, e1x, e1y)
    sl, nsl = _line_test(ln[..., 0], ln[..., 1], e1x, e1y, e0x, e0y)
    # QSRlib inverts the side test's sign to get the QTC side symbol.
    return np.stack([_symbol(tk, nk, q), _symbol(tl, nl, q), -_symbol(sk, nsk, q), -_symbol(sl, nsl, q)], axis=-1)


def qtc_pairs(centres: np.ndarray, pairs: np.ndarray, quantisation_factor: float = 0.0,
              columns: int = 4) -> np.ndarray:
    """QTC_C symbols [frames - 1, pairs, 4] (or QTC_B, [frames - 1, pairs, 2] with columns=2) for every
    consecutive pair of frames and every ordered pair.

    centres: [frames, objects, D]; pairs: [P, 2] (subject, object) indices. Step s uses frames s and s + 1.
    """
    c = np.asarray(centres, dtype=float)
    if c.shape[0] < 2:
        raise QSRKError(f"frames: expected at least 2 frames for QTC, got {c.shape[0]}")
    i, j = pairs[:, 0], pairs[:, 1]
    return qtc_symbols(c[:-1, i], c[1:, i], c[:-1, j], c[1:, j], quantisation_factor, columns)


def distance_rate_symbols(centres: np.ndarray, pairs: np.ndarray, dead_zone: float = 0.0) -> np.ndarray:
    """Sign of the change of the centre distance between consecutive frames, [frames - 1, pairs] int8 in
    {-1, 0, +1} with |change| <= dead_zone -> 0. Not part of QSRlib: the project's q3."""
    c = np.asarray(centres, dtype=float)
    dist = np.linalg.norm(c[:, pairs[:, 0]] - c[:, pairs[:, 1]], axis=-1)
    change = np.diff(dist, axis=0)
    return np.where(change > dead_zone, 1, np.where(change < -dead_zone, -1, 0)).astype(np.int8)


class Chains(NamedTuple):
    """Per-pair QTC state chains, flattened, sorted by pair then position in the chain.

    pair: [R] index into the pairs; seq: [R] 1-based position in the pair's chain;
    step: [R] the step (0-based, frames step and step + 1) a state came from, -1 for states inserted by
    validation; code: [R] state codes (indices into state_table(columns)); columns: C (2 or 4).
    """

    pair: np.ndarray
    seq: np.ndarray
    step: np.ndarray
    code: np.ndarray
    columns: int

    @property
    def states(self) -> np.ndarray:
        """[R, C] int8 symbols of the states."""
        return _state_array(self.columns)[self.code]


def chains(symbols: np.ndarray, validate: bool = True, no_collapse: bool = False) -> Chains:
    """QSRlib's post-processing of per-step states [steps, pairs, C]: collapse (unless no_collapse) repeated
    consecutive states, then (if validate) insert the intermediate state the CND requires before each state
    that cannot follow its predecessor directly. Vectorised over all pairs and steps.
    """
    sym = np.asarray(symbols, dtype=np.int8)
    if sym.ndim != 3:
        raise QSRKError(f"symbols: expected shape [steps, pairs, C], got {list(sym.shape)}")
    return chain_codes(state_codes(sym), sym.shape[-1], validate, no_collapse)


def chain_codes(codes: np.ndarray, columns: int, validate: bool = True, no_collapse: bool = False) -> Chains:
    """`chains` on state codes [steps, pairs] (see state_codes); the work is on one int per state, and the
    CND's intermediate state is a lookup in a [3**C, 3**C] transition table."""
    codes = np.asarray(codes, dtype=np.int64)
    s_n, p_n = codes.shape
    keep = np.ones((p_n, s_n), dtype=bool)  # pair-major, so np.nonzero walks each pair's chain in order
    if not no_collapse and s_n > 1:
        keep[:, 1:] = (codes[1:] != codes[:-1]).T
    pair, step = np.nonzero(keep)
    cur = codes[step, pair]
    if not validate:
        return Chains(pair, _positions(pair, p_n), step, cur, columns)
    first = np.ones(len(pair), dtype=bool)
    first[1:] = pair[1:] != pair[:-1]
    prev = np.roll(cur, 1)
    ins = _transition_table(columns)[prev, cur]
    needs = ~first & (ins != cur)
    # Each kept state emits [inserted state,] state; interleave them with one scatter.
    end = np.cumsum(1 + needs)
    total = int(end[-1]) if len(end) else 0
    out_pair = np.repeat(pair, 1 + needs)
    out_step = np.full(total, -1, dtype=np.int64)
    out_code = np.empty(total, dtype=np.int64)
    out_step[end - 1] = step
    out_code[end - 1] = cur
    out_code[end[needs] - 2] = ins[needs]
    return Chains(out_pair, _positions(out_pair, p_n), out_step, out_code, columns)


def _positions(group: np.ndarray, n_groups: int) -> np.ndarray:
    """1-based position of each element within its group, for `group` sorted ascending ([R] -> [R])."""
    counts = np.bincount(group, minlength=n_groups)
    starts = np.cumsum(counts) - counts
    return np.arange(len(group)) - np.repeat(starts, counts) + 1


@functools.cache
def _state_array(columns: int) -> np.ndarray:
    """[3**C, C] int8: the symbols of every state code."""
    return np.array(list(itertools.product((-1, 0, 1), repeat=columns)), dtype=np.int8).reshape(-1, columns)


@functools.cache
def _transition_table(columns: int) -> np.ndarray:
    """[3**C, 3**C] code of the state QSRlib inserts between states prev and cur (cur itself if legal)."""
    states = _state_array(columns)
    n = len(states)
    ins = _intermediate(np.repeat(states, n, axis=0), np.tile(states, (n, 1)))
    return state_codes(ins).reshape(n, n)


def _intermediate(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """The state QSRlib inserts between `prev` and `cur` ([R, C] -> [R, C]); equal to `cur` when the
    transition is legal. A symbol jumping between - and + passes through 0; for every pair of columns where
    both states have exactly one non-zero symbol and they differ, both columns pass through 0 (QSRlib's CND
    check, column pairs in its order, each seeing the previous pairs' changes).
    """
    prev = prev.astype(np.int16)
    ins = cur.astype(np.int16)
    ins[np.abs(prev - ins) > 1] = 0
    n = ins.shape[-1]
    for j1 in range(n - 1):
        for j2 in range(j1 + 1, n):
            pa, pb, ia, ib = prev[:, j1], prev[:, j2], ins[:, j1], ins[:, j2]
            bad = ((np.abs(pa) + np.abs(pb)) == 1) & ((np.abs(ia) + np.abs(ib)) == 1) \
                & (np.maximum(np.abs(pa - ia), np.abs(pb - ib)) > 0) & ((pa - ia) + (pb - ib) != 1)
            ins[bad, j1] = 0
            ins[bad, j2] = 0
    return ins.astype(np.int8)


def state_table(columns: int) -> tuple[str, ...]:
    """All 3**columns state strings, in the order of `state_codes` ("-,-", "-,0", ..., "+,+")."""
    return tuple(",".join(t) for t in itertools.product("-0+", repeat=columns))


def state_codes(states: np.ndarray) -> np.ndarray:
    """Base-3 codes [...] (indices into state_table(C)) of int states [..., C], first symbol most significant."""
    st = np.asarray(states)
    code = np.zeros(st.shape[:-1], dtype=np.int64)
    for c in range(st.shape[-1]):  # C <= 4 column passes; cheaper than a reduction over a short last axis
        code = code * 3 + (st[..., c] + 1)
    return code


def state_strings(states: np.ndarray) -> np.ndarray:
    """"-,0,+"-style strings [R] (object array) of int states [R, C]."""
    st = np.asarray(states, dtype=np.int64).reshape(len(states), -1)
    # One lookup table of 3**C strings instead of R string concatenations.
    return np.asarray(state_table(st.shape[1]), dtype=object)[state_codes(st)]
