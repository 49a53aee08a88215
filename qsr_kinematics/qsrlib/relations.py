"""One entry point for every QSRlib-compatible calculus: a Trace in, a QSRResult (flat label rows) out."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import QSRKError
from .argd import argd_pairs
from .qtc import N_COLUMNS, chains, distance_rate_symbols, qtc_pairs, state_strings
from .rcc import RCC_FROM_RCC8, rcc_labels, rcc_pairs
from .trace import Trace, pair_indices

CALCULI = ("rcc2", "rcc4", "rcc5", "rcc8", "qtcbs", "qtccs", "argd")


@dataclass(frozen=True)
class QSRResult:
    """Flat rows of one calculus, ordered as QSRlib prints them (by stamp, then pair).

    calculus: the QSRlib name; params: the parameters used.
    stamp: [R] QSRlib's first output field: the timestamp ("1.0"), or for QTC with collapse or validation
      the 1-based position of the state in its pair's chain ("1").
    index: [R] int, 1-based frame index (single-frame calculi), or position in the pair's chain (QTC).
    t: [R] float, timestamp of the (later) frame the row describes; NaN for states inserted by validation.
    subject, object: [R] names; relation: [R] QSRlib labels.
    q3: [R] int8 sign of the centre-distance change (the project's q3), only for frame-aligned QTC
      (validate off, collapse off), else None.
    """

    calculus: str
    params: dict
    stamp: np.ndarray
    index: np.ndarray
    t: np.ndarray
    subject: np.ndarray
    object: np.ndarray
    relation: np.ndarray
    q3: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.relation)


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
    names = np.asarray(trace.names, dtype=object)
    f_n, p_n = len(trace.times), len(idx)
    if calculus in N_COLUMNS:
        return _qtc(trace, calculus, q, bool(validate), bool(no_collapse), idx, names)
    if calculus in RCC_FROM_RCC8:
        labels = rcc_labels(rcc_pairs(trace.centres, trace.sizes, idx, q), calculus)
        params = {"quantisation_factor": q}
    else:
        if argd is None:
            raise QSRKError("argd: expected thresholds {label: distance} for calculus 'argd', got None")
        labels = argd_pairs(trace.centres, idx, argd)
        params = {"qsr_relations_and_values": dict(argd)}
    frame = np.repeat(np.arange(f_n), p_n)
    pair = np.tile(np.arange(p_n), f_n)
    stamps = np.array([repr(float(t)) for t in trace.times], dtype=object)
    return QSRResult(calculus, params, stamps[frame], frame + 1, trace.times[frame],
                     names[idx[pair, 0]], names[idx[pair, 1]], labels.reshape(-1))


def _qtc(trace, calculus, q, validate, no_collapse, idx, names) -> QSRResult:
    sym = qtc_pairs(trace.centres, idx, q)[..., : N_COLUMNS[calculus]]
    ch = chains(sym, validate=validate, no_collapse=no_collapse)
    # QSRlib's print order: by stamp (chain position), then pair.
    order = np.lexsort((ch.pair, ch.seq))
    pair, seq, step, states = ch.pair[order], ch.seq[order], ch.step[order], ch.states[order]
    t = np.where(step >= 0, trace.times[np.maximum(step, 0) + 1], np.nan)
    frame_aligned = no_collapse and not validate
    if frame_aligned:
        # QSRlib then labels each state with the later frame's timestamp instead of its chain position.
        stamp = np.array([repr(float(x)) for x in t], dtype=object)
        q3 = distance_rate_symbols(trace.centres, idx, q)[step, pair]
    else:
        stamp = np.array([str(int(s)) for s in seq], dtype=object)
        q3 = None
    params = {"quantisation_factor": q, "validate": validate, "no_collapse": no_collapse}
    return QSRResult(calculus, params, stamp, seq, t, names[idx[pair, 0]], names[idx[pair, 1]],
                     state_strings(states), q3)
