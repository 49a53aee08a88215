"""Oracle rows that separate the error sources of QSRNet's perceived metrics:
  "QSRNet, exact metrics"      the same DBN on the exact metrics of the solids (no perception error at all);
  "QSRNet, true masks"         the DBN on metrics from the rendered masks (depth / one-sided clouds, no
                               segmentation error);
  "Thresholds, exact metrics"  the calculi's thresholds on the exact metrics: the ground truth's QTC and QDC are
                               these thresholds, so this row is 100 % there by construction (a check of the
                               harness), and its RCC shows what thresholds of m1 alone cannot tell apart."""

from __future__ import annotations

from .qsrnet import DBNEstimator
from .thresholds import ThresholdsEstimator


def exact_metrics_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, exact metrics", qsrnet, source="exact")


def true_masks_estimator() -> DBNEstimator:
    from qsr_kinematics.spec import qsrnet

    return DBNEstimator("QSRNet, true masks", qsrnet, source="true-masks")


def exact_thresholds_estimator() -> ThresholdsEstimator:
    return ThresholdsEstimator("Thresholds, exact metrics", source="exact")
