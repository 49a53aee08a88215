"""The five metrics of an object pair from their point clouds (paper Eqs. 6-8).

m1 = min over p1 in M1, p2 in M2 of |p1 - p2| (exact: pruned by an upper bound - only points closer to the
other cloud's bounding box than a known pair distance can hold the minimum - then all pairs or a KD-tree); m2 = |c1 - c2| between the
clouds' centroids; m3..m5 = their rates (core convention, `calculi.centre_rates`): backward differences over a
causal window of N frames (N = 1, the paper's, by default), or a causal Savitzky-Golay derivative: each centre's
velocity v is the slope at the newest frame of a least-squares polynomial through the last N frames (real frame
times), and with u = (c2 - c1) / |c2 - c1|: m3 = (v2 - v1) . u, m4 = v2 . u (c1 held), m5 = -v1 . u (c2 held).
Both use past frames only, so online use stays online. An object without points gives NaN for its pairs.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from qsr_kinematics.calculi import centre_rates
from qsr_kinematics.errors import QSRKError

RATE_METHODS = ("difference", "savgol")


class RateOptions(NamedTuple):
    """How m3..m5 are taken from the centroid tracks (default: consecutive-frame differences, the paper's).

    method: "difference" | "savgol"; window: frames (difference: k vs k - window; savgol: the last
    `window` frames, window > order); order: the Savitzky-Golay polynomial degree."""

    method: str = "difference"
    window: int = 1
    order: int = 2


def check_rate_options(opt: RateOptions) -> RateOptions:
    if opt.method not in RATE_METHODS:
        raise QSRKError(f"rate method: expected one of {list(RATE_METHODS)}, got {opt.method!r}")
    if isinstance(opt.window, bool) or not isinstance(opt.window, int) or opt.window < 1:
        raise QSRKError(f"rate window: expected an integer >= 1, got {opt.window!r}")
    if opt.method == "savgol" and not (isinstance(opt.order, int) and 1 <= opt.order < opt.window):
        raise QSRKError(f"savgol order: expected an integer in [1, window - 1] = [1, {opt.window - 1}], "
                        f"got {opt.order!r}")
    return opt


BRUTE_FORCE_PAIRS = 200_000  # below this many candidate point pairs, all pairs beat building a KD-tree


def _box_sq_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Squared distance of each point [N, 3] to the box [lo, hi] (0 inside) [N]."""
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.einsum("ij,ij->i", gap, gap)


class CloudIndex:
    """One frame's clouds with cached bounding boxes and centroids, so that every pair reuses them."""

    def __init__(self, clouds: dict[str, np.ndarray]):
        self.clouds = clouds
        self._boxes: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._boxes:
            p = self.clouds[name]
            self._boxes[name] = (p.min(axis=0), p.max(axis=0))
        return self._boxes[name]

    def centroid(self, name: str) -> np.ndarray:
        p = self.clouds.get(name)
        return p.mean(axis=0) if p is not None and len(p) else np.full(3, np.nan)

    def min_distance(self, a: str, b: str) -> float:
        """m1 between clouds a and b, exact (NaN when either is empty).

        A real pair distance u bounds the minimum; only points of a within u of b's box, and points of b within
        u of the box of those, can hold it; the few candidates left are compared all-pairs, or through a KD-tree
        when there are many."""
        pa, pb = self.clouds.get(a), self.clouds.get(b)
        if pa is None or pb is None or len(pa) == 0 or len(pb) == 0:
            return float("nan")
        to_b = _box_sq_distance(pa, *self.box(b))
        seed = pa[int(np.argmin(to_b))]
        d_seed = pb - seed
        upper = float(np.einsum("ij,ij->i", d_seed, d_seed).min())     # squared; a real pair distance
        cand_a = pa[to_b <= upper]
        cand_b = pb[_box_sq_distance(pb, cand_a.min(axis=0), cand_a.max(axis=0)) <= upper]
        if len(cand_a) * len(cand_b) <= BRUTE_FORCE_PAIRS:
            diff = cand_a[:, None, :] - cand_b[None, :, :]
            best = float(np.einsum("ijk,ijk->ij", diff, diff).min())
        else:
            small, large = sorted((cand_a, cand_b), key=len)
            d, _ = cKDTree(large, balanced_tree=False, compact_nodes=False).query(
                small, k=1, distance_upper_bound=np.sqrt(upper) * (1 + 1e-9) + 1e-12)
            best = float(d.min()) ** 2
        return float(np.sqrt(min(upper, best)))


def brute_min_distance(pa: np.ndarray, pb: np.ndarray) -> float:
    """m1 by all pairs of points (the test reference; O(N M) memory)."""
    if len(pa) == 0 or len(pb) == 0:
        return float("nan")
    return float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min())


def savgol_velocity(t: np.ndarray, c: np.ndarray, window: int, order: int) -> np.ndarray:
    """Causal Savitzky-Golay velocity [T, dim] of positions c [T, dim] at times t [T].

    Row k is the derivative at t[k] of the least-squares polynomial of degree `order` through frames
    k - window + 1 .. k; NaN for the first window - 1 frames or when a frame in the window is NaN."""
    T, dim = c.shape
    out = np.full((T, dim), np.nan)
    if T < window:
        return out
    idx = np.arange(window - 1, T)[:, None] + np.arange(-window + 1, 1)[None, :]   # [T', window]
    tau = t[idx] - t[idx[:, -1:]]                                                     # times relative to k
    scale = np.maximum(np.abs(tau[:, :1]), 1e-12)                                     # conditioning
    A = (tau / scale)[..., None] ** np.arange(order + 1)                              # [T', window, order+1]
    y = c[idx]                                                                        # [T', window, dim]
    ok = np.all(np.isfinite(y), axis=(1, 2))
    coef = np.full((len(idx), order + 1, dim), np.nan)
    if ok.any():
        pinv = np.linalg.pinv(A[ok])                                                  # [n, order+1, window]
        coef[ok] = pinv @ y[ok]
    out[window - 1:] = coef[:, 1, :] / scale                                          # d/dtau at tau = 0
    return out


def pair_rates(t: np.ndarray, c1: np.ndarray, c2: np.ndarray, options: RateOptions | None = None,
               velocities: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """m2..m5 [T, 4] of one pair from centroid tracks c1, c2 [T, 3] (NaN rows = unseen); see the module doc.

    velocities: precomputed savgol velocities of c1 and c2 (so each object's is computed once)."""
    options = options or RateOptions()
    if options.method == "difference":
        return centre_rates(t, c1, c2, window=options.window)
    v1, v2 = velocities if velocities is not None else (
        savgol_velocity(t, c1, options.window, options.order), savgol_velocity(t, c2, options.window, options.order))
    diff = c2 - c1
    m2 = np.linalg.norm(diff, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = diff / m2[:, None]
    m4 = (v2 * u).sum(1)
    m5 = -(v1 * u).sum(1)
    return np.stack([m2, m4 + m5, m4, m5], axis=1)
