"""Exact distances, containment and centroids of the scene's solids, vectorised over frames.

Every solid is a union of convex pieces of two kinds (all fields are arrays that broadcast, usually [T]):
  Prism: a vertical prism, section x [z0, z1]; the section is a rectangle (centre cx, cy, half extents hx, hy,
         rotated by yaw about z) Minkowski-summed with a disk of radius rad: a box has rad = 0, a vertical
         cylinder has hx = hy = 0 and rad = r.
  Ball:  centre (x, y, z), radius r.
Because a prism is a product (section x interval), the distance of two prisms is exact in closed form:
  d(A, B) = sqrt(d2(section_A, section_B)^2 + gap(z-intervals)^2),
and the distance of a ball to a prism is d(centre, prism) - r. Distances are 0 when the solids touch or overlap.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

EPS = 1e-9


class Prism(NamedTuple):
    cx: np.ndarray
    cy: np.ndarray
    hx: np.ndarray
    hy: np.ndarray
    yaw: np.ndarray
    rad: np.ndarray
    z0: np.ndarray
    z1: np.ndarray


class Ball(NamedTuple):
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    r: np.ndarray


def _f(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def rect_local(px, py, p: Prism):
    """Points [...] in the section's rotated frame: (u, v) = R(-yaw) (p - c)."""
    c, s = np.cos(_f(p.yaw)), np.sin(_f(p.yaw))
    dx, dy = _f(px) - p.cx, _f(py) - p.cy
    return c * dx + s * dy, -s * dx + c * dy


def core_sdist(px, py, p: Prism) -> np.ndarray:
    """Signed distance [...] from 2-D points to the section's rectangle core (negative inside).

    q = |local| - h;  sd = |max(q, 0)| + min(max(q_u, q_v), 0).
    """
    u, v = rect_local(px, py, p)
    qu, qv = np.abs(u) - p.hx, np.abs(v) - p.hy
    return np.hypot(np.maximum(qu, 0.0), np.maximum(qv, 0.0)) + np.minimum(np.maximum(qu, qv), 0.0)


def section_sdist(px, py, p: Prism) -> np.ndarray:
    """Signed distance [...] from 2-D points to the rounded section: core distance minus rad."""
    return core_sdist(px, py, p) - p.rad


def rect_vertices(p: Prism) -> tuple[np.ndarray, np.ndarray]:
    """The 4 core vertices: x, y of shape [..., 4]."""
    c, s = np.cos(_f(p.yaw))[..., None], np.sin(_f(p.yaw))[..., None]
    su = np.array([1.0, -1.0, -1.0, 1.0])
    sv = np.array([1.0, 1.0, -1.0, -1.0])
    u = _f(p.hx)[..., None] * su
    v = _f(p.hy)[..., None] * sv
    return _f(p.cx)[..., None] + c * u - s * v, _f(p.cy)[..., None] + s * u + c * v


def _cores_overlap(a: Prism, b: Prism) -> np.ndarray:
    """Separating-axis test of the two rectangle cores (touching counts as overlap) [...] bool."""
    ax, ay = rect_vertices(a)
    bx, by = rect_vertices(b)
    overlap = np.ones(np.broadcast(ax[..., 0], bx[..., 0]).shape, dtype=bool)
    for yaw in (a.yaw, a.yaw + np.pi / 2, b.yaw, b.yaw + np.pi / 2):
        nx, ny = np.cos(_f(yaw))[..., None], np.sin(_f(yaw))[..., None]
        pa, pb = ax * nx + ay * ny, bx * nx + by * ny
        sep = (pa.max(-1) < pb.min(-1) - EPS) | (pb.max(-1) < pa.min(-1) - EPS)
        overlap &= ~sep
    return overlap


def section_distance(a: Prism, b: Prism) -> np.ndarray:
    """2-D distance [...] of two rounded sections: max(0, d(core_a, core_b) - rad_a - rad_b).

    For disjoint convex polygons the closest pair has a vertex of one of them, so
    d(core_a, core_b) = min over the 8 vertex-to-rectangle distances (0 when the cores overlap).
    """
    ax, ay = rect_vertices(a)
    bx, by = rect_vertices(b)
    d_ab = core_sdist(ax, ay, _expand(b)).min(-1)
    d_ba = core_sdist(bx, by, _expand(a)).min(-1)
    core = np.where(_cores_overlap(a, b), 0.0, np.maximum(np.minimum(d_ab, d_ba), 0.0))
    return np.maximum(core - a.rad - b.rad, 0.0)


def _expand(p: Prism) -> Prism:
    return Prism(*(_f(x)[..., None] for x in p))


def interval_gap(a0, a1, b0, b1) -> np.ndarray:
    """Gap [...] between intervals [a0, a1] and [b0, b1]: max(0, b0 - a1, a0 - b1)."""
    return np.maximum(np.maximum(_f(b0) - a1, _f(a0) - b1), 0.0)


def prism_distance(a: Prism, b: Prism) -> np.ndarray:
    """Exact distance [...] of two vertical prisms: hypot(section distance, z gap)."""
    return np.hypot(section_distance(a, b), interval_gap(a.z0, a.z1, b.z0, b.z1))


