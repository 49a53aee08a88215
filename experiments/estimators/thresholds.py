"""Deterministic baselines without a temporal model, on point-cloud metrics.

"Thresholds": `qsr_kinematics.pipeline.thresholds_predict` on the perceived m1..m5 (the calculi's fixed
thresholds; no label where a metric it needs is NaN, i.e. an object of the pair is unseen).
"Hold last": the same labels where both objects of the pair are seen, and through the steps where one is unseen
(or a rate is not defined yet) the last label the pair had, per label column; nothing before the first. The
floor that a temporal model must beat on unseen steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import LABELS, as_predictions, input_tables


def hold_last(labels: pd.DataFrame, keys: pd.DataFrame, seen: np.ndarray) -> pd.DataFrame:
    """labels [N] per column of LABELS kept where seen [N] and non-empty, else the group's last kept label.

    keys: the rows' sequence, subject, object (groups), in frame order within each group."""
    groups = [keys[c].to_numpy() for c in ("sequence", "subject", "object")]
    out = pd.DataFrame(index=labels.index)
    for c in LABELS:
        kept = labels[c].astype(object).where(seen & (labels[c].fillna("") != "").to_numpy())
        out[c] = kept.groupby(groups).ffill().fillna("")
    return out


@dataclass(frozen=True)
class ThresholdsEstimator:
    """name: the table row; source: the metrics it reads; hold: carry the last label through unseen steps."""

    name: str
    source: str = "segmenter"
    hold: bool = False

    def fit(self, train: list):
        return None  # fixed thresholds: nothing to learn

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        from experiments.observations import both_seen
        from qsr_kinematics.pipeline import thresholds_predict

        table = input_tables(test, self.source)
        labels = thresholds_predict(table)
        if self.hold:
            labels = hold_last(labels, table, both_seen(table))
        return as_predictions(table, labels)


def thresholds_estimator() -> ThresholdsEstimator:
    return ThresholdsEstimator("Thresholds")


def hold_last_estimator() -> ThresholdsEstimator:
    return ThresholdsEstimator("Hold last", hold=True)
