"""Smooth motions as functions of continuous time, so that any frame rate samples the same trajectories.

A Channel is a piecewise function of time: an initial value and segments (t0, t1, f) in time order; f maps
times [N] in [t0, t1] to values [N, D]. Before a segment starts the earlier value holds, after it ends f(t1)
holds. Segments use the minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and
acceleration at both ends), so every motion starts and stops smoothly and pauses give exactly zero rates.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def min_jerk(tau) -> np.ndarray:
    """s(tau) [N] = 10 tau^3 - 15 tau^4 + 6 tau^5 for tau clipped to [0, 1]."""
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


class Channel:
    """A vector-valued function of time built from segments (see module docstring)."""

    def __init__(self, initial):
        self.initial = np.atleast_1d(np.asarray(initial, dtype=float))
        self.segments: list[list] = []  # [t0, t1, f]; t1 may be changed later (an open-ended attachment)

    def add(self, t0: float, t1: float, f: Callable[[np.ndarray], np.ndarray]) -> list:
        seg = [float(t0), float(t1), f]
        self.segments.append(seg)
        return seg

    def __call__(self, t) -> np.ndarray:
        """Values [N, D] at times t [N]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.broadcast_to(self.initial, (len(t), len(self.initial))).copy()
        for t0, t1, f in self.segments:
            m = t >= t0
            if m.any():
                out[m] = np.asarray(f(np.minimum(t[m], t1)), dtype=float).reshape(int(m.sum()), -1)
        return out

    def at(self, t: float) -> np.ndarray:
        """The value [D] at one time."""
        return self(np.array([t]))[0]

    def move(self, t0: float, t1: float, target) -> list:
        """Minimum-jerk move from the value at t0 to target over [t0, t1]."""
        p0, p1 = self.at(t0), np.asarray(target, dtype=float)
        return self.add(t0, t1, lambda t: p0 + min_jerk((t - t0) / (t1 - t0))[:, None] * (p1 - p0))

    def path(self, t0: float, t1: float, waypoints) -> list:
        """Minimum-jerk progress along a polyline [K, D] starting at the value at t0 (arc-length profile)."""
        pts = np.vstack([self.at(t0)[None, : np.shape(waypoints)[1]], np.asarray(waypoints, dtype=float)])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        total = max(cum[-1], 1e-12)

        def f(t):
            s = min_jerk((t - t0) / (t1 - t0)) * total
            return np.stack([np.interp(s, cum, pts[:, k]) for k in range(pts.shape[1])], axis=-1)

        return self.add(t0, t1, f)


def wrap_angle(a) -> np.ndarray:
    """Angle(s) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)
