"""One entry point for every QSRlib-compatible calculus: a Trace in, a QSRResult (flat label rows) out."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import QSRKError
from .argd import argd_codes, sorted_thresholds
from .names import CALCULI
from .qtc import N_COLUMNS, chain_codes, distance_rate_symbols, qtc_pairs, state_codes, state_table
from .rcc import RCC_FROM_RCC8, rcc_pairs
from .trace import Trace, pair_indices

# Rows of (frame, pair) cells handled per block: small enough for the temporaries to stay in cache, which
# makes the elementwise rules 2-3x faster than on whole [frames, pairs] arrays (benchmarks/qsrlib_speed.py).
BLOCK_CELLS = 8192


@dataclass(frozen=True)
class QSRResult:
    """Flat rows of one calculus, ordered as QSRlib prints them (by stamp, then pair), stored as codes.

    calculus: the QSRlib name; params: the parameters used; names: the trace's object names.
    pairs: [P, 2] object indices of the ordered pairs; pair: [R] pair of each row.
    index: [R] int, 1-based frame index (single-frame calculi), or position in the pair's chain (QTC).
    t: [R] float, timestamp of the (later) frame the row describes; NaN for states inserted by validation.
    code: [R] int, index into `labels` (the calculus' QSRlib label strings).
    stamp_is_index: QSRlib's first output field is `index` (QTC with collapse or validation) rather than t.
    q3: [R] int8 sign of the centre-distance change (the project's q3), only for frame-aligned QTC
      (validate off, collapse off), else None.
    The string columns (stamp, subject, object, relation) are built on first use.
    """

    calculus: str
    params: dict
    names: tuple[str, ...]
    pairs: np.ndarray
    pair: np.ndarray
    index: np.ndarray
    t: np.ndarray
    code: np.ndarray
    labels: tuple[str, ...]
    stamp_is_index: bool = False
    q3: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.code)

    @cached_property
    def relation(self) -> np.ndarray:
        """[R] QSRlib labels (object array)."""
        return np.asarray(self.labels, dtype=object)[self.code]

    @cached_property
    def subject(self) -> np.ndarray:
        """[R] subject names (object array)."""
        return np.asarray(self.names, dtype=object)[self.pairs[self.pair, 0]]

    @cached_property
    def object(self) -> np.ndarray:
        """[R] object names (object array)."""
        return np.asarray(self.names, dtype=object)[self.pairs[self.pair, 1]]

    @cached_property
    def stamp(self) -> np.ndarray:
        """[R] QSRlib's first output field: repr of the timestamp ("1.0"), or the chain position ("1")."""
        if self.stamp_is_index:
            top = int(self.index.max(initial=0))
            return np.array([str(i) for i in range(top + 1)], dtype=object)[self.index]
        # One repr per distinct time, not per row.
        uniq, inv = np.unique(self.t, return_inverse=True)
        return np.array([repr(x) for x in uniq.tolist()], dtype=object)[inv.reshape(-1)]


def compute(trace: Trace, calculus: str, quantisation_factor: float = 0.0, validate: bool = True,
            no_collapse: bool = False, pairs: Sequence[tuple[str, str]] | None = None,
            argd: Mapping[str, float] | None = None) -> QSRResult:
    """QSRlib's answer for `calculus` on `trace`, for all ordered pairs (default) or `pairs`.

    quantisation_factor: RCC and QTC (QSRlib's default 0.0); validate / no_collapse: QTC only (QSRlib's
    defaults True / False); argd: {label: threshold}, required for "argd".
    """
    if calculus not in CALCULI:
        raise QSRKError(f"calculus: expected one of {list(CALCULI)}, got {calculus!r}")
    if not isinstance(trace, Trace):
        raise QSRKError(f"trace: expected a qsr_kinematics.qsrlib.Trace, got {type(trace).__name__}")
    try:
        q = float(quantisation_factor)
    except (TypeError, ValueError) as exc:
        raise QSRKError(f"quantisation_factor: expected a number >= 0, got {quantisation_factor!r}") from exc
    if not q >= 0:
        raise QSRKError(f"quantisation_factor: expected a number >= 0, got {quantisation_factor!r}")
    idx = pair_indices(trace.names, pairs)
    if calculus in N_COLUMNS:
        return _qtc(trace, calculus, q, bool(validate), bool(no_collapse), idx)
    f_n, p_n = len(trace.times), len(idx)
    block = max(1, BLOCK_CELLS // max(p_n, 1))
    if calculus in RCC_FROM_RCC8:
        code = np.concatenate([rcc_pairs(trace.centres[k:k + block], trace.sizes[k:k + block], idx, q)
                               for k in range(0, f_n, block)])
        labels, params = RCC_FROM_RCC8[calculus], {"quantisation_factor": q}
    else:
        if argd is None:
            raise QSRKError("argd: expected thresholds {label: distance} for calculus 'argd', got None")
        labels, thr = sorted_thresholds(argd)
        c = trace.centres
        diff = c[:, idx[:, 0]] - c[:, idx[:, 1]]
        # Same expression as QSRlib: sqrt of the sum of squared coordinate differences.
        code = argd_codes(np.sqrt(np.sum(np.square(diff), axis=-1)), thr)
        params = {"qsr_relations_and_values": dict(argd)}
    frame = np.repeat(np.arange(f_n), p_n)
    return QSRResult(calculus, params, trace.names, idx, np.tile(np.arange(p_n), f_n), frame + 1,
                     trace.times[frame], code.reshape(-1), tuple(labels))


def _qtc(trace, calculus, q, validate, no_collapse, idx) -> QSRResult:
    ncol = N_COLUMNS[calculus]
    if len(trace.times) < 2:
        raise QSRKError(f"frames: expected at least 2 frames for QTC, got {len(trace.times)}")
    block = max(1, BLOCK_CELLS // max(len(idx), 1))
    s_n = len(trace.times) - 1
    codes = np.concatenate([state_codes(qtc_pairs(trace.centres[k:k + block + 1], idx, q, columns=ncol))
                            for k in range(0, s_n, block)])
    ch = chain_codes(codes, ncol, validate=validate, no_collapse=no_collapse)
    # QSRlib's print order: by stamp (chain position), then pair.
    order = np.lexsort((ch.pair, ch.seq))
    pair, seq, step = ch.pair[order], ch.seq[order], ch.step[order]
    t = np.where(step >= 0, trace.times[np.maximum(step, 0) + 1], np.nan)
    # Frame-aligned output (no collapse, no validation): QSRlib stamps each state with the later frame's time.
    frame_aligned = no_collapse and not validate
    q3 = distance_rate_symbols(trace.centres, idx, q)[step, pair] if frame_aligned else None
    params = {"quantisation_factor": q, "validate": validate, "no_collapse": no_collapse}
    return QSRResult(calculus, params, trace.names, idx, pair, seq, t, ch.code[order],
                     state_table(ncol), stamp_is_index=not frame_aligned, q3=q3)
