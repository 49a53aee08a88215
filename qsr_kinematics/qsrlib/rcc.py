"""RCC-8 on axis-aligned boxes with QSRlib's quantisation factor, and RCC-5 / RCC-4 / RCC-2 mapped from it.

QSRlib's rule (2-D), applied per axis and combined with any/all so it holds for 2-D and 3-D boxes alike:
  eq    every box coordinate equal;
  dc    on some axis the gap between the boxes exceeds 2q  (a_lo - q > b_hi + q or a_hi + q < b_lo - q);
  tpp   A inside B (on all axes) and some pair of faces within q on some axis; tppi likewise for B inside A;
  ntpp  A inside B otherwise; ntppi likewise;
  ec    on some axis the gap is in [q, 2q] (QSRlib's "quantisation edges overlap, boxes do not");
  po    otherwise.
The tests are QSRlib's, in its order and with its float expressions, so 2-D results match it bit for bit.
3-D: when both boxes have no z-extent and the same z (2-D data in a 3-D trace), the z-axis is ignored, so
the answer is the 2-D one.
"""

from __future__ import annotations

import numpy as np

from ..errors import QSRKError

RCC8_LABELS = ("dc", "ec", "po", "eq", "tpp", "ntpp", "tppi", "ntppi")
DC, EC, PO, EQ, TPP, NTPP, TPPI, NTPPI = range(8)

# QSRlib's mappings from RCC-8 (qsr_rcc5.py, qsr_rcc4.py, qsr_rcc2.py): note RCC-4 puts ec in po and eq in pp.
RCC_FROM_RCC8 = {
    "rcc8": RCC8_LABELS,
    "rcc5": ("dr", "dr", "po", "eq", "pp", "pp", "ppi", "ppi"),
    "rcc4": ("dc", "po", "po", "pp", "pp", "pp", "ppi", "ppi"),
    "rcc2": ("dc", "c", "c", "c", "c", "c", "c", "c"),
}
RCC_LABELS = {
    "rcc8": RCC8_LABELS,
    "rcc5": ("dr", "po", "pp", "ppi", "eq"),
    "rcc4": ("dc", "po", "pp", "ppi"),
    "rcc2": ("dc", "c"),
}


def boxes(centres: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners [..., D] of axis-aligned boxes centred on `centres` with full extents `sizes`.

    Same expression as QSRlib's bounding box (x - w/2, x + w/2), so the corners are bit-identical.
    """
    c = np.asarray(centres, dtype=float)
    half = np.asarray(sizes, dtype=float) / 2
    return c - half, c + half


def rcc8_codes(lo1: np.ndarray, hi1: np.ndarray, lo2: np.ndarray, hi2: np.ndarray,
               quantisation_factor: float = 0.0) -> np.ndarray:
    """RCC-8 codes (indices into RCC8_LABELS) of box 1 relative to box 2.

    lo1, hi1, lo2, hi2: [..., D] box corners (e.g. [frames, pairs, D]); returns int8 [...] (e.g. [frames, pairs]).
    """
    q = float(quantisation_factor)
    if not q >= 0:
        raise QSRKError(f"quantisation_factor: expected a number >= 0, got {quantisation_factor!r}")
    # Axis first and contiguous: the per-axis any/all become a few elementwise ops on [...] blocks, which is
    # much faster than reducing over a trailing axis of length 2 or 3.
    a, b, c, d = (np.ascontiguousarray(np.moveaxis(np.asarray(x, dtype=float), -1, 0)) for x in (lo1, hi1, lo2, hi2))
    return _rcc8_axis_first(a, b, c, d, q)


def _rcc8_axis_first(a, b, c, d, q: float) -> np.ndarray:
    """rcc8_codes on corners laid out [D, ...]."""
    aq, bq, cq, dq = a - q, b + q, c - q, d + q  # QSRlib's a - q, b + q, c - q, d + q (same rounding)
    eq = np.logical_and.reduce((a == c) & (b == d), axis=0)
    dc = np.logical_or.reduce((aq > dq) | (bq < cq), axis=0)
    b_in_a = np.logical_and.reduce((a <= c) & (b >= d), axis=0)
    a_in_b = np.logical_and.reduce((a >= c) & (b <= d), axis=0)
    same = (np.abs(a - c) <= q) | (np.abs(a - d) <= q) | (np.abs(b - c) <= q) | (np.abs(b - d) <= q)
    ec = ((cq <= bq) & (cq >= b)) | ((dq >= aq) & (dq <= a))
    if len(a) == 3:
        # Both boxes flat (no z-extent) at the same height: 2-D data placed in a 3-D trace. That z-axis says
        # nothing, so it must not make the boxes touch (ec) or share a face (tpp); the rest already holds.
        flat = (a[2] == b[2]) & (c[2] == d[2]) & (a[2] == c[2])
        same[2] &= ~flat
        ec[2] &= ~flat
    same = np.logical_or.reduce(same, axis=0)
    ec = np.logical_or.reduce(ec, axis=0)
    # np.select takes the first true condition: the same precedence as QSRlib's chain of early returns.
    return np.select(
        [eq, dc, a_in_b & same, b_in_a & same, a_in_b, b_in_a, ec],
        [EQ, DC, TPP, TPPI, NTPP, NTPPI, EC], default=PO).astype(np.int8)


def rcc_pairs(centres: np.ndarray, sizes: np.ndarray, pairs: np.ndarray,
              quantisation_factor: float = 0.0) -> np.ndarray:
    """RCC-8 codes [frames, pairs] for every frame and ordered pair.

    centres, sizes: [frames, objects, D]; pairs: [P, 2] (subject, object) indices.
    """
    q = float(quantisation_factor)
    if not q >= 0:
        raise QSRKError(f"quantisation_factor: expected a number >= 0, got {quantisation_factor!r}")
    lo, hi = (np.ascontiguousarray(x.transpose(2, 0, 1)) for x in boxes(centres, sizes))  # [D, frames, objects]
    i, j = pairs[:, 0], pairs[:, 1]
    return _rcc8_axis_first(lo[..., i], hi[..., i], lo[..., j], hi[..., j], q)


def rcc_labels(codes: np.ndarray, calculus: str = "rcc8") -> np.ndarray:
    """QSRlib labels (object array, same shape as `codes`) of RCC-8 codes in `calculus` rcc2|rcc4|rcc5|rcc8."""
    if calculus not in RCC_FROM_RCC8:
        raise QSRKError(f"calculus: expected one of {sorted(RCC_FROM_RCC8)}, got {calculus!r}")
    return np.asarray(RCC_FROM_RCC8[calculus], dtype=object)[np.asarray(codes, dtype=np.int64)]