def ball_prism_distance(a: Ball, b: Prism) -> np.ndarray:
    """Exact distance [...] of a ball and a prism: max(0, d(centre, prism) - r)."""
    dxy = np.maximum(section_sdist(a.x, a.y, b), 0.0)
    dz = np.maximum(np.maximum(b.z0 - _f(a.z), _f(a.z) - b.z1), 0.0)
    return np.maximum(np.hypot(dxy, dz) - a.r, 0.0)


def ball_distance(a: Ball, b: Ball) -> np.ndarray:
    """Exact distance [...] of two balls: max(0, |c_a - c_b| - r_a - r_b)."""
    d = np.sqrt((_f(a.x) - b.x) ** 2 + (_f(a.y) - b.y) ** 2 + (_f(a.z) - b.z) ** 2)
    return np.maximum(d - a.r - b.r, 0.0)


def piece_distance(a, b) -> np.ndarray:
    """Distance [...] of two pieces of any kind."""
    if isinstance(a, Ball) and isinstance(b, Ball):
        return ball_distance(a, b)
    if isinstance(a, Ball):
        return ball_prism_distance(a, b)
    if isinstance(b, Ball):
        return ball_prism_distance(b, a)
    return prism_distance(a, b)


def solid_distance(a: tuple, b: tuple) -> np.ndarray:
    """Surface distance [...] of two solids (unions of pieces): min over piece pairs; 0 when touching."""
    ds = [np.asarray(piece_distance(p, q)) for p in a for q in b]
    return np.min(np.stack(np.broadcast_arrays(*ds)), axis=0)


def piece_inside(a, b) -> np.ndarray:
    """Whether piece a lies inside piece b [...] bool (boundary contact allowed, to EPS).

    Prism in prism: z-interval inside and every core vertex v of a has sd_b(v) + rad_a <= 0 (the support of a
    disk of radius rad_a adds rad_a to a convex signed distance). Ball in prism: the disk (centre, r) inside the
    section and [z - r, z + r] inside [z0, z1]. Ball in ball: |c_a - c_b| + r_a <= r_b. Prism in ball: the
    farthest point, (max_v |v - c| + rad)^2 + max_z (z - c_z)^2 <= r_b^2.
    """
    if isinstance(b, Prism):
        if isinstance(a, Ball):
            flat = section_sdist(a.x, a.y, b) + a.r <= EPS
            return flat & (_f(a.z) - a.r >= b.z0 - EPS) & (_f(a.z) + a.r <= b.z1 + EPS)
        vx, vy = rect_vertices(a)
        flat = (section_sdist(vx, vy, _expand(b)).max(-1) + a.rad) <= EPS
        return flat & (_f(a.z0) >= b.z0 - EPS) & (_f(a.z1) <= b.z1 + EPS)
    if isinstance(a, Ball):
        d = np.sqrt((_f(a.x) - b.x) ** 2 + (_f(a.y) - b.y) ** 2 + (_f(a.z) - b.z) ** 2)
        return d + a.r <= _f(b.r) + EPS
    vx, vy = rect_vertices(a)
    far_xy = np.hypot(vx - _f(b.x)[..., None], vy - _f(b.y)[..., None]).max(-1) + a.rad
    far_z = np.maximum(np.abs(_f(a.z0) - b.z), np.abs(_f(a.z1) - b.z))
    return far_xy**2 + far_z**2 <= _f(b.r) ** 2 + EPS


def solid_inside(a: tuple, b: tuple) -> np.ndarray:
    """Whether solid a lies inside solid b [...]: every piece of a inside some piece of b.

    Exact when no piece of a straddles two pieces of b (true in this scene: containers are one box each).
    """
    out = None
    for p in a:
        any_b = np.logical_or.reduce([np.asarray(piece_inside(p, q)) for q in b])
        out = any_b if out is None else out & any_b
    return out


def piece_volume(p) -> np.ndarray:
    """Volume [...]: ball 4/3 pi r^3; prism (4 hx hy + 4 (hx + hy) rad + pi rad^2) (z1 - z0)."""
    if isinstance(p, Ball):
        return 4.0 / 3.0 * np.pi * _f(p.r) ** 3
    area = 4 * _f(p.hx) * p.hy + 4 * (_f(p.hx) + p.hy) * p.rad + np.pi * _f(p.rad) ** 2
    return area * (_f(p.z1) - p.z0)


def piece_centroid(p) -> np.ndarray:
    """Centroid [..., 3] of a piece (both kinds are centrally symmetric in xy)."""
    if isinstance(p, Ball):
        return np.stack(np.broadcast_arrays(_f(p.x), _f(p.y), _f(p.z)), axis=-1)
    return np.stack(np.broadcast_arrays(_f(p.cx), _f(p.cy), 0.5 * (_f(p.z0) + p.z1)), axis=-1)


def solid_centroid(a: tuple) -> np.ndarray:
    """Volume centroid [..., 3] of a union of non-overlapping pieces: sum V_i c_i / sum V_i."""
    vols = [piece_volume(p) for p in a]
    shape = np.broadcast_shapes(*(np.shape(piece_centroid(p))[:-1] for p in a), *(np.shape(v) for v in vols))
    num = sum(np.broadcast_to(v, shape)[..., None] * np.broadcast_to(piece_centroid(p), (*shape, 3))
              for v, p in zip(vols, a, strict=True))
    den = sum(np.broadcast_to(v, shape) for v in vols)
    return num / den[..., None]
