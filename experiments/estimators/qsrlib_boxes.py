"""The QSRlib baseline (paper Table II, [1]): relations from axis-aligned 3-D boxes of the clouds, seen from the
camera.

Per frame and object the box is the cloud's axis-aligned box in the first camera's frame (kx0..kz1 of the
objects table: QSRlib's boxes are "calculated from the viewpoint of the camera", paper footnote 3).
  RCC: RCC-8 of the two boxes by the project's QSRlib-compatible rule (qsrlib.rcc.rcc8_codes, quantisation
       factor q, default 0 = QSRlib's default), mapped to RCC-5 as QSRlib does (dc, ec -> dr; tpp, ntpp -> pp;
       ...; docs/qsrlib.md) and named as the project's labels (qsrlib.mapping.RCC_TO_PROJECT: dr -> DC, ...).
  QTC, QDC: from the box centres (lo + hi) / 2 by the perceived metrics' convention (tracks.centre_labels). The
       centres are in the camera frame; distances and their rates do not depend on the frame.
An object without a cloud has no box: its pairs get "" labels. Option trim > 0: boxes between quantiles of
the sampled points instead of the extremes (segmented clouds with stray points; see QSRlibBoxes).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from perception.objects import CAMERA_BOX_COLUMNS
from qsr_kinematics.calculi import Thresholds
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.qsrlib.mapping import RCC_TO_PROJECT
from qsr_kinematics.qsrlib.rcc import rcc8_codes, rcc_labels

from .tracks import (
    centre_labels,
    check_columns,
    check_mode,
    frame_times,
    label_rows,
    object_track,
    video_pairs,
)

# project RCC-5 label of each RCC-8 code: QSRlib's rcc5 of the code, in the project's names
RCC5_OF_RCC8 = np.array([RCC_TO_PROJECT["rcc5"][r] for r in rcc_labels(np.arange(8), "rcc5")], dtype=object)


def box_rcc5(lo1: np.ndarray, hi1: np.ndarray, lo2: np.ndarray, hi2: np.ndarray,
             quantisation_factor: float = 0.0) -> np.ndarray:
    """Project RCC-5 labels [...] (object array) of box 1 relative to box 2, corners [..., D]; "" where a
    corner is NaN. RCC-8 by QSRlib's rule, then QSRlib's RCC-8 -> RCC-5 map, then the project's names."""
    lab = RCC5_OF_RCC8[rcc8_codes(lo1, hi1, lo2, hi2, quantisation_factor)]
    known = np.isfinite(lo1).all(-1) & np.isfinite(hi1).all(-1) & np.isfinite(lo2).all(-1) & np.isfinite(hi2).all(-1)
    return np.where(known, lab, "").astype(object)


def recorded_boxes(objects: pd.DataFrame, names, n_frames: int) -> dict[str, np.ndarray]:
    """name -> boxes [T, 6] (lo xyz, hi xyz; camera frame) of the clouds as recorded (kx0..kz1: the whole
    cloud's extremes), NaN rows where unseen."""
    check_columns(objects, ("frame", "object", "seen", *CAMERA_BOX_COLUMNS), "objects")
    return {n: object_track(objects, n, CAMERA_BOX_COLUMNS, n_frames) for n in names}


def trimmed_boxes(points: dict, camera, names, n_frames: int, trim: float) -> dict[str, np.ndarray]:
    """name -> boxes [T, 6] in the first camera's frame from the sampled world points ((frame, name) -> [N, 3],
    ObjectRecorder.points()): per camera axis the `trim` and 1 - `trim` quantiles of the points, so that a
    few stray points (mask bleed onto the background, depth outliers) do not stretch the box."""
    if not 0 <= trim < 0.5:
        raise QSRKError(f"trim: expected a share in [0, 0.5), got {trim!r}")
    to_camera = np.linalg.inv(camera.camera_to_world)
    out = {}
    for n in names:
        boxes = np.full((n_frames, 6), np.nan)
        for k in range(n_frames):
            p = points.get((k, n))
            if p is not None and len(p):
                pc = np.asarray(p, dtype=float) @ to_camera[:3, :3].T + to_camera[:3, 3]
                boxes[k] = np.concatenate(np.quantile(pc, [trim, 1 - trim], axis=0))
        out[n] = boxes
    return out


def video_labels(metrics: pd.DataFrame, boxes: dict[str, np.ndarray], thresholds: Thresholds | None = None,
                 quantisation_factor: float = 0.0) -> pd.DataFrame:
    """The QSRlib labels of one video: a row per row of `metrics` (tracks.OUTPUT_COLUMNS); boxes: name ->
    camera-frame boxes [T, 6] by frame (recorded_boxes or trimmed_boxes)."""
    _, t = frame_times(metrics)
    labels = {}
    for s, o in video_pairs(metrics):
        a, b = boxes[s], boxes[o]
        labels[(s, o)] = {"rcc": box_rcc5(a[:, :3], a[:, 3:], b[:, :3], b[:, 3:], quantisation_factor),
                          **centre_labels(t, (a[:, :3] + a[:, 3:]) / 2, (b[:, :3] + b[:, 3:]) / 2, thresholds)}
    return label_rows(metrics, labels)


class QSRlibBoxes:
    """Estimator "QSRlib" (source "segmenter"): nothing to fit; see the module docstring. trim = 0 (default):
    the clouds' whole boxes; trim > 0: boxes between the trim and 1 - trim quantiles of the sampled points
    (trimmed_boxes; not QSRlib's, an option for segmented clouds with stray points)."""

    name = "QSRlib"
    source = "segmenter"

    def __init__(self, thresholds: Thresholds | None = None, quantisation_factor: float = 0.0, trim: float = 0.0):
        self.thresholds = thresholds or Thresholds()
        self.quantisation_factor = float(quantisation_factor)
        self.trim = float(trim)

    def fit(self, train: list) -> None:
        return None

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        check_mode(mode)
        out = []
        for v in test:
            frames, _ = frame_times(v.metrics)
            names = list(dict.fromkeys(n for p in video_pairs(v.metrics) for n in p))
            boxes = (trimmed_boxes(v.points, v.camera, names, len(frames), self.trim) if self.trim > 0
                     else recorded_boxes(v.objects, names, len(frames)))
            out.append(video_labels(v.metrics, boxes, self.thresholds, self.quantisation_factor))
        return pd.concat(out, ignore_index=True)
