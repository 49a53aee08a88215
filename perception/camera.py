"""Pinhole RGB-D camera: intrinsics, depth scale, extrinsics, and back-projection of a mask (paper Eq. 5).

A pixel (u, v) with depth d (metres along the optical axis) is the camera-frame point
x = (u - cx) d / fx, y = (v - cy) d / fy, z = d; the world point is R x + t with camera_to_world = [R t; 0 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qsr_kinematics.errors import QSRKError


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics (pixels), depth_scale (depth-image units per metre) and camera_to_world [4, 4]."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None
    depth_scale: float = 1000.0
    camera_to_world: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)

    def back_project(self, mask: np.ndarray, depth_m: np.ndarray, world: bool = True) -> np.ndarray:
        """Points [N, 3] (float64) of the mask's pixels with a valid depth (> 0, finite), Eq. (5).

        mask: bool [H, W]; depth_m: [H, W] metres. world=False keeps camera coordinates."""
        v, u = np.nonzero(mask & (depth_m > 0) & np.isfinite(depth_m))
        d = depth_m[v, u].astype(np.float64)
        pts = np.empty((d.size, 3))
        pts[:, 0] = (u - self.cx) * d / self.fx
        pts[:, 1] = (v - self.cy) * d / self.fy
        pts[:, 2] = d
        return self.to_world(pts) if world else pts

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points [N, 3] -> world frame."""
        T = self.camera_to_world
        return points_cam @ T[:3, :3].T + T[:3, 3]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points [N, 3] -> pixels [N, 2] (u, v); NaN behind the camera."""
        T = np.linalg.inv(self.camera_to_world)
        pc = points_world @ T[:3, :3].T + T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.cx + self.fx * pc[:, 0] / pc[:, 2], self.cy + self.fy * pc[:, 1] / pc[:, 2]], 1)
        uv[pc[:, 2] <= 0] = np.nan
        return uv


def camera_from_dict(data: dict, source: str = "camera.json") -> CameraModel:
    """From camera.json: fx, fy, cx, cy (or K [3, 3]), optional width, height, depth_scale, camera_to_world
    (or world_to_camera) [4, 4]. Errors name the file and the field."""
    if not isinstance(data, dict):
        raise QSRKError(f"{source}: expected a JSON object, got {type(data).__name__}")
    vals = {}
    K = data.get("K")
    for i, key in enumerate(("fx", "fy", "cx", "cy")):
        v = data.get(key)
        if v is None and K is not None:
            try:
                v = np.asarray(K, dtype=float)[[(0, 0), (1, 1), (0, 2), (1, 2)][i]]
            except (ValueError, IndexError, TypeError):
                raise QSRKError(f"{source}: K: expected a 3 x 3 matrix, got {K!r}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v):
            raise QSRKError(f"{source}: {key}: expected a number (or K), got {v!r}")
        vals[key] = float(v)
    for key in ("fx", "fy"):
        if vals[key] <= 0:
            raise QSRKError(f"{source}: {key}: expected > 0, got {vals[key]}")
    scale = data.get("depth_scale", 1000.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise QSRKError(f"{source}: depth_scale: expected a number > 0 (depth units per metre), got {scale!r}")
    if "camera_to_world" in data:
        T, key = data["camera_to_world"], "camera_to_world"
    elif "world_to_camera" in data:
        T, key = data["world_to_camera"], "world_to_camera"
    else:
        T, key = np.eye(4), None
    T = _rigid_transform(T, f"{source}: {key}")
    if key == "world_to_camera":
        T = np.linalg.inv(T)
    size = {}
    for k in ("width", "height"):
        if k in data:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or v < 1:
                raise QSRKError(f"{source}: {k}: expected a whole number of pixels >= 1, got {v!r}")
            size[k] = int(v)
    return CameraModel(**vals, **size, depth_scale=float(scale), camera_to_world=T)


RIGID_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1| allowed: JSON round-off, not a scale or a shear


def _rigid_transform(value, where: str) -> np.ndarray:
    """value as a 4 x 4 rigid transform [R t; 0 0 0 1] (float64), or QSRKError saying which property fails."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise QSRKError(f"{where}: expected a 4 x 4 matrix of numbers, got {value!r:.80}") from None
    if T.shape != (4, 4):
        raise QSRKError(f"{where}: expected a 4 x 4 matrix, got shape {list(T.shape)}")
    if not np.all(np.isfinite(T)):
        raise QSRKError(f"{where}: expected finite numbers, got {T[~np.isfinite(T)][0]}")
    if np.max(np.abs(T[3] - [0, 0, 0, 1])) > RIGID_TOLERANCE:
        raise QSRKError(f"{where}: expected the last row [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    det = float(np.linalg.det(R))
    off = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if abs(det - 1) > RIGID_TOLERANCE or off > RIGID_TOLERANCE:
        raise QSRKError(f"{where}: expected a rigid transform (a rotation: R^T R = I, det R = 1), got det R = "
                        f"{det:.6g} and |R^T R - I| up to {off:.3g} (a scale, shear or reflection)")
    return T


def stitch(clouds: list[np.ndarray]) -> np.ndarray:
    """One object's world-frame clouds from several calibrated cameras -> one cloud [N, 3]."""
    clouds = [c for c in clouds if len(c)]
    return np.concatenate(clouds, axis=0) if clouds else np.zeros((0, 3))
