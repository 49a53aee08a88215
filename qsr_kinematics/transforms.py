"""Transforms of a track table a user already has (docs/tracks.md, "Table transforms").

smooth_rates: causal smoothing of rate columns per (sequence, subject, object) track, so that a filter fed the
result stays online: the value at step k uses steps <= k of its own track only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from .errors import QSRKError
from .tracks import KEY_COLUMNS, validate_tracks

SMOOTH_METHODS = ("average", "savgol")
RATE_COLUMNS = ("m3", "m4", "m5")


def check_smoothing(window, method: str, order, columns: Sequence[str]) -> None:
    """QSRKError naming the setting, the expected and the actual value."""
    if method not in SMOOTH_METHODS:
        raise QSRKError(f"method: expected one of {list(SMOOTH_METHODS)}, got {method!r}")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
        raise QSRKError(f"window: expected an integer >= 1 (steps), got {window!r}")
    if method == "savgol" and (isinstance(order, bool) or not isinstance(order, (int, np.integer))
                               or not 0 <= order < window):
        raise QSRKError(f"order: expected an integer in [0, window - 1] = [0, {window - 1}] (a polynomial of degree "
                        f">= window passes through every point and smooths nothing), got {order!r}")
    if isinstance(columns, str) or not columns or len(set(columns)) != len(columns):
        raise QSRKError(f"columns: expected distinct column names, got {columns!r}")
    clash = [c for c in columns if c in (*KEY_COLUMNS, "t")]
    if clash:
        raise QSRKError(f"columns: expected metric columns, got the key column(s) {clash}")


def smooth_rates(tracks: pd.DataFrame, window: int, method: str = "average",
                 columns: Sequence[str] = RATE_COLUMNS, order: int = 2, source: str = "tracks") -> pd.DataFrame:
    """A copy of the table with `columns` causally smoothed along each (sequence, subject, object) track.

    Step k of a track (rows of the track in table order, which validate_tracks checks is time order) uses the
    window of steps max(0, k - window + 1) .. k of the same track, and of those only the non-NaN values:
      average: y_k = mean of the window's values;
      savgol:  y_k = p(t_k), p the least-squares polynomial in t of degree min(order, n - 1) through the
               window's n values at their real times (fewer than order + 1 values, e.g. at a track's start:
               a lower degree; one value: itself).
    A NaN input stays NaN (smoothing fills no missing observation). Other columns are unchanged.
    """
    columns = list(columns)
    check_smoothing(window, method, order, columns)
    validate_tracks(tracks, columns, None, source)
    out = tracks.copy()
    if len(out) == 0:
        return out
    keys = tracks[list(KEY_COLUMNS)].astype(str)
    group = keys.groupby(list(KEY_COLUMNS), sort=False).ngroup().to_numpy()
    order_rows = np.lexsort((np.arange(len(tracks)), group))        # tracks contiguous, steps in row order
    g = group[order_rows]
    first = np.r_[True, g[1:] != g[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(g)), 0))   # each sorted row's track start
    t = pd.to_numeric(tracks["t"]).to_numpy(dtype=float)[order_rows]
    for col in columns:
        y = pd.to_numeric(tracks[col]).to_numpy(dtype=float)[order_rows]
        smoothed = (_causal_average(y, start, window) if method == "average"
                    else _causal_savgol(t, y, start, window, int(order)))
        smoothed[np.isnan(y)] = np.nan
        values = np.empty(len(y))
        values[order_rows] = smoothed
        out[col] = values
    return out


def _causal_average(y: np.ndarray, start: np.ndarray, window: int) -> np.ndarray:
    """Mean of the non-NaN y over rows max(start_k, k - window + 1) .. k, for y [N] sorted by track (start [N]:
    the row where k's track begins); NaN where the window has no value. Cumulative sums: O(N)."""
    ok = ~np.isnan(y)
    csum = np.r_[0.0, np.cumsum(np.where(ok, y, 0.0))]
    ccount = np.r_[0, np.cumsum(ok)]
    k = np.arange(len(y))
    lo = np.maximum(start, k - window + 1)
    n = ccount[k + 1] - ccount[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[k + 1] - csum[lo]) / np.maximum(n, 1), np.nan)


SAVGOL_CHUNK = 65_536  # rows per batch of least-squares fits: bounds the [rows, window, order + 1] arrays


def _causal_savgol(t: np.ndarray, y: np.ndarray, start: np.ndarray, window: int, order: int) -> np.ndarray:
    """The causal least-squares polynomial value at each row (see smooth_rates), for t, y [N] sorted by track."""
    out = np.full(len(y), np.nan)
    for lo in range(0, len(y), SAVGOL_CHUNK):
        rows = np.arange(lo, min(lo + SAVGOL_CHUNK, len(y)))
        out[rows] = _savgol_rows(t, y, start, window, order, rows)
    return out


def _savgol_rows(t: np.ndarray, y: np.ndarray, start: np.ndarray, window: int, order: int,
                 rows: np.ndarray) -> np.ndarray:
    """The fits of `rows` [R]: row k's window is the index matrix idx[k] = k - window + 1 .. k, masked to its track
    and to non-NaN values; times relative to t_k and scaled by the window's span keep the normal equations well
    conditioned (a singular window falls back to pinv rather than raise). Rows are solved in batches by their
    degree min(order, n - 1); the fit's value at t_k is the constant coefficient."""
    idx = rows[:, None] + np.arange(-window + 1, 1)[None, :]                    # [R, window]
    inside = idx >= start[rows, None]
    idx = np.where(inside, idx, rows[:, None])
    w = (inside & ~np.isnan(y[idx])).astype(float)                              # [R, window] weights 0 / 1
    tau = t[idx] - t[rows, None]
    scale = np.maximum(np.max(np.abs(tau) * w, axis=1, keepdims=True), 1e-12)
    tau = tau / scale
    yy = np.where(w > 0, y[idx], 0.0)
    degree = np.minimum(order, w.sum(axis=1).astype(int) - 1)
    out = np.full(len(rows), np.nan)
    for d in range(order + 1):
        sel = np.flatnonzero(degree == d)
        if not sel.size:
            continue
        A = tau[sel, :, None] ** np.arange(d + 1)                                # [S, window, d + 1]
        Aw = A * w[sel, :, None]
        normal, rhs = np.einsum("swi,swj->sij", Aw, A), np.einsum("swi,sw->si", Aw, yy[sel])[..., None]
        try:
            coef = np.linalg.solve(normal, rhs)
        except np.linalg.LinAlgError:  # a (numerically) singular window: the least-norm fit instead of an error
            coef = np.linalg.pinv(normal) @ rhs
        out[sel] = coef[:, 0, 0]
    return out
