"""Rigid registration of a shape model to a partial point cloud: trimmed point-to-point ICP.

A pose is a 4 x 4 matrix T = [R t; 0 1] taking model-frame points to the world: p_w = R p_m + t.
Each iteration maps the cloud into the model frame with the current pose, takes for every cloud point its
nearest model surface point (a `nearest` callable, e.g. a cKDTree over surface samples), drops the pairs
farther than the `trim` quantile of the distances, and solves the least-squares rigid fit of the kept model
points onto their cloud points in closed form (`rigid_fit`).

Why cloud -> model and not model -> cloud: a depth camera sees only the near side of an object, so every cloud
point has a true counterpart on the model surface, while the model's hidden side has none; matching model
points to the cloud would pull the hidden side onto the visible one and the model towards the camera. The
trimmed criterion (the closest `trim` share of the pairs) also discards mask bleed and depth outliers.
upright=True restricts R to a rotation about the world z axis (the pose of SimKitchen's objects: x, y, z,
yaw); upright=False fits the full 6-D pose (Kabsch).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from qsr_kinematics.errors import QSRKError

Nearest = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # model-frame points [N, 3] -> closest, dist


class Fit(NamedTuple):
    """An ICP result: pose [4, 4] and the trimmed RMS distance (metres) of the cloud to the placed model."""

    pose: np.ndarray
    rms: float


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """T [4, 4] of the upright pose: rotation yaw about z, then translation (x, y, z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = x, y, z
    return T


def upright_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, z, yaw) [4] of a pose: its translation and the heading of its rotated x axis."""
    return np.array([T[0, 3], T[1, 3], T[2, 3], np.arctan2(T[1, 0], T[0, 0])])


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T applied to points [N, 3]: R p + t."""
    return points @ T[:3, :3].T + T[:3, 3]


def inverse_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T^-1 applied to points [N, 3]: R^T (p - t)."""
    return (points - T[:3, 3]) @ T[:3, :3]


def rigid_fit(src: np.ndarray, dst: np.ndarray, upright: bool = False) -> np.ndarray:
    """The pose T [4, 4] minimising sum_i |R src_i + t - dst_i|^2 for matched points src, dst [N, 3].

    With centred points a = src - mean(src), b = dst - mean(dst): full (Kabsch) R = V diag(1, 1, det) U^T from
    the SVD U S V^T of H = a^T b; upright, R = Rz(theta) with theta = atan2(sum(a_x b_y - a_y b_x),
    sum(a_x b_x + a_y b_y)) (z does not depend on theta). Then t = mean(dst) - R mean(src)."""
    src, dst = np.asarray(src, dtype=float), np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) == 0:
        raise QSRKError(f"src, dst: expected matched points [N, 3] (N >= 1), got {list(src.shape)} and "
                        f"{list(dst.shape)}")
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    T = np.eye(4)
    if upright:
        cross = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
        theta = np.arctan2(cross, (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]).sum())
        T[:3, :3] = pose_matrix(0, 0, 0, theta)[:3, :3]
    else:
        U, _, Vt = np.linalg.svd(a.T @ b)
        d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0   # a reflection is not a pose
        T[:3, :3] = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T[:3, 3] = md - T[:3, :3] @ ms
    return T


def trimmed(dist: np.ndarray, trim: float) -> np.ndarray:
    """Mask [N] of the ceil(trim N) smallest distances [N] (ties at the cut all kept)."""
    k = max(int(np.ceil(trim * len(dist))), 1)
    return dist <= np.partition(dist, k - 1)[k - 1]


def trimmed_rms(dist: np.ndarray, trim: float) -> float:
    """RMS of the closest `trim` share of the distances [N]."""
    return float(np.sqrt(np.mean(dist[trimmed(dist, trim)] ** 2)))


def icp(nearest: Nearest, cloud: np.ndarray, init: np.ndarray, iterations: int = 10, trim: float = 0.8,
        upright: bool = True, tolerance: float = 1e-5) -> Fit:
    """Trimmed point-to-point ICP of a model (given by `nearest`) to cloud [N, 3] (world) from pose init [4, 4]
    (module docstring); stops after `iterations` or when the pose moves less than `tolerance` (metres, and
    radians times 1 m)."""
    cloud = np.asarray(cloud, dtype=float)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise QSRKError(f"cloud: expected points [N, 3] with N >= 1, got shape {list(cloud.shape)}")
    if not 0 < trim <= 1:
        raise QSRKError(f"trim: expected a share in (0, 1], got {trim!r}")
    T = np.array(init, dtype=float)
    for _ in range(int(iterations)):
        closest, dist = nearest(inverse_transform(T, cloud))
        keep = trimmed(dist, trim)
        new = rigid_fit(closest[keep], cloud[keep], upright)
        step = np.abs(new - T)[:3].max()
        T = new
        if step < tolerance:
            break
    _, dist = nearest(inverse_transform(T, cloud))
    return Fit(T, trimmed_rms(dist, trim))


def tree_nearest(points: np.ndarray) -> Nearest:
    """`nearest` for a rigid model given by surface samples points [M, 3]: a cKDTree over them."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=float)
    tree = cKDTree(points)

    def nearest(query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist, idx = tree.query(query, k=1)
        return points[idx], dist

    return nearest
