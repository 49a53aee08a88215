"""Estimators of the experiments: each turns videos (`observations.VideoData`) into per-step relations.

An estimator is a table row of the paper's Tables II-IV. `fit(train)` returns whatever its `predict` needs (a
fitted Model, None, ...); `predict(fitted, test, mode)` returns one row per (sequence, frame, subject, object)
of each test video's metric table, columns PREDICTION_COLUMNS, "" where it gives no label. mode "filter" is
online (p(z_t | m_1:t), the paper's), "smooth" offline; estimators without a temporal model ignore it. An
estimator lists the modes worth reporting in `modes` (default ("filter",)). fit returning None says that nothing
is learned: predict must then depend on the test videos alone (the protocol makes it once per test set).

`ESTIMATORS` maps each row name to "module:factory" (a zero-argument callable returning the estimator),
imported only when asked for, so a registry entry costs nothing until used and new ones are one line.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Protocol

import pandas as pd

from qsr_kinematics.errors import QSRKError

PREDICTION_COLUMNS = ("sequence", "frame", "subject", "object", "rcc", "qtc", "qdc")
LABELS = ("rcc", "qtc", "qdc")
READS = ("segmenter", "true-masks", "segmenter-carry", "segmenter-carry-both", "segmenter-carry-attached", "exact")


class Estimator(Protocol):
    name: str          # the table row
    source: str        # the perception it reads: "segmenter" | "true-masks" | "exact" (VideoData.exact's metrics)

    def fit(self, train: list) -> object: ...

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame: ...


ESTIMATORS: dict[str, str] = {
    "QSRNet": "experiments.estimators.qsrnet:qsrnet_estimator",
    "Comparison model": "experiments.estimators.comparison:comparison_estimator",
    "Thresholds": "experiments.estimators.thresholds:thresholds_estimator",
    "Hold last": "experiments.estimators.thresholds:hold_last_estimator",
    "QSRlib": "experiments.estimators.qsrlib_boxes:QSRlibBoxes",
    "2-D bounding box": "experiments.estimators.bbox2d:BoundingBox2D",
    "Mesh model": "experiments.estimators.mesh:MeshModel",
    "QSRNet, exact metrics": "experiments.estimators.oracles:exact_metrics_estimator",
    "QSRNet, true masks": "experiments.estimators.oracles:true_masks_estimator",
    "Thresholds, exact metrics": "experiments.estimators.oracles:exact_thresholds_estimator",
    "QSRNet, factored observations": "experiments.estimators.observation_models:factored_estimator",
    "QSRNet, calculi observations": "experiments.estimators.observation_models:calculi_estimator",
    "QSRNet, visibility": "experiments.estimators.observation_models:visibility_estimator",
    "QSRNet, calculi observations, visibility":
        "experiments.estimators.observation_models:calculi_visibility_estimator",
    "QSRNet, calculi observations, visibility, two-scale noise":
        "experiments.estimators.observation_models:calculi_visibility_outliers_estimator",
    "QSRNet, carry-forward": "experiments.estimators.observation_models:carry_estimator",
    "QSRNet, carry-forward, calculi observations, visibility":
        "experiments.estimators.observation_models:carry_calculi_visibility_estimator",
    "QSRNet, carried both ways (offline)": "experiments.estimators.observation_models:carry_both_estimator",
    "QSRNet, carried both ways (offline), calculi observations, visibility, two-scale noise":
        "experiments.estimators.observation_models:carry_both_calculi_visibility_estimator",
    "QSRNet, one model per subject class": "experiments.estimators.observation_models:per_subject_estimator",
    "QSRNet, calculi observations, visibility, two-scale noise, one model per subject class":
        "experiments.estimators.observation_models:calculi_visibility_per_subject_estimator",
    "QSRNet, hand attached (offline)": "experiments.estimators.observation_models:attached_estimator",
    "QSRNet, hand attached (offline), one model per subject class":
        "experiments.estimators.observation_models:attached_per_subject_estimator",
    "QSRNet, hand attached (offline), calculi observations, visibility, two-scale noise":
        "experiments.estimators.observation_models:attached_calculi_visibility_estimator",
    "QSRNet, hand attached (offline), calculi observations, visibility, two-scale noise, one model per subject "
    "class": "experiments.estimators.observation_models:attached_calculi_visibility_per_subject_estimator",
}


def make_estimator(name: str) -> Estimator:
    """The registered estimator of a table row name; QSRKError naming the known rows otherwise."""
    if name not in ESTIMATORS:
        raise QSRKError(f"estimator: expected one of {list(ESTIMATORS)}, got {name!r}")
    module, factory = ESTIMATORS[name].split(":")
    est = getattr(importlib.import_module(module), factory)()
    if est.source not in READS:
        raise QSRKError(f"estimator {name!r}: source: expected one of {list(READS)}, got {est.source!r}")
    return est


def input_table(video, source: str) -> pd.DataFrame:
    """The metric table an estimator of `source` reads from one VideoData: its perceived metrics, or for "exact"
    the exact tracks, keyed like the perceived table (one row per frame and pair, labels the exact ones)."""
    if source == "exact":
        return video.exact
    return video.metrics


def input_tables(videos: Sequence, source: str) -> pd.DataFrame:
    """input_table of every video, one table (sequence = video name)."""
    if not videos:
        raise QSRKError("videos: expected at least one, got none")
    return pd.concat([input_table(v, source) for v in videos], ignore_index=True)


def as_predictions(table: pd.DataFrame, labels: pd.DataFrame) -> pd.DataFrame:
    """PREDICTION_COLUMNS from an input table and its row-aligned label columns ("" where missing)."""
    out = table.loc[:, ["sequence", "frame", "subject", "object"]].reset_index(drop=True)
    labels = labels.reset_index(drop=True)
    for c in LABELS:
        out[c] = labels[c].astype(object).where(labels[c].notna(), "").astype(str) if c in labels else ""
    return out
