"""Per-frame object observations for box- and model-based estimators, from the pass that makes the metrics.

The point-cloud metrics (m1..m5) are one reading of a tracked frame; the paper's baselines read the same frame
differently: QSRlib an axis-aligned 3-D box of each cloud in the camera frame, the 2-D bounding-box method the
mask's image rectangle and the median depth inside it, the mesh model a pose fitted to the cloud. An
`ObjectRecorder` passed to `perceive_video(..., observer=recorder)` keeps, per frame and declared object, what all
of these need, so one segmentation pass serves every estimator.

Table columns (`ObjectRecorder.table()`, one row per frame and object; NaN where the object is unseen):
  frame, t, object, class, seen (bool: a cloud of >= min_points points), n_points,
  cx, cy, cz                    world-frame centroid of the cloud (m)
  wx0, wy0, wz0, wx1, wy1, wz1  world-frame axis-aligned box of the cloud (min corner, max corner; m)
  kx0, ky0, kz0, kx1, ky1, kz1  axis-aligned box of the cloud in the first camera's frame (m; QSRlib's boxes)
  u0, v0, u1, v1                image rectangle of the object's mask in the first camera (pixels; x1, y1
                                exclusive), NaN where that camera has no mask of it
  depth                         median valid depth inside that rectangle (m), `boxes.box_depth`
Points (`ObjectRecorder.points()`): {(frame, object): world points [<= samples, 3] float32}, evenly spaced
through the cloud (deterministic), for fitting shapes.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from .boxes import box_depth
from .pairs import PairSet

BOX_COLUMNS = ("wx0", "wy0", "wz0", "wx1", "wy1", "wz1")
CAMERA_BOX_COLUMNS = ("kx0", "ky0", "kz0", "kx1", "ky1", "kz1")
RECT_COLUMNS = ("u0", "v0", "u1", "v1")
OBJECT_COLUMNS = ("frame", "t", "object", "class", "seen", "n_points", "cx", "cy", "cz", *BOX_COLUMNS,
                  *CAMERA_BOX_COLUMNS, *RECT_COLUMNS, "depth")


def mask_rectangle(mask: np.ndarray) -> np.ndarray:
    """[x0, y0, x1, y1] (pixels, x1 / y1 exclusive) of a bool mask [H, W]; NaN [4] when it is empty."""
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    return np.array([x, y, x + w, y + h], float) if w else np.full(4, np.nan)


def axis_box(points: np.ndarray) -> np.ndarray:
    """[min x, min y, min z, max x, max y, max z] of points [N, 3]; NaN [6] when N = 0."""
    if len(points) == 0:
        return np.full(6, np.nan)
    return np.concatenate([points.min(axis=0), points.max(axis=0)])


def even_sample(points: np.ndarray, samples: int) -> np.ndarray:
    """At most `samples` rows of points [N, 3], evenly spaced by index (deterministic), as float32."""
    if len(points) > samples:
        points = points[np.linspace(0, len(points) - 1, samples).round().astype(int)]
    return np.asarray(points, np.float32)


class ObjectRecorder:
    """Collects per-frame object observations; `perceive_video` calls it once per frame (see module docstring).

    views: the video's camera views (the first one gives the camera-frame boxes and the image rectangles);
    pairs: the declared objects; samples: points kept per object and frame for shape fitting (0 = none)."""

    def __init__(self, views, pairs: PairSet, samples: int = 256):
        self.views = views
        self.pairs = pairs
        self.samples = int(samples)
        self.rows: list[dict] = []
        self._points: dict[tuple[int, str], np.ndarray] = {}
        self._world_to_camera = np.linalg.inv(views[0].camera.camera_to_world)

    def __call__(self, k: int, t: float, frame, clouds: dict[str, np.ndarray]) -> None:
        """frame: the TrackedFrame of each camera; clouds: the seen objects' stitched world clouds [N, 3]."""
        first = frame[0]
        R, shift = self._world_to_camera[:3, :3], self._world_to_camera[:3, 3]
        for name, cls in self.pairs.objects.items():
            cloud = clouds.get(name)
            seen = cloud is not None
            points = cloud if seen else np.zeros((0, 3))
            mask = first.masks.get(name)
            rect = mask_rectangle(mask) if mask is not None else np.full(4, np.nan)
            depth = box_depth(rect, first.depth_m) if np.isfinite(rect).all() else float("nan")
            centroid = points.mean(axis=0) if seen else np.full(3, np.nan)
            self.rows.append({
                "frame": k, "t": t, "object": name, "class": cls, "seen": seen, "n_points": len(points),
                **dict(zip(("cx", "cy", "cz"), centroid, strict=True)),
                **dict(zip(BOX_COLUMNS, axis_box(points), strict=True)),
                **dict(zip(CAMERA_BOX_COLUMNS, axis_box(points @ R.T + shift), strict=True)),
                **dict(zip(RECT_COLUMNS, rect, strict=True)), "depth": depth})
            if seen and self.samples:
                self._points[(k, name)] = even_sample(points, self.samples)

    def table(self) -> pd.DataFrame:
        """One row per frame and object, columns OBJECT_COLUMNS."""
        return pd.DataFrame(self.rows, columns=list(OBJECT_COLUMNS))

    def points(self) -> dict[tuple[int, str], np.ndarray]:
        return dict(self._points)
