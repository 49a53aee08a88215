"""The 2-D bounding-box baseline (paper Table II, [7]): relations from the image rectangles of the masks.

The rectangles are the masks' (u0, v0, u1, v1 of the objects table, pixels, first camera). The box metrics are
perception.boxes.box_tracks' (the same code as `qsrk boxes`): m6 = area(a & b) / area(a), m7 =
area(a & b) / area(b) (image-area shares), and m2..m5 from the rectangle centres lifted to 3-D at the median
valid depth inside each rectangle (boxes.lift_centre; world frame, metres).
  RCC-5 from 2-D overlap: DC when the rectangles share no area (apart or only touching: m6 = 0); EQ when each
       covers the other (m6 = m7 = 1); PP when the subject's rectangle lies inside the object's (m6 = 1); PPi
       the converse (m7 = 1); PO otherwise. Depth plays no part: that is the method's blind spot (two objects
       far apart in depth whose rectangles overlap are PO).
  QTC, QDC: the lifted centres' m2..m5 by the calculi's fixed thresholds (calculi.threshold_labels).
An object without a mask rectangle in a frame gives "" labels for its pairs there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from perception.boxes import box_tracks
from perception.objects import RECT_COLUMNS
from perception.perceive import camera_views
from qsr_kinematics.calculi import Thresholds, threshold_labels

from .tracks import check_columns, check_mode, frame_times, label_rows, video_pairs


def rectangle_rcc5(cover_a: np.ndarray, cover_b: np.ndarray) -> np.ndarray:
    """RCC-5 labels [...] (object array) of rectangle a relative to b from the coverages cover_a = area(a & b) /
    area(a) and cover_b = area(a & b) / area(b) [...] (boxes.box_coverage); "" where either is NaN."""
    cover_a, cover_b = np.asarray(cover_a, dtype=float), np.asarray(cover_b, dtype=float)
    lab = np.select([cover_a <= 0, (cover_a >= 1) & (cover_b >= 1), cover_a >= 1, cover_b >= 1],
                    ["DC", "EQ", "PP", "PPi"], default="PO").astype(object)
    lab[np.isnan(cover_a) | np.isnan(cover_b)] = ""
    return lab


def rectangles_table(sequence: str, objects: pd.DataFrame, t: np.ndarray) -> pd.DataFrame:
    """The boxes table of box_tracks (sequence, frame, t, object, x1, y1, x2, y2) from the objects table's mask
    rectangles: one row per frame and object that has a rectangle; t [T] by frame."""
    check_columns(objects, ("frame", "object", *RECT_COLUMNS), "objects")
    rows = objects[np.isfinite(objects[list(RECT_COLUMNS)].to_numpy(dtype=float)).all(axis=1)]
    frames = rows["frame"].to_numpy(dtype=np.int64)
    return pd.DataFrame({"sequence": sequence, "frame": frames, "t": t[frames],
                         "object": rows["object"].astype(str).to_numpy(),
                         **{x: rows[u].to_numpy(dtype=float) for x, u in zip(("x1", "y1", "x2", "y2"), RECT_COLUMNS,
                                                                             strict=True)}})


def video_labels(metrics: pd.DataFrame, objects: pd.DataFrame, camera, depth_dir: str | Path,
                 thresholds: Thresholds | None = None) -> pd.DataFrame:
    """The 2-D bounding-box labels of one video (a row per row of `metrics`, tracks.OUTPUT_COLUMNS); camera: the
    first camera's CameraModel, depth_dir: its depth frames (the video folder's depth/)."""
    frames, t = frame_times(metrics)
    sequence = str(metrics["sequence"].iloc[0])
    boxes = rectangles_table(sequence, objects, t)
    # box_tracks refuses a pair whose object never has a box (a misspelt name); here it is an object never seen
    boxed = set(boxes["object"])
    pairs = [p for p in video_pairs(metrics) if p[0] in boxed and p[1] in boxed]
    labels = {}
    if pairs:
        tracks = box_tracks(boxes, pairs, camera=camera, depth_dir=depth_dir)
        lab = threshold_labels(tracks[["m1", "m2", "m3", "m4", "m5"]].to_numpy(dtype=float), thresholds)
        lab["rcc"] = rectangle_rcc5(tracks["m6"], tracks["m7"])
        pos = tracks["frame"].to_numpy(dtype=np.int64)
        for (s, o), rows in tracks.groupby(["subject", "object"], sort=False).indices.items():
            per_pair = {}
            for col in ("rcc", "qtc", "qdc"):
                per_pair[col] = np.full(len(frames), "", dtype=object)
                per_pair[col][pos[rows]] = lab[col][rows]
            labels[(s, o)] = per_pair
    return label_rows(metrics, labels)


class BoundingBox2D:
    """Estimator "2-D bounding box" (source "segmenter"): nothing to fit; see the module docstring."""

    name = "2-D bounding box"
    source = "segmenter"

    def __init__(self, thresholds: Thresholds | None = None):
        self.thresholds = thresholds or Thresholds()

    def fit(self, train: list) -> None:
        return None

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        check_mode(mode)
        # the rectangles are the first camera's (ObjectRecorder), so are the depth frames
        return pd.concat([video_labels(v.metrics, v.objects, v.camera, camera_views(v.folder)[0].path / "depth",
                                       self.thresholds) for v in test], ignore_index=True)
