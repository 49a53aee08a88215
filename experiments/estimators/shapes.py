"""Surface samples of SimKitchen's object shapes (scene.Part primitives), for fitting them to point clouds.

A part lies in its object's frame (scene.py: origin at the bottom centre, z up), centred at (dx, dy), z in
[z0, z1]. Its surface is sampled on a regular grid of about `spacing` metres (deterministic):
  box (hx, hy):            the six faces of [dx -+ hx] x [dy -+ hy] x [z0, z1];
  cyl (r,):                the side (rings of ceil(2 pi r / spacing) points) and the two end disks (rings);
  ball (r,):               a Fibonacci sphere of about 4 pi r^2 / spacing^2 points, centred at z = (z0 + z1) / 2;
  cup (r_out, r_in, fl):   outer side, inner side above the floor, the rim annulus at z1, the inner floor
                           disk at z0 + fl and the bottom disk: the rendered cup, cavity included.
Samples are [N, 3] float64 in the object frame.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from experiments.simkitchen.scene import Part
from qsr_kinematics.errors import QSRKError


def _steps(length: float, spacing: float) -> np.ndarray:
    """Grid coordinates in [0, length]: ceil(length / spacing) + 1 evenly spaced values (both ends included)."""
    return np.linspace(0.0, length, max(int(np.ceil(length / spacing)), 1) + 1)


def rectangle_grid(u0, u1, v0, v1, spacing: float) -> np.ndarray:
    """Points [N, 2] of a grid over [u0, u1] x [v0, v1], about `spacing` apart."""
    u = u0 + _steps(u1 - u0, spacing)
    v = v0 + _steps(v1 - v0, spacing)
    return np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)


def disk_grid(r: float, spacing: float) -> np.ndarray:
    """Points [N, 2] of a disk of radius r: the centre and rings every `spacing`, ring i of ceil(2 pi r_i /
    spacing) points."""
    out = [np.zeros((1, 2))]
    for ri in _steps(r, spacing)[1:]:
        a = np.linspace(0, 2 * np.pi, max(int(np.ceil(2 * np.pi * ri / spacing)), 3), endpoint=False)
        out.append(np.stack([ri * np.cos(a), ri * np.sin(a)], axis=1))
    return np.concatenate(out)


def annulus_grid(r_in: float, r_out: float, spacing: float) -> np.ndarray:
    """Points [N, 2] of the ring r_in <= |p| <= r_out (rings every `spacing`)."""
    out = []
    for ri in r_in + _steps(r_out - r_in, spacing):
        a = np.linspace(0, 2 * np.pi, max(int(np.ceil(2 * np.pi * ri / spacing)), 3), endpoint=False)
        out.append(np.stack([ri * np.cos(a), ri * np.sin(a)], axis=1))
    return np.concatenate(out)


def side_grid(r: float, z0: float, z1: float, spacing: float) -> np.ndarray:
    """Points [N, 3] of the side of the vertical cylinder of radius r about the z axis, z in [z0, z1]."""
    a = np.linspace(0, 2 * np.pi, max(int(np.ceil(2 * np.pi * r / spacing)), 3), endpoint=False)
    z = z0 + _steps(z1 - z0, spacing)
    aa, zz = np.meshgrid(a, z, indexing="ij")
    return np.stack([r * np.cos(aa), r * np.sin(aa), zz], axis=-1).reshape(-1, 3)


def _at(xy: np.ndarray, z: float) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), z)])


def fibonacci_sphere(r: float, spacing: float) -> np.ndarray:
    """Points [N, 3] nearly evenly spread on the sphere of radius r at the origin, N = ceil(4 pi r^2 / s^2)."""
    n = max(int(np.ceil(4 * np.pi * r * r / spacing**2)), 8)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    a = np.pi * (1 + 5**0.5) * k
    s = np.sqrt(1 - z * z)
    return r * np.stack([s * np.cos(a), s * np.sin(a), z], axis=1)


def part_surface(part: Part, spacing: float = 0.01) -> np.ndarray:
    """Surface samples [N, 3] of one part in its object's frame (module docstring)."""
    if not spacing > 0:
        raise QSRKError(f"spacing: expected a length > 0 (metres), got {spacing!r}")
    z0, z1 = float(part.z0), float(part.z1)
    if part.kind == "box":
        hx, hy = part.dims
        faces = [_at(rectangle_grid(-hx, hx, -hy, hy, spacing), z) for z in (z0, z1)]
        for x in (-hx, hx):
            yz = rectangle_grid(-hy, hy, z0, z1, spacing)
            faces.append(np.column_stack([np.full(len(yz), x), yz]))
        for y in (-hy, hy):
            xz = rectangle_grid(-hx, hx, z0, z1, spacing)
            faces.append(np.column_stack([xz[:, 0], np.full(len(xz), y), xz[:, 1]]))
        local = np.concatenate(faces)
    elif part.kind == "cyl":
        (r,) = part.dims
        local = np.concatenate([side_grid(r, z0, z1, spacing), _at(disk_grid(r, spacing), z0),
                                _at(disk_grid(r, spacing), z1)])
    elif part.kind == "ball":
        (r,) = part.dims
        local = fibonacci_sphere(r, spacing) + [0.0, 0.0, 0.5 * (z0 + z1)]
    elif part.kind == "cup":
        r_out, r_in, floor = part.dims
        local = np.concatenate([side_grid(r_out, z0, z1, spacing), side_grid(r_in, z0 + floor, z1, spacing),
                                _at(annulus_grid(r_in, r_out, spacing), z1),
                                _at(disk_grid(r_in, spacing), z0 + floor), _at(disk_grid(r_out, spacing), z0)])
    else:
        raise QSRKError(f"part.kind: expected box, cyl, ball or cup, got {part.kind!r}")
    return local + [part.dx, part.dy, 0.0]


def shape_surface(parts: Iterable[Part], spacing: float = 0.01) -> np.ndarray:
    """Surface samples [N, 3] of a shape (its parts' samples together; inner faces where parts meet are kept,
    harmless for nearest-point matching)."""
    parts = list(parts)
    if not parts:
        raise QSRKError("parts: expected at least one part, got none")
    return np.concatenate([part_surface(p, spacing) for p in parts])
