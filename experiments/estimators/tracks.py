"""What the baseline estimators share: per-object tracks from the objects table, QTC / QDC from centre tracks,
and per-pair labels written back onto the rows of a video's metric table.

A video's frames are the sorted frame numbers of its metric table, 0..T-1 (perceive_video numbers every frame);
a track is an array [T, k] over those frames, NaN where the object is unseen. Labels are "" where a relation
cannot be computed (an object unseen now or, for QTC, at the previous frame): an empty label counts as wrong.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from qsr_kinematics.calculi import Thresholds, centre_rates, qdc_from_distance, qtc_from_rates
from qsr_kinematics.errors import QSRKError

LABELS = ("rcc", "qtc", "qdc")
KEYS = ("sequence", "frame", "subject", "object")
OUTPUT_COLUMNS = (*KEYS, *LABELS)
MODES = ("filter", "smooth")
METRIC_COLUMNS = ("sequence", "frame", "t", "subject", "object")
OBJECT_COLUMNS = ("frame", "object", "seen")


def check_mode(mode: str) -> str:
    """mode as given; a deterministic per-frame estimator answers both modes alike."""
    if mode not in MODES:
        raise QSRKError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    return mode


def check_columns(table: pd.DataFrame, columns: Sequence[str], what: str) -> pd.DataFrame:
    """table, after checking it is a DataFrame with the columns (QSRKError names the first missing one)."""
    if not isinstance(table, pd.DataFrame):
        raise QSRKError(f"{what}: expected a table (DataFrame), got {type(table).__name__}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise QSRKError(f"{what}: missing column {missing[0]!r} (expected {list(columns)}; have "
                        f"{list(table.columns)})")
    return table


def frame_times(metrics: pd.DataFrame, what: str = "metrics") -> tuple[np.ndarray, np.ndarray]:
    """(frames [T] int, t [T] seconds) of a video's metric table, frames sorted; frames must be 0..T-1."""
    check_columns(metrics, METRIC_COLUMNS, what)
    per_frame = metrics.drop_duplicates("frame").sort_values("frame")
    frames = per_frame["frame"].to_numpy(dtype=np.int64)
    if len(frames) and not np.array_equal(frames, np.arange(len(frames))):
        raise QSRKError(f"{what}: column 'frame': expected the frames 0..{len(frames) - 1}, got "
                        f"{frames[:5].tolist()}...")
    return frames, per_frame["t"].to_numpy(dtype=float)


def object_track(objects: pd.DataFrame, name: str, columns: Sequence[str], n_frames: int) -> np.ndarray:
    """Track [T, len(columns)] of one object from the objects table (ObjectRecorder.table()): the columns'
    values per frame, NaN at frames where the object is not seen or has no row."""
    out = np.full((n_frames, len(columns)), np.nan)
    rows = objects[(objects["object"] == name) & objects["seen"].astype(bool)]
    frames = rows["frame"].to_numpy(dtype=np.int64)
    inside = (frames >= 0) & (frames < n_frames)
    out[frames[inside]] = rows[list(columns)].to_numpy(dtype=float)[inside]
    return out


def centre_labels(t: np.ndarray, c1: np.ndarray, c2: np.ndarray, thresholds: Thresholds | None = None
                  ) -> dict[str, np.ndarray]:
    """{"qtc", "qdc"} label arrays [T] of one pair from centre tracks c1, c2 [T, 3] (NaN rows = unseen), by the
    perceived metrics' convention: calculi.centre_rates (m2 = |c1 - c2|, backward-difference rates), then the
    calculi's fixed thresholds (qtc_from_rates, qdc_from_distance). QDC is "" where a centre is NaN, QTC also
    where one was NaN at the previous frame."""
    th = thresholds or Thresholds()
    m2, m3, m4, m5 = centre_rates(t, c1, c2).T   # m3 needs both centres now and before, so QTC does too
    return {"qtc": qtc_from_rates(m3, m4, m5, th.qtc_dead_zone),
            "qdc": qdc_from_distance(m2, th.qdc_boundaries, th.qdc_labels)}


def video_pairs(metrics: pd.DataFrame) -> list[tuple[str, str]]:
    """The ordered (subject, object) pairs of a metric table, in first-appearance order."""
    return list(dict.fromkeys(zip(metrics["subject"], metrics["object"], strict=True)))


def label_rows(metrics: pd.DataFrame, labels: Mapping[tuple[str, str], Mapping[str, np.ndarray]]) -> pd.DataFrame:
    """The output table: one row per row of `metrics` (its order), columns OUTPUT_COLUMNS.

    labels: (subject, object) -> {"rcc", "qtc", "qdc"} -> labels [T] by frame; a pair or a calculus missing
    from it, and a NaN / None label, give ""."""
    out = metrics.loc[:, list(KEYS)].reset_index(drop=True)
    frames = out["frame"].to_numpy(dtype=np.int64)
    for col in LABELS:
        out[col] = np.full(len(out), "", dtype=object)
    for (s, o), rows in out.groupby(["subject", "object"], sort=False).indices.items():
        per_pair = labels.get((s, o), {})
        for col in LABELS:
            lab = per_pair.get(col)
            if lab is not None:
                out.loc[rows, col] = np.asarray(lab, dtype=object)[frames[rows]]
    for col in LABELS:
        out[col] = out[col].where(out[col].notna(), "").astype(str)
    return out
