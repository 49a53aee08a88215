"""The QSRlib baseline (paper Table II, [1]): relations from axis-aligned 3-D boxes of the clouds, seen from the
camera.

Per frame and object the box is the cloud's axis-aligned box in the first camera's frame (kx0..kz1 of the
objects table: QSRlib's boxes are "calculated from the viewpoint of the camera", paper footnote 3).
  RCC: RCC-8 of the two boxes by the project's QSRlib-compatible rule (qsrlib.rcc.rcc8_codes, quantisation
       factor q, default 0 = QSRlib's default), mapped to RCC-5 as QSRlib does (dc, ec -> dr; tpp, ntpp -> pp;
       ...; docs/qsrlib.md) and named as the project's labels (qsrlib.mapping.RCC_TO_PROJECT: dr -> DC, ...).
  QTC, QDC: from the box centres (lo + hi) / 2 by the perceived metrics' convention (tracks.centre_labels). The
       centres are in the camera frame; distances and their rates do not depend on the frame.
An object without a cloud has no box: its pairs get "" labels.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from perception.objects import CAMERA_BOX_COLUMNS
from qsr_kinematics.calculi import Thresholds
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


def video_labels(metrics: pd.DataFrame, objects: pd.DataFrame, thresholds: Thresholds | None = None,
                 quantisation_factor: float = 0.0) -> pd.DataFrame:
    """The QSRlib labels of one video: a row per row of `metrics` (tracks.OUTPUT_COLUMNS)."""
    check_columns(objects, ("frame", "object", "seen", *CAMERA_BOX_COLUMNS), "objects")
    frames, t = frame_times(metrics)
    boxes = {}
    labels = {}
    for s, o in video_pairs(metrics):
        for name in (s, o):
            if name not in boxes:
                boxes[name] = object_track(objects, name, CAMERA_BOX_COLUMNS, len(frames))   # [T, 6]
        a, b = boxes[s], boxes[o]
        labels[(s, o)] = {"rcc": box_rcc5(a[:, :3], a[:, 3:], b[:, :3], b[:, 3:], quantisation_factor),
                          **centre_labels(t, (a[:, :3] + a[:, 3:]) / 2, (b[:, :3] + b[:, 3:]) / 2, thresholds)}
    return label_rows(metrics, labels)


class QSRlibBoxes:
    """Estimator "QSRlib" (source "segmenter"): nothing to fit; see the module docstring."""

    name = "QSRlib"
    source = "segmenter"

    def __init__(self, thresholds: Thresholds | None = None, quantisation_factor: float = 0.0):
        self.thresholds = thresholds or Thresholds()
        self.quantisation_factor = float(quantisation_factor)

    def fit(self, train: list) -> None:
        return None

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        check_mode(mode)
        return pd.concat([video_labels(v.metrics, v.objects, self.thresholds, self.quantisation_factor)
                          for v in test], ignore_index=True)
