"""3-D point-cloud masks: a 2-D instance mask plus depth -> the object's points (paper Section IV-A).

Cleaning, in order: erode the mask (mixed pixels at its border belong to two surfaces), keep valid depths in
[min_depth, max_depth], back-project (Eq. 5), drop statistical outliers, optionally voxel-downsample.
Statistical outlier removal (as PCL's): a point is an outlier when its mean distance to its k nearest neighbours
exceeds mean + std_ratio * std over the cloud. For a single camera the neighbours are taken on the image grid
("grid": the 3 nearest in 3-D of the 8 neighbouring pixels of the same mask, an organised cloud, much cheaper
than a KD-tree; `neighbours` applies to "knn" only);
"knn" uses a KD-tree over the unorganised cloud (e.g. clouds stitched from several cameras).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

from qsr_kinematics.errors import QSRKError

from .camera import CameraModel

OUTLIER_METHODS = ("grid", "knn", "none")


class CloudOptions(NamedTuple):
    """How a mask becomes a cloud (defaults: erode 1 px, depth 0.1-10 m, grid outliers at 2 std, no voxels).

    erode_px: erosion radius in pixels (skipped when it would leave < keep_fraction of a small mask);
    min_depth / max_depth: metres; outliers: "grid" | "knn" | "none"; neighbours, std_ratio: the outlier test;
    voxel: voxel edge in metres (None = keep every point)."""

    erode_px: int = 1
    keep_fraction: float = 0.5
    min_depth: float = 0.1
    max_depth: float = 10.0
    outliers: str = "grid"
    neighbours: int = 8
    std_ratio: float = 2.0
    voxel: float | None = None


def check_cloud_options(opt: CloudOptions) -> CloudOptions:
    if not isinstance(opt.erode_px, int) or opt.erode_px < 0:
        raise QSRKError(f"erode_px: expected an integer >= 0, got {opt.erode_px!r}")
    if not 0 <= opt.keep_fraction <= 1:
        raise QSRKError(f"keep_fraction: expected a number in [0, 1], got {opt.keep_fraction!r}")
    if not 0 <= opt.min_depth < opt.max_depth:
        raise QSRKError(f"min_depth, max_depth: expected 0 <= min < max, got {opt.min_depth}, {opt.max_depth}")
    if opt.outliers not in OUTLIER_METHODS:
        raise QSRKError(f"outliers: expected one of {list(OUTLIER_METHODS)}, got {opt.outliers!r}")
    if not isinstance(opt.neighbours, int) or opt.neighbours < 1:
        raise QSRKError(f"neighbours: expected an integer >= 1, got {opt.neighbours!r}")
    if not opt.std_ratio > 0:
        raise QSRKError(f"std_ratio: expected a number > 0, got {opt.std_ratio!r}")
    if opt.voxel is not None and not opt.voxel > 0:
        raise QSRKError(f"voxel: expected a size in metres > 0 or None, got {opt.voxel!r}")
    return opt


_KERNELS: dict[int, np.ndarray] = {}


def erode_mask(mask: np.ndarray, radius: int, keep_fraction: float = 0.5) -> np.ndarray:
    """Erode a bool mask [H, W] by `radius` pixels, unless that keeps fewer than keep_fraction of its pixels
    (a hand 8 pixels across would vanish: better a few mixed pixels than no object)."""
    if radius <= 0 or not mask.any():
        return mask
    kernel = _KERNELS.setdefault(radius, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                                    (2 * radius + 1, 2 * radius + 1)))
    eroded = cv2.erode(mask.view(np.uint8), kernel).view(bool)
    return eroded if eroded.sum() >= keep_fraction * mask.sum() else mask


GRID_NEAREST = 3  # image neighbours averaged by the "grid" outlier statistic


def _grid_mean_distance(points_img: np.ndarray, valid: np.ndarray, nearest: int = GRID_NEAREST) -> np.ndarray:
    """Mean distance of each valid pixel's point to its `nearest` closest valid 8-neighbours [H, W] (fewer if
    it has fewer; inf when it has none): the image-grid stand-in for the k nearest neighbours in 3-D, so a
    surface pixel next to a flying pixel keeps a small value while the flying pixel gets a large one.

    points_img: camera-frame points [H, W, 3] (float32); valid: bool [H, W]. Each neighbour pair's distance is
    computed once (4 directions) and used by both pixels; the `nearest` smallest of the 8 are kept by an
    insertion network of elementwise min / max (no per-pixel sort)."""
    H, W = valid.shape
    inf = np.float32(np.inf)
    smallest = [np.full((H, W), inf, np.float32) for _ in range(nearest)]

    def insert(region, values):
        for j in range(nearest):
            cur = smallest[j][region]
            smallest[j][region] = np.minimum(cur, values)
            values = np.maximum(cur, values)

    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, H - dv), slice(max(-du, 0), W - max(du, 0)))      # pixel
        b = (slice(dv, H), slice(max(du, 0), W - max(-du, 0)))          # its neighbour at (+dv, +du)
        diff = points_img[a] - points_img[b]
        d = np.where(valid[a] & valid[b], np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)), inf)
        insert(a, d)
        insert(b, d)
    total = np.zeros((H, W), np.float32)
    count = np.zeros((H, W), np.float32)
    for s_j in smallest:
        finite = np.isfinite(s_j)
        total += np.where(finite, s_j, 0)
        count += finite
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, inf)


def _outlier_threshold(values: np.ndarray, std_ratio: float) -> float:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return np.inf
    return float(finite.mean() + std_ratio * finite.std())


def knn_inliers(points: np.ndarray, neighbours: int = 8, std_ratio: float = 2.0) -> np.ndarray:
    """Statistical outlier removal on an unorganised cloud [N, 3] -> bool [N] (True = keep)."""
    n = len(points)
    if n <= neighbours:
        return np.ones(n, bool)
    dist, _ = cKDTree(points).query(points, k=neighbours + 1)
    mean_d = dist[:, 1:].mean(axis=1)  # column 0 is the point itself
    return mean_d <= _outlier_threshold(mean_d, std_ratio)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel` (the mean of its points) [M, 3]."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]


def _mask_box(mask: np.ndarray) -> tuple[slice, slice] | None:
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    return None if w == 0 else (slice(y, y + h), slice(x, x + w))


def object_cloud(camera: CameraModel, mask: np.ndarray, depth_m: np.ndarray,
                 options: CloudOptions | None = None) -> np.ndarray:
    """The world-frame cloud [N, 3] of one object's mask (bool [H, W]) in a depth image [H, W] (metres).

    Works on the mask's bounding box only, so its cost follows the object's size, not the image's."""
    options = options or CloudOptions()
    mask = erode_mask(mask, options.erode_px, options.keep_fraction)
    box = _mask_box(mask)
    if box is None:
        return np.zeros((0, 3))
    ys, xs = box
    d = depth_m[box]
    m = mask[box] & (d >= options.min_depth) & (d <= options.max_depth) & np.isfinite(d)
    if options.outliers == "grid":
        u = np.arange(xs.start, xs.stop, dtype=np.float32)[None, :]
        v = np.arange(ys.start, ys.stop, dtype=np.float32)[:, None]
        dd = np.where(m, d, 0.0).astype(np.float32)
        pts_img = np.stack([(u - camera.cx) * dd / camera.fx, (v - camera.cy) * dd / camera.fy, dd], axis=-1)
        mean_d = _grid_mean_distance(pts_img, m)
        keep = m & (mean_d <= _outlier_threshold(mean_d[m], options.std_ratio))
        points = camera.to_world(pts_img[keep].astype(np.float64))
    else:
        sub = CameraModel(camera.fx, camera.fy, camera.cx - xs.start, camera.cy - ys.start,
                          camera_to_world=camera.camera_to_world)
        points = sub.back_project(m, d)
        if options.outliers == "knn":
            points = points[knn_inliers(points, options.neighbours, options.std_ratio)]
    if options.voxel is not None:
        points = voxel_downsample(points, options.voxel)
    return points


def frame_clouds(camera: CameraModel, masks: dict[str, np.ndarray], depth_m: np.ndarray,
                 options: CloudOptions | None = None) -> dict[str, np.ndarray]:
    """World-frame clouds [N_i, 3] of several objects' masks (bool [H, W] each) in one frame."""
    options = options or CloudOptions()
    return {name: object_cloud(camera, m, depth_m, options) for name, m in masks.items()}
