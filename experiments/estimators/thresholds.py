"""Deterministic baselines without a temporal model, on point-cloud metrics.

"Thresholds": `qsr_kinematics.pipeline.thresholds_predict` on the perceived m1..m5 (the calculi's fixed
thresholds; no label where a metric it needs is NaN, i.e. an object of the pair is unseen).
"Hold last": the same labels where both objects of the pair are seen, and on the steps where one is unseen the
last label the pair had on a seen step, per label column; nothing before the first. So it equals "Thresholds"
on seen steps: the floor that a temporal model must beat on unseen steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import LABELS, as_predictions, input_tables


def hold_last(labels: pd.DataFrame, keys: pd.DataFrame, seen: np.ndarray) -> pd.DataFrame:
    """Per column of LABELS: the label [N] where seen [N], else the last non-empty label of a seen step of the
    row's group ("" before the first).

    keys: the rows' sequence, subject, object (the groups), in frame order within each group."""
    groups = [keys[c].to_numpy() for c in ("sequence", "subject", "object")]
    out = pd.DataFrame(index=labels.index)
    for c in LABELS:
        label = labels[c].astype(object).fillna("")
        last = label.where(seen & (label != "").to_numpy()).groupby(groups).ffill().fillna("")
        out[c] = label.where(seen, last)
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
